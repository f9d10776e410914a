"""Reader of the uwbloc serial log, format ``uwbloc-serial`` (docs/raw-log-format.md).

Two paths, one result:

- the **fast path** works on whole chunks of the file with numpy: it finds line ends,
  separators and checksums for all lines at once and parses the D records of the common
  shape (``D,t,tag,seq,node=mm,...*HH``, printable ASCII, fields of bounded length);
- the **exact path** (:func:`parse_line`) parses one line at a time with the full
  grammar and gives every rejected line its reason code. The fast path never rejects a
  line: whatever it cannot prove well-formed goes to the exact path.

Both feed a :class:`~uwbloc.io.formats._rangelog.LineBatch`; the checks that need the
experiment or other lines (unknown tag/node, absurd distance, duplicated line, time going
backwards) run once on it (:mod:`uwbloc.io.formats._rangelog`). ``parse(..., fast=False)``
runs the exact path on every line; the tests check that both give identical results.

The file is read in chunks (``chunk_bytes``), so memory is the output columns plus one
chunk's temporaries, not the whole file.

Numbers: a time ``123.456`` is read as ``123456 / 10**3`` in float64 (both exact, the
division correctly rounded: identical to ``float("123.456")``); distances are integer
millimetres, ``distance_m = mm / 1000``.
"""

from __future__ import annotations

import ctypes
import re
from pathlib import Path

import numpy as np
import pyarrow as pa

from uwbloc.io.formats import ParsedLog, range_reader
from uwbloc.io.formats import _rangelog as R
from uwbloc.io.formats import _rules, _serial_jit   # numba only when its kernel is first asked for
from uwbloc.options.ingest import DEFAULT_MAX_DISTANCE_M, ingest_options
from uwbloc.options.twr import TwrOptions, convert, twr_options
from uwbloc.schemas.twr import RANGE_METHOD

VERSION = 1
HEADER_PREFIX = b"#uwbloc-serial"
DEFAULT_CHUNK = 1 << 20
JIT_MIN_BYTES = 8 << 20   # engine "auto": the compiled kernel for files from this size on
STREAM_MIN_BYTES = 32 << 20   # read(): from this size on the columns come in parts (ingest memory)
SEGMENT_LINES = 1 << 18       # lines per part

_ID = rb"[A-Za-z0-9_.\-]+"
_RE_TIME = re.compile(rb"\d+(?:\.\d+)?")
_RE_ID = re.compile(_ID)
_RE_UINT = re.compile(rb"\d+")
_RE_NEG = re.compile(rb"-\d+")
_RE_HEADER = re.compile(rb"#uwbloc-serial v(\d+)((?: [\x21-\x3c\x3e-\x7e]+=[\x21-\x7e]*)*) ?")
_T_METHODS = (b"ss", b"ds", b"sds", b"cfg")
_HEX = b"0123456789abcdefABCDEF"

# byte classes for the fast path: 1 = may appear in a fast D line
_OK = np.zeros(256, np.uint8)
for _c in b"0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz_-.,=*\n":
    _OK[_c] = 1
_HEXVAL = np.full(256, 255, np.uint8)
for _i, _c in enumerate(b"0123456789ABCDEF"):
    _HEXVAL[_c] = _i
for _i, _c in enumerate(b"abcdef"):
    _HEXVAL[_c] = 10 + _i


class Reject(Exception):
    def __init__(self, reason: str, detail: str | None = None):
        self.reason, self.detail = reason, detail


def xor(b: bytes) -> int:
    x = 0
    for c in b:
        x ^= c
    return x


def _time(s: bytes) -> float:
    if not _RE_TIME.fullmatch(s):
        raise Reject(R.BAD_VALUE, f"time {s!r} is not a decimal number of seconds")
    ip, _, fp = s.partition(b".")
    digits = ip + fp
    if len(digits) > 15:
        raise Reject(R.BAD_VALUE, f"time {s!r} has more than 15 significant digits")
    t = int(digits) / 10.0 ** len(fp)
    if not _rules.time_ok(t):
        raise Reject(_rules.TIME_OUT_OF_RANGE, f"time {s.decode()} s is not below {_rules.MAX_ABS_TIME_S:g} s")
    return t


def _uint(s: bytes, what: str, maxlen: int = 18) -> int:
    if not _RE_UINT.fullmatch(s) or len(s) > maxlen:
        raise Reject(R.BAD_VALUE, f"{what} {s!r} is not an unsigned integer (<= {maxlen} digits)")
    return int(s)


def _ident(s: bytes, what: str) -> str:
    if not _RE_ID.fullmatch(s):
        raise Reject(R.BAD_VALUE, f"{what} {s!r} is not an id (letters, digits, _ . -)")
    return s.decode("ascii")


def parse_line(b: bytes, has_eol: bool = True):
    """Exact parse of one line (without its EOL; a trailing CR removed).

    Returns ``("skip", kind)``, ``("D", t, tag, seq, nodes, mm)`` or
    ``("T", t, tag, seq, slot, n_slots, node, method, ts6)``; raises :class:`Reject`.
    """
    if len(b) > _rules.MAX_LINE_BYTES:
        raise Reject(_rules.LINE_TOO_LONG, f"{len(b)} bytes > {_rules.MAX_LINE_BYTES}")
    try:
        b.decode("utf-8")
    except UnicodeDecodeError as e:
        raise Reject(R.INVALID_UTF8, f"byte {b[e.start]:#04x} at column {e.start + 1}") from None
    if not b:
        return ("skip", "blank")
    bad = next((i for i, c in enumerate(b) if c < 0x20 or c > 0x7E), None)
    if b[:1] == b"#":
        if bad is not None:
            raise Reject(R.GARBAGE, f"byte {b[bad]:#04x} at column {bad + 1} in a comment")
        if b.startswith(HEADER_PREFIX):
            m = _RE_HEADER.fullmatch(b)
            if not m or int(m.group(1)) != VERSION:
                raise Reject(R.HEADER_VERSION, f"header {b[:40]!r}: this reader knows v{VERSION}")
            return ("skip", "header")
        return ("skip", "comment")
    if bad is not None:
        raise Reject(R.GARBAGE, f"byte {b[bad]:#04x} at column {bad + 1}")
    letter = b[:1]
    if not (letter.isalpha() and letter.isupper()) or (len(b) > 1 and b[1:2] != b","):
        raise Reject(R.GARBAGE, "not a record (a record starts with its letter and a comma)")
    if letter not in (b"D", b"T"):
        raise Reject(R.UNKNOWN_RECORD, f"record type {letter.decode()!r} (known: D, T)")
    star = b.rfind(b"*")
    body = b
    has_cs = star >= 0
    if has_cs:
        cs = b[star + 1:]
        body = b[:star]
        if len(cs) < 2 and not has_eol:
            raise Reject(R.TRUNCATED, "ends inside the checksum (no line end at end of file)")
        if len(cs) != 2 or any(c not in _HEX for c in cs):
            raise Reject(R.BAD_CHECKSUM, f"checksum {cs!r} is not two hex digits")
        if int(cs, 16) != xor(body):
            raise Reject(R.BAD_CHECKSUM, f"checksum {cs.decode()} != computed {xor(body):02X}")
    elif not has_eol:
        raise Reject(R.TRUNCATED, "last line has no line end and no checksum")
    if body.endswith((b",", b"=")) and not has_cs:
        raise Reject(R.TRUNCATED, "ends inside a field")
    f = body.split(b",")
    if len(f) > _rules.MAX_FIELDS:
        raise Reject(_rules.TOO_MANY_FIELDS, f"{len(f)} fields > {_rules.MAX_FIELDS}")
    if letter == b"D":
        if len(f) < 5:
            raise Reject(R.BAD_FIELD_COUNT, f"{len(f)} fields; a D record has D,t,tag,seq and >= 1 node=mm")
        t = _time(f[1])
        tag = _ident(f[2], "tag")
        seq = _uint(f[3], "seq")
        nodes, mm, neg = [], [], None
        for k, fld in enumerate(f[4:]):
            node, eq, val = fld.partition(b"=")
            if not eq:
                raise Reject(R.BAD_VALUE, f"field {k + 5} {fld[:20]!r} is not node=mm")
            nodes.append(_ident(node, "node"))
            if val == b"-":
                mm.append(-1)
            elif _RE_NEG.fullmatch(val):
                neg = neg or f"node {nodes[-1]}: {val.decode()} mm"
                mm.append(-1)
            else:
                mm.append(_uint(val, f"distance of node {nodes[-1]}", 9))
        if len(set(nodes)) != len(nodes):
            dup = next(n for n in nodes if nodes.count(n) > 1)
            raise Reject(R.DUPLICATE_NODE, f"node {dup} appears twice in one set")
        if neg:
            raise Reject(R.NEGATIVE, neg)
        return ("D", t, tag, seq, nodes, mm)
    # T record
    if len(f) != 14:  # T,t,tag,seq,slot,n_slots,node,method + six timestamps
        raise Reject(R.BAD_FIELD_COUNT, f"{len(f)} fields; a T record has 14")
    t = _time(f[1])
    tag = _ident(f[2], "tag")
    seq = _uint(f[3], "seq")
    slot = _uint(f[4], "slot", 4)
    n_slots = _uint(f[5], "n_slots", 4)
    if not (1 <= slot <= n_slots):
        raise Reject(R.BAD_VALUE, f"slot {slot} not in 1..n_slots={n_slots}")
    node = _ident(f[6], "node")
    if f[7] not in _T_METHODS:
        raise Reject(R.BAD_VALUE, f"method {f[7][:10]!r} (known: ss, ds, sds, cfg)")
    ts = []
    for name, v in zip(("poll_tx", "poll_rx", "resp_tx", "resp_rx", "final_tx", "final_rx"), f[8:]):
        ts.append(-1 if v == b"-" else _uint(v, name))
    return ("T", t, tag, seq, slot, n_slots, node, f[7].decode(), tuple(ts))


# --------------------------------------------------------------------------------------
# fast path: SWAR (SIMD-within-a-register) parsing on unaligned 8-byte windows

_U = np.uint64
_M30 = _U(0x3030303030303030)
_MF0 = _U(0xF0F0F0F0F0F0F0F0)
_M0F = _U(0x0F0F0F0F0F0F0F0F)
_M06 = _U(0x0606060606060606)
# LOW[L]: mask of the 8 - L low bytes (the bytes before an L-digit field ending a window)
_LOW = np.array([(1 << (8 * (8 - L))) - 1 if L < 8 else 0 for L in range(9)], dtype=np.uint64)
# KEEP[L]: mask of the L low bytes (an L-byte field starting a window)
_KEEP = np.array([(1 << (8 * L)) - 1 if L < 8 else (1 << 64) - 1 for L in range(9)], dtype=np.uint64)
_POW10 = 10.0 ** np.arange(23)
_IPOW10 = np.array([10 ** k for k in range(19)], dtype=np.int64)


def _windows(pbuf: np.ndarray) -> np.ndarray:
    """Every 8-byte window of the padded buffer as one little-endian uint64 (a view)."""
    return np.ndarray(shape=(len(pbuf) - 7,), dtype="<u8", buffer=pbuf, strides=(1,))


def _swar8(W: np.ndarray, e: np.ndarray, L: np.ndarray):
    """Decimal fields of 1..8 digits ending at ``e`` (exclusive) -> (int64, ok)."""
    Lc = np.clip(L, 0, 8)
    w = W[e]                                   # window [e-8, e) in buffer coordinates
    low = _LOW[Lc]
    v = (w & ~low) | (_M30 & low)
    ok = ((v & _MF0) == _M30) & ((((v & _M0F) + _M06) & _MF0) == 0) & (L >= 1) & (L <= 8)
    v = v - _M30
    v = ((v * _U(10)) + (v >> _U(8))) & _U(0x00FF00FF00FF00FF)
    v = ((v * _U(100)) + (v >> _U(16))) & _U(0x0000FFFF0000FFFF)
    v = ((v * _U(10000)) + (v >> _U(32))) & _U(0x00000000FFFFFFFF)
    return v.astype(np.int64), ok


_M01 = _U(0x0101010101010101)
_M80 = _U(0x8080808080808080)


def _byte_pos(w: np.ndarray, byte: int, highest: bool):
    """Position (0..7) of ``byte`` in each 8-byte window, and whether it was found.

    Zero-byte detection on ``x = w ^ byte*0x01..``: ``(x - 0x01..) & ~x & 0x80..`` sets the
    top bit of every zero byte of ``x``; a borrow can add a false hit only *above* a true
    one. ``highest=False``: the lowest hit (always true). ``highest=True``: found only when
    there is exactly one hit (so the one occurrence); anything else goes to the exact path.
    """
    x = w ^ _U(byte * 0x0101010101010101)
    y = (x - _M01) & ~x & _M80
    if highest:
        found = (y != 0) & ((y & (y - _U(1))) == 0)   # exactly one hit
        bit = y
    else:
        found = y != 0
        bit = y & (~y + _U(1))                        # lowest hit: always a true one
    exp = np.frexp(np.where(found, bit, _U(1)).astype(np.float64))[1] - 1   # bit index 8p+7
    return (exp >> 3).astype(np.int64), found


def _swar_uint(W, s, e, maxlen: int):
    """Decimal fields [s, e) of 1..maxlen (<= 16) digits -> (int64, ok)."""
    L = e - s
    lo_len = np.minimum(L, 8)
    lo, ok = _swar8(W, e, lo_len)
    ok &= (L >= 1) & (L <= maxlen)
    hi_len = L - lo_len
    if np.any(hi_len > 0):
        big = hi_len > 0
        hi, okh = _swar8(W, e - 8, np.where(big, hi_len, 1))
        ok &= ~big | okh
        lo = np.where(big, hi * 100_000_000 + lo, lo)
    return lo, ok


def _swar_time(W, s, e):
    """``digits[.digits]`` fields -> (float64, ok); same value as the exact path's."""
    L = e - s
    p, one = _byte_pos(W[e], 46, True)          # the dot among the last 8 bytes [e-8, e)
    dot_in = one & (p >= 8 - np.minimum(L, 8))  # inside the field
    dot = np.where(dot_in, e - 8 + p, e)
    ok_shape = dot_in | (L <= 8)                # no dot: the whole field was in the window
    has = dot < e
    ip, ok = _swar_uint(W, s, dot, 15)
    flen = np.where(has, e - dot - 1, 0)
    fp, okf = _swar_uint(W, dot + 1, e, 8)
    ok &= ~has | okf
    fp = np.where(has, fp, 0)
    ok &= ((dot - s) + flen) <= 15
    ok &= ok_shape
    val = ip * _IPOW10[np.clip(flen, 0, 18)] + fp
    t = val.astype(np.float64) / _POW10[np.clip(flen, 0, 22)]
    return t, ok


def _swar_ids(W, s, e, interner: R.Interner):
    """Identifier fields [s, e) of 1..7 bytes -> (codes int32 via ``interner``, ok).

    Key = the field's bytes and its length in one uint64; keys are hashed by Arrow's
    dictionary_encode, the (few) distinct values checked against the id grammar.
    """
    import pyarrow.compute as pc  # lazy: 0.09 s of every command's start-up
    L = e - s
    ok = (L >= 1) & (L <= 7)
    Lc = np.clip(L, 0, 7)
    key = (W[s + 8] & _KEEP[Lc]) | (Lc.astype(np.uint64) << _U(56))
    enc = pc.dictionary_encode(pa.array(key))
    keys = enc.dictionary.to_numpy()
    idx = np.asarray(enc.indices, dtype=np.int32)
    codes = np.empty(len(keys), np.int32)
    good = np.ones(len(keys), bool)
    for j, kk in enumerate(keys.tolist()):
        ln = kk >> 56
        raw = (kk & ((1 << 56) - 1)).to_bytes(8, "little")[:ln]
        if ln < 1 or not _RE_ID.fullmatch(raw):
            good[j] = False
            codes[j] = -1
        else:
            codes[j] = interner.code(raw.decode("ascii"))
    return codes[idx], ok & good[idx]


class _Chunker:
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
            rec = parse_line(content, has_eol)
        except Reject as r:
            self.quarantine.append((lineno, raw, r.reason, r.detail))
            return
        if rec[0] == "skip":
            self.skipped[rec[1]] = self.skipped.get(rec[1], 0) + 1
            return
        out.append((lineno, offset, len(raw), rec))

    def _header(self, content: bytes) -> str:
        if not content.startswith(HEADER_PREFIX):
            return R.HEADER_MISSING
        m = _RE_HEADER.fullmatch(content)
        if not m or int(m.group(1)) != VERSION:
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
            fast_ok, part = self._fast(buf, starts, ends, lineno0, base_offset)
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

    def _fast(self, buf, starts, ends, lineno0, base_offset):
        if self.jit is None:
            return self._fast_numpy(buf, starts, ends, lineno0, base_offset)
        ok, t, seq, tag, nrows, node, mm, tkeys, nkeys = self.jit.scan(buf, starts, ends)
        good = np.flatnonzero(ok)
        if not len(good):
            return ok, None
        tmap = self.tags.remap([self.jit.key_to_str(int(k)) for k in tkeys])
        nmap = self.nodes.remap([self.jit.key_to_str(int(k)) for k in nkeys])
        m = len(good)
        b = R.LineBatch(
            line=(lineno0 + good).astype(np.int64), offset=(base_offset + starts[good]).astype(np.int64),
            length=(ends[good] - starts[good] + cr_len(buf, ends, good)).astype(np.int32),
            kind=np.zeros(m, np.int8), t=t[good], tag=tmap[tag[good]], seq=seq[good], nrows=nrows[good],
            node=nmap[node], mm=mm)
        return ok, b

    def _fast_numpy(self, buf, starts, ends, lineno0, base_offset):
        n = len(starts)
        last = len(buf) - 1
        pbuf = np.zeros(len(buf) + 16, np.uint8)
        pbuf[8:-8] = buf
        W = _windows(pbuf)
        L = ends - starts
        S = np.maximum(ends - 3, 0)
        cand = (L >= 12) & (buf[starts] == 68) & (buf[np.minimum(starts + 1, last)] == 44) & (buf[S] == 42)
        h1 = _HEXVAL[buf[np.minimum(S + 1, last)]]
        h2 = _HEXVAL[buf[np.minimum(S + 2, last)]]
        cand &= (h1 < 16) & (h2 < 16)
        commas = np.flatnonzero(buf == 44)
        c0 = np.empty(n + 1, np.int64)
        c0[:-1] = np.searchsorted(commas, starts)
        c0[-1] = len(commas)
        nc = np.diff(c0)
        K = nc - 3
        cand &= (K >= 1) & (K <= 255)
        ci = np.flatnonzero(cand)
        if not len(ci):
            return cand, None
        # checksums: xor over [start, star) of each candidate line
        idx = np.empty(2 * len(ci), np.int64)
        idx[0::2] = starts[ci]
        idx[1::2] = S[ci]
        x = np.bitwise_xor.reduceat(buf, idx)[0::2]
        cand[ci] &= x == ((h1[ci] << 4) | h2[ci])
        okall = cand
        batches = []
        for k in np.unique(K[cand]).tolist():
            g = np.flatnonzero(cand & (K == k))
            cg = c0[g]
            if len(g) > 1 and cg[-1] - cg[0] == (len(g) - 1) * (3 + k) and bool(np.all(np.diff(cg) == 3 + k)):
                C = commas[cg[0]:cg[0] + len(g) * (3 + k)].reshape(len(g), 3 + k)   # adjacent lines: a view
            else:
                C = commas[cg[:, None] + np.arange(3 + k)]
            fs = C[:, 3:] + 1                                  # node field starts
            p, one = _byte_pos(W[(fs + 8).ravel()], 61, False)  # '=' in the first 8 bytes
            E = (fs.ravel() + p).reshape(-1, k)
            nxt = np.empty((len(g), k), np.int64)
            nxt[:, :-1] = C[:, 4:]
            nxt[:, -1] = S[g]
            ok = np.all(one.reshape(-1, k) & (E > C[:, 3:]) & (E < nxt), axis=1)
            t, okt = _swar_time(W, C[:, 0] + 1, C[:, 1])
            seq, oks = _swar_uint(W, C[:, 2] + 1, C[:, 3], 16)
            tag, okg = _swar_ids(W, C[:, 1] + 1, C[:, 2], self.tags)
            ok &= okt & oks & okg
            node, okn = _swar_ids(W, (C[:, 3:] + 1).ravel(), E.ravel(), self.nodes)
            ms, me = E.ravel() + 1, nxt.ravel()
            dash = (me - ms == 1) & (buf[ms] == 45)
            mm, okm = _swar_uint(W, ms, me, 8)
            mm[dash] = -1
            ok &= (okn & (okm | dash)).reshape(-1, k).all(axis=1)
            node = node.reshape(-1, k)
            if k > 1:  # a node twice in one set: exact path
                srt = np.sort(node, axis=1)
                ok &= ~np.any(srt[:, 1:] == srt[:, :-1], axis=1)
            okall[g[~ok]] = False
            good = g[ok]
            if not len(good):
                continue
            m = len(good)
            batches.append(R.LineBatch(
                line=(lineno0 + good).astype(np.int64), offset=(base_offset + starts[good]).astype(np.int64),
                length=(ends[good] - starts[good] + cr_len(buf, ends, good)).astype(np.int32),
                kind=np.zeros(m, np.int8), t=t[ok], tag=tag[ok], seq=seq[ok],
                nrows=np.full(m, k, np.int16), node=node[ok].ravel(), mm=mm.reshape(-1, k)[ok].ravel().astype(np.int32)))
        if not batches:
            return okall, None
        b = R.concat_batches(batches)
        return okall, R.sort_batch(b) if len(batches) > 1 else b


def cr_len(buf, ends, idx):
    """1 where the line content is followed by a CR (part of the raw line), else 0."""
    return (buf[ends[idx]] == 13).astype(np.int64)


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
    ch = _Chunker(fast, engine)
    lineno = 1
    offset = 0
    with open(path, "rb") as fh:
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
            if ch.header_state is None:
                # line 1 goes through the exact path (header check) before the fast path runs
                e = complete.find(b"\n")
                recs: list = []
                ch.exact(1, 0, complete[:e], True, recs)
                lineno, offset = 2, e + 1
                complete = complete[e + 1:]
                if not complete:
                    continue
            nlines = ch.chunk(complete, offset, lineno)
            lineno += nlines
            offset += len(complete)
        if pending:
            rest = b"".join([rest, *pending])
        if rest:
            recs = []
            ch.exact(lineno, offset, rest, False, recs)
            if recs:
                ch.exact_batches.append(ch.exact_batch(recs))
            lineno += 1
    lines_total = lineno - 1

    with open(path, "rb") as fh:
        def read_line(off: int, length: int) -> bytes:
            fh.seek(off)
            return fh.read(length)

        return _finish(ch, lines_total, anchors, tags, max_distance_m, twr, read_line, segment_lines)


def _trim_heap() -> None:
    """Give freed heap memory back to the OS (glibc): the chunk temporaries of the fast
    path leave the heap fragmented, which would count in the peak RSS of what follows."""
    global _MALLOC_TRIM
    if _MALLOC_TRIM is None:
        try:
            _MALLOC_TRIM = ctypes.CDLL("libc.so.6").malloc_trim
        except (OSError, AttributeError):
            _MALLOC_TRIM = False
    if _MALLOC_TRIM:
        _MALLOC_TRIM(0)


_MALLOC_TRIM = None


def _finish(ch: _Chunker, lines_total: int, anchors, tags, max_distance_m, twr, read_line,
            segment_lines: int | None = None) -> ParsedLog:
    _trim_heap()
    b = R.merge_sorted(ch.batches, ch.exact_batches)
    ch.batches = ch.exact_batches = []
    _trim_heap()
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
        t_rows, twr_cols = _twr_rows(b, acc_t, ch, twr, float(max_distance_m))
        # set_index of each exchange, as in the ranges table
        twr_cols["set_index"] = _set_index_of_lines(b, accepted, acc_t)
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
    ch = _Chunker(fast, engine)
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
                    t_rows, twr_cols = _twr_rows(b, acc_t, ch, twr, float(max_distance_m))
                    twr_cols["set_index"] = _set_index_of_lines(b, accepted, acc_t) + set_base
                    twr_parts.append(twr_cols)
                log.lines_accepted += int(accepted.sum())
                cols = R.assemble(b, accepted, ch.nodes.values, ch.tags.values, t_rows)   # consumes b
                si = cols["set_index"].astype(np.int64)
                if len(si):
                    set_base_next = set_base + int(si[-1]) + 1
                    si += set_base
                    set_base = set_base_next
                cols["set_index"] = si
                _trim_heap()
                return cols

            lineno, offset, pending_lines = 1, 0, 0
            rest = b""
            pending: list[bytes] = []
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
                del data
                if ch.header_state is None:
                    e = complete.find(b"\n")
                    ch.exact(1, 0, complete[:e], True, [])
                    lineno, offset = 2, e + 1
                    complete = complete[e + 1:]
                    if not complete:
                        continue
                nlines = ch.chunk(complete, offset, lineno)
                lineno += nlines
                offset += len(complete)
                pending_lines += nlines
                del complete
                if pending_lines >= segment_lines:
                    pending_lines = 0
                    yield segment(False)
            if pending:
                rest = b"".join([rest, *pending])
            if rest:
                recs: list = []
                ch.exact(lineno, offset, rest, False, recs)
                if recs:
                    ch.exact_batches.append(ch.exact_batch(recs))
                lineno += 1
            log.lines_total = lineno - 1
            yield segment(True)
        log.extras["fast_path_lines"] = ch.fast_lines
        if twr_parts:
            log.extras["twr"] = _concat_twr(twr_parts)

    log.parts = gen()
    return log


def _concat_twr(parts: list[dict]) -> dict:
    out = {}
    for k in parts[0]:
        vs = [p[k] for p in parts]
        out[k] = pa.concat_arrays(vs) if isinstance(vs[0], pa.Array) else np.concatenate([np.asarray(v) for v in vs])
    return out


def _set_index_of_lines(b: R.LineBatch, accepted: np.ndarray, which: list[int]) -> np.ndarray:
    acc = np.flatnonzero(accepted)
    kind = b.kind[acc]
    new = np.ones(len(acc), bool)
    if len(acc) > 1:
        new[1:] = ~((kind[1:] == R.KIND_T) & (kind[:-1] == R.KIND_T) & (b.tag[acc][1:] == b.tag[acc][:-1])
                    & (b.seq[acc][1:] == b.seq[acc][:-1]))
    set_of = np.cumsum(new) - 1
    pos = np.searchsorted(acc, np.asarray(which, np.int64))
    return set_of[pos].astype(np.int64)


def _twr_rows(b: R.LineBatch, idx: list[int], ch: _Chunker, twr, max_distance_m: float):
    """Distances of the accepted T lines via the TWR core (``[twr]`` options)."""
    if twr is None:
        twr = TwrOptions()

    if callable(twr):
        twr = twr()
    recs = [b.t_records[i] for i in idx]
    ts = np.array([r[3] for r in recs], np.int64).reshape(-1, 6)
    row_start = np.cumsum(b.nrows, dtype=np.int64) - b.nrows
    node = np.array([ch.nodes.values[b.node[row_start[i]]] for i in idx], dtype=object)
    tag = np.array([ch.tags.values[b.tag[i]] for i in idx], dtype=object)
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


@range_reader("uwbloc-serial", keys=())
def read(raw, exp) -> ParsedLog:
    """``[[raw]] format = "uwbloc-serial"``; options: ``max_distance_m`` (else ``[ingest]``)."""
    o = ingest_options(exp, raw)

    def twr():
        return twr_options(exp)

    seg = SEGMENT_LINES if raw.file.stat().st_size >= STREAM_MIN_BYTES else None
    return parse(raw.file, exp.anchor_ids(), o["tags"], o["max_distance_m"], twr=twr, fast=o["fast"],
                 segment_lines=seg)
