"""Rules every range reader shares: what a line is, the bounds of a line, and when a range is valid.

Documented in docs/ingest.md ("The line rule", "Bounds", "Valid ranges"); the fuzz test
(tests/test_fuzz.py) and the fuzz benchmark (bench/bench_fuzz.py) check every reader
against them.

**The line rule.** A file is split at LF bytes (``\\n``) only. The line's *raw bytes* are
the bytes between two LFs (the LF itself excluded), so a CR before the LF (CRLF files) is
part of the raw bytes and is kept in the quarantine; a lone CR is an ordinary byte inside a
line (and, being a control byte, makes a data line ``garbage_bytes`` where a reader checks
bytes). The parsed *content* is the raw bytes without one trailing CR. Bytes after the last
LF form one more line when there are any; an empty file has 0 lines. Hence::

    lines(data) = data.count(b"\\n") + (1 if data and not data.endswith(b"\\n") else 0)

and for every file ``lines_total == lines_accepted + lines_rejected + lines_skipped``.

**Bounds** (reason codes in ``rejected_by_reason``): a line longer than
:data:`MAX_LINE_BYTES` is ``line_too_long``; a line with more than :data:`MAX_FIELDS`
fields is ``too_many_fields``; a time that is not finite or whose magnitude reaches
:data:`MAX_ABS_TIME_S` (it would not fit int64 nanoseconds) is ``time_out_of_range``; a
measurement set of more than :data:`MAX_SET_ROWS` ranges (long-CSV) is ``set_too_large``
(every line of it).

**Valid ranges** (:func:`range_reasons`): a range is valid only when it is a finite
number, not negative and not above the configured ``max_distance_m``. The reasons:
NaN ``missing``, +-inf ``nonfinite_range``, < 0 ``negative_distance``, > max
``absurd_distance``. Readers apply it, and ingest applies it again to every reader's
output (:func:`enforce_valid_ranges`), so no reader can hand on an invalid valid range.
"""

from __future__ import annotations

import numpy as np

MAX_LINE_BYTES = 64 * 1024
MAX_FIELDS = 1024
MAX_SET_ROWS = 1024
MAX_ABS_TIME_S = 9.2e9        # |t| * 1e9 must fit int64 (9.22e18): year 2261 on a Unix clock

LINE_TOO_LONG = "line_too_long"
TOO_MANY_FIELDS = "too_many_fields"
TIME_OUT_OF_RANGE = "time_out_of_range"
SET_TOO_LARGE = "set_too_large"

MISSING = "missing"
NONFINITE = "nonfinite_range"
NEGATIVE = "negative_distance"
ABSURD = "absurd_distance"


def split_lines(data: bytes) -> list[bytes]:
    """The raw bytes of every line of ``data`` by the line rule (CR kept, LF dropped)."""
    if not data:
        return []
    lines = data.split(b"\n")
    if data.endswith(b"\n"):
        lines.pop()
    return lines


def count_lines(data: bytes) -> int:
    """Number of lines of ``data`` by the line rule."""
    return data.count(b"\n") + (1 if data and not data.endswith(b"\n") else 0)


def content(raw: bytes) -> bytes:
    """A line's content: its raw bytes without one trailing CR."""
    return raw[:-1] if raw.endswith(b"\r") else raw


def line_bound_reason(raw: bytes, sep: bytes = b",") -> tuple[str, str] | None:
    """``(reason, detail)`` when a line breaks the length or field-count bound, else None."""
    if len(raw) > MAX_LINE_BYTES:
        return LINE_TOO_LONG, f"{len(raw)} bytes > {MAX_LINE_BYTES}"
    n = raw.count(sep) + 1
    if n > MAX_FIELDS:
        return TOO_MANY_FIELDS, f"{n} fields > {MAX_FIELDS}"
    return None


def time_ok(t) -> np.ndarray | bool:
    """True where a time (s) is finite and fits int64 nanoseconds (vectorised)."""
    t = np.asarray(t, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(t) & (np.abs(t) < MAX_ABS_TIME_S)
    return ok if ok.ndim else bool(ok)


def range_reasons(distance_m, max_distance_m: float, nan_reason: str = MISSING) -> np.ndarray:
    """The shared validity rule: per range ``None`` (valid) or the reason code (object array).

    ``nan_reason``: the code of a NaN (``missing`` for a value the log did not give;
    ``nonfinite_range`` for one computed, e.g. a degenerate TWR exchange)."""
    d = np.asarray(distance_m, dtype=np.float64)
    out = np.full(d.shape, None, dtype=object)
    with np.errstate(invalid="ignore"):
        out[d > max_distance_m] = ABSURD
        out[d < 0] = NEGATIVE
        out[np.isinf(d)] = NONFINITE
    out[np.isnan(d)] = nan_reason
    return out


def range_ok(distance_m, max_distance_m: float) -> np.ndarray:
    """True where a range passes the shared validity rule."""
    d = np.asarray(distance_m, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.isfinite(d) & (d >= 0) & (d <= max_distance_m)


def enforce_valid_ranges(valid: np.ndarray, distance_m: np.ndarray, reason: list, max_distance_m: float) -> int:
    """Mark invalid every range flagged valid that breaks the rule; return how many.

    ``valid`` (bool array) and ``reason`` (list of str/None, one per range) are updated in
    place; the reason given is the rule's.
    """
    bad = np.flatnonzero(np.asarray(valid, bool) & ~range_ok(distance_m, max_distance_m))
    if len(bad):
        why = range_reasons(np.asarray(distance_m, np.float64)[bad], max_distance_m, NONFINITE)
        for i, r in zip(bad.tolist(), why.tolist()):
            valid[i] = False
            reason[i] = r
    return int(len(bad))
