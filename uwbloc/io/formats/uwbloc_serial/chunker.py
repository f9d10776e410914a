"""One uwbloc-serial file, chunk by chunk, into line batches: the two paths brought together.

:class:`Chunker` splits each chunk of complete lines at its line ends, gives the chunk to
the fast path (:mod:`.fast`, when enabled and the header is good) and every line the fast
path did not take to the exact path (:func:`.grammar.parse_line`), one line at a time. It
keeps the header check of line 1, the quarantine of lines rejected by the grammar, the
counts of skipped lines, and the batches of both paths in line order (merged by the reader).
"""

from __future__ import annotations

import numpy as np

from uwbloc.io.formats import _rangelog as R
from uwbloc.io.formats import _serial_jit   # numba only when its kernel is first asked for
from uwbloc.io.formats.uwbloc_serial import fast as fast_path
from uwbloc.io.formats.uwbloc_serial import grammar


class Chunker:
    """Parses one file chunk by chunk into LineBatches plus quarantine/skip records."""

    def __init__(self, fast: bool, engine: str = "auto"):
        self.fast = fast
        self.jit = _serial_jit if (engine in ("auto", "numba") and _serial_jit.get_kernel() is not None) else None
        if engine == "numba" and self.jit is None:
            raise RuntimeError("numba is not available")
        self.tags = R.Interner()
        self.nodes = R.Interner()
        self.quarantine: list[tuple[int, bytes, str, str | None]] = []
        self.skipped: dict[str, int] = {}
        self.batches: list[R.LineBatch] = []        # fast-path batches, in line order
        self.exact_batches: list[R.LineBatch] = []  # exact-path batches, in line order
        self.lines_total = 0
        self.header_state: str | None = None  # None until line 1 is seen; "ok" / reason
        self.header_info: dict[str, str] = {}
        self.fast_lines = 0

    # -- exact path for one line
    def exact(self, lineno: int, offset: int, raw: bytes, has_eol: bool, out: list) -> None:
        content = raw[:-1] if raw.endswith(b"\r") else raw
        if self.header_state is None:
            self.header_state = self._header(content)
        if self.header_state != "ok":
            self.quarantine.append((lineno, raw, self.header_state,
                                    "the file's first line is not a '#uwbloc-serial v1' header"
                                    if self.header_state == R.HEADER_MISSING else
                                    "the file's header names a version this reader does not know"))
            return
        if lineno == 1:
            self.skipped["header"] = self.skipped.get("header", 0) + 1
            return
        try:
            rec = grammar.parse_line(content, has_eol)
        except grammar.Reject as r:
            self.quarantine.append((lineno, raw, r.reason, r.detail))
            return
        if rec[0] == "skip":
            self.skipped[rec[1]] = self.skipped.get(rec[1], 0) + 1
            return
        out.append((lineno, offset, len(raw), rec))

    def _header(self, content: bytes) -> str:
        if not content.startswith(grammar.HEADER_PREFIX):
            return R.HEADER_MISSING
        m = grammar.RE_HEADER.fullmatch(content)
        if not m or int(m.group(1)) != grammar.VERSION:
            return R.HEADER_VERSION
        for kv in m.group(2).split():
            k, _, v = kv.partition(b"=")
            self.header_info[k.decode("ascii", "replace")] = v.decode("ascii", "replace")
        return "ok"

    def exact_batch(self, recs: list) -> R.LineBatch:
        n = len(recs)
        line = np.fromiter((r[0] for r in recs), np.int64, n)
        offset = np.fromiter((r[1] for r in recs), np.int64, n)
        length = np.fromiter((r[2] for r in recs), np.int32, n)
        kind = np.fromiter((R.KIND_D if r[3][0] == "D" else R.KIND_T for r in recs), np.int8, n)
        t = np.fromiter((r[3][1] for r in recs), np.float64, n)
        tag = np.fromiter((self.tags.code(r[3][2]) for r in recs), np.int32, n)
        seq = np.fromiter((min(r[3][3], 2**63 - 1) for r in recs), np.int64, n)
        nodes, mm, nrows, trec = [], [], [], {}
        for i, (_, _, _, rec) in enumerate(recs):
            if rec[0] == "D":
                nodes += [self.nodes.code(x) for x in rec[4]]
                mm += rec[5]
                nrows.append(len(rec[4]))
            else:
                nodes.append(self.nodes.code(rec[6]))
                mm.append(-1)
                nrows.append(1)
                trec[i] = (rec[4], rec[5], rec[7], rec[8])
        return R.LineBatch(line, offset, length, kind, t, tag, seq, np.array(nrows, np.int16),
                           np.array(nodes, np.int32), np.array(mm, np.int32), trec)

    # -- one chunk of complete lines (buf ends with \n), first line number lineno0
    def chunk(self, data: bytes, base_offset: int, lineno0: int) -> int:
        buf = np.frombuffer(data, np.uint8)
        nl = np.flatnonzero(buf == 10)
        n = len(nl)
        starts = np.empty(n, np.int64)
        starts[0] = 0
        starts[1:] = nl[:-1] + 1
        ends = nl.copy()
        cr = (ends > starts) & (buf[np.maximum(ends - 1, 0)] == 13)
        ends[cr] -= 1
        fast_ok = np.zeros(n, bool)
        if self.fast and self.header_state == "ok":
            fast_ok, part = fast_path.scan(buf, starts, ends, lineno0, base_offset, self.tags, self.nodes, self.jit)
            if part is not None:
                self.batches.append(part)
        recs: list = []
        for i in np.flatnonzero(~fast_ok):
            s, e = int(starts[i]), int(nl[i])
            self.exact(lineno0 + int(i), base_offset + s, data[s:e], True, recs)
        if recs:
            self.exact_batches.append(self.exact_batch(recs))
        self.fast_lines += int(fast_ok.sum())
        return n

