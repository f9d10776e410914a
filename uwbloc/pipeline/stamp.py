"""Stage ``stamp`` (localization experiments): per-node measurement times (thesis 6.2).

Reads ``artifacts/ingest/ranges.parquet`` and writes ``artifacts/stamp/ranges.parquet``
(schema STAMPED = RANGES + ``t_node``, rows in the same order, streamed in pieces) and ``stamp.mcap`` with
one ``uwbloc.Range`` per range on ``/ranges/<tag>/node`` at its own time.

``t_node = t_package - (N - k + 1) * slot_s`` for node k of N (see
:mod:`uwbloc.core.stamping`); ``slot_s`` from ``[timing] slot_s`` (default 0.030 s),
overridable per stage with ``[stamp] slot_s`` (``uwbloc stamp EXP --set slot_s=0.02``).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from uwbloc.config import Experiment
from uwbloc.core.stamping import node_times
from uwbloc.io import mcap_encode as menc
from uwbloc.io import parquet
from uwbloc.io.formats._rangelog import Interner
from uwbloc.io.formats._rules import MAX_ABS_TIME_S
from uwbloc.pipeline.base import Output, Stage, StageContext, register
from uwbloc.schemas.ranges import STAMPED


def _params(exp: Experiment) -> dict:
    s = exp.section("stamp")
    slot_s = s.float("slot_s", exp.slot_s, min=0.0)
    s.check_unknown()
    return {"slot_s": slot_s}


def _run(ctx: StageContext) -> dict:
    """Streams ingest's table piece by piece (every row is stamped on its own): the stage's
    memory is one piece's, however long the log."""
    slot_s = ctx.params["slot_s"]
    n, single, leads = 0, 0, []
    total = parquet.num_rows(ctx.input_path("ingest", "ranges.parquet"))
    pieces = ctx.iter_table("ingest", "ranges", rows=PIECE_ROWS)
    with ctx.table_writer("ranges", STAMPED, "stamped") as w, ctx.recording("stamp") as rec:
        mcap = _McapRanges(rec)
        for r in ctx.progress(pieces, total=max(1, -(-total // PIECE_ROWS)), description="stamp"):
            t_pkg, n_slots = r.column("t_package").to_numpy(), r.column("n_slots").to_numpy()
            t_node = node_times(t_pkg, r.column("slot").to_numpy(), n_slots, slot_s)
            w.add(r.append_column(pa.field("t_node", pa.float64(), nullable=False), pa.array(t_node)))
            mcap.add(r, t_node)
            if r.num_rows:
                n += r.num_rows
                leads.append((t_pkg - t_node).max())
                single += int((n_slots == 1).sum())
    return {"ranges": n, "slot_s": slot_s, "max_lead_s": float(np.max(leads)) if n else 0.0,
            "single_range_sets": single}


PIECE_ROWS = 1 << 17   # rows per piece: ~0.1 GB of Python objects for the MCAP's messages


class _McapRanges:
    """stamp.mcap: a ``uwbloc.Range`` per range at its node time on ``/ranges/<tag>/node``,
    piece by piece (one topic list across pieces). Ids and reasons are encoded once per
    distinct value and the messages from columns: at a message per range, this is most of
    the stage's time."""

    def __init__(self, rec):
        self.rec = rec
        self.topics = Interner()     # topic -> number, in first-seen order

    def add(self, r: pa.Table, t_node: np.ndarray) -> None:
        if not r.num_rows:
            return
        # ingest bounds times (|t| < 9.2e9 s); the clip keeps the int64 cast safe whatever the slot options
        t_ns = np.round(np.clip(np.nan_to_num(t_node, nan=0.0), 0.0, MAX_ABS_TIME_S) * 1e9).astype(np.int64)
        tc, tv = parquet.dictionary_codes(r, "tag")
        nc, nv = parquet.dictionary_codes(r, "node")
        rc, rv = parquet.dictionary_codes(r, "reason")
        enc = menc.jstr
        topic = np.array([self.topics.code(f"/ranges/{t}/node") for t in tv[:-1]] + [-1], np.int64)
        key = tc * len(nv) + nc
        uniq, inv = np.unique(key, return_inverse=True)
        tag_node = [f'"tag":{enc(tv[u // len(nv)])},"node":{enc(nv[u % len(nv)])}' for u in uniq.tolist()]
        reason = [enc(v) if v is not None else "null" for v in rv]
        msgs = menc.range_msgs(t_ns, r.column("set_index").to_numpy(), tag_node, inv.reshape(-1),
                               r.column("distance_m").to_numpy(zero_copy_only=False),
                               r.column("valid").to_numpy(zero_copy_only=False), reason, rc)
        self.rec.write_rows("uwbloc.Range", self.topics.values, topic[tc].tolist(), t_ns.tolist(), msgs)


register(Stage(
    name="stamp", run=_run, help="Per-node measurement times: t_node = t_package - (N-k+1)*slot (thesis 6.2).",
    kinds=("localization",), upstream=("ingest",), params=_params,
    outputs=(Output("ranges.parquet", "ingest's ranges + t_node"), Output("stamp.mcap", "the stamped ranges")),
))
