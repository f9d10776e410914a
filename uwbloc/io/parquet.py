"""Parquet tables with schema and provenance metadata, written atomically (zstd)."""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from uwbloc.core.groups import first_seen
from uwbloc.io.atomic import atomic_path
from uwbloc.schemas import SCHEMA_VERSION
from uwbloc.schemas.columns import annotate

PROVENANCE_KEY = b"uwbloc.provenance"
SCHEMA_KEY = b"uwbloc.schema"


def to_table(columns: dict[str, Any], schema: pa.Schema) -> pa.Table:
    """Build a table from column arrays, cast to ``schema`` (missing nullable columns -> null)."""
    n = None
    arrays = []
    for f in schema:
        if f.name in columns:
            if getattr(columns[f.name], "dtype", None) is not None and columns[f.name].dtype.kind == "U":
                columns = dict(columns, **{f.name: columns[f.name].astype(object)})  # pyarrow: no <U -> dictionary
            arr = pa.array(columns[f.name], type=f.type) if not isinstance(columns[f.name], (pa.Array, pa.ChunkedArray)) else columns[f.name].cast(f.type)
            n = len(arr)
            arrays.append(arr)
        else:
            arrays.append(None)
    if n is None:
        n = 0
    out = []
    for f, a in zip(schema, arrays):
        if a is None:
            if not f.nullable:
                raise ValueError(f"column {f.name!r} is required by schema")
            a = pa.nulls(n, type=f.type)
        out.append(a)
    extra = set(columns) - set(schema.names)
    if extra:
        raise ValueError(f"columns not in schema: {sorted(extra)}")
    return pa.Table.from_arrays(out, schema=schema)


def columns(cols: dict[str, list], nullable_floats: Iterable[str] = ()) -> dict[str, Any]:
    """Columns filled in pieces (lists of values, or lists of numpy arrays, one per piece) as
    whole columns for :func:`to_table`; in ``nullable_floats`` NaN and inf become nulls (as
    ``None`` would, without a Python float per value)."""
    out: dict[str, Any] = {k: (np.concatenate(v) if v and isinstance(v[0], np.ndarray) else v) for k, v in cols.items()}
    for c in nullable_floats:
        arr = np.asarray(out[c], float)
        out[c] = pa.array(arr, mask=~np.isfinite(arr), type=pa.float64())
    return out


def _file_schema(schema: pa.Schema, schema_name: str, provenance: dict[str, Any] | None) -> pa.Schema:
    """``schema`` as written: units and descriptions per field, the schema name and version,
    and the provenance."""
    schema = annotate(schema, schema_name)  # unit + description per field (uwbloc.schemas.columns)
    meta = dict(schema.metadata or {})
    meta[SCHEMA_KEY] = json.dumps({"name": schema_name, "version": SCHEMA_VERSION}).encode()
    if provenance is not None:
        meta[PROVENANCE_KEY] = json.dumps(provenance, sort_keys=True, default=str).encode()
    return schema.with_metadata(meta)


def write_table(path: str | Path, table: pa.Table, schema: pa.Schema, schema_name: str,
                provenance: dict[str, Any] | None = None) -> Path:
    """Validate ``table`` against ``schema`` and write it atomically with metadata.

    Accepts a pyarrow Table or a polars DataFrame (converted; polars drops metadata, so
    it is always attached here).
    """
    if not isinstance(table, pa.Table):  # polars DataFrame
        table = table.to_arrow()
    schema = _file_schema(schema, schema_name, provenance)
    table = table.select(schema.names).cast(schema)
    path = Path(path)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return path


def combine_by_column(t: pa.Table, names: list[str] | None = None) -> pa.Table:
    """``t.select(names).combine_chunks()`` a column at a time, each column's chunks let go once
    it is combined: the peak is the table plus one column, not twice the table (a long tag's
    rows are most of a GB). The caller must hold no other reference to ``t``'s chunks."""
    names = t.column_names if names is None else list(names)
    t = t.select(names)
    schema, arrays = t.schema, []
    for name in names:
        arrays.append(t.column(name).combine_chunks())
        t = t.drop_columns([name])
    return pa.Table.from_arrays(arrays, schema=schema)


class TableWriter:
    """A table written as it comes, atomically, with :func:`write_table`'s metadata: pieces
    are buffered up to ``row_group`` rows and flushed as one row group, so a long recording
    never sits in memory as one table. A table that fits one buffer is byte-identical to
    :func:`write_table`'s of the same rows; bigger ones are split into row groups of about ``row_group`` rows
    (their statistics let DuckDB and polars skip row groups). A failure removes the
    temporary file (``atomic_path``).

    >>> with TableWriter(path, RANGES, "ranges", provenance) as w:
    ...     for piece in pieces:
    ...         w.add(piece)
    """

    # rows per row group (polars' default size): the buffer, its concatenation and its cast are
    # held while a group is written; 2^20 rows of localize's ranges_used were ~0.3 GB at 10^6 sets
    ROW_GROUP = 1 << 18

    def __init__(self, path: str | Path, schema: pa.Schema, schema_name: str,
                 provenance: dict[str, Any] | None = None, row_group: int | None = None):
        self.path = Path(path)
        self.schema = _file_schema(schema, schema_name, provenance)
        self.row_group = self.ROW_GROUP if row_group is None else row_group
        self.buf: list[pa.Table] = []
        self.rows = 0
        self.writer: pq.ParquetWriter | None = None

    def __enter__(self) -> "TableWriter":
        self._ctx = atomic_path(self.path)
        self.tmp = self._ctx.__enter__()
        return self

    def add(self, t: pa.Table) -> None:
        """Buffer ``t``; a row group ends once the buffer holds ``row_group`` rows (inside a caller's
        unit, e.g. a long tag, when that is longer)."""
        self.buf.append(t)
        self.rows += t.num_rows
        if self.rows >= self.row_group:
            self._flush()

    def _flush(self) -> None:
        if self.writer is None:
            self.writer = pq.ParquetWriter(self.tmp, self.schema, compression="zstd")
        if self.buf:
            # one dictionary per column chunk (first-seen order, as one pa.array of the whole would
            # have): pieces with their own dictionaries would make the writer fall back to PLAIN
            t = pa.concat_tables(self.buf).unify_dictionaries()
            self.buf, self.rows = [], 0
            t = combine_by_column(t, self.schema.names).cast(self.schema)
            self.writer.write_table(t)

    def __exit__(self, et, ev, tb) -> None:
        try:
            if et is None:
                self._flush()
                self.writer.close()
            elif self.writer is not None:
                self.writer.close()
        finally:
            self._ctx.__exit__(et, ev, tb)


def iter_tables(path: str | Path, rows: int = 1 << 17, columns: list[str] | None = None) -> Iterator[pa.Table]:
    """One Parquet file in pieces of at most ``rows`` rows, in file order (the whole file is
    never in memory at once); a file without rows gives one empty piece with its schema."""
    with pq.ParquetFile(path) as f:
        n = 0
        # one batch reader per row group: a single reader over the whole file kept ~4 bytes per
        # row it had read outside Arrow's pool (pyarrow 26: 80 M rows of a 10^7-set building
        # slice, +370 MB; cf. apache/arrow#39808, the same growth in Dataset.to_batches), so a
        # stage's memory grew with the recording
        for i in range(f.num_row_groups):
            for b in f.iter_batches(batch_size=rows, columns=columns, row_groups=[i]):
                n += 1
                yield pa.Table.from_batches([b])
        if n == 0:
            yield f.schema_arrow.empty_table() if columns is None else f.schema_arrow.empty_table().select(columns)


def read_table(path: str | Path, columns: list[str] | None = None) -> pa.Table:
    """One Parquet file as a table (a folder: a hive-partitioned dataset).

    A file is read through ``ParquetFile``, not ``pq.read_table``: the latter imports
    ``pyarrow.dataset`` on every stage's start-up path."""
    path = Path(path)
    if path.is_dir():
        return pq.read_table(path, columns=columns)
    with pq.ParquetFile(path) as f:
        return f.read(columns=columns)


def codes_in(codes: np.ndarray, values: np.ndarray, seen) -> np.ndarray:
    """A piece's string codes (``values[codes]``, -1 null: :func:`dictionary_codes`) as codes
    of ``seen`` (an ``Interner`` of the values of every piece so far, first seen; updated): a
    long group read piece by piece gets one numbering; a null stays -1."""
    return np.append(seen.remap(values[:-1].tolist()).astype(np.int64), -1)[codes]


def dictionary_codes(tab: pa.Table, name: str) -> tuple[np.ndarray, np.ndarray]:
    """A string column as (int64 code per row, object array of the values with ``None`` last):
    ``values[codes]`` is the column (a null's code is -1). One Python string per distinct
    value, not per row: 10^7 ranges of a building-day would hold gigabytes of them."""
    import pyarrow.compute as pc  # lazy: 0.09 s of every command's start-up

    col = tab.select([name]).unify_dictionaries().column(0)
    if not pa.types.is_dictionary(col.type):
        col = col.dictionary_encode()
    arr = col.combine_chunks() if col.num_chunks != 1 else col.chunk(0)
    if not pa.types.is_dictionary(arr.type):   # an empty column
        arr = pa.array([], pa.string()).dictionary_encode()
    codes = np.asarray(pc.fill_null(arr.indices, -1).to_numpy(zero_copy_only=False), np.int64)
    values = np.empty(len(arr.dictionary) + 1, dtype=object)
    values[:-1] = arr.dictionary.cast(pa.string()).to_pylist()
    return codes, values


def dictionary_array(codes: np.ndarray, values: np.ndarray) -> pa.DictionaryArray:
    """``values[codes]`` as a dictionary array whose dictionary is in first-seen order, as
    ``pa.array(list(values[codes])).dictionary_encode()`` gives it, without a Python object per
    row (the values: :func:`dictionary_codes`' kind, no code -1)."""
    codes = np.asarray(codes, np.int64)
    seen = first_seen(codes)
    rank = np.zeros(len(values), np.int32)
    rank[seen] = np.arange(len(seen), dtype=np.int32)
    return pa.DictionaryArray.from_arrays(pa.array(rank[codes], pa.int32()), pa.array(values[seen].tolist(), pa.string()))


def read_schema(path: str | Path) -> pa.Schema:
    """A Parquet file's Arrow schema, from its footer."""
    with pq.ParquetFile(path) as f:
        return f.schema_arrow


def num_rows(path: str | Path) -> int:
    """Rows of a Parquet file, from its footer."""
    with pq.ParquetFile(path) as f:
        return f.metadata.num_rows


def read_metadata(path: str | Path) -> dict[str, Any]:
    md = pq.read_schema(path).metadata or {}
    out = {}
    for k in (SCHEMA_KEY, PROVENANCE_KEY):
        if k in md:
            out[k.decode()] = json.loads(md[k])
    return out
