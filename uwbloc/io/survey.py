"""``uwbloc survey EXP``: the anchors' self-survey from the anchor-to-anchor ranges of an
experiment (:mod:`uwbloc.core.anchor_survey`; docs/anchor-survey.md).

Reads ``artifacts/ingest/ranges.parquet`` and takes the rows whose *tag* is one of the
``[[anchors]]`` (an anchor ranging to the others: a file of its own, or rows mixed into the
log); their node must be another anchor. Anchors with ``known = true`` and a position keep
it (``known`` overrides the list); the rest is estimated in the frame of the convention
(with 2 known anchors, the configured positions of the others, if any, pick the mirror image).
Writes ``artifacts/survey/anchors.parquet`` (one row per anchor: position, standard
deviations, known, rows), ``artifacts/survey/rows.parquet`` (every anchor-to-anchor row:
used or rejected, residual) and ``summary.json``, atomically; a ``[[anchors]]`` snippet
with the surveyed positions is in the summary (``toml``), to paste into experiment.toml.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from uwbloc.config import load_experiment
from uwbloc.core import anchor_survey as asv
from uwbloc.errors import StageInputError, UwblocError
from uwbloc.io import atomic
from uwbloc.io.parquet import write_table
from uwbloc.schemas.survey import SURVEY_ANCHORS, SURVEY_ROWS

def run_survey(exp_root: str | Path, known: list[str] | None = None, sigma: float | None = None) -> dict:
    exp = load_experiment(exp_root)
    src = exp.stage_dir("ingest") / "ranges.parquet"
    if not src.exists():
        raise StageInputError(f"{exp.root}: no ingest/ranges.parquet: run `uwbloc ingest {exp.root}` first")
    t = pq.read_table(src, columns=["tag", "node", "distance_m", "valid", "line"])
    tag = np.asarray(t.column("tag").cast(pa.string()).to_pylist(), dtype=object)
    node = np.asarray(t.column("node").cast(pa.string()).to_pylist(), dtype=object)
    ids = [a.id for a in exp.anchors]
    sel = np.isin(tag, ids) & np.isin(node, ids) & (tag != node)
    if not sel.any():
        raise UwblocError(f"{exp.root}: no anchor-to-anchor ranges (rows whose tag is one of the anchors "
                          f"{', '.join(ids)}) in ingest/ranges.parquet")
    d = np.asarray(t.column("distance_m").to_numpy(zero_copy_only=False), float)[sel]
    valid = np.asarray(t.column("valid").to_numpy(zero_copy_only=False), bool)[sel]
    d = np.where(valid, d, np.nan)  # invalid upstream (missing, absurd): counted as unusable
    line = np.asarray(t.column("line").to_numpy(zero_copy_only=False), np.int64)[sel]
    idx = {a: k for k, a in enumerate(ids)}
    i = np.array([idx[x] for x in tag[sel]])
    j = np.array([idx[x] for x in node[sel]])
    by_id = {a.id: a for a in exp.anchors}
    if known is None:
        known = [a.id for a in exp.anchors if a.known and a.x is not None and a.y is not None]
    bad = [k for k in known if k not in by_id or by_id[k].x is None]
    if bad:
        raise UwblocError(f"{exp.root}: known anchor {bad[0]!r} has no position in [[anchors]]")
    kpos = {k: (by_id[k].x, by_id[k].y) for k in known}
    heights = [by_id[a].z if by_id[a].z is not None else math.nan for a in ids]
    use_h = all(math.isfinite(h) for h in heights)
    try:
        guess = {a.id: (a.x, a.y) for a in exp.anchors if a.id not in kpos and a.x is not None and a.y is not None}
        r = asv.survey(ids, i, j, d, sigma=sigma, known=kpos, heights=heights if use_h else None, guess=guess)
    except ValueError as e:
        raise UwblocError(f"{exp.root}: anchor survey: {e}") from None
    out = exp.stage_dir("survey")
    n_rows = np.bincount(np.r_[i[r.used], j[r.used]], minlength=len(ids))
    write_table(out / "anchors.parquet", pa.table({
        "node": ids, "x": r.positions[:, 0], "y": r.positions[:, 1],
        "std_x_m": np.sqrt(r.cov[:, 0, 0]), "std_y_m": np.sqrt(r.cov[:, 1, 1]), "known": r.known,
        "rows_used": n_rows.astype(np.int64)}), SURVEY_ANCHORS, "survey_anchors")
    write_table(out / "rows.parquet", pa.table({
        "tag": tag[sel].tolist(), "node": node[sel].tolist(), "line": line,
        "distance_m": pa.array(d, mask=~np.isfinite(d)), "used": r.used,
        "residual_m": pa.array(r.residual_m, mask=~np.isfinite(r.residual_m))}), SURVEY_ROWS, "survey_rows")
    toml = "".join(f'[[anchors]]\nid = "{a}"\nx = {p[0]:.4f}\ny = {p[1]:.4f}\n'
                   + (f"z = {by_id[a].z}\n" if by_id[a].z is not None else "") + "\n"
                   for a, p in zip(ids, r.positions))
    summary = {"frame": r.frame, "convention": {k: r.extras[k] for k in ("origin", "axis", "side", "mirror_by")},
               "known": known, "sigma_m": r.sigma_m, "heights_used": use_h,
               "rows": r.extras["rows"], "rows_used": r.extras["rows_used"],
               "rows_rejected": r.extras["rows_rejected"], "rows_invalid": r.extras["rows_invalid"],
               "positions": {a: [float(p[0]), float(p[1])] for a, p in zip(ids, r.positions)},
               "std_m": {a: float(math.sqrt(max(np.trace(c), 0.0))) for a, c in zip(ids, r.cov)},
               "toml": toml}
    atomic.write_text(out / "summary.json", json.dumps(summary, indent=2, sort_keys=True) + "\n")
    return summary
