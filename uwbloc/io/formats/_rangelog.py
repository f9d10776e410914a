"""Shared machinery of the line-oriented range-log readers (uwbloc-serial, table43-csv).

A reader turns each data line into a *parsed line* (time, tag, ranges) or a line-level
rejection; this module then applies the checks that need more than one line or the
experiment (unknown tag, unknown node, absurd distance, duplicated line, time going
backwards), in that order, and assembles the per-range columns of
:class:`uwbloc.io.formats.ParsedLog`. Both the fast (vectorised) and the exact
(line-by-line) path of a reader feed the same :class:`LineBatch`, so the contextual
checks are one piece of code whatever path parsed a line.

Categorical columns (tag, node, reason, method) are returned as ``pyarrow``
dictionary arrays with small integer indices (ingest casts them to the table schema):
that keeps a reader's output small enough for the ingest memory target.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

from uwbloc.io.formats import _rules

# line-level reason codes (quarantine), in the order they are checked
INVALID_UTF8 = "invalid_utf8"
GARBAGE = "garbage_bytes"
TRUNCATED = "truncated_line"
HEADER_MISSING = "header_missing"
HEADER_VERSION = "header_unknown_version"
UNKNOWN_RECORD = "unknown_record"
BAD_CHECKSUM = "bad_checksum"
BAD_FIELD_COUNT = "bad_field_count"
BAD_VALUE = "bad_value"
DUPLICATE_NODE = "duplicate_node"
NEGATIVE = "negative_distance"
UNKNOWN_TAG = "unknown_tag"
UNKNOWN_NODE = "unknown_node"
ABSURD = "absurd_distance"
DUPLICATE_LINE = "duplicate_line"
TIME_BACKWARDS = "time_backwards"

LINE_REASONS = (INVALID_UTF8, GARBAGE, TRUNCATED, HEADER_MISSING, HEADER_VERSION, UNKNOWN_RECORD,
                BAD_CHECKSUM, BAD_FIELD_COUNT, BAD_VALUE, DUPLICATE_NODE, NEGATIVE, UNKNOWN_TAG,
                UNKNOWN_NODE, ABSURD, DUPLICATE_LINE, TIME_BACKWARDS)

# range-level reason (row kept, valid = false)
MISSING = "missing"

KIND_D = 0  # one line = one measurement set (D record, table43 row)
KIND_T = 1  # one line = one exchange of a set (T record)


class Interner:
    """Strings -> dense codes (first-seen order), shared by all chunks of one file."""

    def __init__(self) -> None:
        self.codes: dict[str, int] = {}
        self.values: list[str] = []

    def code(self, s: str) -> int:
        c = self.codes.get(s)
        if c is None:
            c = self.codes[s] = len(self.values)
            self.values.append(s)
        return c

    def remap(self, values: list[str]) -> np.ndarray:
        return np.array([self.code(v) for v in values], dtype=np.int32)


@dataclass
class LineBatch:
    """Parsed data lines of one chunk (or of a whole file), in line order.

    Per line: ``line`` (1-based), ``offset``/``length`` (bytes of the line in the file,
    without EOL, to re-read it), ``kind``, ``t``, ``tag`` (code), ``seq``, ``nrows``.
    Per range (``nrows`` consecutive entries per line): ``node`` (code), ``mm`` (int64,
    -1 = missing) for D lines. T lines carry their exchange in ``t_records`` (index in
    this batch -> (slot, n_slots, method, ts6)).
    """

    line: np.ndarray
    offset: np.ndarray
    length: np.ndarray
    kind: np.ndarray
    t: np.ndarray
    tag: np.ndarray
    seq: np.ndarray
    nrows: np.ndarray
    node: np.ndarray
    mm: np.ndarray
    t_records: dict[int, tuple] = field(default_factory=dict)

    @staticmethod
    def empty() -> "LineBatch":
        i8 = np.zeros(0, np.int64)
        return LineBatch(i8, i8, np.zeros(0, np.int32), np.zeros(0, np.int8), np.zeros(0), np.zeros(0, np.int32),
                         i8, np.zeros(0, np.int16), np.zeros(0, np.int32), i8)


_FIELDS = ("line", "offset", "length", "kind", "t", "tag", "seq", "nrows", "node", "mm")


def concat_batches(batches: list[LineBatch]) -> LineBatch:
    """One batch from several, in order; the parts' arrays are released (do not reuse them)."""
    if not batches:
        return LineBatch.empty()
    if len(batches) == 1:
        return batches[0]
    sizes = [len(b.line) for b in batches]
    cols = []
    for f in _FIELDS:   # field by field, releasing the parts: peak = total + one field
        cols.append(np.concatenate([getattr(b, f) for b in batches]))
        for b in batches:
            setattr(b, f, None)
    out = LineBatch(*cols)
    base = 0
    for b, size in zip(batches, sizes):
        for k, v in b.t_records.items():
            out.t_records[base + k] = v
        base += size
    return out


def merge_sorted(fast: list[LineBatch], exact: list[LineBatch]) -> LineBatch:
    """Merge two line-ordered batch lists (fast path, exact path) into one, in line order.

    The exact-path lines are few: they are inserted into the fast-path arrays field by field
    (``np.insert``), releasing the inputs as it goes. Consumes both lists' batches.
    """
    F = concat_batches(fast)
    X = concat_batches(exact)
    if len(X.line) == 0:
        return F
    if len(F.line) == 0:
        return X
    pos = np.searchsorted(F.line, X.line)
    f_rows = np.cumsum(F.nrows, dtype=np.int64)
    row_at = np.concatenate([[0], f_rows])[pos]           # row index of each insertion point
    rpos = np.repeat(row_at, X.nrows.astype(np.int64))
    cols = []
    for f in _FIELDS:
        at = rpos if f in ("node", "mm") else pos
        cols.append(np.insert(getattr(F, f), at, getattr(X, f)))
        setattr(F, f, None)
        setattr(X, f, None)
    out = LineBatch(*cols)
    out.t_records = {int(pos[k]) + k: v for k, v in X.t_records.items()}
    return out


def sort_batch(b: LineBatch) -> LineBatch:
    """Put a batch built from several sources (fast groups + exact path) in line order."""
    if len(b.line) < 2 or bool(np.all(b.line[1:] > b.line[:-1])):
        return b
    order = np.argsort(b.line, kind="stable")
    starts = np.zeros(len(b.line) + 1, np.int64)
    np.cumsum(b.nrows, out=starts[1:])
    rows = _expand(starts[:-1][order], b.nrows[order].astype(np.int64))
    inv = np.empty_like(order)
    inv[order] = np.arange(len(order))
    trec = {int(inv[k]): v for k, v in b.t_records.items()}
    return LineBatch(b.line[order], b.offset[order], b.length[order], b.kind[order], b.t[order], b.tag[order],
                     b.seq[order], b.nrows[order], b.node[rows], b.mm[rows], trec)


def _expand(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Concatenate ranges [s, s+c) for each (s, c), vectorised."""
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    ends = np.cumsum(counts)
    idx = np.ones(total, np.int64)
    nz = counts > 0
    s, c, e = starts[nz], counts[nz], ends[nz]
    idx[0] = s[0]
    # at each group boundary jump from the previous group's last index to the next start
    idx[e[:-1]] = s[1:] - (s[:-1] + c[:-1] - 1)
    return np.cumsum(idx)


@dataclass
class CheckOptions:
    anchors: list[str]                 # allowed node ids
    tags: list[str] | None             # allowed tag ids (None = any)
    max_distance_m: float


def contextual_checks(b: LineBatch, opts: CheckOptions, node_names: list[str], tag_names: list[str],
                      read_line, state: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Line-level checks that need the experiment or neighbouring lines.

    Returns ``(reason_code per line (int8, -1 = accepted), detail per line or None)``.
    Codes index :data:`CONTEXT_REASONS`. ``read_line(offset, length) -> bytes`` re-reads
    a line for the exact duplicate comparison.

    ``state`` (streaming, one segment of a file after another): ``{"cand": (t, seq, tag code,
    length, kind, offset) of the previous segment's last duplicate candidate or None,
    "tmax": latest accepted time so far}``; read, not updated (see :func:`segment_state`).
    """
    n = len(b.line)
    reason = np.full(n, -1, np.int8)
    if n == 0:
        return reason, np.zeros(0, object)
    row_start = np.cumsum(b.nrows, dtype=np.int64) - b.nrows
    has_rows = b.nrows > 0

    # a time that does not fit int64 nanoseconds (any path: the exact parser checks it too)
    reason[~_rules.time_ok(b.t)] = 5

    def any_per_line(rowflag: np.ndarray) -> np.ndarray:
        out = np.zeros(n, bool)
        if len(rowflag) and rowflag.any():
            out[has_rows] = np.logical_or.reduceat(rowflag, row_start[has_rows])
        return out

    if opts.tags is not None:
        ok_tag = np.array([t in set(opts.tags) for t in tag_names], dtype=bool)
        bad = ~ok_tag[b.tag] if len(ok_tag) else np.zeros(n, bool)
        reason[bad & (reason < 0)] = 0
    aset = set(opts.anchors)
    ok_node = np.array([x in aset for x in node_names], dtype=bool)
    if len(b.node):
        badrow = ~ok_node[b.node] if len(ok_node) else np.ones(len(b.node), bool)
        badline = any_per_line(badrow)
        del badrow
        reason[badline & (reason < 0)] = 1
        # absurd distances (D lines only: T distances are judged per exchange)
        max_mm = opts.max_distance_m * 1000.0
        badline = any_per_line(b.mm > max_mm)
        reason[badline & (reason < 0) & (b.kind == KIND_D)] = 2

    # duplicates: byte-identical to the previous candidate data line
    cand = np.flatnonzero(reason < 0)
    prev = state.get("cand") if state else None
    if prev is not None and len(cand):
        q = int(cand[0])
        if (b.t[q], b.seq[q], b.tag[q], b.length[q], b.kind[q]) == prev[:5] and \
                read_line(int(prev[5]), int(prev[3])) == read_line(int(b.offset[q]), int(b.length[q])):
            reason[q] = 3
    if len(cand) > 1:
        c0, c1 = cand[:-1], cand[1:]
        same = ((b.t[c0] == b.t[c1]) & (b.seq[c0] == b.seq[c1]) & (b.tag[c0] == b.tag[c1])
                & (b.length[c0] == b.length[c1]) & (b.kind[c0] == b.kind[c1]))
        for i in np.flatnonzero(same):
            p, q = int(c0[i]), int(c1[i])
            if read_line(int(b.offset[p]), int(b.length[p])) == read_line(int(b.offset[q]), int(b.length[q])):
                reason[q] = 3
    # time going backwards: before the latest time of the earlier candidate lines
    cand = np.flatnonzero(reason < 0)
    t0 = state["tmax"] if state else -np.inf
    if len(cand) > 1 or (len(cand) and t0 > -np.inf):
        tc = b.t[cand]
        prev_max = np.maximum.accumulate(np.concatenate([[t0], tc]))[:-1]
        back = tc < prev_max
        reason[cand[back]] = 4
    detail = np.full(n, None, object)
    return reason, detail


def segment_state(b: LineBatch, code: np.ndarray, cut: int, state: dict) -> dict:
    """The checks' state after lines ``[0, cut)`` of a checked segment (for the next one)."""
    out = dict(state)
    c = code[:cut]
    dupc = np.flatnonzero((c < 0) | (c == 3) | (c == 4))   # passed the per-line checks
    if len(dupc):
        i = int(dupc[-1])
        out["cand"] = (b.t[i], b.seq[i], b.tag[i], b.length[i], b.kind[i], int(b.offset[i]))
    nondup = (c < 0) | (c == 4)
    if nondup.any():
        out["tmax"] = max(float(state["tmax"]), float(b.t[:cut][nondup].max()))
    return out


def slice_batch(b: LineBatch, i0: int, i1: int, copy: bool = False) -> LineBatch:
    """Lines ``[i0, i1)`` of a batch (views, or copies), T records re-keyed."""
    row_start = np.zeros(len(b.line) + 1, np.int64)
    np.cumsum(b.nrows, out=row_start[1:])
    r0, r1 = int(row_start[i0]), int(row_start[i1])
    f = (lambda a: a.copy()) if copy else (lambda a: a)
    return LineBatch(f(b.line[i0:i1]), f(b.offset[i0:i1]), f(b.length[i0:i1]), f(b.kind[i0:i1]), f(b.t[i0:i1]),
                     f(b.tag[i0:i1]), f(b.seq[i0:i1]), f(b.nrows[i0:i1]), f(b.node[r0:r1]), f(b.mm[r0:r1]),
                     {k - i0: v for k, v in b.t_records.items() if i0 <= k < i1})


CONTEXT_REASONS = (UNKNOWN_TAG, UNKNOWN_NODE, ABSURD, DUPLICATE_LINE, TIME_BACKWARDS, _rules.TIME_OUT_OF_RANGE)


def context_detail(code: int, b: LineBatch, i: int, opts: CheckOptions, node_names: list[str],
                   tag_names: list[str], starts: np.ndarray, prev_t: float | None) -> str:
    """Human-readable detail of a contextual rejection (computed only for rejected lines)."""
    r = CONTEXT_REASONS[code]
    lo, hi = int(starts[i]), int(starts[i] + b.nrows[i])
    if r == UNKNOWN_TAG:
        return f"tag {tag_names[b.tag[i]]!r} is not in [[tags]] ({', '.join(opts.tags or [])})"
    if r == UNKNOWN_NODE:
        bad = [node_names[c] for c in b.node[lo:hi] if node_names[c] not in set(opts.anchors)]
        return f"node {bad[0]!r} is not an [[anchors]] id ({', '.join(opts.anchors)})"
    if r == ABSURD:
        m = int(b.mm[lo:hi].max())
        return f"distance {m / 1000.0:g} m > max_distance_m {opts.max_distance_m:g}"
    if r == DUPLICATE_LINE:
        return "identical to the previous data line"
    if r == _rules.TIME_OUT_OF_RANGE:
        return f"time {float(b.t[i])!r} s is not below {_rules.MAX_ABS_TIME_S:g} s"
    return f"time {float(b.t[i])!r} s is before {prev_t!r} s of an earlier line"


def assemble(b: LineBatch, accepted: np.ndarray, node_names: list[str], tag_names: list[str],
             t_rows: dict | None = None) -> dict:
    """Per-range columns of the accepted lines (set_index local to the file, 0..).

    Consumes ``b``: its arrays are released while the columns are built (only ``kind``,
    ``nrows`` and ``t_records`` are left). ``t_rows``: for T lines, ``line index -> (slot, n_slots, method, distance_m, reason)``
    as computed by the TWR conversion.
    """
    acc = np.flatnonzero(accepted)
    kind = b.kind[acc]
    nrows = b.nrows[acc].astype(np.int64)
    uniform = bool(len(acc)) and not np.any(kind == KIND_T) and bool(np.all(nrows == nrows[0]))
    # sets: every D line is a set; consecutive T lines of the same (tag, seq) form one set
    if uniform or not len(acc):
        set_of_line = np.arange(len(acc), dtype=np.int64)
    else:
        new = np.ones(len(acc), bool)
        sameT = (kind[1:] == KIND_T) & (kind[:-1] == KIND_T) & (b.tag[acc][1:] == b.tag[acc][:-1]) \
            & (b.seq[acc][1:] == b.seq[acc][:-1])
        new[1:] = ~sameT
        set_of_line = np.cumsum(new) - 1
    n_sets = int(set_of_line[-1] + 1) if len(acc) else 0
    n_lines = len(b.line)
    b.offset = b.length = b.seq = None
    # The batch's arrays are released as soon as they are converted: the reader's peak
    # memory is then about its output (a documented target, bench/bench_ingest.py).
    t_line = b.t[acc]
    b.t = None
    if np.any(kind == KIND_T):
        # a set's package time is the latest receive time of its records
        t_set = np.full(n_sets, -np.inf)
        np.maximum.at(t_set, set_of_line, t_line)
        t_line = t_set[set_of_line]
    all_acc = len(acc) == n_lines
    rowmask = None if all_acc else np.repeat(accepted, b.nrows.astype(np.int64))
    node = b.node.astype(_index_type(len(node_names)))
    b.node = None
    if rowmask is not None:
        node = node[rowmask]
    mm = b.mm if all_acc else b.mm[rowmask]
    b.mm = None
    del rowmask
    missing = mm < 0
    distance = mm.astype(np.float64)
    del mm
    distance /= 1000.0
    distance[missing] = np.nan
    rep = int(nrows[0]) if uniform else nrows
    t_package = _repeat(t_line, rep)
    del t_line
    set_index = _repeat(set_of_line.astype(np.int32), rep)
    tag = _repeat(b.tag[acc].astype(_index_type(len(tag_names))), rep)
    b.tag = None
    line = _repeat(b.line[acc].astype(np.int32), rep)
    b.line = None
    small = np.int8 if (len(acc) == 0 or int(nrows.max()) < 128) else np.int16
    if uniform:
        slot = np.tile(np.arange(1, rep + 1, dtype=small), len(acc))
        n_slots = np.full(len(distance), rep, small)
    else:
        first = np.repeat(np.cumsum(nrows) - nrows, nrows)
        slot = (np.arange(len(distance), dtype=np.int64) - first + 1).astype(np.int16)
        n_slots = np.repeat(nrows.astype(np.int16), nrows)
        del first
    valid = ~missing
    reason_codes = np.full(len(distance), -1, np.int8)          # index into reason_values
    reason_codes[missing] = 0
    reason_values = [MISSING]
    method_codes = np.zeros(len(distance), np.int8)                  # index into method_values
    method_values = ["reported"]
    if t_rows:
        # T lines have exactly one row each
        row_of_line = np.cumsum(nrows) - nrows
        rv = {MISSING: 0}
        mv = {"reported": 0}
        for j, li in enumerate(acc):
            if kind[j] != KIND_T:
                continue
            sl, ns, meth, dist, rsn = t_rows[int(li)]
            r = int(row_of_line[j])
            slot[r] = sl
            n_slots[r] = ns
            distance[r] = dist
            valid[r] = rsn is None
            if rsn is not None:
                reason_codes[r] = rv.setdefault(rsn, len(rv))
            else:
                reason_codes[r] = -1
            method_codes[r] = mv.setdefault(meth, len(mv))
        reason_values = list(rv)
        method_values = list(mv)
    cols = {
        "set_index": set_index,
        "t_package": t_package,
        "tag": dict_array(tag, tag_names),
        "node": dict_array(node, node_names),
        "slot": slot,
        "n_slots": n_slots,
        "distance_m": distance,
        "valid": valid,
        "reason": dict_array(reason_codes, reason_values, null_below=0),
        "method": dict_array(method_codes, method_values),
        "line": line,
    }
    return cols


def _repeat(x: np.ndarray, rep) -> np.ndarray:
    """np.repeat; for a scalar count via a broadcast copy (several times faster)."""
    if isinstance(rep, int):
        return np.broadcast_to(x[:, None], (len(x), rep)).reshape(-1)
    return np.repeat(x, rep)


def _index_type(n: int):
    return np.int8 if n < 127 else (np.int16 if n < 32767 else np.int32)


def dict_array(codes: np.ndarray, values: list[str], null_below: int | None = None) -> pa.DictionaryArray:
    """A dictionary array with the smallest index type that fits (negative code = null)."""
    t = _index_type(len(values))
    idx = np.asarray(codes).astype(t, copy=False)
    mask = (idx < 0) if null_below is not None else None
    ia = pa.array(idx, mask=mask) if mask is not None and mask.any() else pa.array(idx)
    return pa.DictionaryArray.from_arrays(ia, pa.array(values, type=pa.string()))
