"""The external group-by (``uwbloc.io.spill``, issue 13) and the stages that work one tag at a
time through it: groups read back in input order, results put back in row order, and trim's
artifacts equal to what the rules give on the whole table at once."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from uwbloc.core.calibration import _factorize
from uwbloc.core.trim import trim
from uwbloc.io.building_experiment import BuildingOptions, write_building
from uwbloc.io.spill import ROW, GroupArrays, Spill, Ungroup
from uwbloc.pipeline import trim as trim_stage
from uwbloc.pipeline.base import load_stages, run_stage


def _table(n: int, seed: int) -> pa.Table:
    rng = np.random.default_rng(seed)
    tags = np.array([f"T{i:02d}" for i in rng.integers(0, 30, n)], dtype=object)
    tags[rng.integers(0, n, 7)] = None                         # rows without a tag are a group too
    return pa.table({"tag": pa.array(tags.tolist()).dictionary_encode(), "x": rng.normal(size=n),
                     "node": pa.array([f"A{i}" for i in rng.integers(0, 5, n)]).dictionary_encode()})


def _pieces(t: pa.Table, size: int) -> list[pa.Table]:
    # each piece dictionary-encoded on its own, as pieces read from a file's row groups are
    return [pa.table({c: (t.column(c).slice(i, size).combine_chunks().cast(pa.string()).dictionary_encode()
                          if pa.types.is_dictionary(t.schema.field(c).type) else t.column(c).slice(i, size))
                      for c in t.column_names}) for i in range(0, t.num_rows, size)]


@pytest.mark.parametrize("max_open", [256, 4])
def test_groups_come_back_whole_and_in_input_order(tmp_path, monkeypatch, max_open):
    """Every group is exactly the rows a filter on its key gives, in input order, with each
    row's input number; with fewer open files than groups, groups continue in new segments."""
    monkeypatch.setattr(Spill, "MAX_OPEN", max_open)
    t = _table(20_000, 1)
    sp = Spill.write(_pieces(t, 1337), "tag", tmp_path / "spill")
    keys = t.column("tag").cast(pa.string()).to_pylist()
    assert sp.values == list(dict.fromkeys(keys))                # numbered in order of first appearance
    assert sum(sp.counts) == t.num_rows
    if max_open == 4:
        assert len(list((tmp_path / "spill").glob("*.arrow"))) > len(sp)   # segments were needed
    x = t.column("x").to_numpy()
    for i, v in enumerate(sp.values):
        g = sp.read(i)
        rows = np.array([r for r, k in enumerate(keys) if k == v])
        assert g.column(ROW).to_numpy().tolist() == rows.tolist()
        assert np.array_equal(g.column("x").to_numpy(), x[rows])
        assert g.column("node").to_pylist() == [t.column("node")[int(r)].as_py() for r in rows]
        assert g.column("tag").type == pa.string()
    assert sp.read(0, columns=["x"]).column_names == ["x", ROW]
    # only the columns asked for are read; each comes back in one chunk
    part = sp.read(1, columns=["node"])
    assert part.equals(sp.read(1).select(["node", ROW])) and all(c.num_chunks == 1 for c in part.columns)


def test_results_go_back_in_row_order_piece_by_piece(tmp_path):
    """Per-group results, saved per group, come back in the input's row order for pieces of
    another size than the spill's; a piece of the same table with an unknown key is refused."""
    t = _table(9_000, 2)
    sp = Spill.write(_pieces(t, 1000), "tag", tmp_path / "spill")
    arrays = GroupArrays(sp.folder, "y", np.float64)
    for i in range(len(sp)):
        g = sp.read(i)
        arrays.save(i, g.column("x").to_numpy() * 2 + g.column(ROW).to_numpy())
    back = Ungroup(len(sp), arrays, np.float64)
    got = np.concatenate([back.take(sp.group_ids(p)) for p in _pieces(t, 777)])
    assert np.array_equal(got, t.column("x").to_numpy() * 2 + np.arange(t.num_rows))
    with pytest.raises(ValueError, match="has not seen"):
        sp.group_ids(pa.table({"tag": pa.array(["new"]).dictionary_encode()}))
    with pytest.raises(ValueError, match="entries"):
        back.take(np.array([0]))          # group 0 is used up: a mismatch is an error, never garbage
    sp.remove()
    assert not (tmp_path / "spill").exists()


def test_trim_one_tag_at_a_time_equals_the_rules_on_the_whole_table(tmp_path, monkeypatch):
    """trim on a 6-tag building-day with pieces of 1000 rows: every row's valid flag and reason
    are what ``core.trim`` gives on the whole table (series = (tag, node)), the summary counts
    them, and no scratch file is left."""
    e = tmp_path / "bd"
    write_building(e, BuildingOptions(seed=11, tags=6, hours=40 / 3600))
    cfg = e / "experiment.toml"
    cfg.write_text(cfg.read_text() + "\n[trim]\nmin_deviation_m = 0.05\nk_mad = 3.0\n")   # so rows are rejected
    load_stages()
    for s in ("ingest", "stamp"):
        run_stage(e, s, quiet=True)
    monkeypatch.setattr(trim_stage, "PIECE_ROWS", 1000)
    run_stage(e, "trim", quiet=True)
    src = pq.read_table(e / "artifacts" / "stamp" / "ranges.parquet")
    out = pq.read_table(e / "artifacts" / "trim" / "ranges.parquet")
    assert src.num_rows > 5 * 1000 and out.num_rows == src.num_rows
    tag_c, tags = _factorize(src.column("tag"))
    node_c, nodes = _factorize(src.column("node"))
    d = src.column("distance_m").to_numpy(zero_copy_only=False)
    v = src.column("valid").to_numpy(zero_copy_only=False).astype(bool)
    reason = trim(tag_c * len(nodes) + node_c, src.column("t_node").to_numpy(zero_copy_only=False), d, v, 300.0,
                  trim_stage._rules(trim_stage._params(_exp(e))))
    hit = reason != None  # noqa: E711
    assert 0 < hit.sum() < 0.2 * len(hit)
    assert out.column("valid").to_numpy(zero_copy_only=False).tolist() == (v & ~hit).tolist()
    want = np.where(hit, reason, np.array(src.column("reason").cast(pa.string()).to_pylist(), dtype=object))
    assert out.column("reason").cast(pa.string()).to_pylist() == want.tolist()
    for c in ("tag", "node", "set_index"):
        assert out.column(c).to_pylist() == src.column(c).to_pylist()
    for c in ("distance_m", "t_node"):
        assert np.array_equal(out.column(c).to_numpy(zero_copy_only=False), src.column(c).to_numpy(zero_copy_only=False),
                              equal_nan=True)
    s = json.loads((e / "artifacts" / "trim" / "summary.json").read_text())
    assert sum(s["rejected"].values()) == int(hit.sum()) and s["valid_out"] == int((v & ~hit).sum())
    assert not any(p.name.startswith(".") for p in (e / "artifacts" / "trim").iterdir())


def _exp(root):
    from uwbloc.config import load_experiment
    return load_experiment(root)
