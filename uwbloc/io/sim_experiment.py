"""Simulated experiment folders: the bytes of every file ``uwbloc simulate`` writes.

:func:`experiment_files` is the pure API (options in, ``{relative path: bytes}`` out, no
file I/O), so tests can simulate without touching the disk; :func:`write_experiment`
writes the files atomically. The same options give the same bytes: formatting is fixed,
nothing depends on the clock, the machine or the uwbloc version. The folder's name is the
experiment's name.

Files: ``experiment.toml`` (with a ``[simulation]`` table holding every model parameter and
the arguments that reproduce the folder), ``raw/<tag>.log`` (localization) or
``raw/cal-<d>m.log`` (calibration, one per true distance) in the uwbloc-serial format, and
``truth.csv`` (uwbloc-truth: t, x, y, z, vx, vy, vz at every package time; localization only).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uwbloc.core import simulate as sim
from uwbloc.core.estimators.params import DEFAULT_ALGORITHMS
from uwbloc.io import toml_writer
from uwbloc.io.atomic import write_bytes
from uwbloc.io.formats import Truth
from uwbloc.io.formats.uwbloc_truth import format_truth_csv
from uwbloc.io.serial_writer import format_d_record, header


@dataclass(frozen=True)
class SimOptions:
    """What the ``uwbloc simulate`` command line sets (defaults = thesis 7.1)."""

    seed: int
    calibration: bool = False
    points: int = 1000
    missing_rate: float | None = None      # None = Table 4.4 'after' (localization), none (calibration)
    bias: bool = True
    nlos_rate: float = 0.0
    nlos_scale_m: float = 1.0
    nlos_shape: float = 2.0                # Lomax tail index (2: infinite variance; lower = heavier)
    calibration_ref: str | None = None
    accel_sigma_mps2: float | None = None   # None = the motion model's default (simulate.DEFAULT_ACCEL)
    motion_model: str = "cwna"
    timing: str = "sets"                   # "sets", "per-range" (one range per record, no sets) or "rounds"
    range_interval_s: float = 0.05         # per-range: one range every this many seconds, round-robin
    anchors: int = 4
    dimension: int = 2
    tag_height_m: float | None = None      # 2D with heights
    area_m: float = 150.0
    boundary: str = "condition"            # "condition", "reflect" or "soft"
    max_speed_mps: float | None = None
    accel_sigma_z_mps2: float | None = None  # 3D: None = simulate.SimParams default

    def params(self) -> sim.SimParams:
        missing: str | float = "table4.4" if self.missing_rate is None else float(self.missing_rate)
        acc = sim.DEFAULT_ACCEL.get(self.motion_model, 0.1) if self.accel_sigma_mps2 is None else self.accel_sigma_mps2
        nodes = sim.node_ids(int(self.anchors))
        extra = {} if self.accel_sigma_z_mps2 is None else {"accel_sigma_z_mps2": float(self.accel_sigma_z_mps2)}
        return sim.SimParams(seed=int(self.seed), n_points=int(self.points), missing=missing, bias=bool(self.bias),
                             nlos_rate=float(self.nlos_rate), nlos_scale_m=float(self.nlos_scale_m),
                             nlos_shape=float(self.nlos_shape),
                             accel_sigma_mps2=float(acc), motion_model=self.motion_model,
                             nodes=nodes, sigma_m={**sim.TABLE_5_4_SIGMA_M, **sim.default_sigmas(nodes)},
                             calib={**sim.TABLE_5_3, **sim.default_calib(nodes)},
                             timing=self.timing, range_interval_s=float(self.range_interval_s),
                             dimension=int(self.dimension), tag_height_m=self.tag_height_m,
                             area_m=float(self.area_m), boundary=self.boundary, max_speed_mps=self.max_speed_mps,
                             **extra)

    def args(self) -> list[str]:
        """The command-line arguments (after OUT_DIR) that reproduce these options."""
        a = ["--seed", str(int(self.seed))]
        if self.calibration:
            a.append("--calibration")
        if self.points != 1000 and not self.calibration:
            a += ["--points", str(int(self.points))]
        if self.missing_rate is not None:
            a += ["--missing-rate", _num(self.missing_rate)]
        if not self.bias:
            a.append("--no-bias")
        if self.nlos_rate:
            a += ["--nlos-rate", _num(self.nlos_rate), "--nlos-scale", _num(self.nlos_scale_m)]
            if self.nlos_shape != 2.0:
                a += ["--nlos-shape", _num(self.nlos_shape)]
        if self.motion_model != "cwna":
            a += ["--motion-model", self.motion_model]
        if self.accel_sigma_mps2 is not None:
            a += ["--accel-sigma", _num(self.accel_sigma_mps2)]
        if self.timing != "sets":
            a += ["--timing", self.timing]
            if self.range_interval_s != 0.05:
                a += ["--range-interval", _num(self.range_interval_s)]
        if self.anchors != 4:
            a += ["--anchors", str(int(self.anchors))]
        if self.dimension != 2:
            a += ["--dimension", str(int(self.dimension))]
        if self.accel_sigma_z_mps2 is not None:
            a += ["--z-accel-sigma", _num(self.accel_sigma_z_mps2)]
        if self.tag_height_m is not None:
            a += ["--tag-height", _num(self.tag_height_m)]
        if self.area_m != 150.0:
            a += ["--area", _num(self.area_m)]
        if self.boundary != "condition":
            a += ["--boundary", self.boundary]
        if self.max_speed_mps is not None:
            a += ["--max-speed", _num(self.max_speed_mps)]
        if self.calibration_ref is not None:
            a += ["--calibration-ref", self.calibration_ref]
        return a


def _num(v: float) -> str:
    return repr(float(v))


LOCALIZE_ALGORITHMS = [*DEFAULT_ALGORITHMS, "selfloc"]
# estimators that need simultaneous ranges (sets): left out of per-range experiments
SET_ONLY_ALGORITHMS = ("selfloc",)


def _is_thesis_setup(opts: SimOptions) -> bool:
    return (opts.calibration or (opts.anchors == 4 and opts.dimension == 2 and opts.tag_height_m is None
                                 and opts.boundary == "condition" and opts.timing == "sets"))


def _preamble(name: str, opts: SimOptions) -> str:
    cmd = " ".join(["uwbloc simulate", f"<folder>/{name}"] + opts.args())
    what = "thesis 7.1" if _is_thesis_setup(opts) else "scenario"
    return (f"# Simulated experiment ({what}), made by `uwbloc simulate`; see docs/simulation.md.\n"
            f"# Regenerate (byte-identical) with:  {cmd}\n"
            "# Do not edit by hand: the [simulation] table describes how the files were made.\n")


# --- the folders --------------------------------------------------------------------------

def experiment_files(name: str, opts: SimOptions) -> dict[str, bytes]:
    """Every file of a simulated experiment folder named ``name``: {relative path: bytes}."""
    return _calibration_files(name, opts) if opts.calibration else _localization_files(name, opts)


def _localization_files(name: str, opts: SimOptions) -> dict[str, bytes]:
    p = opts.params()
    s = sim.simulate_localization(p)
    nodes = list(p.nodes)
    tag = p.tag
    log = bytearray(header(tag, nodes))
    mm = sim.to_mm(s.d_meas)
    if p.timing == "per-range":
        # no sets: every range is its own D record (one node, n_slots = 1) stamped with its own
        # measurement time (stamp: t_node = t_package for a one-range set), in poll order
        seq = 0
        for r in range(s.t_meas.shape[0]):
            for k, node in enumerate(nodes):
                seq += 1
                log += format_d_record(float(s.t_meas[r, k]), tag, seq, [node], [mm[r][k]])
    else:   # sets; rounds: t_package one interval after the round's last range (slot_s = interval)
        for j, t in enumerate(s.t_package):
            log += format_d_record(float(t), tag, j + 1, nodes, mm[j])
    truth = format_truth_csv(Truth(t=s.truth_t, pos=s.truth_pos, vel=s.truth_vel))

    obtained = float(np.isfinite(s.d_meas).mean())
    n_anchor = len(nodes)
    thesis = _is_thesis_setup(opts)
    geo = ("3D (the tag walks in z, reflected into "
           f"{p.z_band_m[0]:g}-{p.z_band_m[1]:g} m)" if p.dimension == 3
           else f"2D, tag at a known height of {p.tag_height_m:g} m" if p.tag_height_m is not None else "2D")
    where = (f"{n_anchor} corner anchors" if thesis else
             f"{n_anchor} anchors around the walls" + (" at heights 0.5-3 m" if p.has_heights else ""))
    room = (f"a {p.area_m:g} m square" if p.boundary == "condition"
            else f"a {p.area_m:g} m room (reflected at walls {p.min_anchor_distance_m:g} m inside the anchors)"
            if p.boundary == "reflect" else
            f"a {p.area_m:g} m room (turned by soft walls within {p.wall_band_m:g} m of a line "
            f"{p.min_anchor_distance_m:g} m inside the anchors)")
    timing = (f"{p.n_points} sets every {p.dt_s:g} s" if p.timing == "sets" else
              f"one set per polling round of {len(nodes)} ranges {p.range_interval_s:g} s apart (the slot)"
              if p.timing == "rounds" else
              f"one range per record every {p.range_interval_s:g} s (round-robin, no sets)")
    desc = (("simulated random walk (thesis 7.1): " if thesis else "simulated random walk: ")
            + (f"{timing} in {room}" if p.timing == "sets" else f"{p.duration_s():g} s, {timing}, in {room}")
            + f", {where}, {geo}, Table 5.4 noise"
            + (", Table 5.3 bias" if p.bias else "")
            + (f", {p.nlos_rate:.0%} NLOS outliers (scale {p.nlos_scale_m:g} m"
               + (f", Lomax({p.nlos_shape:g}) tail)" if p.nlos_shape != 2.0 else ")") if p.nlos_rate else "")
            + f"; {obtained:.3f} of ranges obtained; seed {p.seed}")
    parts = [_preamble(name, opts),
             toml_writer.table("experiment", {"name": name, "kind": "localization", "description": desc,
                                              "dimension": int(p.dimension)})]
    for aid in nodes:
        x, y, z = s.anchors[aid]
        parts.append(toml_writer.table("anchors", {"id": aid, "x": x, "y": y, "z": z}, array=True))
    tag_tab = {"id": tag}
    if p.tag_height_m is not None:
        tag_tab["height"] = float(p.tag_height_m)
    parts.append(toml_writer.table("tags", tag_tab, array=True))
    parts.append(toml_writer.table("raw", {"file": f"raw/{tag}.log", "format": "uwbloc-serial"}, array=True))
    slot = p.range_interval_s if p.timing == "rounds" else p.slot_s
    parts.append(toml_writer.table("timing", {"slot_s": slot}))
    parts.append(toml_writer.table("ground_truth", {"file": "truth.csv", "format": "uwbloc-truth", "clock_offset_s": 0.0}))
    if opts.calibration_ref is not None:
        parts.append(toml_writer.table("apply", {"calibration": opts.calibration_ref}))
    # the thesis' three estimators (chapter 6) and ours, so Table 7.2 is regenerated whole; with
    # one range per record there are no sets for self-localization (it needs >= 3 ranges at once)
    # ("rounds" keeps the per-range list, so the two renderings of the same data compare like for like)
    algs = [a for a in LOCALIZE_ALGORITHMS if not (p.timing != "sets" and a in SET_ONLY_ALGORITHMS)]
    parts.append(toml_writer.table("localize", {"algorithms": algs}))
    simtab = sim.describe(p)
    simtab.update({"kind": "localization", "walk_tries": int(s.walk.tries),
                   "sets_with_n_valid": [int(v) for v in s.n_valid_hist],
                   "nlos_ranges": int(s.nlos.sum()), "args": opts.args()})
    if p.boundary == "reflect":
        simtab["wall_reflections"] = int(s.walk.reflections)
    elif p.boundary == "soft":
        simtab["wall_turns"] = int(s.walk.reflections)
        simtab["max_wall_accel_mps2"] = round(float(s.walk.max_wall_accel), 6)
    parts.append(toml_writer.table("simulation", simtab))
    toml = "\n".join(parts).encode("ascii")
    return {"experiment.toml": toml, f"raw/{tag}.log": bytes(log), "truth.csv": truth}


def _calibration_files(name: str, opts: SimOptions) -> dict[str, bytes]:
    p = opts.params()
    c = sim.simulate_calibration(p, missing=opts.missing_rate)
    nodes = list(c.nodes)
    tag = p.tag
    files: dict[str, bytes] = {}
    raws = []
    for run in c.runs:
        fname = f"raw/cal-{run.true_distance_m:g}m.log"
        log = bytearray(header(tag, nodes))
        mm = sim.to_mm(run.d_meas)
        for j, t in enumerate(run.t_package):
            log += format_d_record(float(t), tag, j + 1, nodes, mm[j])
        files[fname] = bytes(log)
        raws.append({"file": fname, "format": "uwbloc-serial", "true_distance_m": run.true_distance_m})
    desc = (f"simulated calibration (thesis 5): static runs at "
            + ", ".join(f"{d:g}" for d in p.calibration_distances_m)
            + f" m, {p.samples_per_node} samples per node, nodes {', '.join(nodes)}, Table 5.4 noise"
            + (", Table 5.3 bias" if p.bias else ", no bias")
            + (f", {p.nlos_rate:.0%} NLOS outliers" if p.nlos_rate else "") + f"; seed {p.seed}")
    parts = [_preamble(name, opts),
             toml_writer.table("experiment", {"name": name, "kind": "calibration", "description": desc, "dimension": 2})]
    for aid in nodes:
        parts.append(toml_writer.table("anchors", {"id": aid, "known": False}, array=True))
    parts.append(toml_writer.table("tags", {"id": tag}, array=True))
    for r in raws:
        parts.append(toml_writer.table("raw", r, array=True))
    parts.append(toml_writer.table("timing", {"slot_s": p.slot_s}))
    simtab = sim.describe(c.params)
    for k in ("n_points", "x0", "accel_sigma_mps2", "area_m", "min_anchor_distance_m", "motion_model", "timing",
              "dimension", "boundary"):
        simtab.pop(k, None)
    if opts.missing_rate is None:
        simtab["missing"] = 0.0
        simtab.pop("missing_p_after", None)
    simtab.update({"kind": "calibration", "distances_m": list(p.calibration_distances_m),
                   "samples_per_node": int(p.samples_per_node),
                   "nlos_ranges": int(sum(int(r.nlos.sum()) for r in c.runs)), "args": opts.args()})
    parts.append(toml_writer.table("simulation", simtab))
    files = {"experiment.toml": "\n".join(parts).encode("ascii"), **files}
    return files


def write_experiment(out_dir: str | Path, opts: SimOptions) -> list[Path]:
    """Simulate and write the folder ``out_dir`` (files replaced atomically); return the paths."""
    out = Path(out_dir)
    files = experiment_files(out.resolve().name, opts)
    cfg = out / "experiment.toml"
    if cfg.exists() and "\n[simulation]\n" in cfg.read_text(encoding="utf-8", errors="replace"):
        # re-simulating a simulated folder: remove the files of the previous simulation that this one
        # does not write (e.g. calibration runs after a localization), so the folder is exactly the new one
        old = [out / "truth.csv", *sorted((out / "raw").glob("*.log"))]
        for p in old:
            if p.is_file() and p.relative_to(out).as_posix() not in files:
                p.unlink()
    written = []
    for rel, data in files.items():
        path = out / rel
        write_bytes(path, data)
        written.append(path)
    return written
