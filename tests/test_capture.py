"""``uwbloc capture`` against the pty base-station emulator: nothing lost, every gap recorded,
ingest's parser and quarantine, the obtained rate read back within its binomial intervals."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from uwbloc.live.protocol import PRESETS, binomial_check, expected_obtained_rate

ROOT = Path(__file__).resolve().parent.parent

EXP = """[experiment]
name = "live-capture"
kind = "localization"
{anchors}
[[tags]]
id = "T1"
height = 1.0
"""


def make_experiment(folder: Path, raw: list[str] = ()) -> Path:
    from uwbloc.live.emulator import DEFAULT_ANCHORS

    a = "".join(f'\n[[anchors]]\nid = "0x{j + 1}"\nx = {p[0]}\ny = {p[1]}\nz = {p[2]}\n'
                for j, p in enumerate(DEFAULT_ANCHORS))
    folder.mkdir(parents=True, exist_ok=True)
    text = EXP.format(anchors=a) + "".join(f'\n[[raw]]\nfile = "{r}"\nformat = "uwbloc-serial"\n' for r in raw)
    (folder / "experiment.toml").write_text(text)
    return folder


def popen(*args) -> subprocess.Popen:
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.Popen([sys.executable, "-m", "uwbloc", *map(str, args)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def capture_run(tmp_path: Path, sets: int, unplugs: int, sig=signal.SIGTERM, extra=()):
    """Emulator and capture as two real CLI processes; returns (manifest, summary, capture folder)."""
    exp = make_experiment(tmp_path / "exp")
    link = tmp_path / "ttyEMU"
    man = tmp_path / "manifest.json"
    emu = popen("emulate", link, "--sets", sets, "--speed", 0, "--unplugs", unplugs, "--gap-s", 0.1,
                "--manifest", man, "--seed", 5)
    cap = popen("capture", link, exp, "--out", exp / "raw" / "cap", *extra)
    try:
        # generous guards (>= 600 s), not time limits: an emulator whose pty nobody reads any
        # more, or a capture that missed its signal, would otherwise hang CI for ever
        assert emu.wait(timeout=600) == 0, emu.communicate()
        # the emulator drained the port before every unplug and at the end: the capture has
        # read every byte; stop it the way a user does
        time.sleep(0.5)
        cap.send_signal(sig)
        out, err = cap.communicate(timeout=600)
        assert cap.returncode == 0, (out, err)
    finally:
        for p in (emu, cap):
            if p.poll() is None:
                p.kill()
    return json.loads(man.read_text()), json.loads((exp / "raw/cap/summary.json").read_text()), exp / "raw/cap"


def test_capture_cli_loses_nothing_over_unplugs_and_reads_back_the_obtained_rate(tmp_path, cli):
    man, s, folder = capture_run(tmp_path, 20000, 10)
    # count equality: every data line the emulator emitted is in the capture, once
    d_lines = sum(sum(1 for ln in (folder / p["file"]).open("rb") if ln.startswith(b"D,")) for p in s["parts"])
    assert man["data_lines"] == 20000 == d_lines == s["lines_accepted"]
    assert s["status"] == "complete" and s["lines_rejected"] == 0
    assert s["lines_total"] == s["lines_accepted"] + s["lines_rejected"] + s["lines_skipped"]
    # every unplug is a gap, recorded as a comment line in the log (plus the emulator's exit)
    assert len(man["unplugs"]) == 10
    gaps = [g for g in s["gaps"] if not g.get("open_at_stop")]
    assert len(gaps) == 10 and all(g["duration_s"] >= 0.1 for g in gaps)
    text = b"".join((folder / p["file"]).read_bytes() for p in s["parts"])
    assert text.count(b"\n#gap start=") == len(s["gaps"])
    assert s["connections"] == 11
    q = pq.read_table(folder / "quarantine.parquet")
    assert q.num_rows == 0 and set(q.column_names) >= {"source", "line", "raw", "reason"}

    # the captured log is an ordinary raw log: ingest reads it, and the hardware statistics of
    # the report (thesis 4.3) give P(n) inside the binomial intervals of the emulator's model
    exp = folder.parent.parent
    make_experiment(exp, [t["file"] for t in s["raw_tables"]])
    cli("ingest", exp, "-q")
    ing = json.loads((exp / "artifacts/ingest/summary.json").read_text())
    assert ing["lines_accepted"] == 20000 and ing["sets"] == 20000
    from uwbloc.core import hwstats
    from uwbloc.report.sections.hardware import streams

    st = streams(pq.read_table(exp / "artifacts/ingest/ranges.parquet"))
    counts = np.bincount(st["valid"], minlength=6)
    chk = binomial_check(counts, np.asarray(man["expected_obtained_rate"]))
    assert chk["ok"], chk
    assert np.allclose(hwstats.obtained_rate(st["valid"], 5), counts / counts.sum())
    assert man["expected_obtained_rate"] == pytest.approx(expected_obtained_rate(PRESETS["thesis-after"]).tolist())


def test_capture_sigint_rotation_and_a_line_cut_by_the_unplug(tmp_path):
    """In-process Capture on a pty the test drives by hand: a line cut in half by the
    unplug is ended and quarantined on its own (not glued to the next one), parts rotate at
    the size limit and each is a valid log, SIGINT-like stop leaves a complete summary."""
    from uwbloc.io.serial_writer import format_d_record
    from uwbloc.live.capture import Capture
    from uwbloc.live.emulator import PtyPort

    exp = make_experiment(tmp_path / "exp")
    link = tmp_path / "tty"
    port = PtyPort(link)
    port.plug()
    cap = Capture(str(link), exp, rotate_bytes=4096, out_dir=exp / "raw/c2", reconnect_s=0.05, summary_s=0.2)
    th = threading.Thread(target=cap.run, daemon=True)
    th.start()
    assert port.wait_reader(settle_s=0.2)
    nodes = ["0x1", "0x2", "0x3", "0x4", "0x5"]
    lines = [format_d_record(0.5 * i, "T1", i + 1, nodes, [3000 + i, 4000, None, 5000, 6000]) for i in range(200)]
    port.write(b"".join(lines[:100]))
    port.write(lines[100][:17])            # half a line, then the cable is pulled
    assert port.drain(0.2)
    port.unplug()
    time.sleep(0.3)
    port.plug()
    assert port.wait_reader(settle_s=0.2)
    port.write(b"".join(lines[101:]) + b"#a device comment\n" + b"D,garbage\n")
    assert port.drain(0.2)
    # a running summary exists while capturing
    running = json.loads((exp / "raw/c2/summary.json").read_text())
    assert running["status"] == "running"
    cap.stop()
    th.join(600)   # a guard against a capture thread that missed the stop, not a time limit
    port.unplug()
    s = json.loads((exp / "raw/c2/summary.json").read_text())
    assert s["status"] == "complete"
    assert s["partial_lines_at_disconnect"] == 1
    assert s["lines_accepted"] == 199                       # 200 lines, one cut in half
    assert s["rejected_by_reason"] == {"bad_field_count": 1, "bad_value": 1}, s["rejected_by_reason"]
    assert s["lines_total"] == s["lines_accepted"] + s["lines_rejected"] + s["lines_skipped"]
    assert len(s["parts"]) > 3                                # 4 KiB parts
    for p in s["parts"]:
        head = (exp / "raw/c2" / p["file"]).open("rb").readline()
        assert head.startswith(b"#uwbloc-serial v1 capture=uwbloc part=")
    q = pq.read_table(exp / "raw/c2/quarantine.parquet").to_pylist()
    assert sorted(r["raw"] for r in q) == sorted([lines[100][:17], b"D,garbage"])
    assert len(s["gaps"]) == 1 and s["gaps"][0]["partial_line"]


def test_capture_needs_an_experiment(tmp_path, cli):
    p = cli("capture", tmp_path / "nope", tmp_path / "nope", check=False)
    assert p.returncode == 2 and "experiment.toml" in p.stderr


@pytest.mark.slow
def test_one_million_lines_ten_unplugs(tmp_path):
    """Issue 15's acceptance run: 1 M lines through the pty with 10 unplugs, 0 lost, every gap
    recorded, P(n) of the captured log inside the binomial intervals of the model."""
    t0 = time.monotonic()
    man, s, folder = capture_run(tmp_path, 1_000_000, 10)
    assert man["data_lines"] == 1_000_000 == s["lines_accepted"] and s["lines_rejected"] == 0
    assert len([g for g in s["gaps"] if not g.get("open_at_stop")]) == 10
    from uwbloc.io.formats.uwbloc_serial import parse

    counts = np.zeros(6, np.int64)
    for p in s["parts"]:
        r = parse(folder / p["file"], ["0x1", "0x2", "0x3", "0x4", "0x5"], ["T1"])
        si = np.asarray(r.columns["set_index"])
        v = np.asarray(r.columns["valid"], bool)
        counts += np.bincount(np.bincount(si, weights=v).astype(np.int64), minlength=6)
    chk = binomial_check(counts, np.asarray(man["expected_obtained_rate"]))
    assert chk["ok"], chk
    assert time.monotonic() - t0 < 120


def test_capture_cli_ctrl_c(tmp_path):
    """Ctrl-C (SIGINT) like SIGTERM: complete log, complete summary, the gaps in it."""
    man, s, folder = capture_run(tmp_path, 2000, 2, sig=signal.SIGINT)
    assert s["status"] == "complete" and s["lines_accepted"] == man["data_lines"] == 2000
    assert len([g for g in s["gaps"] if not g.get("open_at_stop")]) == 2
