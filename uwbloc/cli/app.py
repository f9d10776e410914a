"""The ``uwbloc`` command line (typer). Thin: it parses, calls the pipeline, prints.

One command per stage is generated from the stage registry (``uwbloc ingest EXP...``);
further commands live one module each in ``uwbloc/cli/commands/`` and register on
``app``. Errors the user can act on (:class:`uwbloc.errors.UwblocError`) print one line
and exit 2; ``--debug`` (anywhere on the line) shows the traceback instead.
"""

from __future__ import annotations

import importlib
import json
import os
import pkgutil
import sys
import tomllib
from contextlib import nullcontext
from pathlib import Path
from typing import Annotated, Any, Optional

import typer
from rich.console import Console
from rich.markup import escape

from uwbloc.cli import commands
from uwbloc.cli.stages import STAGE_COMMANDS
from uwbloc.errors import UwblocError
from uwbloc.scale import BLAS_THREAD_VARIABLES

app = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
                  help="UWB ranging logs -> calibrated, scored indoor trajectories.")
console = Console(stderr=True, soft_wrap=True)  # an error stays one line (greppable) when piped
out = Console()

ExperimentsArg = Annotated[list[Path], typer.Argument(help="experiment folder(s), or a folder of them (e.g. data/)")]
ForceOpt = Annotated[bool, typer.Option("--force", help="run even when the artifacts are fresh")]
SetOpt = Annotated[Optional[list[str]], typer.Option("--set", help="override an option of this stage: KEY=TOML_VALUE")]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="print nothing on success")]


@app.callback()
def _global_options(
        debug: Annotated[bool, typer.Option("--debug", help="show the full traceback of an error (anywhere on the line)")] = False):
    """UWB ranging logs -> calibrated, scored indoor trajectories."""
    # --debug is taken out of the arguments by main() before typer parses them; declared
    # here so that it shows in --help


def parse_overrides(items: list[str] | None) -> dict[str, Any]:
    res: dict[str, Any] = {}
    for it in items or []:
        if "=" not in it:
            raise UwblocError(f"--set {it!r}: expected KEY=VALUE")
        k, v = it.split("=", 1)
        try:
            res[k.strip()] = tomllib.loads(f"v = {v}")["v"]
        except tomllib.TOMLDecodeError:
            res[k.strip()] = v
    return res


def expand_experiments(paths: list[Path]) -> list[Path]:
    from uwbloc.config import find_experiments  # lazy: --help imports uwbloc.cli and errors only

    found: list[Path] = []
    for p in paths:
        if not p.exists():
            raise UwblocError(f"{p}: no such folder")
        if not p.is_dir():
            raise UwblocError(f"{p}: not a folder (give an experiment folder, or a folder of them)")
        exps = find_experiments(p)
        if not exps:
            raise UwblocError(f"{p}: no experiment.toml here or in its sub-folders")
        found += exps
    return found


def print_summary(stage: str, exp: Path, result) -> None:
    from rich.table import Table  # lazy: rich.table (~0.02 s), only for the summary (not with -q)

    from uwbloc.pipeline.base import REGISTRY  # lazy: pyarrow (the pipeline), not for --help

    s = REGISTRY[stage]
    body = {k: v for k, v in result.summary.items() if k != "provenance"}
    rows = s.table(body) if s.table else [(k, v) for k, v in body.items()
                                           if isinstance(v, (int, float, str, bool)) or v is None]
    t = Table(title=f"{stage}: {exp}" + ("  (fresh, skipped)" if result.skipped else ""),
              show_header=False, title_justify="left")
    t.add_column(style="bold")
    t.add_column()
    for k, v in rows:
        # escaped: rich reads "[...]" as markup, and a warning's "[apply] calibration" (or an input's
        # tag name) would lose its brackets
        t.add_row(escape(str(k)), escape(v if isinstance(v, str) else json.dumps(v, default=str)))
    out.print(t)
    for w in result.warnings:
        console.print(f"[yellow]warning[/yellow] {escape(w)}", highlight=False)


def load_stage_modules(name: str) -> None:
    """Import the module of stage ``name`` and, transitively, those of its upstream stages
    (each stage lives in ``uwbloc/pipeline/<name>.py``), not every stage module: a fresh
    ``uwbloc ingest`` need not import what localize and report import. The fingerprint
    sees the same registry entries (the stage and its upstream), so it is the one a full
    load gives; a stage whose module is not named after it falls back to loading all."""
    from uwbloc.pipeline.base import REGISTRY, load_stages  # lazy: pyarrow (the pipeline), not for --help

    todo, seen = [name], set()
    while todo:
        n = todo.pop()
        if n in seen:
            continue
        seen.add(n)
        if n not in REGISTRY:
            try:
                importlib.import_module(f"uwbloc.pipeline.{n.replace('-', '_')}")
            except ModuleNotFoundError:
                load_stages()
                return
        if n not in REGISTRY:
            load_stages()
            return
        todo += list(REGISTRY[n].upstream)


def stage_status(text: str, quiet: bool):
    """A spinner with the elapsed time while a stage runs, on a terminal only (not with -q,
    not when stdout is piped); a stage's own progress bars nest inside it."""
    if quiet or not out.is_terminal:
        return nullcontext()
    from rich.progress import (Progress, SpinnerColumn, TextColumn,  # lazy: only for a spinner on a terminal
                               TimeElapsedColumn)

    class _Status:
        def __enter__(self):
            self.p = Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(), console=out,
                              transient=True)
            self.p.__enter__()
            self.p.add_task(text, total=None)
            return self

        def __exit__(self, *exc):
            return self.p.__exit__(*exc)

    return _Status()


def _stage_command(stage_name: str, help_text: str):
    def cmd(experiments: ExperimentsArg, force: ForceOpt = False, set_: SetOpt = None, quiet: QuietOpt = False):
        from uwbloc.pipeline.base import run_stage  # lazy: pyarrow (the pipeline), not for --help

        load_stage_modules(stage_name)
        overrides = parse_overrides(set_)
        for exp in expand_experiments(experiments):
            with stage_status(f"{stage_name}: {exp}", quiet):
                r = run_stage(exp, stage_name, force=force, quiet=quiet or not out.is_terminal, overrides=overrides)
            if not quiet:
                print_summary(stage_name, exp, r)

    cmd.__doc__ = help_text
    return cmd


def _register_stage_commands() -> None:
    # from a static table, not the registry: importing the pipeline (pyarrow, the stage
    # modules) would make every command, --help included, pay for it (issue 12)
    existing = {c.name for c in app.registered_commands}
    for name, help_text in STAGE_COMMANDS:
        if name not in existing:
            app.command(name=name, help=help_text)(_stage_command(name, help_text))


def _load_command_modules() -> None:
    for m in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        importlib.import_module(f"uwbloc.cli.commands.{m.name}")


_load_command_modules()
_register_stage_commands()


def entry() -> None:
    """The ``uwbloc`` command (console script and ``python -m uwbloc``): :func:`main` in a
    process of its own.

    pyarrow imports pandas, when it is installed, on its first ``pa.array()`` only to ask
    whether the argument is a pandas object (pyarrow's pandas-shim.pxi). uwbloc never hands it
    one and never imports pandas, but a development install has it (evo depends on it), and that
    import was 0.24 s of every stage's process (measured with ``python -X importtime``). So the
    command's own process hides pandas (:class:`_NoPandas`) before anything imports pyarrow. Only here:
    :func:`main` called from Python (tests, notebooks) and the ``uwbloc.api`` leave the
    interpreter as it is."""
    if "pandas" not in sys.modules:
        sys.meta_path.insert(0, _NoPandas)
    one_blas_thread()
    main()


def one_blas_thread() -> None:
    """One BLAS thread in the command's process (unless the environment sets another number),
    as in the cluster's workers, so that a run gives the same bytes serially and on a cluster.
    OpenBLAS sums a product's blocks in an order that depends on its thread count: batch-selfcal
    with 5 or 6 anchors (its offset/scale block, ``B.T @ A^-1 B``) gave other last bits with the
    machine's 2 threads than with one, and since the stage self-calibrates every estimator's
    ranges with that estimate, every track of such a run differed between ``uwbloc run`` and
    ``uwbloc run --engine local`` (tests/test_scale_fanout.py). The variables are read when
    numpy loads OpenBLAS, so this must run before anything imports numpy (the command imports it
    lazily). The estimators' own loops are numba kernels, not BLAS, and localize runs its set-ups
    in threads of its own (SETUP_THREADS)."""
    for k in BLAS_THREAD_VARIABLES:
        os.environ.setdefault(k, "1")


class _NoPandas:
    """A meta-path finder under which ``import pandas`` raises ModuleNotFoundError, as it does
    where pandas is not installed (pyarrow then goes on without it)."""

    @staticmethod
    def find_spec(name, path=None, target=None):
        if name == "pandas" or name.startswith("pandas."):
            raise ModuleNotFoundError(f"No module named {name!r} (hidden in the uwbloc command's process: "
                                      "uwbloc.cli.app.entry)", name=name)
        return None


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    try:
        app(args=argv, prog_name="uwbloc", standalone_mode=True)
    except SystemExit:
        raise
    except UwblocError as e:
        if debug:
            raise
        console.print("[red]error:[/red]", escape(str(e)), highlight=False)
        sys.exit(2)
    except KeyboardInterrupt:
        console.print("[red]interrupted[/red]")
        sys.exit(130)
    except Exception as e:  # a bug: say so in one line, traceback with --debug
        if debug:
            raise
        console.print("[red]internal error:[/red]", escape(f"{type(e).__name__}: {e} (run with --debug for the traceback)"),
                      highlight=False)
        sys.exit(1)
