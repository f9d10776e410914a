"""Importer ``hanyang``: the Hanyang outdoor UWB dataset (cucudasluv/UWB-dataset).

``uwbloc import hanyang SRC OUT`` where SRC is

- a static folder (``Static_measurements/LOS`` or ``.../LOS/height_100.0cm``: files
  ``<D>m.csv``): a *calibration* experiment, one ``[[raw]]`` per file with
  ``true_distance_m = D`` from the file name (format ``hanyang-static``);
- a dynamic case folder (``Dynamic_measurements/LOS/Trajectory_A/Case_1``: ``A<k>.csv``
  per anchor + ``trajectory.csv``): a *localization* experiment, anchors from the files'
  own positions, ground truth ``hanyang-rtk`` (tag at GNSS z + 1 m) with
  ``clock_offset_s = "estimate"``, ``[score] windows`` = the authors' scored return leg,
  ``[apply] calibration`` = option ``calibration`` (a folder relative to OUT; default
  ``../real-hanyang-static-los``).

Options (``--set KEY=VALUE``): ``calibration`` (str, "" = none), ``tag`` (default "T1"),
``fallback_node`` (default "12": the only anchor the static runs calibrate; the dynamic
anchors 3, 5, 9 use its model, see docs/calibration.md).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from uwbloc.errors import UwblocError
from uwbloc.importers import Importer
from uwbloc.importers._common import TomlDoc, finish, ref
from uwbloc.io.formats.hanyang import evaluation_window, read_rtk, ros_anchor

_DIST = re.compile(r"^(\d+(?:\.\d+)?)m\.csv$")
SOURCE = "cucudasluv/UWB-dataset @ c125998 (Apache-2.0)"


def _static_files(src: Path) -> list[tuple[float, Path]]:
    cands = [p for p in src.glob("*.csv") if _DIST.match(p.name)]
    if not cands:
        subs = sorted(d for d in src.glob("height_*") if d.is_dir())
        if len(subs) > 1:
            raise UwblocError(f"{src}: several height folders ({', '.join(d.name for d in subs)}): pick one as SRC")
        if subs:
            cands = [p for p in subs[0].glob("*.csv") if _DIST.match(p.name)]
    return sorted((float(_DIST.match(p.name).group(1)), p) for p in cands)


def _condition(src: Path) -> str:
    parts = [p.upper() for p in src.resolve().parts]
    return "NLOS" if "NLOS" in parts else ("LOS" if "LOS" in parts else "unknown")


def _import_static(src: Path, out: Path, opts: dict[str, Any]) -> list[Path]:
    files = _static_files(src)
    if not files:
        raise UwblocError(f"{src}: no <D>m.csv static files here (expected e.g. Static_measurements/LOS)")
    cond = _condition(src)
    tag = str(opts.get("tag", "T1"))
    doc = TomlDoc(f"Imported by `uwbloc import hanyang` from {SOURCE}.\n"
                  f"Static {cond} runs, one anchor (id 12), tag and anchor 1.0 m high; true distance from each file name.")
    doc.table("experiment", {"name": out.name, "kind": "calibration",
                             "description": f"Hanyang outdoor static {cond} ranging, {files[0][0]:g}-{files[-1][0]:g} m, "
                                            f"{len(files)} distances", "dimension": 3})
    doc.array_item("tags", {"id": tag})
    for d, p in files:
        doc.array_item("raw", {"file": ref(p, out), "format": "hanyang-static", "true_distance_m": d})
    doc.table("trim", {"max_distance_m": 100.0}, {"max_distance_m": "the static runs reach 60 m"})
    doc.table("calibrate", {"trim_fraction": 0.05})
    return [finish(out, doc)]


def _import_dynamic(src: Path, out: Path, opts: dict[str, Any]) -> list[Path]:
    anchors = sorted(src.glob("A*.csv"), key=lambda p: int(re.sub(r"\D", "", p.stem) or 0))
    traj = src / "trajectory.csv"
    if not anchors or not traj.exists():
        raise UwblocError(f"{src}: expected A<k>.csv per anchor and trajectory.csv (a Dynamic_measurements case folder)")
    cond = _condition(src)
    tag = str(opts.get("tag", "T1"))
    calib = opts.get("calibration", "../real-hanyang-static-los")
    fallback = str(opts.get("fallback_node", "12"))
    tr = read_rtk(traj)
    win = evaluation_window(tr.t, tr.pos[:, 0], tr.pos[:, 1])
    doc = TomlDoc(f"Imported by `uwbloc import hanyang` from {SOURCE}.\n"
                  f"Dynamic {cond}, {src.parent.name} {src.name}: 4 anchors in a ~2 m cluster (poor geometry on purpose),\n"
                  "RTK-GNSS reference at 8 Hz. Authors' 2D RMSE (RMSD_results.txt) on the scored window: "
                  + ("LOS LS 1.04 m, ESKF 1.12 m." if cond == "LOS" else "NLOS LS 0.98 m, ESKF 0.94 m."))
    doc.table("experiment", {"name": out.name, "kind": "localization",
                             "description": f"Hanyang outdoor dynamic {cond}, Trajectory A case 1", "dimension": 2})
    for p in anchors:
        aid, (x, y, z) = ros_anchor(p)
        doc.array_item("anchors", {"id": aid, "x": x, "y": y, "z": z}, {"id": f"from {p.name}"})
    doc.array_item("tags", {"id": tag, "height": 1.0}, {"height": "authors: tag 1 m above the GNSS reference"})
    for p in anchors:
        doc.array_item("raw", {"file": ref(p, out), "format": "hanyang-ros"})
    doc.table("ground_truth", {"file": ref(traj, out), "format": "hanyang-rtk", "clock_offset_s": "estimate",
                               "z_offset_m": 1.0})
    if win is not None:
        doc.table("score", {"windows": [[round(win[0], 6), round(win[1], 6)]]},
                  {"windows": "authors' scored return leg (first x > 49.3 & y > -5 until x <= 12 & y > 3.4), "
                              "UWB (= Unix) clock, nominal offset 0"})
    apply = {"min_valid_m": 2.0}
    if calib:
        apply = {"calibration": str(calib), "fallback_node": fallback, **apply}
    doc.table("apply", apply, {"fallback_node": "static runs calibrate anchor 12 only"} if calib else None)
    doc.table("trim", {"max_distance_m": 80.0}, {"max_distance_m": "the trajectory stays within ~55 m of the anchors"})
    # the authors' own estimates, scored by our scorer beside ours (their RMSD_results.txt
    # figures come out of it with the clock offset fixed at 0: tests/test_hanyang.py)
    for fname, name in (("LS.csv", "authors-ls"), ("ESKF.csv", "authors-eskf")):
        if (src / fname).exists():
            doc.array_item("localize.external", {"name": name, "file": ref(src / fname, out), "format": "csv",
                                                 "columns": {"t": "timestamp", "x": "x", "y": "y", "z": "z"},
                                                 "time_unit": "ns"},
                           {"name": f"the authors' {fname[:-4]} estimate ({fname}), on the UWB clock"})
    return [finish(out, doc)]


def run(src: Path, out: Path, opts: dict[str, Any]) -> list[Path]:
    src = Path(src)
    out = Path(out)
    if not src.is_dir():
        raise UwblocError(f"{src}: not a folder (give a Static_measurements/<LOS|NLOS> or a Dynamic case folder)")
    if (src / "trajectory.csv").exists():
        return _import_dynamic(src, out, opts)
    return _import_static(src, out, opts)


def shared(datasets: Path) -> list[tuple[Path, str, dict[str, Any]]]:
    h = Path(datasets) / "hanyang-outdoor"
    return [
        (h / "Static_measurements" / "LOS", "real-hanyang-static-los", {}),
        (h / "Static_measurements" / "NLOS", "real-hanyang-static-nlos", {}),
        (h / "Dynamic_measurements" / "LOS" / "Trajectory_A" / "Case_1", "real-hanyang-los", {}),
        (h / "Dynamic_measurements" / "NLOS" / "Trajectory_A" / "Case_1", "real-hanyang-nlos", {}),
    ]


IMPORTER = Importer(kind="hanyang", help="Hanyang outdoor UWB dataset: static runs (calibration) and dynamic "
                    "Trajectory A cases (localization)", run=run, shared=shared)
