"""Fast path of the uwbloc-serial reader: the D records of the common shape, a chunk at a time.

``D,t,tag,seq,node=mm,...*HH`` (printable ASCII, fields of bounded length) parsed for all
lines of a chunk at once, with numpy: line ends, separators and checksums found for the
whole chunk, numbers by SWAR (SIMD-within-a-register) arithmetic on unaligned 8-byte
windows, ids hashed with Arrow's ``dictionary_encode``; or, for big files, by the compiled
kernel (:mod:`uwbloc.io.formats._serial_jit`). The fast path never rejects a line: whatever
it cannot prove well-formed goes to the exact path (:mod:`.grammar`), and the values it
gives are the exact path's (the tests check both on the same files).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from uwbloc.io.formats import _rangelog as R
from uwbloc.io.formats.uwbloc_serial.grammar import RE_ID

# the value of each hex digit byte (255: not a hex digit), for the checksums
_HEXVAL = np.full(256, 255, np.uint8)
for _i, _c in enumerate(b"0123456789ABCDEF"):
    _HEXVAL[_c] = _i
for _i, _c in enumerate(b"abcdef"):
    _HEXVAL[_c] = 10 + _i

# SWAR (SIMD-within-a-register) parsing on unaligned 8-byte windows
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
        if ln < 1 or not RE_ID.fullmatch(raw):
            good[j] = False
            codes[j] = -1
        else:
            codes[j] = interner.code(raw.decode("ascii"))
    return codes[idx], ok & good[idx]


def scan(buf, starts, ends, lineno0: int, base_offset: int, tags: R.Interner, nodes: R.Interner, jit=None):
    """The fast path on one chunk of complete lines ``buf`` (line ``i``: ``[starts[i], ends[i])``
    without its EOL, first line number ``lineno0``, at ``base_offset`` in the file): (which lines
    it parsed, a LineBatch of them or None). Ids are coded with ``tags`` / ``nodes``. ``jit``:
    the compiled kernel (:mod:`uwbloc.io.formats._serial_jit`), else numpy SWAR."""
    if jit is None:
        return _scan_numpy(buf, starts, ends, lineno0, base_offset, tags, nodes)
    ok, t, seq, tag, nrows, node, mm, tkeys, nkeys = jit.scan(buf, starts, ends)
    good = np.flatnonzero(ok)
    if not len(good):
        return ok, None
    tmap = tags.remap([jit.key_to_str(int(k)) for k in tkeys])
    nmap = nodes.remap([jit.key_to_str(int(k)) for k in nkeys])
    m = len(good)
    b = R.LineBatch(
        line=(lineno0 + good).astype(np.int64), offset=(base_offset + starts[good]).astype(np.int64),
        length=(ends[good] - starts[good] + cr_len(buf, ends, good)).astype(np.int32),
        kind=np.zeros(m, np.int8), t=t[good], tag=tmap[tag[good]], seq=seq[good], nrows=nrows[good],
        node=nmap[node], mm=mm)
    return ok, b


def _scan_numpy(buf, starts, ends, lineno0, base_offset, tags: R.Interner, nodes: R.Interner):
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
        tag, okg = _swar_ids(W, C[:, 1] + 1, C[:, 2], tags)
        ok &= okt & oks & okg
        node, okn = _swar_ids(W, (C[:, 3:] + 1).ravel(), E.ravel(), nodes)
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
