"""uwbloc from Python (a notebook, a script): experiments, stages, tables, estimators.

The same pipeline as the command line, without a subprocess::

    import uwbloc.api as ub

    exp = ub.load("data/sim-default")      # an experiment folder
    exp.run_chain(until="score")           # every stage that applies, in order (fresh ones skipped)
    errors = exp.table("score", "errors")  # a polars DataFrame
    exp.scores()["rts/T1"]["rmse_m"]

    res = ub.estimate("ekf-normal", t, d, anchors, sigma=0.05)   # an estimator on arrays

docs/api.md has runnable examples (tests/test_api.py executes them). Stages write their
artifacts exactly as ``uwbloc STAGE EXP`` does (same fingerprints: a stage the CLI ran is
fresh here and the other way round).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from uwbloc.config import load_experiment
from uwbloc.core.estimators import api as eapi
from uwbloc.errors import StageInputError, UwblocError
from uwbloc.io.ros2_export import export_ros2
from uwbloc.io.sim_experiment import SimOptions, write_experiment
from uwbloc.pipeline.base import REGISTRY, load_stages, run_stage, stages_in_order

__all__ = ["Experiment", "load", "simulate", "algorithms", "stages", "estimate", "result_frame"]


def stages() -> list[str]:
    """Every stage name, in pipeline order."""
    load_stages()
    return [s.name for s in stages_in_order()]


def algorithms() -> dict[str, str]:
    """Registered localization algorithms: name -> one-line help."""
    eapi.load_algorithms()
    return dict(sorted(eapi.ALGORITHM_HELP.items()))


@dataclass
class Experiment:
    """An experiment folder. ``config`` is the validated ``experiment.toml``
    (:class:`uwbloc.config.Experiment`), re-read by every call that runs a stage."""

    root: Path

    @property
    def config(self):
        return load_experiment(self.root)

    @property
    def name(self) -> str:
        return self.config.name

    def stages(self) -> list[str]:
        """The stages that apply to this experiment, in order."""
        load_stages()
        exp = self.config
        return [s.name for s in stages_in_order() if s.applies_to(exp)]

    def run(self, stage: str, force: bool = False, **overrides: Any) -> dict:
        """Run one stage (skipped when fresh unless ``force``); keyword arguments override
        the stage's options like ``--set KEY=VALUE``. Returns its summary (a dict) with
        ``skipped`` and ``warnings`` added."""
        load_stages()
        if stage not in REGISTRY:
            raise UwblocError(f"unknown stage {stage!r}; stages: {', '.join(stages())}")
        r = run_stage(self.root, stage, force=force, quiet=True, overrides=dict(overrides))
        return dict(r.summary, skipped=r.skipped, warnings=list(r.warnings))

    def run_chain(self, until: str | None = None, force: bool = False) -> dict[str, dict]:
        """Every stage that applies, in order, up to and including ``until``; returns
        ``{stage: summary}``. A calibration experiment this one references must have been
        run first (``load(cal).run_chain()``), as with ``uwbloc run``."""
        out: dict[str, dict] = {}
        names = self.stages()
        if until is not None and until not in names:
            raise UwblocError(f"{self.root}: stage {until!r} does not apply here (stages: {', '.join(names)})")
        for s in names:
            out[s] = self.run(s, force=force)
            if s == until:
                break
        return out

    def table_names(self) -> list[str]:
        """``"stage/table"`` for every Parquet table the stages have written so far."""
        art = self.root / "artifacts"
        if not art.is_dir():
            return []
        order = {s: i for i, s in enumerate(stages())}
        found = [p for p in art.glob("*/*.parquet")]
        found.sort(key=lambda p: (order.get(p.parent.name, 99), p.parent.name, p.name))
        return [f"{p.parent.name}/{p.stem}" for p in found]

    def table(self, stage: str, name: str | None = None):
        """One table as a polars DataFrame: ``table("score", "errors")`` or ``table("score/errors")``.
        The schema's field metadata (unit, description) is in ``column_info(...)``."""
        import polars as pl  # lazy: polars (~0.4 s), only for the tables

        stage, name = _split(stage, name)
        p = self.root / "artifacts" / stage / f"{name}.parquet"
        if not p.exists():
            have = ", ".join(self.table_names()) or "none yet"
            raise StageInputError(f"{self.root}: no table {stage}/{name} (tables: {have}); run the {stage} stage first")
        return pl.read_parquet(p)

    def tables(self) -> dict[str, Any]:
        """Every table written so far: ``{"stage/table": DataFrame}``."""
        return {k: self.table(k) for k in self.table_names()}

    def column_info(self, stage: str, name: str | None = None) -> dict[str, dict[str, str]]:
        """``{column: {"unit": ..., "description": ...}}`` from the Parquet field metadata."""
        stage, name = _split(stage, name)
        sch = pq.read_schema(self.root / "artifacts" / stage / f"{name}.parquet")
        out = {}
        for f in sch:
            md = {k.decode(): v.decode() for k, v in (f.metadata or {}).items()}
            out[f.name] = md
        return out

    def summary(self, stage: str) -> dict:
        p = self.root / "artifacts" / stage / "summary.json"
        if not p.exists():
            raise StageInputError(f"{self.root}: stage {stage} has not run (no {p})")
        return json.loads(p.read_text())

    def scores(self) -> dict:
        """``score/scores.json``: per ``"<algorithm>/<tag>"`` rmse_m, median_m, p95_m, max_m, n, ..."""
        p = self.root / "artifacts" / "score" / "scores.json"
        if not p.exists():
            raise StageInputError(f"{self.root}: not scored yet (run the score stage)")
        return json.loads(p.read_text())

    def trajectory(self, algorithm: str | None = None, tag: str | None = None):
        """``localize/trajectory`` filtered to one algorithm and/or tag."""
        import polars as pl  # lazy: polars (~0.4 s), only for the tables

        df = self.table("localize", "trajectory")
        if algorithm is not None:
            df = df.filter(pl.col("algorithm").cast(pl.Utf8) == algorithm)
        if tag is not None:
            df = df.filter(pl.col("tag").cast(pl.Utf8) == tag)
        return df

    def export_ros2(self, out: str | Path | None = None, path_updates: int = 10) -> dict:
        """The ROS 2 MCAP of :mod:`uwbloc.io.ros2_export` (default artifacts/export/ros2.mcap)."""
        return export_ros2(self.root, out, path_updates=path_updates)

    def export_foxglove(self, out: str | Path | None = None, path_updates: int = 100,
                        max_path_points: int = 1500) -> dict:
        """The Foxglove view MCAP of :mod:`uwbloc.io.foxglove_view` (default artifacts/export/view.mcap)."""
        from uwbloc.io.foxglove_view import export_view  # lazy: mcap (uwbloc.io.mcap_io), only for this export

        return export_view(self.root, out, path_updates=path_updates, max_path_points=max_path_points)


def _split(stage: str, name: str | None) -> tuple[str, str]:
    if name is None:
        if "/" not in stage:
            raise ValueError(f"table {stage!r}: give 'stage/table' or (stage, table)")
        stage, name = stage.split("/", 1)
    return stage, name


def load(folder: str | Path) -> Experiment:
    """An experiment folder (its ``experiment.toml`` is validated now: a bad key raises
    :class:`uwbloc.errors.ConfigError` naming the file and the key)."""
    root = Path(folder)
    load_experiment(root)
    return Experiment(root)


def simulate(out_dir: str | Path, seed: int, points: int = 1000, **options: Any) -> Experiment:
    """Write a simulated experiment folder (as ``uwbloc simulate OUT --seed S``; options:
    calibration, missing_rate, bias, nlos_rate, nlos_scale_m, calibration_ref,
    accel_sigma_mps2) and load it."""
    write_experiment(out_dir, SimOptions(seed=seed, points=points, **options))
    return load(out_dir)


# --- estimators on arrays ----------------------------------------------------------------

DEFAULT_PARAMS = {"accel_sigma": 0.5, "q_factor": 1.0, "r_factor": 1.0, "motion_model": "piecewise"}


def estimate(algorithm: str, t, d, anchors, sigma=0.1, *, dimension: int = 2, tag: str = "T1",
             tag_height: float | None = None, t_node=None, anchor_ids: list[str] | None = None,
             anchor_known=None, slot_s: float = 0.0, raw: bool = False, **params: Any):
    """Run a registered localization algorithm on numpy arrays.

    ``t`` (n,) set times (s); ``d`` (n, N) ranges (m; NaN = missing); ``anchors`` (N, 2) or
    (N, 3) positions (m; NaN = unknown); ``sigma`` the range standard deviation (m): a
    number, (N,) per anchor or (n, N). Keyword ``params`` are the algorithm's parameters
    (``accel_sigma``, ``q_factor``, ``r_factor``, ``gate_prob``, ``loss``, ...; defaults
    :data:`DEFAULT_PARAMS`). Returns a polars DataFrame (t, x, y, z, vx, vy, vz, n_used,
    n_rejected, nis) or, with ``raw=True``, the :class:`EstimatorResult` itself.
    """
    t = np.asarray(t, float)
    d = np.atleast_2d(np.asarray(d, float))
    n, N = d.shape
    if t.shape != (n,):
        raise ValueError(f"t has shape {t.shape}, d has {n} sets: expected t of shape ({n},)")
    A = np.asarray(anchors, float)
    if A.ndim != 2 or A.shape[0] != N or A.shape[1] not in (2, 3):
        raise ValueError(f"anchors: expected ({N}, 2) or ({N}, 3), got {A.shape}")
    if A.shape[1] == 2:
        A = np.c_[A, np.full(N, np.nan)]
    sig = np.broadcast_to(np.asarray(sigma, float), (n, N)).astype(float)
    tn = np.asarray(t_node, float) if t_node is not None else np.where(np.isfinite(d), t[:, None], np.nan)
    known = (np.asarray(anchor_known, bool) if anchor_known is not None
             else np.all(np.isfinite(A[:, :2]), axis=1))
    inp = eapi.EstimatorInput(tag=tag, t_set=t, t_node=tn, d=d, sigma=sig, anchors=A, anchor_known=known,
                              anchor_ids=list(anchor_ids) if anchor_ids is not None else [str(i) for i in range(N)],
                              dimension=dimension, tag_height=tag_height, slot_s=slot_s,
                              set_index=np.arange(n, dtype=np.int64))
    inp.validate()
    try:
        fn = eapi.get_algorithm(algorithm)
    except KeyError as e:
        raise UwblocError(str(e.args[0])) from None
    info = getattr(eapi, "INFO", {}).get(algorithm)
    p = dict(DEFAULT_PARAMS, **params)
    if info is not None and getattr(info, "multi_tag", False):
        res = fn([inp], p)[0]
    else:
        res = fn(inp, p)
    res.validate(inp)
    return res if raw else result_frame(res)


def result_frame(res):
    """An :class:`EstimatorResult` as a polars DataFrame (one row per estimate)."""
    import polars as pl  # lazy: polars (~0.4 s), only for the result frame

    return pl.DataFrame({"t": res.t, "x": res.pos[:, 0], "y": res.pos[:, 1], "z": res.pos[:, 2],
                         "vx": res.vel[:, 0], "vy": res.vel[:, 1], "vz": res.vel[:, 2],
                         "n_used": np.asarray(res.n_used, np.int64), "n_rejected": np.asarray(res.n_rejected, np.int64),
                         "nis": res.nis})
