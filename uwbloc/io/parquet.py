"""Parquet tables with schema and provenance metadata, written atomically (zstd)."""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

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


def write_table(path: str | Path, table: pa.Table, schema: pa.Schema, schema_name: str,
                provenance: dict[str, Any] | None = None) -> Path:
    """Validate ``table`` against ``schema`` and write it atomically with metadata.

    Accepts a pyarrow Table or a polars DataFrame (converted; polars drops metadata, so
    it is always attached here).
    """
    if not isinstance(table, pa.Table):  # polars DataFrame
        table = table.to_arrow()
    schema = annotate(schema, schema_name)  # unit + description per field (uwbloc.schemas.columns)
    table = table.select(schema.names).cast(schema)
    meta = dict(schema.metadata or {})
    meta[SCHEMA_KEY] = json.dumps({"name": schema_name, "version": SCHEMA_VERSION}).encode()
    if provenance is not None:
        meta[PROVENANCE_KEY] = json.dumps(provenance, sort_keys=True, default=str).encode()
    table = table.replace_schema_metadata(meta)
    path = Path(path)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return path


def read_table(path: str | Path, columns: list[str] | None = None) -> pa.Table:
    """One Parquet file as a table (a folder: a hive-partitioned dataset).

    A file is read through ``ParquetFile``, not ``pq.read_table``: the latter imports
    ``pyarrow.dataset`` on every stage's start-up path."""
    path = Path(path)
    if path.is_dir():
        return pq.read_table(path, columns=columns)
    with pq.ParquetFile(path) as f:
        return f.read(columns=columns)


def read_metadata(path: str | Path) -> dict[str, Any]:
    md = pq.read_schema(path).metadata or {}
    out = {}
    for k in (SCHEMA_KEY, PROVENANCE_KEY):
        if k in md:
            out[k.decode()] = json.loads(md[k])
    return out
