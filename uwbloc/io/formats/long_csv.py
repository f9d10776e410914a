"""Any long-format range log: ``format = "long-csv"`` (one row per range).

The column mapping and units are options of the ``[[raw]]`` table (``uwbloc import csv``
writes them; docs/import.md has a worked example)::

    [[raw]]
    file = "ranges.csv"
    format = "long-csv"
    time = "t"              # column names (or 0-based column numbers when header = false)
    tag = "tag"             # or tag_value = "T1" when the file has one tag and no tag column
    anchor = "anchor"
    range = "range_mm"
    range_unit = "mm"       # m, cm, mm
    time_unit = "s"         # s, ms, us, ns
    delimiter = ","         # optional; header = true (optional)
    set_tolerance_s = 0.02  # optional, without set_column: rows of one tag within this time of
                            # the set's first row (distinct anchors) form one set
    set_column = "seq"      # optional: rows sharing (tag, set) form one measurement set;
                            # default: consecutive rows with the same tag and time
    anchor_x = "ax"         # optional anchor position columns (checked against [[anchors]])

Every line is accounted for: the header is skipped (counted), a row whose time, tag or
anchor cannot be read is quarantined with its line number, an empty/NaN range is kept as
missing (``missing``), a non-positive one as ``nonpositive_range``.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any

import numpy as np

from uwbloc.errors import UwblocError
from uwbloc.io.formats import ParsedLog, _rules, range_reader
from uwbloc.options.ingest import ingest_options

RANGE_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}


def column_index(spec: Any, header: list[str] | None, what: str, where: str) -> int:
    """Column number for a mapping value: a header name, or a 0-based integer."""
    if isinstance(spec, bool):
        raise UwblocError(f"{where}{what}: expected a column name or number, got {spec!r}")
    if isinstance(spec, int):
        return spec
    if header is None:
        raise UwblocError(f"{where}{what} = {spec!r}: the file has no header (header = false); give a column number")
    names = [h.strip() for h in header]
    if spec not in names:
        raise UwblocError(f"{where}{what} = {spec!r}: no such column; the header has: {', '.join(names)}")
    return names.index(spec)


def split_rows(path: Path, delimiter: str) -> tuple[list[bytes], list[list[str] | None]]:
    """Physical lines and their CSV fields (None for a line that cannot be split)."""
    raw, rows, _ = split_rows_checked(path, delimiter)
    return raw, rows


def split_rows_checked(path: Path, delimiter: str):
    """Physical lines (raw bytes by the line rule, docs/ingest.md), their CSV fields, and why
    a line could not be split.

    Returns ``(raw, rows, bad)``; ``rows[i]`` is None for a line in ``bad`` (index ->
    ``(reason, detail)``): not UTF-8 (``bad_encoding``), over the line-length or field-count
    bound, or a CSV error (``bad_csv``). Each line is parsed on its own (a quoted field never
    spans lines: the log is one row per line).
    """
    raw = _rules.split_lines(Path(path).read_bytes())
    rows: list[list[str] | None] = []
    bad: dict[int, tuple[str, str]] = {}
    sep = delimiter.encode("utf-8") if delimiter else b","
    for i, b in enumerate(raw):
        c = _rules.content(b)
        bound = _rules.line_bound_reason(c, sep)
        if bound:
            bad[i] = bound
            rows.append(None)
            continue
        try:
            s = c.decode("utf-8-sig" if i == 0 else "utf-8")
        except UnicodeDecodeError as e:
            bad[i] = ("bad_encoding", f"not UTF-8 (byte {c[e.start]:#04x} at column {e.start + 1})")
            rows.append(None)
            continue
        try:
            rows.append(next(csv.reader(io.StringIO(s, newline=""), delimiter=delimiter, strict=True), []))
        except csv.Error as e:
            bad[i] = ("bad_csv", f"not a CSV row: {e}")
            rows.append(None)
    return raw, rows, bad


def _empty_columns() -> dict:
    z = np.zeros(0, np.int64)
    o = np.zeros(0, dtype=object)
    return {"set_index": z, "t_package": np.zeros(0), "tag": o, "node": o, "slot": np.zeros(0, np.int16),
            "n_slots": np.zeros(0, np.int16), "distance_m": np.zeros(0), "valid": np.zeros(0, bool),
            "reason": o, "method": o, "line": z}


def _float(s: str) -> float:
    s = s.strip()
    if s == "" or s.lower() in ("nan", "na", "null", "-"):
        return math.nan
    return float(s)


@range_reader("long-csv", keys=("time", "tag", "tag_value", "anchor", "range", "range_unit", "time_unit",
                                "delimiter", "header", "set_column", "anchor_x", "anchor_y", "anchor_z",
                                "anchor_tolerance_m", "set_tolerance_s"))
def read_long_csv(raw, exp) -> ParsedLog:
    s = raw.section(exp.config_path)
    where = f"{exp.config_path}: raw[{raw.index}]."
    delim = s.str("delimiter", ",")
    has_header = s.bool("header", True)
    runit = s.str("range_unit", "m", choices=tuple(RANGE_UNITS))
    tunit = s.str("time_unit", "s", choices=tuple(TIME_UNITS))
    tol = s.float("anchor_tolerance_m", 0.05, min=0.0)
    set_tol = s.float("set_tolerance_s", 0.0, min=0.0)
    max_d = ingest_options(exp, raw)["max_distance_m"]
    lines, rows, bad = split_rows_checked(raw.file, delim)
    header = None
    first = 0
    skipped: dict[str, int] = {}
    if has_header:
        while first < len(rows) and rows[first] is not None and not any(x.strip() for x in rows[first]):
            skipped["blank"] = skipped.get("blank", 0) + 1
            first += 1
        if first == len(rows):
            # an empty (or all-blank) file: nothing to read, every line accounted for
            log = ParsedLog(_empty_columns(), [], len(lines), 0, skipped, extras={"t_range": np.zeros(0)})
            log.check_accounting()
            return log
        if rows[first] is None:
            why = bad[first]
            raise UwblocError(f"{raw.file}: line {first + 1}: the header line cannot be read ({why[0]}: {why[1]})")
        header = rows[first]
        skipped["header"] = 1
        first += 1
    ci = {k: column_index(s.raw(k), header, k, where) for k in ("time", "anchor", "range")}
    tag_const = s.str("tag_value", None)
    if tag_const is None:
        ci["tag"] = column_index(s.raw("tag"), header, "tag", where)
    else:
        s.raw("tag", None)
    if s.has("set_column"):
        ci["set"] = column_index(s.raw("set_column"), header, "set_column", where)
    for k in ("anchor_x", "anchor_y", "anchor_z"):
        if s.has(k):
            ci[k] = column_index(s.raw(k), header, k, where)
    known = {a.id: a for a in exp.anchors}
    need = max(ci.values()) + 1
    q: list[tuple[int, bytes, str, str | None]] = []
    t, tags, nodes, dist, line, setkey = [], [], [], [], [], []
    moved: dict[str, int] = {}
    for i in range(first, len(rows)):
        ln = i + 1
        f = rows[i]
        if f is None:
            q.append((ln, lines[i], *bad[i]))
            continue
        if not any(x.strip() for x in f):
            skipped["blank"] = skipped.get("blank", 0) + 1
            continue
        if f[0].lstrip().startswith("#"):
            skipped["comment"] = skipped.get("comment", 0) + 1
            continue
        if len(f) < need:
            q.append((ln, lines[i], "too_few_columns", f"{len(f)} fields, the mapping needs {need}"))
            continue
        try:
            ti = float(f[ci["time"]]) * TIME_UNITS[tunit]
        except ValueError:
            ti = math.nan
        if not math.isfinite(ti):
            q.append((ln, lines[i], "bad_time", f"time field {f[ci['time']][:40]!r}"))
            continue
        if not _rules.time_ok(ti):
            q.append((ln, lines[i], _rules.TIME_OUT_OF_RANGE, f"time {ti!r} s is not below {_rules.MAX_ABS_TIME_S:g} s"))
            continue
        tg = tag_const if tag_const is not None else f[ci["tag"]].strip()
        an = f[ci["anchor"]].strip()
        if not tg or not an:
            q.append((ln, lines[i], "missing_id", "empty tag or anchor field"))
            continue
        if known and an not in known:
            q.append((ln, lines[i], "unknown_anchor", f"anchor {an[:40]!r} is not in [[anchors]]"))
            continue
        try:
            r = _float(f[ci["range"]]) * RANGE_UNITS[runit]
        except ValueError:
            q.append((ln, lines[i], "bad_number", f"range field {f[ci['range']][:40]!r}"))
            continue
        if r > max_d:   # the shared rule's absurd_distance; as the serial reader, the line is quarantined
            q.append((ln, lines[i], _rules.ABSURD, f"distance {r:g} m > max_distance_m {max_d:g}"))
            continue
        if "anchor_x" in ci and an in known and known[an].known:
            try:
                ax, ay = float(f[ci["anchor_x"]]), float(f[ci["anchor_y"]]) if "anchor_y" in ci else known[an].y
                if math.hypot(ax - known[an].x, ay - known[an].y) > tol:
                    moved[an] = moved.get(an, 0) + 1
            except (ValueError, TypeError):
                pass
        t.append(ti)
        tags.append(tg)
        nodes.append(an)
        dist.append(r)
        line.append(ln)
        setkey.append(f[ci["set"]].strip() if "set" in ci else f[ci["time"]].strip())
    # measurement sets: consecutive rows with the same tag and set key (time by default); with
    # set_tolerance_s (and no set_column), consecutive rows of one tag less than that after the
    # set's first row, each to an anchor not yet in the set (individually stamped ranges)
    sid = np.zeros(len(t), dtype=np.int64)
    k = -1
    t0, members = 0.0, set()
    for i in range(len(t)):
        if set_tol > 0 and "set" not in ci:
            new = i == 0 or tags[i] != tags[i - 1] or t[i] - t0 >= set_tol or nodes[i] in members
        else:
            new = i == 0 or tags[i] != tags[i - 1] or setkey[i] != setkey[i - 1]
        if new:
            k += 1
            t0, members = t[i], set()
        members.add(nodes[i])
        sid[i] = k
    if len(t):
        counts = np.bincount(sid)
        big = counts > _rules.MAX_SET_ROWS
        if big.any():
            # a set over the bound: every line of it quarantined (the slot counters stay small)
            drop = big[sid]
            for i in np.flatnonzero(drop).tolist():
                q.append((line[i], lines[line[i] - 1], _rules.SET_TOO_LARGE,
                          f"set of {int(counts[sid[i]])} rows > {_rules.MAX_SET_ROWS}"))
            keep = np.flatnonzero(~drop).tolist()
            t, tags, nodes, dist, line = ([x[i] for i in keep] for x in (t, tags, nodes, dist, line))
            sid = np.unique(sid[keep], return_inverse=True)[1].astype(np.int64) if keep else sid[:0]
            q.sort(key=lambda r: r[0])
            k = int(sid.max()) if len(sid) else -1
    n = len(t)
    set_index = sid
    n_slots = np.zeros(n, dtype=np.int16)
    slot = np.ones(n, dtype=np.int16)
    if n:
        counts = np.bincount(set_index)
        n_slots = counts[set_index].astype(np.int16)
        first_row = np.concatenate([[0], np.cumsum(counts)[:-1]])
        slot = (np.arange(n) - first_row[set_index] + 1).astype(np.int16)
    d = np.asarray(dist, dtype=float)
    reason = _rules.range_reasons(d, max_d)            # the shared rule (NaN missing, inf, < 0, > max)
    reason[np.isfinite(d) & (d == 0)] = "nonpositive_range"   # and this format's own: 0 is no range
    reason[np.isfinite(d) & (d < 0)] = "nonpositive_range"
    tp = np.asarray(t, dtype=float)
    # a set's package time is its last range's time (the log's rows are the node times)
    if n:
        last = np.full(k + 1, -np.inf)
        np.maximum.at(last, set_index, tp)
        t_pkg = last[set_index]
    else:
        t_pkg = tp
    cols = {
        "set_index": set_index,
        "t_package": t_pkg,
        "tag": np.asarray(tags, dtype=object),
        "node": np.asarray(nodes, dtype=object),
        "slot": slot,
        "n_slots": n_slots,
        "distance_m": d,
        "valid": np.array([r is None for r in reason], dtype=bool),
        "reason": reason,
        "method": np.full(n, "reported", dtype=object),
        "line": np.asarray(line, dtype=np.int64),
    }
    log = ParsedLog(cols, q, len(lines), n, skipped, extras={"t_range": tp, "anchor_moved_records": moved})
    log.check_accounting()
    return log
