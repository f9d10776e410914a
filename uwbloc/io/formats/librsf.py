"""libRSF text records (TU Chemnitz datasets): ``format = "librsf"`` and ``"librsf-gt"``.

Input file: whitespace-separated records, one per line, the first field naming the type.
``range2 t range variance anchor_x anchor_y anchor_id snr`` is a range (the anchor's
position travels with the record and is checked against the experiment's [[anchors]]);
option ``sets = "cycle"`` (default) groups consecutive records into polling rounds (a new
set when an anchor repeats), ``"record"`` makes each record its own set; every other record type (``odom2diff`` wheel odometry, ...)
is skipped and counted by type (``skipped["record:odom2diff"]``). A malformed range2
record is quarantined with its line number.

Ground truth: ``point2 t x y c00 c01 c10 c11`` (planar position; covariance ignored).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from uwbloc.errors import UwblocError
from uwbloc.io.formats import ParsedLog, Truth, _rules, range_reader, truth_reader
from uwbloc.options.ingest import ingest_options


def scan_range2(path: Path) -> dict[str, tuple[float, float, int]]:
    """Anchor id -> (x, y, records) from the range2 records (for the importer)."""
    out: dict[str, list] = {}
    for b in Path(path).read_bytes().splitlines():
        f = b.decode("utf-8", "replace").split()
        if len(f) >= 7 and f[0] == "range2":
            try:
                x, y = float(f[4]), float(f[5])
            except ValueError:
                continue
            e = out.setdefault(f[6], [x, y, 0])
            e[2] += 1
    return {k: (v[0], v[1], v[2]) for k, v in out.items()}


@range_reader("librsf", keys=("tag", "anchor_tolerance_m", "sets"))
def read_librsf(raw, exp) -> ParsedLog:
    s = raw.section(exp.config_path)
    tag = s.str("tag", exp.tags[0].id)
    tol = s.float("anchor_tolerance_m", 0.05, min=0.0)
    grouping = s.str("sets", "cycle", choices=("cycle", "record"))
    known = {a.id: a for a in exp.anchors}
    max_d = ingest_options(exp, raw)["max_distance_m"]
    lines = _rules.split_lines(Path(raw.file).read_bytes())   # the shared line rule: LF only, CR kept
    q: list[tuple[int, bytes, str, str | None]] = []
    skipped: dict[str, int] = {}
    t, d, node, line, variance = [], [], [], [], []
    moved: dict[str, int] = {}
    t_max = -math.inf
    for i, b in enumerate(lines, start=1):
        c = _rules.content(b)
        bound = _rules.line_bound_reason(c, b" ")
        if bound:
            q.append((i, b, *bound))
            continue
        f = c.decode("utf-8", "replace").split()
        if not f:
            skipped["blank"] = skipped.get("blank", 0) + 1
            continue
        if f[0].startswith("#"):
            skipped["comment"] = skipped.get("comment", 0) + 1
            continue
        if f[0] != "range2":
            k = f"record:{f[0]}"
            skipped[k] = skipped.get(k, 0) + 1
            continue
        if len(f) < 7:
            q.append((i, b, "too_few_fields", f"{len(f)} fields, range2 needs at least 7"))
            continue
        try:
            ti, ri, vi, ax, ay = (float(x) for x in f[1:6])
        except ValueError as e:
            q.append((i, b, "bad_number", str(e)[:200]))
            continue
        if not all(math.isfinite(v) for v in (ti, ri, vi, ax, ay)):
            q.append((i, b, "bad_number", "non-finite value"))
            continue
        if not _rules.time_ok(ti):
            q.append((i, b, _rules.TIME_OUT_OF_RANGE, f"time {ti!r} s is not below {_rules.MAX_ABS_TIME_S:g} s"))
            continue
        aid = f[6]
        if aid not in known:
            q.append((i, b, "unknown_anchor", f"anchor {aid[:40]!r} is not in [[anchors]]"))
            continue
        if ti < t_max:
            q.append((i, b, "time_backwards", f"time {ti!r} s is before {t_max!r} s of an earlier record"))
            continue
        t_max = ti
        a = known[aid]
        if a.known and a.x is not None and math.hypot(a.x - ax, a.y - ay) > tol:
            moved[aid] = moved.get(aid, 0) + 1
        t.append(ti)
        d.append(ri)
        node.append(aid)
        line.append(i)
        variance.append(vi)
    n = len(t)
    # measurement sets: "cycle" (default) groups consecutive records into one polling round,
    # a new set starting when an anchor repeats; "record": one set per record. A set's
    # package time is its last range's time + slot_s, so the stamp stage's rule
    # t_node = t_package - (n_slots - slot + 1) * slot_s gives back the records' own times
    # when they are slot_s apart (the importer measures slot_s from the records).
    set_index = np.arange(n, dtype=np.int64)
    slot = np.ones(n, dtype=np.int16)
    if grouping == "cycle":
        k, seen = -1, set()
        for i in range(n):
            if i == 0 or node[i] in seen:
                k += 1
                seen = set()
                slot[i] = 1
            else:
                slot[i] = slot[i - 1] + 1
            seen.add(node[i])
            set_index[i] = k
    counts = np.bincount(set_index) if n else np.zeros(0, int)
    t_arr = np.asarray(t, dtype=float)
    last = np.full(len(counts), -np.inf)
    if n:
        np.maximum.at(last, set_index, t_arr)
    t_pkg = last[set_index] + (exp.slot_s if grouping == "cycle" else 0.0) if n else t_arr
    dist = np.asarray(d, dtype=float)
    # the shared validity rule (NaN, inf, negative, above max_distance_m), and this format's: 0 is no range
    reason = _rules.range_reasons(dist, max_d)
    reason[np.isfinite(dist) & (dist <= 0)] = "nonpositive_range"
    valid = np.array([r is None for r in reason], dtype=bool)
    cols = {
        "set_index": set_index,
        "t_package": t_pkg,
        "tag": np.full(n, tag, dtype=object),
        "node": np.asarray(node, dtype=object),
        "slot": slot,
        "n_slots": counts[set_index].astype(np.int16) if n else np.ones(0, np.int16),
        "distance_m": dist,
        "valid": valid,
        "reason": reason,
        "method": np.full(n, "reported", dtype=object),
        "line": np.asarray(line, dtype=np.int64),
    }
    log = ParsedLog(cols, q, len(lines), n, skipped,
                    extras={"variance_m2": np.asarray(variance), "anchor_moved_records": moved})
    log.check_accounting()
    return log


def read_point2(path: Path) -> Truth:
    t, xy = [], []
    for b in Path(path).read_bytes().splitlines():
        f = b.decode("utf-8", "replace").split()
        if len(f) >= 4 and f[0] == "point2":
            try:
                t.append(float(f[1]))
                xy.append((float(f[2]), float(f[3])))
            except ValueError:
                continue
    if not t:
        raise UwblocError(f"{path}: no point2 records")
    t = np.asarray(t)
    order = np.argsort(t, kind="stable")
    t = t[order]
    xy = np.asarray(xy)[order]
    keep = np.r_[True, np.diff(t) > 0]
    pos = np.c_[xy[keep], np.zeros(int(keep.sum()))]
    return Truth(t=t[keep], pos=pos, quat=None, vel=None, extras={"samples": int(keep.sum())})


@truth_reader("librsf-gt", keys=())
def read_librsf_gt(gt, exp) -> Truth:
    return read_point2(gt.file)
