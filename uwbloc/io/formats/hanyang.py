"""Hanyang outdoor UWB dataset (cucudasluv/UWB-dataset): static CSVs, dynamic ROS-echo
per-anchor CSVs, RTK reference trajectory.

Range formats (``[[raw]] format = ...``):

``hanyang-static``  ``Static_measurements/{LOS,NLOS}/height_100.0cm/<D>m.csv``: header
    ``timestamp,Transmission #,...,Distance,...,anchor_id`` (21 columns); ``timestamp`` is
    Unix time (s), ``Distance`` metres. The files end with summary rows
    (``Distance Mean,1.93``...) and carry corrupted rows (a truncated line, ``anchor_id:
    12`` instead of ``12``, a tail of NUL bytes). Every such line is quarantined with a
    reason code (``hanyang_summary_row``, ``hanyang_bad_field_count``,
    ``hanyang_bad_number``, ``hanyang_nul_bytes``); blank lines are counted as skipped.
    One row = one range (a set of one node), node = ``anchor_id`` as an integer string.

``hanyang-ros``  ``Dynamic_measurements/.../A<k>.csv`` (``rostopic echo -p``): header
    ``%time,field.stamp,field.id,field.x,field.y,field.z,field.distanceFromTag,...``; times
    in ns. One record = one range; ``t_package`` = ``field.stamp`` (option ``time =
    "stamp" | "receive"``, receive = ``%time``), node = ``field.id``. The anchor position
    in each row is checked against the file's first row (a row that disagrees by more
    than 1 mm is quarantined: ``hanyang_anchor_moved``).

Truth format ``hanyang-rtk``: ``trajectory.csv`` (``timestamp`` ns, ``x, y, z`` m,
``heading_degrees``); the tag is taken at z + ``z_offset_m`` (default 1.0, the authors'
rule: tag 1 m above the GNSS reference). Heading is kept in ``extras`` (no quaternion:
its convention is not documented and the tag has no lever arm).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from uwbloc.config import Section
from uwbloc.errors import UwblocError
from uwbloc.io.formats import ParsedLog, Truth, _rules, range_reader, truth_reader
from uwbloc.io.formats.tum import finish_truth
from uwbloc.options.ingest import DEFAULT_MAX_DISTANCE_M, ingest_options

STATIC_FIELDS = 21
STATIC_DISTANCE_COL = 4
STATIC_ANCHOR_COL = 20
SUMMARY_PREFIXES = (b"Distance ", b"RSSI", b"rssi")


def _lines(path: Path) -> list[bytes]:
    try:
        data = path.read_bytes()
    except OSError as e:
        raise UwblocError(f"{path}: cannot read ({e.strerror})") from None
    lines = data.split(b"\n")
    if lines and lines[-1] == b"":
        lines.pop()
    return [ln[:-1] if ln.endswith(b"\r") else ln for ln in lines]


def _raw_lines(path: Path) -> list[bytes]:
    """Raw lines by the shared line rule (CR kept: the quarantine holds a line's exact bytes)."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise UwblocError(f"{path}: cannot read ({e.strerror})") from None
    return _rules.split_lines(data)


def _node_id(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else repr(float(v))


def _tag(exp, raw) -> str:
    s = raw.options.get("tag")
    if isinstance(s, (str, int)) and not isinstance(s, bool):
        return str(s)
    return exp.tags[0].id if exp is not None and exp.tags else "T1"


def _parsed(rows: dict[str, list], quarantine, lines_total, skipped, tag, extras,
            max_distance_m: float = DEFAULT_MAX_DISTANCE_M) -> ParsedLog:
    n = len(rows["t"])
    _rules.enforce_valid_ranges(rows["valid"], np.asarray(rows["d"], dtype=float), rows["reason"], max_distance_m)
    cols = {
        "set_index": np.arange(n, dtype=np.int64),
        "t_package": np.asarray(rows["t"], dtype=float),
        "tag": np.full(n, tag, dtype=object),
        "node": np.asarray(rows["node"], dtype=object),
        "slot": np.ones(n, dtype=np.int16),
        "n_slots": np.ones(n, dtype=np.int16),
        "distance_m": np.asarray(rows["d"], dtype=float),
        "valid": np.asarray(rows["valid"], dtype=bool),
        "reason": np.asarray(rows["reason"], dtype=object),
        "method": np.full(n, "reported", dtype=object),
        "line": np.asarray(rows["line"], dtype=np.int64),
    }
    log = ParsedLog(cols, quarantine, lines_total, n, skipped, extras=extras)
    log.check_accounting()
    return log


def parse_static(path: Path, tag: str = "T1", max_distance_m: float = DEFAULT_MAX_DISTANCE_M) -> ParsedLog:
    lines = _raw_lines(path)
    quarantine: list[tuple[int, bytes, str, str | None]] = []
    skipped: dict[str, int] = {}
    rows: dict[str, list] = {k: [] for k in ("t", "node", "d", "valid", "reason", "line")}
    summary: dict[str, float] = {}
    header_seen = False
    for no, raw_ln in enumerate(lines, 1):
        ln = _rules.content(raw_ln)
        bound = _rules.line_bound_reason(ln)
        if bound:
            quarantine.append((no, raw_ln, *bound))
            continue
        if not ln.strip(b" \t"):
            skipped["blank"] = skipped.get("blank", 0) + 1
            continue
        if not header_seen and ln.startswith(b"timestamp,"):
            header_seen = True
            skipped["header"] = skipped.get("header", 0) + 1
            continue
        if b"\x00" in ln:
            nul = ln.count(b"\x00")
            quarantine.append((no, raw_ln, "hanyang_nul_bytes", f"{nul} NUL bytes (truncated write)"))
            continue
        parts = ln.split(b",")
        if ln.startswith(SUMMARY_PREFIXES) and len(parts) == 2:
            quarantine.append((no, raw_ln, "hanyang_summary_row", "per-file summary written by the recorder, not a range"))
            try:
                summary[parts[0].decode()] = float(parts[1])
            except (ValueError, UnicodeDecodeError):
                pass
            continue
        if len(parts) != STATIC_FIELDS:
            quarantine.append((no, raw_ln, "hanyang_bad_field_count", f"{len(parts)} fields, expected {STATIC_FIELDS}"))
            continue
        try:
            t = float(parts[0])
            d = float(parts[STATIC_DISTANCE_COL])
            a = float(parts[STATIC_ANCHOR_COL])
        except ValueError:
            bad = next(i for i in (0, STATIC_DISTANCE_COL, STATIC_ANCHOR_COL) if not _is_float(parts[i]))
            quarantine.append((no, raw_ln, "hanyang_bad_number", f"column {bad + 1}: {parts[bad][:40]!r} is not a number"))
            continue
        if not (math.isfinite(t) and math.isfinite(d) and math.isfinite(a)):
            quarantine.append((no, raw_ln, "hanyang_bad_number", "non-finite time, distance or anchor id"))
            continue
        if not _rules.time_ok(t):
            quarantine.append((no, raw_ln, _rules.TIME_OUT_OF_RANGE, f"time {t!r} s is not below {_rules.MAX_ABS_TIME_S:g} s"))
            continue
        rows["t"].append(t)
        rows["node"].append(_node_id(a))
        rows["d"].append(d)
        rows["valid"].append(True)
        rows["reason"].append(None)
        rows["line"].append(no)
    return _parsed(rows, quarantine, len(lines), skipped, tag, {"summary_rows": summary}, max_distance_m)


def _is_float(b: bytes) -> bool:
    try:
        float(b)
        return True
    except ValueError:
        return False


ROS_COLS = ("%time", "field.stamp", "field.id", "field.x", "field.y", "field.z", "field.distanceFromTag")


def parse_ros(path: Path, tag: str = "T1", time: str = "stamp",
              max_distance_m: float = DEFAULT_MAX_DISTANCE_M) -> ParsedLog:
    lines = _raw_lines(path)
    quarantine: list[tuple[int, bytes, str, str | None]] = []
    skipped: dict[str, int] = {}
    rows: dict[str, list] = {k: [] for k in ("t", "node", "d", "valid", "reason", "line")}
    idx: dict[str, int] | None = None
    pos0 = None
    nf = 0
    for no, raw_ln in enumerate(lines, 1):
        ln = _rules.content(raw_ln)
        bound = _rules.line_bound_reason(ln)
        if bound and idx is not None:
            quarantine.append((no, raw_ln, *bound))
            continue
        if not ln.strip():
            skipped["blank"] = skipped.get("blank", 0) + 1
            continue
        parts = ln.split(b",")
        if idx is None:
            names = [p.decode("utf-8", "replace").strip() for p in parts]
            if ln.startswith(b"%time"):
                missing = [c for c in ROS_COLS if c not in names]
                if missing:
                    raise UwblocError(f"{path}: line {no}: ROS-echo header lacks column(s) {', '.join(missing)}")
                idx = {c: names.index(c) for c in ROS_COLS}
                nf = len(names)
                skipped["header"] = 1
                continue
            raise UwblocError(f"{path}: line {no}: expected the rostopic-echo header starting with %time")
        if b"\x00" in ln:
            quarantine.append((no, raw_ln, "hanyang_nul_bytes", "NUL bytes (truncated write)"))
            continue
        if len(parts) != nf:
            quarantine.append((no, raw_ln, "hanyang_bad_field_count", f"{len(parts)} fields, expected {nf}"))
            continue
        try:
            t_recv = int(parts[idx["%time"]])
            t_stamp = int(parts[idx["field.stamp"]])
            node = _node_id(float(parts[idx["field.id"]]))
            p = (float(parts[idx["field.x"]]), float(parts[idx["field.y"]]), float(parts[idx["field.z"]]))
            d = float(parts[idx["field.distanceFromTag"]])
        except ValueError:
            quarantine.append((no, raw_ln, "hanyang_bad_number", "a time, id, position or distance is not a number"))
            continue
        if pos0 is None:
            pos0 = (node, p)
        elif node != pos0[0] or max(abs(a - b) for a, b in zip(p, pos0[1])) > 1e-3:
            quarantine.append((no, raw_ln, "hanyang_anchor_moved",
                               f"anchor {node} at {p}, the file's first row says {pos0[0]} at {pos0[1]}"))
            continue
        ti = (t_stamp if time == "stamp" else t_recv) * 1e-9
        if not _rules.time_ok(ti):
            quarantine.append((no, raw_ln, _rules.TIME_OUT_OF_RANGE, f"time {ti!r} s is not below {_rules.MAX_ABS_TIME_S:g} s"))
            continue
        ok = math.isfinite(d)
        rows["t"].append(ti)
        rows["node"].append(node)
        rows["d"].append(d if ok else math.nan)
        rows["valid"].append(ok)
        rows["reason"].append(None if ok else "missing")
        rows["line"].append(no)
    if idx is None and len(lines) == skipped.get("blank", 0):
        return _parsed(rows, quarantine, len(lines), skipped, tag, {"anchor": None}, max_distance_m)  # empty file
    if idx is None:
        raise UwblocError(f"{path}: empty file (no rostopic-echo header)")
    extras = {"anchor": {"id": pos0[0], "position": list(pos0[1])} if pos0 else None}
    return _parsed(rows, quarantine, len(lines), skipped, tag, extras, max_distance_m)


def ros_anchor(path: Path) -> tuple[str, tuple[float, float, float]]:
    """The anchor id and position of a dynamic per-anchor file (its first data row)."""
    log = parse_ros(path)
    a = log.extras["anchor"]
    if a is None:
        raise UwblocError(f"{path}: no data row: cannot read the anchor position")
    return a["id"], tuple(a["position"])


def _max_d(raw, exp) -> float:
    return ingest_options(exp, raw)["max_distance_m"]


@range_reader("hanyang-static", keys=("tag",))
def read_hanyang_static(raw, exp) -> ParsedLog:
    return parse_static(raw.file, _tag(exp, raw), _max_d(raw, exp))


@range_reader("hanyang-ros", keys=("tag", "time"))
def read_hanyang_ros(raw, exp) -> ParsedLog:
    s = raw.section(exp.config_path)
    time = s.str("time", "stamp", choices=("stamp", "receive"))
    return parse_ros(raw.file, _tag(exp, raw), time, _max_d(raw, exp))


def read_rtk(path: Path, z_offset_m: float = 1.0) -> Truth:
    lines = _lines(path)
    t, pos, ln_no, heading = [], [], [], []
    rejected: list[tuple[int, str]] = []
    skipped: dict[str, int] = {}
    for no, ln in enumerate(lines, 1):
        if not ln.strip():
            skipped["blank"] = skipped.get("blank", 0) + 1
            continue
        if no == 1 and ln.startswith(b"timestamp"):
            skipped["header"] = 1
            continue
        parts = ln.split(b",")
        if len(parts) < 4:
            rejected.append((no, "bad_field_count"))
            continue
        try:
            v = [float(x) for x in parts[:5]]
        except ValueError:
            rejected.append((no, "bad_number"))
            continue
        if not all(math.isfinite(x) for x in v[:4]):
            rejected.append((no, "bad_number"))
            continue
        t.append(v[0] * 1e-9)
        pos.append([v[1], v[2], v[3] + z_offset_m])
        heading.append(v[4] if len(v) > 4 else math.nan)
        ln_no.append(no)
    tr = finish_truth(path, t, pos, None, None, ln_no, rejected, len(lines), skipped)
    tr.extras["z_offset_m"] = z_offset_m
    tr.extras["heading_deg_first"] = heading[0] if heading else None
    return tr


@truth_reader("hanyang-rtk", keys=("z_offset_m",))
def read_hanyang_rtk(gt, exp=None) -> Truth:
    cfg = exp.config_path if exp is not None else Path(gt.file)
    s = Section(cfg, "ground_truth", gt.options)
    z = s.float("z_offset_m", 1.0)
    s.check_unknown()
    return read_rtk(Path(gt.file), z)


def evaluation_window(t: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[float, float] | None:
    """The authors' scored return leg: from the first sample with x > 49.3 and y > -5,
    until the first later sample with x <= 12 and y > 3.4 (reference clock)."""
    start = np.flatnonzero((x > 49.3) & (y > -5))
    if start.size == 0:
        return None
    i0 = int(start[0])
    end = np.flatnonzero((np.arange(x.size) > i0) & (x <= 12) & (y > 3.4))
    if end.size == 0:
        return None
    return float(t[i0]), float(t[int(end[0])])
