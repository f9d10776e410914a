"""localize.mcap's path message per track: every pose up to ``[localize] path_max_poses``,
evenly decimated beyond it (first and last kept), also when the track is written a time chunk
at a time."""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from conftest import run_cli_inprocess
from uwbloc.io.mcap_io import read_messages


def _tracks(folder):
    """{track topic base: (its /pose positions in order, its /path positions)} from localize.mcap."""
    poses, paths = defaultdict(list), {}
    for topic, schema, _, msg in read_messages(folder / "artifacts" / "localize" / "localize.mcap"):
        base, _, leaf = topic.rpartition("/")
        if schema == "foxglove.PoseInFrame" and leaf == "pose":
            poses[base].append(tuple(msg["pose"]["position"].values()))
        elif schema == "foxglove.PosesInFrame":
            assert base not in paths, f"two path messages on {topic}"
            paths[base] = [tuple(p["position"].values()) for p in msg["poses"]]
    assert set(paths) == set(poses) and paths
    return {b: (poses[b], paths[b]) for b in poses}


def test_the_path_message_holds_every_pose_up_to_the_cap_and_is_decimated_evenly_beyond(tmp_path, monkeypatch):
    from uwbloc.io.building_experiment import BuildingOptions, write_building
    from uwbloc.pipeline import localize

    e = tmp_path / "bd"
    write_building(e, BuildingOptions(seed=5, tags=2, hours=100 / 3600))   # 2 tags of 1000 sets
    cfg = e / "experiment.toml"
    cfg.write_text(cfg.read_text().replace('algorithms = ["ekf-separated"]',
                                           'algorithms = ["ekf-separated", "rts"]'))
    run_cli_inprocess("run", e, "--until", "localize", "-q")
    whole = _tracks(e)
    assert len(whole) == 4
    for base, (poses, path) in whole.items():   # under the cap (32768): the path is the track
        assert len(poses) > 900 and path == poses, base

    monkeypatch.setattr(localize, "CHUNK_SETS", 150)   # the filters' tracks written in pieces of 150 sets
    cap = 37
    run_cli_inprocess("localize", e, "--set", f"path_max_poses={cap}", "-q")
    capped = _tracks(e)
    assert capped.keys() == whole.keys()
    for base, (poses, path) in capped.items():
        assert poses == whole[base][0], base                     # every estimate is still on /pose
        assert len(path) == cap and path[0] == poses[0] and path[-1] == poses[-1], base
        # a subsequence of the poses at evenly spaced indices: steps differ by at most one
        idx, at = [], 0
        for p in path:
            at = poses.index(p, at)
            idx.append(at)
        steps = np.diff(idx)
        assert steps.min() >= 1 and steps.max() - steps.min() <= 1, (base, steps)

    bad = run_cli_inprocess("localize", e, "--set", "path_max_poses=1", check=False)
    assert bad.returncode == 2 and "localize.path_max_poses" in bad.stderr
