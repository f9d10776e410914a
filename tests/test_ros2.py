"""Exports. ROS 2: ``uwbloc export ros2`` writes an MCAP (ros2 profile, CDR) that rosbags reads
back losslessly and on which ``evo_ape`` reproduces scores.json's RMSE. Foxglove: ``uwbloc
export foxglove`` writes one view MCAP (truth, estimates, anchors, growing paths, heading)."""

from __future__ import annotations

import json
import re
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from conftest import ROOT, run_cli, run_cli_inprocess

EVO_APE = ROOT / ".venv" / "bin" / "evo_ape"


def _set_toml(p: Path, pattern: str, repl: str) -> None:
    s = p.read_text()
    s2 = re.sub(pattern, repl, s, flags=re.M)
    assert s2 != s, pattern
    p.write_text(s2)


@pytest.fixture(scope="module")
def scored(tmp_path_factory) -> Path:
    """A small simulated experiment run to the score stage, with an estimated clock offset
    (the reference is interpolated truth, not truth samples) and a lever arm."""
    root = tmp_path_factory.mktemp("ros2") / "sim-ros2"
    run_cli("simulate", root, "--seed", "11", "--points", "120", "--no-bias")
    cfg = root / "experiment.toml"
    _set_toml(cfg, r"^algorithms = .*$", 'algorithms = ["ekf-normal", "rts"]')
    _set_toml(cfg, r"^clock_offset_s = .*$", 'clock_offset_s = "estimate"')
    _set_toml(cfg, r'^\[\[tags\]\]\nid = "T1"$', '[[tags]]\nid = "T1"\nlever_arm = [0.10, -0.05, 0.0]')
    # ingest through a real process, the later stages in this process (run_cli_inprocess: the same
    # main() and stages; five process starts saved), the exports under test through real processes
    for stage in ("ingest", "stamp", "trim", "apply", "localize", "score"):
        (run_cli if stage == "ingest" else run_cli_inprocess)(stage, root, "-q")
    run_cli("export", "ros2", root, "--path-updates", "7")
    run_cli("export", "foxglove", root, "--path-updates", "9", "--max-path-points", "40")
    return root


def _scores(root: Path) -> dict:
    return json.loads((root / "artifacts" / "score" / "scores.json").read_text())


def test_evo_ape_equals_our_rmse(scored, tmp_path):
    exp = scored / "artifacts" / "export"
    manifest = json.loads((exp / "ros2.json").read_text())
    scores = _scores(scored)
    assert set(manifest["evo_ape"]) == set(scores) == {"ekf-normal/T1", "rts/T1"}
    for key, spec in manifest["evo_ape"].items():
        res = tmp_path / f"{key.replace('/', '_')}.zip"
        cmd = [str(EVO_APE)] + spec["command"][1:] + ["--save_results", str(res), "--no_warnings"]
        p = subprocess.run(cmd, cwd=exp, capture_output=True, text=True)
        assert p.returncode == 0, p.stdout + p.stderr
        with zipfile.ZipFile(res) as z:
            stats = json.loads(z.read("stats.json"))
        assert abs(stats["rmse"] - scores[key]["rmse_m"]) < 1e-6, (key, stats["rmse"], scores[key]["rmse_m"])
        assert abs(stats["max"] - scores[key]["max_m"]) < 1e-6
        assert spec["n"] == scores[key]["n"]


def _read_back(path: Path) -> dict[str, list]:
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    out: dict[str, list] = {}
    with Reader(path) as r:
        for conn, log_ns, raw in r.messages():
            out.setdefault(conn.topic, []).append((conn.msgtype, log_ns, ts.deserialize_cdr(raw, conn.msgtype)))
    return out


def _ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def _pos(m) -> tuple:
    return (m.pose.position.x, m.pose.position.y, m.pose.position.z)


def test_round_trip_through_rosbags_is_lossless(scored):
    from mcap.reader import make_reader

    path = scored / "artifacts" / "export" / "ros2.mcap"
    with open(path, "rb") as f:
        r = make_reader(f)
        assert r.get_header().profile == "ros2"
        summ = r.get_summary()
        assert {c.message_encoding for c in summ.channels.values()} == {"cdr"}
        assert {s.encoding for s in summ.schemas.values()} == {"ros2msg"}
    msgs = _read_back(path)
    manifest = json.loads(path.with_suffix(".json").read_text())
    assert set(msgs) == set(manifest["topics"])

    traj = pq.read_table(scored / "artifacts" / "localize" / "trajectory.parquet").to_pylist()
    for alg in ("ekf-normal", "rts"):
        rows = sorted((r for r in traj if r["algorithm"] == alg), key=lambda r: r["t"])
        got = msgs[f"/uwbloc/{alg.replace('-', '_')}/T1/pose"]
        assert len(got) == len(rows) > 50
        for (typ, log_ns, m), row in zip(got, rows):
            assert typ == "geometry_msgs/msg/PoseStamped" and m.header.frame_id == "world"
            assert _pos(m) == (row["x"], row["y"], row["z"])  # float64 exact
            assert _ns(m.header.stamp) == round(row["t"] * 1e9) == log_ns
            q = m.pose.orientation
            assert q.x == 0.0 and q.y == 0.0 and abs(q.z ** 2 + q.w ** 2 - 1) < 1e-12
            if row["vx"] is not None and np.hypot(row["vx"], row["vy"]) > 0.05:  # heading from the velocity
                yaw = 2 * np.arctan2(q.z, q.w)
                assert abs(np.angle(np.exp(1j * (yaw - np.arctan2(row["vy"], row["vx"]))))) < 1e-9
        # the growing path: 7 updates, each the prefix of the poses so far, the last one all of them
        paths = msgs[f"/uwbloc/{alg.replace('-', '_')}/T1/path"]
        assert len(paths) == 7
        sizes = [len(m.poses) for _, _, m in paths]
        assert sizes == sorted(sizes) and sizes[-1] == len(rows)
        assert [_pos(p) for p in paths[-1][2].poses] == [_pos(m) for _, _, m in got]
        assert _ns(paths[-1][2].header.stamp) == _ns(got[-1][2].header.stamp)

    err = pq.read_table(scored / "artifacts" / "score" / "errors.parquet").to_pylist()
    ok = sorted((r for r in err if r["algorithm"] == "rts" and r["status"] == "ok"), key=lambda r: r["t"])
    ref = msgs["/uwbloc/rts/T1/reference"]
    assert [_pos(m) for _, _, m in ref] == [(r["truth_x"], r["truth_y"], r["truth_z"]) for r in ok]

    truth = pq.read_table(scored / "artifacts" / "score" / "truth_track.parquet").to_pylist()
    got = msgs["/uwbloc/truth/T1/pose"]
    assert [(_ns(m.header.stamp),) + _pos(m) for _, _, m in got] == [
        (round(r["t"] * 1e9), r["x"], r["y"], r["z"]) for r in truth]

    anchors = pq.read_table(scored / "artifacts" / "localize" / "anchors.parquet")
    for row in anchors.to_pylist():
        m = msgs[f"/uwbloc/anchors/{row['algorithm']}/n{row['node']}"]
        assert len(m) == 1 and _pos(m[0][2]) == (row["x"], row["y"], row["z"])


def test_export_without_localize_is_a_clear_error(tmp_path):
    root = tmp_path / "e"
    run_cli("simulate", root, "--seed", "1", "--points", "5")
    p = run_cli("export", "ros2", root, check=False)
    assert p.returncode == 2 and "run `uwbloc localize" in p.stderr
    assert not (root / "artifacts" / "export").exists() or not any((root / "artifacts" / "export").iterdir())


def test_heading_and_path_updates_units():
    from uwbloc.io import ros2

    t = np.arange(5.0)
    pos = np.c_[[0, 1, 1, 1, 1], [0, 0, 1, 1, 1], np.zeros(5)]
    yaw = ros2.heading(t, pos)  # +x, then diagonal, then +y, then standing still: heading held
    assert np.allclose(yaw, [0, np.pi / 4, np.pi / 2, np.pi / 2, np.pi / 2])
    vel = np.c_[[0, 0, -1, 0, 0], [0, 0, 0, 0, 0], np.zeros(5)]  # velocity wins where it is above min_speed
    assert np.isclose(ros2.heading(t, pos, vel)[2], np.pi)
    assert ros2.path_update_indices(10, 3) == [3, 6, 9]
    assert ros2.path_update_indices(2, 50) == [0, 1]
    assert ros2.topic_token("ekf-normal") == "ekf_normal" and ros2.topic_token("0x1") == "n0x1"
    q = ros2.yaw_quaternions(np.array([np.pi / 2, np.nan]))
    assert np.allclose(q, [[0, 0, np.sqrt(0.5), np.sqrt(0.5)], [0, 0, 0, 1]])


def _conforms(msg, schema, path="$") -> list[str]:
    """Where ``msg`` breaks the JSON Schema subset our Foxglove schemas use (type, required,
    properties, items, oneOf consts, minimum/maximum)."""
    out = []
    if "oneOf" in schema:
        if msg not in [c["const"] for c in schema["oneOf"]]:
            out.append(f"{path}: {msg!r} not one of the enum values")
        return out
    t = schema.get("type")
    ok = {"object": isinstance(msg, dict), "array": isinstance(msg, list), "string": isinstance(msg, str),
          "boolean": isinstance(msg, bool), "integer": isinstance(msg, int) and not isinstance(msg, bool),
          "number": isinstance(msg, (int, float)) and not isinstance(msg, bool)}.get(t, True)
    if not ok:
        return [f"{path}: {msg!r} is not {t}"]
    if t == "object":
        out += [f"{path}: missing {k}" for k in schema.get("required", []) if k not in msg]
        for k, v in msg.items():
            if k in schema.get("properties", {}):
                out += _conforms(v, schema["properties"][k], f"{path}.{k}")
    if t == "array" and "items" in schema:
        for i, v in enumerate(msg):
            out += _conforms(v, schema["items"], f"{path}[{i}]")
    if t in ("integer", "number"):
        if "minimum" in schema and msg < schema["minimum"] or "maximum" in schema and msg > schema["maximum"]:
            out.append(f"{path}: {msg} out of range")
    return out


def test_foxglove_view(scored):
    from uwbloc.io.mcap_io import read_messages
    from uwbloc.schemas.foxglove import WELL_KNOWN

    path = scored / "artifacts" / "export" / "view.mcap"
    by_topic: dict[str, list] = {}
    last = -1
    for topic, schema, ns, msg in read_messages(path):
        assert not _conforms(msg, WELL_KNOWN[schema]), (topic, _conforms(msg, WELL_KNOWN[schema])[:3])
        assert ns >= last  # written in time order
        last = ns
        by_topic.setdefault(topic, []).append((schema, ns, msg))
    traj = pq.read_table(scored / "artifacts" / "localize" / "trajectory.parquet").to_pylist()
    truth = pq.read_table(scored / "artifacts" / "score" / "truth_track.parquet").to_pylist()
    # one file: anchors, truth (pose + path) and every estimate (pose + path)
    assert set(by_topic) == {"/view/anchors", "/view/truth/T1/pose", "/view/truth/T1/path",
                             *(f"/view/{a}/T1/{k}" for a in ("ekf-normal", "rts") for k in ("pose", "path"))}
    (sch, _, anchors), = by_topic["/view/anchors"]
    assert sch == "foxglove.SceneUpdate" and len(anchors["entities"]) == 4
    assert {e["texts"][0]["text"] for e in anchors["entities"]} == {"0x1", "0x2", "0x3", "0x4"}
    for alg in ("ekf-normal", "rts"):
        rows = sorted((r for r in traj if r["algorithm"] == alg), key=lambda r: r["t"])
        poses = by_topic[f"/view/{alg}/T1/pose"]
        assert len(poses) == len(rows)
        yaws = [2 * np.arctan2(m["pose"]["orientation"]["z"], m["pose"]["orientation"]["w"]) for _, _, m in poses]
        # orientation follows the heading (the walk heads roughly north-east), not +x
        moving = [i for i, r in enumerate(rows) if np.hypot(r["vx"], r["vy"]) >= 0.05]
        assert len(moving) > 0.9 * len(rows)
        head = np.array([np.arctan2(rows[i]["vy"], rows[i]["vx"]) for i in moving])
        assert np.allclose(np.angle(np.exp(1j * (np.array(yaws)[moving] - head))), 0, atol=1e-9)
        assert abs(np.mean(yaws)) > 0.3
        paths = by_topic[f"/view/{alg}/T1/path"]
        assert len(paths) == 9
        npts = [len(m["entities"][0]["lines"][0]["points"]) for _, _, m in paths]
        assert npts == sorted(npts) and max(npts) == 40  # growing, decimated to 40
        end = paths[-1][2]["entities"][0]["lines"][0]["points"][-1]
        assert (end["x"], end["y"]) == (rows[-1]["x"], rows[-1]["y"])  # the newest point is kept
        assert [ns for _, ns, _ in paths] == sorted(ns for _, ns, _ in paths)
    tp = by_topic["/view/truth/T1/pose"]
    assert len(tp) == len(truth) and tp[0][2]["pose"]["position"]["x"] == truth[0]["x"]


def test_direct_cdr_equals_rosbags_serialization():
    """The export packs PoseStamped and Path itself (speed); the bytes are rosbags' own."""
    from uwbloc.io import ros2

    ts = ros2.typestore()
    rng = np.random.default_rng(0)
    for frame in ("world", "map", "", "a_long_frame_name", "x"):
        for ns in (0, 5, -1_500_000_001, 1_700_000_000_123_456_789):
            p, q = rng.normal(size=3), rng.normal(size=4)
            assert ros2.pose_stamped_cdr(ns, p, q, frame) == ts.serialize_cdr(
                ros2.pose_stamped(ns, *p, q, frame), ros2.POSE_STAMPED), (frame, ns)
        for n in (0, 1, 2, 5):
            st = [int(x) for x in rng.integers(-10 ** 10, 10 ** 18, n)]
            P, Q = rng.normal(size=(n, 3)), rng.normal(size=(n, 4))
            want = ts.serialize_cdr(ros2.path_msg(7, [ros2.pose_stamped(s, *p, q, frame) for s, p, q in zip(st, P, Q)],
                                                  frame), ros2.PATH)
            assert ros2.path_cdr(7, st, P, Q, frame) == want, (frame, n)
