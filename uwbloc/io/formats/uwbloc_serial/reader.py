"""Reading one uwbloc-serial file: :func:`parse`, whole or as a stream of parts.

The file is read in chunks (``chunk_bytes``), so memory is the output columns plus one
chunk's temporaries, not the whole file. Each chunk goes to the :class:`.chunker.Chunker`
(fast and exact paths); then the checks that need the experiment or other lines (unknown
tag/node, absurd distance, duplicated line, time going backwards) run once on the merged
batch (:mod:`uwbloc.io.formats._rangelog`), the T records become distances (:mod:`.twr`)
and the columns of the ranges table are assembled. With ``segment_lines`` the same is done
segment by segment (:func:`_parse_stream`), with the same result.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from uwbloc.io import heap
from uwbloc.io.formats import ParsedLog
from uwbloc.io.formats import _rangelog as R
from uwbloc.io.formats.uwbloc_serial.chunker import Chunker
from uwbloc.io.formats.uwbloc_serial.twr import concat_twr, set_index_of_lines, twr_rows
from uwbloc.options.ingest import DEFAULT_MAX_DISTANCE_M

DEFAULT_CHUNK = 1 << 20
JIT_MIN_BYTES = 8 << 20   # engine "auto": the compiled kernel for files from this size on


def parse(path: str | Path, anchors: list[str], tags: list[str] | None = None,
          max_distance_m: float = DEFAULT_MAX_DISTANCE_M, twr=None, fast: bool = True,
          chunk_bytes: int = DEFAULT_CHUNK, engine: str = "auto", segment_lines: int | None = None) -> ParsedLog:
    """Parse one uwbloc-serial file.

    ``twr``: a ``TwrOptions`` or a callable returning one (called only when the file has
    T records); default: the ``[twr]`` defaults. ``segment_lines``: give the columns in
    parts of about that many lines (``ParsedLog.parts``) instead of all at once.
    """
    path = Path(path)
    if engine == "auto":
        # numba's import and kernel load cost ~1 s: worth it only for big files
        engine = "numba" if path.stat().st_size >= JIT_MIN_BYTES else "numpy"
    if segment_lines is not None:
        return _parse_stream(path, anchors, tags, max_distance_m, twr, fast, chunk_bytes, engine, segment_lines)
    ch = Chunker(fast, engine)
    with open(path, "rb") as fh:
        for _, next_line in _feed(ch, fh, chunk_bytes):
            pass
    lines_total = next_line - 1

    with open(path, "rb") as fh:
        def read_line(off: int, length: int) -> bytes:
            fh.seek(off)
            return fh.read(length)

        return _finish(ch, lines_total, anchors, tags, max_distance_m, twr, read_line, segment_lines)


def _feed(ch: Chunker, fh, chunk_bytes: int):
    """Read the open file in blocks of whole lines and hand them to ``ch``: line 1 through the
    exact path first (the header check), then each block's lines (fast or exact path), and a
    last line without LF at the end. Yields (lines the block added, number of the next line)
    after each block and once more at the end, so :func:`parse` reads the line count off the
    last item and :func:`_parse_stream` cuts segments on the counts. Blocks are dropped before
    each yield: a caller that works between blocks does not hold one."""
    lineno, offset = 1, 0
    rest = b""
    pending: list[bytes] = []   # blocks of one long line without LF (joined once: no quadratic copying)
    while True:
        block = fh.read(chunk_bytes)
        if not block:
            break
        cut = block.rfind(b"\n")
        if cut < 0:
            pending.append(block)
            continue
        data = b"".join([rest, *pending, block]) if pending else rest + block
        pending = []
        cut += len(data) - len(block)
        complete, rest = data[:cut + 1], data[cut + 1:]
        del data, block
        if ch.header_state is None:
            # line 1 goes through the exact path (header check) before the fast path runs
            e = complete.find(b"\n")
            ch.exact(1, 0, complete[:e], True, [])
            lineno, offset = 2, e + 1
            complete = complete[e + 1:]
            if not complete:
                continue
        nlines = ch.chunk(complete, offset, lineno)
        lineno += nlines
        offset += len(complete)
        del complete
        yield nlines, lineno
    if pending:
        rest = b"".join([rest, *pending])
    if rest:
        recs: list = []
        ch.exact(lineno, offset, rest, False, recs)
        if recs:
            ch.exact_batches.append(ch.exact_batch(recs))
        lineno += 1
    yield 0, lineno


def _finish(ch: Chunker, lines_total: int, anchors, tags, max_distance_m, twr, read_line,
            segment_lines: int | None = None) -> ParsedLog:
    heap.trim()
    b = R.merge_sorted(ch.batches, ch.exact_batches)
    ch.batches = ch.exact_batches = []
    heap.trim()
    opts = R.CheckOptions(list(anchors), list(tags) if tags is not None else None, float(max_distance_m))
    code, _ = R.contextual_checks(b, opts, ch.nodes.values, ch.tags.values, read_line)
    accepted = code < 0
    quarantine = list(ch.quarantine)
    rejected = np.flatnonzero(~accepted)
    if len(rejected):
        starts = np.zeros(len(b.line) + 1, np.int64)
        np.cumsum(b.nrows, out=starts[1:])
        # the latest accepted-so-far time before each line, for time_backwards details
        tmax = np.maximum.accumulate(np.where(code < 0, b.t, -np.inf)) if len(b.t) else b.t
        for i in rejected:
            i = int(i)
            prev = float(tmax[i - 1]) if i > 0 and np.isfinite(tmax[i - 1]) else None
            detail = R.context_detail(int(code[i]), b, i, opts, ch.nodes.values, ch.tags.values, starts, prev)
            raw = read_line(int(b.offset[i]), int(b.length[i]))
            quarantine.append((int(b.line[i]), raw, R.CONTEXT_REASONS[int(code[i])], detail))
        quarantine.sort(key=lambda q: q[0])
        del starts, tmax
    extras: dict = {"header": ch.header_info, "fast_path_lines": ch.fast_lines}
    t_rows = None
    acc_t = [i for i in b.t_records if accepted[i]]
    if acc_t:
        t_rows, twr_cols = twr_rows(b, acc_t, ch.nodes.values, ch.tags.values, twr, float(max_distance_m))
        # set_index of each exchange, as in the ranges table
        twr_cols["set_index"] = set_index_of_lines(b, accepted, acc_t)
        extras["twr"] = twr_cols
    n_acc = int(accepted.sum())
    cols = R.assemble(b, accepted, ch.nodes.values, ch.tags.values, t_rows)   # consumes b
    return ParsedLog(columns=cols, quarantine=quarantine, lines_total=lines_total,
                     lines_accepted=n_acc, skipped=dict(sorted(ch.skipped.items())), extras=extras)


def _parse_stream(path: Path, anchors, tags, max_distance_m, twr, fast, chunk_bytes, engine,
                  segment_lines: int) -> ParsedLog:
    """:func:`parse` as a stream: the file is read, checked and assembled segment by segment
    (about ``segment_lines`` lines each), so memory is one segment's, not the file's (issue 17:
    the ingest stage within 3x the file size). The returned log's ``parts`` yields each
    segment's columns; ``quarantine``, ``lines_accepted`` and the TWR extras grow as they are
    consumed, ``lines_total`` and ``skipped`` are final once ``parts`` is exhausted. The
    contextual checks carry their state (previous duplicate candidate, latest time) from one
    segment to the next, and a T-record set is never split (its lines wait for the next
    segment), so the result equals :func:`parse`'s (tests/test_hostile.py)."""
    ch = Chunker(fast, engine)
    log = ParsedLog(columns={}, quarantine=[], lines_total=0, lines_accepted=0, skipped=ch.skipped,
                    extras={"header": ch.header_info, "fast_path_lines": 0})
    opts = R.CheckOptions(list(anchors), list(tags) if tags is not None else None, float(max_distance_m))
    twr_parts: list[dict] = []

    def gen():
        state = {"cand": None, "tmax": -np.inf}
        carry: list = []
        set_base = 0
        with open(path, "rb") as fh, open(path, "rb") as fr:   # fr: re-reading lines, fh: reading on
            def read_line(off: int, length: int) -> bytes:
                fr.seek(off)
                return fr.read(length)

            def segment(final: bool):
                nonlocal state, carry, set_base
                # carried lines (T records among them) go with the exact-path batches: merge_sorted
                # keeps the T records of that side only (the fast path parses D records only)
                b = R.merge_sorted(ch.batches, carry + ch.exact_batches)
                ch.batches, ch.exact_batches, carry = [], [], []
                n = len(b.line)
                code, _ = R.contextual_checks(b, opts, ch.nodes.values, ch.tags.values, read_line, state)
                accepted = code < 0
                cut = n
                acc = np.flatnonzero(accepted)
                if not final and len(acc) and b.kind[acc[-1]] == R.KIND_T:
                    j = len(acc) - 1     # the last set is T records: it may go on in the next segment
                    while j > 0 and b.kind[acc[j - 1]] == R.KIND_T and b.tag[acc[j - 1]] == b.tag[acc[-1]] \
                            and b.seq[acc[j - 1]] == b.seq[acc[-1]]:
                        j -= 1
                    cut = int(acc[j])
                first_carried = int(b.line[cut]) if cut < n else None
                tmax0 = state["tmax"]
                new_state = R.segment_state(b, code, cut, state)
                if cut < n:
                    carry = [R.slice_batch(b, cut, n, copy=True)]
                    b = R.slice_batch(b, 0, cut)
                    code, accepted = code[:cut], accepted[:cut]
                q = [e for e in ch.quarantine if first_carried is None or e[0] < first_carried]
                ch.quarantine = [e for e in ch.quarantine if first_carried is not None and e[0] >= first_carried]
                rejected = np.flatnonzero(~accepted)
                if len(rejected):
                    starts = np.zeros(len(b.line) + 1, np.int64)
                    np.cumsum(b.nrows, out=starts[1:])
                    tmax = np.maximum.accumulate(np.where(accepted, b.t, -np.inf))
                    tmax = np.maximum(tmax, tmax0)
                    for i in rejected.tolist():
                        pv = float(tmax[i - 1]) if i > 0 else float(tmax0)
                        prev = pv if np.isfinite(pv) else None
                        detail = R.context_detail(int(code[i]), b, i, opts, ch.nodes.values, ch.tags.values, starts, prev)
                        q.append((int(b.line[i]), read_line(int(b.offset[i]), int(b.length[i])),
                                  R.CONTEXT_REASONS[int(code[i])], detail))
                q.sort(key=lambda e: e[0])
                log.quarantine.extend(q)
                state = new_state
                t_rows = None
                acc_t = [i for i in b.t_records if accepted[i]]
                if acc_t:
                    t_rows, twr_cols = twr_rows(b, acc_t, ch.nodes.values, ch.tags.values, twr,
                                                float(max_distance_m))
                    twr_cols["set_index"] = set_index_of_lines(b, accepted, acc_t) + set_base
                    twr_parts.append(twr_cols)
                log.lines_accepted += int(accepted.sum())
                cols = R.assemble(b, accepted, ch.nodes.values, ch.tags.values, t_rows)   # consumes b
                si = cols["set_index"].astype(np.int64)
                if len(si):
                    set_base_next = set_base + int(si[-1]) + 1
                    si += set_base
                    set_base = set_base_next
                cols["set_index"] = si
                heap.trim()
                return cols

            pending_lines = 0
            for nlines, next_line in _feed(ch, fh, chunk_bytes):
                pending_lines += nlines
                if pending_lines >= segment_lines:
                    pending_lines = 0
                    yield segment(False)
            log.lines_total = next_line - 1
            yield segment(True)
        log.extras["fast_path_lines"] = ch.fast_lines
        if twr_parts:
            log.extras["twr"] = concat_twr(twr_parts)

    log.parts = gen()
    return log
