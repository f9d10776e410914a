"""Live capture and online localization against the pty base-station emulator (issue 15).

1. **Latency** at 100 tags x 10 Hz: `uwbloc emulate --tags 100 --rate-hz 10 --speed 1` (a real
   process on a real pty) -> the live runner (serial port, both online filters, Foxglove
   WebSocket server on loopback with a websockets client subscribed to poses, MCAP off).
   Latency = from the read that brought a line's end to its last message handed to the
   server. Target: p99 <= 50 ms. Same run, baseline: the runner's throughput on the same
   lines from a file as fast as it goes (wall clock, and CPU time per line, which the
   other sessions' load inflates far less), against the 1 000 lines/s the latency run needs.
2. **Capture**: 1 M lines with 10 unplugs at full speed (`--speed 0`: the pty's flow
   control paces the emulator): lines lost (target 0) and lines/s; baseline in the same run:
   a bare pyserial reader that only counts lines (no files, no parsing), 200 k lines.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TAGS, RATE_HZ, SECONDS = 100, 10.0, 30
CAPTURE_LINES, BASE_LINES = 1_000_000, 200_000


def _popen(*args):
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.Popen([sys.executable, "-m", "uwbloc", *map(str, args)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_link(link: Path, proc, timeout=120):
    t_end = time.monotonic() + timeout
    while not link.is_symlink():
        if proc.poll() is not None or time.monotonic() > t_end:
            raise RuntimeError(f"emulator did not start: {proc.communicate()}")
        time.sleep(0.05)


def _experiment(folder: Path, tags: int) -> Path:
    from uwbloc.live.emulator import DEFAULT_ANCHORS

    a = "".join(f'\n[[anchors]]\nid = "0x{j + 1}"\nx = {p[0]}\ny = {p[1]}\nz = {p[2]}\n' for j, p in enumerate(DEFAULT_ANCHORS))
    t = "".join(f'\n[[tags]]\nid = "T{i + 1}"\nheight = 1.0\n' for i in range(tags))
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "experiment.toml").write_text(f'[experiment]\nname = "bench-live"\nkind = "localization"\n{a}{t}')
    return folder


async def _client(port: int, topics: list[str], stop: threading.Event, got: list, ready: threading.Event):
    import struct

    from websockets.asyncio.client import connect

    async with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], max_queue=None) as ws:
        chans: dict[str, int] = {}
        subscribed = set()
        while not stop.is_set():
            try:
                m = await asyncio.wait_for(ws.recv(), 0.5)
            except asyncio.TimeoutError:
                continue
            if isinstance(m, str):
                d = json.loads(m)
                if d["op"] == "advertise":
                    chans.update({c["topic"]: c["id"] for c in d["channels"]})
                    new = [t for t in topics if t in chans and t not in subscribed]
                    if new:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": i + 1 + len(subscribed), "channelId": chans[t]} for i, t in enumerate(new)]}))
                        subscribed.update(new)
                        if subscribed >= set(topics):
                            ready.set()
            elif m[0] == 1:
                struct.unpack_from("<IQ", m, 1)
                got.append(1)


def bench_latency(tmp: Path) -> list[dict]:
    from uwbloc.live.emulator import multi_tag_lines
    from uwbloc.live.publish import Publisher
    from uwbloc.live.run import FileSource, LiveRunner, SerialSource
    from uwbloc.live.setup import load

    exp = _experiment(tmp / "exp", TAGS)
    cfg = load(exp)
    n_lines = int(TAGS * RATE_HZ * SECONDS)
    # baseline: the same lines from a file, as fast as the runner goes (WebSocket server on, no client)
    log = tmp / "lines.log"
    with open(log, "wb") as f:
        f.write(b"#uwbloc-serial v1\n")
        for _, ln in multi_tag_lines(TAGS, RATE_HZ, n_lines=n_lines, seed=1):
            f.write(ln)
    pub = Publisher(0)
    r = LiveRunner(cfg, pub, identify_after_s=None)
    r.run(FileSource(log), threading.Event(), max_lines=2000)       # numba kernels loaded, filters started
    r = LiveRunner(cfg, pub, identify_after_s=None, keep_latency=False)
    t0, c0 = time.perf_counter(), time.process_time()
    r.run(FileSource(log), threading.Event())
    file_rate = r.lines / (time.perf_counter() - t0)
    cpu_us = (time.process_time() - c0) / r.lines * 1e6   # CPU time: what a shared machine's load does not inflate much
    load_before = os.getloadavg()[0]
    pub.close()

    link = tmp / "ttyLIVE"
    pub = Publisher(0)
    runner = LiveRunner(cfg, pub, identify_after_s=SECONDS / 2)   # advertises the tags' channels
    stop = threading.Event()
    got: list = []
    ready = threading.Event()
    topics = [f"/live/ekf-separated-robust/T{i + 1}/pose" for i in range(0, TAGS, 10)]
    cl = threading.Thread(target=lambda: asyncio.run(_client(pub.port, topics, stop, got, ready)), daemon=True)
    cl.start()
    ready.wait(120)
    emu = _popen("emulate", link, "--tags", TAGS, "--rate-hz", RATE_HZ, "--lines", n_lines, "--speed", 1, "--seed", 2)
    _wait_link(link, emu)
    src = SerialSource(str(link))
    done = threading.Event()

    def watch():
        emu.wait()
        time.sleep(1.0)
        done.set()

    threading.Thread(target=watch, daemon=True).start()
    s = runner.run(src, done)
    stop.set()
    cl.join(10)
    pub.close()
    lat = s["latency_ms"]
    return [
        {"name": f"live latency p99, {TAGS} tags x {RATE_HZ:g} Hz ({SECONDS} s on a pty, 2 online filters, WebSocket)",
         "value": lat["p99"], "unit": "ms", "target": "<= 50 ms", "met": lat["p99"] is not None and lat["p99"] <= 50.0,
         "p50_ms": lat["p50"], "max_ms": lat["max"], "lines": s["lines_accepted"], "poses": s["poses"],
         "client_messages": len(got), "client_expected": len(topics) * int(RATE_HZ * SECONDS),
         "noise_identification": s["noise_identification"].get("status"),
         "load_average_1min": os.getloadavg()[0]},
        {"name": "live throughput, same lines from a file as fast as possible", "value": file_rate, "unit": "lines/s",
         "baseline": TAGS * RATE_HZ, "ratio": file_rate / (TAGS * RATE_HZ),
         "target": f">= 1 (the {TAGS * RATE_HZ:g} lines/s of the latency run)", "met": file_rate >= TAGS * RATE_HZ,
         "load_average_1min": load_before, "cpu_us_per_line": cpu_us,
         "lines_per_cpu_second": 1e6 / cpu_us},
    ]


def _bare_reader(link: Path, stop: threading.Event, count: list):
    import serial

    ser = None
    n = 0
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
            ser.close()
            ser = None
            continue
        n += b.count(b"\nD,")
    count.append(n)


def bench_capture(tmp: Path) -> list[dict]:
    exp = _experiment(tmp / "cexp", 1)
    # baseline: a bare reader
    link = tmp / "ttyBASE"
    emu = _popen("emulate", link, "--sets", BASE_LINES, "--speed", 0, "--seed", 3)
    _wait_link(link, emu)
    stop = threading.Event()
    cnt: list = []
    th = threading.Thread(target=_bare_reader, args=(link, stop, cnt), daemon=True)
    t0 = time.perf_counter()
    th.start()
    emu.wait()
    t_base = time.perf_counter() - t0
    stop.set()
    th.join(10)
    base_rate = BASE_LINES / t_base
    # capture: 1 M lines, 10 unplugs
    link = tmp / "ttyCAP"
    man = tmp / "manifest.json"
    emu = _popen("emulate", link, "--sets", CAPTURE_LINES, "--speed", 0, "--unplugs", 10, "--gap-s", 0.1,
                 "--manifest", man, "--seed", 4)
    _wait_link(link, emu)
    t0 = time.perf_counter()
    cap = _popen("capture", link, exp, "--out", exp / "raw" / "cap", "-q")
    emu.wait()
    t_run = time.perf_counter() - t0
    time.sleep(0.5)
    cap.send_signal(signal.SIGTERM)
    cap.communicate(timeout=600)
    t_all = time.perf_counter() - t0
    m = json.loads(man.read_text())
    s = json.loads((exp / "raw/cap/summary.json").read_text())
    lost = m["data_lines"] - s["lines_accepted"]
    gaps = len([g for g in s["gaps"] if not g.get("open_at_stop")])
    rate = m["data_lines"] / t_run
    return [
        {"name": f"capture, {CAPTURE_LINES:,} lines with 10 unplugs (pty, full speed): lines lost", "value": lost,
         "unit": "lines", "target": "0 lost, 10 gaps recorded", "met": lost == 0 and gaps == 10 and s["lines_rejected"] == 0,
         "gaps_recorded": gaps, "seconds_until_emulator_done": t_run, "seconds_with_final_parse": t_all,
         "load_average_1min": os.getloadavg()[0]},
        {"name": "capture throughput (lines/s) vs a bare pyserial reader (counts only)", "value": rate,
         "unit": "lines/s", "baseline": base_rate, "ratio": rate / base_rate,
         "target": "keeps up with the port (the emulator is the bottleneck of both)"},
    ]


def run() -> list[dict]:
    with tempfile.TemporaryDirectory(prefix="bench-live-") as d:
        tmp = Path(d)
        return bench_latency(tmp) + bench_capture(tmp)


if __name__ == "__main__":
    for e in run():
        print(json.dumps(e))
