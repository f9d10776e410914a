"""``uwbloc simulate-building OUT_DIR --seed S``: a simulated building-day (many tags, hours)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from uwbloc.cli.app import app, out
from uwbloc.errors import UwblocError


@app.command("simulate-building")
def simulate_building(
    out_dir: Annotated[Path, typer.Argument(metavar="OUT_DIR", help="experiment folder to write (its name is the experiment's name)")],
    seed: Annotated[int, typer.Option("--seed", help="random seed (same arguments + seed = same bytes)")],
    tags: Annotated[int, typer.Option("--tags", min=1, max=9999, help="number of tags")] = 100,
    rate: Annotated[float, typer.Option("--rate", help="sets per second per tag (1000/rate whole ms)")] = 10.0,
    hours: Annotated[float, typer.Option("--hours", min=0.0, help="duration (h)")] = 24.0,
    anchors: Annotated[int, typer.Option("--anchors", min=3, help="anchors on a grid over the floor")] = 12,
    poll: Annotated[int, typer.Option("--poll", min=3, help="nearest anchors polled per set")] = 8,
    width: Annotated[float, typer.Option("--width", help="floor width (m)")] = 60.0,
    depth: Annotated[float, typer.Option("--depth", help="floor depth (m)")] = 30.0,
    rotate_minutes: Annotated[int, typer.Option("--rotate-minutes", min=1, help="a new raw file every this many minutes")] = 60,
    bias: Annotated[bool, typer.Option("--bias/--no-bias", help="per-anchor bias cycling through Table 5.3")] = False,
    missing_rate: Annotated[Optional[float], typer.Option("--missing-rate", min=0.0, max=1.0, help="each range missing with this probability (default: Table 4.4 'after')")] = None,
    start: Annotated[str, typer.Option("--start", help="UTC start of the day (host clock)")] = "2026-01-05T00:00:00Z",
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="print nothing on success")] = False,
):
    """Write a simulated building-day: rotated raw/*.log, truth/<tag>.csv, experiment.toml (docs/scale.md)."""
    from uwbloc.io.building_experiment import BuildingOptions, write_building  # lazy: numpy and pyarrow, not for --help

    opts = BuildingOptions(seed=seed, tags=tags, rate_hz=rate, hours=hours, anchors=anchors, poll=poll,
                           width_m=width, depth_m=depth, rotate_minutes=rotate_minutes, bias=bias,
                           missing_rate=missing_rate, start=start)
    show = not quiet and sys.stderr.isatty()
    try:
        if show:
            from rich.progress import Progress  # lazy: rich.progress, only for a bar on a terminal

            with Progress(transient=True) as prog:
                task = prog.add_task("simulate-building", total=None)
                counts = write_building(out_dir, opts, lambda i, n: prog.update(task, completed=i, total=n))
        else:
            counts = write_building(out_dir, opts)
    except ValueError as e:
        raise UwblocError(f"simulate-building: {e}") from None
    if not quiet:
        out.print(f"wrote {out_dir}: {len(counts['files'])} raw files, {counts['sets']} sets "
                  f"({counts['ranges_obtained']} of {counts['ranges']} ranges obtained), {tags} truth files")
