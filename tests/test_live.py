"""``uwbloc live``: the online filters against the offline ones and the truth, every line
accounted for, a real WebSocket client receiving the poses, the MCAP of the same messages."""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from uwbloc.io.formats.uwbloc_serial import parse_line
from uwbloc.live.emulator import DEFAULT_ANCHORS, protocol_lines
from uwbloc.live.online import ALGORITHMS, OnlineFilter, SetBuffer
from uwbloc.live.protocol import PRESETS

from test_capture import make_experiment

ROOT = Path(__file__).resolve().parent.parent
IDS = ["0x1", "0x2", "0x3", "0x4", "0x5"]


def _sets(n, seed, truth=None, preset="thesis-after"):
    for _, line in protocol_lines(PRESETS[preset], n, seed=seed, truth=truth):
        _, t, tag, seq, nodes, mm = parse_line(line[:-1])
        yield t, tag, nodes, mm


@pytest.mark.parametrize("alg", ALGORITHMS)
def test_online_equals_the_offline_filter(alg):
    """Step by step per set, the online filter reproduces the offline estimator run on the
    whole log (same kernels, same epochs, same initialisation) for every set."""
    from uwbloc.core.estimators.api import get_algorithm

    f = OnlineFilter(DEFAULT_ANCHORS, IDS, 0.05, 2, 1.0, 0.03, (alg,))
    buf = SetBuffer(IDS)
    on = {}
    for i, (t, tag, nodes, mm) in enumerate(_sets(800, seed=11, preset="thesis-before")):
        buf.add(t, nodes, mm)
        for e in f.process(tag, t, nodes, mm):
            on[i] = (e.pos[:2].copy(), e.innovation, e.status)
    res = get_algorithm(alg)(buf.estimator_input("T1", DEFAULT_ANCHORS, 0.05, 2, 1.0, 0.03), {})
    off = {int(k): res.pos[i, :2] for i, k in enumerate(res.set_row)}
    assert len(on) > 700 and set(on) == set(off)
    err = max(float(np.abs(on[k][0] - off[k]).max()) for k in on)
    assert err < 1e-9, err
    # the per-range innovations agree too, where the offline filter computed one
    k = max(on)
    inn_off = res.innovation[k]
    inn_on = np.array([np.nan if v is None else v for v in on[k][1]])
    fin = np.isfinite(inn_off)
    assert np.allclose(inn_on[fin], inn_off[fin], atol=1e-9)


def test_online_filter_tracks_the_truth():
    """On the emulator's walk (sigma 5 cm, thesis-after losses) the online pose error is at the
    level of the range noise, far below the walk's extent; the robust variant as good on clean data."""
    truth: list = []
    sets = list(_sets(1500, seed=2, truth=truth))
    t_host = np.concatenate([c[2] for c in truth])
    f = OnlineFilter(DEFAULT_ANCHORS, IDS, 0.05, 2, 1.0, 0.03)
    err = {a: [] for a in ALGORITHMS}
    from uwbloc.live.emulator import walk

    for (t, tag, nodes, mm), th in zip(sets, t_host):
        assert abs(t - round(th, 3)) < 1e-9
        true = walk(np.array([t]), seed=2)[0, :2]
        for e in f.process(tag, t, nodes, mm):
            err[e.algorithm].append(np.linalg.norm(e.pos[:2] - true))
    for a in ALGORITHMS:
        e = np.asarray(err[a][50:])
        rmse = float(np.sqrt(np.mean(e ** 2)))
        assert rmse < 0.15, (a, rmse)


def test_noise_switch_changes_the_filter():
    """set_noise (what the identification calls) changes the gain: a larger range sigma
    makes one update move the state less."""
    sets = list(_sets(40, seed=4))
    a = OnlineFilter(DEFAULT_ANCHORS, IDS, 0.05, 2, 1.0, 0.03, ("ekf-separated",))
    b = OnlineFilter(DEFAULT_ANCHORS, IDS, 0.05, 2, 1.0, 0.03, ("ekf-separated",))
    for s in sets[:20]:
        a.process(*s[1:2], s[0], *s[2:])
        b.process(*s[1:2], s[0], *s[2:])
    b.set_noise(np.full(5, 1.0), 0.5)
    pa = [a.process(s[1], s[0], s[2], s[3])[0].pos for s in sets[20:]]
    pb = [b.process(s[1], s[0], s[2], s[3])[0].pos for s in sets[20:]]
    assert not np.allclose(pa, pb)
    assert b.noise_source == "identified"


def _runner(exp, mcap=None, port=None, identify_after_s=None):
    from uwbloc.live.publish import Publisher
    from uwbloc.live.run import LiveRunner
    from uwbloc.live.setup import load

    pub = Publisher(port, mcap_path=mcap)
    return LiveRunner(load(exp), pub, identify_after_s=identify_after_s), pub


def test_every_line_is_accounted_for_and_the_mcap_has_the_messages(tmp_path):
    from uwbloc.io.mcap_io import read_messages
    from uwbloc.io.serial_writer import format_d_record, header
    from uwbloc.live.run import FileSource

    exp = make_experiment(tmp_path / "exp")
    good = [format_d_record(0.7 * i, "T1", i + 1, IDS, [4000 + i, 6900, 6200, 3300, 2400]) for i in range(30)]
    bad = [b"D,1.0,T1,1,0x1=100*00\n",                      # bad checksum
           format_d_record(99.0, "T1", 99, ["0x9"], [1000]),   # unknown node
           format_d_record(99.0, "T9", 99, IDS, [1] * 5),      # unknown tag (experiment lists T1)
           format_d_record(1.0, "T1", 99, IDS, [1] * 5),       # time goes backwards
           b"\xff\xfe\n", b"X,1\n"]
    log = tmp_path / "in.log"
    log.write_bytes(header("T1", IDS) + b"".join(good[:15]) + b"".join(bad) + b"".join(good[15:])
                    + good[-1] + b"D,50.0,T1,1")                 # a repeated line, a truncated last line
    mcap = tmp_path / "live.mcap"
    r, pub = _runner(exp, mcap)
    s = r.run(FileSource(log), threading.Event())
    pub.close()
    assert s["lines_total"] == 2 + 30 + len(bad) + 2
    assert s["lines_accepted"] == 30
    assert s["lines_total"] == s["lines_accepted"] + s["lines_rejected"] + s["lines_skipped"]
    assert s["rejected_by_reason"] == {"bad_checksum": 1, "unknown_node": 1, "unknown_tag": 1, "time_backwards": 1,
                                       "invalid_utf8": 1, "unknown_record": 1, "duplicate_line": 1,
                                       "truncated_line": 1}, s["rejected_by_reason"]
    msgs = list(read_messages(mcap))
    topics = {}
    for topic, schema, _, m in msgs:
        topics.setdefault((topic, schema), []).append(m)
    for a in ALGORITHMS:
        poses = topics[(f"/live/{a}/T1/pose", "foxglove.PoseInFrame")]
        assert len(poses) == 30 and all(set(p["pose"]["position"]) == {"x", "y", "z"} for p in poses)
        inn = topics[(f"/live/{a}/T1/innovation", "uwbloc.Innovation")]
        assert inn[-1]["nodes"] == IDS and len(inn[-1]["innovation_m"]) == 5
    assert len(topics[("/live/ranges/T1", "uwbloc.RangeSet")]) == 30
    assert len(topics[("/live/quarantine", "foxglove.Log")]) == 8
    assert ("/live/anchors", "foxglove.SceneUpdate") in topics
    # the JSON we build by hand is what the schemas describe
    from uwbloc.io.mcap_io import schema_for

    for (topic, schema), ms in topics.items():
        req = schema_for(schema).get("required", [])
        assert all(all(k in m for k in req) for m in ms), topic


def test_noise_identification_runs_when_the_estimators_have_it(tmp_path):
    """After identify_after_s of data the offline identification runs on the data so far;
    without it (older estimators) the configured values stay and the summary says so."""
    from uwbloc.io.serial_writer import header
    from uwbloc.live.run import FileSource

    exp = make_experiment(tmp_path / "exp")
    log = tmp_path / "in.log"
    log.write_bytes(header("T1", IDS) + b"".join(ln for _, ln in protocol_lines(PRESETS["thesis-after"], 120, seed=9)))
    r, pub = _runner(exp, identify_after_s=20.0)
    s = r.run(FileSource(log), threading.Event())
    pub.close()
    try:
        from uwbloc.core.estimators.noise import identify_noise  # noqa: F401
        have = True
    except ImportError:
        have = False
    n = s["noise_identification"]
    if have:
        assert n["status"] == "applied", n
        assert len(n["sigma_m"]) == 5 and n["accel_sigma"] > 0 and n["span_s"] >= 20.0
    else:
        assert n["status"] == "unavailable" and n["sigma_m"] == [0.1] * 5


async def _ws_poses(port: int, topic: str, n: int, timeout: float = 600.0, subscribed=None) -> list[dict]:
    from websockets.asyncio.client import connect

    out = []
    async with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"]) as ws:
        chans: dict[str, int] = {}
        deadline = time.monotonic() + timeout
        while topic not in chans:
            m = await asyncio.wait_for(ws.recv(), max(0.1, deadline - time.monotonic()))
            if isinstance(m, str):
                d = json.loads(m)
                if d["op"] == "advertise":
                    chans.update({c["topic"]: c["id"] for c in d["channels"]})
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": chans[topic]}]}))
        if subscribed is not None:
            subscribed.set()
        while len(out) < n:
            m = await asyncio.wait_for(ws.recv(), max(0.1, deadline - time.monotonic()))
            if isinstance(m, bytes) and m[0] == 1:
                sub, _ = struct.unpack_from("<IQ", m, 1)
                assert sub == 1
                out.append(json.loads(m[13:]))
    return out


def test_websocket_client_receives_live_poses_from_the_cli(tmp_path):
    """The real thing: `uwbloc live PORT` with a Foxglove server on a free loopback port (the
    configured tag's channels are advertised before any data), a websockets client
    subscribing to a pose channel, then `uwbloc emulate` on a pty at 20x real speed: the
    client receives poses near the emulator's walk."""
    exp = make_experiment(tmp_path / "exp")
    link = tmp_path / "tty"
    env = dict(os.environ, MPLBACKEND="Agg")
    live = subprocess.Popen([sys.executable, "-m", "uwbloc", "live", str(link), "-e", str(exp), "--port", "0",
                             "--summary", str(tmp_path / "s.json")], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    emu = None
    try:
        port = None
        # the waits of this test (600-900 s) are generous guards against a live server or client
        # that never stops, which would hang CI for ever; a slow run passes well inside them
        t_end = time.monotonic() + 600
        while port is None and time.monotonic() < t_end:
            line = live.stderr.readline()
            m = re.search(r"ws://127\.0\.0\.1:(\d+)", line)
            if m:
                port = int(m.group(1))
            elif not line and live.poll() is not None:
                break
        assert port, live.communicate()
        subscribed = threading.Event()
        box: dict = {}

        def client():
            try:
                box["poses"] = asyncio.run(_ws_poses(port, "/live/ekf-separated-robust/T1/pose", 30,
                                                     subscribed=subscribed))
            except BaseException as e:  # noqa: BLE001 - reported by the assertion below
                box["error"] = e

        th = threading.Thread(target=client, daemon=True)
        th.start()
        assert subscribed.wait(600), box
        emu = subprocess.Popen([sys.executable, "-m", "uwbloc", "emulate", str(link), "--sets", "300", "--speed",
                                "20", "--seed", "2"], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        th.join(900)
        assert "poses" in box, box
        poses = box["poses"]
        from uwbloc.live.emulator import walk

        xy = np.array([[p["pose"]["position"]["x"], p["pose"]["position"]["y"]] for p in poses])
        t = np.array([p["timestamp"]["sec"] + 1e-9 * p["timestamp"]["nsec"] for p in poses])
        assert np.all(np.diff(t) > 0)
        err = np.linalg.norm(xy[5:] - walk(t[5:], seed=2)[:, :2], axis=1)
        assert np.median(err) < 0.2, err
    finally:
        live.send_signal(signal.SIGTERM)
        try:
            live.communicate(timeout=600)
        finally:
            for p in (live, emu):
                if p is not None and p.poll() is None:
                    p.kill()
    s = json.loads((tmp_path / "s.json").read_text())
    # live was stopped while the emulator was still printing: at most the one line it was
    # in the middle of, ended by the stop and rejected by itself
    assert s["poses"] > 0 and s["lines_rejected"] <= 1, s["rejected_by_reason"]
    assert s["lines_total"] == s["lines_accepted"] + s["lines_rejected"] + s["lines_skipped"]
    assert s["latency_ms"]["n"] == s["lines_accepted"]


def test_follow_reads_what_is_appended(tmp_path):
    """FILE --follow: lines appended while live runs are localized as they come."""
    from uwbloc.io.serial_writer import header
    from uwbloc.live.run import FileSource

    exp = make_experiment(tmp_path / "exp")
    log = tmp_path / "grow.log"
    lines = [ln for _, ln in protocol_lines(PRESETS["thesis-after"], 60, seed=6)]
    log.write_bytes(header("T1", IDS) + b"".join(lines[:20]))
    r, pub = _runner(exp)
    stop = threading.Event()
    box: dict = {}
    th = threading.Thread(target=lambda: box.update(r.run(FileSource(log, follow=True), stop)), daemon=True)
    th.start()
    with open(log, "ab") as f:
        for ln in lines[20:]:
            f.write(ln)
            f.flush()
            time.sleep(0.005)
    t_end = time.monotonic() + 600   # a guard against a reader that never gets there, not a time limit
    while r.accepted < 60 and time.monotonic() < t_end:
        time.sleep(0.05)
    stop.set()
    th.join(600)
    pub.close()
    assert box["lines_accepted"] == 60 and box["poses"] >= 2 * 55


def test_live_on_a_port_that_goes_away(tmp_path):
    """Serial source: a line the unplug cuts in half is rejected by itself, the next
    connection's lines are localized, the disconnect is counted."""
    from uwbloc.live.emulator import PtyPort
    from uwbloc.live.run import SerialSource

    exp = make_experiment(tmp_path / "exp")
    lines = [ln for _, ln in protocol_lines(PRESETS["thesis-after"], 40, seed=8)]
    port = PtyPort(tmp_path / "tty")
    port.plug()
    r, pub = _runner(exp)
    stop = threading.Event()
    box: dict = {}
    th = threading.Thread(target=lambda: box.update(r.run(SerialSource(str(tmp_path / "tty")), stop)), daemon=True)
    th.start()
    assert port.wait_reader(settle_s=0.2)
    port.write(b"".join(lines[:20]) + lines[20][:25])
    assert port.drain(0.2)
    port.unplug()
    time.sleep(0.3)
    port.plug()
    assert port.wait_reader(settle_s=0.2)
    port.write(b"".join(lines[21:]))
    assert port.drain(0.2)
    t_end = time.monotonic() + 600   # a guard against a reader that never gets there, not a time limit
    while r.accepted < 39 and time.monotonic() < t_end:
        time.sleep(0.05)
    stop.set()
    th.join(600)
    port.unplug()
    pub.close()
    assert box["lines_accepted"] == 39 and box["lines_rejected"] == 1 and box["disconnects"] == 1
    assert box["lines_total"] == 40


def test_online_equals_the_offline_robust_filter_through_turns_and_reacquisitions():
    """A fast tag reflected at a 30 m room's walls, 8 anchors (simulate, seed 12041): the
    robust separated filter widens its prior at turns and re-acquires (kernels.set_start_nb,
    reacquire_nb, at a set's start and within one); online, set by set, it gives the offline
    estimator's positions (4 re-acquisitions here; 49 before the re-acquisition re-fitted and came
    before a set's weights)."""
    from uwbloc.core import simulate as sim
    from uwbloc.core.estimators.api import get_algorithm

    nodes = sim.node_ids(8)
    p = sim.SimParams(seed=12041, bias=False, nodes=nodes, area_m=30.0, boundary="reflect", n_points=600,
                      sigma_m={**sim.TABLE_5_4_SIGMA_M, **sim.default_sigmas(nodes)},
                      calib={**sim.TABLE_5_3, **sim.default_calib(nodes)})
    s = sim.simulate_localization(p)
    A = np.array([list(s.anchors[n]) for n in nodes], float)
    alg = "ekf-separated-robust"
    prm = {"accel_sigma": 0.07}
    f = OnlineFilter(A, list(nodes), 0.028, 2, None, p.slot_s, (alg,), params=prm)
    buf = SetBuffer(list(nodes))
    on = {}
    k0 = 9   # from a set where both start the same way (the offline start looks ahead; the online cannot)
    for i, t in enumerate(s.t_package[k0:]):
        mm = [int(round(v * 1000.0)) if np.isfinite(v) else -1 for v in s.d_meas[k0 + i]]
        buf.add(float(t), list(nodes), mm)
        for e in f.process("T1", float(t), list(nodes), mm):
            on[i] = e.pos[:2].copy()
    res = get_algorithm(alg)(buf.estimator_input("T1", A, 0.028, 2, None, p.slot_s), dict(prm))
    print("re-acquisitions", res.extras["gate_resets"])
    assert res.extras["gate_resets"] > 0
    off = {int(k): res.pos[i, :2] for i, k in enumerate(res.set_row)}
    assert len(on) > 550 and set(on) == set(off)
    err = max(float(np.abs(on[k] - off[k]).max()) for k in on)
    assert err < 1e-9, err
