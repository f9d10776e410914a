"""Stage ``stamp`` (localization experiments): per-node measurement times (thesis 6.2).

Reads ``artifacts/ingest/ranges.parquet`` and writes ``artifacts/stamp/ranges.parquet``
(schema STAMPED = RANGES + ``t_node``, rows in the same order) and ``stamp.mcap`` with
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
from uwbloc.io.formats._rules import MAX_ABS_TIME_S
from uwbloc.pipeline.base import Output, Stage, StageContext, register
from uwbloc.schemas.ranges import STAMPED


def _params(exp: Experiment) -> dict:
    s = exp.section("stamp")
    slot_s = s.float("slot_s", exp.slot_s, min=0.0)
    s.check_unknown()
    return {"slot_s": slot_s}


def _run(ctx: StageContext) -> dict:
    r = ctx.read_table("ingest", "ranges")
    slot_s = ctx.params["slot_s"]
    t_node = node_times(r.column("t_package").to_numpy(), r.column("slot").to_numpy(),
                        r.column("n_slots").to_numpy(), slot_s)
    out = r.append_column(pa.field("t_node", pa.float64(), nullable=False), pa.array(t_node))
    ctx.write_table("ranges", out, STAMPED, "stamped")
    _write_mcap(ctx, r, t_node)
    n = out.num_rows
    lead = (r.column("t_package").to_numpy() - t_node) if n else np.zeros(0)
    return {"ranges": n, "slot_s": slot_s,
            "max_lead_s": float(lead.max()) if n else 0.0,
            "single_range_sets": int((r.column("n_slots").to_numpy() == 1).sum()) if n else 0}


def _write_mcap(ctx: StageContext, r: pa.Table, t_node: np.ndarray) -> None:
    """stamp.mcap: a ``uwbloc.Range`` per range at its node time on ``/ranges/<tag>/node``."""
    import pyarrow.compute as pc  # lazy: 0.09 s of every command's start-up
    n = r.num_rows
    with ctx.recording("stamp") as rec:
        if n:
            # pre-encoded JSON (one message per range: the bulk of the stage's time)
            # ingest bounds times (|t| < 9.2e9 s); the clip keeps the int64 cast safe whatever the slot options
            t_ns = np.round(np.clip(np.nan_to_num(t_node, nan=0.0), 0.0, MAX_ABS_TIME_S) * 1e9).astype(np.int64)
            t_l = t_ns.tolist()
            ts = menc.times(t_ns)
            si = r.column("set_index").to_numpy().tolist()
            tags = pc.cast(r.column("tag"), pa.string()).to_pylist()
            nodes = pc.cast(r.column("node"), pa.string()).to_pylist()
            dist = r.column("distance_m").to_numpy(zero_copy_only=False).tolist()
            valid = r.column("valid").to_numpy(zero_copy_only=False).tolist()
            reason = pc.cast(r.column("reason"), pa.string()).to_pylist()
            enc = menc.jstr
            cache: dict = {}
            for i in ctx.progress(range(n), total=n, description="stamp.mcap"):
                tag, node, rs = tags[i], nodes[i], reason[i]
                k = (tag, node, rs)
                c = cache.get(k)
                if c is None:
                    c = cache[k] = (f"/ranges/{tag}/node", enc(tag), enc(node), "null" if rs is None else enc(rs))
                rec.write(c[0], "uwbloc.Range", t_l[i], menc.range_msg(ts[i], si[i], c[1], c[2], dist[i], valid[i], c[3]))


register(Stage(
    name="stamp", run=_run, help="Per-node measurement times: t_node = t_package - (N-k+1)*slot (thesis 6.2).",
    kinds=("localization",), upstream=("ingest",), params=_params,
    outputs=(Output("ranges.parquet", "ingest's ranges + t_node"), Output("stamp.mcap", "the stamped ranges")),
))
