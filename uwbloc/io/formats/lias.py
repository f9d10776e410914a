"""LIAS-CUHKSZ planar dataset: the 25-column wide range CSV and the motion-capture CSV.

Range file (``format = "lias"``): no header; per line the wall-clock time
(``2022-08-15 9:42:24.766``, read as UTC: both files of a recording share the clock) then
24 ranges in metres ordered a0-t0, a0-t1, a0-t2, a1-t0, ..., a7-t2. One measurement set per
(line, tag) holding that tag's 8 anchors (slot = anchor index + 1).

What the files really hold (checked against them, see docs/datasets.md):
- ``0`` / ``0.00`` is a dropout, not a range: the range is kept, invalid, reason
  ``dropout_zero``.
- Lines whose last field groups are empty (``...,1.87,,,``) are *shifted*: a whole
  anchor's three values are missing and the following anchors' values moved left (the
  remaining values match the neighbouring lines' a1..a7, not a0..a6). Which anchor is
  missing cannot be told from the line, so the line is quarantined
  (``lias_shifted_row``) instead of being misassigned.
- Some static files carry junk columns after the 24th range (empty, ``0`` or ``652.8``):
  ignored, counted in ``extras["extra_columns_nonempty"]``.
- An empty field in the middle (never seen so far) is a missing range (``missing``).

Options of ``[[raw]]``: ``tag_columns`` / ``anchor_columns`` (ids in the file's column
order; default t0..t2, a0..a7), ``use_tags`` (a subset), ``every = N`` (read every N-th
line only, the others counted as skipped ``thinned``: for quick runs on the ~95 Hz, ~110 s
static files).

Motion capture (``format = "lias-mocap"``): header ``time,x,y,z,rotation,,,``; body
centroid position (m) and four orientation components. Option ``orientation``: the
convention (``flipped-yaw``, default, established from the data; ``wxyz``; ``xyzw``;
see :func:`uwbloc.core.rigid_body.quat_from_components`).
"""

from __future__ import annotations

import datetime as _dt
from pathlib import Path

import numpy as np

from uwbloc.core.rigid_body import CONVENTIONS, quat_from_components
from uwbloc.errors import UwblocError
from uwbloc.io.formats import ParsedLog, Truth, _rules, range_reader, truth_reader
from uwbloc.options.ingest import ingest_options

N_ANCHORS = 8
N_TAGS = 3
DEFAULT_TAGS = tuple(f"t{j}" for j in range(N_TAGS))
DEFAULT_ANCHORS = tuple(f"a{i}" for i in range(N_ANCHORS))

_day_cache: dict[str, float] = {}


def parse_wallclock(s: str) -> float:
    """``YYYY-MM-DD H:MM:SS.fff`` -> seconds since the Unix epoch (the string read as UTC)."""
    s = s.strip()
    date, _, clock = s.partition(" ")
    day = _day_cache.get(date)
    if day is None:
        d = _dt.date.fromisoformat(date)
        day = float((d - _dt.date(1970, 1, 1)).days * 86400)
        _day_cache[date] = day
    h, m, sec = clock.split(":")
    hh, mm, ss = int(h), int(m), float(sec)
    if not (0 <= hh < 24 and 0 <= mm < 60 and 0 <= ss < 61):
        raise ValueError(f"time of day out of range: {clock!r}")
    return day + hh * 3600 + mm * 60 + ss


class LiasMatrix:
    """A LIAS range file parsed line by line.

    ``t`` (n,), ``ranges`` (n, 8, 3) metres with NaN for missing and for dropouts,
    ``reason`` (n, 8, 3) object (None, ``dropout_zero`` or ``missing``), ``line`` (n,) 1-based.
    """

    def __init__(self, path: Path, every: int = 1, max_distance_m: float = 500.0):
        self.path = Path(path)
        raw = _rules.split_lines(self.path.read_bytes())   # the shared line rule: LF only, CR kept
        self.lines_total = len(raw)
        self.quarantine: list[tuple[int, bytes, str, str | None]] = []
        self.skipped: dict[str, int] = {}
        self.extra_nonempty = 0
        t, vals, lines = [], [], []
        nexp = 1 + N_ANCHORS * N_TAGS
        for i, b in enumerate(raw, start=1):
            if every > 1 and (i - 1) % every:
                self.skipped["thinned"] = self.skipped.get("thinned", 0) + 1
                continue
            if not b.strip():
                self.skipped["blank"] = self.skipped.get("blank", 0) + 1
                continue
            bound = _rules.line_bound_reason(_rules.content(b))
            if bound:
                self.quarantine.append((i, b, *bound))
                continue
            try:
                s = _rules.content(b).decode("utf-8")
            except UnicodeDecodeError:
                self.quarantine.append((i, b, "bad_encoding", "not UTF-8"))
                continue
            f = s.split(",")
            if len(f) < nexp:
                self.quarantine.append((i, b, "too_few_columns", f"{len(f)} fields, expected {nexp}"))
                continue
            try:
                ti = parse_wallclock(f[0])
            except ValueError as e:
                self.quarantine.append((i, b, "bad_time", str(e)[:200]))
                continue
            if not _rules.time_ok(ti):
                self.quarantine.append((i, b, _rules.TIME_OUT_OF_RANGE,
                                        f"time {ti!r} s is not below {_rules.MAX_ABS_TIME_S:g} s"))
                continue
            r = [x.strip() for x in f[1:nexp]]
            self.extra_nonempty += sum(1 for x in f[nexp:] if x.strip())
            empty = [x == "" for x in r]
            if any(empty):
                k = empty.index(True)
                if all(empty[k:]) and len(r) - k >= N_TAGS:
                    self.quarantine.append((i, b, "lias_shifted_row",
                                            f"last {len(r) - k} range fields empty: "
                                            f"{(len(r) - k) // N_TAGS} anchor group(s) missing and the rest "
                                            "shifted left; anchor assignment ambiguous"))
                    continue
            try:
                v = [float(x) if x else np.nan for x in r]
            except ValueError as e:
                self.quarantine.append((i, b, "bad_number", str(e)[:200]))
                continue
            t.append(ti)
            vals.append(v)
            lines.append(i)
        self.t = np.asarray(t, dtype=float)
        arr = np.asarray(vals, dtype=float).reshape(-1, N_ANCHORS, N_TAGS)
        # the shared validity rule (NaN missing, inf, negative, above max_distance_m), and
        # this format's own: 0 is a dropout
        reason = _rules.range_reasons(arr, max_distance_m)
        reason[arr == 0] = "dropout_zero"
        bad = ~np.isnan(arr) & ((arr <= 0) | ~np.isfinite(arr))
        arr[bad] = np.nan
        self.ranges = arr
        self.reason = reason
        self.line = np.asarray(lines, dtype=np.int64)

    @property
    def lines_accepted(self) -> int:
        return int(self.line.size)


def _tag_subset(opts: dict, tag_ids: list[str]) -> list[int]:
    use = opts.get("use_tags")
    if use is None:
        return list(range(N_TAGS))
    out = []
    for u in use:
        if u not in tag_ids:
            raise UwblocError(f"raw option use_tags: unknown tag {u!r}; tags: {', '.join(tag_ids)}")
        out.append(tag_ids.index(u))
    return out


@range_reader("lias", keys=("tag_columns", "anchor_columns", "use_tags", "every"))
def read_lias(raw, exp) -> ParsedLog:
    s = raw.section(exp.config_path)
    tag_ids = [str(x) for x in s.list("tag_columns", list(DEFAULT_TAGS), item=str)]
    anchor_ids = [str(x) for x in s.list("anchor_columns", list(DEFAULT_ANCHORS), item=str)]
    if len(tag_ids) != N_TAGS or len(anchor_ids) != N_ANCHORS:
        raise UwblocError(f"{exp.config_path}: raw[{raw.index}]: tag_columns needs {N_TAGS} ids and "
                          f"anchor_columns {N_ANCHORS} ids (the file's column order)")
    s.list("use_tags", None, item=str)  # validated; other keys (pose, ...) belong to later stages
    every = s.int("every", 1, min=1)
    use = _tag_subset(raw.options, tag_ids)
    m = LiasMatrix(raw.file, every, ingest_options(exp, raw)["max_distance_m"])
    n = m.line.size
    T = len(use)
    # one set per (line, tag): set order = line order, then tag order
    rows_t = np.repeat(np.arange(n), T * N_ANCHORS)
    tag_k = np.tile(np.repeat(np.asarray(use), N_ANCHORS), n)
    anc_k = np.tile(np.arange(N_ANCHORS), n * T)
    set_index = np.repeat(np.arange(n * T, dtype=np.int64), N_ANCHORS)
    dist = m.ranges[rows_t, anc_k, tag_k]
    reason = m.reason[rows_t, anc_k, tag_k]
    cols = {
        "set_index": set_index,
        "t_package": m.t[rows_t],
        "tag": np.asarray(tag_ids, dtype=object)[tag_k],
        "node": np.asarray(anchor_ids, dtype=object)[anc_k],
        "slot": (anc_k + 1).astype(np.int16),
        "n_slots": np.full(rows_t.size, N_ANCHORS, dtype=np.int16),
        "distance_m": dist,
        "valid": np.array([r is None for r in reason], dtype=bool),
        "reason": reason,
        "method": np.full(rows_t.size, "reported", dtype=object),
        "line": m.line[rows_t],
    }
    log = ParsedLog(cols, m.quarantine, m.lines_total, m.lines_accepted, m.skipped,
                    extras={"extra_columns_nonempty": m.extra_nonempty,
                            "dropouts": int(np.sum(m.reason == "dropout_zero"))})
    log.check_accounting()
    return log


def read_mocap(path: Path, orientation: str = "flipped-yaw") -> Truth:
    if orientation not in CONVENTIONS:
        raise UwblocError(f"lias-mocap: orientation {orientation!r}; expected one of {', '.join(CONVENTIONS)}")
    raw = Path(path).read_bytes().splitlines()
    t, X, bad = [], [], []
    for i, b in enumerate(raw, start=1):
        s = b.decode("utf-8", "replace").strip()
        if not s:
            continue
        if i == 1 and s.lower().startswith("time"):
            continue
        f = s.split(",")
        try:
            t.append(parse_wallclock(f[0]))
            X.append([float(x) for x in f[1:8]])
        except (ValueError, IndexError):
            if len(t) > len(X):
                t.pop()
            bad.append(i)
    if not t:
        raise UwblocError(f"{path}: no motion-capture samples (expected 'time,x,y,z,rotation,,,' rows)")
    t = np.asarray(t)
    X = np.asarray(X)
    order = np.argsort(t, kind="stable")
    t, X = t[order], X[order]
    keep = np.r_[True, np.diff(t) > 0]
    t, X = t[keep], X[keep]
    q = quat_from_components(X[:, 3:7], orientation)
    return Truth(t=t, pos=X[:, 0:3].copy(), quat=q, vel=None,
                 extras={"orientation": orientation, "bad_lines": bad, "samples": int(t.size),
                         "duplicate_times": int((~keep).sum())})


@truth_reader("lias-mocap", keys=("orientation",))
def read_lias_mocap(gt, exp) -> Truth:
    orientation = gt.options.get("orientation", "flipped-yaw")
    if not isinstance(orientation, str) or orientation not in CONVENTIONS:
        raise UwblocError(f"{exp.config_path}: key 'ground_truth.orientation': expected one of "
                          f"{', '.join(CONVENTIONS)}, got {orientation!r}")
    return read_mocap(gt.file, orientation)
