"""``uwbloc export-hive``: a stage's tables partitioned by tag, one file per tag, so that a
query for one tag opens that tag's file and no other (issue 13)."""

from __future__ import annotations

import numpy as np
import polars as pl
import pyarrow.compute as pc
import pyarrow.parquet as pq

from uwbloc.core import building_sim as bs
from uwbloc.io.building_experiment import BuildingOptions, write_building
from uwbloc.pipeline.base import load_stages, run_stage
from uwbloc.scale.export import export_stage


def _day(tmp_path):
    day = tmp_path / "day"
    write_building(day, BuildingOptions(seed=8, tags=4, hours=0.02, rotate_minutes=1))
    load_stages()
    run_stage(day, "ingest", quiet=True)
    return day


def test_one_file_per_tag_and_a_tag_query_reads_only_its_file(tmp_path):
    day = _day(tmp_path)
    out = tmp_path / "hive"
    res = export_stage(day, "ingest", out)
    tags = bs.tag_ids(4)
    assert list(res) == ["ranges"]                      # quarantine has no tag column: not exported
    src = pq.read_table(day / "artifacts" / "ingest" / "ranges.parquet")
    assert sum(res["ranges"].values()) == src.num_rows and sorted(res["ranges"]) == tags
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*.parquet"))
    assert files == [f"ranges/tag={t}/part-0.parquet" for t in tags]

    def query(tag):
        return (pl.scan_parquet(out / "ranges" / "**" / "*.parquet", hive_partitioning=True)
                .filter(pl.col("tag") == tag).collect())

    want = src.filter(pc.equal(pc.cast(src.column("tag"), "string"), "T003"))
    got = query("T003")
    assert got.height == want.num_rows == res["ranges"]["T003"]
    for c in ("set_index", "t_package", "valid", "line"):
        assert got[c].to_list() == want.column(c).to_pylist(), c
    assert np.array_equal(got["distance_m"].to_numpy(), want.column("distance_m").to_numpy(), equal_nan=True)
    assert got["node"].cast(pl.String).to_list() == pc.cast(want.column("node"), "string").to_pylist()
    # the other tags' files are not opened: make two of them unreadable and ask again
    for t in ("T002", "T004"):
        (out / "ranges" / f"tag={t}" / "part-0.parquet").write_bytes(b"not parquet")
    assert query("T003").equals(got)


def test_re_export_same_bytes_and_clear_errors(tmp_path, cli):
    day = _day(tmp_path)
    a, b = tmp_path / "a", tmp_path / "b"
    export_stage(day, "ingest", a)
    export_stage(day, "ingest", b)
    export_stage(day, "ingest", b)                       # replaces the earlier export in place
    fa = {p.relative_to(a): p.read_bytes() for p in a.rglob("*") if p.is_file()}
    fb = {p.relative_to(b): p.read_bytes() for p in b.rglob("*") if p.is_file()}
    assert fa == fb and len(fa) == 4
    assert not [p for p in b.iterdir() if p.name.startswith(".")]
    r = cli("export-hive", day, tmp_path / "c", "--stage", "localize", check=False)
    assert r.returncode == 2 and "no complete 'localize' artifacts" in r.stderr
    r = cli("export-hive", day, tmp_path / "c", "--stage", "ingest", "--table", "quarantine", check=False)
    assert r.returncode == 2 and "no 'tag' column" in r.stderr
    assert not (tmp_path / "c").exists() or not any((tmp_path / "c").rglob("*.parquet"))
