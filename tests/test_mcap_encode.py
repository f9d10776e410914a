"""uwbloc.io.mcap_encode formats bulk MCAP messages from columns; each must be byte for byte
what mcap_io.encode (compact json.dumps, NaN/inf as null) gives for the same message as a dict,
so that moving a stage onto the column encoders changes no recording."""

from __future__ import annotations

import json

import numpy as np
import pytest

from uwbloc.io import mcap_encode as menc
from uwbloc.io.mcap_io import encode, to_ns
from uwbloc.schemas.foxglove import pose, time_msg


def _floats(rng, n):
    """Ordinary values of many magnitudes, and the awkward ones (NaN, +-inf, -0.0, 1e-05, huge)."""
    v = rng.normal(size=n) * 10.0 ** rng.integers(-8, 9, size=n)
    special = np.array([np.nan, np.inf, -np.inf, -0.0, 0.0, 1e-05, 1e300, 5e-324, 0.1, 2.0 ** 53])
    k = min(n, len(special))
    v[:k] = special[:k]
    rng.shuffle(v)
    return v


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_poses_and_times_equal_json_dumps(seed):
    rng = np.random.default_rng(seed)
    n = 200
    pos = np.column_stack([_floats(rng, n) for _ in range(3)])
    quat = np.column_stack([_floats(rng, n) for _ in range(4)])
    t = np.abs(rng.normal(size=n)) * 10.0 ** rng.integers(-3, 10, size=n)
    t[:3] = (0.0, -1.0, 1.5e-9)
    t_ns = menc.ns(t)
    assert t_ns.tolist() == [to_ns(float(x)) for x in t]
    ts = menc.times(t_ns)
    assert ts == [json.dumps(time_msg(x), separators=(",", ":")) for x in t_ns.tolist()]
    variants = ((menc.poses(pos), lambda i: pose(*pos[i])),
                (menc.poses(pos, quat), lambda i: pose(*pos[i], tuple(map(float, quat[i])))),
                (menc.poses(pos[:, :2]), lambda i: pose(pos[i, 0], pos[i, 1])))   # 2D: z = 0.0
    for texts, ref in variants:
        msgs = menc.pose_in_frame(ts, texts, frame_id="w\u00f6rld")
        for i in range(n):
            assert msgs[i] == encode({"timestamp": time_msg(int(t_ns[i])), "frame_id": "w\u00f6rld", "pose": ref(i)})
    path = menc.poses_in_frame(ts[-1], menc.poses(pos))
    assert path == encode({"timestamp": time_msg(int(t_ns[-1])), "frame_id": "world",
                           "poses": [pose(*pos[i]) for i in range(n)]})


def test_two_dimensional_positions_get_z_zero():
    pos = np.array([[1.0, 2.0], [np.nan, 3.5]])
    ts = menc.times(np.array([1, 2]))
    assert menc.pose_in_frame(ts, menc.poses(pos)) == [
        encode({"timestamp": time_msg(k + 1), "frame_id": "world", "pose": pose(*p)}) for k, p in enumerate(pos)]


@pytest.mark.parametrize("seed", [0, 1])
def test_innovations_and_errors_equal_json_dumps(seed):
    rng = np.random.default_rng(seed)
    n, m = 150, 5
    nodes = ["A1", 'q"uote', "ünï", "back\\slash", "new\nline"]
    t_ns = rng.integers(0, 10 ** 12, size=n)
    ts = menc.times(t_ns)
    si = rng.integers(0, 10 ** 9, size=n)
    nis, sig = _floats(rng, n), _floats(rng, n)
    dof, used, rej = (rng.integers(0, 9, size=n) for _ in range(3))
    inn = _floats(rng, n * m).reshape(n, m)
    status = rng.integers(0, 4, size=(n, m))
    names = {0: "used", 1: "missing", 2: "gated", 3: "downweighted"}
    got = menc.innovations(ts, "ekf-<b>", "T\u00e91", si, nis, dof, used, rej, nodes, inn, status, names, sig)
    for i in range(n):
        ref = {"timestamp": time_msg(int(t_ns[i])), "algorithm": "ekf-<b>", "tag": "T\u00e91", "set_index": int(si[i]),
               "nis": float(nis[i]), "nis_dof": int(dof[i]), "n_used": int(used[i]), "n_rejected": int(rej[i]),
               "nodes": nodes, "innovation_m": [float(v) for v in inn[i]], "status": [names[c] for c in status[i]],
               "sigma_pos_m": float(sig[i])}
        assert got[i] == encode(ref)
    cols = [_floats(rng, n) for _ in range(5)]
    errs = menc.position_errors(ts, "rts", "T1", *cols)
    for i in range(n):
        ref = {"timestamp": time_msg(int(t_ns[i])), "algorithm": "rts", "tag": "T1", "error_m": float(cols[0][i]),
               "ex": float(cols[1][i]), "ey": float(cols[2][i]), "ez": float(cols[3][i]),
               "vel_error_mps": float(cols[4][i])}
        assert errs[i] == encode(ref)


def test_range_messages_equal_json_dumps():
    rng = np.random.default_rng(3)
    d = _floats(rng, 6).tolist()
    valid = [True, False, True, True, False, True]
    nodes = ["A", "B\u00e9", "C", "D", "E", "F"]
    ts = menc.times(np.array([123_456_789_012]))[0]
    got = menc.range_set(ts, 7, menc.jstr("T\"1"), ",".join(menc.jstr(x) for x in nodes), menc.nums(d),
                         ["true" if v else "false" for v in valid], 42)
    assert got == encode({"timestamp": time_msg(123_456_789_012), "set_index": 7, "tag": "T\"1", "nodes": nodes,
                          "distance_m": d, "valid": valid, "line": 42})

@pytest.mark.parametrize("n", [0, 1, 6, 5000])
def test_range_messages_from_columns_equal_json_dumps(n):
    """stamp's uwbloc.Range messages, built column-wise (polars), for awkward floats, times,
    set indices, escaped and non-ASCII ids and reasons, code -1 (the last text)."""
    rng = np.random.default_rng(n)
    d = _floats(rng, n)
    t_ns = rng.integers(0, 2 ** 62, n)
    t_ns[: min(n, 2)] = [0, 999_999_999][: min(n, 2)]
    k = rng.integers(-3, 2 ** 62, n)
    valid = rng.random(n) < 0.7
    pairs = [("T1", "A\u00e9"), ('T"2', "0x\\2"), ("\u00fc", "n\t")]
    tag_node = ['"tag":' + menc.jstr(a) + ',"node":' + menc.jstr(b) for a, b in pairs]
    tn_code = rng.integers(-1, len(pairs), n)
    reasons = ["late", "x\ty", None]
    r_code = rng.integers(-1, 2, n)
    got = menc.range_msgs(t_ns, k, tag_node, tn_code, d, valid, ["null" if r is None else menc.jstr(r) for r in reasons],
                          r_code)
    want = [encode({"timestamp": time_msg(int(t)), "set_index": int(i), "tag": pairs[c][0], "node": pairs[c][1],
                    "distance_m": float(x), "valid": bool(v), "reason": reasons[rc]})
            for t, i, c, x, v, rc in zip(t_ns, k, tn_code, d, valid, r_code)]
    assert len(got) == n and got == want


@pytest.mark.parametrize("threshold", [1000, 10 ** 9])   # polars, repr (unless polars is loaded)
def test_long_columns_format_as_repr_on_both_paths(monkeypatch, threshold):
    """nums() hands long columns to polars (positional range only) and keeps repr for the rest;
    both paths give json.dumps' text for every value, the range edges included."""
    rng = np.random.default_rng(7)
    v = rng.normal(size=60_000) * 10.0 ** rng.integers(-30, 31, size=60_000)
    edges = [1e-4, np.nextafter(1e-4, 0), np.nextafter(1e-4, 1), 1e16, np.nextafter(1e16, 0), -0.0, 0.0,
             5e-324, 2.2250738585072014e-308, 1.7976931348623157e308, np.nan, np.inf, -np.inf, 0.1, 100.0,
             123456789.123, -1e-05, 2.0 ** 53, 1.5]
    v[:len(edges)] = edges
    monkeypatch.setattr(menc, "_POLARS_MIN", threshold)
    monkeypatch.setattr(menc, "_repr_count", 0)
    want = [json.dumps(x) if np.isfinite(x) else "null" for x in v.tolist()]
    assert menc.nums(v) == want
