"""ROS 2 bags: ``format = "ros2"`` for ``[[raw]]`` (UWB range messages) and for
``[ground_truth]`` (poses). A bag is a rosbag2 folder (mcap or sqlite3 storage) or a single
``.mcap`` file with the ros2 profile; it is read with ``rosbags`` (no ROS install), and the
message definitions stored in the bag are used, so driver packages need not be installed.

Range messages (the field mapping; docs/interop.md has the table)::

    nlink_parser/msg/LinktrackNodeframe2   Nooploop LinkTrack: one message = one set;
        tag = id, anchor = nodes[i].id, range = nodes[i].dis (m),
        time = header.stamp when the message has a non-zero one, else the bag time
    gtec_msgs/msg/Ranging                  GTEC UWB driver / Gazebo plugin: one range;
        tag = tagId, anchor = anchorId, range = range (mm), time = bag time
    sensor_msgs/msg/Range                  generic: one range; anchor = header.frame_id,
        tag = tag_value (option) or the topic's last token, range = range (m),
        time = header.stamp

``[[raw]]`` options::

    topics = ["/uwb/ranging"]   # default: every topic of a supported range type
    tag_value = "T1"            # tag id for every range (overrides the message's tag)
    time_source = "auto"        # auto (as above) | header | bag
    set_tolerance_s = 0.0       # single-range messages of one tag less than this apart
                                # (and to distinct anchors) form one measurement set

Every message on the selected topics is accounted for ("line" = its 1-based number among
them in bag order): parsed; quarantined (cannot be deserialized, unknown anchor, missing
id); or skipped (a frame without nodes). Empty/NaN ranges are kept as ``missing``,
non-positive ones as ``nonpositive_range``, infinite ones as ``bad_number``.

``[ground_truth]`` options: ``topic`` (required) of type geometry_msgs/msg/PoseStamped,
geometry_msgs/msg/PoseWithCovarianceStamped, nav_msgs/msg/Odometry or tf2_msgs/msg/TFMessage
(then ``child_frame`` is required and ``parent_frame`` optional); time = header.stamp;
the orientation is kept (lever arms are rotated with it).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from uwbloc.config import Section
from uwbloc.errors import ConfigError, UwblocError
from uwbloc.io.formats import ParsedLog, Truth, range_reader, truth_reader
from uwbloc.io.formats.tum import finish_truth
from uwbloc.io.ros2 import open_bag   # rosbags itself is imported when a bag is opened

NLINK = "nlink_parser/msg/LinktrackNodeframe2"
GTEC = "gtec_msgs/msg/Ranging"
RANGE = "sensor_msgs/msg/Range"
RANGE_TYPES = (NLINK, GTEC, RANGE)

POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
              "nav_msgs/msg/Odometry", "tf2_msgs/msg/TFMessage")


def _stamp_s(st) -> float:
    return float(st.sec) + float(st.nanosec) * 1e-9


def range_topics(reader) -> dict[str, str]:
    """topic -> message type for every topic of a supported range type."""
    return {c.topic: c.msgtype for c in reader.connections if c.msgtype in RANGE_TYPES}


def _ranges_of(msg, msgtype: str, topic: str, log_ns: int, time_source: str) -> tuple[float, str | None, list]:
    """(time s, tag or None, [(anchor, range_m)]) of one message."""
    bag_t = log_ns * 1e-9
    if msgtype == NLINK:
        h = getattr(msg, "header", None)
        t = _stamp_s(h.stamp) if h is not None else math.nan
        if time_source == "bag" or (time_source == "auto" and not (t > 0)):
            t = bag_t
        return t, str(msg.id), [(str(n.id), float(n.dis)) for n in msg.nodes]
    if msgtype == GTEC:
        if time_source == "header":
            raise UwblocError(f"{topic}: {GTEC} has no header; use time_source = \"bag\" or \"auto\"")
        return bag_t, str(msg.tagId), [(str(msg.anchorId), float(msg.range) * 1e-3)]
    # sensor_msgs/Range
    t = bag_t if time_source == "bag" else _stamp_s(msg.header.stamp)
    return t, None, [(msg.header.frame_id.strip(), float(msg.range))]


def scan_ranges(path: Path, topics: list[str] | None = None, tag_value: str | None = None,
                time_source: str = "auto") -> dict:
    """Read every range message of a bag: per message (line, time, tag, [(anchor, range)])
    plus the rejected ones (line, raw bytes, reason, detail). Used by the reader and by the
    importer (to list tags and anchors and check times before writing a config)."""
    msgs, rejected, skipped = [], [], {}
    with open_bag(path) as r:
        avail = range_topics(r)
        if topics is None:
            sel = sorted(avail)
            if not sel:
                have = sorted({f"{c.topic} ({c.msgtype})" for c in r.connections})
                raise UwblocError(f"{path}: no topic of a supported range type ({', '.join(RANGE_TYPES)}); "
                                  f"the bag has: {', '.join(have) or 'nothing'}")
        else:
            sel = list(topics)
            bad = [t for t in sel if t not in avail]
            if bad:
                types = {c.topic: c.msgtype for c in r.connections}
                raise UwblocError(f"{path}: topic {bad[0]!r} " + (
                    f"has type {types[bad[0]]}, not a supported range type ({', '.join(RANGE_TYPES)})"
                    if bad[0] in types else f"is not in the bag (range topics: {', '.join(sorted(avail)) or 'none'})"))
        conns = [c for c in r.connections if c.topic in sel]
        line = 0
        for conn, log_ns, raw in r.messages(connections=conns):
            line += 1
            try:
                msg = r.deserialize(raw, conn.msgtype)
                t, tag, rr = _ranges_of(msg, conn.msgtype, conn.topic, log_ns, time_source)
            except UwblocError:
                raise
            except Exception as e:  # a corrupt or truncated message
                rejected.append((line, bytes(raw), "bad_message", f"{conn.topic}: cannot deserialize: {type(e).__name__}"))
                continue
            if tag_value is not None:
                tag = tag_value
            elif tag is None:
                tag = conn.topic.rstrip("/").rsplit("/", 1)[-1]
            if not math.isfinite(t):
                rejected.append((line, bytes(raw), "bad_time", f"{conn.topic}: time {t}"))
                continue
            if not rr:
                skipped["empty_frame"] = skipped.get("empty_frame", 0) + 1
                continue
            if not tag or any(not a for a, _ in rr):
                rejected.append((line, bytes(raw), "missing_id", f"{conn.topic}: empty tag or anchor id"))
                continue
            msgs.append((line, t, tag, rr, bytes(raw), conn.topic))
    return {"messages": msgs, "rejected": rejected, "skipped": skipped, "lines_total": line, "topics": sel}


@range_reader("ros2", keys=("topics", "tag_value", "time_source", "set_tolerance_s"))
def read_ros2_ranges(raw, exp) -> ParsedLog:
    s: Section = raw.section(exp.config_path)
    topics = s.list("topics", None, item=str)
    tag_value = s.str("tag_value", None)
    time_source = s.str("time_source", "auto", choices=("auto", "header", "bag"))
    tol = s.float("set_tolerance_s", 0.0, min=0.0)
    scan = scan_ranges(raw.file, topics, tag_value, time_source)
    known = {a.id for a in exp.anchors}
    q = list(scan["rejected"])
    kept = []
    for line, t, tag, rr, rawb, topic in scan["messages"]:
        unknown = sorted({a for a, _ in rr if known and a not in known})
        if unknown:
            q.append((line, rawb, "unknown_node", f"{topic}: anchor {unknown[0]!r} is not in [[anchors]]"))
            continue
        kept.append((line, t, tag, rr))
    # measurement sets: a message is a set; with set_tolerance_s, a single-range message
    # joins its tag's open set when it is less than the tolerance after the set's first
    # message and its anchor is not in the set yet (sets numbered in time order)
    kept.sort(key=lambda m: (m[1], m[0]))
    open_sets: dict[str, tuple[int, float, set]] = {}
    rows_of: list[list[tuple]] = []
    for line, t, tag, rr in kept:
        cur = open_sets.get(tag)
        if (cur is None or tol == 0.0 or len(rr) != 1 or t - cur[1] >= tol
                or any(a in cur[2] for a, _ in rr) or len(rows_of[cur[0]][0][3]) != 1):
            cur = (len(rows_of), t, set())
            open_sets[tag] = cur
            rows_of.append([])
        cur[2].update(a for a, _ in rr)
        rows_of[cur[0]].append((line, t, tag, rr))
    cols = {k: [] for k in ("set_index", "t_package", "tag", "node", "slot", "n_slots", "distance_m", "line")}
    sets: list[list[int]] = []
    for k, members in enumerate(rows_of):
        sets.append([])
        for line, t, tag, rr in members:
            for a, d in rr:
                sets[-1].append(len(cols["line"]))
                cols["set_index"].append(k)
                cols["t_package"].append(t)
                cols["tag"].append(tag)
                cols["node"].append(a)
                cols["distance_m"].append(d)
                cols["line"].append(line)
    n = len(cols["line"])
    slot = np.zeros(n, np.int16)
    n_slots = np.zeros(n, np.int16)
    t_pkg = np.asarray(cols["t_package"], float)
    for rows in sets:
        slot[rows] = np.arange(1, len(rows) + 1)
        n_slots[rows] = len(rows)
        t_pkg[rows] = t_pkg[rows].max()  # a set's package time: its last range's time
    d = np.asarray(cols["distance_m"], float)
    reason = np.full(n, None, dtype=object)
    reason[np.isnan(d)] = "missing"
    reason[np.isfinite(d) & (d <= 0)] = "nonpositive_range"
    reason[np.isinf(d)] = "bad_number"
    out = {"set_index": np.asarray(cols["set_index"], np.int64), "t_package": t_pkg,
           "tag": np.asarray(cols["tag"], dtype=object), "node": np.asarray(cols["node"], dtype=object),
           "slot": slot, "n_slots": n_slots, "distance_m": d,
           "valid": np.array([r is None for r in reason], dtype=bool), "reason": reason,
           "method": np.full(n, "reported", dtype=object), "line": np.asarray(cols["line"], np.int64)}
    q.sort(key=lambda x: x[0])
    log = ParsedLog(out, q, scan["lines_total"], len(kept), dict(scan["skipped"]),
                    extras={"t_range": np.asarray(cols["t_package"], float), "topics": scan["topics"]})
    log.check_accounting()
    return log


def _pose_of(msg, msgtype: str, child: str | None, parent: str | None):
    """[(t, (x, y, z), (qx, qy, qz, qw))] of one pose message (a TFMessage may hold none)."""
    if msgtype == "tf2_msgs/msg/TFMessage":
        out = []
        for tf in msg.transforms:
            if tf.child_frame_id.lstrip("/") == child and (parent is None or tf.header.frame_id.lstrip("/") == parent):
                p, q = tf.transform.translation, tf.transform.rotation
                out.append((_stamp_s(tf.header.stamp), (p.x, p.y, p.z), (q.x, q.y, q.z, q.w)))
        return out
    p = msg.pose
    while not hasattr(p, "position"):  # PoseWithCovariance, Odometry.pose.pose
        p = p.pose
    return [(_stamp_s(msg.header.stamp), (p.position.x, p.position.y, p.position.z),
             (p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w))]


def scan_truth(path: Path, topic: str, child: str | None = None, parent: str | None = None) -> dict:
    with open_bag(path) as r:
        types = {c.topic: c.msgtype for c in r.connections}
        if topic not in types:
            poses = sorted(f"{t} ({m})" for t, m in types.items() if m in POSE_TYPES)
            raise UwblocError(f"{path}: truth topic {topic!r} is not in the bag (pose topics: {', '.join(poses) or 'none'})")
        mt = types[topic]
        if mt not in POSE_TYPES:
            raise UwblocError(f"{path}: truth topic {topic!r} has type {mt}; supported: {', '.join(POSE_TYPES)}")
        if mt == "tf2_msgs/msg/TFMessage" and not child:
            raise UwblocError(f"{path}: truth topic {topic!r} is TF: give child_frame (the tracked body's frame)")
        t, pos, quat, lines, rejected = [], [], [], [], []
        skipped: dict[str, int] = {}
        n = 0
        for conn, _, raw in r.messages(connections=[c for c in r.connections if c.topic == topic]):
            n += 1
            try:
                poses = _pose_of(r.deserialize(raw, mt), mt, child.lstrip("/") if child else None,
                                 parent.lstrip("/") if parent else None)
            except Exception as e:
                rejected.append((n, f"bad_message: {type(e).__name__}"))
                continue
            if not poses:
                skipped["other_frames"] = skipped.get("other_frames", 0) + 1
                continue
            for ti, p, q in poses:
                if not (math.isfinite(ti) and all(map(math.isfinite, p)) and all(map(math.isfinite, q))
                        and any(q)):
                    rejected.append((n, "non_finite_pose"))
                    continue
                t.append(ti)
                pos.append(list(p))
                quat.append(list(q))
                lines.append(n)
    return {"t": t, "pos": pos, "quat": quat, "lines": lines, "rejected": rejected, "skipped": skipped,
            "lines_total": n, "type": mt}


@truth_reader("ros2", keys=("topic", "child_frame", "parent_frame"))
def read_ros2_truth(gt, exp=None) -> Truth:
    cfg = exp.config_path if exp is not None else Path(gt.file)
    s = Section(cfg, "ground_truth", gt.options)
    topic = s.str("topic", None)
    if topic is None:
        raise ConfigError(cfg, "ground_truth.topic", "the pose topic in the bag")
    child, parent = s.str("child_frame", None), s.str("parent_frame", None)
    s.check_unknown()
    sc = scan_truth(Path(gt.file), topic, child, parent)
    # several poses of one message (TF) share its number: account per pose
    order = np.argsort(np.asarray(sc["t"], float), kind="stable") if sc["t"] else np.zeros(0, int)
    t = [sc["t"][i] for i in order]
    return finish_truth(Path(gt.file), t, [sc["pos"][i] for i in order], [sc["quat"][i] for i in order], None,
                        [sc["lines"][i] for i in order], list(sc["rejected"]), sc["lines_total"], sc["skipped"])
