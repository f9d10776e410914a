"""The PCRLB's compiled recursion (kernels.bound_forward_nb + rts_nb, used by
pcrlb.kind_bounds) against the numpy loop it replaced, kept here as the reference: the same
steps, F P F^T + Q, the scalar covariance update and the RTS covariance pass written with
numpy matrix products and an explicit inverse. Equal to 1e-9 relative on every set, for both
motion models, 2D and 3D, simultaneous and slotted ranges."""

from __future__ import annotations

import numpy as np
import pytest

from uwbloc.core import simulate
from uwbloc.core.estimators import pcrlb
from uwbloc.core.estimators.api import EstimatorInput
from uwbloc.core.estimators.motion import process_noise, transition
from uwbloc.core.estimators.ranging import predicted_ranges


def _reference(st, sk, sj, pos, A, dz, sigma, P0, t_init, D, acc, model):
    S = 2 * D
    m = len(st)
    Pp, Pf = np.zeros((m, S, S)), np.zeros((m, S, S))
    Pb, t_prev = P0.copy(), t_init
    for i in range(m):
        dt = st[i] - t_prev
        if dt > 0:
            F = transition(dt, D)
            Pb = F @ Pb @ F.T + process_noise(dt, D, acc, model)
            t_prev = st[i]
        Pp[i] = Pb
        j = sj[i]
        if j >= 0:
            pp = pos[i]
            hh = predicted_ranges(pp[None, :D], A[[j]], dz[[j]], D)[0]
            Hr = np.zeros((1, S))
            Hr[0, :D] = (pp[:D] - A[j, :D]) / max(hh[0], 1e-9)
            s_ = float((Hr @ Pb @ Hr.T)[0, 0]) + sigma[sk[i], j] ** 2
            K = Pb @ Hr.T / s_
            Pb = Pb - K @ Hr @ Pb
            Pb = 0.5 * (Pb + Pb.T)
        Pf[i] = Pb
    Ps = Pf.copy()
    for i in range(m - 2, -1, -1):
        F = transition(max(st[i + 1] - st[i], 0.0), D)
        C = Pf[i] @ F.T @ np.linalg.inv(Pp[i + 1])
        Ps[i] = Pf[i] + C @ (Ps[i + 1] - Pp[i + 1]) @ C.T
    return Pp, Pf, Ps


def _case(seed, dimension, **kw):
    p = simulate.SimParams(seed=seed, bias=False, n_points=300, dimension=dimension, **kw)
    s = simulate.simulate_localization(p)
    nodes = list(p.nodes)
    A = np.array([(list(s.anchors[n]) + [0.0, 0.0])[:3] for n in nodes], float)
    n = len(s.t_package)
    tn = np.where(np.isfinite(s.d_meas), s.t_meas, np.nan)
    inp = EstimatorInput(tag="T1", t_set=s.t_package.copy(), t_node=tn, d=s.d_meas.copy(),
                         sigma=np.full((n, len(nodes)), 0.1), anchors=A, anchor_known=np.ones(len(nodes), bool),
                         anchor_ids=nodes, dimension=dimension, slot_s=p.slot_s, set_index=np.arange(n))
    sim = simulate.describe(p)
    if dimension == 3:   # the walk is planar; the truth samples carry the tag's z (as localize reads them)
        return inp, sim, pcrlb.truth_interpolator(sim, s.truth_t, s.truth_pos, s.truth_vel)
    return inp, sim, pcrlb.truth_interpolator(sim, s.walk.t, s.walk.pos, s.walk.vel)


@pytest.mark.parametrize("seed,dimension,kw", [
    (3, 2, {}), (4, 2, {"motion_model": "dwna"}), (5, 2, {"slot_s": 0.0}), (6, 3, {}),
])
def test_compiled_bound_equals_the_numpy_recursion(seed, dimension, kw, monkeypatch):
    inp, sim, truth_at = _case(seed, dimension, **kw)
    seen = {}

    def forward(st, sk, sj, pos, A, dz, sigma, P0, t_init, D, acc, model):
        seen["args"] = (st, sk, sj, pos, A, dz, sigma, P0, t_init, D, acc, model)
        return real_forward(st, sk, sj, pos, A, dz, sigma, P0, t_init, D, acc, model)

    real_forward = pcrlb.bound_forward_nb
    monkeypatch.setattr(pcrlb, "bound_forward_nb", forward)     # to see the steps the stage builds
    got = pcrlb.kind_bounds(inp, truth_at, sim, {"init_vel_sigma": 1.0})
    st, sk, sj, pos, A, dz, sigma, P0, t_init, D, acc, model = seen["args"]
    assert len(st) > 1000 and np.any(sj >= 0) and np.any(sj < 0)
    Pp, Pf, Ps = _reference(st, sk, sj, pos, A, dz, sigma, P0, t_init, D, acc, model)
    at_set = np.nonzero(sj < 0)[0]
    for kind, ref in (("filter", Pf), ("smoother", Ps)):
        want = np.trace(ref[at_set][:, :D, :D], axis1=1, axis2=2)
        have = np.trace(got[kind][sk[at_set]], axis1=1, axis2=2)
        assert np.all(np.isfinite(have)) and len(have) > 200
        assert np.max(np.abs(have - want) / want) < 1e-9, kind
    # the smoothing bound is the tighter one
    assert np.all(np.trace(got["smoother"][sk[at_set]], axis1=1, axis2=2)
                  <= np.trace(got["filter"][sk[at_set]], axis1=1, axis2=2) + 1e-15)
