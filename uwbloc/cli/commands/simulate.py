"""``uwbloc simulate OUT_DIR --seed S``: write a simulated experiment folder (thesis 7.1)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from uwbloc.cli.app import app, out
from uwbloc.errors import UwblocError


@app.command()
def simulate(
    out_dir: Annotated[Path, typer.Argument(metavar="OUT_DIR", help="experiment folder to write (its name is the experiment's name)")],
    seed: Annotated[int, typer.Option("--seed", help="random seed (same arguments + seed = same bytes)")],
    calibration: Annotated[bool, typer.Option("--calibration", help="a calibration experiment: static runs at 3, 4, 5, 6, 8 m, 500 samples per node")] = False,
    points: Annotated[int, typer.Option("--points", min=2, help="trajectory points (sets), every 0.5 s")] = 1000,
    missing_rate: Annotated[Optional[float], typer.Option("--missing-rate", min=0.0, max=1.0, help="each range missing independently with this probability (default: Table 4.4 'after' for localization, none for calibration)")] = None,
    bias: Annotated[bool, typer.Option("--bias/--no-bias", help="per-node calibration bias of Table 5.3")] = True,
    nlos_rate: Annotated[float, typer.Option("--nlos-rate", min=0.0, max=1.0, help="fraction of ranges with a positive heavy-tailed NLOS excess")] = 0.0,
    nlos_scale: Annotated[float, typer.Option("--nlos-scale", min=0.0, help="NLOS excess scale (m): Lomax(2) * scale, mean = scale")] = 1.0,
    nlos_shape: Annotated[float, typer.Option("--nlos-shape", min=0.05, help="NLOS tail index of the Lomax excess (2: infinite variance; lower = heavier tail; the mean scale/(shape-1) is infinite for shape <= 1)")] = 2.0,
    calibration_ref: Annotated[Optional[str], typer.Option("--calibration-ref", help="written as [apply] calibration = PATH (relative to OUT_DIR)")] = None,
    accel_sigma: Annotated[Optional[float], typer.Option("--accel-sigma", min=0.0, help="white-noise acceleration per axis: sqrt of the PSD for cwna ((m/s^2)/sqrt(Hz), default 0.07), the std for dwna (m/s^2, default 0.1)")] = None,
    motion_model: Annotated[str, typer.Option("--motion-model", help="cwna (continuous white-noise acceleration, default) or dwna (the thesis' piecewise-constant random walk)")] = "cwna",
    timing: Annotated[str, typer.Option("--timing", help="sets (one D record per measurement set, thesis 6.2), per-range (no sets: one range per record, round-robin, each stamped with its own measurement time) or rounds (the same polling grouped as one set per round, slot = the range interval)")] = "sets",
    range_interval: Annotated[float, typer.Option("--range-interval", min=0.001, help="per-range, rounds: seconds between consecutive ranges (whole ms)")] = 0.05,
    anchors: Annotated[int, typer.Option("--anchors", min=3, max=64, help="anchors evenly spaced around the walls (4 = the corners, 8 = corners and wall midpoints)")] = 4,
    dimension: Annotated[int, typer.Option("--dimension", min=2, max=3, help="2, or 3: the tag also walks in z (reflected into 0.8-1.8 m) and the anchors are at heights 0.5-3 m")] = 2,
    z_accel_sigma: Annotated[Optional[float], typer.Option("--z-accel-sigma", min=0.0, help="3D: the z walk's white-noise acceleration (sqrt of the PSD, default 0.02)")] = None,
    tag_height: Annotated[Optional[float], typer.Option("--tag-height", help="2D with heights: the tag's known constant height (m); the anchors are then at heights 0.5-3 m")] = None,
    area: Annotated[float, typer.Option("--area", min=1.0, help="side of the square area / room (m)")] = 150.0,
    boundary: Annotated[str, typer.Option("--boundary", help="condition (walks drawn until one fits the square; thesis-sized areas), soft (a spring in a 3 m band along the walls turns the walk smoothly; small rooms, fast motion) or reflect (the walk reflected at the walls)")] = "condition",
    max_speed: Annotated[Optional[float], typer.Option("--max-speed", min=0.0, help="condition the walk on its top speed (m/s)")] = None,
):
    """Write a complete simulated experiment: experiment.toml, raw/*.log, truth.csv."""
    from uwbloc.io.sim_experiment import SimOptions, write_experiment  # lazy: numpy, not for --help

    if motion_model not in ("cwna", "dwna"):
        raise UwblocError(f"simulate: --motion-model {motion_model!r}: expected cwna or dwna")
    if timing not in ("sets", "per-range", "rounds"):
        raise UwblocError(f"simulate: --timing {timing!r}: expected sets, per-range or rounds")
    if boundary not in ("condition", "reflect", "soft"):
        raise UwblocError(f"simulate: --boundary {boundary!r}: expected condition, soft or reflect")
    if calibration and calibration_ref is not None:
        raise UwblocError("--calibration-ref applies to localization experiments, not with --calibration")
    opts = SimOptions(seed=seed, calibration=calibration, points=points, missing_rate=missing_rate, bias=bias,
                      nlos_rate=nlos_rate, nlos_scale_m=nlos_scale, nlos_shape=nlos_shape, calibration_ref=calibration_ref,
                      accel_sigma_mps2=accel_sigma, motion_model=motion_model, timing=timing,
                      range_interval_s=range_interval, anchors=anchors, dimension=dimension,
                      accel_sigma_z_mps2=z_accel_sigma, tag_height_m=tag_height, area_m=area, boundary=boundary,
                      max_speed_mps=max_speed)
    try:
        written = write_experiment(out_dir, opts)
    except ValueError as e:
        raise UwblocError(f"simulate: {e}") from None
    for p in written:
        out.print(f"wrote {p}")
