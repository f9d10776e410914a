"""Stage ``apply`` (localization): corrected distances and per-range sigma.

Reads ``trim/ranges.parquet`` (in pieces); writes ``apply/ranges.parquet`` = trim's columns +
``distance_raw_m`` (what trim had) + ``sigma_m``, with ``distance_m`` corrected.

``[apply]`` options:
- ``calibration = "../<calibration-experiment>"``: use that experiment's
  ``artifacts/calibrate/calibration.parquet``: per range the (tag, node) row, else the
  (``*``, node) row. A node without a valid model passes through uncorrected with the
  fallback ``sigma_m`` (a warning names it).
- no ``calibration``: pass-through, ``distance_m`` unchanged, ``sigma_m`` = ``[apply] sigma_m``.
- ``sigma_m`` (default 0.10 m): the fallback sigma.
- ``fallback_node``: a node whose model is used for nodes the calibration does not
  cover (same hardware; e.g. Hanyang's static runs calibrate anchor 12 only).
- ``min_valid_m`` (default 2.0, thesis ch. 5: the ranging is linear only beyond 2 m):
  corrected ranges below it become invalid with reason ``apply_below_min_valid``.
- ``sigma_source = "thesis" | "normal"`` (default thesis: the mean absolute deviation, as
  the thesis puts it in R; normal: the normal-consistent std ``sigma_normal_m``, ~1.5x).
- ``sigma_model = "calibrated" | "constant"`` (default calibrated: the model the calibration
  chose; constant: always the thesis' per-node constant).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow as pa

from uwbloc.config import Experiment
from uwbloc.core import calibration as cal
from uwbloc.errors import StageInputError
from uwbloc.io import parquet
from uwbloc.pipeline.base import Output, Stage, StageContext, register

REASON_BELOW = "apply_below_min_valid"


def _calib_dir(exp: Experiment) -> Path | None:
    s = exp.section("apply")
    c = s.str("calibration", None)
    if c is None:
        return None
    return exp.resolve(c).resolve()


def _params(exp: Experiment) -> dict:
    s = exp.section("apply")
    c = s.str("calibration", None)
    p = {"calibration": c, "sigma_m": s.float("sigma_m", 0.10, min=0.0, min_exclusive=True),
         "min_valid_m": s.float("min_valid_m", 2.0, min=0.0),
         "sigma_model": s.str("sigma_model", "calibrated", choices=("calibrated", "constant")),
         "fallback_node": s.str("fallback_node", None),
         "sigma_source": s.str("sigma_source", "thesis", choices=("thesis", "normal"))}
    s.check_unknown()
    return p


def _inputs(exp: Experiment) -> list[Path]:
    d = _calib_dir(exp)
    if d is None:
        return []
    return [d / "artifacts" / "calibrate" / "summary.json", d / "artifacts" / "calibrate" / "calibration.parquet"]


def apply_calibration(tags, nodes, d: np.ndarray, calib: pa.Table | None,
                      fallback_sigma: float, sigma_model: str = "calibrated", fallback_node: str | None = None,
                      sigma_source: str = "thesis"):
    """Corrected distances, sigmas, and the nodes that had no valid model: the core's
    :func:`uwbloc.core.calibration.apply_models` on a calibration table."""
    return cal.apply_models(tags, nodes, d, None if calib is None else calib.to_pydict(), fallback_sigma,
                            sigma_model, fallback_node, sigma_source)


def _run(ctx: StageContext) -> dict:
    """Streams trim's table piece by piece (every range is corrected on its own): the stage's
    memory is one piece's plus the summary's running figures (:class:`_Stats`)."""
    p = ctx.params
    calib = _read_calibration(ctx)
    schema = applied_schema(parquet.read_schema(ctx.input_path("trim", "ranges.parquet")))
    st = _Stats()
    with ctx.table_writer("ranges", schema, "applied") as w:
        for table in ctx.iter_table("trim", "ranges", rows=PIECE_ROWS):
            n = table.num_rows
            d = table.column("distance_m").to_numpy(zero_copy_only=False).astype(float) if n else np.empty(0)
            corrected, sigma, missing = apply_calibration(table.column("tag"), table.column("node"), d, calib,
                                                         p["sigma_m"], p["sigma_model"], p["fallback_node"],
                                                         p["sigma_source"])
            valid = np.asarray(table.column("valid").to_numpy(zero_copy_only=False), dtype=bool) if n else np.zeros(0, bool)
            with np.errstate(invalid="ignore"):
                below = valid & (corrected < p["min_valid_m"])
            valid = valid & ~below
            out, reason = _applied_table(table, valid, below, corrected, d, sigma)
            w.add(out)
            st.add(out, valid, below, corrected, d, sigma, missing, reason)
    if st.missing:
        ctx.warn(f"no valid calibration for node(s) {', '.join(sorted(st.missing))}: passed through uncorrected "
                 f"with sigma {p['sigma_m']} m")
    return st.summary(p)


PIECE_ROWS = 1 << 20   # rows per piece of trim's table


class _Stats:
    """The summary's figures, piece by piece, in memory that does not grow with the recording:
    counts; the valid ranges' correction sums (over all and per node); and per node each
    distinct sigma with its count, so the median is exactly that of the whole column."""

    def __init__(self):
        self.rows = self.valid_out = self.below = 0
        self.missing: set[str] = set()
        self.delta = _Mean()
        self.per_node: dict[str, tuple[_Mean, dict]] = {}
        self.rejected: dict[str, int] = {}

    def add(self, table: pa.Table, valid, below, corrected, d, sigma, missing, reason) -> None:
        import pyarrow.compute as pc  # lazy: 0.09 s of every command's start-up
        self.rows += table.num_rows
        self.valid_out += int(valid.sum())
        self.below += int(below.sum())
        self.missing |= set(missing)
        self.delta.add(corrected[valid] - d[valid])
        nc, nn = cal._factorize(table.column("node"))
        for code, nd in enumerate(nn):
            m = valid & (nc == code)
            if m.any():
                corr, sig = self.per_node.setdefault(nd, (_Mean(), {}))
                corr.add(corrected[m] - d[m])
                for v, c in zip(*(x.tolist() for x in np.unique(sigma[m], return_counts=True))):
                    sig[v] = sig.get(v, 0) + c
        for x in pc.value_counts(reason.drop_null()).to_pylist():
            self.rejected[x["values"]] = self.rejected.get(x["values"], 0) + x["counts"]

    def summary(self, p: dict) -> dict:
        per_node = {}
        for nd, (corr, sig) in sorted(self.per_node.items()):
            per_node[nd] = {"n_valid": corr.n, "mean_correction_m": round(corr.mean(), 4),
                            "sigma_m": round(_median_of_counts(sig), 4)}
        return {"calibration": p["calibration"], "rows": self.rows, "valid_out": self.valid_out,
                "below_min_valid": self.below, "uncalibrated_nodes": sorted(self.missing),
                "mean_correction_m": round(self.delta.mean(), 4) if self.delta.n else None,
                "per_node": per_node, "rejected": self.rejected}


class _Mean:
    """A mean over pieces: each piece's sum (``np.sum``), the sums added with ``math.fsum``; it
    may differ from ``np.mean`` of the whole column in the last bits (the summary rounds to
    0.1 mm)."""

    def __init__(self):
        self.parts: list[float] = []
        self.n = 0

    def add(self, x: np.ndarray) -> None:
        if x.size:
            self.parts.append(float(np.sum(x)))
            self.n += int(x.size)

    def mean(self) -> float:
        return math.fsum(self.parts) / self.n if self.n else float("nan")


def _median_of_counts(counts: dict[float, int]) -> float:
    """``np.median`` of the values each repeated its count of times, from the counts alone."""
    keys = sorted(counts)
    vals = np.array(keys, float)
    cum = np.cumsum([counts[v] for v in keys])
    n = int(cum[-1])
    lo = vals[int(np.searchsorted(cum, (n - 1) // 2, side="right"))]
    hi = vals[int(np.searchsorted(cum, n // 2, side="right"))]
    return float(lo) if lo == hi else float((lo + hi) / 2)


def _read_calibration(ctx: StageContext) -> pa.Table | None:
    """The ``[apply] calibration`` experiment's calibration.parquet (None: pass-through)."""
    cdir = _calib_dir(ctx.exp)
    if cdir is None:
        return None
    f = cdir / "artifacts" / "calibrate" / "calibration.parquet"
    if not f.exists():
        raise StageInputError(f"{ctx.exp.config_path}: [apply] calibration = {ctx.params['calibration']!r}: {f} does "
                              f"not exist (run 'uwbloc calibrate {cdir}' first)")
    return parquet.read_table(f)


def _applied_table(table: pa.Table, valid: np.ndarray, below: np.ndarray, corrected: np.ndarray, d: np.ndarray,
                   sigma: np.ndarray) -> tuple[pa.Table, pa.Array]:
    """trim's table with valid/reason/distance_m updated, distance_raw_m and sigma_m added;
    and the new reason column (as strings)."""
    import pyarrow.compute as pc  # lazy: 0.09 s of every command's start-up
    n = table.num_rows
    sch = table.schema.remove_metadata()
    rtype = sch.field("reason").type
    reason = table.column("reason").combine_chunks().cast(pa.string())
    if below.any():
        reason = pc.if_else(pa.array(below), pa.scalar(REASON_BELOW, pa.string()), reason)
    table = table.set_column(sch.get_field_index("valid"), sch.field("valid"), pa.array(valid))
    table = table.set_column(sch.get_field_index("reason"), sch.field("reason"),
                             reason.dictionary_encode().cast(rtype) if n else pa.array([], type=rtype))
    table = table.set_column(sch.get_field_index("distance_m"), sch.field("distance_m"), pa.array(corrected))
    table = table.append_column(pa.field("distance_raw_m", pa.float64(), nullable=True), pa.array(d))
    table = table.append_column(pa.field("sigma_m", pa.float64(), nullable=False), pa.array(sigma))
    return table, reason


def applied_schema(trim_schema: pa.Schema) -> pa.Schema:
    """Schema of apply/ranges.parquet for a given trim schema (RANGES or STAMPED)."""
    return (trim_schema.remove_metadata()
            .append(pa.field("distance_raw_m", pa.float64(), nullable=True))
            .append(pa.field("sigma_m", pa.float64(), nullable=False)))


register(Stage(
    name="apply", run=_run, kinds=("localization",), upstream=("trim",), params=_params, inputs=_inputs,
    outputs=(Output("ranges.parquet", "corrected distance_m, distance_raw_m, sigma_m"),),
    help="Correct ranges with a calibration (or pass through), add per-range sigma, mark ranges below min_valid_m.",
    table=lambda s: [("calibration", s.get("calibration") or "(none: pass-through)"), ("rows", s.get("rows")),
                     ("valid out", s.get("valid_out")), ("below min_valid_m", s.get("below_min_valid")),
                     ("mean correction (m)", s.get("mean_correction_m"))],
))
