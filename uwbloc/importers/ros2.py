"""``uwbloc import ros2 BAG OUT``: a ROS 2 bag (rosbag2 folder or ``.mcap``) with UWB range
messages and, optionally, pose ground truth -> one localization experiment.

The bag is read in place (``[[raw]] format = "ros2"``, ``[ground_truth] format = "ros2"``;
the message types and their field mapping are in uwbloc/io/formats/ros2_bag.py and
docs/interop.md). The importer reads the bag once to find the tags and anchors, and checks
the mapping before it writes anything: the topics exist and have a supported type, every
anchor id in the ranges has a position, and the truth overlaps the ranges in time.

Options (``--set KEY=VALUE``; file paths as given, i.e. relative to the current folder):

ranges   ``range_topics`` (list; default every supported range topic), ``tag_value``,
         ``time_source`` (auto | header | bag), ``set_tolerance_s``
anchors  ``anchors`` (file ``id,x,y[,z]``), ``anchor_unit`` (m | cm | mm), or
         ``anchor_positions = { "1" = [x, y, z], ... }``; ``anchor_height`` (height of
         anchors given without one)
truth    ``truth_topic`` (PoseStamped, PoseWithCovarianceStamped, Odometry or TF),
         ``truth_child_frame`` / ``truth_parent_frame`` (TF), ``truth`` (another bag;
         default: the same), ``clock_offset_s`` (default 0: one ROS clock)
tags     ``tag_height`` / ``tag_heights = { T = h }``, ``lever_arm`` / ``lever_arms``
score    ``windows = [[t0, t1], ...]``, ``score_dimension``
other    ``name``, ``description``, ``dimension`` (2), ``sigma_m`` (default: identified by
         localize), ``calibration``,
         ``slot_s`` (0)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from uwbloc.errors import UwblocError
from uwbloc.importers import Importer
from uwbloc.importers._common import EXPERIMENT_KEYS, TomlDoc, anchor_z, finish, ref, score_table, tag_tables
from uwbloc.importers.csv import read_anchors_file
from uwbloc.io.formats.ros2_bag import scan_ranges, scan_truth

KNOWN = {"range_topics", "tag_value", "time_source", "set_tolerance_s", "anchors", "anchor_unit", "anchor_positions",
         "truth_topic", "truth_child_frame", "truth_parent_frame", "truth", "clock_offset_s", "name", "description",
         "dimension", "sigma_m", "calibration", "slot_s", *EXPERIMENT_KEYS}


def _anchors(o: dict) -> list[tuple[str, float, float, float | None]]:
    if "anchors" in o and "anchor_positions" in o:
        raise UwblocError("ros2 importer: give anchors (a file) or anchor_positions, not both")
    if "anchors" in o:
        return read_anchors_file(Path(o["anchors"]).resolve(), o.get("anchor_unit", "m"))
    if "anchor_positions" in o:
        ap = o["anchor_positions"]
        if not isinstance(ap, dict) or not ap:
            raise UwblocError(f"anchor_positions: expected {{ ID = [x, y] or [x, y, z], ... }}, got {ap!r}")
        out = []
        for k, v in ap.items():
            if (not isinstance(v, list) or len(v) not in (2, 3)
                    or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
                raise UwblocError(f"anchor_positions.{k}: expected [x, y] or [x, y, z] in metres, got {v!r}")
            out.append((str(k), float(v[0]), float(v[1]), float(v[2]) if len(v) == 3 else None))
        return out
    raise UwblocError("ros2 importer: give the anchor positions: --set anchors=FILE (id,x,y[,z]) or "
                      "--set 'anchor_positions={ \"1\" = [0.0, 0.0, 2.0], ... }'")


def storage_file(src: Path) -> Path:
    """A bag folder -> its one storage file (``.mcap`` or ``.db3``), which rosbags reads on its
    own; the experiment references that file (stages hash their input files). A split bag
    (several files) is an error: merge it first (``ros2 bag convert``)."""
    if not src.is_dir():
        return src
    files = sorted(p for p in src.iterdir() if p.suffix in (".mcap", ".db3"))
    if len(files) != 1:
        raise UwblocError(f"{src}: a bag folder with {len(files)} storage files (.mcap/.db3); expected one "
                          "(merge a split bag with `ros2 bag convert`)")
    return files[0]


def run(src: Path, out: Path, opts: dict[str, Any]) -> list[Path]:
    src = storage_file(Path(src))
    o = dict(opts)
    unknown = sorted(set(o) - KNOWN)
    if unknown:
        raise UwblocError(f"ros2 importer: unknown option {unknown[0]!r}; known: {', '.join(sorted(KNOWN))}")
    topics = o.get("range_topics")
    if topics is not None and (not isinstance(topics, list) or not all(isinstance(t, str) for t in topics)):
        raise UwblocError(f"range_topics: expected a list of topic names, got {topics!r}")
    time_source = str(o.get("time_source", "auto"))
    scan = scan_ranges(src, topics, o.get("tag_value"), time_source)
    if not scan["messages"]:
        raise UwblocError(f"{src}: no readable range message on {', '.join(scan['topics'])} "
                          f"({len(scan['rejected'])} rejected)")
    anchors = anchor_z(_anchors(o), o)
    have = {a for a, *_ in anchors}
    seen = sorted({a for m in scan["messages"] for a, _ in m[3]})
    missing = [a for a in seen if a not in have]
    n_missing = sum(1 for m in scan["messages"] if any(a in missing for a, _ in m[3]))
    if missing and n_missing >= 0.05 * len(scan["messages"]):
        raise UwblocError(f"{src}: the ranges name anchor(s) {', '.join(missing)} without a position "
                          f"({n_missing} of {len(scan['messages'])} messages; positions given for: "
                          f"{', '.join(sorted(have))})")
    tags = sorted({m[2] for m in scan["messages"]})
    t_r = [m[1] for m in scan["messages"]]
    name = str(o.get("name", out.name))
    doc = TomlDoc(f"Imported by `uwbloc import ros2` from {src.name} (ROS 2 bag), read in place.")
    doc.table("experiment", {"name": name, "kind": "localization", "dimension": int(o.get("dimension", 2)),
                             "description": str(o.get("description", f"ROS 2 bag {src.name}: "
                                                                     f"{', '.join(scan['topics'])}"))})
    for aid, x, y, z in anchors:
        doc.array_item("anchors", {"id": aid, "x": x, "y": y, "z": z})
    if missing:  # rare stray ids (< 5 % of the messages): ingest quarantines them as unknown_node
        doc.comment(f"anchor id(s) {', '.join(missing)} in {n_missing} range message(s) have no position: "
                    "ingest quarantines those messages (unknown_node)")
    for item in tag_tables(tags, o):
        doc.array_item("tags", item)
    raw: dict[str, Any] = {"file": ref(src, out), "format": "ros2"}
    if topics is not None:
        raw["topics"] = topics
    for k in ("tag_value", "time_source", "set_tolerance_s"):
        if k in o:
            raw[k] = o[k]
    doc.array_item("raw", raw)
    doc.table("timing", {"slot_s": float(o.get("slot_s", 0.0))})
    if "truth_topic" in o:
        tsrc = storage_file(Path(o["truth"]).resolve()) if "truth" in o else src
        tr = scan_truth(tsrc, str(o["truth_topic"]), o.get("truth_child_frame"), o.get("truth_parent_frame"))
        if len(tr["t"]) < 2:
            raise UwblocError(f"{tsrc}: truth topic {o['truth_topic']!r}: {len(tr['t'])} usable poses")
        off = o.get("clock_offset_s", 0.0)
        shift = off if isinstance(off, (int, float)) else 0.0
        lo, hi = max(min(t_r) + shift, min(tr["t"])), min(max(t_r) + shift, max(tr["t"]))
        if not lo < hi and off != "estimate":
            raise UwblocError(f"{src}: the truth ({min(tr['t']):.3f}..{max(tr['t']):.3f} s) does not overlap the "
                              f"ranges ({min(t_r):.3f}..{max(t_r):.3f} s, clock offset {shift} s)")
        gt: dict[str, Any] = {"file": ref(tsrc, out), "format": "ros2", "clock_offset_s": off,
                              "topic": str(o["truth_topic"])}
        if o.get("truth_child_frame"):
            gt["child_frame"] = str(o["truth_child_frame"])
        if o.get("truth_parent_frame"):
            gt["parent_frame"] = str(o["truth_parent_frame"])
        doc.table("ground_truth", gt)
    # sigma_m only when given: otherwise the localize stage identifies the range noise
    ap: dict[str, Any] = {**({"sigma_m": float(o["sigma_m"])} if "sigma_m" in o else {}), "min_valid_m": 0.0}
    if "calibration" in o:
        ap["calibration"] = str(o["calibration"])
    doc.table("apply", ap)
    sc = score_table(o)
    if sc:
        doc.table("score", sc)
    return [finish(out, doc)]


IMPORTER = Importer(kind="ros2", help="a ROS 2 bag (folder or .mcap) with UWB range messages and pose truth", run=run)
