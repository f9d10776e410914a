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
    calibration_ref: Annotated[Optional[str], typer.Option("--calibration-ref", help="written as [apply] calibration = PATH (relative to OUT_DIR)")] = None,
    accel_sigma: Annotated[Optional[float], typer.Option("--accel-sigma", min=0.0, help="white-noise acceleration per axis: sqrt of the PSD for cwna ((m/s^2)/sqrt(Hz), default 0.07), the std for dwna (m/s^2, default 0.1)")] = None,
    motion_model: Annotated[str, typer.Option("--motion-model", help="cwna (continuous white-noise acceleration, default) or dwna (the thesis' piecewise-constant random walk)")] = "cwna",
):
    """Write a complete simulated experiment: experiment.toml, raw/*.log, truth.csv."""
    from uwbloc.io.sim_experiment import SimOptions, write_experiment

    if motion_model not in ("cwna", "dwna"):
        raise UwblocError(f"simulate: --motion-model {motion_model!r}: expected cwna or dwna")
    if calibration and calibration_ref is not None:
        raise UwblocError("--calibration-ref applies to localization experiments, not with --calibration")
    opts = SimOptions(seed=seed, calibration=calibration, points=points, missing_rate=missing_rate, bias=bias,
                      nlos_rate=nlos_rate, nlos_scale_m=nlos_scale, calibration_ref=calibration_ref,
                      accel_sigma_mps2=accel_sigma, motion_model=motion_model)
    try:
        written = write_experiment(out_dir, opts)
    except ValueError as e:
        raise UwblocError(f"simulate: {e}") from None
    for p in written:
        out.print(f"wrote {p}")
