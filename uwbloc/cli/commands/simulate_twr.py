"""``uwbloc simulate-twr OUT_DIR``: an experiment whose log carries raw TWR timestamps."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from uwbloc.cli.app import app, out
from uwbloc.errors import UwblocError


@app.command(name="simulate-twr")
def simulate_twr(
    out_dir: Annotated[Path, typer.Argument(metavar="OUT_DIR", help="experiment folder to write")],
    seed: Annotated[int, typer.Option("--seed", help="random seed (same seed, same bytes)")] = 0,
    method: Annotated[str, typer.Option("--method", help="ss | ds | sds (written into every T record)")] = "ds",
    kind: Annotated[str, typer.Option("--kind", help="localization (moving tag + truth) or calibration (static poses)")] = "localization",
    ppm_tag: Annotated[float, typer.Option("--ppm-tag", help="tag clock rate error (ppm)")] = 10.0,
    ppm_anchor: Annotated[float, typer.Option("--ppm-anchor", help="anchors' clock rate error (ppm)")] = -10.0,
    reply1_us: Annotated[float, typer.Option("--reply1-us", help="tag's reply delay, poll rx -> response tx (us, tag clock)")] = 300.0,
    reply2_us: Annotated[float, typer.Option("--reply2-us", help="anchor's reply delay, response rx -> final tx (us, anchor clock)")] = 300.0,
    sets: Annotated[int, typer.Option("--sets", help="measurement sets (per pose for --kind calibration)")] = 400,
    noise_ticks: Annotated[float, typer.Option("--noise-ticks", help="timestamp noise std (device ticks; 6.4 ~ 0.1 ns)")] = 6.4,
    antenna_delay: Annotated[float, typer.Option("--antenna-delay-ticks", help="nominal antenna delay per anchor (ticks; each anchor +-2 %)")] = 0.0,
    p_missing: Annotated[float, typer.Option("--p-missing", help="probability that an exchange fails (all '-')")] = 0.0,
    p_zero: Annotated[float, typer.Option("--p-zero", help="probability of a zero timestamp in an exchange")] = 0.0,
    speed: Annotated[float, typer.Option("--speed", help="tag speed on its circle (m/s)")] = 0.5,
    name: Annotated[str, typer.Option("--name", help="experiment name (default sim-twr-<method>)")] = "",
    delays_in_config: Annotated[bool, typer.Option("--delays-in-config/--no-delays-in-config",
                                                   help="write the true antenna delays into [twr] (localization)")] = True,
):
    """Write a simulated experiment (config, raw log of T records, truth) from drifting clocks."""
    from uwbloc.io.twr_experiment import write_twr_experiment  # lazy: numpy, not for --help

    if sets < 1:
        raise UwblocError("--sets: expected an integer >= 1")
    for label, p in (("--p-missing", p_missing), ("--p-zero", p_zero)):
        if not 0.0 <= p <= 1.0:
            raise UwblocError(f"{label}: expected a probability in [0, 1], got {p}")
    if reply1_us <= 0 or reply2_us <= 0:
        raise UwblocError("--reply1-us/--reply2-us: expected positive durations")
    try:
        written = write_twr_experiment(out_dir, seed=seed, method=method, kind=kind, ppm_tag=ppm_tag,
                                       ppm_anchor=ppm_anchor, reply1_us=reply1_us, reply2_us=reply2_us,
                                       n_sets=sets, noise_ticks=noise_ticks, antenna_delay_ticks=antenna_delay,
                                       p_missing=p_missing, p_zero=p_zero, speed_mps=speed, name=name or None,
                                       delays_in_config=delays_in_config)
    except ValueError as e:
        raise UwblocError(str(e)) from None
    for p in written:
        out.print(f"wrote {p}")
