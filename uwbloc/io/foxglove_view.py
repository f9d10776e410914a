"""One Foxglove view of an experiment (``uwbloc export foxglove EXP``): truth, every
estimate, anchors, growing paths, in one MCAP (``artifacts/export/view.mcap``).

Reads the artifacts only (``localize/trajectory.parquet``, ``localize/anchors.parquet``,
``score/truth_track.parquet`` when the experiment was scored) and writes, with Foxglove's
well-known JSON schemas (:mod:`uwbloc.schemas.foxglove`, checked against
``@foxglove/schemas`` by tests/test_foxglove_schemas.py):

``/view/anchors``             foxglove.SceneUpdate: the configured anchors (red spheres with
                              their ids) and every estimated anchor set (one colour per
                              algorithm), at the first time
``/view/<alg>/<tag>/pose``    foxglove.PoseInFrame per estimate; orientation = heading
``/view/<alg>/<tag>/path``    foxglove.SceneUpdate: the track so far as a LINE_STRIP,
                              re-published ``path_updates`` times (the last one complete)
``/view/truth/<tag>/pose``    the ground truth (UWB clock), same for its path (green)

Topic tokens are the ids as they are (Foxglove accepts any topic string). A path message
holds the whole track so far, so it is decimated to at most ``max_path_points`` points
(evenly, always keeping the newest point): that keeps the file linear in the track length
(a LIAS run has 13 k sets x 9 estimators x 3 tags) while the line looks the same. Foxglove
shows the latest SceneUpdate of a topic after a seek, which is why each path message
carries the whole prefix instead of only the new segment.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from uwbloc.config import load_experiment
from uwbloc.errors import StageInputError
from uwbloc.io import ros2
from uwbloc.io.mcap_encode import decimate
from uwbloc.io.mcap_io import Recording, encode, to_ns
from uwbloc.schemas.foxglove import anchor_scene, color, pose, time_msg

PALETTE = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76),
           (0.5, 0.5, 0.5), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81), (0.84, 0.15, 0.16), (0.2, 0.2, 0.9)]
TRUTH_RGB = (0.17, 0.63, 0.17)


def _np(tab, name):
    return np.asarray(tab.column(name).to_numpy(zero_copy_only=False), dtype=float)


def _str(tab, name):
    return np.asarray(tab.column(name).cast(pa.string()).to_pylist(), dtype=object)


def _pose_msg(ns: int, p, q, frame_id: str) -> dict:
    return {"timestamp": time_msg(ns), "frame_id": frame_id, "pose": pose(p[0], p[1], p[2], tuple(map(float, q)))}


def _line_update(ns: int, ent_id: str, pts: np.ndarray, rgb, frame_id: str, label: str) -> dict:
    return {"deletions": [], "entities": [{
        "timestamp": time_msg(ns), "frame_id": frame_id, "id": ent_id, "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False, "metadata": [{"key": "track", "value": label}],
        "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "triangles": [], "texts": [], "models": [],
        "lines": [{"type": 0, "pose": pose(0, 0, 0), "thickness": 2.0, "scale_invariant": True,
                   "points": [{"x": float(x), "y": float(y), "z": float(z)} for x, y, z in pts],
                   "color": color(*rgb, 1.0), "colors": [], "indices": []}]}]}


class _Sorted:
    """Collects encoded messages and writes them to a Recording in log-time order (MCAP
    readers, Foxglove among them, read time-ordered chunks fastest)."""

    def __init__(self) -> None:
        self.msgs: list[tuple[int, int, str, str, bytes]] = []

    def write(self, topic: str, schema: str, ns: int, msg: dict) -> None:
        self.msgs.append((ns, len(self.msgs), topic, schema, encode(msg)))

    def flush(self, rec: Recording) -> None:
        for ns, _, topic, schema, data in sorted(self.msgs):
            rec.write(topic, schema, ns, data)


def _track(rec: _Sorted, prefix: str, label: str, t, pos, quat, rgb, path_updates: int, max_points: int,
           frame_id: str) -> int:
    ns = [to_ns(x) for x in t]
    for k in range(len(t)):
        rec.write(f"{prefix}/pose", "foxglove.PoseInFrame", ns[k], _pose_msg(ns[k], pos[k], quat[k], frame_id))
    upd = ros2.path_update_indices(len(t), path_updates)
    for i in upd:
        pts = pos[:i + 1][decimate(i + 1, max_points)]
        rec.write(f"{prefix}/path", "foxglove.SceneUpdate", ns[i], _line_update(ns[i], f"{prefix}/path", pts, rgb,
                                                                               frame_id, label))
    return len(upd)


def export_view(exp_root: str | Path, out: str | Path | None = None, path_updates: int = 100,
                max_path_points: int = 1500, frame_id: str = "world") -> dict:
    """Write the view MCAP of one experiment; return a summary (topics and message counts)."""
    exp = load_experiment(exp_root)
    out = Path(out) if out is not None else exp.artifacts / "export" / "view.mcap"
    traj_p = exp.stage_dir("localize") / "trajectory.parquet"
    if not traj_p.exists():
        raise StageInputError(f"{exp.root}: no localize/trajectory.parquet: run `uwbloc localize {exp.root}` first")
    traj = pq.read_table(traj_p)
    truth_p = exp.stage_dir("score") / "truth_track.parquet"
    anchors_p = exp.stage_dir("localize") / "anchors.parquet"
    t_all = _np(traj, "t")
    t0 = to_ns(float(np.nanmin(t_all))) if len(t_all) else 0
    summary: dict = {"file": out.name, "tracks": [], "truth": [], "anchor_sources": []}
    rec = _Sorted()
    # anchors: configured, then each estimating algorithm's
    groups: dict[str, list] = {}
    if anchors_p.exists():
        at = pq.read_table(anchors_p)
        for src, node, x, y, z in zip(_str(at, "algorithm"), _str(at, "node"), _np(at, "x"), _np(at, "y"),
                                      _np(at, "z")):
            if np.isfinite(x) and np.isfinite(y):
                groups.setdefault(src, []).append((node, x, y, z if np.isfinite(z) else 0.0))
    else:
        groups["config"] = [(a.id, a.x, a.y, a.z or 0.0) for a in exp.anchors if a.known and a.x is not None]
    ents = []
    for i, (src, rows) in enumerate(groups.items()):
        rgba = (0.85, 0.1, 0.1, 1.0) if src == "config" else (*PALETTE[i % len(PALETTE)], 0.8)
        ents += anchor_scene(t0, rows, frame_id, rgba=rgba, prefix=f"anchor/{src}")["entities"]
        summary["anchor_sources"].append(src)
    rec.write("/view/anchors", "foxglove.SceneUpdate", t0, {"deletions": [], "entities": ents})

    alg, tag = _str(traj, "algorithm"), _str(traj, "tag")
    pos = np.c_[_np(traj, "x"), _np(traj, "y"), _np(traj, "z")]
    vel = np.c_[[_np(traj, c) for c in ("vx", "vy", "vz")]].T
    algs = list(dict.fromkeys(alg.tolist()))
    for a, g in dict.fromkeys(zip(alg.tolist(), tag.tolist())):
        idx = np.nonzero((alg == a) & (tag == g) & np.isfinite(t_all))[0]
        idx = idx[np.argsort(t_all[idx], kind="stable")]
        q = ros2.yaw_quaternions(ros2.heading(t_all[idx], pos[idx], vel[idx]))
        rgb = PALETTE[algs.index(a) % len(PALETTE)]
        n_paths = _track(rec, f"/view/{a}/{g}", f"{a}/{g}", t_all[idx], pos[idx], q, rgb, path_updates,
                         max_path_points, frame_id)
        summary["tracks"].append({"algorithm": a, "tag": g, "poses": int(len(idx)), "path_messages": n_paths})
    if truth_p.exists():
        tt = pq.read_table(truth_p)
        tg, t = _str(tt, "tag"), _np(tt, "t")
        tp = np.c_[_np(tt, "x"), _np(tt, "y"), _np(tt, "z")]
        tp[:, 2] = np.where(np.isfinite(tp[:, 2]), tp[:, 2], 0.0)
        tv = np.c_[_np(tt, "vx"), _np(tt, "vy"), _np(tt, "vz")]
        for g in dict.fromkeys(tg.tolist()):
            idx = np.nonzero(tg == g)[0]
            idx = idx[np.argsort(t[idx], kind="stable")]
            q = ros2.yaw_quaternions(ros2.heading(t[idx], tp[idx], tv[idx]))
            n_paths = _track(rec, f"/view/truth/{g}", f"truth/{g}", t[idx], tp[idx], q, TRUTH_RGB, path_updates,
                             max_path_points, frame_id)
            summary["truth"].append({"tag": g, "poses": int(len(idx)), "path_messages": n_paths})
    with Recording(out, stage="export", metadata={"experiment": exp.name, "view": "foxglove"}) as r:
        rec.flush(r)
        summary["messages"] = r.count
    return summary
