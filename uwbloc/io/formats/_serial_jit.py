"""Compiled fast path of the uwbloc-serial reader: one pass over a chunk's bytes (numba).

The numpy fast path (:mod:`uwbloc.io.formats.uwbloc_serial.fast`, SWAR on 8-byte windows) is
vectorised but touches every range ~60 times through numpy temporaries; this kernel
parses each D line once, left to right, and reaches the ingest speed target. It has the
same contract: it never rejects a line. A line is *accepted* only when it is a D record
of the common shape that the exact parser would accept with the same values:

    D,<digits>[.<digits>],<id 1..7>,<digits 1..18>(,<id 1..7>=(<digits 1..9>|-))+*HH

(time with at most 15 digits, a valid checksum, no node twice); every other line is left
to the exact path. Ids are returned as keys (bytes + length in one uint64) indexing
small per-chunk tables (at most ``MAX_KEYS`` distinct tags and nodes per chunk, else the line is
left to the exact path). Numbers: time = integer / 10**frac in float64, as the exact path.

The per-chunk id tables are open-addressed hash tables (``MAX_KEYS`` ids, twice as many
slots): a building's 100 tags used to overflow a 64-entry table searched linearly, which
sent a third of every chunk's lines to the exact path (Python, ~20x slower per line).
"""

from __future__ import annotations

import numpy as np

MAX_KEYS = 1024
_SLOT_BITS = 11                # 2048 slots: the tables stay at most half full


def _kernel(buf, starts, ends, pow10, tag_keys, tag_slots, n_tag, node_keys, node_slots, n_node,
            ok, t_out, seq_out, tag_out, nrows_out, node_out, mm_out):
    """Parse every line [starts[i], ends[i]) of ``buf``; returns (rows, n_tag, n_node)."""
    rows = 0
    n = starts.shape[0]
    for i in range(n):
        ok[i] = False
        s = starts[i]
        e = ends[i]
        if e - s < 12 or buf[s] != 68 or buf[s + 1] != 44 or buf[e - 3] != 42:
            continue
        h1 = buf[e - 2]
        h2 = buf[e - 1]
        v1 = _hexval(h1)
        v2 = _hexval(h2)
        if v1 < 0 or v2 < 0:
            continue
        star = e - 3
        want = v1 * 16 + v2
        x = 68 ^ 44                       # "D," (the checksum is accumulated while parsing)
        p = s + 2
        # time: digits [. digits]
        val = 0
        nd = 0
        frac = -1
        good = True
        while p < star and buf[p] != 44:
            c = buf[p]
            x ^= c
            if c == 46:
                if frac >= 0 or nd == 0:
                    good = False
                    break
                frac = 0
            elif 48 <= c <= 57:
                val = val * 10 + (c - 48)
                nd += 1
                if frac >= 0:
                    frac += 1
            else:
                good = False
                break
            p += 1
        if not good or nd == 0 or nd > 15 or frac == 0 or p >= star:
            continue
        t = val / pow10[frac if frac > 0 else 0]
        x ^= 44
        p += 1
        # tag
        key, p, xi = _ident(buf, p, star, 44)
        if key == 0:
            continue
        x ^= xi ^ 44
        tcode, n_tag = _code(tag_keys, tag_slots, n_tag, key)
        if tcode < 0:
            continue
        p += 1
        # seq
        sq = 0
        nd = 0
        while p < star and 48 <= buf[p] <= 57:
            x ^= buf[p]
            sq = sq * 10 + (buf[p] - 48)
            nd += 1
            p += 1
        if nd == 0 or nd > 18 or p >= star or buf[p] != 44:
            continue
        x ^= 44
        p += 1
        # node=mm fields
        r0 = rows
        k_line = 0
        while True:
            key, p, xi = _ident(buf, p, star, 61)
            if key == 0:
                good = False
                break
            x ^= xi ^ 61
            code, n_node = _code(node_keys, node_slots, n_node, key)
            if code < 0:
                good = False
                break
            for k in range(r0, rows):          # a node twice in one set: exact path
                if node_out[k] == code:
                    good = False
            if not good:
                break
            p += 1
            if p < star and buf[p] == 45 and (p + 1 == star or buf[p + 1] == 44):
                mm = -1
                x ^= 45
                p += 1
            else:
                mm = 0
                nd = 0
                while p < star and 48 <= buf[p] <= 57:
                    x ^= buf[p]
                    mm = mm * 10 + (buf[p] - 48)
                    nd += 1
                    p += 1
                if nd == 0 or nd > 9:
                    good = False
                    break
            node_out[rows] = code
            mm_out[rows] = mm
            rows += 1
            k_line += 1
            if p == star:
                break
            if buf[p] != 44:
                good = False
                break
            x ^= 44
            p += 1
        if not good or x != want:
            rows = r0
            continue
        ok[i] = True
        t_out[i] = t
        seq_out[i] = sq
        tag_out[i] = tcode
        nrows_out[i] = k_line
    return rows, n_tag, n_node


def _code(keys, slots, n, key):
    """The code of ``key`` in a table of ``n`` keys (``keys``, in first-seen order; ``slots``:
    code + 1 per hash slot, 0 empty), added when new: (code or -1 when the table is full, n)."""
    mask = slots.shape[0] - 1
    h = np.int64((key * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(64 - _SLOT_BITS))
    while True:
        c = slots[h]
        if c == 0:
            if n >= keys.shape[0]:
                return -1, n
            keys[n] = key
            slots[h] = n + 1
            return n, n + 1
        if keys[c - 1] == key:
            return c - 1, n
        h = (h + 1) & mask


def _hexval(c):
    if 48 <= c <= 57:
        return c - 48
    if 65 <= c <= 70:
        return c - 55
    if 97 <= c <= 102:
        return c - 87
    return -1


def _ident(buf, p, end, stop):
    """An id of 1..7 chars [A-Za-z0-9_.-] from p up to byte ``stop``:
    (key or 0, position of stop, xor of the id's bytes)."""
    key = np.uint64(0)
    zero = np.uint64(0)
    n = 0
    x = 0
    while p < end and buf[p] != stop:
        c = buf[p]
        if not ((48 <= c <= 57) or (65 <= c <= 90) or (97 <= c <= 122) or c == 95 or c == 46 or c == 45):
            return zero, p, x
        if n == 7:
            return zero, p, x
        key = key | (np.uint64(c) << np.uint64(8 * n))
        x ^= c
        n += 1
        p += 1
    if n == 0 or p >= end:
        return zero, p, x
    return key | (np.uint64(n) << np.uint64(56)), p, x


_KERNEL = None


def get_kernel():
    """The compiled kernel (numba, cached on disk), or None when numba is unavailable.

    Compiled on first use, so that importing this module (all format modules are imported
    to register readers) does not import numba.
    """
    global _KERNEL, _hexval, _ident, _code
    if _KERNEL is None:
        try:
            from numba import njit  # lazy: numba (~0.35 s) and the kernel load, only for big files
        except ImportError:  # pragma: no cover - numba is a dependency; numpy engine then
            _KERNEL = False
            return None
        # the kernel's callees must be compiled functions when it is compiled
        _hexval = njit(cache=True, nogil=True)(_hexval)
        _ident = njit(cache=True, nogil=True)(_ident)
        _code = njit(cache=True, nogil=True)(_code)
        _KERNEL = njit(cache=True, nogil=True)(_kernel)
    return _KERNEL or None


_POW10 = 10.0 ** np.arange(23)


def key_to_str(key: int) -> str:
    n = key >> 56
    return (key & ((1 << 56) - 1)).to_bytes(8, "little")[:n].decode("ascii")


def scan(buf: np.ndarray, starts: np.ndarray, ends: np.ndarray):
    """Run the kernel on one chunk; returns (ok, t, seq, tag_key_index, nrows, node_key_index,
    mm, tag_keys, node_keys) with rows only for ok lines, in line order."""
    n = len(starts)
    ok = np.zeros(n, np.bool_)
    t = np.empty(n, np.float64)
    seq = np.empty(n, np.int64)
    tag = np.empty(n, np.int32)
    nrows = np.zeros(n, np.int16)
    cap = int(np.count_nonzero(buf == 61)) + 1
    node = np.empty(cap, np.int32)
    mm = np.empty(cap, np.int32)
    tag_keys = np.zeros(MAX_KEYS, np.uint64)
    node_keys = np.zeros(MAX_KEYS, np.uint64)
    rows, nt, nn = get_kernel()(buf, starts, ends, _POW10, tag_keys, np.zeros(1 << _SLOT_BITS, np.int32), 0,
                                node_keys, np.zeros(1 << _SLOT_BITS, np.int32), 0,
                                ok, t, seq, tag, nrows, node, mm)
    return ok, t, seq, tag, nrows, node[:rows], mm[:rows], tag_keys[:nt], node_keys[:nn]
