"""``uwbloc import csv SRC OUT``: any long-format range log (one row per range).

SRC is the range CSV, or a folder holding ``import.toml`` (the same options as a file;
paths in it relative to that folder). Options (``--set KEY=VALUE`` override the file):

range log (``[[raw]] format = "long-csv"``, see uwbloc/io/formats/long_csv.py)
  ``ranges`` (file, when SRC is a folder), ``time``, ``tag`` or ``tag_value``, ``anchor``,
  ``range`` (column names, or 0-based numbers with ``header = false``), ``range_unit``
  (m | cm | mm), ``time_unit`` (s | ms | us | ns), ``delimiter``, ``header``,
  ``set_column``, ``anchor_x``/``anchor_y``/``anchor_z`` (anchor position columns)
anchors
  ``anchors``: CSV file ``id,x,y[,z]`` (a header line is recognised and skipped);
  ``anchor_unit`` (m | cm | mm). Without it the positions come from the anchor_x/y/z
  columns of the range log (first row per anchor).
ground truth (optional; read by the generic truth reader ``csv``)
  ``truth`` (file), ``truth_time``, ``truth_x``, ``truth_y``, ``truth_z``, ``truth_yaw``,
  ``truth_time_unit``, ``truth_length_unit``, ``truth_delimiter``, ``clock_offset_s``
  (seconds or "estimate"; default 0)
experiment
  ``name``, ``dimension`` (2), ``sigma_m`` (a fixed range sigma; default: identified by localize),
  ``calibration`` (a calibration experiment folder, as seen from OUT), ``slot_s`` (0).

docs/import.md walks through examples/csv-demo/.
"""

from __future__ import annotations

import csv as _csv
import io
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from uwbloc.config import GroundTruth
from uwbloc.errors import UwblocError
from uwbloc.importers import Importer
from uwbloc.importers._common import EXPERIMENT_KEYS, TomlDoc, anchor_z, finish, ref, score_table, tag_tables, warn
from uwbloc.io.formats import get_truth_reader
from uwbloc.io.formats.long_csv import RANGE_UNITS, TIME_UNITS, column_index, split_rows

RAW_KEYS = ("time", "tag", "tag_value", "anchor", "range", "range_unit", "time_unit", "delimiter", "header",
            "set_column", "set_tolerance_s", "anchor_x", "anchor_y", "anchor_z")
TRUTH_COLS = {"truth_time": "t", "truth_x": "x", "truth_y": "y", "truth_z": "z", "truth_yaw": "yaw",
              "truth_qx": "qx", "truth_qy": "qy", "truth_qz": "qz", "truth_qw": "qw"}
KNOWN = set(RAW_KEYS) | set(TRUTH_COLS) | {
    "ranges", "anchors", "anchor_unit", "truth", "truth_time_unit", "truth_length_unit", "truth_delimiter",
    "truth_angle_unit", "clock_offset_s", "name", "dimension", "sigma_m", "calibration", "slot_s", "description",
    *EXPERIMENT_KEYS}


def read_anchors_file(path: Path, unit: str = "m") -> list[tuple[str, float, float, float | None]]:
    """``id,x,y[,z]`` rows (comma, semicolon or whitespace separated); a header is skipped."""
    if unit not in RANGE_UNITS:
        raise UwblocError(f"anchor_unit {unit!r}: expected one of {', '.join(RANGE_UNITS)}")
    k = RANGE_UNITS[unit]
    out = []
    for i, ln in enumerate(Path(path).read_text(encoding="utf-8-sig").splitlines(), start=1):
        s = ln.strip()
        if not s or s.startswith("#"):
            continue
        delim = "," if "," in s else (";" if ";" in s else None)
        f = [x.strip() for x in (next(_csv.reader(io.StringIO(s), delimiter=delim)) if delim else s.split())]
        if len(f) < 3:
            raise UwblocError(f"{path}:{i}: expected id,x,y[,z], got {s!r}")
        try:
            x, y = float(f[1]) * k, float(f[2]) * k
            z = float(f[3]) * k if len(f) > 3 and f[3] else None
        except ValueError:
            if not out:  # the header line
                continue
            raise UwblocError(f"{path}:{i}: non-numeric coordinate in {s!r}") from None
        out.append((f[0], x, y, z))
    if not out:
        raise UwblocError(f"{path}: no anchors (expected lines id,x,y[,z])")
    return out


def anchors_from_columns(path: Path, o: dict[str, Any]) -> list[tuple[str, float, float, float | None]]:
    delim = o.get("delimiter", ",")
    lines, rows = split_rows(path, delim)
    header = rows[0] if o.get("header", True) and rows else None
    where = f"{path}: "
    ia = column_index(o["anchor"], header, "anchor", where)
    ix = column_index(o["anchor_x"], header, "anchor_x", where)
    iy = column_index(o["anchor_y"], header, "anchor_y", where)
    iz = column_index(o["anchor_z"], header, "anchor_z", where) if "anchor_z" in o else None
    seen: dict[str, tuple[str, float, float, float | None]] = {}
    for r in rows[1 if header is not None else 0:]:
        if not r or r[0].lstrip().startswith("#"):
            continue
        try:
            a = r[ia].strip()
            if a and a not in seen:
                seen[a] = (a, float(r[ix]), float(r[iy]), float(r[iz]) if iz is not None else None)
        except (ValueError, IndexError):
            continue
    if not seen:
        raise UwblocError(f"{path}: no anchor positions found in columns {o['anchor_x']!r}, {o['anchor_y']!r}")
    return list(seen.values())


def run(src: Path, out: Path, opts: dict[str, Any]) -> list[Path]:
    src = Path(src)
    base = src if src.is_dir() else src.parent
    o: dict[str, Any] = {}
    if src.is_dir():
        cfg = src / "import.toml"
        if not cfg.exists():
            raise UwblocError(f"{src}: a folder needs an import.toml with the column mapping (or give the CSV file)")
        o.update(tomllib.loads(cfg.read_text(encoding="utf-8")))
    o.update(opts)
    unknown = sorted(set(o) - KNOWN)
    if unknown:
        raise UwblocError(f"csv importer: unknown option {unknown[0]!r}; known: {', '.join(sorted(KNOWN))}")
    if src.is_dir():
        if "ranges" not in o:
            raise UwblocError(f"{src}/import.toml: 'ranges' (the range CSV file) is required")
        ranges = (base / o["ranges"]).resolve()
    else:
        ranges = src
    if not ranges.exists():
        raise UwblocError(f"{ranges}: range log not found")
    for k in ("time", "anchor", "range"):
        if k not in o:
            raise UwblocError(f"csv importer: option {k!r} (the {k} column) is required, e.g. --set {k}=<column>")
    if "tag" not in o and "tag_value" not in o:
        raise UwblocError("csv importer: give the tag column (--set tag=<column>) or one tag id (--set tag_value=T1)")
    if o.get("range_unit", "m") not in RANGE_UNITS or o.get("time_unit", "s") not in TIME_UNITS:
        raise UwblocError(f"csv importer: range_unit in {', '.join(RANGE_UNITS)}; time_unit in {', '.join(TIME_UNITS)}")
    if "anchors" in o:
        anchors = read_anchors_file((base / o["anchors"]).resolve(), o.get("anchor_unit", "m"))
    elif "anchor_x" in o and "anchor_y" in o:
        anchors = anchors_from_columns(ranges, o)
    else:
        raise UwblocError("csv importer: give an anchors file (--set anchors=FILE with id,x,y[,z]) "
                          "or anchor position columns (--set anchor_x=... --set anchor_y=...)")
    anchors = anchor_z(anchors, o)
    tags = sorted(_tags(ranges, o))
    t_span = _check_ranges(ranges, o)
    name = str(o.get("name", out.name))
    doc = TomlDoc(f"Imported by `uwbloc import csv` from {ranges.name} (long-format ranges), referenced in place.")
    doc.table("experiment", {"name": name, "kind": "localization", "dimension": int(o.get("dimension", 2)),
                             "description": str(o.get("description", f"long-format CSV {ranges.name}"))})
    for aid, x, y, z in anchors:
        doc.array_item("anchors", {"id": aid, "x": x, "y": y, "z": z})
    tag_items = tag_tables(tags, o)
    for item in tag_items:
        doc.array_item("tags", item)
    raw = {"file": ref(ranges, out), "format": "long-csv"}
    raw.update({k: o[k] for k in RAW_KEYS if k in o})
    doc.array_item("raw", raw)
    doc.table("timing", {"slot_s": float(o.get("slot_s", 0.0))})
    if "truth" in o:
        cols = {v: o[k] for k, v in TRUTH_COLS.items() if k in o}
        if not {"t", "x", "y"} <= set(cols):
            raise UwblocError("csv importer: a truth file needs truth_time, truth_x and truth_y columns")
        gt = {"file": ref((base / o["truth"]).resolve(), out), "format": "csv",
              "clock_offset_s": o.get("clock_offset_s", 0.0), "columns": cols,
              "time_unit": o.get("truth_time_unit"), "length_unit": o.get("truth_length_unit"),
              "angle_unit": o.get("truth_angle_unit"), "delimiter": o.get("truth_delimiter")}
        heights = {i.get("height") for i in tag_items}
        if "z" not in cols:
            if len(heights) == 1 and None not in heights:
                gt["z"] = heights.pop()  # the truth's height = the (one) tag height: residuals in 3D
            elif any(z is not None for *_, z in anchors):
                warn("the truth has no z column and the tags no (common) height: the range residuals of the score "
                     "stage take the truth at z = 0 against anchors with heights; give truth_z or tag_height")
        _check_truth(gt, out, anchors, t_span, o, tags)
        doc.table("ground_truth", gt)
    # sigma_m only when the user gives one: otherwise the localize stage identifies it from the ranges
    ap = {**({"sigma_m": float(o["sigma_m"])} if "sigma_m" in o else {}), "min_valid_m": 0.0}
    if "calibration" in o:
        ap["calibration"] = str(o["calibration"])
    doc.table("apply", ap)
    sc = score_table(o)
    if sc:
        doc.table("score", sc)
    return [finish(out, doc)]


def _check_ranges(ranges: Path, o: dict[str, Any]) -> tuple[float, float]:
    """The mapping against the range file, before anything is written: every mapped column
    exists (column_index raises with the header's names), the ranges' unit is plausible
    (median of the readable ranges between 5 cm and 1 km once converted), and the time
    column gives at least one number. Returns the time span (s)."""
    delim = o.get("delimiter", ",")
    lines, rows = split_rows(ranges, delim)
    header = None
    body = rows
    if o.get("header", True):
        while body and (body[0] is None or not any(x.strip() for x in body[0])):
            body = body[1:]
        header, body = (body[0], body[1:]) if body else (None, [])
    where = f"{ranges}: "
    keys = [k for k in ("time", "anchor", "range", "tag", "set_column", "anchor_x", "anchor_y", "anchor_z") if k in o]
    ci = {k: column_index(o[k], header, k, where) for k in keys}
    ts, rs = [], []
    for r in body:
        if not r or r[0].lstrip().startswith("#") or len(r) <= max(ci.values()):
            continue
        try:
            ts.append(float(r[ci["time"]]) * TIME_UNITS[o.get("time_unit", "s")])
        except ValueError:
            continue
        try:
            v = float(r[ci["range"]]) * RANGE_UNITS[o.get("range_unit", "m")]
            if v == v and v > 0:
                rs.append(v)
        except ValueError:
            pass
    if not ts:
        raise UwblocError(f"{ranges}: no row has a number in the time column {o['time']!r}")
    if rs:
        med = sorted(rs)[len(rs) // 2]
        if not 0.05 <= med <= 1000.0:
            raise UwblocError(f"{ranges}: the median range is {med:g} m with range_unit = "
                              f"{o.get('range_unit', 'm')!r}: implausible for UWB (5 cm .. 1 km); check range_unit")
    return min(ts), max(ts)


def _check_truth(gt: dict[str, Any], out: Path, anchors: list, t_span: tuple[float, float], o: dict[str, Any],
                 tags: list[str]) -> None:
    """Read the truth with the reader the experiment will use (columns exist, rows parse),
    then check its unit against the anchors (the truth lies within 10x the anchors'
    extent of their centre) and its time span against the ranges' (they overlap, with the
    clock offset; with "estimate", within 10 s). A ``{tag}`` file name (one truth file per
    tag): every tag of the log must have its file, and each is checked."""
    opts = {k: v for k, v in gt.items() if k not in ("file", "format", "clock_offset_s") and v is not None}
    g = GroundTruth(Path(out, gt["file"]).resolve() if not Path(gt["file"]).is_absolute() else Path(gt["file"]),
                    "csv", gt["clock_offset_s"], opts)
    if g.per_tag:
        missing = [t for t in tags if not g.file_for(t).exists()]
        if missing:
            raise UwblocError(f"truth {gt['file']!r}: no file for tag(s) {', '.join(missing)} "
                              f"(expected {g.file_for(missing[0])})")
    for one in ([g.for_tag(t) for t in tags] if g.per_tag else [g]):
        _check_one_truth(one, anchors, t_span, o)


def _check_one_truth(g, anchors: list, t_span: tuple[float, float], o: dict[str, Any]) -> None:
    off = g.clock_offset
    if not g.file.exists():
        raise UwblocError(f"ground truth file {g.file} does not exist")
    tr = get_truth_reader("csv")(g, None)
    a = np.array([[x, y] for _, x, y, _ in anchors], float)
    centre = a.mean(axis=0)
    extent = max(float(np.max(np.linalg.norm(a - centre, axis=1))), 0.1)
    far = float(np.median(np.linalg.norm(tr.pos[:, :2] - centre, axis=1)))
    if far > 10 * extent:
        raise UwblocError(f"{g.file}: the truth lies a median {far:g} m from the anchors' centre, which are "
                          f"{extent:g} m apart from it: check truth_length_unit ({o.get('truth_length_unit', 'm')!r}) "
                          f"and anchor_unit ({o.get('anchor_unit', 'm')!r})")
    shift = off if isinstance(off, (int, float)) else 0.0
    slack = 10.0 if off == "estimate" else 0.0
    lo, hi = max(t_span[0] + shift, float(tr.t[0])), min(t_span[1] + shift, float(tr.t[-1]))
    if not lo < hi + slack:
        raise UwblocError(f"{g.file}: the truth ({tr.t[0]:.3f}..{tr.t[-1]:.3f} s) does not overlap the ranges "
                          f"({t_span[0]:.3f}..{t_span[1]:.3f} s, clock offset {off}); check time_unit "
                          f"({o.get('time_unit', 's')!r}), truth_time_unit and clock_offset_s")


def _tags(ranges: Path, o: dict[str, Any]) -> set[str]:
    if "tag_value" in o:
        return {str(o["tag_value"])}
    lines, rows = split_rows(ranges, o.get("delimiter", ","))
    header = rows[0] if o.get("header", True) and rows else None
    it = column_index(o["tag"], header, "tag", f"{ranges}: ")
    itime = column_index(o["time"], header, "time", f"{ranges}: ")
    out = set()
    for r in rows[1 if header is not None else 0:]:
        if not r or len(r) <= max(it, itime) or not r[it].strip() or r[0].lstrip().startswith("#"):
            continue
        try:
            float(r[itime])  # a row the reader will accept (others are quarantined at ingest)
        except ValueError:
            continue
        out.add(r[it].strip())
    if not out:
        raise UwblocError(f"{ranges}: no tag ids in column {o['tag']!r}")
    return out


IMPORTER = Importer(kind="csv", help="any long-format range CSV (column mapping and units as options)", run=run)
