"""The line grammar of the uwbloc serial log (docs/raw-log-format.md): the exact path.

:func:`parse_line` parses one line with the full grammar and gives a rejected line its
reason code (:class:`Reject`); the field helpers (:func:`parse_time`, :func:`parse_uint`,
:func:`parse_ident`) are shared with the other line formats that use the same numbers
(``table43-csv``). Numbers: a time ``123.456`` is read as ``123456 / 10**3`` in float64
(both exact, the division correctly rounded: identical to ``float("123.456")``).
"""

from __future__ import annotations

import re

from uwbloc.io.formats import _rangelog as R
from uwbloc.io.formats import _rules

VERSION = 1
HEADER_PREFIX = b"#uwbloc-serial"

_ID = rb"[A-Za-z0-9_.\-]+"
_RE_TIME = re.compile(rb"\d+(?:\.\d+)?")
RE_ID = re.compile(_ID)
_RE_UINT = re.compile(rb"\d+")
_RE_NEG = re.compile(rb"-\d+")
RE_HEADER = re.compile(rb"#uwbloc-serial v(\d+)((?: [\x21-\x3c\x3e-\x7e]+=[\x21-\x7e]*)*) ?")
_T_METHODS = (b"ss", b"ds", b"sds", b"cfg")
_HEX = b"0123456789abcdefABCDEF"


class Reject(Exception):
    def __init__(self, reason: str, detail: str | None = None):
        self.reason, self.detail = reason, detail


def xor(b: bytes) -> int:
    x = 0
    for c in b:
        x ^= c
    return x


def parse_time(s: bytes) -> float:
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


def parse_uint(s: bytes, what: str, maxlen: int = 18) -> int:
    if not _RE_UINT.fullmatch(s) or len(s) > maxlen:
        raise Reject(R.BAD_VALUE, f"{what} {s!r} is not an unsigned integer (<= {maxlen} digits)")
    return int(s)


def parse_ident(s: bytes, what: str) -> str:
    if not RE_ID.fullmatch(s):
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
            m = RE_HEADER.fullmatch(b)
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
        t = parse_time(f[1])
        tag = parse_ident(f[2], "tag")
        seq = parse_uint(f[3], "seq")
        nodes, mm, neg = [], [], None
        for k, fld in enumerate(f[4:]):
            node, eq, val = fld.partition(b"=")
            if not eq:
                raise Reject(R.BAD_VALUE, f"field {k + 5} {fld[:20]!r} is not node=mm")
            nodes.append(parse_ident(node, "node"))
            if val == b"-":
                mm.append(-1)
            elif _RE_NEG.fullmatch(val):
                neg = neg or f"node {nodes[-1]}: {val.decode()} mm"
                mm.append(-1)
            else:
                mm.append(parse_uint(val, f"distance of node {nodes[-1]}", 9))
        if len(set(nodes)) != len(nodes):
            dup = next(n for n in nodes if nodes.count(n) > 1)
            raise Reject(R.DUPLICATE_NODE, f"node {dup} appears twice in one set")
        if neg:
            raise Reject(R.NEGATIVE, neg)
        return ("D", t, tag, seq, nodes, mm)
    # T record
    if len(f) != 14:  # T,t,tag,seq,slot,n_slots,node,method + six timestamps
        raise Reject(R.BAD_FIELD_COUNT, f"{len(f)} fields; a T record has 14")
    t = parse_time(f[1])
    tag = parse_ident(f[2], "tag")
    seq = parse_uint(f[3], "seq")
    slot = parse_uint(f[4], "slot", 4)
    n_slots = parse_uint(f[5], "n_slots", 4)
    if not (1 <= slot <= n_slots):
        raise Reject(R.BAD_VALUE, f"slot {slot} not in 1..n_slots={n_slots}")
    node = parse_ident(f[6], "node")
    if f[7] not in _T_METHODS:
        raise Reject(R.BAD_VALUE, f"method {f[7][:10]!r} (known: ss, ds, sds, cfg)")
    ts = []
    for name, v in zip(("poll_tx", "poll_rx", "resp_tx", "resp_rx", "final_tx", "final_rx"), f[8:]):
        ts.append(-1 if v == b"-" else parse_uint(v, name))
    return ("T", t, tag, seq, slot, n_slots, node, f[7].decode(), tuple(ts))

