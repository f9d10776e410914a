"""Two-way ranging from raw timestamps (issue 7): closed-form error behaviour of SS-, DS- and
SDS-TWR with drifting clocks, wrap-around, antenna delays, rejections, the simulator."""

from __future__ import annotations

import numpy as np
import pytest

from uwbloc.core import twr
from uwbloc.core.twr import C, DW1000_TICK_S as TICK, closed_form_tof, distances_from_timestamps
from uwbloc.core.twr_sim import simulate_exchanges

PPM = 1e-6


def _sim(d, *, ppm_a, ppm_b, r1_us, r2_us, seed=0, **kw):
    d = np.asarray(d, dtype=float)
    return simulate_exchanges(d, np.arange(d.size) * 0.01, ppm_anchor=ppm_a, ppm_tag=ppm_b,
                              reply1_s=r1_us * 1e-6, reply2_s=r2_us * 1e-6, rng=np.random.default_rng(seed), **kw)


def _tof(method, ex, **kw):
    dist, reason, tof = distances_from_timestamps(method, *ex.timestamps(), tick_s=TICK, return_tof=True, **kw)
    return dist, reason, tof


DIST = np.linspace(2.0, 60.0, 2000)


@pytest.mark.parametrize("ppm_a,ppm_b", [(10.0, -10.0), (-20.0, 5.0), (3.0, 3.0)])
@pytest.mark.parametrize("r1_us,r2_us", [(300.0, 300.0), (150.0, 2000.0), (5000.0, 400.0)])
@pytest.mark.parametrize("method", ["ss", "ds", "sds"])
def test_measured_tof_matches_closed_form(method, ppm_a, ppm_b, r1_us, r2_us):
    """Every exchange's ToF equals the exact closed form to within quantisation (< 1 tick):
    SS tau(1+eA) + r1(eA-eB)/2, DS 2tau(1+eA)(1+eB)/(2+eA+eB), SDS tau(1+(eA+eB)/2) + (r1-r2)(eA-eB)/4."""
    ex = _sim(DIST, ppm_a=ppm_a, ppm_b=ppm_b, r1_us=r1_us, r2_us=r2_us)
    dist, reason, tof = _tof(method, ex)
    cf = closed_form_tof(method, ex.tau_s, ex.reply1_true_s, ex.reply2_true_s, ppm_a * PPM, ppm_b * PPM)
    # the only rejections: ToF driven below zero by the drift, where the closed form says so
    assert [r for r in reason if r is not None] == [twr.NEGATIVE_TOF] * int((cf < 0).sum())
    resid_ticks = (tof - cf) / TICK
    assert np.abs(resid_ticks).max() < 1.0
    # the residual is quantisation: zero-mean, not a leftover of the clock model
    assert abs(resid_ticks.mean()) < 0.05


def test_ss_error_grows_with_reply_times_clock_offset():
    """SS-TWR's error ~ Reply * (eA - eB) / 2: linear in the reply time, sign of the offset."""
    errs = []
    replies = np.array([100.0, 500.0, 1000.0, 4000.0])
    for r in replies:
        ex = _sim(np.full(500, 10.0), ppm_a=15.0, ppm_b=-5.0, r1_us=r, r2_us=r)
        dist, _, _ = _tof("ss", ex)
        errs.append(np.mean(dist - 10.0))
    errs = np.array(errs)
    predicted = C * (replies * 1e-6 / (1 - 5 * PPM)) * (20 * PPM) / 2 + 10.0 * 15 * PPM
    np.testing.assert_allclose(errs, predicted, atol=0.003)   # 3 mm; 4 ms * 20 ppm / 2 * c = 12 m
    assert errs[-1] > 11.0 and np.all(np.diff(errs) > 0)
    # opposite offset: opposite sign
    ex = _sim(np.full(500, 10.0), ppm_a=-15.0, ppm_b=5.0, r1_us=1000.0, r2_us=1000.0)
    assert np.mean(_tof("ss", ex)[0] - 10.0) < -2.9


def test_ds_stays_near_zero_for_unequal_replies():
    """Asymmetric DS-TWR: residual tau*(eA+eB)/2 (sub-mm indoors), whatever the replies."""
    d = np.full(1000, 25.0)
    for r1, r2 in [(150.0, 3000.0), (3000.0, 150.0), (300.0, 300.0), (100.0, 10000.0)]:
        ex = _sim(d, ppm_a=20.0, ppm_b=20.0, r1_us=r1, r2_us=r2, noise_ticks=0.0)
        dist, reason, _ = _tof("ds", ex)
        assert all(r is None for r in reason)
        predicted = 25.0 * (2 * (1 + 20 * PPM) ** 2 / (2 + 40 * PPM) - 1)  # ~ 25 m * 20 ppm = 0.5 mm
        assert abs(np.mean(dist - 25.0) - predicted) < 5e-4
        assert np.abs(dist - 25.0).max() < 0.01  # 1 cm: quantisation only
    # SS on the same exchanges with 10 ms / 100 us replies is metres off
    ex = _sim(d, ppm_a=20.0, ppm_b=-20.0, r1_us=10000.0, r2_us=100.0)
    assert np.mean(_tof("ss", ex)[0] - 25.0) > 50.0
    assert abs(np.mean(_tof("ds", ex)[0] - 25.0)) < 0.005


def test_sds_exact_only_for_equal_replies():
    """SDS-TWR: error (r1 - r2)(eA - eB)/4 + tau(eA+eB)/2 -> zero for r1 == r2 only."""
    d = np.full(1000, 12.0)
    ex = _sim(d, ppm_a=10.0, ppm_b=-10.0, r1_us=400.0, r2_us=400.0)
    dist_eq, _, _ = _tof("sds", ex)
    # equal *device* replies differ in true time by r*(eA - eB): 400 us * 20 ppm, ~ 8 ns, / 4 * c?
    # no: true r1 = 400us/(1+eB), r2 = 400us/(1+eA) -> (r1 - r2)(eA-eB)/4 ~ 400us*(20ppm)^2/4: 0
    assert abs(np.mean(dist_eq - 12.0)) < 0.002
    for r1, r2 in [(200.0, 1200.0), (1200.0, 200.0), (300.0, 5000.0)]:
        ex = _sim(d, ppm_a=10.0, ppm_b=-10.0, r1_us=r1, r2_us=r2)
        dist, _, _ = _tof("sds", ex)
        predicted = C * (r1 - r2) * 1e-6 * (20 * PPM) / 4
        assert abs(np.mean(dist - 12.0) - predicted) < 0.003
        assert abs(predicted) > 1.0  # really not exact: metres


def test_wrap_around_gives_the_same_distances():
    d = np.linspace(3.0, 9.0, 200)
    period = float(1 << 40)
    kw = dict(ppm_anchor=5.0, ppm_tag=-7.0, reply1_s=800e-6, reply2_s=300e-6, rng=np.random.default_rng(2))
    # phases just below the 40-bit wrap: resp/final timestamps wrap to small values
    near = simulate_exchanges(d, 0.0, phase_anchor_ticks=period - 3e4, phase_tag_ticks=period - 5e4, **kw)
    far = simulate_exchanges(d, 0.0, phase_anchor_ticks=1e9 + 0.3, phase_tag_ticks=2e9 + 0.7, **kw)
    assert (near.resp_rx < near.poll_tx).all() and (near.final_rx < near.poll_rx).all()  # wrapped
    assert (near.poll_tx < (1 << 40)).all() and (near.poll_tx > (1 << 39)).all()
    for m in twr.METHODS:
        dn, rn, _ = _tof(m, near)
        df, rf, _ = _tof(m, far)
        assert all(r is None for r in rn)
        np.testing.assert_allclose(dn, df, atol=2 * TICK * C)
    # a smaller counter wraps too
    ex = _sim(d, ppm_a=0.0, ppm_b=0.0, r1_us=100.0, r2_us=100.0, wrap_bits=24)
    dist, reason = distances_from_timestamps("ds", *ex.timestamps(), tick_s=TICK, wrap_bits=24)
    assert ex.poll_tx.max() < (1 << 24)
    np.testing.assert_allclose(dist, d, atol=2 * TICK * C)


def test_antenna_delays_subtracted_as_the_dw1000_does():
    d = np.full(300, 7.0)
    delays = np.full(300, 16450.0)
    tag_delay = 120.0
    raw = _sim(d, ppm_a=2.0, ppm_b=-3.0, r1_us=300.0, r2_us=900.0,
               antenna_delay_anchor_ticks=delays, antenna_delay_tag_ticks=tag_delay)
    for m in twr.METHODS:
        uncomp, _, _ = _tof(m, raw, max_distance_m=1e6)
        assert np.mean(uncomp - 7.0) == pytest.approx((16450.0 + tag_delay) * TICK * C, rel=0.01)  # ~78 m
        comp, reason, tof = _tof(m, raw, antenna_delay_ticks=delays, tag_antenna_delay_ticks=tag_delay)
        assert all(r is None for r in reason)
        cf = closed_form_tof(m, raw.tau_s, raw.reply1_true_s, raw.reply2_true_s, 2 * PPM, -3 * PPM)
        assert np.abs(tof - cf).max() < 1.5 * TICK  # as if the antennas had no delay


def test_fit_antenna_delays_recovers_simulated_delays():
    rng = np.random.default_rng(5)
    true = {"0x1": 16440.0, "0x2": 16395.5, "0x3": 16510.2}
    nodes = np.repeat(list(true), 400)
    d = rng.uniform(3.0, 8.0, nodes.size)
    delay = np.array([true[n] for n in nodes])
    for method, r2_us in [("ss", 300.0), ("ds", 700.0), ("sds", 300.0), ("sds", 700.0)]:
        ex = _sim(d, ppm_a=8.0, ppm_b=-6.0, r1_us=300.0, r2_us=r2_us, noise_ticks=6.4,
                  antenna_delay_anchor_ticks=delay, seed=11)
        fit = twr.fit_antenna_delays(method, *ex.timestamps(), nodes, d, tick_s=TICK)
        assert set(fit) == set(true)
        # the fit absorbs each method's clock-drift bias (closed form minus true ToF):
        # SS r1*(eA-eB)/2 = 134 ticks, SDS with 300/700 us replies -89 ticks, DS ~0
        cf = closed_form_tof(method, ex.tau_s, ex.reply1_true_s, ex.reply2_true_s, 8 * PPM, -6 * PPM)
        for n, v in true.items():
            sel = nodes == n
            drift = np.mean(cf[sel] - ex.tau_s[sel]) / TICK
            assert fit[n]["n"] == 400
            assert fit[n]["std_err_ticks"] < 1.0
            assert abs(fit[n]["delay_ticks"] - (v + drift)) < 4 * fit[n]["std_err_ticks"] + 0.2, (method, n)
            if method == "ds" or (method == "sds" and r2_us == 300.0):
                assert abs(fit[n]["delay_ticks"] - v) < 3.0  # drift-free methods: the delay itself
        # the fitted delays make the distances right again
        dd = np.array([fit[n]["delay_ticks"] for n in nodes])
        dist, _ = distances_from_timestamps(method, *ex.timestamps(), tick_s=TICK, antenna_delay_ticks=dd)
        assert abs(np.mean(dist - d)) < 0.003


def _ts(*v):
    return [np.array([x], dtype=np.int64) for x in v]


GOOD = (1000, 500_000, 520_000, 21_700, 41_000, 541_700)  # ~ ToF 850 ticks ~ 4 m


def test_every_rejection_reason():
    dist, reason = distances_from_timestamps("ds", *_ts(*GOOD), tick_s=TICK)
    assert reason[0] is None and 3.0 < dist[0] < 5.0

    cases = [
        ("ds", (1000, -1, 520_000, 21_700, 41_000, 541_700), {}, twr.MISSING),
        ("ds", (1000, 500_000, 520_000, 21_700, 41_000, -1), {}, twr.MISSING),
        ("ds", (0, 500_000, 520_000, 21_700, 41_000, 541_700), {}, twr.ZERO),
        ("ds", (0, -1, 520_000, 21_700, 41_000, 541_700), {}, twr.MISSING),  # missing wins over zero
        ("ss", (1000, 500_000, 530_000, 21_700, -1, -1), {}, twr.REPLY_EXCEEDS_ROUND),  # reply1 > round1
        ("ds", (1000, 500_000, 520_000, 21_700, 100_000, 541_700), {}, twr.REPLY_EXCEEDS_ROUND),  # reply2 > round2
        ("ss", GOOD, {"antenna_delay_ticks": 2000.0}, twr.NEGATIVE_TOF),
        ("ds", GOOD, {"max_distance_m": 2.0}, twr.IMPLAUSIBLE),
    ]
    for method, ts, kw, expect in cases:
        dist, reason = distances_from_timestamps(method, *_ts(*ts), tick_s=TICK, **kw)
        assert reason[0] == expect, (method, ts, kw)
        if expect in (twr.MISSING, twr.ZERO):
            assert np.isnan(dist[0])
        else:
            assert np.isfinite(dist[0])
    # SS does not need the final message; DS and SDS do
    ts = (1000, 500_000, 520_000, 21_700, -1, -1)
    assert distances_from_timestamps("ss", *_ts(*ts), tick_s=TICK)[1][0] is None
    assert distances_from_timestamps("sds", *_ts(*ts), tick_s=TICK)[1][0] == twr.MISSING
    # (SDS and DS cannot go negative without delays: (R1-r1)+(R2-r2) >= 0, R1R2 >= r1r2);
    # a tag delay too large for the link does it
    dist, reason = distances_from_timestamps("sds", *_ts(*GOOD), tick_s=TICK, tag_antenna_delay_ticks=900.0)
    assert reason[0] == twr.NEGATIVE_TOF and dist[0] < 0
    assert set(twr.REASONS) == {c[3] for c in cases}


def test_reply_tolerance_keeps_healthy_short_range_exchanges():
    """With a 2 ms reply and 30 ppm between the clocks, Reply2 exceeds Round2 by 60 ns at 1 m:
    a healthy exchange, kept (DS-TWR is right), unless the tolerance is zero."""
    ex = _sim(np.full(50, 1.0), ppm_a=15.0, ppm_b=-15.0, r1_us=200.0, r2_us=2000.0)
    dist, reason, _ = _tof("ds", ex)
    assert all(r is None for r in reason) and np.abs(dist - 1.0).max() < 0.01
    _, strict, _ = _tof("ds", ex, reply_tolerance_ppm=0.0)
    assert all(r == twr.REPLY_EXCEEDS_ROUND for r in strict)


def test_mixed_methods_vectorised_equal_per_method():
    ex = _sim(DIST, ppm_a=4.0, ppm_b=-9.0, r1_us=300.0, r2_us=800.0, noise_ticks=5.0)
    methods = np.array(["ss", "ds", "sds"] * (DIST.size // 3) + ["ds"] * (DIST.size % 3), dtype=object)
    mixed, reason = distances_from_timestamps(methods, *ex.timestamps(), tick_s=TICK)
    for m in twr.METHODS:
        single, _ = distances_from_timestamps(m, *ex.timestamps(), tick_s=TICK)
        sel = methods == m
        np.testing.assert_array_equal(mixed[sel], single[sel])
    with pytest.raises(ValueError, match="unknown TWR method 'xx'"):
        distances_from_timestamps(np.array(["ss", "xx"] + ["ds"] * (DIST.size - 2)), *ex.timestamps(), tick_s=TICK)


def test_ds_long_replies_numerically_exact():
    """Replies of 0.5 s (3.2e10 ticks: products ~1e21 overflow int64 and lose float precision
    if formed directly) still give the closed form to a tick."""
    ex = _sim(np.full(100, 30.0), ppm_a=12.0, ppm_b=-3.0, r1_us=500_000.0, r2_us=200_000.0)
    dist, reason, tof = _tof("ds", ex)
    assert all(r is None for r in reason)
    cf = closed_form_tof("ds", ex.tau_s, ex.reply1_true_s, ex.reply2_true_s, 12e-6, -3e-6)
    assert np.abs(tof - cf).max() < 1.0 * TICK


def test_timestamp_noise_spread():
    """Gaussian timestamp noise s (ticks) gives SS a distance std of about s*c*tick (four
    timestamps, /2) and DS/SDS about the same; the mean stays on the closed form."""
    ex = _sim(np.full(20000, 10.0), ppm_a=0.0, ppm_b=0.0, r1_us=300.0, r2_us=300.0, noise_ticks=10.0)
    for m in twr.METHODS:
        dist, _, _ = _tof(m, ex)
        sd = np.std(dist)
        assert 0.8 * 10 * TICK * C < sd < 1.25 * 10 * TICK * C, (m, sd)
        assert abs(np.mean(dist) - 10.0) < 0.002


# --- the simulator through the real CLI and the real ingest ------------------------------

import json  # noqa: E402
import shutil  # noqa: E402
import tomllib  # noqa: E402

import pyarrow.parquet as pq  # noqa: E402

from uwbloc.config import load_experiment  # noqa: E402
from uwbloc.core.twr_sim import circle_path  # noqa: E402
from uwbloc.io.twr_experiment import write_twr_experiment  # noqa: E402
from uwbloc.pipeline.base import load_stages, run_stage  # noqa: E402
from uwbloc.report.sections.twr import method_rows, true_distances  # noqa: E402

from conftest import ROOT, run_cli_inprocess  # noqa: E402


def _stage(exp_dir, name):
    """In-process run of a real stage (the CLI path is covered by the round-trip test)."""
    load_stages()
    return run_stage(exp_dir, name, force=True, quiet=True)


def _read(exp_dir, name):
    return pq.read_table(exp_dir / "artifacts" / "ingest" / f"{name}.parquet")


def _strs(t, col):
    return [None if v is None else str(v) for v in t.column(col).to_pylist()]


def test_simulate_twr_round_trips_through_ingest(tmp_path, cli):
    exp = tmp_path / "loc"
    cli("simulate-twr", exp, "--seed", "4", "--sets", "60", "--p-missing", "0.05", "--p-zero", "0.05",
        "--antenna-delay-ticks", "16400", "--reply1-us", "250", "--reply2-us", "900")
    cli("ingest", exp)
    log = (exp / "raw" / "serial.log").read_bytes().decode().splitlines()
    recs = [l.split("*")[0].split(",") for l in log if l.startswith("T,")]
    assert len(recs) == 240
    tw = _read(exp, "twr")
    assert tw.num_rows == 240
    # the raw timestamps survive the round trip exactly ("-" -> null)
    names = ("poll_tx", "poll_rx", "resp_tx", "resp_rx", "final_tx", "final_rx")
    for j, nme in enumerate(names):
        assert tw.column(nme).to_pylist() == [None if r[8 + j] == "-" else int(r[8 + j]) for r in recs]
    reasons = _strs(tw, "reason")
    n_missing = sum(r[8:] == ["-"] * 6 for r in recs)
    n_zero = sum("0" in r[8:] for r in recs)
    assert n_missing > 0 and n_zero > 0
    assert reasons.count(twr.MISSING) == n_missing and reasons.count(twr.ZERO) == n_zero
    assert sum(r is None for r in reasons) == 240 - n_missing - n_zero
    assert set(_strs(tw, "method")) == {"ds"}
    # every valid distance against the truth (slot rule of the simulator), DS: ~3 cm noise
    cfg = tomllib.loads((exp / "experiment.toml").read_text())
    anchors = {a["id"]: np.array([a["x"], a["y"], a["z"]]) for a in cfg["anchors"]}
    t_pkg = np.array([float(r[1]) for r in recs])
    slot = np.array([int(r[4]) for r in recs])
    pos, _ = circle_path(t_pkg - (4 - slot + 1) * 0.030)
    d_true = np.linalg.norm(pos - np.array([anchors[r[6]] for r in recs]), axis=1)
    dist = tw.column("distance_m").to_numpy(zero_copy_only=False)
    ok = np.array([r is None for r in reasons])
    err = dist[ok] - d_true[ok]
    assert abs(err.mean()) < 0.01 and err.std() < 0.05 and np.abs(err).max() < 0.2
    # the report section's truth agrees with this independent computation
    e = load_experiment(exp)
    d_sec, _ = true_distances(e, tw, _read(exp, "ranges"))
    np.testing.assert_allclose(d_sec, d_true, atol=1e-4)
    # ranges table: one row per exchange, method named, same distances and validity
    rg = _read(exp, "ranges")
    assert rg.num_rows == 240 and set(_strs(rg, "method")) == {"ds-twr"}
    by_line = dict(zip(rg.column("line").to_pylist(), rg.column("distance_m").to_pylist()))
    for l, dd, r in zip(tw.column("line").to_pylist(), dist, reasons):
        if r is None:
            assert by_line[l] == pytest.approx(dd, abs=1e-9)
    assert _strs(rg, "reason").count(twr.MISSING) == n_missing
    # without the configured antenna delays the same log is ~77 m long
    raw_d, _ = distances_from_timestamps("ds", *[np.array([-1 if v is None else v for v in tw.column(n).to_pylist()])
                                                 for n in names], tick_s=TICK, max_distance_m=1e3)
    assert np.nanmedian(raw_d[ok] - d_true[ok]) > 70.0


def test_simulate_twr_is_deterministic(tmp_path, cli):
    cli("simulate-twr", tmp_path / "a", "--seed", "9", "--sets", "10", "--method", "sds")
    write_twr_experiment(tmp_path / "b", seed=9, n_sets=10, method="sds")  # the CLI adds nothing
    write_twr_experiment(tmp_path / "c", seed=10, n_sets=10, method="sds")
    for f in ("experiment.toml", "raw/serial.log", "truth.csv"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes()
    assert (tmp_path / "a" / "raw/serial.log").read_bytes() != (tmp_path / "c" / "raw/serial.log").read_bytes()
    p = cli("simulate-twr", tmp_path / "d", "--method", "xx", check=False)
    assert p.returncode == 2 and "method 'xx'" in p.stderr


def test_method_table_on_the_same_exchanges_matches_closed_forms(tmp_path, cli):
    """The report's table: SS off by Reply1*(eA-eB)/2, DS ~0, SDS (r1-r2)(eA-eB)/4, each
    measured on the same simulated exchanges and printed beside its closed form."""
    exp = tmp_path / "tab"
    write_twr_experiment(exp, seed=2, n_sets=150, ppm_tag=12.0, ppm_anchor=-8.0, reply1_us=300.0,
                         reply2_us=1500.0, noise_ticks=6.4)
    _stage(exp, "ingest")
    e = load_experiment(exp)
    tw = _read(exp, "twr")
    d, _ = true_distances(e, tw, _read(exp, "ranges"))
    rows = {r["method"]: r for r in method_rows(e, tw, d)}
    for m in twr.METHODS:
        r = rows[m]
        assert r["n"] == 600
        se = r["std_m"] / np.sqrt(r["n"])
        assert abs(r["bias_m"] - r["predicted_bias_m"]) < 4 * se + 1e-4, (m, r)
    assert rows["ss"]["predicted_bias_m"] == pytest.approx(C * 300e-6 * (-20e-6) / 2, rel=1e-3)  # -0.90 m
    assert rows["sds"]["predicted_bias_m"] == pytest.approx(C * (-1200e-6) * (-20e-6) / 4, rel=1e-3)  # +1.80 m
    assert abs(rows["ds"]["bias_m"]) < 0.005
    # an SS log has no final message: DS and SDS cannot use its exchanges
    ss = tmp_path / "ss"
    write_twr_experiment(ss, seed=2, n_sets=20, method="ss")
    _stage(ss, "ingest")
    tw = _read(ss, "twr")
    assert tw.column("final_tx").null_count == tw.num_rows
    e = load_experiment(ss)
    rows = {r["method"]: r for r in method_rows(e, tw, true_distances(e, tw, _read(ss, "ranges"))[0])}
    assert rows["ss"]["n"] == 80 and rows["ds"]["n"] == 0 and rows["sds"]["n"] == 0
    assert rows["ss"]["recorded"] == 80


def test_calibrate_fits_antenna_delays_and_ingest_applies_them(tmp_path, cli):
    cal = tmp_path / "cal"
    write_twr_experiment(cal, kind="calibration", seed=6, n_sets=40, antenna_delay_ticks=16400.0)
    for stage in ("ingest", "trim", "calibrate"):
        _stage(cal, stage)
    true = tomllib.loads((cal / "experiment.toml").read_text())["twr_simulation"]["antenna_delay_ticks"]
    fit = pq.read_table(cal / "artifacts" / "calibrate" / "antenna_delays.parquet").to_pylist()
    assert sorted(r["node"] for r in fit) == sorted(true)
    for r in fit:
        assert r["n"] == 200  # 5 poses x 40 sets
        assert abs(r["delay_ticks"] - true[r["node"]]) < 4 * r["std_err_ticks"] + 0.2
    import json

    summ = json.loads((cal / "artifacts" / "calibrate" / "summary.json").read_text())["antenna_delay"]
    line = summ["twr_config"]
    assert line.startswith("antenna_delay_ticks = {")
    # a localization run with the same devices (same seed: same delays), no delays in [twr]:
    loc = tmp_path / "loc"
    cli("simulate-twr", loc, "--seed", "6", "--sets", "40", "--antenna-delay-ticks", "16400", "--no-delays-in-config")
    cfg = (loc / "experiment.toml").read_text()
    assert "antenna_delay_ticks" not in cfg.split("[twr]")[1].split("[twr_simulation]")[0]
    _stage(loc, "ingest")
    e = load_experiment(loc)
    tw = _read(loc, "twr")
    d_true, _ = true_distances(e, tw, _read(loc, "ranges"))
    before = tw.column("distance_m").to_numpy(zero_copy_only=False) - d_true
    assert np.median(before) > 70.0
    # paste the calibrate stage's line into [twr] and ingest again
    (loc / "experiment.toml").write_text(cfg.replace("[twr]\n", "[twr]\n" + line + "\n", 1))
    cli("ingest", loc)  # the CLI picks the config change up (not fresh any more)
    tw = _read(loc, "twr")
    after = tw.column("distance_m").to_numpy(zero_copy_only=False) - d_true
    assert abs(np.mean(after)) < 0.005 and np.std(after) < 0.05


def test_ingest_takes_the_delays_a_calibration_experiment_fitted(tmp_path, cli):
    """[twr] antenna_delays_from = "../cal": ingest reads cal's antenna_delays.parquet (no
    pasting), the distances equal those with the same delays pasted by hand, an explicit
    antenna_delay_ticks entry overrides one node, the file is a real make dependency, and a
    missing calibration is a clear error."""
    cal = tmp_path / "cal"
    write_twr_experiment(cal, kind="calibration", seed=6, n_sets=40, antenna_delay_ticks=16400.0)
    loc = tmp_path / "loc"
    cli("simulate-twr", loc, "--seed", "6", "--sets", "40", "--antenna-delay-ticks", "16400", "--no-delays-in-config")
    cfg = (loc / "experiment.toml").read_text()
    (loc / "experiment.toml").write_text(cfg.replace("[twr]\n", '[twr]\nantenna_delays_from = "../cal"\n', 1))
    p = cli("ingest", loc, check=False)
    assert p.returncode != 0 and "antenna_delays_from" in p.stderr + p.stdout and "does not exist" in p.stderr + p.stdout
    assert "Traceback" not in p.stderr
    rules = cli("makerules", loc, cal).stdout
    dep_line = next(ln for ln in rules.splitlines() if ln.startswith(str(_rel_mk(loc / "artifacts" / "ingest" / "summary.json"))))
    assert _rel_mk(cal / "artifacts" / "calibrate" / "summary.json") in dep_line
    for stage in ("ingest", "trim", "calibrate"):
        _stage(cal, stage)
    # the later ingests in this process (run_cli_inprocess: the same main(); no process starts)
    run_cli_inprocess("ingest", loc)
    via_ref = _read(loc, "twr").column("distance_m").to_numpy(zero_copy_only=False)
    line = json.loads((cal / "artifacts" / "calibrate" / "summary.json").read_text())["antenna_delay"]["twr_config"]
    pasted = tmp_path / "pasted"
    shutil.copytree(loc, pasted, ignore=shutil.ignore_patterns("artifacts"))
    (pasted / "experiment.toml").write_text(cfg.replace("[twr]\n", "[twr]\n" + line + "\n", 1))
    run_cli_inprocess("ingest", pasted)
    by_hand = _read(pasted, "twr").column("distance_m").to_numpy(zero_copy_only=False)
    # the pasted line rounds to 0.1 tick (1.6 ps, 0.5 mm); the reference keeps full precision
    assert np.nanmax(np.abs(via_ref - by_hand)) < 1e-3
    e = load_experiment(loc)
    tw = _read(loc, "twr")
    d_true, _ = true_distances(e, tw, _read(loc, "ranges"))
    assert abs(np.nanmean(via_ref - d_true)) < 0.005
    # an explicit entry overrides that node only
    (loc / "experiment.toml").write_text(cfg.replace(
        "[twr]\n", '[twr]\nantenna_delays_from = "../cal"\nantenna_delay_ticks = { "0x1" = 0.0 }\n', 1))
    run_cli_inprocess("ingest", loc)
    tw2 = _read(loc, "twr")
    node = np.array(tw2.column("node").to_pylist(), dtype=object)
    d2 = tw2.column("distance_m").to_numpy(zero_copy_only=False)
    assert np.nanmedian(d2[node == "0x1"] - via_ref[node == "0x1"]) > 70.0
    assert np.allclose(d2[node != "0x1"], via_ref[node != "0x1"], equal_nan=True)


def _rel_mk(p):
    import os

    return os.path.relpath(p, ROOT)


def test_twr_config_errors_name_the_key(tmp_path):
    from uwbloc.errors import ConfigError

    exp = tmp_path / "bad"
    write_twr_experiment(exp, n_sets=3)
    cfg = (exp / "experiment.toml").read_text()
    (exp / "experiment.toml").write_text(cfg.replace('method = "ds"\ntick_s', 'method = "dss"\ntick_s', 1))
    with pytest.raises(ConfigError, match="twr.method"):
        _stage(exp, "ingest")
    (exp / "experiment.toml").write_text(cfg.replace("[twr]\n", '[twr]\nantenna_delay_ticks = { "0x9" = 1.0 }\n', 1))
    with pytest.raises(ConfigError, match="twr.antenna_delay_ticks.0x9"):
        _stage(exp, "ingest")
    (exp / "experiment.toml").write_text(cfg.replace("[twr]\n", "[twr]\ntick = 1.0\n", 1))
    with pytest.raises(ConfigError, match="twr.tick"):
        _stage(exp, "ingest")


def _render_section(exp_dir, formats=("png",)):
    """Render the report section with a real report-stage context (files really written);
    ``formats`` is ``[report] formats`` (PNG only by default, PDF and LaTeX on request)."""
    from uwbloc.pipeline.base import REGISTRY, StageContext
    from uwbloc.report.base import ReportContext
    from uwbloc.report.sections.twr import SECTION

    load_stages()
    e = load_experiment(exp_dir)
    assert SECTION.applies(e)
    ctx = StageContext(e, REGISTRY["report"], {"formats": list(formats)}, {"fingerprint": "test"}, quiet=True)
    rc = ReportContext(ctx, SECTION)
    SECTION.render(rc)
    return rc, e.stage_dir("report")


def _md_rows(md):
    return {r.split("|")[1].strip().split(" ")[0]: [c.strip() for c in r.split("|")[2:-1]]
            for r in md.splitlines() if r.startswith("| ") and "TWR" in r}


def test_report_section_writes_the_method_table(tmp_path):
    """The section's table (Markdown and LaTeX) and figure, with SS's bias where its closed
    form puts it; `uwbloc run` assembles it into index.md (checked on data/ by make all)."""
    exp = tmp_path / "rep"
    write_twr_experiment(exp, seed=1, n_sets=40)
    _stage(exp, "ingest")
    rc, rep = _render_section(exp, formats=("png", "pdf", "tex"))
    assert [b.kind for b in rc.blocks] == ["text", "table", "figure"]
    md = (rep / "tables" / "twr_methods.md").read_text()
    assert (rep / "tables" / "twr_methods.tex").read_text().count("\\\\") >= 4
    assert (rep / "figures" / "twr_methods.png").stat().st_size > 1000
    assert (rep / "figures" / "twr_methods.pdf").read_bytes().startswith(b"%PDF")
    rows = _md_rows(md)
    assert set(rows) == {"SS-TWR", "DS-TWR", "SDS-TWR"}
    recorded, n, bias, std = (float(x) for x in rows["SS-TWR"][:4])
    predicted = float(rows["SS-TWR"][-1])
    assert n == 160 and recorded == 0 and predicted == pytest.approx(-899.42, abs=0.01)
    assert abs(bias - predicted) < 4 * std / np.sqrt(n)
    assert float(rows["DS-TWR"][0]) == 160
    assert abs(float(rows["DS-TWR"][2])) < 4 * float(rows["DS-TWR"][3]) / np.sqrt(160)


def test_report_section_on_a_calibration_run_uses_the_fitted_delays(tmp_path):
    exp = tmp_path / "cal"
    write_twr_experiment(exp, kind="calibration", seed=5, n_sets=20, antenna_delay_ticks=16400.0,
                         reply1_us=300.0, reply2_us=1500.0)
    for stage in ("ingest", "trim", "calibrate"):
        _stage(exp, stage)
    rc, rep = _render_section(exp)
    raw = _md_rows((rep / "tables" / "twr_methods.md").read_text())
    fitted = _md_rows((rep / "tables" / "twr_methods_fitted.md").read_text())
    assert float(raw["DS-TWR"][2]) > 70_000  # mm: the uncompensated antenna delays
    assert abs(float(fitted["DS-TWR"][2])) < 0.5  # fitted on DS: absorbed exactly
    # SS and SDS keep their own drift bias relative to DS: closed forms -0.90 m, +1.80 m
    assert float(fitted["SS-TWR"][2]) == pytest.approx(float(fitted["SS-TWR"][-1]), abs=10.0)
    assert float(fitted["SDS-TWR"][2]) == pytest.approx(1798.78, abs=10.0)
    delays = (rep / "tables" / "twr_antenna_delays.md").read_text()
    assert delays.count("\n| 0x") == 4


def test_shipped_twr_experiments_regenerate(tmp_path):
    """data/sim-twr-ds and data/sim-twr-calibration are exactly what the documented commands
    write (docs/twr.md): same seed, same bytes."""
    from conftest import DATA

    common = dict(seed=7, reply1_us=300.0, reply2_us=1500.0, antenna_delay_ticks=16400.0)
    write_twr_experiment(tmp_path / "ds", n_sets=400, **common)
    write_twr_experiment(tmp_path / "cal", kind="calibration", n_sets=100, **common)
    for shipped, fresh in ((DATA / "sim-twr-ds", tmp_path / "ds"), (DATA / "sim-twr-calibration", tmp_path / "cal")):
        files = sorted(p.relative_to(fresh) for p in fresh.rglob("*") if p.is_file())
        assert files
        for f in files:
            assert (shipped / f).read_bytes() == (fresh / f).read_bytes(), f


def test_cfg_records_take_the_configured_method(tmp_path):
    from uwbloc.io.serial_writer import format_t_record

    exp = tmp_path / "cfg"
    write_twr_experiment(exp, seed=3, n_sets=20, reply1_us=300.0, reply2_us=1500.0)
    log = exp / "raw" / "serial.log"
    out = []
    for line in log.read_bytes().decode().splitlines(keepends=True):
        if line.startswith("T,"):
            f = line.split("*")[0].split(",")
            ts6 = [None if v == "-" else int(v) for v in f[8:]]
            line = format_t_record(f[1], f[2], int(f[3]), int(f[4]), int(f[5]), f[6], "cfg", ts6).decode()
        out.append(line)
    log.write_text("".join(out))
    cfg = (exp / "experiment.toml").read_text()
    (exp / "experiment.toml").write_text(cfg.replace('method = "ds"\ntick_s', 'method = "sds"\ntick_s', 1))
    _stage(exp, "ingest")
    tw, rg = _read(exp, "twr"), _read(exp, "ranges")
    assert set(_strs(tw, "method")) == {"sds"} and set(_strs(rg, "method")) == {"sds-twr"}
    e = load_experiment(exp)
    d, _ = true_distances(e, tw, rg)
    err = tw.column("distance_m").to_numpy(zero_copy_only=False) - d
    assert np.mean(err) == pytest.approx(C * (300e-6 - 1500e-6) * (-20e-6) / 4, abs=0.02)  # SDS: +1.8 m
