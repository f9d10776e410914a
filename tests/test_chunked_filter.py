"""The EKF family in time chunks, the state carried across them (filtering.EkfChunks), gives
exactly, bit for bit, what one pass over the whole recording gives; and the bound recursion
in chunks (pcrlb.BoundChunks) the same traces as in one piece."""

from __future__ import annotations

import numpy as np
import pytest

from uwbloc.core.estimators import api, pcrlb
from uwbloc.core.estimators.filtering import EkfChunks, chunk_cuts, run_ekf
from uwbloc.core.estimators.synthetic import generate

VARIANTS = [("separated", "ekf-separated"), ("normal", "ekf-normal"), ("normal", "ekf-robust"),
            ("separated", "ekf-separated-robust")]
PER_SET = ("t", "pos", "vel", "cov_pos", "cov_vel", "nis", "nis_dof", "n_used", "n_rejected")
PER_RANGE = ("status", "innovation", "weight")


def _chunked(inp, form, variant, size, params=None):
    ch = EkfChunks(inp, params or {}, form, variant, variant=variant)
    parts = []
    cuts = ch.cuts(size)
    for lo, hi in cuts:
        r = ch.run(lo, hi)
        r.set_row = r.set_row + lo
        parts.append(r)
    return cuts, parts, ch.extras()


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")


@pytest.mark.parametrize("form,variant", VARIANTS)
@pytest.mark.parametrize("slot_s,nlos", [(0.03, 0.0), (0.0, 0.0), (0.03, 0.15)])
def test_chunks_give_the_whole_passs_numbers_bit_for_bit(form, variant, slot_s, nlos):
    run = generate(seed=11, n_sets=900, dt=0.1, slot_s=slot_s, p_missing=0.3, nlos_rate=nlos, nlos_scale=3.0)
    inp = run.inp
    whole = run_ekf(inp, {}, form, variant, variant=variant)
    assert len(whole.t) > 800
    for size in (1, 7, 100, 450):
        cuts, parts, extras = _chunked(inp, form, variant, size)
        assert len(cuts) > 1 and cuts[0][0] == 0 and cuts[-1][1] == inp.n_sets
        for name in PER_SET + ("set_row",):
            assert _same(np.concatenate([getattr(p, name) for p in parts]), getattr(whole, name)), (size, name)
        for name in PER_RANGE:
            assert _same(np.concatenate([getattr(p, name) for p in parts]), getattr(whole, name)), (size, name)
        assert extras == whole.extras, size


@pytest.mark.parametrize("base", ["ekf-separated-robust", "ekf-normal"])
@pytest.mark.parametrize("slot_s,nlos", [(0.03, 0.0), (0.03, 0.15)])
def test_the_smoother_in_chunks_gives_the_whole_smoothers_numbers(base, slot_s, nlos):
    """rts over time chunks: the forward pass per chunk, its epochs kept, then the backward
    pass over the chunks in reverse (each followed by the next one's first epoch): bit for bit
    the one-pass smoother, also with chunks of one set (some without ranges of their own)."""
    from uwbloc.core.estimators.rts import rts, rts_chunks

    run = generate(seed=13, n_sets=700, dt=0.1, slot_s=slot_s, p_missing=0.4, nlos_rate=nlos, nlos_scale=3.0)
    whole = rts(run.inp, {"base": base})
    assert whole.smoothed and len(whole.t) > 600
    for size in (1, 9, 300):
        ch = rts_chunks(run.inp, {"base": base})
        keep: dict = {}
        got = {c: r for c, _, _, r in ch.results(ch.cuts(size), keep)}
        assert len(got) > 2 and not keep
        parts = [got[c] for c in sorted(got)]
        for p, (lo, _) in zip(parts, ch.cuts(size)):
            p.set_row = p.set_row + lo
        for name in PER_SET + ("set_row",) + PER_RANGE:
            assert _same(np.concatenate([getattr(p, name) for p in parts]), getattr(whole, name)), (size, name)
        assert ch.extras() == whole.extras and all(p.params == whole.params and p.smoothed for p in parts)


def test_the_reacquisition_counter_is_carried():
    """A robust filter that loses the track and re-acquires (gate_reset) across the cuts."""
    run = generate(seed=3, n_sets=1200, dt=0.1, slot_s=0.03, p_missing=0.2, nlos_rate=0.4, nlos_scale=6.0)
    prm = {"gate_prob": 0.99, "gate_reset": 3}
    whole = run_ekf(run.inp, prm, "normal", "ekf-robust", variant="ekf-robust")
    assert whole.extras["gate_resets"] > 0
    _, parts, extras = _chunked(run.inp, "normal", "ekf-robust", 5, prm)
    assert extras == whole.extras
    assert _same(np.concatenate([p.pos for p in parts]), whole.pos)


def test_cuts_keep_earlier_times_before_later_ones():
    run = generate(seed=5, n_sets=400, dt=0.1, slot_s=0.02, p_missing=0.3)   # ranges 0.08 s before their set
    inp = run.inp
    cuts = chunk_cuts(inp, 50, first=120)
    assert cuts and cuts[0] > 120 and all(b - a >= 50 for a, b in zip([0] + cuts, cuts))
    valid = inp.valid()
    for k in cuts:
        t_before = np.concatenate([inp.t_node[:k][valid[:k]], inp.t_set[:k]])
        t_after = np.concatenate([inp.t_node[k:][valid[k:]], inp.t_set[k:]])
        assert t_before.max() < t_after.min()
    # sets whose ranges reach back over the previous set's time: no cut between them
    late = inp.rows(0, inp.n_sets)
    late.t_node = inp.t_node.copy()
    late.t_node[200, :] = inp.t_set[199] - 0.01
    assert 200 not in chunk_cuts(late, 1)
    assert 199 in chunk_cuts(late, 1) and 201 in chunk_cuts(late, 1)


def test_cuts_found_a_block_of_sets_at_a_time_are_the_same(monkeypatch):
    """chunk_cuts reads a tag's range times a block of sets at a time (filtering._CUT_ROWS):
    blocks of 7 sets (the last one short) give the cuts of one block."""
    from uwbloc.core.estimators import filtering

    run = generate(seed=8, n_sets=400, dt=0.1, slot_s=0.02, p_missing=0.3)
    late = run.inp.rows(0, run.inp.n_sets)
    late.t_node = run.inp.t_node.copy()
    late.t_node[200, :] = run.inp.t_set[199] - 0.01
    want = [chunk_cuts(late, s, first=f) for s, f in ((1, 0), (50, 120), (13, 3))]
    assert all(want) and 200 not in want[0]
    monkeypatch.setattr(filtering, "_CUT_ROWS", 7)
    assert [chunk_cuts(late, s, first=f) for s, f in ((1, 0), (50, 120), (13, 3))] == want


def test_an_uninitialisable_recording_gives_no_estimate_in_chunks_too():
    run = generate(seed=2, n_sets=50, dt=0.1)
    inp = run.inp.rows(0, 50)
    inp.d = np.full_like(inp.d, np.nan)
    ch = EkfChunks(inp, {}, "separated", "ekf-separated", variant="ekf-separated")
    res = [ch.run(lo, hi) for lo, hi in ch.cuts(10)]
    assert ch.extras() == {"initialised": False} and sum(len(r.t) for r in res) == 0
    assert all((r.status == api.MISSING).all() for r in res)
    with pytest.raises(ValueError, match="expected 0"):
        EkfChunks(run.inp, {}, "separated", "ekf-separated").run(10, 20)


@pytest.mark.parametrize("slot_s", [0.03, 0.0])
def test_bound_chunks_give_the_whole_bound(slot_s):
    run = generate(seed=7, n_sets=600, dt=0.1, slot_s=slot_s, p_missing=0.4)
    sim = {"accel_sigma_mps2": 0.5, "sigma_m": 0.1}
    whole = pcrlb.kind_bounds(run.inp, run.truth_at, sim, {})
    for size in (1, 33, 250):
        bc = pcrlb.BoundChunks(run.inp, run.truth_at, sim, {})
        tr = bc.traces(bc.cuts(size))
        for kind in ("filter", "smoother"):
            ref = np.trace(whole[kind], axis1=1, axis2=2)
            assert _same(tr[kind], ref), (size, kind)
            assert pcrlb.rmse_of_traces(tr[kind]) == pcrlb.rmse_bound(whole[kind])
        assert len(bc.cuts(size)) > 1


def _localize_bytes(folder) -> dict[str, bytes]:
    d = folder / "artifacts" / "localize"
    return {f.name: f.read_bytes() for f in sorted(d.iterdir()) if f.is_file()}


def test_the_localize_stage_in_time_chunks_writes_the_same_bytes(tmp_path, monkeypatch):
    """A building-day slice whose tags are cut into chunks of 150 sets (the EKF family and the
    bound carried across them; rts and batch over the whole recording) writes the artifacts of
    a run with one chunk per tag, byte for byte."""
    from uwbloc.core.estimators import filtering
    from uwbloc.io.building_experiment import BuildingOptions, write_building
    from uwbloc.pipeline import localize
    from uwbloc.pipeline.base import load_stages, run_stage

    load_stages()
    e = tmp_path / "bd"
    write_building(e, BuildingOptions(seed=4, tags=2, hours=100 / 3600))
    cfg = e / "experiment.toml"
    cfg.write_text(cfg.read_text().replace('algorithms = ["ekf-separated"]', 'algorithms = ["ekf-separated", '
                                           '"ekf-normal", "ekf-separated-robust", "rts", "ekf-robust"]'))
    for stage in ("ingest", "stamp", "trim", "apply", "localize"):
        run_stage(e, stage, quiet=True)
    want = _localize_bytes(e)
    assert {"trajectory.parquet", "ranges_used.parquet", "pcrlb.parquet", "localize.mcap"} <= set(want)
    chunks = []
    run = filtering.EkfChunks.run

    def counted(self, lo, hi):
        chunks.append((self.algorithm, lo, hi))
        return run(self, lo, hi)

    monkeypatch.setattr(filtering.EkfChunks, "run", counted)
    monkeypatch.setattr(localize, "CHUNK_SETS", 150)
    run_stage(e, "localize", force=True, quiet=True)
    per_alg = {a: sum(1 for c in chunks if c[0] == a) for a in ("ekf-separated", "ekf-normal", "ekf-robust")}
    assert all(v >= 2 * 4 for v in per_alg.values()), per_alg     # 2 tags of 1000 sets: >= 4 chunks each
    got = _localize_bytes(e)
    assert got.keys() == want.keys()
    assert [k for k in want if got[k] != want[k]] == []
    assert not (e / "artifacts/localize/.parts").exists()


@pytest.mark.parametrize("seed", [1, 2])
def test_set_rows_one_key_equals_the_pairs(seed):
    """localize._set_rows numbers a tag's sets by (source, set_index) through one int64 key when
    the pair fits in it, over the runs of rows of one set: the same set numbers as np.unique
    over every row's pair, also for set indices too large for the key and for a set's rows
    that come back after other sets."""
    from uwbloc.pipeline.localize import _set_rows

    rng = np.random.default_rng(seed)
    cases = [(rng.integers(0, 3, n), rng.integers(0, top, n, dtype=np.int64))
             for n, top in ((0, 5), (1, 5), (5000, 1500), (5000, 1 << 61))]
    # as in a log: a set's rows one after the other (runs of 1-8), two sources, a few sets again later
    runs = rng.integers(1, 9, 700)
    src, idx = np.repeat(rng.integers(0, 2, 700), runs), np.repeat(np.arange(700) // 2, runs)
    back = rng.integers(0, len(idx), 40)
    cases += [(src, idx), (np.append(src, src[back]), np.append(idx, idx[back]))]
    for src, idx in cases:
        n = len(idx)
        t = rng.random(n)
        t[rng.integers(0, max(n, 1), n // 10)] = 0.5           # ties in package time: first appearance decides
        rows = np.arange(n)
        _, first, inv = np.unique(np.stack([src, idx], axis=1), axis=0, return_index=True, return_inverse=True)
        order = np.lexsort((rows[first], t[rows[first]]))
        rank = np.empty(len(first), np.int64)
        rank[order] = np.arange(len(first))
        k, m = _set_rows(src, idx, t)
        assert m == len(first) and np.array_equal(k, rank[inv.reshape(-1)])


def test_a_tag_built_piece_by_piece_writes_the_same_bytes(tmp_path, monkeypatch):
    """localize builds a tag's input and its rows' output columns from its group a piece of
    apply's table at a time (TagInputs.build, TagRows). With pieces of 7 rows, and duplicated
    ranges whose first copy is in an earlier piece, it writes the bytes of a run with one piece
    per tag, and flags exactly the later copies of valid ranges as duplicate_range."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from uwbloc.io.building_experiment import BuildingOptions, write_building
    from uwbloc.pipeline import localize
    from uwbloc.pipeline.base import load_stages, run_stage

    load_stages()
    e = tmp_path / "bd"
    write_building(e, BuildingOptions(seed=6, tags=2, hours=60 / 3600))
    for stage in ("ingest", "stamp", "trim", "apply"):
        run_stage(e, stage, quiet=True)
    f = e / "artifacts/apply/ranges.parquet"
    tab = pq.read_table(f)
    n = tab.num_rows
    # every 13th row again right after itself, every 29th again 5 rows later (mostly in its set)
    order = []
    again: dict[int, list[int]] = {}
    for r in range(n):
        if r % 29 == 0 and r + 5 < n:
            again.setdefault(r + 5, []).append(r)
        order.append(r)
        if r % 13 == 0:
            order.append(r)
        order += again.pop(r, [])
    tab = tab.take(pa.array(order))
    pq.write_table(tab, f)
    valid = np.asarray(tab.column("valid").to_numpy(zero_copy_only=False), bool)
    d = np.asarray(tab.column("distance_m").to_numpy(zero_copy_only=False), float)
    cells = list(zip(tab.column("tag").to_pylist(), tab.column("set_index").to_pylist(), tab.column("node").to_pylist()))
    first: set = set()
    later = 0
    for c, ok in zip(cells, valid & np.isfinite(d)):
        if ok:
            later += c in first
            first.add(c)
    assert later > 50
    run_stage(e, "localize", force=True, quiet=True)
    want = _localize_bytes(e)
    used = pq.read_table(e / "artifacts/localize/ranges_used.parquet")
    assert used.num_rows == len(order)
    assert used.column("reason").to_pylist().count("duplicate_range") == later
    monkeypatch.setattr(localize, "PIECE_ROWS", 7)
    batches = []
    read = localize.Spill.batches

    def counted(self, i, columns=None):
        for b in read(self, i, columns):
            batches.append(b.num_rows)
            yield b
    monkeypatch.setattr(localize.Spill, "batches", counted)
    run_stage(e, "localize", force=True, quiet=True)
    assert len(batches) > 100 and max(batches) <= 7
    got = _localize_bytes(e)
    assert [k for k in want if got[k] != want[k]] == [] and got.keys() == want.keys()
    assert not (e / "artifacts/localize/.parts").exists()


def test_the_next_tags_set_up_runs_ahead_in_threads_with_the_same_bytes(tmp_path, monkeypatch):
    """localize sets the next tags' noise up in threads while it estimates the current tag
    (localize._set_up_ahead, the numba kernels releasing the GIL). Every tag's set-up then runs
    in those threads, within the budget of (sets x anchors) waiting, a tag over it in the
    stage's own thread; the artifacts are byte-identical to the one-tag-after-the-other run's
    (SETUP_AHEAD_CELLS = 0: no tag ahead), and a set-up that fails in a thread fails the stage
    with its own error."""
    import threading

    from uwbloc.io.building_experiment import BuildingOptions, write_building
    from uwbloc.pipeline import localize
    from uwbloc.pipeline.base import load_stages, run_stage

    load_stages()
    e = tmp_path / "bd"
    write_building(e, BuildingOptions(seed=6, tags=4, hours=40 / 3600))
    for stage in ("ingest", "stamp", "trim", "apply"):
        run_stage(e, stage, quiet=True)
    where: dict[str, tuple[str, int]] = {}
    setup = localize._setup

    def recorded(exp, p, inp):
        where[inp.tag] = (threading.current_thread().name, inp.n_sets * inp.n_anchors)
        return setup(exp, p, inp)

    monkeypatch.setattr(localize, "_setup", recorded)
    monkeypatch.setattr(localize, "_cores", lambda: 2)
    monkeypatch.setattr(localize, "SETUP_AHEAD_CELLS", 0)
    run_stage(e, "localize", force=True, quiet=True)
    assert len(where) == 4 and all(name == threading.main_thread().name for name, _ in where.values())
    want, cells = _localize_bytes(e), {t: c for t, (_, c) in where.items()}
    one = max(cells.values())
    # the budget: every tag ahead; room for one tag at a time; no room (each tag in its turn)
    for budget, ahead in ((1 << 22, set(cells)), (one, {t for t, c in cells.items() if c <= one}),
                          (one - 1, {t for t, c in cells.items() if c < one})):
        where.clear()
        monkeypatch.setattr(localize, "SETUP_AHEAD_CELLS", budget)
        run_stage(e, "localize", force=True, quiet=True)
        assert {t for t, (name, _) in where.items() if name.startswith("uwbloc-setup")} == ahead, where
        assert set(where) == set(cells)
        got = _localize_bytes(e)
        assert got.keys() == want.keys() and [k for k in want if got[k] != want[k]] == []

    failing = sorted(cells)[2]

    def broken(exp, p, inp):
        if inp.tag == failing:
            raise RuntimeError(f"set-up of {inp.tag} failed")
        return setup(exp, p, inp)

    monkeypatch.setattr(localize, "_setup", broken)
    monkeypatch.setattr(localize, "SETUP_AHEAD_CELLS", 1 << 22)
    with pytest.raises(RuntimeError, match=f"set-up of {failing} failed"):
        run_stage(e, "localize", force=True, quiet=True)
