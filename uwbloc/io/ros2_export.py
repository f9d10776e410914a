"""An experiment's results as ROS 2 messages (``uwbloc export ros2 EXP``).

Reads the artifacts only (``localize/trajectory.parquet``, ``localize/anchors.parquet``,
``score/errors.parquet``, ``score/truth_track.parquet``, ``score/scores.json``) and writes
``artifacts/export/ros2.mcap`` (ros2 profile, CDR; see :mod:`uwbloc.io.ros2`) and
``artifacts/export/ros2.json`` (every topic with the ids it stands for, message counts and
the ``evo_ape`` command that reproduces each score). Topics (ids made ROS-safe by
:func:`uwbloc.io.ros2.topic_token`):

``/uwbloc/<alg>/<tag>/pose``       geometry_msgs/msg/PoseStamped, every estimate (UWB clock)
``/uwbloc/<alg>/<tag>/path``       nav_msgs/msg/Path growing with time (``path_updates`` times)
``/uwbloc/<alg>/<tag>/reference``  PoseStamped: the ground truth the scorer associated with
                                   each scored estimate, at the estimate's own stamp
                                   (interpolated, clock offset and lever arm applied)
``/uwbloc/truth/<tag>/pose|path``  the ground truth at its own rate, on the UWB clock
``/uwbloc/anchors/<src>/<node>``   PoseStamped, one message: ``config`` (surveyed) or an
                                   algorithm that estimated the anchor

Orientation: estimates and truth carry no orientation in our tables, so it is the heading
(:func:`uwbloc.io.ros2.heading`: from the velocity, else the direction of motion) as a yaw
quaternion; anchors have the identity.

``evo_ape bag2 ros2.mcap REF EST --t_max_diff 1e-6`` (plus ``--project_to_plane xy`` for a
2D score) with REF = ``.../reference`` and EST = ``.../pose`` compares exactly the pairs
the scorer compared, so its RMSE is ``scores.json`` ``rmse_m`` (tests/test_ros2.py).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from uwbloc.config import load_experiment
from uwbloc.errors import StageInputError
from uwbloc.io import atomic
from uwbloc.io import ros2

DEFAULT_PATH_UPDATES = 10  # a Path carries every pose so far: CDR-serializing it dominates the export time


def _np(tab, name: str) -> np.ndarray:
    return np.asarray(tab.column(name).to_numpy(zero_copy_only=False), dtype=float)


def _str(tab, name: str) -> np.ndarray:
    return np.asarray(tab.column(name).cast(pa.string()).to_pylist(), dtype=object)


def _groups(*keys: np.ndarray) -> list[tuple]:
    return list(dict.fromkeys(zip(*(k.tolist() for k in keys))))


def export_ros2(exp_root: str | Path, out: str | Path | None = None, path_updates: int = DEFAULT_PATH_UPDATES,
                frame_id: str = "world") -> dict:
    """Write the ROS 2 MCAP of one experiment; return the manifest (also written as
    ``<out stem>.json`` beside it). ``out`` defaults to ``EXP/artifacts/export/ros2.mcap``."""
    exp = load_experiment(exp_root)
    out = Path(out) if out is not None else exp.artifacts / "export" / "ros2.mcap"
    traj_p = exp.stage_dir("localize") / "trajectory.parquet"
    if not traj_p.exists():
        raise StageInputError(f"{exp.root}: no localize/trajectory.parquet: run `uwbloc localize {exp.root}` first")
    traj = pq.read_table(traj_p)
    score_dir = exp.stage_dir("score")
    errors = pq.read_table(score_dir / "errors.parquet") if (score_dir / "errors.parquet").exists() else None
    truth = pq.read_table(score_dir / "truth_track.parquet") if (score_dir / "truth_track.parquet").exists() else None
    scores = json.loads((score_dir / "scores.json").read_text()) if (score_dir / "scores.json").exists() else {}
    anchors_p = exp.stage_dir("localize") / "anchors.parquet"

    topics: dict[str, dict] = {}
    evo: dict[str, dict] = {}
    t_all = _np(traj, "t")
    t_first = float(np.nanmin(t_all)) if len(t_all) else 0.0

    with ros2.Ros2McapWriter(out) as w:
        # anchors first (one message each, at the first estimate's time)
        if anchors_p.exists():
            at = pq.read_table(anchors_p)
            rows = [(s, n, x, y, z) for s, n, x, y, z in zip(_str(at, "algorithm"), _str(at, "node"), _np(at, "x"),
                                                             _np(at, "y"), _np(at, "z"))]
        else:
            rows = [("config", a.id, a.x, a.y, a.z) for a in exp.anchors if a.known and a.x is not None]
        for src, node, x, y, z in rows:
            if x is None or not (np.isfinite(x) and np.isfinite(y)):
                continue
            z = 0.0 if z is None or not np.isfinite(z) else z
            topic = f"/uwbloc/anchors/{ros2.topic_token(src)}/{ros2.topic_token(node)}"
            ns = ros2.to_ns(t_first)
            w.write_raw(topic, ros2.POSE_STAMPED, ns, ros2.pose_stamped_cdr(ns, (x, y, z), (0.0, 0.0, 0.0, 1.0), frame_id))
            topics[topic] = {"kind": "anchor", "source": src, "node": node}

        # estimates
        alg, tag = _str(traj, "algorithm"), _str(traj, "tag")
        pos = np.c_[_np(traj, "x"), _np(traj, "y"), _np(traj, "z")]
        vel = np.c_[[_np(traj, c) if c in traj.column_names else np.full(len(t_all), np.nan) for c in ("vx", "vy", "vz")]].T
        for a, g in _groups(alg, tag):
            idx = np.nonzero((alg == a) & (tag == g) & np.isfinite(t_all))[0]
            idx = idx[np.argsort(t_all[idx], kind="stable")]
            t = t_all[idx]
            q = ros2.yaw_quaternions(ros2.heading(t, pos[idx], vel[idx]))
            prefix = f"/uwbloc/{ros2.topic_token(a)}/{ros2.topic_token(g)}"
            ros2.write_track(w, prefix, t, pos[idx], q, path_updates, frame_id)
            topics[f"{prefix}/pose"] = {"kind": "estimate", "algorithm": a, "tag": g}
            topics[f"{prefix}/path"] = {"kind": "estimate_path", "algorithm": a, "tag": g}

        # the associated truth of every scored estimate
        if errors is not None:
            ea, eg, st = _str(errors, "algorithm"), _str(errors, "tag"), _str(errors, "status")
            et = _np(errors, "t")
            ref = np.c_[_np(errors, "truth_x"), _np(errors, "truth_y"), _np(errors, "truth_z")]
            estimated = set(_groups(alg, tag))
            for a, g in _groups(ea, eg):
                if (a, g) not in estimated:  # scored before a localize re-run that dropped it
                    continue
                idx = np.nonzero((ea == a) & (eg == g) & (st == "ok"))[0]
                idx = idx[np.argsort(et[idx], kind="stable")]
                prefix = f"/uwbloc/{ros2.topic_token(a)}/{ros2.topic_token(g)}"
                rp = ref[idx].copy()
                rp[:, 2] = np.where(np.isfinite(rp[:, 2]), rp[:, 2], 0.0)
                q = ros2.yaw_quaternions(ros2.heading(et[idx], rp))
                for ti, p, qq in zip(et[idx], rp, q):
                    ns = ros2.to_ns(ti)
                    w.write_raw(f"{prefix}/reference", ros2.POSE_STAMPED, ns, ros2.pose_stamped_cdr(ns, p, qq, frame_id))
                if len(idx) == 0:
                    continue
                topics[f"{prefix}/reference"] = {"kind": "reference", "algorithm": a, "tag": g}
                sc = scores.get(f"{a}/{g}", {})
                dims = int(sc.get("dimension", exp.dimension))
                cmd = ["evo_ape", "bag2", str(out.name), f"{prefix}/reference", f"{prefix}/pose", "--t_max_diff", "1e-6"]
                if dims == 2:
                    cmd += ["--project_to_plane", "xy"]
                evo[f"{a}/{g}"] = {"command": cmd, "rmse_m": sc.get("rmse_m"), "n": int(len(idx))}

        # the truth at its own rate
        if truth is not None:
            tg, tt = _str(truth, "tag"), _np(truth, "t")
            tp = np.c_[_np(truth, "x"), _np(truth, "y"), _np(truth, "z")]
            tv = np.c_[_np(truth, "vx"), _np(truth, "vy"), _np(truth, "vz")]
            for (g,) in _groups(tg):
                idx = np.nonzero(tg == g)[0]
                idx = idx[np.argsort(tt[idx], kind="stable")]
                p = tp[idx].copy()
                p[:, 2] = np.where(np.isfinite(p[:, 2]), p[:, 2], 0.0)
                q = ros2.yaw_quaternions(ros2.heading(tt[idx], p, tv[idx]))
                prefix = f"/uwbloc/truth/{ros2.topic_token(g)}"
                ros2.write_track(w, prefix, tt[idx], p, q, path_updates, frame_id)
                topics[f"{prefix}/pose"] = {"kind": "truth", "tag": g}
                topics[f"{prefix}/path"] = {"kind": "truth_path", "tag": g}
        counts, types = dict(w.counts), dict(w.types)

    for k in topics:
        topics[k].update(type=types.get(k), messages=counts.get(k, 0))
    manifest = {"experiment": exp.name, "file": out.name, "frame_id": frame_id, "path_updates": path_updates,
                "profile": "ros2", "encoding": "cdr", "topics": topics, "evo_ape": evo}
    atomic.write_text(out.with_suffix(".json"), json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return manifest
