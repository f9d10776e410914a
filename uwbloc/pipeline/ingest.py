"""Stage ``ingest``: every ``[[raw]]`` log -> ranges table, quarantine table, ingest.mcap.

Reads each raw file with its format's reader (``uwbloc.io.formats``), numbers the
measurement sets globally across files (file order, then line order), and writes

- ``ranges.parquet``     (schema RANGES): one row per (set, node), valid or not,
- ``quarantine.parquet`` (QUARANTINE): every rejected line with line number, raw bytes, reason,
- ``twr.parquet``        (TWR_EXCHANGES), when a log has T records: the raw exchanges,
- ``ingest.mcap``: a ``uwbloc.RangeSet`` per set on ``/ranges/<tag>`` and a
  ``foxglove.Log`` per rejected line on ``/quarantine``.

Options (``[ingest]``; ``max_distance_m`` may also be set per ``[[raw]]``; parsed by
:mod:`uwbloc.options.ingest`, which the readers share):

```toml
[ingest]
max_distance_m = 500.0   # a distance above this (m) is absurd: the line is quarantined
fast = true              # vectorised parser for the common D-record shape (false: exact path only)
```

See docs/ingest.md for the reason codes and summary fields.
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

from uwbloc.config import Experiment, RawLog, check_input_file
from uwbloc.io import mcap_encode as menc
from uwbloc.io import parquet
from uwbloc.io.formats import _rules, get_range_reader
from uwbloc.io.formats._rangelog import Interner
from uwbloc.io.mcap_io import to_ns
from uwbloc.io.parquet import TableWriter, to_table
from uwbloc.options.ingest import ingest_options
from uwbloc.options.twr import delays_file, twr_options
from uwbloc.pipeline.base import Output, Stage, StageContext, register
from uwbloc.schemas.foxglove import time_msg
from uwbloc.schemas.ranges import QUARANTINE, RANGES
from uwbloc.schemas.twr import TWR_EXCHANGES

def _params(exp: Experiment) -> dict:
    p = {k: v for k, v in ingest_options(exp).items() if k != "fast"}
    p["raw"] = [{"file": _source(r, exp), "format": r.format, "options": r.options} for r in exp.raw]
    p["anchors"] = exp.anchor_ids()
    p["twr"] = twr_options(exp).params()
    return p


def _inputs(exp: Experiment) -> list:
    extra = delays_file(exp)  # [twr] antenna_delays_from: another experiment's fitted delays
    return [r.file for r in exp.raw] + ([extra] if extra is not None else [])


def _source(raw: RawLog, exp: Experiment) -> str:
    try:
        return os.path.relpath(raw.file, exp.root)
    except ValueError:
        return str(raw.file)


def _outside(raw: RawLog, exp: Experiment) -> bool:
    """True when a raw file lies outside the experiment folder (allowed, but reported)."""
    try:
        raw.file.resolve().relative_to(exp.root.resolve())
        return False
    except ValueError:
        return True


def _enforce_rule(cols: dict, max_distance_m: float) -> int:
    """Apply the shared validity rule to a reader's columns; return how many ranges it
    had to invalidate (0 for every reader that applies the rule itself)."""
    d = np.asarray(cols["distance_m"], dtype=np.float64)
    v = np.asarray(cols["valid"], dtype=bool)
    if not np.any(v & ~_rules.range_ok(d, max_distance_m)):
        return 0
    r = cols["reason"]
    reasons = r.to_pylist() if isinstance(r, (pa.Array, pa.ChunkedArray)) else list(r)
    v = v.copy()
    n = _rules.enforce_valid_ranges(v, d, reasons, max_distance_m)
    cols["valid"], cols["reason"] = v, np.array(reasons, dtype=object)
    return n


def _const_dict(value: str, n: int) -> pa.DictionaryArray:
    return pa.DictionaryArray.from_arrays(pa.array(np.zeros(n, np.int8)), pa.array([value], pa.string()))


class _Stats:
    """Per-node counts, tags and valid ranges, accumulated part by part."""

    def __init__(self):
        self.by_node: dict[str, list[int]] = {}
        self.tags: set[str] = set()
        self.valid = 0
        self.rows = 0

    def add(self, t: pa.Table) -> int:
        import pyarrow.compute as pc  # lazy: 0.09 s of every command's start-up
        if not t.num_rows:
            return 0
        g = pa.table({"node": pc.cast(t.column("node"), pa.string()), "valid": t.column("valid")}) \
            .group_by("node").aggregate([("valid", "count"), ("valid", "sum")])
        for nd, cnt, val in zip(g.column("node").to_pylist(), g.column("valid_count").to_pylist(),
                                g.column("valid_sum").to_pylist()):
            e = self.by_node.setdefault(nd, [0, 0])
            e[0] += int(cnt)
            e[1] += int(val or 0)
        self.tags.update(pc.unique(pc.cast(t.column("tag"), pa.string())).to_pylist())
        v = int(pc.sum(t.column("valid")).as_py() or 0)
        self.valid += v
        self.rows += t.num_rows
        return v


def _run(ctx: StageContext) -> dict:
    tot = _Totals()
    with ctx.table_writer("ranges", RANGES, "ranges") as rw, ctx.recording("ingest") as rec:
        mc = _McapSets(ctx, rec)
        for raw in ctx.exp.raw:
            _ingest_file(ctx, raw, tot, rw, mc)
        if rw.writer is None and not rw.buf:
            rw.add(RANGES.empty_table())
        mc.write_quarantine(tot.qrows, tot.qtimes)
    q = tot.qrows
    qcols = {
        "source": [r[0] for r in q], "line": np.array([r[1] for r in q], np.int64),
        "raw": [r[2] for r in q], "reason": [r[3] for r in q], "detail": [r[4] for r in q],
    }
    ctx.write_table("quarantine", to_table(qcols, QUARANTINE), QUARANTINE, "quarantine")
    if tot.twr_tables:
        ctx.write_table("twr", pa.concat_tables(tot.twr_tables), TWR_EXCHANGES, "twr")
    return _summary(ctx, tot)


@dataclass
class _Totals:
    """What ingest accumulates over the raw files (the ranges themselves are streamed out)."""

    stats: _Stats = field(default_factory=_Stats)
    qrows: list = field(default_factory=list)      # (source, line, raw bytes, reason, detail)
    qtimes: list = field(default_factory=list)     # the time given to each quarantined line
    twr_tables: list = field(default_factory=list)
    per_file: list = field(default_factory=list)   # summary["files"]
    set_base: int = 0                              # the next global set index


@dataclass
class _FileCounts:
    ranges: int = 0
    sets: int = 0
    valid: int = 0
    invalidated: int = 0
    top: int = 0   # one past the highest global set index of the file


class _QuarantineTimes:
    """Quarantined lines (sorted) get the time of the last set before them in their file; a
    streaming reader's quarantine grows as its parts are consumed."""

    def __init__(self, quarantine: list):
        self.q = quarantine
        self.times: list[float] = []
        self.k = 0
        self.last_t = 0.0

    def advance(self, t: pa.Table) -> None:
        """Times of the quarantined lines up to the last line of this (non-empty) part."""
        lines_np = t.column("line").to_numpy()
        tp_np = t.column("t_package").to_numpy()
        if np.any(np.diff(lines_np) < 0):
            o = np.argsort(lines_np, kind="stable")
            lines_np, tp_np = lines_np[o], tp_np[o]
        hi = int(lines_np[-1])
        while self.k < len(self.q) and self.q[self.k][0] <= hi:
            k = int(np.searchsorted(lines_np, self.q[self.k][0])) - 1
            self.times.append(float(tp_np[k]) if k >= 0 else self.last_t)
            self.k += 1
        self.last_t = float(tp_np[-1])

    def finish(self) -> list[float]:
        """The lines after the last set get its time (0 when the file gave no range)."""
        while self.k < len(self.q):
            self.times.append(self.last_t)
            self.k += 1
        return self.times


def _ingest_file(ctx: StageContext, raw: RawLog, tot: _Totals, rw: TableWriter, mc: "_McapSets") -> None:
    """One raw log: read, number its sets after the previous files', stream its ranges out."""
    exp = ctx.exp
    reader = get_range_reader(raw.format, f"{exp.config_path}: raw[{raw.index}] ({raw.file.name}): ")
    check_input_file(raw.file, f"raw[{raw.index}].file", exp.config_path)
    parsed = reader(raw, exp)
    src = _source(raw, exp)
    qt = _QuarantineTimes(parsed.quarantine)
    c = _stream_parts(parsed, src, ingest_options(exp, raw)["max_distance_m"], tot, qt, rw, mc)
    parsed.check_accounting()   # after the parts: a streaming reader's counts are final now
    times = qt.finish()
    if "twr" in parsed.extras:
        tc = dict(parsed.extras["twr"])
        tc["set_index"] = np.asarray(tc["set_index"], np.int64) + tot.set_base
        tc["source"] = _const_dict(src, len(tc["set_index"]))
        tot.twr_tables.append(to_table(tc, TWR_EXCHANGES))
    tot.set_base = c.top
    for (line, rawb, reason, detail), t_q in zip(parsed.quarantine, times):
        tot.qrows.append((src, line, rawb, reason, detail))
        tot.qtimes.append(t_q)
    tot.per_file.append(_file_summary(raw, exp, src, parsed, c))
    if parsed.lines_total and not parsed.lines_accepted:
        ctx.warn(f"{src}: no line accepted ({len(parsed.quarantine)} rejected; see quarantine.parquet)")


def _stream_parts(parsed, src: str, max_d: float, tot: _Totals, qt: _QuarantineTimes, rw: TableWriter,
                  mc: "_McapSets") -> _FileCounts:
    """Each part of a reader's columns -> a RANGES table, written to ranges.parquet and
    ingest.mcap and counted; only counts stay in memory."""
    c = _FileCounts(top=tot.set_base)
    for cols in parsed.iter_columns():
        cols = dict(cols)
        # the shared validity rule once more, on whatever the reader returned: no valid
        # range is NaN, infinite, negative or above max_distance_m (docs/ingest.md)
        c.invalidated += _enforce_rule(cols, max_d)
        m = len(cols["set_index"])
        si = np.asarray(cols["set_index"], dtype=np.int64) + tot.set_base
        cols["set_index"] = si
        cols["source"] = _const_dict(src, m)
        t = to_table(cols, RANGES)
        del cols
        if m:
            c.sets += int(np.unique(si).size)
            c.top = max(c.top, int(si.max()) + 1)
            qt.advance(t)
        c.ranges += m
        c.valid += tot.stats.add(t)
        mc.write_sets(t)
        rw.add(t)
        del t
    return c


def _file_summary(raw: RawLog, exp: Experiment, src: str, parsed, c: _FileCounts) -> dict:
    rej = Counter(q[2] for q in parsed.quarantine)
    return {
        "source": src, "format": raw.format, "lines_total": parsed.lines_total,
        "lines_accepted": parsed.lines_accepted, "lines_rejected": len(parsed.quarantine),
        "rejected_by_reason": dict(sorted(rej.items())), "lines_skipped": sum(parsed.skipped.values()),
        "lines_skipped_by_kind": dict(sorted(parsed.skipped.items())), "sets": c.sets,
        "ranges": c.ranges, "ranges_valid": c.valid, "ranges_invalidated_by_rule": c.invalidated,
        "outside_experiment": _outside(raw, exp),
        **({"fast_path_lines": parsed.extras["fast_path_lines"]} if "fast_path_lines" in parsed.extras else {}),
    }


def _summary(ctx: StageContext, tot: _Totals) -> dict:
    """summary.json body: totals over the files, per node and per tag; warns about tags
    without ranges and raw files outside the folder."""
    exp, per_file, stats = ctx.exp, tot.per_file, tot.stats
    rej = Counter(q[3] for q in tot.qrows)
    skipped: Counter = Counter()
    for f in per_file:
        skipped.update(f["lines_skipped_by_kind"])
    by_node = {k: {"ranges": v[0], "valid": v[1]} for k, v in stats.by_node.items()}
    order = {a: i for i, a in enumerate(exp.anchor_ids())}
    nodes = sorted(by_node, key=lambda x: (order.get(x, 1 << 30), x))
    tags = sorted(stats.tags)
    no_ranges = [t.id for t in exp.tags if t.id not in set(tags)] if "tags" in exp.data else []
    if no_ranges:
        ctx.warn(f"[[tags]] without any range in the raw logs: {', '.join(no_ranges)}")
    outside = [f["source"] for f in per_file if f["outside_experiment"]]
    if outside:
        ctx.warn(f"raw file(s) outside the experiment folder: {', '.join(outside)}")
    return {
        "tags_without_ranges": no_ranges,
        "lines_total": sum(f["lines_total"] for f in per_file),
        "lines_accepted": sum(f["lines_accepted"] for f in per_file),
        "lines_rejected": sum(f["lines_rejected"] for f in per_file),
        "rejected_by_reason": dict(sorted(rej.items())),
        "lines_skipped": sum(f["lines_skipped"] for f in per_file),
        "lines_skipped_by_kind": dict(sorted(skipped.items())),
        "sets": sum(f["sets"] for f in per_file),
        "ranges": stats.rows,
        "ranges_valid": stats.valid,
        "nodes": nodes,
        "ranges_by_node": {k: by_node[k] for k in nodes},
        "tags": tags,
        "twr_exchanges": int(sum(t.num_rows for t in tot.twr_tables)),
        "files": per_file,
    }


class _McapSets:
    """ingest.mcap: a RangeSet per set (pre-encoded JSON, the bulk of the file), written part
    by part, then a Log per rejected line at the time of the last set before it in its file."""

    def __init__(self, ctx: StageContext, rec):
        self.ctx, self.rec = ctx, rec
        self.tags = Interner()                      # tag -> its topic's number, in first-seen order
        self.nodes = Interner()                     # node -> number, across parts and files
        self.node_lists: dict[tuple, str] = {}      # node numbers -> the node list as JSON

    def write_sets(self, ranges: pa.Table) -> None:
        n = ranges.num_rows
        if not n:
            return
        si = ranges.column("set_index").to_numpy()
        bounds = np.flatnonzero(np.diff(si)) + 1
        starts = np.concatenate([[0], bounds]).astype(np.int64)
        ends = np.concatenate([bounds, [n]]).astype(np.int64)
        # readers bound times (|t| < 9.2e9 s, docs/ingest.md); the clip only keeps the cast safe
        t_pk = np.nan_to_num(ranges.column("t_package").to_numpy()[starts], nan=0.0)
        t_ns = np.round(np.clip(t_pk, 0.0, _rules.MAX_ABS_TIME_S) * 1e9).astype(np.int64)
        ts = menc.times(t_ns)
        t_l = t_ns.tolist()
        si_l = si[starts].tolist()
        line_l = ranges.column("line").to_numpy()[starts].tolist()
        tc, tv = parquet.dictionary_codes(ranges, "tag")
        topic = [self.tags.code(t) for t in tv[:-1]]
        topic_names = [f"/ranges/{t}" for t in self.tags.values]
        tag_json = [menc.jstr(t) for t in tv[:-1]]
        set_tag = tc[starts].tolist()
        nc, nv = parquet.dictionary_codes(ranges, "node")   # this part's codes -> the file's
        nc = np.array([self.nodes.code(x) for x in nv], np.int64)[nc].tolist()
        node_json = ["null" if x is None else menc.jstr(x) for x in self.nodes.values]
        dist_col = ranges.column("distance_m").to_numpy(zero_copy_only=False)
        valid_col = ranges.column("valid").to_numpy(zero_copy_only=False)
        node_lists, starts_l, ends_l = self.node_lists, starts.tolist(), ends.tolist()
        block = 1 << 14    # sets per progress step
        for lo in self.ctx.progress(range(0, len(starts), block), total=-(-len(starts) // block),
                                    description="ingest.mcap"):
            msgs, hi = [], min(lo + block, len(starts))
            r0, r1 = starts_l[lo], ends_l[hi - 1]     # this block's ranges, as texts
            dist = menc.nums(dist_col[r0:r1])
            valid = np.where(valid_col[r0:r1], "true", "false").tolist()
            for j in range(lo, hi):
                s, e = starts_l[j], ends_l[j]
                key = tuple(nc[s:e])
                nl = node_lists.get(key)
                if nl is None:
                    nl = node_lists[key] = ",".join(node_json[x] for x in key)
                s, e = s - r0, e - r0
                msgs.append(menc.range_set(ts[j], si_l[j], tag_json[set_tag[j]], nl, dist[s:e], valid[s:e], line_l[j]))
            self.rec.write_rows("uwbloc.RangeSet", topic_names, [topic[k] for k in set_tag[lo:hi]], t_l[lo:hi], msgs)

    def write_quarantine(self, qrows: list, qtimes: list[float]) -> None:
        for (sname, ln, rawb, reason, detail), qt in zip(qrows, qtimes):
            t = to_ns(min(max(qt, 0.0), _rules.MAX_ABS_TIME_S) if qt == qt else 0.0)
            text = f"{reason}: {detail or ''} | raw={rawb[:200]!r}"
            self.rec.write("/quarantine", "foxglove.Log", t,
                           {"timestamp": time_msg(t), "level": 3, "message": text, "name": "ingest",
                            "file": sname, "line": int(ln)})


def _table(s: dict) -> list[tuple[str, object]]:
    rej = ", ".join(f"{k} {v}" for k, v in s.get("rejected_by_reason", {}).items()) or "-"
    skip = ", ".join(f"{k} {v}" for k, v in s.get("lines_skipped_by_kind", {}).items()) or "-"
    return [
        ("lines", f"{s.get('lines_total')} total, {s.get('lines_accepted')} accepted, "
                  f"{s.get('lines_rejected')} rejected, {s.get('lines_skipped')} skipped"),
        ("rejected", rej),
        ("skipped", skip),
        ("sets", s.get("sets")),
        ("ranges", f"{s.get('ranges')} ({s.get('ranges_valid')} valid)"),
        ("nodes", ", ".join(s.get("nodes", [])) or "-"),
        ("files", len(s.get("files", []))),
    ]


register(Stage(
    name="ingest", run=_run,
    help="Read every raw log of the experiment: ranges, quarantine (every rejected line with its reason), MCAP.",
    kinds=("localization", "calibration"), inputs=_inputs, params=_params, table=_table,
    outputs=(Output("ranges.parquet", "one row per set and node"),
             Output("quarantine.parquet", "every rejected line, its bytes and reason"),
             Output("ingest.mcap", "the ranges as a recording"),
             Output("twr.parquet", "DS-TWR timestamp records (timestamp logs only)", always=False)),
))
