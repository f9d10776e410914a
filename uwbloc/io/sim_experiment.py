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
    calibration_ref: str | None = None
    accel_sigma_mps2: float | None = None   # None = the motion model's default (simulate.DEFAULT_ACCEL)
    motion_model: str = "cwna"

    def params(self) -> sim.SimParams:
        missing: str | float = "table4.4" if self.missing_rate is None else float(self.missing_rate)
        acc = sim.DEFAULT_ACCEL.get(self.motion_model, 0.1) if self.accel_sigma_mps2 is None else self.accel_sigma_mps2
        return sim.SimParams(seed=int(self.seed), n_points=int(self.points), missing=missing, bias=bool(self.bias),
                             nlos_rate=float(self.nlos_rate), nlos_scale_m=float(self.nlos_scale_m),
                             accel_sigma_mps2=float(acc), motion_model=self.motion_model)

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
        if self.motion_model != "cwna":
            a += ["--motion-model", self.motion_model]
        if self.accel_sigma_mps2 is not None:
            a += ["--accel-sigma", _num(self.accel_sigma_mps2)]
        if self.calibration_ref is not None:
            a += ["--calibration-ref", self.calibration_ref]
        return a


def _num(v: float) -> str:
    return repr(float(v))


LOCALIZE_ALGORITHMS = ["ekf-normal", "ekf-separated", "ekf-robust", "rts", "batch", "batch-selfcal", "selfloc"]


def _preamble(name: str, opts: SimOptions) -> str:
    cmd = " ".join(["uwbloc simulate", f"<folder>/{name}"] + opts.args())
    return ("# Simulated experiment (thesis 7.1), made by `uwbloc simulate`; see docs/simulation.md.\n"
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
    for j, t in enumerate(s.t_package):
        log += format_d_record(float(t), tag, j + 1, nodes, mm[j])
    n = len(s.t_package)
    pos3 = np.hstack([s.walk.pos, np.zeros((n, 1))])
    vel3 = np.hstack([s.walk.vel, np.zeros((n, 1))])
    truth = format_truth_csv(Truth(t=s.t_package, pos=pos3, vel=vel3))

    obtained = float(np.isfinite(s.d_meas).mean())
    desc = (f"simulated random walk (thesis 7.1): {n} points every {p.dt_s} s in a {p.area_m:g} m square, "
            f"{len(nodes)} corner anchors, Table 5.4 noise"
            + (", Table 5.3 bias" if p.bias else "")
            + (f", {p.nlos_rate:.0%} NLOS outliers (scale {p.nlos_scale_m:g} m)" if p.nlos_rate else "")
            + f"; {obtained:.3f} of ranges obtained; seed {p.seed}")
    parts = [_preamble(name, opts),
             toml_writer.table("experiment", {"name": name, "kind": "localization", "description": desc, "dimension": 2})]
    for aid in nodes:
        x, y = s.anchors[aid]
        parts.append(toml_writer.table("anchors", {"id": aid, "x": x, "y": y, "z": 0.0}, array=True))
    parts.append(toml_writer.table("tags", {"id": tag}, array=True))
    parts.append(toml_writer.table("raw", {"file": f"raw/{tag}.log", "format": "uwbloc-serial"}, array=True))
    parts.append(toml_writer.table("timing", {"slot_s": p.slot_s}))
    parts.append(toml_writer.table("ground_truth", {"file": "truth.csv", "format": "uwbloc-truth", "clock_offset_s": 0.0}))
    if opts.calibration_ref is not None:
        parts.append(toml_writer.table("apply", {"calibration": opts.calibration_ref}))
    # the thesis' three estimators (chapter 6) and ours, so Table 7.2 is regenerated whole
    parts.append(toml_writer.table("localize", {"algorithms": LOCALIZE_ALGORITHMS}))
    simtab = sim.describe(p)
    simtab.update({"kind": "localization", "walk_tries": int(s.walk.tries),
                   "sets_with_n_valid": [int(v) for v in s.n_valid_hist],
                   "nlos_ranges": int(s.nlos.sum()), "args": opts.args()})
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
    for k in ("n_points", "x0", "accel_sigma_mps2", "area_m", "min_anchor_distance_m", "motion_model"):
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
