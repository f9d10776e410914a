"""``uwbloc export-hive EXP OUT --stage S``: a stage's tables partitioned by tag (hive style)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from uwbloc.cli.app import app, out


@app.command("export-hive")
def export_hive(
    experiment: Annotated[Path, typer.Argument(help="experiment folder")],
    out_dir: Annotated[Path, typer.Argument(metavar="OUT", help="folder to write OUT/<table>/tag=<tag>/part-0.parquet into")],
    stage: Annotated[str, typer.Option("--stage", help="the stage whose tables to export")] = "apply",
    table: Annotated[Optional[list[str]], typer.Option("--table", help="only this table (repeatable)")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="print nothing on success")] = False,
):
    """Copy a stage's tables as Parquet partitioned by tag, so DuckDB/polars read one tag's file only (docs/scale.md)."""
    from uwbloc.scale.export import export_stage  # lazy: pyarrow.dataset (~0.4 s), not for --help

    res = export_stage(experiment, stage, out_dir, list(table) if table else None)
    if not quiet:
        for name, per_tag in res.items():
            out.print(f"{out_dir / name}: {len(per_tag)} tags, {sum(per_tag.values())} rows")
