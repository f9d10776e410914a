"""A tag longer than a row group: localize's and score's per-range tables end row groups inside
it (TableWriter.ROW_GROUP rows each), so a building-day tag's millions of rows are never held as
one table, and the values, row order and summaries are those of one row group per tag."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from uwbloc.io import parquet
from uwbloc.io.building_experiment import BuildingOptions, write_building
from uwbloc.pipeline import localize, score
from uwbloc.pipeline.base import load_stages, run_stage

TABLES = ("localize/trajectory", "localize/ranges_used", "score/range_residuals", "score/errors")


def _values(t: pa.Table) -> dict[str, list]:
    """Each column's values (dictionaries decoded; NaN and null kept apart)."""
    out = {}
    for name in t.column_names:
        col = t.column(name).combine_chunks()
        if pa.types.is_dictionary(col.type):
            col = col.cast(col.type.value_type)
        vals = col.to_pylist()
        out[name] = ["nan" if isinstance(v, float) and np.isnan(v) else v for v in vals]
    return out


def _read(e) -> dict:
    return {n: pq.read_table(e / "artifacts" / f"{n}.parquet") for n in TABLES}


def test_row_groups_end_inside_a_long_tag_with_the_same_values(tmp_path, monkeypatch):
    load_stages()
    e = tmp_path / "bd"
    write_building(e, BuildingOptions(seed=4, tags=2, hours=60 / 3600))
    for stage in ("ingest", "stamp", "trim", "apply", "localize", "score"):
        run_stage(e, stage, quiet=True)
    want = _read(e)
    summary = json.loads((e / "artifacts/score/summary.json").read_text())
    n_used = want["localize/ranges_used"].num_rows
    assert n_used > 4000 and pq.ParquetFile(e / "artifacts/localize/ranges_used.parquet").num_row_groups == 1

    monkeypatch.setattr(parquet.TableWriter, "ROW_GROUP", 1000)
    monkeypatch.setattr(score, "RESIDUAL_ROWS", 300)
    monkeypatch.setattr(localize, "CHUNK_SETS", 150)   # a tag's estimates and ranges in pieces of 150 sets
    run_stage(e, "localize", force=True, quiet=True)
    run_stage(e, "score", force=True, quiet=True)
    got = _read(e)
    for name in ("localize/ranges_used", "score/range_residuals"):
        f = pq.ParquetFile(e / "artifacts" / f"{name}.parquet")
        assert f.num_row_groups >= 4, name
        tags = [f.read_row_group(i, columns=["tag"]).column(0).to_pylist() for i in range(f.num_row_groups)]
        # some row group ends inside a tag: its last row and the next group's first are the same tag
        assert any(a[-1] == b[0] for a, b in zip(tags, tags[1:])), name
        per_tag = Counter(g for t in tags for g in t)
        assert len(per_tag) == 2 and max(len(t) for t in tags) < min(per_tag.values()), name   # none holds a whole tag
    for name in TABLES:
        assert got[name].schema == want[name].schema, name
        assert _values(got[name]) == _values(want[name]), name
    again = json.loads((e / "artifacts/score/summary.json").read_text())
    assert again["range_residuals"] == summary["range_residuals"]
