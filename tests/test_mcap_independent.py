"""Every MCAP a full ``uwbloc run`` writes, read by an independent implementation (issue 2 §7).

``tools/mcapcheck`` (Go, github.com/foxglove/mcap/go/mcap v1.7.4) is built once into
tests/.tmp/ and run on each ``artifacts/*/*.mcap`` of a simulated calibration + localization
pair. Its report (topics, schema names and encodings, counts, first/last log time, every
message decoded and checked against the schema's required top-level fields and types) is
compared with the Python ``mcap`` reader and with the stage's Parquet tables. Missing Go is a
failure with a clear message, not a skip: CI has it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from conftest import ROOT, run_cli
from uwbloc import __version__
from uwbloc.io.mcap_io import read_messages, to_ns

TOOL_SRC = ROOT / "tools" / "mcapcheck"
BIN_DIR = ROOT / "tests" / ".tmp" / "mcapcheck"


@pytest.fixture(scope="session")
def mcapcheck() -> Path:
    go = shutil.which("go") or next((p for p in ("/usr/local/go/bin/go", "/usr/lib/go/bin/go") if os.path.exists(p)), None)
    if go is None:
        pytest.fail("the Go toolchain (`go`) is not on PATH: tests/test_mcap_independent.py builds tools/mcapcheck "
                    "with it to read our MCAP files independently (install Go >= 1.21; CI has it)")
    exe = BIN_DIR / "mcapcheck"
    srcs = [TOOL_SRC / n for n in ("main.go", "go.mod", "go.sum")]
    if not exe.exists() or exe.stat().st_mtime < max(s.stat().st_mtime for s in srcs):
        BIN_DIR.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, GOFLAGS="-mod=mod -buildvcs=false")
        p = subprocess.run([go, "build", "-o", str(exe), "."], cwd=TOOL_SRC, env=env, capture_output=True, text=True)
        if p.returncode != 0:
            pytest.fail(f"go build tools/mcapcheck failed:\n{p.stderr[-3000:]}")
    return exe


def check(exe: Path, path: Path, dump: bool = True) -> tuple[int, dict]:
    p = subprocess.run([str(exe), *(["-dump"] if dump else []), str(path)], capture_output=True, text=True)
    try:
        return p.returncode, json.loads(p.stdout)
    except json.JSONDecodeError:
        raise AssertionError(f"mcapcheck printed no JSON for {path} (exit {p.returncode}): {p.stderr[-2000:]}")


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    base = tmp_path_factory.mktemp("mcap-e2e")
    run_cli("simulate", base / "cal", "--seed", "21", "--calibration")
    run_cli("simulate", base / "loc", "--seed", "22", "--points", "150", "--nlos-rate", "0.05",
            "--calibration-ref", "../cal")
    # one corrupt line, so the quarantine channel has something in it
    log = base / "loc" / "raw" / "T1.log"
    log.write_bytes(log.read_bytes() + b"D,999.000,T1,garbage\n")
    proc = run_cli("run", base, check=False)
    mcaps = sorted(base.glob("*/artifacts/*/*.mcap"))
    return base, proc, mcaps


def test_uwbloc_run_succeeds(pipeline):
    _, proc, _ = pipeline
    assert proc.returncode == 0, f"uwbloc run exited {proc.returncode}:\n{proc.stderr[-3000:]}"


def test_every_mcap_reads_identically_in_go_and_python(pipeline, mcapcheck):
    base, _, mcaps = pipeline
    stages = {(p.parts[-4], p.parts[-2]) for p in mcaps}
    assert ("loc", "ingest") in stages and ("cal", "ingest") in stages, f"no ingest MCAP among {sorted(stages)}"
    for path in mcaps:
        code, rep = check(mcapcheck, path)
        assert code == 0 and rep["ok"], f"{path}: {rep['errors']}"
        assert rep["metadata"]["uwbloc"]["stage"] == path.parts[-2]
        # the header names the writer library (the Foxglove SDK's Rust writer); uwbloc's own
        # version is in the metadata record
        assert rep["statistics"]["chunk_count"] >= 1 and "mcap-rust" in rep["library"]
        assert rep["metadata"]["uwbloc"]["uwbloc_version"] == __version__

        py = defaultdict(list)
        schemas = {}
        for topic, schema, t_ns, msg in read_messages(path):
            py[topic].append((t_ns, msg))
            schemas[topic] = schema
        chans = {c["topic"]: c for c in rep["channels"]}
        assert set(chans) == set(py), path
        for topic, c in chans.items():
            assert c["schema_name"] == schemas[topic] and c["schema_encoding"] == "jsonschema"
            assert c["message_encoding"] == "json"
            assert c["count"] == c["stats_count"] == c["linear_count"] == len(py[topic]) > 0
            assert c["decoded"] == c["count"] and c["invalid"] == 0
            times = [t for t, _ in py[topic]]
            assert c["first_log_time"] == min(times) and c["last_log_time"] == max(times)
            assert c["sequence_ok"], f"{path} {topic}: sequence numbers not n, n + 1, ... from 0 or 1"
            assert c["timestamp_differs"] == 0, f"{path} {topic}: message timestamp != log time"
        assert rep["statistics"]["message_count"] == sum(map(len, py.values()))
        go_msgs = defaultdict(list)
        for m in rep["messages"]:
            go_msgs[m["topic"]].append((m["log_time"], m["data"]))
        for topic in py:
            assert sorted(go_msgs[topic], key=_key) == sorted(py[topic], key=_key), f"{path} {topic}: content differs"


def _key(tm):
    return tm[0], json.dumps(tm[1], sort_keys=True)


def test_ingest_mcap_matches_its_tables(pipeline, mcapcheck):
    base, _, _ = pipeline
    for exp in ("cal", "loc"):
        d = base / exp / "artifacts" / "ingest"
        ranges = pq.read_table(d / "ranges.parquet").to_pydict()
        quarantine = pq.read_table(d / "quarantine.parquet")
        _, rep = check(mcapcheck, d / "ingest.mcap")
        sets = [m["data"] for m in rep["messages"] if m["topic"].startswith("/ranges/")]
        times = [m["log_time"] for m in rep["messages"] if m["topic"].startswith("/ranges/")]
        assert sum(len(s["nodes"]) for s in sets) == len(ranges["node"])
        flat_d = [v for s in sets for v in s["distance_m"]]
        flat_n = [v for s in sets for v in s["nodes"]]
        flat_v = [v for s in sets for v in s["valid"]]
        want_d = [None if v is None or not np.isfinite(v) else v for v in ranges["distance_m"]]
        assert flat_n == ranges["node"] and flat_v == ranges["valid"]
        assert np.allclose(np.array(flat_d, dtype=float), np.array(want_d, dtype=float), equal_nan=True)
        first_rows = np.flatnonzero(np.r_[True, np.diff(np.asarray(ranges["set_index"])) != 0])
        assert times == [to_ns(ranges["t_package"][i]) for i in first_rows]
        q = [m for m in rep["messages"] if m["topic"] == "/quarantine"]
        assert len(q) == quarantine.num_rows
        if exp == "loc":
            assert len(sets) == 150 and len(q) == 1 and q[0]["data"]["line"] == 153
            assert all(s["tag"] == "T1" for s in sets)
        else:
            assert len(sets) == 2500 and len(q) == 0


def test_localize_mcap_matches_the_trajectory(pipeline, mcapcheck):
    base, _, _ = pipeline
    d = base / "loc" / "artifacts" / "localize"
    if not (d / "localize.mcap").exists():
        pytest.fail(f"uwbloc run wrote no localize.mcap (stages present: "
                    f"{sorted(p.name for p in (base / 'loc' / 'artifacts').iterdir())})")
    traj = pq.read_table(d / "trajectory.parquet").to_pydict()
    _, rep = check(mcapcheck, d / "localize.mcap")
    poses = defaultdict(list)
    for m in rep["messages"]:
        if m["topic"].endswith("/pose"):
            poses[m["topic"]].append((m["log_time"], m["data"]["pose"]["position"]))
    keys = sorted(set(zip(traj["algorithm"], traj["tag"])))
    assert sorted(poses) == sorted(f"/localize/{a}/{t}/pose" for a, t in keys)
    for a, t in keys:
        rows = [i for i in range(len(traj["t"])) if traj["algorithm"][i] == a and traj["tag"][i] == t]
        got = poses[f"/localize/{a}/{t}/pose"]
        assert [g[0] for g in got] == [to_ns(traj["t"][i]) for i in rows]
        assert np.allclose([[g[1]["x"], g[1]["y"]] for g in got], [[traj["x"][i], traj["y"][i]] for i in rows],
                           equal_nan=True)


def test_mcapcheck_rejects_bad_files(mcapcheck, tmp_path):
    from uwbloc.io.mcap_io import Recording
    from uwbloc.schemas.foxglove import time_msg

    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    code, rep = check(mcapcheck, junk, dump=False)
    assert code == 2 and not rep["ok"] and rep["errors"]
    bad = tmp_path / "bad.mcap"
    with Recording(bad, stage="test") as rec:
        rec.write("/r", "uwbloc.Range", 5, {"timestamp": time_msg(5), "tag": "T1", "node": "0x1",
                                           "distance_m": 1.0, "valid": True})
        rec.write("/r", "uwbloc.Range", 6, {"timestamp": time_msg(6), "tag": "T1", "distance_m": 1.0, "valid": True})
        rec.write("/r", "uwbloc.Range", 7, {"timestamp": time_msg(7), "tag": "T1", "node": "0x1",
                                           "distance_m": "far", "valid": True})
    code, rep = check(mcapcheck, bad)
    c = rep["channels"][0]
    assert code == 1 and not rep["ok"] and c["count"] == 3 and c["decoded"] == 1 and c["invalid"] == 2
    assert any('"node" missing' in e for e in c["errors"]) and any('"distance_m"' in e for e in c["errors"])
    assert c["first_log_time"] == 5 and c["last_log_time"] == 7


def test_stamp_mcap_matches_its_table(pipeline, mcapcheck):
    base, _, _ = pipeline
    d = base / "loc" / "artifacts" / "stamp"
    if not (d / "stamp.mcap").exists():
        pytest.fail("uwbloc run wrote no stamp.mcap")
    st = pq.read_table(d / "ranges.parquet").to_pydict()
    _, rep = check(mcapcheck, d / "stamp.mcap")
    msgs = [m for m in rep["messages"] if m["topic"] == "/ranges/T1/node"]
    assert len(msgs) == len(st["node"]) == 150 * 4
    got = sorted((m["log_time"], m["data"]["node"], m["data"]["distance_m"], m["data"]["valid"]) for m in msgs)
    want = sorted((to_ns(t), n, None if v is None or not np.isfinite(v) else v, ok)
                  for t, n, v, ok in zip(st["t_node"], st["node"], st["distance_m"], st["valid"]))
    assert [g[:2] for g in got] == [w[:2] for w in want] and [g[3] for g in got] == [w[3] for w in want]
    assert np.allclose(np.array([g[2] for g in got], float), np.array([w[2] for w in want], float), equal_nan=True)


def test_score_mcap_matches_the_errors_table(pipeline, mcapcheck):
    base, _, _ = pipeline
    d = base / "loc" / "artifacts" / "score"
    if not (d / "score.mcap").exists():
        pytest.fail("uwbloc run wrote no score.mcap")
    err = pq.read_table(d / "errors.parquet").to_pydict()
    _, rep = check(mcapcheck, d / "score.mcap")
    by_topic = defaultdict(list)
    for m in rep["messages"]:
        if m["topic"].endswith("/error"):
            by_topic[m["topic"]].append((m["log_time"], m["data"]["error_m"]))
    keys = sorted(set(zip(err["algorithm"], err["tag"])))
    assert sorted(by_topic) == sorted(f"/score/{a}/{t}/error" for a, t in keys)
    for a, t in keys:
        rows = [i for i in range(len(err["t"])) if err["algorithm"][i] == a and err["tag"][i] == t]
        want = [(to_ns(err["t"][i]), err["error_m"][i]) for i in rows
                if err["error_m"][i] is not None and np.isfinite(err["error_m"][i])]
        got = sorted(by_topic[f"/score/{a}/{t}/error"])
        assert [g[0] for g in got] == [w[0] for w in sorted(want)]
        assert np.allclose([g[1] for g in got], [w[1] for w in sorted(want)])


def test_report_shows_the_simulation_set_up(pipeline):
    """The report's simulation section: parameters, and the drawn vs expected P(n) of Table 4.4."""
    base, _, _ = pipeline
    cal = (base / "cal" / "artifacts" / "report" / "tables" / "simulation.md").read_text()
    assert "500 samples per node" in cal and "0x5 23.83 mm" in cal and "| missing ranges | none |" in cal
    loc = base / "loc" / "artifacts" / "report" / "tables"
    assert "rate 0.05" in (loc / "simulation.md").read_text()
    rows = [ln for ln in (loc / "simulation_missing.md").read_text().splitlines() if ln.startswith("| expected")
            or ln.startswith("| simulated")]
    exp_p, got = ([float(v) for v in r.strip("|").split("|")[1:]] for r in rows)
    assert exp_p == pytest.approx([0.032, 0.038, 0.036, 0.318, 0.576, 0.842], abs=0.001)
    assert sum(got[:5]) == pytest.approx(1.0, abs=0.003) and abs(got[5] - 0.842) < 0.05
