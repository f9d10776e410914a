"""The chapter-4 protocol model and the pseudo-terminal base-station emulator (uwbloc.live)."""

from __future__ import annotations

import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from uwbloc.live import emulator as E
from uwbloc.live.protocol import (PRESETS, TABLE_4_4, TABLE_4_4_SETS, ProtocolParams, binomial_check,
                                  clopper_pearson, draw_sets, expected_obtained_rate, fit_failures)


def test_obtained_rate_without_storms_is_binomial():
    """No storms and no wake-up failures: every node is an independent Bernoulli(p_link)
    trial, so P(n) must be the binomial pmf (an independent closed form)."""
    from scipy.stats import binom

    p = ProtocolParams(p_link=0.8, p_storm=0.0, p_no_wake=0.0)
    assert np.allclose(expected_obtained_rate(p), binom.pmf(np.arange(6), 5, 0.8), atol=1e-12)
    # with wake-up failures: a point mass at 0 mixed in
    q = replace(p, p_no_wake=0.1)
    want = 0.9 * binom.pmf(np.arange(6), 5, 0.8)
    want[0] += 0.1
    assert np.allclose(expected_obtained_rate(q), want, atol=1e-12)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_draws_follow_the_exact_obtained_rate(name):
    """Monte Carlo sets of the protocol vs the dynamic programme: per-bin binomial test."""
    p = PRESETS[name]
    d = draw_sets(p, 20000, np.random.default_rng(7))
    counts = np.bincount(d.obtained.sum(axis=1), minlength=len(p.nodes) + 1)
    chk = binomial_check(counts, expected_obtained_rate(p))
    assert chk["ok"], chk
    # and a wrong model is detected: the same draws against a 5 % better link
    wrong = expected_obtained_rate(replace(p, p_link=tuple(min(1.0, x + 0.05) for x in p.links())))
    assert not binomial_check(counts, wrong)["ok"]


@pytest.mark.parametrize("row", ["before", "after"])
def test_presets_reproduce_table_4_4(row):
    """The presets' exact P(n) lies inside the 99 % Clopper-Pearson interval of each Table 4.4
    entry (99 sets before, 1106 after, thesis 4.3.1), and within 0.002 of it."""
    p = PRESETS[f"thesis-{row}"]
    e = expected_obtained_rate(p)
    tbl = np.asarray(TABLE_4_4[row])
    S = TABLE_4_4_SETS[row]
    lo, hi = clopper_pearson(np.round(tbl * S), S, 0.01)
    assert np.all((e >= lo) & (e <= hi)), (e, lo, hi)
    assert np.max(np.abs(e - tbl)) < 0.002, (e, tbl)


def test_fit_recovers_parameters_from_their_rates():
    """fit_failures on the exact rates of known parameters gives parameters with the same rates."""
    truth = replace(PRESETS["thesis-after"])
    target = expected_obtained_rate(truth)
    fitted = fit_failures(tuple(target), ProtocolParams())
    assert np.max(np.abs(expected_obtained_rate(fitted) - target)) < 1e-3


def test_sampling_intervals_follow_the_protocol_timing():
    """Intervals: never below the shortest cycle (all nodes in one exchange each, then the
    sleep, on the broadcast grid); the mean near Table 4.2's 0.6753 s after / 2.8276 s before."""
    for name, mean_thesis in (("thesis-after", 0.6753), ("thesis-before", 2.8276)):
        p = PRESETS[name]
        iv = np.diff(draw_sets(p, 20000, np.random.default_rng(3)).t_host)
        shortest = p.wake_s + len(p.nodes) * min(p.exchange_s, p.t2_s) + p.report_s + p.sleep_min_s
        assert iv.min() >= shortest - p.jitter_s - 1e-9
        assert abs(iv.mean() - mean_thesis) / mean_thesis < 0.05, (name, iv.mean())
    # a failure costs its RTC timeout: a dead link lengthens the set by about T2 or T3
    p = PRESETS["thesis-after"]
    dead = replace(p, p_link=(0.0,) + tuple(p.links()[1:]), p_storm=0.0)
    a = draw_sets(replace(p, p_storm=0.0), 5000, np.random.default_rng(1))
    b = draw_sets(dead, 5000, np.random.default_rng(1))
    assert np.nanmean(np.diff(b.t_host)) > np.nanmean(np.diff(a.t_host))
    assert not b.obtained[:, 0].any()


def test_format_lines_matches_the_serial_writer():
    from uwbloc.io.serial_writer import format_d_record

    t = np.array([0.0, 12.3456, 99999.5])
    mm = np.array([[1151, -1, 5775], [0, 12, -1], [-1, -1, -1]])
    got = E.format_lines(t, "T7", np.array([1, 2, 3]), ["0x1", "a.b", "N_3"], mm)
    want = [format_d_record(float(t[i]), "T7", i + 1, ["0x1", "a.b", "N_3"],
                            [None if v < 0 else int(v) for v in mm[i]]) for i in range(3)]
    assert got == want


def _reader(link, out: list, stop: threading.Event, events: list):
    """A plain pyserial reader that reconnects: what any terminal program would do."""
    import serial

    ser = None
    while not stop.is_set():
        if ser is None:
            try:
                ser = serial.Serial(str(link), 115200, timeout=0.05)
            except (serial.SerialException, OSError):
                time.sleep(0.02)
                continue
        try:
            b = ser.read(ser.in_waiting or 1)
        except serial.SerialException:
            events.append("disconnect")
            ser.close()
            ser = None
            continue
        if b:
            out.append(b)
    if ser is not None:
        ser.close()


def test_emulator_on_a_pty_with_unplugs(tmp_path):
    """Real pty, real pyserial reader: every data line arrives once, each unplug is seen by the
    reader as a disconnect, every connection starts with a header."""
    link = tmp_path / "port"
    lines = list(E.protocol_lines(PRESETS["thesis-after"], 3000, seed=1))
    emu = E.Emulator(link, speed=0, unplug_at=[1000, 2000], gap_s=0.1, manifest=tmp_path / "m.json",
                     nodes=list(PRESETS["thesis-after"].nodes))
    got: list = []
    events: list = []
    stop = threading.Event()
    th = threading.Thread(target=_reader, args=(link, got, stop, events), daemon=True)
    th.start()
    st = emu.run(iter(lines))
    time.sleep(0.3)
    stop.set()
    th.join(5)
    data = b"".join(got)
    recv = [ln for ln in data.split(b"\n") if ln.startswith(b"D,")]
    assert st["data_lines"] == 3000 and len(st["connections"]) == 3 and len(st["unplugs"]) == 2
    assert recv == [ln[:-1] for _, ln in lines]
    assert data.count(b"#uwbloc-serial v1 source=uwbloc-emulator") == 3
    assert events.count("disconnect") >= 2
    assert (tmp_path / "m.json").exists() and not link.exists()


def test_emulator_real_speed_paces_lines(tmp_path):
    """speed=1: lines come out at their host times (0.3 s of a 10 Hz tag: about 0.3 s)."""
    link = tmp_path / "port"
    src = list(E.multi_tag_lines(1, 10.0, n_lines=5))
    emu = E.Emulator(link, speed=1.0, settle_s=0.05)
    got: list = []
    stop = threading.Event()
    th = threading.Thread(target=_reader, args=(link, got, stop, []), daemon=True)
    th.start()
    t0 = time.monotonic()
    emu.run(iter(src))
    took = time.monotonic() - t0
    stop.set()
    th.join(5)
    assert b"".join(got).count(b"\nD,") == 5
    assert took >= 0.4 - 0.02   # 5 lines 0.1 s apart: the last one 0.4 s after the first


def test_t1_expiry_puts_late_nodes_back_to_sleep():
    """With a node RTC T1 shorter than the tag's way through the poll list, the late nodes
    have gone back to sleep: they never answer; the exact P(n) refuses such timing."""
    p = replace(PRESETS["thesis-after"], t1_s=0.05 + 2 * 0.030 + 1e-6, p_link=1.0, p_storm=0.0, p_no_wake=0.0)
    assert p.t1_can_expire()
    with pytest.raises(ValueError):
        expected_obtained_rate(p)
    d = draw_sets(p, 500, np.random.default_rng(0))
    # all links perfect: node k (0-based) is blinked at wake 50 ms + k x 30 ms: nodes 0-2 before
    # T1 (the third at 110 ms < T1), nodes 3-4 after it, asleep
    assert d.obtained[:, :3].all() and not d.obtained[:, 3:].any()
    assert not PRESETS["thesis-after"].t1_can_expire() and not PRESETS["thesis-before"].t1_can_expire()
