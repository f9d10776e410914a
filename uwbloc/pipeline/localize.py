"""Stage ``localize`` (localization experiments): run the configured estimators per tag.

Reads ``apply/ranges.parquet`` (distances corrected, ``sigma_m`` per range, ``t_node`` per
range from the stamp stage); builds one :class:`~uwbloc.core.estimators.api.EstimatorInput`
per tag (sets ordered by time, one column per anchor of ``[[anchors]]``; ranges to nodes
that are not anchors stay in the accounting with status ``anchor_unknown``) and runs every
algorithm of ``[localize] algorithms`` (``uwbloc localize EXP --algorithm NAME ...`` or
``--set algorithms=[...]`` override it).

Outputs (``artifacts/localize/``): ``trajectory.parquet``, ``ranges_used.parquet``,
``anchors.parquet``, ``tuning.parquet`` (Q/R grid), ``pcrlb.parquet`` (simulated
experiments: the bound per set along the true path), ``localize.mcap``:
``/localize/<alg>/<tag>/pose`` (foxglove.PoseInFrame per estimate), ``/localize/<alg>/<tag>/path``
(foxglove.PosesInFrame, the whole track, once at its end), ``/localize/anchors``
(foxglove.SceneUpdate), ``/localize/<alg>/<tag>/innovation`` (uwbloc.Innovation).

``[localize]`` options (see docs/localization.md):

    algorithms   = ["ekf-normal", "ekf-separated", "ekf-robust", "ekf-separated-robust", "rts", "batch", "batch-selfcal"]
    accel_sigma  = 0.5        # m/s^2 (default: [simulation] accel_sigma_mps2 when present)
    q_factor = 1.0, r_factor = 1.0, motion_model = "piecewise"
    gate_prob, loss, loss_c, irls_iters, gate_reset, reset_sigma, init_vel_sigma, init_window_s, init_lookahead_s
                              # override the filters' defaults (docs/localization.md)
    tune = "off"              # "off" | "rmse" | "loglik" | "nis": apply the best grid point
    tune_criterion            # criterion of the tuning table (default rmse with truth, else loglik)
    q_factors = [...], r_factors = [...]
    [localize.<algorithm>]    # per-algorithm overrides, e.g. [localize.rts] base = "ekf-normal"
"""

from __future__ import annotations

import os
import sys
from collections import Counter, deque
from collections.abc import Iterator
from contextlib import nullcontext
from dataclasses import replace
from functools import partial
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from uwbloc.config import Experiment, GroundTruth
from uwbloc.core.estimators import api, losses
from uwbloc.core.estimators.api import STATUS as _STATUS_NAMES
from uwbloc.core.estimators.api import EstimatorInput
from uwbloc.core.estimators.params import DEFAULT_ALGORITHMS as _DEFAULT_ALGORITHMS
from uwbloc.core.estimators.params import DEFAULTS
from uwbloc.core.estimators.params import VARIANTS as _VARIANTS
from uwbloc.errors import ConfigError, StageInputError, UwblocError
from uwbloc.io import heap, parquet
from uwbloc.io.parquet import codes_in, dictionary_codes
from uwbloc.io.partitions import PartitionStore
from uwbloc.io.spill import ArrayShelf, GroupArrays, Spill
from uwbloc.io import mcap_encode as menc
from uwbloc.io.formats import get_truth_reader
from uwbloc.io.formats._rangelog import Interner
from uwbloc.io.mcap_io import to_ns
from uwbloc.pipeline.base import Output, Stage, StageContext, map_units, register, units_run_here
from uwbloc.schemas.foxglove import anchor_scene
from uwbloc.schemas.trajectory import ANCHORS, PCRLB, RANGES_USED, TRAJECTORY, TUNING

DEFAULT_ALGORITHMS = list(_DEFAULT_ALGORITHMS)   # the list lives with the estimators' defaults (params.py)
# poses in a track's path message at most (``[localize] path_max_poses``), evenly decimated beyond,
# first and last kept: 2^15 is 55 minutes at 10 Hz whole; a building-day tag's 864 000 poses would
# be one message of ~100 MB (116 bytes a pose, and its texts held until written), more than a viewer loads as one
# message, while every estimate stays on the pose topic.
PATH_MAX_POSES = 1 << 15


# status code -> name, as an array that a code array indexes (ranges_used's status column)
_STATUS_BY_CODE = np.array([_STATUS_NAMES[c] for c in range(max(_STATUS_NAMES) + 1)], dtype=object)


def _params(exp: Experiment) -> dict:
    from uwbloc.core.estimators import tuning  # lazy: the numba kernels (~0.2 s): score and report import this module

    api.load_algorithms()
    s = exp.section("localize")
    algs = s.list("algorithms", list(DEFAULT_ALGORITHMS), item=str)
    for a in algs:
        if a not in api.ALGORITHMS:
            raise ConfigError(exp.config_path, "localize.algorithms",
                              "names of registered algorithms: " + ", ".join(sorted(api.ALGORITHMS)), a)
    twice = sorted({a for a in algs if algs.count(a) > 1})
    if twice:   # each would write its rows again under the same name in trajectory.parquet
        raise ConfigError(exp.config_path, "localize.algorithms", "each algorithm once", f"{', '.join(twice)} twice")
    common = _common_params(exp, s)
    noise = s.str("noise", "auto", choices=("auto", "off"))
    app = exp.data.get("apply") if isinstance(exp.data.get("apply"), dict) else {}
    sigma_written = "sigma_m" in app and not app.get("calibration")
    has_truth = exp.ground_truth is not None and not isinstance(exp.ground_truth.clock_offset, str)
    tune = s.str("tune", "off", choices=("off",) + tuning.CRITERIA)
    crit = s.str("tune_criterion", tune if tune != "off" else ("rmse" if has_truth else "loglik"),
                 choices=tuning.CRITERIA)
    if tune == "rmse" or (tune != "off" and crit == "rmse"):
        if not has_truth:
            raise ConfigError(exp.config_path, "localize.tune", "a criterion that needs no ground truth "
                              "(loglik or nis): no [ground_truth] with a numeric clock_offset_s", "rmse")
    qf = s.list("q_factors", list(tuning.DEFAULT_Q_FACTORS), item=(int, float))
    rf = s.list("r_factors", list(tuning.DEFAULT_R_FACTORS), item=(int, float))
    per: dict[str, dict] = {}
    for a in algs:
        if s.has(a):
            per[a] = dict(s.sub(a).data)
    external = _external(exp, algs)
    path_max = s.int("path_max_poses", PATH_MAX_POSES, min=2)
    self_cal = s.str("self_calibrate", "auto", choices=("auto", "off"))
    # a table of a registered algorithm that this run does not use (e.g. --set algorithms=[...]
    # narrowed the list) is kept for later runs, not an error; a misspelt name still is
    s.check_unknown(allowed_extra=tuple(per) + tuple(a for a in api.ALGORITHMS if s.has(a)) + ("external",))
    return {"algorithms": algs, "filter": common, "per_algorithm": per, "tune": tune, "tune_criterion": crit,
            "noise": noise, "identify_sigma": noise == "auto" and not sigma_written and "r_factor" not in common,
            "identify_accel": noise == "auto" and "accel_sigma" not in common,
            "self_calibrate": self_cal == "auto",
            "calibrated": bool(app.get("calibration")),
            "q_factors": [float(v) for v in qf], "r_factors": [float(v) for v in rf],
            "external": [{k: (str(v) if isinstance(v, Path) else v) for k, v in e.items()} for e in external],
            "path_max_poses": path_max}


def _common_params(exp: Experiment, s) -> dict[str, Any]:
    """The common filter parameters ``[localize]`` writes (only those: every default comes from
    core.estimators.params.FilterParams)."""
    common: dict[str, Any] = {}
    for k in ("accel_sigma", "q_factor", "r_factor"):
        if s.has(k):
            common[k] = s.float(k, min=0.0, min_exclusive=True)
    if s.has("motion_model"):
        common["motion_model"] = s.str("motion_model", choices=("piecewise", "continuous"))
    for k, kind in (("gate_prob", "float"), ("loss", "str"), ("loss_c", "float"), ("irls_iters", "int"),
                    ("gate_reset", "int"), ("init_vel_sigma", "float"), ("init_window_s", "float"),
                    ("init_lookahead_s", "float"), ("init_max_tries", "int"), ("reset_sigma", "float")):
        if s.has(k):
            if kind == "str":
                common[k] = s.str(k, choices=tuple(losses.CODES))
            elif kind == "int":
                common[k] = s.int(k, min=0)
            else:
                common[k] = s.float(k, min=0.0)
    if "gate_prob" in common and not common["gate_prob"] < 1.0:
        raise ConfigError(exp.config_path, "localize.gate_prob", "a probability < 1", common["gate_prob"])
    return common


def _external(exp: Experiment, algs: list[str]) -> list[dict]:
    """``[[localize.external]]``: trajectories estimated elsewhere (e.g. a dataset's published
    estimates), carried into trajectory.parquet under their ``name`` so the score stage scores
    them exactly like ours. Each entry: ``name``, ``file`` (relative to the experiment),
    ``format`` (any ground-truth format: ``csv`` with ``columns``/``time_unit``, ``tum``, ...;
    the same options), optional ``tag`` (default: the experiment's only tag). Times must be on
    the UWB clock."""
    raw = _external_entries(exp)
    if not isinstance(raw, list) or not all(isinstance(e, dict) for e in raw):
        raise ConfigError(exp.config_path, "localize.external", "an array of tables ([[localize.external]])", raw)
    out = []
    tags = [t.id for t in exp.tags]
    for i, e in enumerate(raw):
        key = f"localize.external[{i}]"
        for k in ("name", "file", "format"):
            if not isinstance(e.get(k), str) or not e[k]:
                raise ConfigError(exp.config_path, f"{key}.{k}", "a non-empty string", e.get(k))
        if e["name"] in algs or e["name"] in {o["name"] for o in out}:
            raise ConfigError(exp.config_path, f"{key}.name", "a name no algorithm or other entry uses", e["name"])
        tag = e.get("tag", tags[0] if len(tags) == 1 else None)
        if tag not in tags:
            raise ConfigError(exp.config_path, f"{key}.tag", "one of the experiment's tags: " + ", ".join(tags), tag)
        opts = {k: v for k, v in e.items() if k not in ("name", "file", "format", "tag")}
        out.append({"name": e["name"], "file": exp.resolve(e["file"]), "format": e["format"], "tag": tag,
                    "options": opts})
    return out


def _external_entries(exp: Experiment) -> Any:
    """``[[localize.external]]`` as written (unvalidated: :func:`_external` checks it)."""
    loc = exp.data.get("localize")
    return loc.get("external", []) if isinstance(loc, dict) else []


def _read_external(exp: Experiment, e: dict):
    """-> (t (UWB clock), pos (n, 3)) of one external trajectory, via the truth readers."""
    gt = GroundTruth(file=Path(e["file"]), format=e["format"], clock_offset=0.0, options=dict(e["options"]))
    if not gt.file.exists():
        raise StageInputError(f"{exp.config_path}: [[localize.external]] {e['name']}: {gt.file} does not exist")
    tr = get_truth_reader(e["format"], f"{exp.config_path}: [[localize.external]] {e['name']}: ")(gt, exp)
    return np.asarray(tr.t, float), np.asarray(tr.pos, float), len(tr.extras.get("rejected", []) if tr.extras else [])


def _json_scalar(v: Any) -> bool:
    return isinstance(v, (int, float, str, bool)) or v is None


def _inputs(exp: Experiment) -> list[Path]:
    out = []
    if exp.ground_truth is not None and exp.ground_truth.file.exists():
        out.append(exp.ground_truth.file)
    raw = _external_entries(exp)
    for e in raw if isinstance(raw, list) else []:  # lenient: a bad entry is _external's error
        if isinstance(e, dict) and isinstance(e.get("file"), str):
            out.append(exp.resolve(e["file"]))
    return out


# ------------------------------------------------------------------------------ inputs
def _col(tab: pa.Table, name: str) -> np.ndarray:
    return np.asarray(tab.column(name).to_numpy(zero_copy_only=False))


def range_times(tab: pa.Table, slot_s: float) -> np.ndarray:
    """Per-row range time: ``t_node`` (stamp stage) when present, else the thesis 6.2 rule
    ``t_package - (n_slots - slot + 1) * slot_s`` (the last node one slot before the package)."""
    if "t_node" in tab.column_names:
        return _col(tab, "t_node").astype(float)
    t = _col(tab, "t_package").astype(float)
    if "slot" in tab.column_names and "n_slots" in tab.column_names:
        slot = _col(tab, "slot").astype(float)
        ns = _col(tab, "n_slots").astype(float)
        return t - (ns - slot + 1.0) * slot_s
    return t.copy()


class TagInputs:
    """The tags of apply's table (anchors' own ranges aside), grouped by tag on disk
    (:class:`uwbloc.io.spill.Spill`), each one's estimator input built when asked
    (:meth:`build`, from the tag's rows a piece at a time), so the stage holds one tag's
    (set, anchor) arrays at a time however long the recording, never its rows whole.
    ``anchor_ids``, ``anchors``, ``anchor_known``: the input's anchor columns, shared by all."""

    def __init__(self, exp: Experiment, spill):
        for c in ("set_index", "t_package", "tag", "node", "distance_m", "valid", "sigma_m"):
            if c not in spill.schema.names:
                raise StageInputError(f"apply/ranges.parquet has no column {c!r} (columns: {spill.schema.names})")
        self.exp, self.spill = exp, spill
        anchor_ids = exp.anchor_ids()
        anchor_set = set(anchor_ids)
        self.anchor_ids = ids = anchor_ids + sorted(spill.distinct["node"] - anchor_set)
        self.col_of = {a: j for j, a in enumerate(ids)}
        self.anchors = np.full((len(ids), 3), np.nan)
        self.anchor_known = np.zeros(len(ids), bool)
        for j, an in enumerate(exp.anchors):
            self.anchors[j] = an.position
            self.anchor_known[j] = an.known
        self.groups = [i for i, t in enumerate(spill.values) if t not in anchor_set]  # anchors' ranges: the survey's
        self.tags = [spill.values[i] for i in self.groups]
        self.anchor_rows = sum(c for t, c in zip(spill.values, spill.counts) if t in anchor_set)

    def build(self, i: int) -> tuple:
        """Tag i's (EstimatorInput, its rows' output columns (:class:`TagRows`, on disk), their
        set row k, node column j, later duplicates), read from its group a piece at a time: a
        long tag's rows of apply's table are never held whole (a building-day tag's 6.9 M ranges
        are about 0.5 GB as Arrow), only its (set, anchor) arrays and three numbers a range."""
        tag = self.tags[i]
        g = self.groups[i]
        # its sets, numbered over the whole tag (sets ordered by package time): three numbers a
        # row, filled a piece at a time (the source as Arrow strings would be ~24 bytes a row)
        m = self.spill.counts[g]
        source_c, set_index, t_pkg = np.zeros(m, np.int64), np.empty(m, np.int64), np.empty(m)
        sources = Interner()
        lo = 0
        for tab in self.spill.batches(g, ["source", "set_index", "t_package"]):
            hi = lo + tab.num_rows
            if "source" in tab.column_names:
                source_c[lo:hi] = codes_in(*dictionary_codes(tab, "source"), sources)
            set_index[lo:hi] = _col(tab, "set_index")
            t_pkg[lo:hi] = _col(tab, "t_package")
            lo = hi
        k, n = _set_rows(source_c, set_index, t_pkg)
        del source_c
        t_set = np.full(n, np.nan)
        t_set[k] = t_pkg
        set_idx = np.zeros(n, np.int64)
        set_idx[k] = set_index
        del t_pkg, set_index
        N = len(self.anchor_ids)
        D, T, SG = (np.full((n, N), np.nan) for _ in range(3))
        j = np.empty(len(k), np.int64)
        dup = np.zeros(len(k), bool)
        seen = np.zeros(n * N, bool)   # (set, node) cells that have a valid row (the first one is kept)
        rows = TagRows(self.spill.folder / "rows", g)
        lo = 0
        for tab in self.spill.batches(g, _OUTPUT_COLUMNS):
            hi = lo + tab.num_rows
            node_c, node_v = dictionary_codes(tab, "node")
            jb = j[lo:hi]
            jb[:] = np.array([self.col_of.get(v, -1) for v in node_v], dtype=np.int64)[node_c]
            kb = k[lo:hi]
            d = np.asarray(tab.column("distance_m").to_numpy(zero_copy_only=False), dtype=float)
            valid = _col(tab, "valid").astype(bool)
            ok = valid & np.isfinite(d)
            dup[lo:hi] = _later_duplicates(ok, kb * N + jb, seen)
            use = ok & ~dup[lo:hi]
            t_node = range_times(tab, self.exp.slot_s)
            sig = np.asarray(tab.column("sigma_m").to_numpy(zero_copy_only=False), dtype=float)
            D[kb[use], jb[use]] = d[use]
            T[kb[use], jb[use]] = t_node[use]
            SG[kb[use], jb[use]] = sig[use]
            rows.append(tab, node_c, node_v, valid, d, sig, t_node)
            lo = hi
        rows.close()
        exp = self.exp
        tc = {t.id: t for t in exp.tags}.get(tag)
        inp = EstimatorInput(tag=str(tag), t_set=t_set, t_node=T, d=D, sigma=SG, anchors=self.anchors,
                             anchor_known=self.anchor_known, anchor_ids=self.anchor_ids, dimension=exp.dimension,
                             tag_height=tc.height if tc else None, slot_s=exp.slot_s, set_index=set_idx)
        return inp, rows, k, j, dup


class TagRows:
    """What the outputs need of each of a tag's rows of apply's table (ranges_used: validity,
    distance, sigma, range time, node, set index, upstream reason), in raw files of the
    stage's scratch folder (:class:`uwbloc.io.spill.GroupArrays`), written a piece at a time by
    :meth:`TagInputs.build` and read back a time chunk's rows at a time (:meth:`slice`), so a
    long tag's rows are not held. Node and reason are integer codes into ``node_v`` and
    ``reason_v`` (``None`` last: a null's code is -1). Small when pickled (paths and the values):
    a cluster worker reads the files from the shared storage the partitions are on."""

    _COLUMNS = (("valid", np.bool_), ("d", np.float64), ("sigma", np.float64), ("t_node", np.float64),
                ("node", np.int64), ("set_index", np.int64), ("reason", np.int64))

    def __init__(self, folder: Path, group: int):
        self.folder, self.group = Path(folder), group
        self.folder.mkdir(parents=True, exist_ok=True)
        self.remove(self.folder, group)
        self._files = {c: GroupArrays(self.folder, c, dt) for c, dt in self._COLUMNS}
        self._node, self._reason = Interner(), Interner()
        self.node_v = self.reason_v = np.array([None], dtype=object)

    def append(self, tab: pa.Table, node_c, node_v, valid, d, sigma, t_node) -> None:
        """One piece of the tag's rows (in input order), with the arrays build() made of it."""
        if "reason" in tab.column_names:
            reason = codes_in(*dictionary_codes(tab, "reason"), self._reason)
        else:
            reason = np.full(tab.num_rows, -1, np.int64)
        cols = {"valid": valid, "d": d, "sigma": sigma, "t_node": t_node,
                "node": codes_in(node_c, node_v, self._node), "set_index": _col(tab, "set_index"),
                "reason": reason}
        for c, a in cols.items():
            self._files[c].append(self.group, a)

    def close(self) -> None:
        for name, seen in (("node_v", self._node), ("reason_v", self._reason)):
            v = np.empty(len(seen.values) + 1, dtype=object)
            v[:-1] = seen.values
            setattr(self, name, v)

    def slice(self, lo: int, hi: int) -> dict[str, np.ndarray]:
        """Rows lo..hi-1, each column as an array."""
        return {c: f(self.group, lo, hi) for c, f in self._files.items()}

    @classmethod
    def remove(cls, folder: Path, group: int) -> None:
        """Group ``group``'s files in ``folder`` (its tag's partition is complete)."""
        for c, _ in cls._COLUMNS:
            (Path(folder) / f"{group}.{c}").unlink(missing_ok=True)


def _set_rows(src: np.ndarray, idx: np.ndarray, t_pkg: np.ndarray) -> tuple[np.ndarray, int]:
    """Each row's set number k among one tag's sets (a set = one (source, set index); ``src``:
    the source as integer codes), the sets ordered by package time, then by first appearance
    (stable); -> (k per row, number of sets)."""
    # a set's rows are nearly always consecutive: number the runs of equal (source, set index),
    # then the distinct runs (a building-day tag: 864 000 runs, not 6.9 M rows, through np.unique)
    change = np.ones(len(idx), bool)
    change[1:] = (src[1:] != src[:-1]) | (idx[1:] != idx[:-1])
    starts = np.flatnonzero(change)
    del change
    r_src, r_idx = src[starts], idx[starts]
    bits = max(int(r_src.max()), 0).bit_length() if len(r_src) else 0
    if len(r_idx) and r_idx.min() >= 0 and int(r_idx.max()) < 1 << (62 - bits) and r_src.min() >= 0:
        # one int64 key, source-major: the pairs' lexicographic order, the same first rows and
        # inverse, without np.unique(axis=0)'s row view and sort (~2x the memory of the pairs)
        _, first, inv = np.unique((r_src.astype(np.int64) << (62 - bits)) | r_idx, return_index=True, return_inverse=True)
    else:
        _, first, inv = np.unique(np.stack([r_src, r_idx], axis=1), axis=0, return_index=True, return_inverse=True)
    # a key's first run starts at its first row; each row takes its run's number
    first = starts[first]
    inv = np.repeat(inv.reshape(-1), np.diff(np.append(starts, len(idx))))
    order = np.lexsort((first, t_pkg[first]))
    rank = np.empty(len(first), np.int64)
    rank[order] = np.arange(len(first))
    return rank[inv], len(first)


def _later_duplicates(ok: np.ndarray, cell: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """A duplicated (set, node) cell keeps its first valid row; the later ones are flagged.
    ``seen``: the cells that had a valid row in the tag's earlier pieces (updated here), so
    that piece by piece this flags what one call over the whole tag would."""
    dup = np.zeros(len(ok), bool)
    idx = np.flatnonzero(ok)
    _, first = np.unique(cell[idx], return_index=True)
    dup[idx] = True
    keep = idx[first]
    dup[keep] = seen[cell[keep]]
    seen[cell[keep]] = True
    return dup


def truth_positions(exp: Experiment, t: np.ndarray, dim: int, tag: str) -> np.ndarray | None:
    """Ground-truth positions of ``tag`` at UWB times t (NaN outside the truth's span), or None."""
    gt = exp.ground_truth
    if gt is None or isinstance(gt.clock_offset, str) or not gt.file_for(tag).is_file():
        return None
    gt = gt.for_tag(tag)
    truth = get_truth_reader(gt.format, f"{exp.config_path}: ")(gt, exp)
    tt = np.asarray(truth.t, float)
    tq = np.asarray(t, float) + float(gt.clock_offset)
    out = np.full((len(t), dim), np.nan)
    inside = (tq >= tt[0]) & (tq <= tt[-1])
    for i in range(dim):
        out[inside, i] = np.interp(tq[inside], tt, np.asarray(truth.pos, float)[:, i])
    return out


# ------------------------------------------------------------------------------ run
def _run(ctx: StageContext) -> dict:
    """Load apply/ranges.parquet -> per tag, one partition (noise identification, every
    estimator, the bound) -> the outputs, assembled from the partitions.

    Each tag's results are kept as a partition (:mod:`uwbloc.io.partitions`) as soon as they
    are complete, so a run killed half-way resumes from the last complete tag, and the
    stage holds one tag's results at a time; the outputs are assembled from the partitions
    in tag order, the same bytes whatever was reused."""
    exp, p = ctx.exp, ctx.params
    store = ctx.partitions()
    have = set(parquet.read_schema(ctx.input_path("apply", "ranges.parquet")).names)
    read = [c for c in (*_OUTPUT_COLUMNS, "tag", "source") if c in have]   # what the stage reads
    spill = Spill.write(ctx.iter_table("apply", "ranges", rows=PIECE_ROWS, columns=read), "tag",
                        store.scratch("spill"), distinct=("node",) if "node" in have else ())
    per_tag = TagInputs(exp, spill)
    if not per_tag.tags:
        raise StageInputError(f"{exp.root}: apply/ranges.parquet has no ranges to localize")
    n_aa = per_tag.anchor_rows
    if n_aa:
        ctx.warn(f"{n_aa} anchor-to-anchor ranges (rows whose tag is an anchor) are not localized: "
                 "`uwbloc survey` estimates the anchors from them (docs/anchor-survey.md)")
    if "t_node" not in have:
        ctx.warn("apply/ranges.parquet has no t_node (no stamp stage upstream): range times taken as "
                 "t_package - (n_slots - slot + 1) * slot_s (thesis 6.2)")
    summary: dict[str, Any] = {"algorithms": p["algorithms"], "tags": [], "estimates": {}, "tuning": {},
                               "noise": {}, "self_calibration": {}}
    if n_aa:
        summary["anchor_to_anchor_ranges"] = n_aa
    keys = [f"{i:06d}" for i in range(len(per_tag.tags))]
    docs = {key: doc for key, tag in zip(keys, per_tag.tags) if (doc := store.done(key)) and doc["tag"] == tag}
    if docs and not ctx.quiet:   # not in the summary: a resumed run writes an uninterrupted run's bytes
        print(f"uwbloc: {exp.root}: localize resumes a killed run: {len(docs)} of {len(keys)} tags done, "
              "not computed again", file=sys.stderr, flush=True)
    units = _Units(ctx, exp, p, store)
    todo = [(key, i) for i, key in enumerate(keys) if key not in docs]
    if units.has_joint():   # a joint estimate needs every tag's input at once
        items = {key: per_tag.build(i) for key, i in todo}
        units.prepare_joint(list(items.values()))
        jobs = (units.job(key, items.pop(key)) for key, _ in todo)
    else:                   # one tag's input at a time
        jobs = (units.job(key, per_tag.build(i)) for key, i in todo)
    ahead = not units.has_joint() and units_run_here(len(todo)) and len(todo) > 1 and _cores() > 1
    threads = min(_cores(), SETUP_THREADS)
    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="uwbloc-setup") if ahead else nullcontext() as pool:
        if pool is not None:
            jobs = _set_up_ahead(exp, p, jobs, pool, threads)
        done = map_units(_unit, jobs, len(todo), local=units.has_joint(), here=units.here)
        for (key, i), doc in zip(todo, ctx.progress(done, total=len(todo), description="localize per tag")):
            docs[key] = doc
            TagRows.remove(spill.folder / "rows", per_tag.groups[i])   # its scratch rows: the partition has its results
    if ahead:
        heap.trim()   # the set-up threads' malloc arenas keep what they freed (~45 MB at 10^6 sets)
    del units
    spill.remove()
    _assemble(ctx, exp, p, store, [(key, docs[key]) for key in keys], per_tag, summary)
    return summary


class _Collect:
    """Warnings of one tag, kept with its partition (replayed in the stage's order)."""

    def __init__(self):
        self.list: list[str] = []

    def warn(self, msg: str) -> None:
        self.list.append(msg)


class _Units:
    """The tags' partitions: each a job for :func:`_unit` (this process, or a cluster worker
    when the run gives the stage a unit map: ``uwbloc.pipeline.base.map_units``)."""

    def __init__(self, ctx: StageContext, exp: Experiment, p: dict, store):
        self.ctx, self.exp, self.p, self.store = ctx, exp, p, store
        self.joint: dict = {}
        self.pre: dict[str, tuple] = {}
        self.truths: dict[Path, Any] = {}   # the last truth file read (one may serve every tag: read once)

    def prepare_joint(self, todo: list) -> None:
        """Multi-tag algorithms need every tag's set-up input at once (then all are set up here)."""
        if not todo or not self.has_joint():
            return
        pre = [_setup(self.exp, self.p, inp) for inp, *_ in
               self.ctx.progress(todo, total=len(todo), description="localize: noise")]
        self.joint = _run_joint(self.exp, self.p, [x[0] for x in pre])
        self.pre = {it[0].tag: x for it, x in zip(todo, pre)}

    def has_joint(self) -> bool:
        return any(api.info(a).multi_tag for a in self.p["algorithms"])

    def job(self, key: str, item: tuple) -> dict:
        """One tag's job: its input, its rows of apply's table, and where its partition goes."""
        inp, rows, k, j, dup = item
        job = {"exp": self.exp, "p": self.p, "stage_dir": str(self.store.dir.parent.parent), "store": self.store.dir.name,
               "key": key, "inp": inp, "rows": rows, "k": k, "j": j, "dup": dup}
        if self.joint:
            job["pre"] = self.pre.pop(inp.tag)
            job["joint"] = {a: r for (a, g), r in self.joint.items() if g == inp.tag}
        return job

    def here(self, job: dict) -> dict:
        """:func:`_unit` in this process, with its truth cache (a worker builds its own)."""
        return _unit(job, self.truths, own=True)


PIECE_ROWS = 1 << 18   # rows per piece of apply's table while it is grouped by tag
CHUNK_SETS = 1 << 13   # sets per time chunk of a tag's filters and bound (about 14 min at 10 Hz). The outputs
                       # are the same bytes for any size (tests/test_chunked_filter.py); a chunk's working arrays are
                       # what bounds a tag's peak: the bound's backward pass holds ~9 steps a set of two 6x6 moments
                       # plus copies, ~400 MB live at 2^15 sets. One tag of 10^5 sets: peak RSS 874-910 MB at 2^15,
                       # 716-740 MB at 2^13 (721 MB at 2^12), time 9.5-9.7 s -> 7.3-8.3 s
_OUTPUT_COLUMNS = ("set_index", "t_package", "slot", "n_slots", "t_node", "node", "distance_m", "valid", "reason",
                   "sigma_m")   # what TagInputs.build reads of a tag's group, a piece at a time (range_times: t_node,
                                # else the slots); its set numbering reads source, set_index and t_package first


SETUP_THREADS = 4             # set-up threads at most (one per core up to that; 2 measured, on 2 cores)
SETUP_AHEAD_CELLS = 1 << 22   # (sets x anchors) of the tags set up ahead at once, and of any one: their
                              # inputs (about 40 bytes a cell, ~170 MB in all) are held beside the
                              # current tag's. A longer tag is set up in its turn: its set-up is a small
                              # part of its own time (the identification reads at most its first
                              # 20 000 ranges).


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:   # not on Linux
        return os.cpu_count() or 1


def _set_up_ahead(exp: Experiment, p: dict, jobs: Iterator[dict], pool: ThreadPoolExecutor,
                  depth: int) -> Iterator[dict]:
    """The jobs, each with its tag's set-up (:func:`_setup`: the noise identification, the
    tuning grid) as ``pre``, computed in ``pool``'s threads up to ``depth`` tags ahead: while
    this process runs one tag's estimators, bound and writes, the threads identify the next
    tags' noise (the numba kernels release the GIL), so the stage uses every core. On the
    100-tag 10^6-set slice, one thread on 2 cores left the stage waiting 32-33 s for set-ups
    (localize 101-102 s), two threads 2-6 s (82.5-83.4 s), at the same peak memory. A set-up is
    a pure function of its tag's input and the stage's parameters, with its own warnings, so
    the results and their order are those of one tag after the other. Tags are set up ahead
    while their (sets x anchors) add up to at most ``SETUP_AHEAD_CELLS``; a longer tag is set
    up in its turn, as before (only its input in memory)."""
    waiting: deque[tuple[dict, Future, int]] = deque()
    cells = 0
    for job in jobs:
        inp = job["inp"]
        c = inp.n_sets * inp.n_anchors
        if c > SETUP_AHEAD_CELLS:   # too long to wait ahead: set up in its turn
            while waiting:
                yield _with_setup(*waiting.popleft()[:2])
            yield job
            continue
        waiting.append((job, pool.submit(_setup, exp, p, inp), c))
        cells += c
        while len(waiting) > depth or cells > SETUP_AHEAD_CELLS:
            j, fut, c0 = waiting.popleft()
            cells -= c0
            yield _with_setup(j, fut)
    while waiting:
        yield _with_setup(*waiting.popleft()[:2])


def _with_setup(job: dict, fut: Future) -> dict:
    job["pre"] = fut.result()
    del job["inp"]   # the set-up's copy (with the identified sigma) replaces it
    return job


def _setup(exp: Experiment, p: dict, inp) -> tuple:
    part = {"estimates": {}, "noise": {}, "tuning": {}, "self_calibration": {}}
    w, tune_rows = _Collect(), {}
    return _tag_setup(w, exp, p, inp, part, tune_rows), w, part, tune_rows


def _unit(job: dict, truths: dict | None = None, own: bool = False) -> dict:
    """One tag's partition: noise set-up, every estimator, the bound -> tables, arrays and
    ``part.json`` in the stage's partition store; -> the ``part.json`` document. Runs in the
    stage's process or on a cluster worker (the store is on storage both see). ``own``: the
    job is this call's, so its input is let go once set up (the identified noise's copy of
    the sigma array replaces it: 80 MB for a building-day tag)."""
    exp, p, key = job["exp"], job["p"], job["key"]
    st = PartitionStore.attach(Path(job["stage_dir"]), job["store"])
    (inp0, fprm0, noise0, done), w_setup, part, tune_rows = job.get("pre") or _setup(
        exp, p, job.pop("inp") if own else job["inp"])
    joint = job.get("joint", {})
    w_result, w_bound = _Collect(), _Collect()
    out = _Outputs(job["rows"], st, key)
    k, j, dup = job["k"], job["j"], job["dup"]
    in_set_order = bool(np.all(np.diff(k) >= 0))   # then a chunk's rows of the table are one slice
    for m, alg in enumerate(p["algorithms"]):
        inp, fprm, noise = _inputs_of(alg, (inp0, fprm0, noise0, done))
        ch = None if alg in joint or alg in done else _chunks(exp, p, alg, inp, fprm, noise)
        if ch is None:   # one piece: the whole recording
            res = joint.get(alg) or done.pop(alg, None) or _estimate(exp, p, alg, inp, fprm, noise)
            res.validate(inp)
            _check_result(w_result, alg, inp, len(res.t), res.extras, res.smoothed, part, noise)
            out.add(alg, inp, res, (0, len(k)), k, j, dup)
            out.flush(m, 0)
            continue
        cuts = ch.cuts(CHUNK_SETS) if in_set_order else [(0, inp.n_sets)]
        n_est = 0
        with ArrayShelf(st.folder(key) / f".chunks.{m}") as keep:   # a smoother's forward pass, per chunk
            for c, lo, hi, res in ch.results(cuts, keep):   # time chunks, the filter's state carried (EkfChunks)
                inp_c = inp if len(cuts) == 1 else inp.rows(lo, hi)
                res.validate(inp_c)
                a, b = np.searchsorted(k, [lo, hi]) if len(cuts) > 1 else (0, len(k))
                out.add(alg, inp_c, res, (int(a), int(b)), k[a:b] - lo, j[a:b], dup[a:b])
                out.flush(m, c)
                n_est += len(res.t)
        _check_result(w_result, alg, inp, n_est, ch.extras(), ch.smooth, part, noise)
    bound = _pcrlb_piece(w_bound, exp, inp0, p, {} if truths is None else truths, st, key)
    st.write_table(key, "tuning", parquet.to_table({f.name: tune_rows.get(f.name, []) for f in TUNING}, TUNING))
    st.save_arrays(key, {f"anchor_est.{alg}": est for alg, est in out.anchor_est.items()})
    doc = {"tag": inp0.tag, "summary": part, "bound": bound, "counts": out.counts, "tracks": out.tracks,
           "warnings": [w_setup.list, w_result.list, w_bound.list], "anchor_est": sorted(out.anchor_est)}
    st.commit(key, doc)
    return doc


def _assemble(ctx: StageContext, exp: Experiment, p: dict, store, parts: list[tuple[str, dict]], inputs, summary):
    """The stage's outputs from its partitions, in tag order, warnings in the stage's order
    (every tag's set-up, then every result's, then the bound's); ``inputs``: the tags' inputs
    (:class:`TagInputs`), for their shared anchor columns."""
    for i in (0, 1):
        for _, d in parts:
            for m in d["warnings"][i]:
                ctx.warn(m)
    counts: dict[str, dict[str, int]] = {}
    for _, d in parts:
        summary["tags"].append(d["tag"])
        for sec in ("estimates", "noise", "tuning", "self_calibration"):
            summary[sec].update(d["summary"][sec])
        for alg, c in d["counts"].items():
            total = counts.setdefault(alg, {})
            for s_, n in c.items():
                total[s_] = total.get(s_, 0) + n
    ext = _Outputs.external_piece()
    ext_tracks = [_add_external(exp, e, ext, summary) for e in p["external"]]
    summary["external"] = [e["name"] for e in p["external"]]
    for name, schema in (("trajectory", TRAJECTORY), ("ranges_used", RANGES_USED), ("tuning", TUNING)):
        with ctx.table_writer(name, schema, name) as w:
            for key, d in parts:   # row groups of about TableWriter.ROW_GROUP rows, ending inside a tag if
                # it is longer: a building-day tag's 6.9 M rows of ranges_used are not held as one row group
                pieces = [name] if name == "tuning" else [f"{name}.{pc}" for tr in d["tracks"] for pc in tr[3]]
                for piece in pieces:
                    w.add(store.read_table(key, piece))
            if name == "trajectory" and ext_tracks:
                w.add(ext.trajectory_table())
    anchor_est = {alg: store.load_array(key, f"anchor_est.{alg}") for key, d in parts for alg in d["anchor_est"]}
    _write_anchors(ctx, exp, inputs, anchor_est)
    for _, d in parts:
        for m in d["warnings"][2]:
            ctx.warn(m)
    bound = {k: v for _, d in parts for k, v in (d["bound"] or {}).items()}
    if bound:
        with ctx.table_writer("pcrlb", PCRLB, "pcrlb") as w:
            for key, d in parts:
                if d["bound"]:
                    w.add(store.read_table(key, "pcrlb"))
        summary["pcrlb_rmse_m"] = bound
    _write_mcap(ctx, store, parts, inputs.anchor_ids, inputs.anchors, anchor_est, ext_tracks, p["path_max_poses"])
    summary["range_status"] = counts


def _tag_setup(ctx: StageContext, exp: Experiment, p: dict, inp, summary: dict, tune_rows: dict):
    """One tag: identify its noise (unless the user fixed it); self-calibrate its ranges
    (:func:`_self_calibration`) and identify the noise again on the corrected ranges; then the
    tuning grid when asked. -> (the input every estimator gets: ranges corrected, the
    identified sigma; the filter parameters; the NoiseEstimate or None; results computed here
    that an estimator of the list reuses, by algorithm)."""
    raw = inp
    first = _Collect()
    inp, fprm, noise = _identified(first, exp, p, raw, summary)
    done: dict[str, Any] = {}
    cal = _self_calibration(ctx, exp, p, inp, fprm, noise) if p["self_calibrate"] else None
    if cal is None:
        for m in first.list:
            ctx.warn(m)
    else:
        corrected, record, res = cal
        summary["self_calibration"][raw.tag] = record
        if res is not None:
            done["batch-selfcal"] = res
        if any(api.info(a).raw_ranges for a in p["algorithms"]):
            done[UNCORRECTED] = (inp, fprm, noise)
        inp, fprm, noise = _identified(ctx, exp, p, corrected(raw), summary)
    if noise is not None and p["identify_sigma"] and any(_normal_form(a) for a in p["algorithms"]):
        from uwbloc.core.estimators.noise import with_set_time_r_factor  # lazy: the numba kernels, as identify_noise

        noise = with_set_time_r_factor(noise, inp, p["filter"])   # the normal form's own R, on the noise used
        summary["noise"][inp.tag] = noise.summary()
    if p["tune"] != "off":
        _tune(exp, p, inp, fprm, summary, tune_rows)
    return inp, fprm, noise, done


UNCORRECTED = "uncorrected"   # key of a set-up's results: the input before the self-calibration (raw_ranges)


def _normal_form(alg: str) -> bool:
    """Whether ``alg`` is a normal-form EKF variant (its ranges of a set taken at the set's time)."""
    return _VARIANTS.get(alg, ("",))[0] == "normal"


def _inputs_of(alg: str, setup: tuple) -> tuple:
    """(input, filter parameters, noise) that ``alg`` runs on, of one tag's set-up (:func:`_tag_setup`):
    the self-calibrated ones, or for an algorithm registered ``raw_ranges`` (selfloc) those before the
    correction (the ranges as apply wrote them, their noise identified)."""
    inp, fprm, noise, done = setup
    if UNCORRECTED in done and api.info(alg).raw_ranges:
        return done[UNCORRECTED]
    return inp, fprm, noise


def _identified(ctx, exp: Experiment, p: dict, inp, summary: dict):
    """The noise identification of one tag's input (what the stage identifies: ``identify_sigma``,
    ``identify_accel``) -> (the input with the identified sigma, the filter parameters, the
    NoiseEstimate or None)."""
    from uwbloc.core.estimators.noise import identify_noise  # lazy: the numba kernels (~0.2 s): score and report import this module

    fprm = dict(p["filter"])
    noise = None
    if p["identify_sigma"] or p["identify_accel"]:
        noise = identify_noise(inp, fprm, sigma=p["identify_sigma"], accel=p["identify_accel"])
        if noise is None:
            ctx.warn(f"{inp.tag}: noise identification impossible (the filter cannot be started): "
                     "the configured noise is used")
            summary["noise"].pop(inp.tag, None)
        else:
            inp = noise.apply(inp)
            if p["identify_accel"]:
                fprm["accel_sigma"] = noise.accel_sigma
            summary["noise"][inp.tag] = noise.summary()
            _noise_warnings(ctx, exp, p, inp.tag, noise)
    return inp, fprm, noise


# self-calibration (``[localize] self_calibrate``): batch-selfcal on at most a tag's first this many valid
# ranges, so that its cost per tag is bounded whatever the recording's length (a building-day tag's 5.8 M);
# a tag within it is solved whole, and batch-selfcal's estimate is that solve (so with batch-selfcal in the
# list, the default, it costs nothing more). A prefix's offsets and scales hold only for the distances it
# saw: on LIAS mid (about 1/3 of each tag in the noise identification's 20 000-range prefix) they took the
# filters from 0.048 to 0.118 m
SELFCAL_MAX_RANGES = 200_000
# a corrected range that the correction would take to zero or below stays a range, at this distance (the tag
# at the anchor): the estimators and the bound see the same ranges as without the correction
SELFCAL_MIN_RANGE_M = 1e-3


def self_corrected(raw, bias: np.ndarray, scale: np.ndarray):
    """``raw`` with each anchor's ranges corrected by an estimated offset and scale
    (batch.corrected_ranges); a range that would go to zero or below stays a range, at
    ``SELFCAL_MIN_RANGE_M``."""
    from uwbloc.core.estimators.batch import corrected_ranges  # lazy: scipy's sparse solver (batch), only when self-calibrating

    out = corrected_ranges(raw, bias, scale)
    return replace(out, d=np.where(raw.valid(), np.maximum(out.d, SELFCAL_MIN_RANGE_M), out.d))


def _self_calibration(ctx, exp: Experiment, p: dict, inp, fprm: dict, noise):
    """Each anchor's range offset and scale, estimated from the tag's own ranges by batch-selfcal
    (the whole tag when it has at most ``SELFCAL_MAX_RANGES`` valid ranges, else its first that
    many), for every estimator of the list.

    Why: without a calibration, or with one made at other distances, the ranges carry per-anchor
    offsets and scale errors (the thesis' nodes: up to 0.7 m and 5 %), and a filter, which has no
    state for them, turns them into metres of position error (the 150 m square: 5-8 m), and the
    noise identification into sigmas ten times the noise. batch-selfcal estimates them jointly
    with the trajectory, its prior chosen by the evidence (so a good calibration's residual is
    left alone, a missing one is estimated). The filters then run on the corrected ranges: causal
    in the trajectory, while the offsets and scales come from the recording, as a calibration
    stage's would. -> (a function of the raw input giving the corrected one, the summary record,
    batch-selfcal's result when it is the whole tag's solve of the list's algorithm), or None when
    the solve failed (a warning) or nothing in the list would use it."""
    from uwbloc.core.estimators import noise as noise_mod  # lazy: the numba kernels (~0.2 s): score and report import this module

    if all(a == "batch-selfcal" or api.info(a).raw_ranges for a in p["algorithms"]) or not inp.valid().any():
        return None
    work = noise_mod.first_ranges(inp, SELFCAL_MAX_RANGES)
    whole = work.n_sets == inp.n_sets
    try:
        res = api.get_algorithm("batch-selfcal")(work, _algorithm_params(p, "batch-selfcal", fprm, noise))
    except np.linalg.LinAlgError as e:
        ctx.warn(f"{inp.tag}: self-calibration (batch-selfcal) failed numerically ({e}): the ranges are used as "
                 "they are")
        return None
    except ValueError as e:
        raise ConfigError(exp.config_path, "localize.batch-selfcal", "valid parameters", str(e)) from None
    ex, ids = res.extras, list(inp.anchor_ids)
    if not len(res.t):   # not started (no set fixes a position): batch-selfcal's own run says so
        return None
    bias = np.array([ex.get("anchor_bias_m", {}).get(a, 0.0) for a in ids], float)
    scale = np.array([ex.get("anchor_scale", {}).get(a, 0.0) for a in ids], float)
    record = {"method": "batch-selfcal", "sets": int(work.n_sets), "whole_tag": bool(whole),
              "converged": bool(ex.get("converged", False)),
              "anchor_bias_m": ex.get("anchor_bias_m", {}), "anchor_bias_std_m": ex.get("anchor_bias_std_m", {}),
              "anchor_scale": ex.get("anchor_scale", {}), "anchor_scale_std": ex.get("anchor_scale_std", {})}
    reuse = whole and "batch-selfcal" in p["algorithms"]
    return partial(self_corrected, bias=bias, scale=scale), record, (res if reuse else None)


def _noise_warnings(ctx: StageContext, exp: Experiment, p: dict, tag: str, noise) -> None:
    """The calibration cross-check and what the identification could not settle."""
    if not noise.converged:
        ctx.warn(f"{tag}: noise identification stopped after {noise.iterations} iterations without converging")
    if noise.capped is not None and noise.capped.any():
        from uwbloc.core.estimators.noise import SIGMA_RATIO_MAX  # lazy: the numba kernels, as identify_noise above

        held = ", ".join(a for a, c in zip(noise.anchor_ids, noise.capped) if c)
        ctx.warn(f"{tag}: the range sigma of {held} was held at {SIGMA_RATIO_MAX:g} times the least noisy "
                 "anchor's: their ranges disagree with the others' by more than noise (an uncalibrated bias, a "
                 "wrong anchor position?); a calibration ([apply] calibration) or checked anchors remove the cause")
    cal = isinstance(exp.data.get("apply"), dict) and exp.data["apply"].get("calibration")
    for j, a in enumerate(noise.anchor_ids):
        sc = noise.scale[j]
        if cal and p["identify_sigma"] and np.isfinite(sc) and not 0.5 <= sc <= 2.0:
            ctx.warn(f"{tag}/{a}: this run's ranges show {sc:.2f} times the calibration's range sigma "
                     f"(identified {noise.sigma_m[j]:.4f} m): the run's value is used")


def _tune(exp: Experiment, p: dict, inp, fprm: dict, summary: dict, tune_rows: dict) -> None:
    """The Q/R grid (thesis 7.2) around the current parameters; its best point is applied."""
    from uwbloc.core.estimators import tuning  # lazy: the numba kernels (~0.2 s): score and report import this module

    crit = p["tune"]
    truth = truth_positions(exp, inp.t_set, inp.dimension, inp.tag) if crit == "rmse" else None
    tr = tuning.tune_grid(inp, fprm, p["q_factors"], p["r_factors"], crit, truth)
    if tr is None:
        return
    for row in tr.rows():
        for c, v in (("algorithm", "ekf-normal"), ("tag", inp.tag), ("criterion", tr.criterion), *row.items()):
            tune_rows.setdefault(c, []).append(None if isinstance(v, float) and not np.isfinite(v) else v)
    b = tr.rows()[tr.best]
    fprm["q_factor"] = fprm.get("q_factor", 1.0) * b["q_factor"]
    fprm["r_factor"] = fprm.get("r_factor", 1.0) * b["r_factor"]
    summary["tuning"][inp.tag] = {"criterion": tr.criterion, "best_q_factor": b["q_factor"],
                                  "best_r_factor": b["r_factor"], "applied": True}


def _algorithm_params(p: dict, alg: str, fprm: dict, noise) -> dict:
    """The parameters of one algorithm: the common ones it declares (api registry), the
    identified process noise in its own motion model, then its ``[localize.<alg>]`` table."""
    inf = api.info(alg)
    own = p["per_algorithm"].get(alg, {})
    if inf.params == "filter":
        prm = dict(fprm)
        # the normal form's own R level (noise.set_time_r_factor), unless its table writes r_factor
        if noise is not None and noise.set_time_r_factor is not None and "r_factor" not in own and _normal_form(alg):
            prm["r_factor"] = prm.get("r_factor", 1.0) * noise.set_time_r_factor
    else:
        prm = {k: fprm[k] for k in inf.params if k in fprm}
        if noise is not None and p["identify_accel"] and "accel_sigma" in inf.params:
            prm["accel_sigma"] = noise.accel_sigma_continuous   # a continuous-WNA prior (batch)
        # whether the noise handed in was identified (batch-selfcal identifies it again under its
        # offsets and scales), unless the algorithm's own table writes that noise
        for k, part, written in (("identify_sigma", "sigma", "r_factor"), ("identify_accel", "accel", "accel_sigma")):
            if k in inf.params:
                prm[k] = bool(noise is not None and p[k] and part in noise.identified and written not in own)
        if "calibrated" in inf.params:   # whether [apply] applied a calibration (batch-selfcal: its common parts)
            prm["calibrated"] = p["calibrated"]
    prm.update(own)
    return prm


def _estimate(exp: Experiment, p: dict, alg: str, inp, fprm: dict, noise):
    try:
        return api.get_algorithm(alg)(inp, _algorithm_params(p, alg, fprm, noise))
    except np.linalg.LinAlgError as e:   # a ValueError too, but not the user's parameters
        raise UwblocError(f"{exp.root}: localize: {alg} failed numerically on tag {inp.tag} ({e}): "
                          "leave it out with --algorithm / [localize] algorithms, and please report it") from e
    except ValueError as e:
        raise ConfigError(exp.config_path, f"localize.{alg}", "valid parameters", str(e)) from None


def _chunks(exp: Experiment, p: dict, alg: str, inp, fprm: dict, noise):
    """The algorithm's runner over time chunks (registered ``chunks``: the causal EKF family,
    :class:`uwbloc.core.estimators.filtering.EkfChunks`), or None (the whole recording at once)."""
    make = api.info(alg).chunks
    if make is None:
        return None
    try:
        return make(inp, _algorithm_params(p, alg, fprm, noise))
    except ValueError as e:
        raise ConfigError(exp.config_path, f"localize.{alg}", "valid parameters", str(e)) from None


def _run_joint(exp: Experiment, p: dict, setups: list[tuple]) -> dict:
    """Multi-tag algorithms (registered ``multi_tag``, e.g. rigid-rts, selfloc): one call with
    every tag's input (its set-up, :func:`_tag_setup`; and the lever arms where declared);
    their per-tag results by (alg, tag)."""
    joint: dict[tuple[str, str], Any] = {}
    for alg in p["algorithms"]:
        inf = api.info(alg)
        if not inf.multi_tag:
            continue
        inputs = [_inputs_of(alg, su)[0] for su in setups]
        prm = _algorithm_params(p, alg, _inputs_of(alg, setups[0])[1], None)
        if "lever_arms" in inf.extra_params:
            prm["lever_arms"] = {t.id: list(t.lever_arm) for t in exp.tags}
        try:
            for r in inf.fn(inputs, prm):
                joint[(alg, r.tag)] = r
        except ValueError as e:
            raise ConfigError(exp.config_path, f"localize.{alg}", "valid parameters", str(e)) from None
    return joint


def _check_result(ctx: StageContext, alg: str, inp, n: int, extras: dict, smoothed: bool, summary: dict,
                  noise=None) -> None:
    """Summary figures of one result (``n`` estimates, its ``extras``), and the warnings a user
    must see (no estimate, a solver that did not converge, a filter whose NIS is outside its
    chi-square interval, with its likely cause: a low NIS after the identification inflated R
    for correlated range errors is that inflation, not a written value)."""
    ex = {kk: v for kk, v in extras.items()
          if _json_scalar(v) or (isinstance(v, dict) and all(_json_scalar(vv) for vv in v.values()))}
    summary["estimates"][f"{alg}/{inp.tag}"] = {"n": n, "bound": api.info(alg).bound, **ex}
    if extras.get("converged") is False:
        ctx.warn(f"{alg}/{inp.tag}: the solver stopped after {extras.get('iterations')} iterations "
                 "without converging (raise max_iters; the estimate is the last iterate)")
    if n == 0:
        ctx.warn(f"{alg}/{inp.tag}: no estimate (the filter could not be initialised: no set or window of "
                 f"ranges fixes a position with {inp.dimension + 1} or more anchors)")
    nis, lo, hi = (extras.get(k) for k in ("mean_nis_per_dof", "nis_interval_lo", "nis_interval_hi"))
    if nis is not None and lo is not None and not (lo <= nis <= hi) and not smoothed:
        cause = (_low_nis_cause(noise) if nis < lo else "the noise is under-stated or the ranges hold outliers (NLOS): R or Q too "
                 "small, or non-Gaussian errors (a robust variant copes with them)")
        ctx.warn(f"{alg}/{inp.tag}: NIS per dof {nis:.3f} outside its 95 % interval [{lo:.3f}, {hi:.3f}]: {cause}")


def _low_nis_cause(noise) -> str:
    """Why a filter's NIS is below its interval: R inflated for correlated range errors by the
    identification (noise.py: the AR(1) factor (1 + rho) / (1 - rho), so that a slowly varying
    error is not taken as independent information at every range), or an over-stated written
    noise."""
    vif = None if noise is None or noise.inflation is None else np.asarray(noise.inflation, float)
    if vif is not None and np.any(np.nan_to_num(vif, nan=1.0) > 1.0):
        hit = [f"{a} (rho {noise.rho[j]:.2f})" for j, a in enumerate(noise.anchor_ids)
               if np.isfinite(vif[j]) and vif[j] > 1.0]
        return ("expected here: the range errors are correlated over time (lag-one autocorrelation of the "
                f"innovations: {', '.join(hit)}), so the identified R is inflated for them and the NIS, which "
                "measures the white part, is low by design (docs/localization.md, noise identification)")
    return "the noise is over-stated (R or Q too large: a written sigma_m, r_factor or accel_sigma?)"


def _add_external(exp: Experiment, e: dict, out: "_Outputs", summary: dict):
    """One [[localize.external]] trajectory (published estimates): scored like ours."""
    t_e, pos_e, n_rej = _read_external(exp, e)
    summary["estimates"][f"{e['name']}/{e['tag']}"] = {"n": len(t_e), "external": True, "file": e["file"],
                                                       "rejected_lines": n_rej}
    out.add_external(e["name"], e["tag"], t_e, pos_e)
    return e["name"], e["tag"], t_e, pos_e


class _Outputs:
    """The trajectory, ranges_used and anchors tables as they fill up (table builders next to
    their schemas in uwbloc.schemas.trajectory)."""

    _TRAJ_COLS = (("x", "pos", 0), ("y", "pos", 1), ("z", "pos", 2), ("vx", "vel", 0), ("vy", "vel", 1),
                  ("vz", "vel", 2))
    _COV_COLS = (("cov_xx", "cov_pos", 0, 0), ("cov_xy", "cov_pos", 0, 1), ("cov_xz", "cov_pos", 0, 2),
                 ("cov_yy", "cov_pos", 1, 1), ("cov_yz", "cov_pos", 1, 2), ("cov_zz", "cov_pos", 2, 2),
                 ("cov_vxvx", "cov_vel", 0, 0), ("cov_vyvy", "cov_vel", 1, 1), ("cov_vzvz", "cov_vel", 2, 2))

    def __init__(self, rows: TagRows | None, store=None, key: str = ""):
        self.store, self.key, self.rows = store, key, rows
        self.anchor_est: dict[str, np.ndarray] = {}
        self._tracks: dict[int, list] = {}    # algorithm number -> [algorithm, estimates, first time, {chunk: piece}]
        self._counts: dict[tuple[int, int], tuple[str, Counter]] = {}   # (algorithm, chunk) -> its ranges' statuses
        self.new_piece()

    def new_piece(self) -> None:
        """Start a piece: the rows of its tables, its results' arrays."""
        self.traj: dict[str, list] = {f.name: [] for f in TRAJECTORY}
        self.used: dict[str, list] = {f.name: [] for f in RANGES_USED}
        self.results: list[tuple[str, Any, Any]] = []
        self.piece_counts: Counter = Counter()

    def flush(self, m: int, c: int) -> None:
        """The piece (algorithm number m, time chunk c: one result) into the tag's partition:
        its trajectory and ranges_used rows and what the MCAP needs of it (chunks in any order:
        a smoother's come last first)."""
        name = f"{m}.{c}"
        self.store.write_table(self.key, f"trajectory.{name}", self.trajectory_table())
        self.store.write_table(self.key, f"ranges_used.{name}", self.ranges_used_table())
        (alg, n, t0), arrays = self.piece_arrays()
        self.store.save_arrays(self.key, {f"{name}.{a}": v for a, v in arrays.items()})
        tr = self._tracks.setdefault(m, [alg, 0, None, {}])
        tr[1] += n
        tr[2] = t0 if tr[2] is None else (tr[2] if t0 is None else min(tr[2], t0))
        tr[3][c] = name
        self._counts[(m, c)] = (alg, self.piece_counts)
        self.new_piece()

    @property
    def tracks(self) -> list[list]:
        """[algorithm, estimates, first time, its pieces in time order] per algorithm, in order."""
        return [[a, n, t0, [p[c] for c in sorted(p)]] for a, n, t0, p in (self._tracks[m] for m in sorted(self._tracks))]

    @property
    def counts(self) -> dict[str, dict[str, int]]:
        """Per algorithm, its ranges' statuses counted, in the order the table has them."""
        out: dict[str, dict[str, int]] = {}
        for key in sorted(self._counts):
            alg, cnt = self._counts[key]
            total = out.setdefault(alg, {})
            for s_, n in cnt.items():
                total[s_] = total.get(s_, 0) + n
        return out

    @classmethod
    def external_piece(cls) -> "_Outputs":
        return cls(None)

    def add(self, alg: str, inp, res, rows: tuple[int, int], k, j, dup) -> None:
        """One result; ``rows``: the tag's rows (lo, hi) it covers, ``k``, ``j``, ``dup`` theirs."""
        self.results.append((alg, inp, res))
        self._add_track(alg, inp.tag, inp.set_index[res.set_row].tolist(), res.t, res.pos, res)
        self._add_ranges(alg, inp, res, self.rows.slice(*rows), k, j, dup)
        if res.anchors_est is not None:
            self.anchor_est[alg] = np.asarray(res.anchors_est, float)

    def add_external(self, name: str, tag: str, t, pos) -> None:
        self._add_track(name, tag, [-1] * len(t), t, pos, None)

    def _add_track(self, alg, tag, set_index, t, pos, res) -> None:
        """One estimator's track: float columns as arrays (NaN and inf become nulls at write)."""
        T, m = self.traj, len(t)
        nan = np.full(m, np.nan)
        T["algorithm"] += [alg] * m
        T["tag"] += [tag] * m
        T["set_index"].append(np.asarray(set_index, np.int64).reshape(m))
        T["t"].append(np.asarray(t, float).reshape(m))
        vel = res.vel if res is not None else None
        for c, src, i in self._TRAJ_COLS:
            a = (pos if src == "pos" else vel)
            T[c].append(nan if a is None else np.asarray(a, float)[:, i])
        for c, src, a_, b_ in self._COV_COLS:
            T[c].append(nan if res is None else np.asarray(getattr(res, src), float)[:, a_, b_])
        T["nis"].append(nan if res is None else np.asarray(res.nis, float))
        for c in ("nis_dof", "n_used", "n_rejected"):
            T[c].append(np.zeros(m, np.int64) if res is None else np.asarray(getattr(res, c), np.int64))
        T["smoothed"] += [bool(res.smoothed) if res is not None else False] * m

    def _add_ranges(self, alg, inp, res, rows: dict, k, j, dup) -> None:
        """Per input row (``rows``: their columns, :meth:`TagRows.slice`): the status of (k, j);
        rows invalid upstream keep their reason."""
        U = self.used
        st = res.status[k, j]
        reason_codes = res.reasons()[k, j]
        names = _STATUS_BY_CODE[st]
        bad = ~rows["valid"] | ~np.isfinite(rows["d"])
        names[bad] = "missing"
        rin = self.rows.reason_v[rows["reason"]]
        rs = np.where(bad, np.where(rin != None, rin, "missing_or_invalid"), reason_codes)  # noqa: E711
        names[dup & ~bad] = "not_processed"
        rs[dup & ~bad] = "duplicate_range"
        n = len(k)
        U["algorithm"] += [alg] * n
        U["tag"] += [inp.tag] * n
        U["set_index"].append(rows["set_index"])
        U["node"] += self.rows.node_v[rows["node"]].tolist()
        for c, a in (("t_node", "t_node"), ("distance_m", "d"), ("sigma_m", "sigma")):
            U[c].append(rows[a])
        status_list = names.tolist()
        U["status"] += status_list
        self.piece_counts.update(status_list)   # in first-seen order, as the table has them
        U["used"] += (names == "used").tolist()
        U["reason"] += [None if r is None else str(r) for r in rs]
        U["innovation_m"].append(np.where(~bad & ~dup, res.innovation[k, j], np.nan))
        U["weight"].append(res.weight[k, j] if res.weight is not None else np.full(n, np.nan))

    def trajectory_table(self) -> pa.Table:
        # the position, velocity, covariance and NIS columns: NaN and inf are written as nulls (not t)
        traj = parquet.columns(self.traj, [c[0] for c in self._TRAJ_COLS + self._COV_COLS] + ["nis"])
        return parquet.to_table(traj, TRAJECTORY)

    def ranges_used_table(self) -> pa.Table:
        used = parquet.columns(self.used, ["t_node", "distance_m", "sigma_m", "innovation_m", "weight"])
        return parquet.to_table(used, RANGES_USED)

    def piece_arrays(self) -> tuple[tuple, dict[str, np.ndarray]]:
        """What the MCAP needs of the piece's result, as arrays: -> ((algorithm, estimates,
        first time), {name: array}) (partitions keep them; :func:`_write_mcap` reads them)."""
        (alg, inp, r), = self.results
        n = len(r.t)
        if not n:
            return (alg, 0, None), {}
        k = np.asarray(r.set_row, np.int64)
        tr = np.nansum(np.diagonal(r.cov_pos, axis1=1, axis2=2), axis=1)
        with np.errstate(invalid="ignore"):
            sig = np.where(np.isfinite(tr), np.sqrt(tr), np.nan)
        arrays = {name: np.asarray(a) for name, a in (
            ("t", r.t), ("pos", r.pos), ("set_index", inp.set_index[k]), ("nis", r.nis), ("nis_dof", r.nis_dof),
            ("n_used", r.n_used), ("n_rejected", r.n_rejected), ("innovation", r.innovation[k]),
            ("status", r.status[k]), ("sigma", sig))}
        return (alg, n, float(np.min(r.t))), arrays


def _write_anchors(ctx: StageContext, exp: Experiment, inp, anchor_est: dict) -> None:
    """anchors.parquet: the configured positions, plus each estimating algorithm's estimate."""
    ids, A, known = inp.anchor_ids, inp.anchors, inp.anchor_known
    D = exp.dimension
    an: dict[str, list] = {f.name: [] for f in ANCHORS}
    for alg, est in [("config", A)] + sorted(anchor_est.items()):
        for jj, aid in enumerate(ids):
            e = est[jj]
            err = float(np.linalg.norm((e - A[jj])[:D])) if alg != "config" and known[jj] and np.all(
                np.isfinite(e[:D])) and np.all(np.isfinite(A[jj, :D])) else None
            an["algorithm"].append(alg)
            an["node"].append(aid)
            for c, v in zip("xyz", e):
                an[c].append(float(v) if np.isfinite(v) else None)
            an["known"].append(bool(known[jj]))
            an["estimated"].append(alg != "config")
            an["error_m"].append(err)
    ctx.write_table("anchors", parquet.to_table(an, ANCHORS), ANCHORS, "anchors")


def _pcrlb_piece(w, exp: Experiment, inp, p: dict, truths: dict, st, key: str) -> dict:
    """Simulated experiments: the bound of each estimator kind per set along the tag's true
    path (``filter``: causal PCRLB; ``smoother``: fixed-interval bound), with the simulation's
    own process and noise (uwbloc.core.estimators.pcrlb.BoundChunks, in the filters' time
    chunks, the forward steps kept on disk for the backward pass); the tag's rows of the pcrlb
    table into its partition; -> {kind/tag: RMSE bound} ({}: no bound)."""
    from uwbloc.core.estimators import pcrlb  # lazy: the numba kernels (~0.2 s): score and report import this module

    sim = exp.data.get("simulation")
    if not isinstance(sim, dict) or exp.ground_truth is None:
        return {}
    f = exp.ground_truth.file_for(inp.tag)
    if f not in truths:   # one file at a time: a file of every tag stays, a tag's own goes with it (all
        truths.clear()    # kept, a 10^7-set slice's 100 truths held 1 GB by the last tag, growing with the log)
        truths[f] = _sim_truth(w, exp, sim, inp.tag)
    truth_at = truths[f]
    if truth_at is None:
        return {}
    with ArrayShelf(st.folder(key) / ".bound") as keep:
        bc = pcrlb.BoundChunks(inp, truth_at, sim, {"init_vel_sigma": p["filter"].get(
            "init_vel_sigma", DEFAULTS.init_vel_sigma)}, keep)
        traces = bc.traces(bc.cuts(CHUNK_SETS))
    n = inp.n_sets
    out = {f"{kind}/{inp.tag}": pcrlb.rmse_of_traces(tr) for kind, tr in traces.items()}
    cols = {"form": [np.repeat(np.array(list(traces), dtype=object), n)],
            "tag": [np.full(n * len(traces), inp.tag, object)], "set_index": [np.tile(inp.set_index, len(traces))],
            "t": [np.tile(inp.t_set, len(traces))], "bound_mse_m2": list(traces.values())}
    st.write_table(key, "pcrlb", parquet.to_table(parquet.columns(cols, ["bound_mse_m2"]), PCRLB))
    return out


def _sim_truth(w, exp: Experiment, sim: dict, tag: str):
    """The simulation's exact path of ``tag`` (pcrlb.truth_interpolator), or None with a warning."""
    from uwbloc.core.estimators import pcrlb  # lazy: the numba kernels (~0.2 s): score and report import this module

    try:
        gt = exp.ground_truth.for_tag(tag)
        truth = get_truth_reader(gt.format, f"{exp.config_path}: ")(gt, exp)
        if truth.vel is None:
            raise ValueError("the truth has no velocities (needed for the exact path)")
        off = 0.0 if isinstance(gt.clock_offset, str) else float(gt.clock_offset)
        D = exp.dimension
        return pcrlb.truth_interpolator(sim, np.asarray(truth.t, float) - off, np.asarray(truth.pos, float)[:, :D],
                                        np.asarray(truth.vel, float)[:, :D])
    except Exception as e:  # noqa: BLE001 - reported, not fatal
        w.warn(f"PCRLB: cannot read the simulation's truth of {tag}: {type(e).__name__}: {e}")
        return None


def _write_mcap(ctx: StageContext, store, parts: list[tuple[str, dict]], ids, A, anchor_est, ext_tracks=(),
                path_max: int = PATH_MAX_POSES) -> None:
    """localize.mcap from the partitions' arrays, one tag at a time, in tag then algorithm order
    (each track's path message: at most ``path_max`` poses, evenly decimated)."""
    t_all = [t0 for _, d in parts for _, n, t0, _ in d["tracks"] if n]
    t0 = min(t_all) if t_all else 0.0
    names = sorted({tr[0] for _, d in parts for tr in d["tracks"]} | {x[0] for x in ext_tracks})
    with ctx.recording("localize", {"algorithms": ",".join(names)}) as rec:
        tn0 = to_ns(t0)
        conf = [(aid, *map(float, np.nan_to_num(A[j]))) for j, aid in enumerate(ids) if np.all(np.isfinite(A[j, :2]))]
        rec.write("/localize/anchors", "foxglove.SceneUpdate", tn0, anchor_scene(tn0, conf))
        for alg, est in sorted(anchor_est.items()):
            pts = [(aid, *map(float, np.nan_to_num(est[j]))) for j, aid in enumerate(ids) if np.all(np.isfinite(est[j, :2]))]
            rec.write(f"/localize/{alg}/anchors", "foxglove.SceneUpdate", tn0,
                      anchor_scene(tn0, pts, rgba=(0.1, 0.4, 0.9, 1.0), prefix=f"{alg}/anchor"))
        for key, d in parts:
            for alg, n, _, pieces in d["tracks"]:
                if n:
                    _track_messages(rec, alg, d["tag"], ids, (
                        {x: store.load_array(key, f"{pc}.{x}") for x in _TRACK_ARRAYS}
                        for pc in pieces if store.has_array(key, f"{pc}.t")), menc.decimate(n, path_max))
        for name, tag, t_e, pos_e in ext_tracks:  # [[localize.external]]: poses and path, no innovations
            if not len(t_e):
                continue
            base = f"/localize/{name}/{tag}"
            t_ns = menc.ns(t_e)
            ts = menc.times(t_ns)
            pose_texts = menc.poses(pos_e)
            rec.write_many(t_ns.tolist(), (f"{base}/pose", "foxglove.PoseInFrame", menc.pose_in_frame(ts, pose_texts)))
            path = [pose_texts[i] for i in menc.decimate(len(pose_texts), path_max).tolist()]
            rec.write(f"{base}/path", "foxglove.PosesInFrame", int(t_ns[-1]), menc.poses_in_frame(ts[-1], path))


_TRACK_ARRAYS = ("t", "pos", "set_index", "nis", "nis_dof", "n_used", "n_rejected", "innovation", "status", "sigma")


def _track_messages(rec, alg: str, tag: str, ids, pieces, path_keep: np.ndarray) -> None:
    """One estimator's track: pose and innovation per estimate, a time chunk's arrays (``pieces``:
    dicts of arrays, in time order) at a time, then the path at its end (pre-encoded,
    uwbloc.io.mcap_encode) with the poses ``path_keep`` (sorted indices into the track) only:
    the same messages as from the whole track's arrays."""
    base = f"/localize/{alg}/{tag}"
    pose_texts: list[str] = []
    off = 0   # the piece's first estimate in the track
    for a in pieces:
        t_ns = menc.ns(a["t"])
        ts = menc.times(t_ns)
        texts = menc.poses(a["pos"])
        inno = menc.innovations(ts, alg, tag, a["set_index"], a["nis"], a["nis_dof"], a["n_used"], a["n_rejected"],
                                ids, a["innovation"], a["status"], _STATUS_NAMES, a["sigma"])
        rec.write_many(t_ns.tolist(), (f"{base}/pose", "foxglove.PoseInFrame", menc.pose_in_frame(ts, texts)),
                       (f"{base}/innovation", "uwbloc.Innovation", inno))
        lo, hi = np.searchsorted(path_keep, [off, off + len(texts)])
        pose_texts += texts if hi - lo == len(texts) else [texts[i] for i in (path_keep[lo:hi] - off).tolist()]
        off += len(texts)
        t_last, ts_last = int(t_ns[-1]), ts[-1]
    rec.write(f"{base}/path", "foxglove.PosesInFrame", t_last, menc.poses_in_frame(ts_last, pose_texts))


def _table(s: dict) -> list[tuple[str, Any]]:
    rows: list[tuple[str, Any]] = [("algorithms", ", ".join(s.get("algorithms", [])))]
    for key, e in s.get("estimates", {}).items():
        rows.append((key, f"{e.get('n', 0)} estimates, {e.get('n_gated', 0)} gated, "
                          f"{e.get('n_downweighted', 0)} down-weighted, NIS/dof {e.get('mean_nis_per_dof')}"))
        pr = e.get("nuisance_prior")
        if isinstance(pr, dict) and pr.get("identified"):   # batch-selfcal: the prior the evidence chose
            rows.append((f"prior {key}", f"{pr['identified']} from the run ({pr.get('rounds')} rounds): offset "
                         f"{1e3 * pr.get('anchor_bias_sigma', float('nan')):.2f} mm, scale "
                         f"{1e6 * pr.get('anchor_scale_sigma', float('nan')):.1f} ppm (differential stds)"))
        nr, ns = e.get("noise_reidentified"), e.get("noise_sigma_m")
        if isinstance(nr, dict) and isinstance(ns, dict):   # batch-selfcal: the noise under its offsets and scales
            rows.append((f"noise {key}", f"{nr.get('identified')} identified again on the corrected ranges "
                         f"(solved again {nr.get('solves')}x): accel_sigma {nr.get('accel_sigma', float('nan')):.4f} "
                         "m/s^2, range sigma (m) " + ", ".join(f"{a} {v:.4f}" for a, v in ns.items())))
    for tag, nz in s.get("noise", {}).items():
        sig = ", ".join(f"{a} {v['sigma_m']:.4f}+-{v['sigma_se_m']:.4f}" for a, v in nz.get("anchors", {}).items()
                        if v.get("sigma_m") is not None)
        acc = nz.get("accel_sigma")
        rows.append((f"noise {tag}", f"identified ({', '.join(nz.get('identified', []))}; "
                                     f"{nz.get('iterations')} iterations): accel_sigma "
                                     + (f"{acc:.4f}" if acc is not None else "?") + " m/s^2"
                                     + (f", range sigma (m) {sig}" if "sigma" in nz.get("identified", []) else "")))
    for tag, sc in s.get("self_calibration", {}).items():
        b, s_ = sc.get("anchor_bias_m", {}), sc.get("anchor_scale", {})
        rows.append((f"self-calibration {tag}", f"{sc.get('method')} on {sc.get('sets')} sets"
                     + (" (the whole tag)" if sc.get("whole_tag") else " (the tag's first)") + ": offset (m), scale: "
                     + ", ".join(f"{a} {b[a]:+.3f} {s_.get(a, 0.0):+.4f}" for a in b)))
    for key, v in s.get("pcrlb_rmse_m", {}).items():
        rows.append((f"bound {key}", f"{v:.4f} m"))
    for tag, t in s.get("tuning", {}).items():
        rows.append((f"tuning {tag}", f"best q={t['best_q_factor']} r={t['best_r_factor']} ({t['criterion']})"
                     + (" applied" if t.get("applied") else "")))
    return rows


STAGE = register(Stage(
    name="localize", run=_run, help="Run the localization estimators (EKF normal/separated/robust, RTS, ...) per tag",
    kinds=("localization",), upstream=("apply",), inputs=_inputs, params=_params, table=_table,
    outputs=(Output("trajectory.parquet", "per (algorithm, tag, set): position, velocity, covariance, NIS"),
             Output("ranges_used.parquet", "every range once per algorithm: status, innovation, weight"),
             Output("anchors.parquet", "configured and estimated anchors"),
             Output("tuning.parquet", "the Q/R grid (empty unless tune is on)"),
             Output("localize.mcap", "poses, paths and anchors"),
             Output("pcrlb.parquet", "the Cramer-Rao bound per set (simulations)", always=False))))
