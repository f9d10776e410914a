"""Hive-partitioned copies of a stage's tables: one Parquet file per tag (``tag=T001/...``).

``uwbloc export-hive EXP OUT --stage apply`` writes, for every table of the stage that has a
``tag`` column, ``OUT/<table>/tag=<tag>/part-0.parquet`` (pyarrow's dataset writer, hive
flavour), so DuckDB (``read_parquet('OUT/ranges/*/*.parquet', hive_partitioning = true)
WHERE tag = 'T001'``) and polars (``pl.scan_parquet(..., hive_partitioning=True)
.filter(pl.col("tag") == "T001")``) open one tag's file and skip the others. Within a file
the rows keep the artifact's order; the ``tag`` column lives in the path (the files hold
the other columns). The same artifact gives the same bytes.

The export is written into a temporary folder beside ``OUT/<table>`` and renamed onto it
when complete (an earlier export of that table is replaced), so a killed export leaves the
old one or the new one. Only ``OUT`` is written to.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from uwbloc.errors import UwblocError
from uwbloc.io import atomic

PARTITION = "tag"


def export_stage(exp_dir: str | Path, stage: str, out_dir: str | Path, tables: list[str] | None = None) -> dict:
    """Export the tables of ``exp_dir/artifacts/<stage>/`` that have a tag column; return
    ``{table: {tag: rows}}``."""
    src = Path(exp_dir) / "artifacts" / stage
    if not (src / "summary.json").is_file():
        raise UwblocError(f"{src}: no complete '{stage}' artifacts (run 'uwbloc {stage} {exp_dir}' first)")
    names = tables or sorted(p.stem for p in src.glob("*.parquet"))
    out = Path(out_dir)
    result: dict[str, dict[str, int]] = {}
    for name in names:
        path = src / f"{name}.parquet"
        if not path.is_file():
            raise UwblocError(f"{path}: no such table in the '{stage}' artifacts")
        schema = pq.read_schema(path)
        if PARTITION not in schema.names:
            if tables:
                raise UwblocError(f"{path}: no '{PARTITION}' column to partition by")
            continue
        t = pq.read_table(path)
        tag = pc.cast(t.column(PARTITION), pa.string())
        if tag.null_count:
            raise UwblocError(f"{path}: {tag.null_count} rows without a tag; cannot partition them by tag")
        t = t.set_column(t.schema.get_field_index(PARTITION), PARTITION, tag)
        final = out / name
        final.parent.mkdir(parents=True, exist_ok=True)
        for left in final.parent.glob(f".{name}.tmp-*"):     # a killed export's temporary folder
            shutil.rmtree(left, ignore_errors=True)
        tmp = atomic.temp_path_for(final)
        try:
            ds.write_dataset(t, tmp, format="parquet", partitioning=ds.partitioning(
                pa.schema([(PARTITION, pa.string())]), flavor="hive"), basename_template="part-{i}.parquet",
                existing_data_behavior="error", use_threads=False,
                file_options=ds.ParquetFileFormat().make_write_options(compression="zstd"))
            _fsync_tree(tmp)
            if final.exists():
                old = atomic.temp_path_for(final)
                os.replace(final, old)
                os.replace(tmp, final)
                shutil.rmtree(old)
            else:
                os.replace(tmp, final)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                shutil.rmtree(tmp)
            raise
        counts = pc.value_counts(tag).to_pylist()
        result[name] = {c["values"]: int(c["counts"]) for c in sorted(counts, key=lambda c: c["values"])}
    if not result:
        raise UwblocError(f"{src}: no table with a '{PARTITION}' column")
    return result


def _fsync_tree(root: Path) -> None:
    for p in sorted(root.rglob("*.parquet")):
        fd = os.open(p, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
