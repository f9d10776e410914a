"""Antenna-delay calibration from raw TWR timestamps (the calibrate stage's first step).

When a calibration experiment's ingest wrote ``artifacts/ingest/twr.parquet``, the
calibrate stage calls :func:`antenna_delay_step`: each exchange gets the true distance of
its raw file (``true_distance_m`` or ``pose``, as for the range fit), and
:func:`uwbloc.core.twr.fit_antenna_delays` fits one delay per node (anchor) in ticks. It
writes ``artifacts/calibrate/antenna_delays.parquet`` (schema ANTENNA_DELAYS) and returns
the ``antenna_delay`` block of the stage summary, including the TOML line to paste into a
localization experiment's ``[twr]`` table (the ingest applies ``[twr] antenna_delay_ticks``).

Delays configured for tags in the calibration experiment's own ``[twr]`` are honoured
(applied to the tag timestamps); node delays in its ``[twr]`` are ignored by the fit
(it estimates them from scratch). With one tag, a node's delay absorbs the tag's.
"""

from __future__ import annotations

import math

import numpy as np

from uwbloc.core import twr as core
from uwbloc.io.parquet import to_table
from uwbloc.options.calibration import match_sources, true_distance
from uwbloc.options.twr import resolve_methods, twr_options
from uwbloc.schemas.twr import ANTENNA_DELAYS, TIMESTAMP_FIELDS

TABLE = "antenna_delays"


def _col(t, name):
    c = t.column(name).combine_chunks()
    if str(c.type).startswith("dictionary"):
        c = c.cast("string")
    return c


def antenna_delay_step(ctx) -> dict | None:
    """Fit per-node antenna delays; None when the ingest wrote no twr.parquet."""
    exp = ctx.exp
    p = exp.stage_dir("ingest") / "twr.parquet"
    if not p.exists():
        return None
    opts = twr_options(exp)
    t = ctx.read_table("ingest", "twr")
    if t.num_rows == 0:
        return {"nodes": {}, "n_exchanges": 0, "note": "twr.parquet has no exchanges"}
    tags = np.array(_col(t, "tag").to_pylist(), dtype=object)
    nodes = np.array(_col(t, "node").to_pylist(), dtype=object)
    meth = resolve_methods(opts, np.array(_col(t, "method").to_pylist(), dtype=object))
    ts = []
    for f in TIMESTAMP_FIELDS:
        v = t.column(f).combine_chunks().to_numpy(zero_copy_only=False)
        ts.append(np.where(np.isnan(v), -1, v).astype(np.int64) if v.dtype.kind == "f" else v.astype(np.int64))
    d_true = _exchange_truth(ctx, _col(t, "source").to_pylist(), tags, nodes)
    tag_delay = np.array([opts.antenna_delay_ticks.get(str(x), 0.0) for x in tags], dtype=np.float64)
    fit = core.fit_antenna_delays(meth, *ts, nodes.astype(str), d_true, tick_s=opts.tick_s,
                                  wrap_bits=opts.wrap_bits, tag_antenna_delay_ticks=tag_delay)
    ctx.write_table(TABLE, to_table(_delays_rows(fit, meth, nodes), ANTENNA_DELAYS), ANTENNA_DELAYS, TABLE)
    toml = "antenna_delay_ticks = { " + ", ".join(f'"{nd}" = {v["delay_ticks"]:.1f}' for nd, v in fit.items()) + " }"
    return {
        "n_exchanges": int(t.num_rows),
        "n_without_true_distance": int((~np.isfinite(d_true)).sum()),
        "tick_s": opts.tick_s,
        "nodes": {nd: {k: _finite_or_none(x) for k, x in v.items()} for nd, v in fit.items()},
        "twr_config": toml,
    }


def _exchange_truth(ctx, srcs: list[str], tags: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """True distance of each exchange: its raw file's ``true_distance_m`` / ``pose`` (NaN when unknown)."""
    exp, specs = ctx.exp, ctx.params["truth"]
    src_idx = match_sources(exp, sorted(set(srcs)))
    cache: dict[tuple[int, str, str], float] = {}
    d_true = np.empty(len(srcs))
    for j, (s, tg, nd) in enumerate(zip(srcs, tags, nodes)):
        key = (src_idx[s], tg, nd)
        if key not in cache:
            cache[key] = true_distance(exp, specs[key[0]], tg, nd, ctx.warn)
        d_true[j] = cache[key]
    return d_true


def _finite_or_none(x):
    return None if isinstance(x, float) and not math.isfinite(x) else x


def _delays_rows(fit: dict, meth: np.ndarray, nodes: np.ndarray) -> dict[str, list]:
    """Columns of ANTENNA_DELAYS: one row per node, with the methods its exchanges used."""
    rows: dict[str, list] = {f.name: [] for f in ANTENNA_DELAYS}
    for nd, v in fit.items():
        rows["node"].append(nd)
        for k in ("delay_ticks", "std_err_ticks", "n", "n_outliers", "rms_residual_m"):
            rows[k].append(_finite_or_none(v[k]))
        rows["methods"].append(",".join(sorted(set(meth[nodes == nd].astype(str).tolist()))))
    return rows
