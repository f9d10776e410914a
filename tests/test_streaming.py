"""Streaming tables (issue 13): ``io.parquet.TableWriter`` / ``iter_tables`` and the stages
that stream through them give the bytes of a one-piece run, whatever the piece size."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import run_cli_inprocess
from mcap.reader import make_reader

from uwbloc.io import parquet
from uwbloc.io.building_experiment import BuildingOptions, write_building
from uwbloc.pipeline import stamp as stamp_stage
from uwbloc.pipeline.base import load_stages, run_stage

SCHEMA = pa.schema([pa.field("i", pa.int64(), nullable=False), pa.field("x", pa.float64()),
                    pa.field("s", pa.dictionary(pa.int32(), pa.string()))])


def _piece(lo: int, hi: int) -> pa.Table:
    i = np.arange(lo, hi)
    return pa.table({"i": i, "x": np.where(i % 7 == 0, np.nan, i * 0.5),
                     "s": pa.array([f"t{k % 3}" for k in i]).dictionary_encode()})


def test_one_buffer_is_write_tables_bytes(tmp_path):
    """Pieces with their own dictionaries give the file of the whole built at once (one
    dictionary per column, first-seen order: no fall-back to PLAIN encoding)."""
    whole = _piece(0, 120)
    parquet.write_table(tmp_path / "a.parquet", whole, SCHEMA, "test", {"x": 1})
    with parquet.TableWriter(tmp_path / "b.parquet", SCHEMA, "test", {"x": 1}) as w:
        w.add(_piece(0, 50))
        w.add(_piece(50, 120))
    assert (tmp_path / "a.parquet").read_bytes() == (tmp_path / "b.parquet").read_bytes()


def test_row_groups_and_pieces_round_trip(tmp_path):
    p = tmp_path / "t.parquet"
    with parquet.TableWriter(p, SCHEMA, "test", row_group=100) as w:
        for lo in range(0, 1000, 30):
            w.add(_piece(lo, min(lo + 30, 1000)))
    f = pq.ParquetFile(p)
    assert f.metadata.num_rows == 1000 and f.metadata.num_row_groups == 9   # ~100-row groups (flushed at >= 100)
    assert parquet.num_rows(p) == 1000
    pieces = list(parquet.iter_tables(p, rows=64))
    assert max(t.num_rows for t in pieces) <= 64
    got = pa.concat_tables(pieces)
    assert got.column("i").to_pylist() == list(range(1000))
    assert np.array_equal(got.column("x").to_numpy(), _piece(0, 1000).column("x").to_numpy(), equal_nan=True)
    assert parquet.read_metadata(p)["uwbloc.schema"]["name"] == "test"
    # one batch reader per row group (stop 34: a reader over the whole file grew with it), so
    # a piece never crosses a row group: each group's rows are whole pieces, in order
    # (a whole-file reader also stops at a group's end, but then starts the next group with the
    # rest of its batch quota: 64, 56, 8, 64, 48, ... for these 120-row groups)
    sizes = [f.metadata.row_group(g).num_rows for g in range(f.metadata.num_row_groups)]
    want = [min(64, n - a) for n in sizes for a in range(0, n, 64)]
    assert [t.num_rows for t in pieces] == want


def test_a_failed_write_leaves_nothing(tmp_path):
    p = tmp_path / "t.parquet"
    with pytest.raises(RuntimeError), parquet.TableWriter(p, SCHEMA, "test", row_group=10) as w:
        w.add(_piece(0, 40))   # flushed: the temporary file exists
        raise RuntimeError("killed")
    assert list(tmp_path.iterdir()) == []


def test_an_empty_table_streams_as_one_empty_piece(tmp_path):
    p = tmp_path / "t.parquet"
    with parquet.TableWriter(p, SCHEMA, "test") as w:
        w.add(_piece(0, 0))
    pieces = list(parquet.iter_tables(p))
    assert len(pieces) == 1 and pieces[0].num_rows == 0 and pieces[0].schema.names == SCHEMA.names


def _messages(p: Path) -> str:
    h = hashlib.sha256()
    with open(p, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(log_time_order=False):
            h.update(ch.topic.encode() + m.log_time.to_bytes(8, "little") + m.data)
    return h.hexdigest()


def _table_values(p: Path) -> dict:
    t = pq.read_table(p)
    return {c: (t.column(c).to_numpy() if t.schema.field(c).type == pa.float64() else t.column(c).to_pylist())
            for c in t.column_names}


def test_apply_streams_in_pieces_with_the_same_outputs(tmp_path, monkeypatch):
    """apply (with a calibration) on a 3-tag building-day in one piece, then in pieces of 997
    rows: the same table values and the same summary (per-node means and medians included)."""
    from uwbloc.io.sim_experiment import SimOptions, write_experiment
    from uwbloc.pipeline import apply as apply_stage

    write_experiment(tmp_path / "cal", SimOptions(seed=100, calibration=True))
    e = tmp_path / "bd"
    write_building(e, BuildingOptions(seed=6, tags=3, hours=20 / 3600))
    cfg = e / "experiment.toml"
    cfg.write_text(cfg.read_text() + '\n[apply]\ncalibration = "../cal"\nfallback_node = "0x1"\n')
    run_cli_inprocess("run", tmp_path / "cal", e, "--until", "apply", "-q")
    d = e / "artifacts" / "apply"
    one, s1 = _table_values(d / "ranges.parquet"), json.loads((d / "summary.json").read_text())
    assert len(one["distance_m"]) > 4 * 997 and s1["per_node"]
    monkeypatch.setattr(apply_stage, "PIECE_ROWS", 997)
    run_stage(e, "apply", force=True, quiet=True)
    many, s2 = _table_values(d / "ranges.parquet"), json.loads((d / "summary.json").read_text())
    for c in one:
        assert (np.array_equal(one[c], many[c], equal_nan=True) if isinstance(one[c], np.ndarray)
                else one[c] == many[c]), c
    assert {k: v for k, v in s1.items() if k != "provenance"} == {k: v for k, v in s2.items() if k != "provenance"}


def test_stamp_streams_in_pieces_with_the_same_outputs(tmp_path, monkeypatch):
    """stamp on a 3-tag building-day in one piece, then in pieces of 997 rows: the same table
    (values and types) and the same MCAP messages in the same order; the same summary."""
    e = tmp_path / "bd"
    write_building(e, BuildingOptions(seed=5, tags=3, hours=20 / 3600))
    load_stages()
    run_stage(e, "ingest", quiet=True)
    run_stage(e, "stamp", quiet=True)
    d = e / "artifacts" / "stamp"
    one = (pq.read_table(d / "ranges.parquet").replace_schema_metadata(None), _messages(d / "stamp.mcap"),
           (d / "summary.json").read_text())
    assert one[0].num_rows > 4 * 997
    monkeypatch.setattr(stamp_stage, "PIECE_ROWS", 997)
    run_stage(e, "stamp", force=True, quiet=True)
    many = (pq.read_table(d / "ranges.parquet").replace_schema_metadata(None), _messages(d / "stamp.mcap"))
    assert many[0].schema == one[0].schema
    for c in one[0].column_names:
        a, b = one[0].column(c).combine_chunks(), many[0].column(c).combine_chunks()
        assert a.to_pylist() == b.to_pylist() if a.type != pa.float64() else \
            np.array_equal(a.to_numpy(zero_copy_only=False), b.to_numpy(zero_copy_only=False), equal_nan=True), c
    assert many[1] == one[1]
    summary = json.loads((d / "summary.json").read_text())
    assert {k: summary[k] for k in STAMP_KEYS} == {k: json.loads(one[2])[k] for k in STAMP_KEYS}
    assert summary["ranges"] == one[0].num_rows


STAMP_KEYS = ("ranges", "max_lead_s", "single_range_sets", "slot_s")


def test_dictionary_codes_and_arrays_match_the_python_strings():
    """``dictionary_codes`` (one Python string per distinct id), ``factorize_coded`` and
    ``dictionary_array`` give what the per-row Python strings gave: ``factorize``'s sorted codes
    and ``pa.array(list).dictionary_encode()``'s first-seen dictionary, on chunks with their
    own dictionaries and nulls."""
    from uwbloc.core.groups import factorize, factorize_coded

    rng = np.random.default_rng(3)
    words = np.array(["b", "a", "T10", "T2", "0x1", "é"], dtype=object)
    rows = words[rng.integers(0, len(words), 500)]
    rows[rng.integers(0, 500, 20)] = None
    chunks = [pa.array(rows[:200].tolist()).dictionary_encode(), pa.array(rows[200:].tolist()).dictionary_encode()]
    tab = pa.table({"s": pa.chunked_array(chunks)})
    codes, values = parquet.dictionary_codes(tab, "s")
    assert values[codes].tolist() == rows.tolist()
    nn = codes >= 0
    want_u, want_c = factorize(rows[nn])
    got_u, got_c = factorize_coded(codes[nn], values)
    assert got_u.tolist() == want_u.tolist() and got_c.tolist() == want_c.tolist()
    arr = parquet.dictionary_array(got_c, got_u)
    assert arr.equals(pa.array(rows[nn].tolist()).dictionary_encode())


def test_message_buffer_encodes_streams_lazily_in_the_eager_order(tmp_path, monkeypatch):
    """Streams given as encoders (encoded a block at a time while writing, one of them out of
    time order) give the MCAP of the same messages given encoded: same order, same bytes."""
    from uwbloc.io.mcap_io import MessageBuffer, Recording

    rng = np.random.default_rng(9)
    streams = []
    for g in range(4):
        t = np.sort(rng.integers(0, 50, 40)) * 1000
        if g == 3:
            t = t[::-1].copy()                     # not in time order
        msgs = [json.dumps({"g": g, "i": i, "t": int(x)}).encode() for i, x in enumerate(t)]
        streams.append((g % 2, f"/s/{'ba'[g % 2]}{g}", t, msgs))
    monkeypatch.setattr(MessageBuffer, "BLOCK", 3)
    calls = []

    def lazy(msgs):
        def encode(lo, hi):
            calls.append((lo, hi))
            return msgs[lo:hi]
        return encode

    for name, as_encoder in (("eager", False), ("lazy", True)):
        buf = MessageBuffer()
        for g, topic, t, msgs in streams:
            buf.add(g, topic, "uwbloc.Range", t, lazy(msgs) if as_encoder else msgs)
        with Recording(tmp_path / f"{name}.mcap", stage="test") as rec:
            buf.write(rec)
    assert _messages(tmp_path / "eager.mcap") == _messages(tmp_path / "lazy.mcap")
    assert (tmp_path / "eager.mcap").read_bytes() == (tmp_path / "lazy.mcap").read_bytes()
    assert calls and max(hi - lo for lo, hi in calls) <= 3


def test_apply_summary_median_from_counts_is_numpys():
    """apply's per-node sigma median, kept as value counts piece by piece, is ``np.median`` of the
    whole column: odd and even lengths, ties across the middle, one value."""
    from uwbloc.pipeline.apply import _median_of_counts

    rng = np.random.default_rng(4)
    for n in (1, 2, 3, 10, 11, 1000, 1001):
        x = rng.choice([0.05, 0.07, 0.1, 0.13, 0.2], size=n) if n > 3 else rng.normal(size=n)
        counts: dict = {}
        for piece in np.array_split(x, 3):
            for v, c in zip(*(a.tolist() for a in np.unique(piece, return_counts=True))):
                counts[v] = counts.get(v, 0) + c
        assert _median_of_counts(counts) == float(np.median(x)), n


@pytest.mark.parametrize("window", [16, 64, 1 << 16])
def test_message_buffer_windows_give_the_whole_order(tmp_path, monkeypatch, window):
    """Merged a time window at a time, the messages come out in exactly the order of sorting
    every message by (time, group, topic name, order added): streams out of time order, many
    ties on time (also across window ends), several topics per group, encoders and lists."""
    from mcap.reader import make_reader

    from uwbloc.io.mcap_io import MessageBuffer, Recording

    monkeypatch.setattr(MessageBuffer, "WINDOW", window)
    rng = np.random.default_rng(12)
    buf, want = MessageBuffer(), []
    for si in range(9):
        topic = f"/s/{'zyx'[si % 3]}{si // 3}"
        g = int(rng.integers(0, 3))
        t = rng.integers(0, 40, int(rng.integers(1, 120))) * 1000
        if si % 2:
            t = np.sort(t)
        msgs = [f"{si}:{i}".encode() for i in range(len(t))]
        buf.add(g, topic, "uwbloc.Range", t, (lambda m: lambda lo, hi: m[lo:hi])(msgs) if si % 3 == 0 else msgs)
        want += [(int(x), g, topic, si, i) for i, x in enumerate(t)]
    with Recording(tmp_path / "w.mcap", stage="test") as rec:
        buf.write(rec)
    with open(tmp_path / "w.mcap", "rb") as f:
        got = [(m.log_time, ch.topic, m.data.decode()) for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]
    assert got == [(t, topic, f"{si}:{i}") for t, _, topic, si, i in sorted(want)]


def test_message_buffer_windows_stay_near_their_size_with_many_short_streams():
    """300 streams on one time grid (a building-day's score: 3 per tag), each shorter than a
    window: the window ends cut the merged times into windows of about ``WINDOW`` messages
    (an earlier sampling, one time per WINDOW / 16 messages of each stream, left one window of
    most of the messages)."""
    from uwbloc.io.mcap_io import MessageBuffer

    rng = np.random.default_rng(2)
    ts = [np.sort(rng.integers(0, 10_000, 10_000)) * 1000 for _ in range(300)]
    ends = MessageBuffer()._window_ends(ts)
    allt = np.sort(np.concatenate(ts))
    cuts = np.searchsorted(allt, np.array(ends[:-1]), "left")
    sizes = np.diff(np.r_[0, cuts, len(allt)])
    assert len(sizes) > 30
    assert sizes.max() <= MessageBuffer.WINDOW * 1.25, sizes.max()


def test_stream_columns_on_disk_encode_what_they_encode_in_memory(tmp_path):
    """StreamColumns read back from their raw files (1-D and 2-D columns, ints and floats) give
    the encoder the same slices as the arrays in memory."""
    from uwbloc.io.spill import StreamColumns

    rng = np.random.default_rng(3)
    cols = {"t": np.arange(1000, dtype=np.int64) * 7, "pos": rng.normal(size=(1000, 3)), "q": rng.normal(size=(1000, 4))}

    def enc(c):
        return [f"{a}|{b.tolist()}|{q.tolist()}".encode() for a, b, q in zip(c["t"].tolist(), c["pos"], c["q"])]

    mem, disk = StreamColumns(enc, cols), StreamColumns(enc, cols, tmp_path, "s1")
    for lo, hi in ((0, 1), (0, 1000), (17, 530), (999, 1000), (5, 5)):
        assert disk(lo, hi) == mem(lo, hi) == enc({k: v[lo:hi] for k, v in cols.items()})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s1.pos", "s1.q", "s1.t"]


@pytest.mark.parametrize("window,block", [(16, 5), (64, 1000), (1 << 16, 3)])
def test_message_buffer_reads_times_on_disk_as_it_merges(tmp_path, monkeypatch, window, block):
    """Streams whose log times wait on disk (StreamColumns.times: DiskTimes, read back ``block``
    at a time while the windows are merged) write the MCAP of the same streams with their times
    in memory, byte for byte; a stream out of time order stays in memory (it needs sorting)."""
    from uwbloc.io.mcap_io import MessageBuffer, Recording
    from uwbloc.io.spill import DiskTimes, StreamColumns

    monkeypatch.setattr(MessageBuffer, "WINDOW", window)
    monkeypatch.setattr(DiskTimes, "BLOCK", block)
    rng = np.random.default_rng(7)
    streams = []
    for si in range(7):
        t = np.sort(rng.integers(0, 60, int(rng.integers(1, 150)))) * 1000
        if si == 4:
            t = t[::-1].copy()
        streams.append((si % 3, f"/s/{'qp'[si % 2]}{si}", t))

    def enc(c):
        return [f"{x}".encode() for x in c["t"].tolist()]

    kinds = []
    for name in ("mem", "disk"):
        buf = MessageBuffer()
        for si, (g, topic, t) in enumerate(streams):
            sc = StreamColumns(enc, {"t": t}, tmp_path if name == "disk" else None, f"{si}")
            times = sc.times()
            kinds.append((name, type(times).__name__))
            buf.add(g, topic, "uwbloc.Range", times, sc)
        with Recording(tmp_path / f"{name}.mcap", stage="test") as rec:
            buf.write(rec)
    assert (tmp_path / "mem.mcap").read_bytes() == (tmp_path / "disk.mcap").read_bytes()
    assert kinds.count(("disk", "DiskTimes")) == 6 and kinds.count(("mem", "ndarray")) == 7
    with open(tmp_path / "disk.mcap", "rb") as f:
        times = [m.log_time for _, _, m in make_reader(f).iter_messages(log_time_order=False)]
    assert len(times) == sum(len(t) for *_, t in streams) and times == sorted(times)


def test_score_in_small_pieces_writes_the_same_bytes(tmp_path, monkeypatch):
    """score on a 3-tag building-day with three algorithms, its inputs (trajectory, pcrlb, apply's
    ranges) read in pieces of 997 rows and its MCAP merged in windows of 500 messages (the
    streams' times read back from disk 37 at a time), writes
    byte for byte what it writes with the default sizes: the tracks found in pieces keep their
    order, each tag's bound and truth are read when its tracks are scored."""
    from uwbloc.io.mcap_io import MessageBuffer
    from uwbloc.io.spill import DiskTimes
    from uwbloc.pipeline import score as score_stage

    load_stages()
    e = tmp_path / "bd"
    write_building(e, BuildingOptions(seed=8, tags=3, hours=40 / 3600))
    cfg = e / "experiment.toml"
    cfg.write_text(cfg.read_text().replace('algorithms = ["ekf-separated"]',
                                           'algorithms = ["ekf-separated", "ekf-normal", "rts"]'))
    for stage in ("ingest", "stamp", "trim", "apply", "localize", "score"):
        run_stage(e, stage, quiet=True)
    d = e / "artifacts" / "score"
    want = {f.relative_to(d): f.read_bytes() for f in sorted(d.rglob("*")) if f.is_file()}
    assert pq.read_metadata(e / "artifacts/localize/trajectory.parquet").num_rows > 3 * 997
    monkeypatch.setattr(score_stage, "PIECE_ROWS", 997)
    monkeypatch.setattr(MessageBuffer, "WINDOW", 500)
    monkeypatch.setattr(DiskTimes, "BLOCK", 37)   # the streams' times read back 37 at a time
    run_stage(e, "score", force=True, quiet=True)
    got = {f.relative_to(d): f.read_bytes() for f in sorted(d.rglob("*")) if f.is_file()}
    assert got.keys() == want.keys()
    assert [str(k) for k in want if got[k] != want[k]] == []
    s = json.loads((d / "summary.json").read_text())
    assert s["estimators"] == 9 and len(s["truth_per_tag"]) == 3
    assert not (e / "artifacts/score/.parts").exists()
