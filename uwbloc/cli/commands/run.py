"""``uwbloc run`` (every applicable stage, in order) and ``uwbloc makerules``."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from uwbloc.cli.app import ExperimentsArg, ForceOpt, QuietOpt, app, expand_experiments, out, parse_overrides, print_summary
from uwbloc.errors import UwblocError


@app.command()
def run(experiments: ExperimentsArg, force: ForceOpt = False, quiet: QuietOpt = False,
        until: Annotated[Optional[str], typer.Option(help="stop after this stage (whether or not it had to run)")] = None,
        set_: Annotated[Optional[list[str]], typer.Option(
            "--set", help="override an option for this run: SECTION.KEY=TOML_VALUE (e.g. localize.algorithms='[\"rts\"]')")] = None,
        engine: Annotated[str, typer.Option(help="serial (this process), local (a loopback Dask LocalCluster) "
                                                 "or dask (the scheduler at --address): docs/scale.md")] = "serial",
        workers: Annotated[int, typer.Option(min=1, help="--engine local: worker processes")] = 2,
        address: Annotated[Optional[str], typer.Option(help="--engine dask: the scheduler, e.g. tcp://host:8786")] = None):
    """Run every stage that applies, in order, on each experiment; the experiments they read
    (a referenced calibration) are brought up to date first. The whole config is checked
    before any stage runs."""
    from uwbloc.pipeline.plan import execute, parse_run_overrides  # lazy: pyarrow (the pipeline), not for --help

    overrides = parse_run_overrides(parse_overrides(set_))
    if engine == "serial":
        if address:
            raise UwblocError("--address needs --engine dask")
        _run(execute, experiments, force, quiet, until, overrides)
        return
    # issue 13: one Dask task per experiment, the same bytes; the cluster starts while the run is planned
    from uwbloc.scale.fanout import executor  # lazy: pyarrow (the pipeline), not for --help

    with executor(engine, address, workers) as on_cluster:
        _run(on_cluster, experiments, force, quiet, until, overrides)


def _run(execute, experiments, force: bool, quiet: bool, until: str | None, overrides) -> None:
    from uwbloc.pipeline.plan import plan_run  # lazy: pyarrow (the pipeline), not for --help

    steps = plan_run(expand_experiments(experiments), until=until, overrides=overrides)
    show = not quiet and sys.stdout.isatty()  # progress only on a terminal
    total = sum(len(s.stages) for s in steps)
    if not quiet:
        for s in steps:
            if not s.named:
                out.print(f"[dim]{s.root} is needed by {', '.join(s.needed_by)}: running it "
                          f"{'up to ' + s.until if s.until else 'first'}[/dim]", highlight=False, soft_wrap=True)
    if not show:
        for step, stage, result in execute(steps, force=force, quiet=True, overrides=overrides):
            if not quiet:
                print_summary(stage, step.root, result)
        return
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, SpinnerColumn,  # lazy: only for a bar on a terminal
                               TextColumn, TimeElapsedColumn)

    with Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=out, transient=True) as prog:
        task = prog.add_task("run", total=total)
        it = execute(steps, force=force, quiet=False, overrides=overrides)
        done = 0
        for step in steps:
            for stage in step.stages:
                prog.update(task, description=f"{stage}: {step.root}")
                _, name, result = next(it)
                done += 1
                prog.update(task, completed=done)
                print_summary(name, step.root, result)


@app.command()
def makerules(experiments: ExperimentsArg,
              output: Annotated[Optional[Path], typer.Option("-o", help="write to this file (atomically)")] = None):
    """Print make rules (one target per experiment and stage, with its real file dependencies)."""
    from uwbloc.io.atomic import write_text  # lazy: --help imports uwbloc.cli and errors only
    from uwbloc.pipeline.runner import make_rules  # lazy: pyarrow (the pipeline), not for --help

    text = make_rules(expand_experiments(experiments))
    if output:
        write_text(output, text)
    else:
        typer.echo(text, nl=False)
