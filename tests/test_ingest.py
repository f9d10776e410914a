"""Ingest end to end through the real CLI: every bad-input class, line accounting, T records,
atomic writes under a kill, skip-when-fresh, deterministic bytes, config errors."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from conftest import ROOT, run_cli_inprocess
from uwbloc.core.twr import distances_from_timestamps
from uwbloc.io.mcap_io import read_messages
from uwbloc.io.serial_writer import checksum, format_d_record, format_t_record, header

NODES = ["0x1", "0x2", "0x3"]

EXP = """
[experiment]
name = "{name}"
kind = "localization"
[[tags]]
id = "T1"
[[anchors]]
id = "0x1"
x = 0.0
y = 0.0
[[anchors]]
id = "0x2"
x = 6.0
y = 0.0
[[anchors]]
id = "0x3"
x = 0.0
y = 6.0
[[raw]]
file = "{file}"
format = "{fmt}"
{extra}
"""


def make_exp(root: Path, data: bytes, name: str = "ing", fmt: str = "uwbloc-serial", extra: str = "",
             file: str = "log.txt") -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / file).write_bytes(data)
    (root / "experiment.toml").write_text(EXP.format(name=name, file=file, fmt=fmt, extra=extra))
    return root


def rec(body: str) -> bytes:
    return f"{body}*{checksum(body)}\n".encode()


def D(t, seq, mm, nodes=NODES, tag="T1", **kw) -> bytes:
    return format_d_record(t, tag, seq, nodes, mm, **kw)


# (line bytes, expected reason or None for accepted, or "skip:<kind>")
def bad_log() -> tuple[bytes, list]:
    L = [
        (header("T1"), "skip:header"),
        (b"#nodes=0x1,0x2,0x3\n", "skip:comment"),
        (D(1.0, 1, [1000, 2000, 3000]), None),
        (D(1.5, 2, [1100, None, 3100]), None),                                   # a missing distance
        (D(1.5, 2, [1100, None, 3100]), "duplicate_line"),
        (D(2.0, 3, [1000, 2000, 3000])[:-4] + b"*00\n", "bad_checksum"),
        (rec("D,2.5,T1,4,0x1=1000,0x7=2000,0x3=3000"), "unknown_node"),
        (rec("D,3.0,T1,5,0x1=-1000,0x2=2000,0x3=3000"), "negative_distance"),
        (rec("D,3.5,T1,6,0x1=1000,0x2=2000000,0x3=3000"), "absurd_distance"),   # 2 km > 500 m
        (D(0.5, 7, [1000, 2000, 3000]), "time_backwards"),
        (b"\x00\x07\x1b[2J noise\n", "garbage_bytes"),
        (b"D,4.0,T1,8,0x1=1\xe9\xff00\n", "invalid_utf8"),
        (rec("D,4.0,T1,8"), "bad_field_count"),
        (rec("D,4.0,T1,8,0x1=12a"), "bad_value"),
        (rec("Q,4.0,T1,8,0x1=1"), "unknown_record"),
        (rec("D,4.0,T1,8,0x1=1,0x1=2"), "duplicate_node"),
        (rec("D,4.0,T9,8,0x1=1"), "unknown_tag"),
        (b"\n", "skip:blank"),
        (D(4.0, 9, [1000, 2000, 3000]).replace(b"\n", b"\r\n"), None),          # CRLF is fine
        (D(5.0, 10, [1000, 2000, 3000], checksum=False), None),                  # checksum optional
        (b"#uwbloc-serial v1\n", "skip:header"),                                  # a restart of the capture
        (b"#uwbloc-serial v7\n", "header_unknown_version"),
        (D(6.0, 11, [1000, 2000, 3000])[:-9], "truncated_line"),                 # cut at end of file
    ]
    return b"".join(x for x, _ in L), L


def test_every_bad_input_class_is_quarantined(tmp_path, cli):
    data, L = bad_log()
    d = make_exp(tmp_path / "e", data)
    p = cli("ingest", d)
    assert "rejected" in p.stdout and "duplicate_line" in p.stdout      # the short table
    s = json.loads((d / "artifacts/ingest/summary.json").read_text())
    q = pq.read_table(d / "artifacts/ingest/quarantine.parquet").to_pylist()
    raw_lines = data.split(b"\n")
    expect_q = {i + 1: r for i, (_, r) in enumerate(L) if r and not r.startswith("skip:")}
    assert {row["line"]: row["reason"] for row in q} == expect_q
    for row in q:   # raw bytes exactly as in the file (without the LF)
        assert row["raw"] == raw_lines[row["line"] - 1]
        assert row["source"] == "log.txt" and row["detail"]
    accepted = [i + 1 for i, (_, r) in enumerate(L) if r is None]
    skipped = [r for _, r in L if r and r.startswith("skip:")]
    assert s["lines_total"] == len(L)
    assert s["lines_accepted"] == len(accepted)
    assert s["lines_rejected"] == len(expect_q)
    assert s["lines_skipped"] == len(skipped)
    assert s["lines_total"] == s["lines_accepted"] + s["lines_rejected"] + s["lines_skipped"]
    assert s["lines_skipped_by_kind"] == {"blank": 1, "comment": 1, "header": 2}
    assert s["rejected_by_reason"] == {r: list(expect_q.values()).count(r) for r in set(expect_q.values())}
    r = pq.read_table(d / "artifacts/ingest/ranges.parquet")
    assert sorted(set(r.column("line").to_pylist())) == accepted
    assert s["sets"] == len(accepted) and r.num_rows == 3 * len(accepted)
    assert r.column("set_index").to_pylist() == [i for i in range(len(accepted)) for _ in range(3)]
    miss = r.filter(r.column("valid").to_numpy(zero_copy_only=False) == False).to_pylist()  # noqa: E712
    assert [(m["line"], m["node"], m["reason"], m["slot"]) for m in miss] == [(4, "0x2", "missing", 2)]
    assert np.isnan(miss[0]["distance_m"])
    assert r.column("distance_m").to_pylist()[:3] == [1.0, 2.0, 3.0]
    assert set(r.column("method").to_pylist()) == {"reported"}
    # MCAP: one RangeSet per set, one Log per rejected line
    msgs = list(read_messages(d / "artifacts/ingest/ingest.mcap"))
    sets = [m for m in msgs if m[0] == "/ranges/T1"]
    logs = [m for m in msgs if m[0] == "/quarantine"]
    assert len(sets) == len(accepted) and len(logs) == len(expect_q)
    assert sets[1][3]["distance_m"] == [1.1, None, 3.1] and sets[1][3]["valid"] == [True, False, True]
    assert {m[1] for m in logs} == {"foxglove.Log"}
    assert sorted(m[3]["line"] for m in logs) == sorted(expect_q)


def test_header_missing_or_unknown_quarantines_every_line(tmp_path, cli):
    body = D(1.0, 1, [1, 2, 3]) + D(2.0, 2, [1, 2, 3])
    d1 = make_exp(tmp_path / "nohdr", body)
    cli("ingest", d1, "-q")
    q = pq.read_table(d1 / "artifacts/ingest/quarantine.parquet").to_pylist()
    assert [(x["line"], x["reason"]) for x in q] == [(1, "header_missing"), (2, "header_missing")]
    s = json.loads((d1 / "artifacts/ingest/summary.json").read_text())
    assert s["lines_accepted"] == 0 and s["sets"] == 0 and s["warnings"]
    d2 = make_exp(tmp_path / "v2", b"#uwbloc-serial v2\n" + body)
    run_cli_inprocess("ingest", d2, "-q")   # the second in this process (a process start saved)
    q = pq.read_table(d2 / "artifacts/ingest/quarantine.parquet").to_pylist()
    assert [x["reason"] for x in q] == ["header_unknown_version"] * 3


def _ds(tof_ticks: int, reply: int = 200_000) -> list[int]:
    poll_tx, poll_rx = 1_000_000, 55_000_000
    resp_tx = poll_rx + reply
    resp_rx = poll_tx + reply + 2 * tof_ticks
    final_tx = resp_rx + reply
    final_rx = resp_tx + reply + 2 * tof_ticks
    return [poll_tx, poll_rx, resp_tx, resp_rx, final_tx, final_rx]


def test_t_records_distances_from_timestamps(tmp_path, cli):
    tofs = [300, 640, 1000]
    lines = [header("T1")]
    for k, (node, tof) in enumerate(zip(NODES, tofs), start=1):
        lines.append(format_t_record(10.0 + 0.03 * k, "T1", 7, k, 3, node, "ds", _ds(tof)))
    # second set: node 0x2 missing its final timestamps (SS would not need them), node 0x3 "cfg"
    lines.append(format_t_record(11.0, "T1", 8, 1, 3, "0x1", "ss", _ds(500)[:4] + [None, None]))
    lines.append(format_t_record(11.0, "T1", 8, 2, 3, "0x2", "ds", _ds(500)[:4] + [None, None]))
    lines.append(format_t_record(11.0, "T1", 8, 3, 3, "0x3", "cfg", _ds(500)))
    lines.append(rec("T,11.5,T1,9,4,3,0x1,ds,1,2,3,4,5,6"))          # slot > n_slots
    d = make_exp(tmp_path / "t", b"".join(lines), extra='[twr]\nmethod = "sds"\n')
    cli("ingest", d, "-q")
    s = json.loads((d / "artifacts/ingest/summary.json").read_text())
    assert s["lines_accepted"] == 6 and s["rejected_by_reason"] == {"bad_value": 1} and s["sets"] == 2
    assert s["twr_exchanges"] == 6
    r = pq.read_table(d / "artifacts/ingest/ranges.parquet").to_pylist()
    assert [x["set_index"] for x in r] == [0, 0, 0, 1, 1, 1]
    assert [x["slot"] for x in r] == [1, 2, 3, 1, 2, 3] and {x["n_slots"] for x in r} == {3}
    assert [x["t_package"] for x in r][:3] == [10.09] * 3            # latest receive time of the set
    ts = np.array([_ds(t) for t in tofs], dtype=np.int64)
    want, _ = distances_from_timestamps("ds", *ts.T, tick_s=1 / (128 * 499.2e6))
    np.testing.assert_allclose([x["distance_m"] for x in r[:3]], want, rtol=0, atol=1e-12)
    assert [x["method"] for x in r] == ["ds-twr"] * 3 + ["ss-twr", "ds-twr", "sds-twr"]
    assert r[4]["valid"] is False and r[4]["reason"] == "twr_missing_timestamp"
    assert r[3]["valid"] and r[5]["valid"]
    tw = pq.read_table(d / "artifacts/ingest/twr.parquet").to_pylist()
    assert len(tw) == 6 and [x["line"] for x in tw] == [2, 3, 4, 5, 6, 7]
    assert tw[4]["final_tx"] is None and tw[0]["poll_tx"] == 1_000_000
    assert [x["set_index"] for x in tw] == [0, 0, 0, 1, 1, 1] and tw[5]["method"] == "sds"


def test_table43_csv_bad_rows(tmp_path, cli):
    data = (b"sample,time,dist1,dist2,dist3\n"
            b"1,0,1151,4742,5775\n"
            b"2,0.710,1122,NaN,5748\n"
            b"3,1.394,-1166,4811,NaN\n"
            b"4,1.988,1146,4886\n"
            b"5,0.5,1146,4886,5780\n"
            b"6,2.7,1146,abc,5780\n"
            b"7,3.2,1156,4816,5775")
    d = make_exp(tmp_path / "t43", data, fmt="table43-csv", file="t.csv")
    cli("ingest", d, "-q")
    q = pq.read_table(d / "artifacts/ingest/quarantine.parquet").to_pylist()
    assert [(x["line"], x["reason"]) for x in q] == [(4, "negative_distance"), (5, "bad_field_count"),
                                                     (6, "time_backwards"), (7, "bad_value")]
    r = pq.read_table(d / "artifacts/ingest/ranges.parquet")
    assert r.column("line").to_pylist() == [2] * 3 + [3] * 3 + [8] * 3    # no final LF: still complete
    assert r.column("valid").to_pylist()[3:6] == [True, False, True]
    d2 = make_exp(tmp_path / "t43b", b"a,b,c\n1,0,1\n", fmt="table43-csv", file="t.csv")
    run_cli_inprocess("ingest", d2, "-q")   # the second in this process (a process start saved)
    q = pq.read_table(d2 / "artifacts/ingest/quarantine.parquet").to_pylist()
    assert [x["reason"] for x in q] == ["header_missing", "header_missing"]


def test_config_errors_and_overrides(tmp_path, cli):
    body = header() + D(1.0, 1, [1000, 2000, 30000])
    d = make_exp(tmp_path / "c", body, extra="[ingest]\nmax_distance_m = -3\n")
    p = cli("ingest", d, check=False)
    assert p.returncode == 2
    assert "experiment.toml" in p.stderr and "ingest.max_distance_m" in p.stderr and "Traceback" not in p.stderr
    d = make_exp(tmp_path / "c2", body)
    # the rest in this process (run_cli_inprocess: the same main(), exit codes and messages)
    run_cli_inprocess("ingest", d, "-q", "--set", "max_distance_m=20")
    s = json.loads((d / "artifacts/ingest/summary.json").read_text())
    assert s["rejected_by_reason"] == {"absurd_distance": 1}
    p = run_cli_inprocess("ingest", tmp_path / "missing", check=False)
    assert p.returncode == 2 and "Traceback" not in p.stderr


def test_fresh_skip_and_deterministic_bytes(tmp_path, cli):
    data, _ = bad_log()
    a = make_exp(tmp_path / "a", data)
    b = make_exp(tmp_path / "b", data)
    # one process for both: the fingerprint includes a hash of uwbloc's source, which may
    # change between two processes while others edit the shared tree
    cli("ingest", a, b, "-q")
    for f in ("ranges.parquet", "quarantine.parquet", "ingest.mcap", "summary.json"):
        assert (a / "artifacts/ingest" / f).read_bytes() == (b / "artifacts/ingest" / f).read_bytes(), f
    before = (a / "artifacts/ingest/ranges.parquet").stat().st_mtime_ns
    s0 = json.loads((a / "artifacts/ingest/summary.json").read_text())
    p = cli("ingest", a)
    assert "(fresh, skipped)" in _flat(p.stdout)
    assert (a / "artifacts/ingest/ranges.parquet").stat().st_mtime_ns == before
    # the capture went on: the cut last line got its line end (now a bad value), one more set
    (a / "log.txt").write_bytes(data + b"\n" + D(9.0, 99, [1, 2, 3]))
    p = cli("ingest", a)
    assert "(fresh, skipped)" not in _flat(p.stdout)
    s = json.loads((a / "artifacts/ingest/summary.json").read_text())
    assert s["lines_total"] == s0["lines_total"] + 1
    assert s["lines_accepted"] == s0["lines_accepted"] + 1
    assert "truncated_line" not in s["rejected_by_reason"]
    assert s["rejected_by_reason"]["bad_value"] == s0["rejected_by_reason"]["bad_value"] + 1


def _flat(text: str) -> str:
    """Rich wraps the table title at the terminal width: compare without line breaks."""
    return " ".join(text.split())


def _big_log(n: int) -> bytes:
    rng = np.random.default_rng(5)
    mm = rng.integers(500, 9000, (n, 3))
    out = [header("T1", NODES)]
    out += [rec(f"D,{i * 0.5:.3f},T1,{i},0x1={a},0x2={b},0x3={c}") for i, (a, b, c) in enumerate(mm.tolist())]
    return b"".join(out)


def test_killed_run_leaves_old_or_new_and_resumes(tmp_path, cli):
    d = make_exp(tmp_path / "k", _big_log(50))
    cli("ingest", d, "-q")
    out = d / "artifacts/ingest"
    old = {f: (out / f).read_bytes() for f in ("ranges.parquet", "quarantine.parquet", "ingest.mcap", "summary.json")}
    (d / "log.txt").write_bytes(_big_log(60_000))
    env = dict(os.environ, MPLBACKEND="Agg")
    proc = subprocess.Popen([sys.executable, "-m", "uwbloc", "ingest", str(d), "-q"], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    seen_tmp = False
    deadline = time.time() + 600   # a guard against a hung ingest only: the loop ends when it exits
    while time.time() < deadline and proc.poll() is None:
        if any(p.name.startswith(".ingest.mcap.tmp-") for p in out.iterdir()):
            seen_tmp = True
            time.sleep(0.02)
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert seen_tmp, "the run finished before it could be killed mid-way"
    # every artifact is complete: the old summary (written last) and whole old-or-new files
    assert (out / "summary.json").read_bytes() == old["summary.json"]
    for f in ("ranges.parquet", "quarantine.parquet"):
        pq.read_table(out / f)          # a complete Parquet file (old or new)
    assert (out / "ingest.mcap").read_bytes() == old["ingest.mcap"]   # the MCAP was still being written
    # the next run redoes the stage (inputs changed), cleans the temporaries, and completes
    p = cli("ingest", d)
    assert "(fresh, skipped)" not in _flat(p.stdout)
    assert not [p for p in out.iterdir() if ".tmp-" in p.name]
    s = json.loads((out / "summary.json").read_text())
    assert s["lines_accepted"] == 60_000 and s["lines_total"] == 60_002
    assert "(fresh, skipped)" in _flat(cli("ingest", d).stdout)
