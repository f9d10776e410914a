"""ROS 2 input: bags written here with rosbags (three UWB driver message types, three pose
truth types, mcap file and bag folder) are imported with ``uwbloc import ros2``, run through
the chain and scored; bad messages are quarantined and counted."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from conftest import run_cli, run_cli_inprocess

# interface definitions of the drivers (message field lists, as published by the drivers)
NLINK_NODE2 = "uint8 role\nuint8 id\nfloat32 dis\nfloat32 fpRssi\nfloat32 rxRssi\n"
NLINK_FRAME2 = ("std_msgs/Header header\nint64 unix_timestamp\nuint8 role\nuint8 id\nuint32 local_time\n"
                "uint32 system_time\nfloat32 voltage\nfloat32[3] pos_3d\nfloat32[3] eop_3d\nfloat32[3] vel_3d\n"
                "float32[3] angle_3d\nfloat32[4] quaternion\nfloat32[3] imu_gyro_3d\nfloat32[3] imu_acc_3d\n"
                "LinktrackNode2[] nodes\n")
GTEC_RANGING = "int16 anchorId\nint16 tagId\nint32 range\nint32 seq\nfloat64 errorEstimation\n"

ANCHORS = {"1": (0.0, 0.0, 2.0), "2": (12.0, 0.0, 2.0), "3": (12.0, 9.0, 2.0), "4": (0.0, 9.0, 2.0)}
TAG_Z = 1.0


def _typestore():
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    types.update(get_types_from_msg(NLINK_NODE2, "nlink_parser/msg/LinktrackNode2"))
    types.update(get_types_from_msg(NLINK_FRAME2, "nlink_parser/msg/LinktrackNodeframe2"))
    types.update(get_types_from_msg(GTEC_RANGING, "gtec_msgs/msg/Ranging"))
    ts.register(types)
    return ts


def _truth(t):
    """A smooth loop inside the anchor square (m), its velocity and heading."""
    x = 6.0 + 4.0 * np.cos(0.2 * t)
    y = 4.5 + 3.0 * np.sin(0.3 * t)
    return np.c_[x, y, np.full_like(t, TAG_Z)]


def _stamp(ts, t):
    ns = int(round(t * 1e9))
    return ts.types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _header(ts, t, frame="world"):
    return ts.types["std_msgs/msg/Header"](stamp=_stamp(ts, t), frame_id=frame)


def _quat_yaw(yaw):
    return (0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2)))


def write_bag(path: Path, driver: str, truth_kind: str, folder: bool, seed: int = 5) -> dict:
    """A 60 s run: ranges at 10 Hz to 4 anchors (5 cm noise, 3 % missing), truth at 50 Hz.
    Also 2 corrupt range messages and one range to an anchor without a position."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = _typestore()
    T = ts.types
    rng = np.random.default_rng(seed)
    w = Writer(path if folder else path.with_suffix(".tmpbag"), version=9, storage_plugin=StoragePlugin.MCAP)
    w.open()
    rtype = {"nlink": "nlink_parser/msg/LinktrackNodeframe2", "gtec": "gtec_msgs/msg/Ranging",
             "range": "sensor_msgs/msg/Range"}[driver]
    rconn = w.add_connection("/uwb/ranges", rtype, typestore=ts)
    ttype = {"pose": "geometry_msgs/msg/PoseStamped", "odom": "nav_msgs/msg/Odometry",
             "tf": "tf2_msgs/msg/TFMessage"}[truth_kind]
    tconn = w.add_connection("/tf" if truth_kind == "tf" else "/mocap/body", ttype, typestore=ts)
    other = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
    events = []  # (log_ns, conn, bytes)
    tt = np.arange(0.0, 62.0, 0.02) + 100.0
    pos = _truth(tt)
    yaw = np.arctan2(np.gradient(pos[:, 1]), np.gradient(pos[:, 0]))
    for ti, p, yw in zip(tt, pos, yaw):
        P = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
                                        orientation=T["geometry_msgs/msg/Quaternion"](*_quat_yaw(yw)))
        if truth_kind == "pose":
            m = T[ttype](header=_header(ts, ti), pose=P)
        elif truth_kind == "odom":
            cov = np.zeros(36)
            m = T[ttype](header=_header(ts, ti), child_frame_id="body",
                         pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=P, covariance=cov),
                         twist=T["geometry_msgs/msg/TwistWithCovariance"](
                             twist=T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](0, 0, 0),
                                                                angular=T["geometry_msgs/msg/Vector3"](0, 0, 0)),
                             covariance=cov))
        else:
            def tf(child, x):
                return T["geometry_msgs/msg/TransformStamped"](
                    header=_header(ts, ti), child_frame_id=child,
                    transform=T["geometry_msgs/msg/Transform"](
                        translation=T["geometry_msgs/msg/Vector3"](x=x[0], y=x[1], z=x[2]),
                        rotation=T["geometry_msgs/msg/Quaternion"](*_quat_yaw(yw))))
            m = T[ttype](transforms=[tf("body", p), tf("other_robot", p + 5.0)])
        events.append((int(round(ti * 1e9)), tconn, ts.serialize_cdr(m, ttype)))
    t_sets = np.arange(1.0, 60.0, 0.1) + 100.0
    n_ranges = 0
    for k, ts_ in enumerate(t_sets):
        p = _truth(np.array([ts_]))[0]
        d = {a: float(np.linalg.norm(p - np.array(xyz)) + rng.normal(0, 0.05)) for a, xyz in ANCHORS.items()}
        for a in list(d):
            if rng.random() < 0.03:
                d[a] = float("nan")
        n_ranges += len(d)
        ns = int(round(ts_ * 1e9))
        if driver == "nlink":
            z3 = np.zeros(3, np.float32)
            nodes = [T["nlink_parser/msg/LinktrackNode2"](role=2, id=int(a), dis=np.float32(v), fpRssi=-80.0,
                                                          rxRssi=-78.0) for a, v in d.items()]
            m = T[rtype](header=_header(ts, ts_), unix_timestamp=0, role=1, id=7, local_time=k, system_time=k,
                         voltage=5.0, pos_3d=z3, eop_3d=z3, vel_3d=z3, angle_3d=z3,
                         quaternion=np.zeros(4, np.float32), imu_gyro_3d=z3, imu_acc_3d=z3, nodes=nodes)
            events.append((ns, rconn, ts.serialize_cdr(m, rtype)))
        else:
            for j, (a, v) in enumerate(d.items()):
                tj = ts_ + 0.004 * j  # each range its own message, a few ms apart
                if driver == "gtec":
                    mm = int(round(v * 1000)) if np.isfinite(v) else -1
                    m = T[rtype](anchorId=int(a), tagId=7, range=mm, seq=k, errorEstimation=0.0)
                else:
                    m = T[rtype](header=_header(ts, tj, a), radiation_type=2, field_of_view=6.28,
                                 min_range=0.1, max_range=100.0, range=np.float32(v))
                events.append((int(round(tj * 1e9)), rconn, ts.serialize_cdr(m, rtype)))
    # garbage: two corrupt messages and a range to anchor 9 (no position)
    events.append((int(101.23e9), rconn, b"\x00\x01\x00\x00garbage"))
    events.append((int(130.77e9), rconn, b"\x00\x01"))
    if driver == "nlink":
        m = T[rtype](header=_header(ts, 140.05), unix_timestamp=0, role=1, id=7, local_time=0, system_time=0,
                     voltage=5.0, pos_3d=np.zeros(3, np.float32), eop_3d=np.zeros(3, np.float32),
                     vel_3d=np.zeros(3, np.float32), angle_3d=np.zeros(3, np.float32),
                     quaternion=np.zeros(4, np.float32), imu_gyro_3d=np.zeros(3, np.float32),
                     imu_acc_3d=np.zeros(3, np.float32),
                     nodes=[T["nlink_parser/msg/LinktrackNode2"](role=2, id=9, dis=5.0, fpRssi=0.0, rxRssi=0.0)])
    elif driver == "gtec":
        m = T[rtype](anchorId=9, tagId=7, range=5000, seq=0, errorEstimation=0.0)
    else:
        m = T[rtype](header=_header(ts, 140.05, "9"), radiation_type=2, field_of_view=6.28, min_range=0.1,
                     max_range=100.0, range=5.0)
    events.append((int(140.05e9), rconn, ts.serialize_cdr(m, rtype)))
    events.append((int(100.5e9), other, ts.serialize_cdr(T["std_msgs/msg/String"](data="hello"), "std_msgs/msg/String")))
    for ns, conn, data in sorted(events, key=lambda e: e[0]):
        w.write(conn, ns, data)
    w.close()
    if not folder:
        (mc,) = path.with_suffix(".tmpbag").glob("*.mcap")
        mc.rename(path)
    msgs = len(t_sets) * (1 if driver == "nlink" else len(ANCHORS)) + 3
    return {"range_messages": msgs, "ranges": n_ranges}


CASES = [("nlink", "pose", False), ("gtec", "tf", True), ("range", "odom", False)]


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    base = tmp_path_factory.mktemp("ros2in")
    out = {}
    for driver, truth, folder in CASES:
        bag = base / (f"{driver}-bag" if folder else f"{driver}.mcap")
        info = write_bag(bag, driver, truth, folder)
        exp = base / f"exp-{driver}"
        args = ["import", "ros2", bag, exp, "--set", "anchors=" + str(base / "anchors.csv"),
                "--set", f"tag_height={TAG_Z}", "--set", "windows=[[110.0, 150.0]]"]
        (base / "anchors.csv").write_text("id,x,y,z\n" + "".join(f"{a},{x},{y},{z}\n" for a, (x, y, z) in ANCHORS.items()))
        args += ["--set", "truth_topic=" + ("/tf" if truth == "tf" else "/mocap/body")]
        if truth == "tf":
            args += ["--set", "truth_child_frame=body"]
        if driver == "gtec":
            args += ["--set", "set_tolerance_s=0.05"]
        if driver == "range":
            args += ["--set", "tag_value=T7", "--set", "set_tolerance_s=0.05"]
        # the first import through a real process, the others in this process (run_cli_inprocess)
        (run_cli if not out else run_cli_inprocess)(*args)
        cfg = exp / "experiment.toml"
        cfg.write_text(cfg.read_text() + '\n[localize]\nalgorithms = ["ekf-normal", "rts"]\n')
        out[driver] = (exp, info)
    exps = [str(e) for e, _ in out.values()]
    # ingest through a real process, the later stages in this process (the same main() and stages)
    for stage in ("ingest", "stamp", "trim", "apply", "localize", "score"):
        (run_cli if stage == "ingest" else run_cli_inprocess)(stage, *exps, "-q")
    return out


@pytest.mark.parametrize("driver", [c[0] for c in CASES])
def test_imported_bag_scores(imported, driver):
    exp, info = imported[driver]
    ing = json.loads((exp / "artifacts" / "ingest" / "summary.json").read_text())
    # every range message accounted for: the garbage ones and the unknown anchor quarantined
    assert ing["lines_total"] == info["range_messages"]
    assert ing["rejected_by_reason"] == {"bad_message": 2, "unknown_node": 1}
    assert ing["lines_accepted"] == info["range_messages"] - 3
    assert ing["ranges"] == info["ranges"]
    assert ing["ranges_valid"] < info["ranges"]  # the NaN ones kept as missing
    q = pq.read_table(exp / "artifacts" / "ingest" / "quarantine.parquet").to_pylist()
    assert sorted(r["reason"] for r in q) == ["bad_message", "bad_message", "unknown_node"]
    rng = pq.read_table(exp / "artifacts" / "ingest" / "ranges.parquet")
    n_sets = len(set(rng.column("set_index").to_pylist()))
    assert n_sets == 590  # one set per polling round: nlink frames, or grouped by set_tolerance_s
    scores = json.loads((exp / "artifacts" / "score" / "scores.json").read_text())
    tag = "T7" if driver == "range" else "7"
    for alg in ("ekf-normal", "rts"):
        s = scores[f"{alg}/{tag}"]
        assert s["n"] > 550
        assert s["rmse_m"] < 0.08, (driver, alg, s["rmse_m"])
    assert scores[f"rts/{tag}"]["rmse_m"] < scores[f"ekf-normal/{tag}"]["rmse_m"]
    win = json.loads((exp / "artifacts" / "score" / "windows.json").read_text())
    assert win[f"rts/{tag}"][0]["t0"] == 110.0 and win[f"rts/{tag}"][0]["n"] < s["n"]


def test_truth_orientation_and_tf_frame(imported):
    """The TF truth takes the 'body' frame only (the other robot is 5 m away: a wrong pick would
    score ~7 m), and the orientation is read (lever arms can be rotated)."""
    from uwbloc.config import load_experiment
    from uwbloc.io.formats import get_truth_reader

    exp, _ = imported["gtec"]
    e = load_experiment(exp)
    tr = get_truth_reader("ros2")(e.ground_truth, e)
    assert tr.quat is not None and len(tr.t) == 3100
    assert np.allclose(tr.pos, _truth(tr.t), atol=1e-9)


def _err(p) -> str:
    assert p.returncode == 2, p.stdout + p.stderr
    return " ".join(p.stderr.split())  # rich wraps long lines


def test_import_checks_the_mapping(tmp_path):
    """The first error through a real process, the others in this process (run_cli_inprocess: the
    same main(), exit code and message; a process start each was most of this test's time)."""
    bag = tmp_path / "b.mcap"
    write_bag(bag, "nlink", "pose", False)
    a = tmp_path / "a.csv"
    a.write_text("1,0,0\n2,12,0\n3,12,9\n")  # anchor 4 missing
    p = run_cli("import", "ros2", bag, tmp_path / "e1", "--set", f"anchors={a}", check=False)
    assert "anchor(s) 4, 9 without a position (591 of 591 messages" in _err(p)
    a.write_text("1,0,0\n2,12,0\n3,12,9\n4,0,9\n")
    p = run_cli_inprocess("import", "ros2", bag, tmp_path / "e2", "--set", f"anchors={a}", "--set", "truth_topic=/nope",
                          check=False)
    assert "truth topic '/nope' is not in the bag (pose topics: /mocap/body" in _err(p)
    p = run_cli_inprocess("import", "ros2", bag, tmp_path / "e3", "--set", f"anchors={a}",
                          "--set", "truth_topic=/chatter", check=False)
    assert "has type std_msgs/msg/String; supported:" in _err(p)
    p = run_cli_inprocess("import", "ros2", bag, tmp_path / "e4", "--set", f"anchors={a}",
                          "--set", "range_topics=['/chatter']", check=False)
    assert "'/chatter' has type std_msgs/msg/String, not a supported range type" in _err(p)
    p = run_cli_inprocess("import", "ros2", bag, tmp_path / "e5", "--set", f"anchors={a}",
                          "--set", "truth_topic=/mocap/body", "--set", "clock_offset_s=500.0", check=False)
    assert "does not overlap the ranges" in _err(p)
    p = run_cli_inprocess("import", "ros2", tmp_path / "a.csv", tmp_path / "e6", "--set", f"anchors={a}", check=False)
    assert "not a readable ROS 2 bag" in _err(p)
    for i in range(1, 7):
        assert not (tmp_path / f"e{i}").exists()
