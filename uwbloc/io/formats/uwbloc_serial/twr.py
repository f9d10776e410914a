"""TWR records of the uwbloc serial log: the T lines' six timestamps into distances.

The accepted T lines of a batch go through the TWR core (:func:`uwbloc.options.twr.convert`,
``[twr]`` options) and the shared range validity rule; the result is one row per exchange
for the ranges table and the columns of the ``twr`` table (timestamps, time of flight,
method, reason, the set each exchange belongs to).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from uwbloc.io.formats import _rangelog as R
from uwbloc.io.formats import _rules
from uwbloc.options.twr import TwrOptions, convert
from uwbloc.schemas.twr import RANGE_METHOD


def concat_twr(parts: list[dict]) -> dict:
    out = {}
    for k in parts[0]:
        vs = [p[k] for p in parts]
        out[k] = pa.concat_arrays(vs) if isinstance(vs[0], pa.Array) else np.concatenate([np.asarray(v) for v in vs])
    return out


def set_index_of_lines(b: R.LineBatch, accepted: np.ndarray, which: list[int]) -> np.ndarray:
    acc = np.flatnonzero(accepted)
    kind = b.kind[acc]
    new = np.ones(len(acc), bool)
    if len(acc) > 1:
        new[1:] = ~((kind[1:] == R.KIND_T) & (kind[:-1] == R.KIND_T) & (b.tag[acc][1:] == b.tag[acc][:-1])
                    & (b.seq[acc][1:] == b.seq[acc][:-1]))
    set_of = np.cumsum(new) - 1
    pos = np.searchsorted(acc, np.asarray(which, np.int64))
    return set_of[pos].astype(np.int64)


def twr_rows(b: R.LineBatch, idx: list[int], node_names: list[str], tag_names: list[str], twr,
             max_distance_m: float):
    """Distances of the accepted T lines ``idx`` of ``b`` via the TWR core (``[twr]`` options).

    ``node_names`` / ``tag_names``: the names of the batch's node and tag codes. Returns
    ({line index: the row the ranges table gets}, the columns of the ``twr`` table)."""
    if twr is None:
        twr = TwrOptions()

    if callable(twr):
        twr = twr()
    recs = [b.t_records[i] for i in idx]
    ts = np.array([r[3] for r in recs], np.int64).reshape(-1, 6)
    row_start = np.cumsum(b.nrows, dtype=np.int64) - b.nrows
    node = np.array([node_names[b.node[row_start[i]]] for i in idx], dtype=object)
    tag = np.array([tag_names[b.tag[i]] for i in idx], dtype=object)
    meth, tof, dist, reason = convert(twr, np.array([r[2] for r in recs], dtype=object), node, tag,
                                      *(ts[:, j] for j in range(6)))
    # the shared validity rule on the computed distances (e.g. a DS-TWR exchange with equal
    # timestamps gives NaN; an absurd clock gives 1e6 m): never a valid NaN/inf/negative/absurd range
    reason = list(reason)
    rule = _rules.range_reasons(np.asarray(dist, np.float64), max_distance_m, _rules.NONFINITE)
    for j, r in enumerate(rule.tolist()):
        if reason[j] is None and r is not None:
            reason[j] = r
    rows = {}
    for j, i in enumerate(idx):
        rows[i] = (recs[j][0], recs[j][1], RANGE_METHOD[str(meth[j])], float(dist[j]), reason[j])
    cols = {"tag": tag.astype(str), "node": node.astype(str),
            "slot": np.array([r[0] for r in recs], np.int16), "method": np.asarray(meth).astype(str),
            "tof_s": np.asarray(tof, np.float64), "distance_m": np.asarray(dist, np.float64),
            "valid": np.array([r is None for r in reason], bool),
            "reason": np.array(list(reason), dtype=object),
            "line": b.line[np.asarray(idx)]}
    names = ("poll_tx", "poll_rx", "resp_tx", "resp_rx", "final_tx", "final_rx")
    for j, nme in enumerate(names):
        v = ts[:, j]
        cols[nme] = pa.array(v, mask=v < 0)
    return rows, cols
