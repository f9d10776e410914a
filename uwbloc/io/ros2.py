"""ROS 2 messages in MCAP (ros2 profile, CDR) through ``rosbags``: writing poses and paths.

``rosbags`` (pure Python, no ROS install) provides the message definitions and writes
rosbag2 storage (``metadata.yaml`` + one ``.mcap`` with the ``ros2`` profile, the
``ros2msg`` schemas and ``cdr`` messages, zstd-compressed chunks); the two message types an
export writes in bulk (PoseStamped, Path) are packed here (:func:`pose_stamped_cdr`). We keep the single ``.mcap`` file: ``rosbags``'
reader, ``evo_ape bag2``, ``ros2 bag info/play`` and Foxglove open it directly.

Times: a float time in seconds becomes the integer nanoseconds ``round(t * 1e9)`` (the
ROS precision) in ``header.stamp`` (``sec`` may be negative, ``nanosec`` in [0, 1e9)); the
MCAP log time is the same number clamped at 0 (MCAP times are unsigned).
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import shutil
import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from uwbloc.errors import UwblocError
from uwbloc.io.atomic import temp_path_for

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
PATH = "nav_msgs/msg/Path"
POSE_ARRAY = "geometry_msgs/msg/PoseArray"

_typestore = None


def typestore():
    """The rosbags type store of ROS 2 Humble (the standard message definitions), cached."""
    global _typestore
    if _typestore is None:
        from rosbags.typesys import Stores, get_typestore  # lazy: rosbags (~0.1 s); ingest imports this module (the ros2 format reader)

        _typestore = get_typestore(Stores.ROS2_HUMBLE)
    return _typestore


def to_ns(t: float) -> int:
    """Seconds -> integer nanoseconds (the value stored in a ROS stamp)."""
    return int(round(float(t) * 1e9))


def topic_token(name: str) -> str:
    """A ROS 2 topic token for an id: characters outside [A-Za-z0-9_] become '_', and a
    token may not start with a digit (prefixed 'n'). ``ekf-normal`` -> ``ekf_normal``,
    ``0x1`` -> ``n0x1``. The export lists the original ids per topic (ros2.json)."""
    s = re.sub(r"[^A-Za-z0-9_]", "_", str(name)) or "_"
    return "n" + s if s[0].isdigit() else s


def yaw_quaternions(yaw: np.ndarray) -> np.ndarray:
    """Yaw angles (rad) -> quaternions (x, y, z, w) about +z; NaN yaw -> identity."""
    yaw = np.asarray(yaw, float)
    half = np.where(np.isfinite(yaw), yaw, 0.0) / 2
    return np.c_[np.zeros_like(half), np.zeros_like(half), np.sin(half), np.cos(half)]


def heading(t: np.ndarray, pos: np.ndarray, vel: np.ndarray | None = None, min_speed: float = 0.05) -> np.ndarray:
    """Heading (yaw, rad) of a planar track: from the velocity when it is known and above
    ``min_speed`` (m/s), else from the central difference of the positions; held from the
    last moving sample while standing still (the first moving heading before that); 0 when
    the track never moves."""
    t = np.asarray(t, float)
    pos = np.asarray(pos, float)
    n = len(t)
    if n == 0:
        return np.zeros(0)
    v = np.full((n, 2), np.nan)
    if vel is not None:
        v = np.asarray(vel, float)[:, :2].copy()
    if n >= 2:
        d = np.gradient(pos[:, :2], t, axis=0) if np.all(np.diff(t) > 0) else np.full((n, 2), np.nan)
        bad = ~np.all(np.isfinite(v), axis=1)
        v[bad] = d[bad]
    speed = np.hypot(v[:, 0], v[:, 1])
    moving = np.isfinite(speed) & (speed >= min_speed)
    yaw = np.full(n, np.nan)
    yaw[moving] = np.arctan2(v[moving, 1], v[moving, 0])
    if not moving.any():
        return np.zeros(n)
    idx = np.where(moving, np.arange(n), -1)
    np.maximum.accumulate(idx, out=idx)  # last moving sample at or before i
    first = int(np.argmax(moving))
    idx[idx < 0] = first
    return yaw[idx]


class Ros2McapWriter:
    """Write ROS 2 messages into one ``.mcap`` file, atomically.

    ``rosbags.rosbag2.Writer`` writes a bag *folder*; we write it next to the target under
    a temporary name and move its ``.mcap`` onto ``path`` on success (a killed run leaves
    no half-written file at ``path``; the temporary folder is removed).
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._tmp = temp_path_for(self.path)
        self._writer = None
        self._conns: dict[str, object] = {}
        self.counts: dict[str, int] = {}
        self.types: dict[str, str] = {}

    def __enter__(self) -> "Ros2McapWriter":
        from rosbags.rosbag2 import StoragePlugin, Writer  # lazy: rosbags (~0.1 s); ingest imports this module (the ros2 format reader)
        from rosbags.rosbag2.enums import CompressionFormat, CompressionMode  # lazy: rosbags, as above

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = Writer(self._tmp, version=9, storage_plugin=StoragePlugin.MCAP)
        # zstd chunks (MCAP's own compression, read by every MCAP reader): the growing paths
        # repeat poses, a Hanyang run's file shrinks from 130 MB
        self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._writer.open()
        return self

    def write(self, topic: str, msgtype: str, log_time_ns: int, msg) -> None:
        conn = self._conns.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype, typestore=typestore())
            self._conns[topic] = conn
            self.counts[topic] = 0
            self.types[topic] = msgtype
        elif self.types[topic] != msgtype:
            raise ValueError(f"topic {topic}: {msgtype} after {self.types[topic]}")
        self._writer.write(conn, max(0, int(log_time_ns)), typestore().serialize_cdr(msg, msgtype))
        self.counts[topic] += 1

    def write_raw(self, topic: str, msgtype: str, log_time_ns: int, data: bytes) -> None:
        """Write an already CDR-serialized message (see :func:`pose_stamped_cdr`)."""
        conn = self._conns.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype, typestore=typestore())
            self._conns[topic] = conn
            self.counts[topic] = 0
            self.types[topic] = msgtype
        elif self.types[topic] != msgtype:
            raise ValueError(f"topic {topic}: {msgtype} after {self.types[topic]}")
        self._writer.write(conn, max(0, int(log_time_ns)), data)
        self.counts[topic] += 1

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self._writer.close()
            if exc_type is None:
                files = sorted(self._tmp.glob("*.mcap"))
                if len(files) != 1:
                    raise RuntimeError(f"rosbags wrote {len(files)} .mcap files in {self._tmp}")
                fd = os.open(files[0], os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)
                os.replace(files[0], self.path)
        finally:
            shutil.rmtree(self._tmp, ignore_errors=True)


# --- message construction ----------------------------------------------------------

def _stamp(ns: int):
    Time = typestore().types["builtin_interfaces/msg/Time"]
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nsec)


def header(ns: int, frame_id: str = "world"):
    Header = typestore().types["std_msgs/msg/Header"]
    return Header(stamp=_stamp(ns), frame_id=frame_id)


def pose(x: float, y: float, z: float, q=(0.0, 0.0, 0.0, 1.0)):
    T = typestore().types
    return T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=float(z)),
        orientation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def pose_stamped(ns: int, x: float, y: float, z: float, q=(0.0, 0.0, 0.0, 1.0), frame_id: str = "world"):
    return typestore().types[POSE_STAMPED](header=header(ns, frame_id), pose=pose(x, y, z, q))


def path_msg(ns: int, poses: list, frame_id: str = "world"):
    return typestore().types[PATH](header=header(ns, frame_id), poses=poses)


# --- direct CDR encoding of PoseStamped / Path -----------------------------------------
# rosbags serializes one message in ~0.5 ms (a generic, per-field walk); an export writes a
# pose per estimate and re-sends growing Paths, so these two fixed layouts are packed here
# with struct instead (little-endian CDR: 4-byte encapsulation header, then each field at
# its natural alignment counted from the end of that header). tests/test_ros2.py checks the
# bytes equal rosbags' own serialization, and every read-back goes through rosbags.

_ENCAP = b"\x00\x01\x00\x00"
_STAMP_LEN = struct.Struct("<iII")
_POSE = struct.Struct("<7d")


def _stamped_body(offset: int, ns: int, frame: bytes, p, q) -> bytes:
    """One PoseStamped's bytes starting at ``offset`` (4-aligned) of a CDR body."""
    sec, nsec = divmod(int(ns), 1_000_000_000)
    end = offset + 12 + len(frame) + 1
    pad = (-end) % 8
    return (_STAMP_LEN.pack(sec, nsec, len(frame) + 1) + frame + b"\x00" + b"\x00" * pad
            + _POSE.pack(float(p[0]), float(p[1]), float(p[2]), float(q[0]), float(q[1]), float(q[2]), float(q[3])))


def pose_stamped_cdr(ns: int, p, q, frame_id: str = "world") -> bytes:
    """geometry_msgs/msg/PoseStamped as CDR bytes (= ``typestore().serialize_cdr``)."""
    return _ENCAP + _stamped_body(0, ns, frame_id.encode(), p, q)


def path_cdr(ns: int, stamps_ns, pos, quat, frame_id: str = "world") -> bytes:
    """nav_msgs/msg/Path with one PoseStamped per (stamp, position, quaternion), as CDR."""
    frame = frame_id.encode()
    parts = [_STAMP_LEN.pack(*divmod(int(ns), 1_000_000_000), len(frame) + 1), frame, b"\x00"]
    off = 12 + len(frame) + 1
    pad = (-off) % 4
    parts.append(b"\x00" * pad + struct.pack("<I", len(stamps_ns)))
    off += pad + 4
    for t, p, q in zip(stamps_ns, pos, quat):
        b = _stamped_body(off, t, frame, p, q)
        parts.append(b)
        off += len(b)  # every element ends 8-aligned, the next starts 4-aligned: fine
    return _ENCAP + b"".join(parts)


def path_update_indices(n: int, updates: int) -> list[int]:
    """Indices i (0-based, inclusive end) after which a growing ``nav_msgs/Path`` is
    published: ``updates`` evenly spaced ones, always including the last pose. A Path
    carries every pose so far, so publishing it after every pose would grow the file
    quadratically; a bounded number of updates keeps it linear."""
    if n == 0:
        return []
    k = max(1, min(int(updates), n))
    return sorted({int(math.ceil((j + 1) * n / k)) - 1 for j in range(k)})


def write_track(w: Ros2McapWriter, prefix: str, t: np.ndarray, pos: np.ndarray, quat: np.ndarray,
                path_updates: int, frame_id: str = "world") -> None:
    """``prefix``/pose (one PoseStamped per sample) and ``prefix``/path (a growing
    nav_msgs/Path, ``path_updates`` times; the last one holds the whole track)."""
    ns_l = [to_ns(ti) for ti in t]
    upd = set(path_update_indices(len(ns_l), path_updates))
    for i, ns in enumerate(ns_l):
        w.write_raw(f"{prefix}/pose", POSE_STAMPED, ns, pose_stamped_cdr(ns, pos[i], quat[i], frame_id))
        if i in upd:
            w.write_raw(f"{prefix}/path", PATH, ns, path_cdr(ns, ns_l[:i + 1], pos[:i + 1], quat[:i + 1], frame_id))


# --- reading ---------------------------------------------------------------------------

@contextlib.contextmanager
def open_bag(path: str | Path) -> Iterator[object]:
    """Open a ROS 2 bag folder or a ``.mcap`` / ``.db3`` file with rosbags' AnyReader
    (message definitions stored in the bag are registered, so custom driver messages
    deserialize without their package installed)."""
    from rosbags.highlevel import AnyReader  # lazy: rosbags (~0.1 s); ingest imports this module (the ros2 format reader)

    path = Path(path)
    if not path.exists():
        raise UwblocError(f"{path}: no such bag")
    try:
        reader = AnyReader([path], default_typestore=typestore())
        reader.open()
    except UwblocError:
        raise
    except Exception as e:  # rosbags raises several types for unreadable bags
        raise UwblocError(f"{path}: not a readable ROS 2 bag ({type(e).__name__}: {e})") from None
    try:
        yield reader
    finally:
        reader.close()


def stamp_s(stamp) -> float:
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9
