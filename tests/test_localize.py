"""The localize stage end to end through the real CLI on a simulated experiment."""

from __future__ import annotations

import json
import tomllib
from collections import Counter

import numpy as np
import pyarrow.parquet as pq
import pytest

from conftest import run_cli_inprocess
from uwbloc.io.mcap_io import read_messages


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    from conftest import run_cli

    d = tmp_path_factory.mktemp("loc") / "sim"
    run_cli("simulate", d, "--seed", "1", "--points", "200", "--no-bias")
    run_cli_inprocess("run", d, "--until", "apply", "-q")   # in this process: the tests run localize
    return d


def test_localize_cli_outputs(sim, cli):
    cli("localize", sim, "--algorithm", "ekf-normal", "--algorithm", "rts", "-q")
    art = sim / "artifacts" / "localize"
    summary = json.loads((art / "summary.json").read_text())
    assert summary["algorithms"] == ["ekf-normal", "rts"]
    traj = pq.read_table(art / "trajectory.parquet").to_pydict()
    algs = Counter(traj["algorithm"])
    assert set(algs) == {"ekf-normal", "rts"}
    assert 150 <= algs["ekf-normal"] <= 200 and algs["rts"] == algs["ekf-normal"]
    assert all(np.isfinite(traj["x"])) and all(v is not None and v > 0 for v in traj["cov_xx"])
    assert all(s for s, a in zip(traj["smoothed"], traj["algorithm"]) if a == "rts")
    # every input range row accounted for, once per algorithm
    applied = pq.read_table(sim / "artifacts" / "apply" / "ranges.parquet")
    used = pq.read_table(art / "ranges_used.parquet").to_pydict()
    assert len(used["algorithm"]) == 2 * applied.num_rows
    st = Counter(zip(used["algorithm"], used["status"]))
    n_valid = int(np.sum(applied.column("valid").to_numpy(zero_copy_only=False)))
    assert st[("ekf-normal", "used")] <= n_valid and st[("ekf-normal", "used")] > 0.95 * n_valid
    assert st[("ekf-normal", "missing")] == applied.num_rows - n_valid
    for s, r, u in zip(used["status"], used["reason"], used["used"]):
        assert (r is None) == (s == "used") == u
    # estimates close to the truth (2D, metres)
    truth = np.loadtxt(sim / "truth.csv", delimiter=",", skiprows=1)
    t = np.array(traj["t"])
    m = np.array(traj["algorithm"]) == "ekf-normal"
    ex = np.array(traj["x"])[m] - np.interp(t[m], truth[:, 0], truth[:, 1])
    ey = np.array(traj["y"])[m] - np.interp(t[m], truth[:, 0], truth[:, 2])
    assert np.sqrt(np.mean(ex**2 + ey**2)) < 0.2
    # the bound of each estimator kind for the simulated experiment; the noise identified
    assert 0 < summary["pcrlb_rmse_m"]["smoother/T1"] < summary["pcrlb_rmse_m"]["filter/T1"] < 0.1
    assert summary["noise"]["T1"]["identified"] == ["sigma", "accel"]
    assert summary["estimates"]["rts/T1"]["bound"] == "smoother"
    # tuning is off by default: the grid does not run (an empty table); asked for, it runs and applies
    assert pq.read_table(art / "tuning.parquet").num_rows == 0 and summary["tuning"] == {}
    # the next two in this process (run_cli_inprocess: the same main() and stage; no process starts)
    run_cli_inprocess("localize", sim, "--algorithm", "ekf-normal", "--set", 'tune="rmse"', "-q")
    tun = pq.read_table(art / "tuning.parquet").to_pydict()
    assert len(tun["q_factor"]) == 25 and sum(tun["best"]) == 1 and set(tun["criterion"]) == {"rmse"}
    s2 = json.loads((art / "summary.json").read_text())
    assert s2["tuning"]["T1"]["applied"] is True
    run_cli_inprocess("localize", sim, "--algorithm", "ekf-normal", "--algorithm", "rts", "-q")  # back to the defaults
    # MCAP: poses per estimate, one path, anchors, innovations
    topics = Counter()
    schemas = {}
    for topic, schema, _, msg in read_messages(art / "localize.mcap"):
        topics[topic] += 1
        schemas[topic] = schema
        if schema == "foxglove.PoseInFrame":
            assert msg["frame_id"] == "world" and set(msg["pose"]["position"]) == {"x", "y", "z"}
        if schema == "uwbloc.Innovation":
            assert msg["nodes"] == ["0x1", "0x2", "0x3", "0x4"] and len(msg["innovation_m"]) == 4
    assert topics["/localize/ekf-normal/T1/pose"] == algs["ekf-normal"]
    assert schemas["/localize/ekf-normal/T1/pose"] == "foxglove.PoseInFrame"
    assert schemas["/localize/rts/T1/path"] == "foxglove.PosesInFrame" and topics["/localize/rts/T1/path"] == 1
    assert schemas["/localize/anchors"] == "foxglove.SceneUpdate"
    assert topics["/localize/rts/T1/innovation"] == algs["rts"]


def test_localize_defaults_set_override_and_errors(sim, cli):
    p = cli("localize", sim, "--set", 'algorithms=["ekf-separated"]')
    assert "ekf-separated/T1" in p.stdout
    traj = pq.read_table(sim / "artifacts" / "localize" / "trajectory.parquet").to_pydict()
    assert set(traj["algorithm"]) == {"ekf-separated"}
    again = cli("localize", sim, "--set", 'algorithms=["ekf-separated"]')
    assert "fresh, skipped" in again.stdout
    bad = cli("localize", sim, "--algorithm", "nope", check=False)
    assert bad.returncode == 2 and "localize.algorithms" in bad.stderr and "ekf-normal" in bad.stderr
    # the other config errors in this process (the same main(), exit code and message; no process start)
    bad = run_cli_inprocess("localize", sim, "--set", 'algorithms=["ekf-separated", "ekf-separated"]',
                            check=False)  # rows twice
    assert bad.returncode == 2 and "localize.algorithms" in bad.stderr and "ekf-separated twice" in bad.stderr
    bad = run_cli_inprocess("localize", sim, "--set", "loss=\"cauchy\"", check=False)
    assert bad.returncode == 2 and "localize.loss" in bad.stderr
    run_cli_inprocess("localize", sim, "-q")  # no override: the experiment's [localize] algorithms (in this process)
    traj = pq.read_table(sim / "artifacts" / "localize" / "trajectory.parquet").to_pydict()
    configured = tomllib.loads((sim / "experiment.toml").read_text())["localize"]["algorithms"]
    assert set(configured) >= {"ekf-normal", "ekf-separated", "ekf-robust", "rts", "selfloc"}
    assert set(traj["algorithm"]) == set(configured)


def test_every_filter_on_a_real_recording(datasets, tmp_path, cli):
    """libRSF labyrinth (4 anchors, ranges round-robin, 30 s): every filter runs through the
    CLI on a real recording and follows the ground truth; the smoother beats its filter."""
    src = datasets / "librsf-labyrinth" / "Indoor_UWB_Input.txt"
    exp = tmp_path / "real-librsf"
    cli("import", "librsf", src, exp)
    run_cli_inprocess("run", exp, "--until", "apply", "-q")   # up to apply and the score in this process
    cli("localize", exp, "-a", "ekf-normal", "-a", "ekf-separated", "-a", "ekf-robust", "-a",
        "ekf-separated-robust", "-a", "rts", "-q")
    run_cli_inprocess("score", exp, "-q")
    scores = json.loads((exp / "artifacts" / "score" / "scores.json").read_text())
    for alg in ("ekf-normal", "ekf-separated", "ekf-robust", "ekf-separated-robust", "rts"):
        s = scores[f"{alg}/robot"]
        print(alg, s["rmse_m"], s["n"])
        assert s["n"] > 40 and s["rmse_m"] < 0.4  # 59 sets of ~4 ranges in 30 s
    assert scores["rts/robot"]["rmse_m"] < scores["ekf-separated-robust/robot"]["rmse_m"]
