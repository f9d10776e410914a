"""Stage ``calibrate`` (calibration experiments): fit each link's range and noise model.

Reads ``trim/ranges.parquet`` (valid rows only) and the true distance of every raw file
from the config (contract):

- ``[[raw]] true_distance_m = 4.0``                      every range in the file
- ``[[raw]] true_distance_m = { "T1:0x1" = 4.0, ... }``  per (tag, node) link; a key
  ``"*:<node>"`` or ``"<node>"`` matches any tag
- ``[[raw]] pose = [x, y, z, yaw_rad]``                  surveyed body pose: true distance =
  |anchor - (p + Rz(yaw) lever_arm)| in 3D (anchors' z default 0, with a warning)

The true-distance keys are read by :mod:`uwbloc.options.calibration` (shared with the
antenna-delay step, :mod:`uwbloc.pipeline.twr_delays`, and the report's TWR section).

Writes ``calibration.parquet`` (schema CALIBRATION), ``points.parquet`` (CALIB_STATS) and
summary.json (per link a1, a2, sigma; bias per point). Options ``[calibrate]``:
``trim_fraction`` (0.05), ``min_samples`` (10 per point), ``min_points`` (2 distances),
``pool_tags`` (true: also write tag "*" rows), ``min_true_m`` (0: points closer than this
are kept in the stats table but not fitted). See docs/calibration.md.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pyarrow as pa

from uwbloc.config import Experiment
from uwbloc.core import calibration as cal
from uwbloc.errors import StageInputError
from uwbloc.io.parquet import to_table
from uwbloc.options.calibration import match_sources, raw_truth_spec, true_distance
from uwbloc.pipeline.base import Output, Stage, StageContext, register
from uwbloc.pipeline.twr_delays import antenna_delay_step
from uwbloc.schemas.calibration import CALIB_STATS, CALIBRATION


def _params(exp: Experiment) -> dict:
    s = exp.section("calibrate")
    p = {
        "trim_fraction": s.float("trim_fraction", 0.05, min=0.0, max=0.45),
        "min_samples": s.int("min_samples", 10, min=1),
        "min_points": s.int("min_points", 2, min=2),
        "pool_tags": s.bool("pool_tags", True),
        "min_true_m": s.float("min_true_m", 0.0, min=0.0),
    }
    s.check_unknown()
    p["truth"] = [raw_truth_spec(exp, i) for i in range(len(exp.raw))]
    return p


def _run(ctx: StageContext) -> dict:
    body: dict = {}
    ad = antenna_delay_step(ctx)   # TWR experiments: per-node antenna delays first (None otherwise)
    if ad is not None:
        body["antenna_delay"] = ad
    t, n_rows = _valid_ranges(ctx)
    d = t.column("distance_m").to_numpy(zero_copy_only=False).astype(float)
    d_true, point, combo = _true_distances(ctx, t)
    use = _fitted(ctx, d_true, combo)
    p = ctx.params
    m = pa.array(use)
    res = cal.calibrate(t.column("tag").combine_chunks().filter(m), t.column("node").combine_chunks().filter(m),
                        point.filter(m), d_true[use], d[use], trim_fraction=p["trim_fraction"],
                        min_samples=p["min_samples"], min_points=p["min_points"], pool_tags=p["pool_tags"])
    for w in res.warnings:
        ctx.warn(w)
    ctx.write_table("calibration", to_table(_clean(res.models, CALIBRATION), CALIBRATION), CALIBRATION, "calibration")
    ctx.write_table("points", to_table(_clean(res.points, CALIB_STATS), CALIB_STATS), CALIB_STATS, "calib_stats")
    body.update(_summary(res, int(use.sum()), n_rows))
    return body


def _valid_ranges(ctx: StageContext) -> tuple[pa.Table, int]:
    """The valid rows of ``trim/ranges.parquet`` and the number of rows it has."""
    table = ctx.read_table("trim", "ranges")
    n_rows = table.num_rows
    valid = np.asarray(table.column("valid").to_numpy(zero_copy_only=False), dtype=bool) if n_rows else np.zeros(0, bool)
    t = table.filter(valid) if n_rows else table
    if t.num_rows == 0:
        raise StageInputError(f"{ctx.exp.root}: no valid ranges to calibrate on ({n_rows} rows, all invalid: "
                              "see artifacts/trim/summary.json and artifacts/ingest/quarantine.parquet)")
    return t, n_rows


def _true_distances(ctx: StageContext, t: pa.Table) -> tuple[np.ndarray, pa.DictionaryArray, np.ndarray]:
    """Per row: the true distance (NaN when unknown, warned once per link point), the point
    label (the raw file, as a dictionary array) and the (raw, tag, node) combination code."""
    exp = ctx.exp
    tag_c, tag_names = cal._factorize(t.column("tag"))
    node_c, node_names = cal._factorize(t.column("node"))
    src_c, src_names = cal._factorize(t.column("source"))
    src_idx = match_sources(exp, sorted(set(src_names)))
    raw_i = np.array([src_idx[s] for s in src_names], dtype=np.int64)[src_c]
    # true distance per distinct (raw, tag, node), spread back to the rows
    combo = (raw_i * len(tag_names) + tag_c) * len(node_names) + node_c
    uniq, inv = np.unique(combo, return_inverse=True)
    vals = np.empty(uniq.size)
    unknown = []
    for k, u in enumerate(uniq):
        ri, rest = divmod(int(u), len(tag_names) * len(node_names))
        tg, nd = tag_names[rest // len(node_names)], node_names[rest % len(node_names)]
        vals[k] = true_distance(exp, ctx.params["truth"][ri], tg, nd, ctx.warn)
        if not math.isfinite(vals[k]):
            unknown.append(f"raw[{ri}] {tg}:{nd}")
    for u in unknown:
        ctx.warn(f"{u}: no true distance (no matching true_distance_m key, or anchor without known position): "
                 "its ranges are not used")
    labels = [os.path.relpath(exp.raw[i].file, exp.root) for i in range(len(exp.raw))]
    point = pa.DictionaryArray.from_arrays(pa.array(raw_i, type=pa.int32()), pa.array(labels, type=pa.string()))
    return vals[inv], point, combo


def _fitted(ctx: StageContext, d_true: np.ndarray, combo: np.ndarray) -> np.ndarray:
    """Rows the fit uses: a known true distance, not closer than ``min_true_m``."""
    min_true_m = ctx.params["min_true_m"]
    use = np.isfinite(d_true)
    if min_true_m > 0:
        near = use & (d_true < min_true_m)
        if near.any():
            ctx.warn(f"{len(np.unique(combo[near]))} link point(s) closer than min_true_m = {min_true_m} m "
                     "not fitted")
        use &= ~near
    if not use.any():
        raise StageInputError(f"{ctx.exp.root}: no range has a known true distance; set true_distance_m or pose "
                              "on the [[raw]] entries (see docs/calibration.md)")
    return use


def _summary(res, ranges_used: int, n_rows: int) -> dict:
    """summary.json body: the fitted links and the bias per calibration point."""
    links = []
    for i in range(len(res.models["node"])):
        m = {c: _num(res.models[c][i]) for c in ("tag", "node", "a1", "a2_m", "a1_se", "a2_se_m", "r2", "sigma_m",
                                                  "sigma_model", "n_points", "n_samples", "valid", "fit_reason",
                                                  "sigma_reason")}
        links.append(m)
    pts = res.points
    bias = {}
    for i in range(len(pts["node"])):
        if pts["valid"][i]:
            bias.setdefault(f"{pts['tag'][i]}:{pts['node'][i]}", []).append(
                [round(float(pts["d_true_m"][i]), 4), round(float(pts["bias_m"][i]), 4)])
    n_invalid = int(sum(1 for v in res.models["valid"] if not v))
    return {"direction": cal.DIRECTION, "model": "d_true = a1 * d_meas + a2", "normality_test": cal.NORMALITY_TEST,
            "ranges_used": ranges_used, "ranges_rows": n_rows, "points": len(pts["node"]),
            "links": links, "invalid_links": n_invalid,
            "mean_bias_m": {k: round(float(np.mean([b for _, b in v])), 4) for k, v in bias.items()},
            "bias_by_distance_m": bias}


def _num(v):
    if isinstance(v, (np.floating, float)):
        v = float(v)
        return v if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def _clean(cols: dict[str, np.ndarray], schema) -> dict[str, list]:
    """NaN -> null for nullable float columns (never a NaN that looks like a value)."""
    out = {}
    for f in schema:
        v = cols[f.name]
        out[f.name] = [_num(x) for x in v]
    return out


def _inputs(exp: Experiment) -> list[Path]:
    return []


register(Stage(
    name="calibrate", run=_run, kinds=("calibration",), upstream=("ingest", "trim"), params=_params,
    inputs=_inputs,
    outputs=(Output("calibration.parquet", "a1, a2, their standard errors and the sigma model per link"),
             Output("points.parquet", "per-distance statistics"),
             Output("antenna_delays.parquet", "fitted antenna delays (DS-TWR timestamp logs only)", always=False)),
    help="Fit per-link range models d_true = a1 d_meas + a2 and noise sigmas from static runs at known distances.",
    table=lambda s: [(f"{l['tag']}:{l['node']}",
                      (f"a1={l['a1']:.4f} a2={l['a2_m']:.4f} m sigma={l['sigma_m']:.4f} m"
                       if l.get("valid") else f"invalid: {l.get('fit_reason') or l.get('sigma_reason')}"))
                     for l in s.get("links", [])],
))
