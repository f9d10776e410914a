"""Rigid-body estimators (rigid-ekf / rigid-rts) and the rigid-body geometry helpers,
checked against a known synthetic truth (3 tags on a turning body, 8 anchors)."""

from __future__ import annotations

import numpy as np

from uwbloc.core import rigid_body as rb
from uwbloc.core.estimators import api

ANCHORS = np.array([[-3.4, 3.0, 1.04], [0.0, 3.0, 1.04], [3.6, 3.0, 1.05], [3.6, 0.0, 1.04], [3.6, -3.0, 1.04],
                    [0.0, -3.0, 1.04], [-3.5, -3.0, 1.04], [-3.5, 0.0, 1.05]])
LEVERS = np.array([[-0.07, -0.14, 0.0], [-0.075, 0.14, 0.0], [0.20, 0.145, 0.0]])
HEIGHT = 0.97


def _scene(seed=3, n=1500, sigma=0.04):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.01 + 100.0
    w = 2 * np.pi / 12.0
    pos = np.c_[2.0 * np.cos(w * (t - 100)), 1.5 * np.sin(w * (t - 100)), np.full(n, HEIGHT)]
    vel = np.gradient(pos[:, :2], t, axis=0)
    yaw = np.unwrap(np.arctan2(vel[:, 1], vel[:, 0]))
    q = rb.quat_from_yaw(yaw)
    inputs, truth = [], []
    for j, lev in enumerate(LEVERS):
        tp = rb.tag_positions(pos, q, lev)
        d = np.linalg.norm(tp[:, None, :] - ANCHORS[None], axis=2) + rng.normal(0, sigma, (n, 8))
        d[rng.random((n, 8)) < 0.05] = np.nan
        inputs.append(api.EstimatorInput(tag=f"t{j}", t_set=t.copy(), t_node=np.tile(t[:, None], (1, 8)), d=d,
                                         sigma=np.full((n, 8), sigma), anchors=ANCHORS, anchor_known=np.ones(8, bool),
                                         anchor_ids=[f"a{i}" for i in range(8)], dimension=2, tag_height=HEIGHT,
                                         slot_s=0.0, set_index=np.arange(n) * 3 + j))
        truth.append(tp)
    return inputs, truth, yaw


def _rmse(res, tp):
    e = np.hypot(res.pos[:, 0] - tp[res.set_row, 0], res.pos[:, 1] - tp[res.set_row, 1])
    return float(np.sqrt(np.mean(e[100:] ** 2)))


def test_rigid_rts_beats_per_tag_filter_on_known_truth():
    api.load_algorithms()
    inputs, truth, _ = _scene()
    prm = {"accel_sigma": 0.5, "lever_arms": {f"t{j}": list(LEVERS[j]) for j in range(3)}}
    fn = api.get_algorithm("rigid-rts")
    assert api.info("rigid-rts").multi_tag
    res = fn(inputs, prm)
    ekf = api.get_algorithm("rigid-ekf")(inputs, prm)
    per_tag = [api.get_algorithm("ekf-normal")(inp, {"accel_sigma": 0.5}) for inp in inputs]
    for inp, r in zip(inputs, res):
        r.validate(inp)
        assert len(r.t) == inp.n_sets and r.smoothed
    rr = np.mean([_rmse(r, tp) for r, tp in zip(res, truth)])
    re = np.mean([_rmse(r, tp) for r, tp in zip(ekf, truth)])
    rp = np.mean([_rmse(r, tp) for r, tp in zip(per_tag, truth)])
    # 24 ranges per body update instead of 8: clearly better than the per-tag EKF
    assert rr < re < rp
    assert rr < 0.6 * rp and rr < 0.02
    # the tags' outputs keep the body geometry: distance between tags 0 and 1
    d01 = np.linalg.norm(res[0].pos[:, :2] - res[1].pos[:, :2], axis=1)
    assert np.allclose(d01, np.linalg.norm(LEVERS[0, :2] - LEVERS[1, :2]), atol=1e-9)


def test_conventions_and_slerp():
    yaw = np.array([0.3, -2.0, 3.0])
    assert np.allclose(rb.yaw_from_quat(rb.quat_from_yaw(yaw)), yaw)
    # a body frame flipped about a horizontal axis at angle phi: heading 2*phi
    phi = 0.4
    c = np.array([[0.0, np.cos(phi), np.sin(phi), 0.0]])
    assert np.allclose(rb.yaw_from_quat(rb.quat_from_components(c, "flipped-yaw")), 2 * phi)
    R = rb.rotation_matrices(rb.quat_from_components(c, "wxyz"))[0]
    assert np.allclose(R @ [0, 0, 1], [0, 0, -1])          # literal reading: upside down
    q = rb.slerp_quats(np.array([0.0, 1.0]), rb.quat_from_yaw(np.array([0.0, 1.0])), np.array([0.25, 0.5]))
    assert np.allclose(rb.yaw_from_quat(q), [0.25, 0.5])


def test_lever_arm_fit_recovers_a_wrong_lever_arm():
    inputs, truth, yaw = _scene(seed=5, n=1200, sigma=0.03)
    t = inputs[0].t_set
    w = 2 * np.pi / 12.0
    pos = np.c_[2.0 * np.cos(w * (t - 100)), 1.5 * np.sin(w * (t - 100)), np.full(len(t), HEIGHT)]
    ranges = np.stack([inp.d for inp in inputs], axis=2) + 0.15     # + a constant link bias
    wrong = LEVERS.copy()
    wrong[0, :2] += [0.03, -0.04]
    fits = rb.fit_lever_arms([rb.Poses(pos, yaw, ranges, "run")], ANCHORS, wrong)
    assert np.allclose(fits[0].estimate[:2], LEVERS[0, :2], atol=0.01)
    assert fits[0].improvement > 0.1
    assert fits[1].shift_m < 0.01 and abs(fits[1].improvement) < 0.02


def test_shared_forward_pass_gives_what_a_fresh_pass_gives():
    """rigid-rts after rigid-ekf on the same inputs reuses the forward pass (rigid_body._LAST):
    its results equal a run with the memo cleared, and an input changed in place in between
    is a new pass, not a stale one."""
    from uwbloc.core.estimators import rigid_body as erb

    api.load_algorithms()
    inputs, _, _ = _scene(seed=5, n=600)
    prm = {"accel_sigma": 0.5, "lever_arms": {f"t{j}": list(LEVERS[j]) for j in range(3)}}
    ekf, rts = api.get_algorithm("rigid-ekf"), api.get_algorithm("rigid-rts")
    ekf(inputs, prm)
    shared = rts(inputs, prm)
    erb._LAST = None
    fresh = rts(inputs, prm)
    for a, b in zip(shared, fresh):
        assert np.array_equal(a.pos, b.pos, equal_nan=True) and np.array_equal(a.status, b.status)
        assert a.status is not b.status
    before = ekf(inputs, prm)[0].pos.copy()
    inputs[0].d[:, 0] += 0.5          # in place: the same objects, other ranges
    after = ekf(inputs, prm)[0].pos
    assert not np.allclose(before[100:], after[100:])
