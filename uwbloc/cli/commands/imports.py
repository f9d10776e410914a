"""``uwbloc import KIND SRC OUT`` and ``uwbloc import-datasets DATASETS DATA``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape

from uwbloc.cli.app import app, console, out, parse_overrides


@app.command(name="import")
def import_(kind: Annotated[str, typer.Argument(help="source kind (lias, hanyang, librsf, csv, ...)")],
            src: Annotated[Path, typer.Argument(help="the recording (file or folder), read in place")],
            out_dir: Annotated[Path, typer.Argument(metavar="OUT_EXPERIMENT", help="experiment folder to write")],
            set_: Annotated[Optional[list[str]], typer.Option("--set", help="importer option KEY=TOML_VALUE")] = None):
    """Write an experiment folder (config + references to the original files) for a recording."""
    from uwbloc.importers import get_importer  # lazy: --help imports uwbloc.cli and errors only
    from uwbloc.importers._common import take_warnings  # lazy: --help imports uwbloc.cli and errors only

    written = get_importer(kind).run(src.resolve(), out_dir, parse_overrides(set_))
    for p in written:
        out.print(f"wrote {p}")
    for w in take_warnings():
        console.print(f"[yellow]warning[/yellow] {escape(w)}", highlight=False)


@app.command(name="import-datasets")
def import_datasets(datasets: Annotated[Path, typer.Argument(help="folder of public recordings (../shared/datasets)")],
                    data: Annotated[Path, typer.Argument(help="where experiment folders go (data/)")]):
    """Import every known recording found in DATASETS into DATA (what `make all` does)."""
    from uwbloc.importers import importers  # lazy: --help imports uwbloc.cli and errors only

    for imp in importers().values():
        if imp.shared is None:
            continue
        for src, name, opts in imp.shared(datasets.resolve()):
            if src.exists():
                for p in imp.run(src, data / name, opts):
                    out.print(f"wrote {p}")
