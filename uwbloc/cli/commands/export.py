"""``uwbloc export ros2|foxglove EXP...``: an experiment's results for other tools (docs/interop.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from uwbloc.cli.app import ExperimentsArg, QuietOpt, app, expand_experiments, out
from uwbloc.errors import UwblocError

export_app = typer.Typer(no_args_is_help=True, help="Write an experiment's results in other tools' formats.")
app.add_typer(export_app, name="export")


@export_app.command(name="ros2")
def ros2(experiments: ExperimentsArg,
         output: Annotated[Optional[Path], typer.Option(
             "--out", help="the .mcap to write (one experiment only; default EXP/artifacts/export/ros2.mcap)")] = None,
         path_updates: Annotated[int, typer.Option(
             "--path-updates", min=1, help="times each growing nav_msgs/Path is published")] = 10,
         quiet: QuietOpt = False):
    """ROS 2 MCAP (PoseStamped + Path, CDR): estimates, truth, anchors; evo_ape reads it."""
    from uwbloc.io.ros2_export import export_ros2  # lazy: pyarrow, not for --help

    exps = expand_experiments(experiments)
    if output is not None and len(exps) != 1:
        raise UwblocError(f"--out names one file but {len(exps)} experiments were given")
    for exp in exps:
        m = export_ros2(exp, output, path_updates=path_updates)
        if not quiet:
            n = sum(t["messages"] for t in m["topics"].values())
            dest = output if output is not None else Path(exp) / "artifacts" / "export" / "ros2.mcap"
            out.print(f"wrote {dest}: {len(m['topics'])} topics, {n} messages")


@export_app.command(name="foxglove")
def foxglove(experiments: ExperimentsArg,
             output: Annotated[Optional[Path], typer.Option(
                 "--out", help="the .mcap to write (one experiment only; default EXP/artifacts/export/view.mcap)")] = None,
             path_updates: Annotated[int, typer.Option(
                 "--path-updates", min=1, help="times each growing path is published")] = 100,
             max_path_points: Annotated[int, typer.Option(
                 "--max-path-points", min=2, help="points per path message at most (evenly decimated)")] = 1500,
             quiet: QuietOpt = False):
    """One Foxglove view MCAP: truth, every estimate, anchors, paths growing with time."""
    from uwbloc.io.foxglove_view import export_view  # lazy: pyarrow and mcap, not for --help

    exps = expand_experiments(experiments)
    if output is not None and len(exps) != 1:
        raise UwblocError(f"--out names one file but {len(exps)} experiments were given")
    for exp in exps:
        s = export_view(exp, output, path_updates=path_updates, max_path_points=max_path_points)
        if not quiet:
            dest = output if output is not None else Path(exp) / "artifacts" / "export" / "view.mcap"
            out.print(f"wrote {dest}: {len(s['tracks'])} estimate tracks, {len(s['truth'])} truth tracks, "
                      f"{s['messages']} messages")
