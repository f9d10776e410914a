"""Every Parquet column carries its unit and a description in the field metadata (issue 14)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from uwbloc.pipeline.apply import applied_schema
from uwbloc.schemas import calibration, ranges, score, survey, trajectory, twr
from uwbloc.schemas.columns import annotate, column_docs

# (schema name given to write_table, schema) for every table the stages write
TABLES = [("ranges", ranges.RANGES), ("stamped", ranges.STAMPED), ("quarantine", ranges.QUARANTINE),
          ("applied", applied_schema(ranges.STAMPED)), ("applied", applied_schema(ranges.RANGES)),
          ("errors", score.ERRORS), ("truth_track", score.TRUTH_TRACK), ("range_residuals", score.RANGE_RESIDUALS),
          ("anchor_errors", score.ANCHOR_ERRORS), ("trajectory", trajectory.TRAJECTORY),
          ("ranges_used", trajectory.RANGES_USED), ("anchors", trajectory.ANCHORS), ("tuning", trajectory.TUNING),
          ("pcrlb", trajectory.PCRLB), ("calibration", calibration.CALIBRATION),
          ("calib_stats", calibration.CALIB_STATS), ("twr", twr.TWR_EXCHANGES),
          ("antenna_delays", twr.ANTENNA_DELAYS), ("survey_anchors", survey.SURVEY_ANCHORS),
          ("survey_rows", survey.SURVEY_ROWS)]

UNITS = {"", "1", "m", "s", "m/s", "m^2", "m^2/s^2", "ticks"}


def test_every_schema_module_table_is_listed():
    listed = {id(s) for _, s in TABLES}
    for mod in (calibration, ranges, score, survey, trajectory, twr):
        for name, v in vars(mod).items():
            if isinstance(v, pa.Schema):
                assert id(v) in listed, f"{mod.__name__}.{name} is not in TABLES: document its columns"


@pytest.mark.parametrize("name,schema", TABLES, ids=[f"{n}-{i}" for i, (n, _) in enumerate(TABLES)])
def test_every_column_documented(name, schema):
    docs = column_docs(annotate(schema, name))
    missing = [f.name for f in schema if f.name not in docs or not docs[f.name]["description"]]
    assert not missing, f"{name}: undocumented columns {missing} (add them to uwbloc/schemas/columns.py)"
    for col, d in docs.items():
        assert d["unit"] in UNITS, (name, col, d)
        # a column whose name ends in a unit says the same unit
        for suffix, unit in (("_m", "m"), ("_s", "s"), ("_mps", "m/s"), ("_m2", "m^2"), ("_ticks", "ticks")):
            if col.endswith(suffix):
                assert d["unit"] == unit, (name, col, d)


def test_metadata_written_and_read_back(tmp_path):
    from uwbloc.io.parquet import to_table, write_table

    n = 3
    cols = {"algorithm": ["a"] * n, "node": ["0x1"] * n, "x": np.arange(n, dtype=float), "y": np.zeros(n),
            "z": np.zeros(n), "known": [True] * n, "estimated": [False] * n, "error_m": [None] * n}
    p = write_table(tmp_path / "anchors.parquet", to_table(cols, trajectory.ANCHORS), trajectory.ANCHORS, "anchors")
    sch = pq.read_schema(p)
    assert sch.field("x").metadata[b"unit"] == b"m"
    assert b"configured or estimated" in sch.field("x").metadata[b"description"]
    assert sch.metadata[b"uwbloc.schema"]  # the table metadata is still there
    # a polars DataFrame given to write_table gets the field metadata too
    import polars as pl

    write_table(tmp_path / "b.parquet", pl.read_parquet(p), trajectory.ANCHORS, "anchors")
    assert pq.read_schema(tmp_path / "b.parquet").field("error_m").metadata[b"unit"] == b"m"
