"""``uwbloc import lias SRC OUT``: the LIAS-CUHKSZ planar dataset (lias-planar/).

Writes, referencing the files in place:

- a calibration experiment from ``Static/8.14`` (5 poses at heading ~0: ``pose = [x, y,
  z, yaw]`` per [[raw]] from Static/README's table, all 3 tags, 3D geometry);
- a localization experiment per dynamic run (``fast``, ``mid``): 8 anchors, 3 tags with
  lever arms and the trolley's known antenna height, calibration from the static
  experiment only, motion capture as ground truth with ``clock_offset_s = "estimate"``.

Anchors, lever arms and poses are read from the dataset's READMEs (not hard-coded). The
motion-capture orientation convention and the lever arms are checked against the ranges
(:func:`lever_arm_analysis`, docs/datasets.md): a tag's README lever arm is replaced by the
least-squares estimate when the estimate clearly fits better (``lever_arms = "auto"``).

Options (``--set KEY=VALUE``): ``part`` = all | static | fast | mid | fast-uncal | mid-uncal
(all: OUT is a folder receiving ``lias-static``, ``lias-fast``, ``lias-mid`` and the
uncalibrated ``lias-fast-uncal``, ``lias-mid-uncal``); ``calibration`` (the static
experiment's folder as seen from a dynamic one); ``lever_arms`` = auto | readme |
estimate; ``min_improvement`` (relative reduction of the residual scale on the moving runs needed to
adopt an estimate; 0.10); ``name_prefix``; ``static_every`` (read every N-th line of the
static files: quicker calibration, e.g. in tests); ``selfloc_known_anchors`` (the anchors whose
positions self-localization may use on the calibrated fast and mid runs, the others are
estimated, issue 6; default ``["a0", "a2", "a4"]``; ``[]`` leaves ``selfloc`` out).
"""

from __future__ import annotations

import functools
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from uwbloc.core import rigid_body as rb
from uwbloc.core.estimators.params import DEFAULT_ALGORITHMS
from uwbloc.errors import UwblocError
from uwbloc.importers import Importer
from uwbloc.importers._common import TomlDoc, finish, ref
from uwbloc.io import atomic
from uwbloc.io.formats.lias import DEFAULT_ANCHORS, DEFAULT_TAGS, LiasMatrix, read_mocap

RUNS = ("fast", "mid")
# self-localization on the calibrated runs (issue 6, docs/selfloc.md "LIAS planar"): 3 anchors
# given, the other 5 estimated with the ranges. max_nfev bounds the solver's work: on LIAS the
# joint solve reaches the same anchors (to 0.1 mm) within 100 evaluations (fast ~210, mid ~320
# to its ftol), and the initialisation's subset starts are capped by it too (default 200).
SELFLOC_KNOWN_ANCHORS = ("a0", "a2", "a4")
SELFLOC_OPTIONS = {"robust": "huber", "max_points": 3000, "max_nfev": 100}


# ------------------------------------------------------------------ README tables
def _md_tables(text: str) -> list[tuple[str, list[list[str]]]]:
    """Markdown tables with the nearest preceding heading: [(heading, rows)]."""
    out: list[tuple[str, list[list[str]]]] = []
    heading = ""
    cur: list[list[str]] | None = None
    for ln in text.splitlines():
        s = ln.strip()
        if s.startswith("#"):
            heading = s.lstrip("#").strip()
        if s.startswith("|"):
            cells = [c.strip() for c in s.strip("|").split("|")]
            if all(re.fullmatch(r":?-+:?", c) for c in cells if c):
                continue
            if cur is None:
                cur = []
                out.append((heading, cur))
            cur.append(cells)
        else:
            cur = None
    return out


def _num(s: str) -> float | None:
    try:
        return float(s)
    except ValueError:
        return None


def _section(text: str, title: str) -> str:
    """The part of a README from the heading containing ``title`` to the next heading of
    the same level."""
    lines = text.splitlines()
    for i, ln in enumerate(lines):
        if ln.startswith("#") and title in ln:
            level = len(ln) - len(ln.lstrip("#"))
            j = i + 1
            while j < len(lines) and not (lines[j].startswith("#") and len(lines[j]) - len(lines[j].lstrip("#")) <= level):
                j += 1
            return "\n".join(lines[i:j])
    raise UwblocError(f"README: no section {title!r}")


def _coords(tables, heading_word: str, prefix: str) -> dict[int, tuple[float, float, float]]:
    for h, rows in tables:
        if heading_word.lower() in h.lower():
            out = {}
            for r in rows:
                m = re.fullmatch(rf"{prefix}\s*(\d+)", r[0])
                if m and len(r) >= 4 and all(_num(x) is not None for x in r[1:4]):
                    out[int(m.group(1))] = tuple(float(x) for x in r[1:4])
            if out:
                return out
    raise UwblocError(f"README: no table of {prefix} coordinates under a heading with {heading_word!r}")


@functools.lru_cache(maxsize=4)
def geometry(src: Path) -> dict[str, Any]:
    """Anchors, lever arms (Dynamic/README.md) and the 8.14 static poses at heading ~0
    (Static/README.md), parsed from the dataset's own tables."""
    src = Path(src)
    dyn = _md_tables((src / "Dynamic" / "README.md").read_text(encoding="utf-8"))
    anchors = _coords(dyn, "anchors", "Anchor")
    levers = _coords(dyn, "tags", "Tag")
    st_text = _section((src / "Static" / "README.md").read_text(encoding="utf-8"), "2022/8/14")
    st = _md_tables(st_text)
    st_anchors = _coords(st, "anchors", "Anchor")
    st_levers = _coords(st, "tags", "Tag")
    poses: dict[int, tuple[float, float, float]] = {}
    for h, rows in st:
        if "poses" not in h.lower():
            continue
        current = None
        for r in rows:
            m = re.fullmatch(r"Pose\s*(\d+)", r[0])
            if m:
                current = int(m.group(1))
            vals = [_num(x) for x in r[1:4]]
            if current is not None and current not in poses and all(v is not None for v in vals):
                yaw_deg, x, y = vals
                poses[current] = (x, y, math.radians(yaw_deg))  # first row of a pose = heading ~0 deg
    if sorted(anchors) != list(range(8)) or sorted(levers) != [0, 1, 2] or len(poses) < 5:
        raise UwblocError(f"{src}: README tables incomplete (anchors {sorted(anchors)}, tags {sorted(levers)}, "
                          f"poses {sorted(poses)})")
    return {"anchors": np.array([anchors[i] for i in range(8)]), "levers": np.array([levers[j] for j in range(3)]),
            "static_anchors": np.array([st_anchors[i] for i in range(8)]),
            "static_levers": np.array([st_levers[j] for j in range(3)]), "poses": poses}


def static_files(src: Path) -> dict[int, Path]:
    out = {}
    for p in sorted((Path(src) / "Static" / "8.14").glob("UWB_static_exp_8_14_pos*_deg_0.csv")):
        m = re.search(r"pos(\d+)_deg_0", p.name)
        if m:
            out[int(m.group(1))] = p
    return out


def dynamic_files(src: Path, run: str) -> tuple[Path, Path]:
    d = Path(src) / "Dynamic"
    return d / f"UWB_dynamic_exp_{run}.csv", d / f"motion_capture_dynamic_exp_{run}.csv"


# ------------------------------------------------------------------ analysis
@functools.lru_cache(maxsize=4)
def lever_arm_analysis(src: Path) -> dict[str, Any]:
    """Establish the orientation convention and the lever arms from the data.

    1. For each dynamic run and each reading of the quaternion columns, the bias-free
       residual spread of all 24 links (median |r - median_link(r)|) at the best clock
       offset; the convention with the smallest spread wins.
    2. With that convention, per-tag planar lever arm + per-(session, link) bias by robust
       least squares over the static poses and both dynamic runs.
    Returns plain numbers (JSON-able) plus the fits.
    """
    src = Path(src)
    g = geometry(src)
    A, L = g["anchors"], g["levers"]
    height = []
    conv: dict[str, dict[str, dict[str, float]]] = {}
    data: list[rb.Poses] = []
    offsets = {}
    for run in RUNS:
        uf, mf = dynamic_files(src, run)
        m = LiasMatrix(uf)
        conv[run] = {}
        raw_tr = read_mocap(mf, "xyzw")  # raw components, to re-read them each way
        comps = raw_tr.quat  # xyzw literal == file order, normalised
        height.append(float(np.median(raw_tr.pos[:, 2])))
        for c in rb.CONVENTIONS:
            q = rb.quat_from_components(comps, c)
            best = (0.0, math.inf)
            for off in np.arange(-0.6, 0.6001, 0.04):
                tt = m.t[::8] + off
                k = (tt > raw_tr.t[0]) & (tt < raw_tr.t[-1])
                qi = rb.slerp_quats(raw_tr.t, q, tt[k])
                pos = np.stack([np.interp(tt[k], raw_tr.t, raw_tr.pos[:, i]) for i in range(3)], 1)
                res = np.full((k.sum(), 8, 3), np.nan)
                for j in range(3):
                    tp = rb.tag_positions(pos, qi, L[j])
                    res[:, :, j] = m.ranges[::8][k][:, :, j] - np.linalg.norm(tp[:, None] - A[None], axis=2)
                s = rb.residual_spread(res)
                if s < best[1]:
                    best = (float(off), s)
            conv[run][c] = {"offset_s": round(best[0], 3), "spread_m": round(best[1], 4)}
        chosen = min(conv[run], key=lambda c: conv[run][c]["spread_m"])
        conv[run]["chosen"] = chosen  # type: ignore[assignment]
        tr = read_mocap(mf, "flipped-yaw")
        yaw = np.unwrap(rb.yaw_from_quat(tr.quat))
        off, _ = rb.estimate_time_offset(m.t, m.ranges, tr.t, tr.pos, yaw, A, L, span_s=0.6, step_s=0.01)
        offsets[run] = off
        tt = m.t + off
        k = (tt > tr.t[0]) & (tt < tr.t[-1])
        pos = np.stack([np.interp(tt[k], tr.t, tr.pos[:, i]) for i in range(3)], 1)
        data.append(rb.Poses(pos, np.interp(tt[k], tr.t, yaw), m.ranges[k], group="dynamic"))
    trolley_z = _trolley_z(src)
    for i, f in static_files(src).items():
        m = LiasMatrix(f)
        x, y, yaw = g["poses"][i]
        rr = m.ranges[:: max(1, m.line.size // 300)]  # a static pose: a few hundred samples suffice
        n = rr.shape[0]
        data.append(rb.Poses(np.tile([x, y, trolley_z], (n, 1)), np.full(n, yaw), rr, group="static"))
    fits = rb.fit_lever_arms(data, A, L, max_rows=1500, score_groups=("dynamic",))
    return {"conventions": conv, "offsets_s": offsets, "trolley_z_m": trolley_z, "fits": fits,
            "runs_z_m": dict(zip(RUNS, height))}


def analysis_json(src: Path) -> dict[str, Any]:
    """The analysis as plain JSON (written beside experiment.toml as import-analysis.json)."""
    a = lever_arm_analysis(src)
    return {"orientation": a["conventions"], "clock_offset_s": {k: round(v, 3) for k, v in a["offsets_s"].items()},
            "trolley_z_m": round(a["trolley_z_m"], 4),
            "lever_arms": [{"tag": DEFAULT_TAGS[f.tag], "readme": [round(v, 4) for v in f.given],
                            "estimate": [round(v, 4) for v in f.estimate], "shift_m": round(f.shift_m, 4),
                            "residual_readme_m": round(f.spread_given, 4), "residual_estimate_m": round(f.spread_estimate, 4),
                            "improvement": round(f.improvement, 4), "ranges": f.n} for f in a["fits"]]}


def _write_analysis(out: Path, src: Path, mode: str) -> None:
    if mode == "readme":
        return
    out.mkdir(parents=True, exist_ok=True)
    atomic.write_text(out / "import-analysis.json", json.dumps(analysis_json(src), indent=2, sort_keys=True) + "\n")


def chosen_levers(src: Path, mode: str, min_improvement: float) -> tuple[np.ndarray, list[str]]:
    g = geometry(src)
    L = g["levers"].copy()
    notes = []
    if mode == "readme":
        return L, ["lever arms as listed in Dynamic/README.md (lever_arms = \"readme\")"]
    a = lever_arm_analysis(src)
    for f in a["fits"]:
        adopt = mode == "estimate" or f.improvement >= min_improvement
        est = np.round(f.estimate, 4)
        notes.append(f"tag {DEFAULT_TAGS[f.tag]}: README {[round(float(v), 4) for v in f.given]}, "
                     f"estimate {[float(v) for v in est]} "
                     f"(shift {f.shift_m * 100:.1f} cm; residual scale {f.spread_given:.4f} -> {f.spread_estimate:.4f} m, "
                     f"{f.improvement * 100:.1f} % smaller): {'estimate used' if adopt else 'README kept'}")
        if adopt:
            L[f.tag] = est
    return L, notes


# ------------------------------------------------------------------ writers
def _anchors(doc: TomlDoc, A: np.ndarray) -> None:
    for i, (x, y, z) in enumerate(A):
        doc.array_item("anchors", {"id": DEFAULT_ANCHORS[i], "x": float(x), "y": float(y), "z": float(z)})


def _tags(doc: TomlDoc, L: np.ndarray, height: float) -> None:
    for j, lv in enumerate(L):
        doc.array_item("tags", {"id": DEFAULT_TAGS[j], "lever_arm": [float(v) for v in lv],
                                "height": round(height + float(lv[2]), 4)})


def write_static(src: Path, out: Path, opts: dict[str, Any]) -> Path:
    g = geometry(src)
    L, notes = chosen_levers(src, opts.get("lever_arms", "auto"), float(opts.get("min_improvement", 0.10)))
    z = _trolley_z(src)
    doc = TomlDoc("Imported by `uwbloc import lias` from the LIAS-CUHKSZ planar dataset (Static/8.14).\n"
                  "Raw files are referenced in place. Poses: Static/README.md (heading ~0 deg rows);\n"
                  f"body height z = {z:.4f} m: median motion-capture height of the trolley in the dynamic runs.\n"
                  + "\n".join(notes))
    doc.table("experiment", {"name": f"{opts.get('name_prefix', '')}lias-static", "kind": "calibration", "dimension": 3,
                             "description": "LIAS planar, 5 static poses (2022-08-14), 8 anchors x 3 tags"})
    _anchors(doc, g["static_anchors"])
    _tags(doc, L, z)
    for i, f in static_files(src).items():
        x, y, yaw = g["poses"][i]
        every = int(opts.get("static_every", 1))
        doc.array_item("raw", {"file": ref(f, out), "format": "lias", "every": every if every > 1 else None,
                               "pose": [x, y, round(z, 4), round(yaw, 6)]},
                       comments={"pose": f"Pose {i}: x, y, z (m), yaw (rad)"})
    doc.table("timing", {"slot_s": 0.0}, comments={"slot_s": "one line holds all 24 ranges at one time"})
    doc.table("calibrate", {"pool_tags": False}, comments={"pool_tags": "the three tags' biases differ (docs/datasets.md)"})
    _write_analysis(out, src, opts.get("lever_arms", "auto"))
    return finish(out, doc)


@functools.lru_cache(maxsize=4)
def _trolley_z(src: Path) -> float:
    return float(np.median([np.median(read_mocap(dynamic_files(src, r)[1]).pos[:, 2]) for r in RUNS]))


def selfloc_known_anchors(opts: dict[str, Any]) -> list[str]:
    """The importer option ``selfloc_known_anchors`` checked: [] or >= 3 distinct LIAS anchor ids
    (a list, or a comma-separated string)."""
    v = opts.get("selfloc_known_anchors", list(SELFLOC_KNOWN_ANCHORS))
    if isinstance(v, str):
        v = [x.strip() for x in v.split(",") if x.strip()]
    if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
        raise UwblocError(f"lias importer: selfloc_known_anchors = {v!r}; expected a list of anchor ids, "
                          f"e.g. [\"a0\", \"a2\", \"a4\"] ([] leaves selfloc out)")
    bad = [x for x in v if x not in DEFAULT_ANCHORS]
    if bad:
        raise UwblocError(f"lias importer: selfloc_known_anchors names {bad[0]!r}, not a LIAS anchor "
                          f"({', '.join(DEFAULT_ANCHORS)})")
    if len(set(v)) != len(v) or (v and len(v) < 3):
        raise UwblocError(f"lias importer: selfloc_known_anchors = {v!r}; expected >= 3 distinct anchors "
                          "(the 2D frame needs 3) or [] to leave selfloc out")
    return list(v)


def write_dynamic(src: Path, out: Path, run: str, opts: dict[str, Any]) -> Path:
    g = geometry(src)
    mode = opts.get("lever_arms", "auto")
    L, notes = chosen_levers(src, mode, float(opts.get("min_improvement", 0.10)))
    z = _trolley_z(src)
    uf, mf = dynamic_files(src, run)
    cal = opts.get("calibration", f"../{opts.get('name_prefix', '')}lias-static")
    doc = TomlDoc(f"Imported by `uwbloc import lias` from the LIAS-CUHKSZ planar dataset (Dynamic, {run}).\n"
                  "Raw files are referenced in place; calibration from the static poses only.\n"
                  f"Tag heights: trolley height {z:.4f} m (median motion-capture z) + lever arm z.\n"
                  "Motion capture orientation: 'flipped-yaw' (established from the data, docs/datasets.md).\n"
                  + "\n".join(notes))
    doc.table("experiment", {"name": f"{opts.get('name_prefix', '')}lias-{run}{opts.get('suffix', '')}",
                             "kind": "localization", "dimension": 2,
                             "description": f"LIAS planar trolley, dynamic run '{run}', 8 anchors x 3 tags, motion capture"})
    _anchors(doc, g["anchors"])
    _tags(doc, L, z)
    doc.array_item("raw", {"file": ref(uf, out), "format": "lias"})
    doc.table("timing", {"slot_s": 0.0}, comments={"slot_s": "one line holds all 24 ranges at one time"})
    doc.table("ground_truth", {"file": ref(mf, out), "format": "lias-mocap", "clock_offset_s": "estimate",
                               "orientation": "flipped-yaw"})
    if cal:
        doc.table("apply", {"calibration": cal, "min_valid_m": 0.0},
                  comments={"min_valid_m": "the room is 7 x 6 m: ranges from ~1 m are in use"})
    else:
        doc.comment("\nUncalibrated pass-through (the reference figure for what calibration buys).")
        doc.table("apply", {"min_valid_m": 0.0})
    doc.comment("\nEstimators: the range sigma and the process noise are identified from this run by the\n"
                "localize stage (no factor chosen on a recording: the static poses' sigma, ~0.01-0.03 m,\n"
                "keeps its shape and the run fixes its level). rigid-ekf / rigid-rts track the body\n"
                "(x, y, yaw) from all 24 ranges; the per-tag filters are reported beside them, and the batch\n"
                "smoothers per tag (batch-selfcal also fits a range offset and scale per anchor and tag:\n"
                "docs/batch.md).")
    algorithms = [*DEFAULT_ALGORITHMS, "rigid-ekf", "rigid-rts"]
    known = selfloc_known_anchors(opts) if cal else []
    if known:
        algorithms.append("selfloc")
    doc.table("localize", {"algorithms": algorithms})
    if known:
        doc.comment("\nSelf-localization (issue 6, docs/selfloc.md): only these anchors' positions are used; the\n"
                    "others are estimated from the ranges (their configured positions only score them:\n"
                    "anchor_err_<id>_m in artifacts/localize/summary.json). Importer option selfloc_known_anchors.")
        doc.table("localize.selfloc", {"known_anchors": known, **SELFLOC_OPTIONS},
                  comments={"max_points": "per tag, evenly spaced sets (3 tags solved jointly)",
                            "max_nfev": "bounds the solver's work (the anchors settle to 0.1 mm within it)"})
    doc.table("score", {"offset_from": ["rigid-rts"]},
              comments={"offset_from": "clock offset fitted on the body track (all 24 ranges)"})
    _write_analysis(out, src, mode)
    return finish(out, doc)


def run(src: Path, out: Path, opts: dict[str, Any]) -> list[Path]:
    src = Path(src)
    if (src / "lias-planar").is_dir():
        src = src / "lias-planar"
    if not (src / "Dynamic" / "README.md").exists() or not (src / "Static" / "README.md").exists():
        raise UwblocError(f"{src}: not the LIAS planar dataset (expected Dynamic/README.md and Static/README.md)")
    mode = opts.get("lever_arms", "auto")
    if mode not in ("auto", "readme", "estimate"):
        raise UwblocError(f"lias importer: lever_arms = {mode!r}; expected auto, readme or estimate")
    selfloc_known_anchors(opts)   # a bad option fails before anything is written
    part = opts.get("part", "all")
    if part == "static":
        return [write_static(src, out, opts)]
    if part in RUNS:
        return [write_dynamic(src, out, part, opts)]
    if part in tuple(f"{r}-uncal" for r in RUNS):
        return [write_dynamic(src, out, part.split("-")[0], dict(opts, calibration="", suffix="-uncal"))]
    if part != "all":
        raise UwblocError(f"lias importer: part = {part!r}; expected all, static, fast or mid")
    pre = opts.get("name_prefix", "")
    res = [write_static(src, out / f"{pre}lias-static", opts)]
    for r in RUNS:
        res.append(write_dynamic(src, out / f"{pre}lias-{r}", r, dict(opts, calibration=f"../{pre}lias-static")))
    for r in RUNS:
        res.append(write_dynamic(src, out / f"{pre}lias-{r}-uncal", r, dict(opts, calibration="", suffix="-uncal")))
    return res


def shared(datasets: Path) -> list[tuple[Path, str, dict[str, Any]]]:
    src = Path(datasets) / "lias-planar"
    return [(src, "real-lias-static", {"part": "static", "name_prefix": "real-"}),
            (src, "real-lias-fast", {"part": "fast", "name_prefix": "real-", "calibration": "../real-lias-static"}),
            (src, "real-lias-mid", {"part": "mid", "name_prefix": "real-", "calibration": "../real-lias-static"}),
            (src, "real-lias-fast-uncal", {"part": "fast-uncal", "name_prefix": "real-"}),
            (src, "real-lias-mid-uncal", {"part": "mid-uncal", "name_prefix": "real-"})]


IMPORTER = Importer(kind="lias", help="LIAS-CUHKSZ planar dataset: static calibration poses + fast/mid runs",
                    run=run, shared=shared)
