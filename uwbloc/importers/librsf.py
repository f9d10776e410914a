"""``uwbloc import librsf SRC OUT``: a libRSF UWB dataset (range2 / point2 text records).

SRC is the folder holding ``*_Input.txt`` and ``*_GT.txt`` (e.g. librsf-labyrinth/) or the
input file itself. The anchors (id and planar position) are taken from the range2
records; the ground truth from the point2 records (same clock: clock offset 0). The
robot carries one UWB module (tag ``robot``). Options: ``name``, ``sigma_m`` (the
uncalibrated range sigma for ``[apply]``; default: the square root of the records' own
variance).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from uwbloc.errors import UwblocError
from uwbloc.importers import Importer
from uwbloc.importers._common import TomlDoc, finish, ref
from uwbloc.io.formats.librsf import scan_range2


def _files(src: Path) -> tuple[Path, Path | None]:
    if src.is_file():
        inp = src
        gt = src.with_name(src.name.replace("_Input", "_GT"))
        return inp, gt if gt.exists() and gt != inp else None
    ins = sorted(src.glob("*_Input.txt"))
    if len(ins) != 1:
        raise UwblocError(f"{src}: expected exactly one *_Input.txt libRSF file, found {len(ins)}")
    gt = ins[0].with_name(ins[0].name.replace("_Input", "_GT"))
    return ins[0], gt if gt.exists() else None


def _variance(inp: Path) -> float | None:
    vs = []
    for b in inp.read_bytes().splitlines():
        f = b.split()
        if len(f) >= 4 and f[0] == b"range2":
            try:
                vs.append(float(f[3]))
            except ValueError:
                pass
    vs = [v for v in vs if v > 0 and math.isfinite(v)]
    return sorted(vs)[len(vs) // 2] if vs else None


def _spacing(inp: Path) -> float:
    ts = []
    for b in inp.read_bytes().splitlines():
        f = b.split()
        if len(f) >= 2 and f[0] == b"range2":
            try:
                ts.append(float(f[1]))
            except ValueError:
                pass
    d = sorted(b - a for a, b in zip(ts, ts[1:]) if b > a)
    return d[len(d) // 2] if d else 0.0


def run(src: Path, out: Path, opts: dict[str, Any]) -> list[Path]:
    src = Path(src)
    inp, gt = _files(src)
    anchors = scan_range2(inp)
    if len(anchors) < 3:
        raise UwblocError(f"{inp}: {len(anchors)} anchors in the range2 records; localization needs at least 3")
    var = _variance(inp)
    slot = _spacing(inp)
    sigma = opts.get("sigma_m")   # a user's fixed sigma; by default the localize stage identifies it
    name = str(opts.get("name", out.name))
    doc = TomlDoc(f"Imported by `uwbloc import librsf` from {inp.name} (libRSF text records), referenced in place.\n"
                  "Anchors: positions carried by the range2 records. Ground truth: point2 records (same clock).")
    doc.table("experiment", {"name": name, "kind": "localization", "dimension": 2,
                             "description": f"libRSF {inp.stem.replace('_Input', '')}: {sum(a[2] for a in anchors.values())} "
                                            f"ranges to {len(anchors)} anchors, round-robin"})
    for aid in sorted(anchors, key=lambda a: (len(a), a)):
        x, y, n = anchors[aid]
        doc.array_item("anchors", {"id": aid, "x": x, "y": y}, comments={"y": f"{n} range2 records"})
    doc.array_item("tags", {"id": "robot"})
    doc.array_item("raw", {"file": ref(inp, out), "format": "librsf", "tag": "robot"})
    doc.table("timing", {"slot_s": round(slot, 4)},
              comments={"slot_s": "median spacing of the range2 records (one polling round = one set)"})
    if gt is not None:
        doc.table("ground_truth", {"file": ref(gt, out), "format": "librsf-gt", "clock_offset_s": 0.0})
    app = {"sigma_m": float(sigma)} if sigma is not None else {}
    doc.table("apply", {**app, "min_valid_m": 0.0},
              comments={"min_valid_m": "a 2.4 m square: short ranges are normal",
                        **({"sigma_m": "given to the importer"} if sigma is not None else {})})
    if var:
        doc.comment(f"\n(the records' own median range sigma is {math.sqrt(var):.4f} m; the localize stage identifies\n"
                    "the sigma of each anchor from the ranges and reports it beside this)")
    return [finish(out, doc)]


def shared(datasets: Path) -> list[tuple[Path, str, dict[str, Any]]]:
    return [(Path(datasets) / "librsf-labyrinth", "real-librsf", {})]


IMPORTER = Importer(kind="librsf", help="libRSF range2/point2 text records (e.g. the labyrinth dataset)",
                    run=run, shared=shared)
