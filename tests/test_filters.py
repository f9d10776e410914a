"""The estimators against filterpy, against the PCRLB on simulated data, and on outliers.

Bound checks use uwbloc.core.simulate (the thesis 7.1 set-up, 20 seeds, no calibration
bias so the Gaussian noise model holds) through tests/filters_helpers.py.
"""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter

from filters_helpers import seeds_figures, sim_input
from uwbloc.core.estimators import api, synthetic, tuning
from uwbloc.core.estimators.motion import MODELS, process_noise, transition
from uwbloc.core.estimators.params import DEFAULTS
from uwbloc.core.estimators.ranging import multilaterate, vertical_offsets

N_SEEDS = 20


def _rmse(res, truth_set):
    e = res.pos[:, :2] - truth_set[res.set_row]
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


def filterpy_track(inp: api.EstimatorInput, accel_sigma: float, init_pos_sigma=1.0, init_vel_sigma=1.0):
    """The normal-form EKF built from filterpy's ExtendedKalmanFilter (same model, same data)."""
    D = inp.dimension
    f = ExtendedKalmanFilter(dim_x=2 * D, dim_z=1)
    f.x = np.r_[inp.prior_pos[:D], inp.prior_vel[:D]].reshape(-1, 1)
    f.P = np.diag([init_pos_sigma**2] * D + [init_vel_sigma**2] * D)
    dz = vertical_offsets(inp.anchors, D, inp.tag_height)
    out = np.zeros((inp.n_sets, 2 * D))
    t_prev = inp.t_set[0]
    for k in range(inp.n_sets):
        dt = inp.t_set[k] - t_prev
        t_prev = inp.t_set[k]
        if dt > 0:
            f.F = transition(dt, D)
            f.Q = process_noise(dt, D, accel_sigma, MODELS[DEFAULTS.motion_model])  # the filters' default model
            f.predict()
        ok = np.isfinite(inp.d[k])
        if ok.any():
            A = inp.anchors[ok]

            def hx(x, A=A, dzz=dz[ok]):
                diff = x[:D, 0][None, :] - A[:, :D]
                return np.sqrt(np.sum(diff**2, axis=1) + dzz**2).reshape(-1, 1)

            def jac(x, A=A, dzz=dz[ok]):
                h = hx(x)[:, 0]
                H = np.zeros((len(A), 2 * D))
                H[:, :D] = (x[:D, 0][None, :] - A[:, :D]) / h[:, None]
                return H

            f.update(inp.d[k, ok].reshape(-1, 1), jac, hx, R=np.diag(inp.sigma[k, ok] ** 2))
        out[k] = f.x[:, 0]
    return out


def test_normal_form_equals_filterpy_ekf():
    run = synthetic.generate(3, n_sets=300, accel_sigma=0.1, x0=(75, 75, 0.2, 0.2), p_missing=0.2)
    inp = run.inp
    inp.d[10] = np.nan  # a set with no valid range: prediction only
    res = api.get_algorithm("ekf-normal")(inp, {"accel_sigma": 0.1})
    ref = filterpy_track(inp, 0.1)
    assert len(res.t) == inp.n_sets
    np.testing.assert_allclose(res.pos[:, :2], ref[res.set_row, :2], rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.vel[:, :2], ref[res.set_row, 2:], rtol=0, atol=1e-9)
    assert res.n_used[10] == 0 and np.isnan(res.nis[10])


@pytest.fixture(scope="module")
def normal_clean():
    return seeds_figures({"ekf-normal": {}, "ekf-robust": {}, "rts": {"base": "ekf-normal"}}, N_SEEDS, "normal",
                         slot_s=0.0)


def test_normal_form_within_5_percent_of_pcrlb(normal_clean):
    f = normal_clean
    ratio = f["ekf-normal"] / f["bound"]
    print(f"ekf-normal RMSE {f['ekf-normal']:.4f} m, PCRLB {f['bound']:.4f} m, ratio {ratio:.3f}")
    assert 0.9 < ratio <= 1.05
    # the robust filter loses little on clean data
    assert f["ekf-robust"] / f["bound"] <= 1.05


def test_smoother_below_filter_bound(normal_clean):
    f = normal_clean
    print(f"rts(ekf-normal) RMSE {f['rts']:.4f} m vs filter PCRLB {f['bound']:.4f} m")
    assert f["rts"] < 0.8 * f["bound"]


def test_separated_form_against_its_own_bound():
    f = seeds_figures({"ekf-separated": {}, "ekf-normal": {}, "rts": {}}, N_SEEDS, "separated")
    ratio = f["ekf-separated"] / f["bound"]
    print(f"slot 30 ms: ekf-separated {f['ekf-separated']:.4f} m, separated PCRLB {f['bound']:.4f} m "
          f"(ratio {ratio:.3f}); ekf-normal {f['ekf-normal']:.4f} m; rts {f['rts']:.4f} m")
    assert 0.9 < ratio <= 1.10
    # the 30 ms slots are real information the normal form throws away
    assert f["ekf-normal"] > 1.3 * f["ekf-separated"]
    assert f["rts"] < f["bound"]


def test_robust_within_1_5_of_clean_bound_with_10_percent_nlos(normal_clean):
    f = seeds_figures({"ekf-normal": {}, "ekf-robust": {}, "rts": {"base": "ekf-robust"}}, N_SEEDS, "normal",
                      slot_s=0.0, nlos_rate=0.1)
    clean = normal_clean["bound"]
    print(f"10% NLOS: ekf-robust {f['ekf-robust']:.4f} m ({f['ekf-robust'] / clean:.3f}x clean bound), "
          f"ekf-normal {f['ekf-normal']:.4f} m ({f['ekf-normal'] / clean:.2f}x), rts {f['rts']:.4f} m")
    assert f["bound"] == pytest.approx(clean)  # same walks and missing pattern: NLOS only adds excess
    assert f["ekf-robust"] <= 1.5 * clean
    assert f["ekf-normal"] > 5 * f["ekf-robust"]
    assert f["rts"] < f["ekf-robust"]


def _nlos_burst_input():
    run = synthetic.generate(5, n_sets=200, accel_sigma=0.1, x0=(75, 75, 0.3, 0.1), p_missing=0.0, sigma=0.05)
    inp = run.inp
    burst = slice(80, 100)  # node 0 NLOS for 10 s: +1.5 m
    inp.d[burst, 0] += 1.5
    return run, inp, burst


@pytest.mark.parametrize("alg,params,code", [("ekf-normal", {"gate_prob": 0.999}, api.GATED),
                                             ("ekf-robust", {}, api.DOWNWEIGHTED)])
def test_nlos_burst_rejected_then_readmitted(alg, params, code):
    run, inp, burst = _nlos_burst_input()
    res = api.get_algorithm(alg)(inp, {"accel_sigma": 0.1, **params})
    st = res.status[:, 0]
    assert np.all(st[burst] == code), st[burst]
    # re-admitted as soon as the bias is gone (a clean range beyond ~2.6 sigma may still be
    # down-weighted now and then: ~1 % of them)
    assert np.all(st[100:105] == api.USED) and np.mean(st[100:] == api.USED) >= 0.97
    assert np.mean(st[:80] == api.USED) >= 0.97
    err = np.linalg.norm(res.pos[:, :2] - run.truth_pos_set[res.set_row], axis=1)
    assert err[burst].max() < 0.2
    plain = api.get_algorithm("ekf-normal")(inp, {"accel_sigma": 0.1})
    perr = np.linalg.norm(plain.pos[:, :2] - run.truth_pos_set[plain.set_row], axis=1)
    assert perr[burst].max() > 3 * err[burst].max()
    rs = res.reasons()
    assert rs[85, 0] == api.STATUS_REASON[code] and rs[120, 0] is None


def test_separated_robust_readmits_after_burst():
    run = synthetic.generate(6, n_sets=200, accel_sigma=0.1, x0=(75, 75, 0.3, 0.1), p_missing=0.0, sigma=0.05,
                             slot_s=0.03, model=1)
    inp = run.inp
    inp.d[80:100, 2] += 2.0
    res = api.get_algorithm("ekf-separated-robust")(inp, {"accel_sigma": 0.1, "motion_model": "continuous"})
    assert np.all(res.status[80:100, 2] == api.DOWNWEIGHTED)
    after = res.status[100:, 2]
    assert np.all(after[:5] == api.USED) and np.mean(after == api.USED) >= 0.97
    err = np.linalg.norm(res.pos[:, :2] - run.truth_pos_set[res.set_row], axis=1)
    assert err.max() < 0.3


def test_tuning_grid_equals_separate_runs():
    run = synthetic.generate(1, n_sets=300, accel_sigma=0.1, x0=(75, 75, 0.2, 0.2))
    inp = run.inp
    qf, rf = [0.3, 1.0, 3.0], [0.5, 1.0, 2.0]
    tr = tuning.tune_grid(inp, {"accel_sigma": 0.1}, qf, rf, "rmse", run.truth_pos_set)
    assert len(tr.rows()) == 9
    for row in tr.rows():
        res = api.get_algorithm("ekf-normal")(inp, {"accel_sigma": 0.1, "q_factor": row["q_factor"],
                                                   "r_factor": row["r_factor"]})
        assert row["rmse_m"] == pytest.approx(_rmse(res, run.truth_pos_set), abs=1e-9)
        assert row["loglik"] == pytest.approx(res.extras["log_likelihood"], abs=1e-6)
    # on one 300-set run the RMSE surface is flat near the generating model (1, 1): the best
    # point is within a few per cent of it; the no-truth likelihood criterion picks (1, 1)
    rows = {(r["q_factor"], r["r_factor"]): r for r in tr.rows()}
    assert tr.rows()[tr.best]["rmse_m"] >= 0.95 * rows[(1.0, 1.0)]["rmse_m"]
    assert rows[(1.0, 1.0)]["rmse_m"] < rows[(3.0, 0.5)]["rmse_m"]
    # the robust variant goes through the per-point kernel: same figures as separate runs too
    rob = tuning.tune_grid(inp, {"accel_sigma": 0.1, "loss": "hampel"}, [1.0, 3.0], [1.0], "nis")   # ekf-robust's loss
    for row in rob.rows():
        res = api.get_algorithm("ekf-robust")(inp, {"accel_sigma": 0.1, "q_factor": row["q_factor"]})
        assert row["loglik"] == pytest.approx(res.extras["log_likelihood"], abs=1e-6)
    ll = tuning.tune_grid(inp, {"accel_sigma": 0.1}, qf, rf, "loglik")
    assert (ll.rows()[ll.best]["q_factor"], ll.rows()[ll.best]["r_factor"]) == (1.0, 1.0)
    assert np.all(np.isnan(ll.rmse))


def test_2d_with_known_heights_and_3d():
    A = np.array([[0, 0, 2.5], [20, 0, 0.3], [20, 20, 2.5], [0, 20, 0.3], [10, -5, 1.5]], float)
    run = synthetic.generate(2, n_sets=300, anchors=A, accel_sigma=0.02, x0=(8, 8, 0.03, 0.02), tag_height=1.0,
                             sigma=0.05, p_missing=0.1)
    res = api.get_algorithm("ekf-normal")(run.inp, {"accel_sigma": 0.02})
    assert _rmse(res, run.truth_pos_set) < 0.05
    assert 0.8 < res.extras["mean_nis_per_dof"] < 1.2
    assert np.all(res.pos[:, 2] == 1.0)
    # the planar model (heights ignored) is biased by the 0.5-1.5 m height differences: worse
    # track, and innovations inconsistent with the noise (NIS per dof ~1.7 instead of ~1)
    flat = run.inp
    flat.tag_height = None
    res_flat = api.get_algorithm("ekf-normal")(flat, {"accel_sigma": 0.02})
    assert _rmse(res_flat, run.truth_pos_set) > _rmse(res, run.truth_pos_set)
    assert res_flat.extras["mean_nis_per_dof"] > 1.4
    # 3D state: same data, z estimated
    run3 = synthetic.generate(2, n_sets=300, anchors=A, accel_sigma=0.02, x0=(8, 8, 1.0, 0.03, 0.02, 0.0), dim=3,
                              sigma=0.05, p_missing=0.0)
    res3 = api.get_algorithm("ekf-normal")(run3.inp, {"accel_sigma": 0.02})
    e3 = np.abs(res3.pos - run3.truth_pos_set[res3.set_row])
    rms = np.sqrt(np.mean(e3[50:] ** 2, axis=0))
    print(f"3D per-axis RMSE {rms}")
    assert np.all(rms[:2] < 0.05) and rms[2] < 0.3  # z is weaker: anchors span 2.2 m vertically


def test_multilateration_initialisation_without_prior():
    inp, s = sim_input(4)
    k = int(np.nonzero(np.isfinite(inp.d).sum(axis=1) >= 3)[0][0])
    inp.d[:k] = np.nan      # the first set with ranges fixes a position alone: the thesis' start
    res = api.get_algorithm("ekf-separated")(inp, {"accel_sigma": 0.1})
    assert res.extras["init"] == "multilateration"
    k0 = res.extras["init_set_row"]
    assert k0 >= k
    assert np.all(res.status[:k0][np.isfinite(inp.d[:k0])] == api.NOT_PROCESSED)
    assert res.set_row[0] == k0
    A = inp.anchors
    fit = multilaterate(inp.d[k0], inp.sigma[k0], A, np.zeros(4), 2)
    assert fit is not None and np.linalg.norm(fit[0] - s.walk.pos[k0]) < 0.2


def test_result_shapes_and_registry():
    api.load_algorithms()
    for name in ("ekf-normal", "ekf-separated", "ekf-robust", "ekf-separated-robust", "rts"):
        assert name in api.ALGORITHMS
    run = synthetic.generate(0, n_sets=50, accel_sigma=0.1, x0=(75, 75, 0.2, 0.2))
    for name in ("ekf-normal", "ekf-separated", "rts"):
        res = api.get_algorithm(name)(run.inp, {"accel_sigma": 0.1})
        res.validate(run.inp)
        assert np.all(np.isfinite(res.cov_pos[:, :2, :2]))
    with pytest.raises(ValueError, match="unknown filter parameter"):
        api.get_algorithm("ekf-normal")(run.inp, {"acel_sigma": 0.1})


def test_unknown_anchor_ranges_are_accounted_not_used():
    run = synthetic.generate(9, n_sets=100, accel_sigma=0.1, x0=(75, 75, 0.2, 0.2), p_missing=0.0,
                             anchors=np.vstack([synthetic.THESIS_ANCHORS, [[75.0, -20.0, 0.0]]]))
    inp = run.inp
    inp.anchor_known[4] = False
    inp.anchors[4] = np.nan
    res = api.get_algorithm("ekf-normal")(inp, {"accel_sigma": 0.1})
    assert np.all(res.status[:, 4] == api.NO_ANCHOR)
    assert np.all(res.reasons()[:, 4] == "anchor_unknown")
    assert np.all(res.n_used <= 4) and _rmse(res, run.truth_pos_set) < 0.2
    # nothing usable at all: no estimate, every range accounted for, no exception
    none = synthetic.generate(9, n_sets=20, accel_sigma=0.1, p_missing=0.0).inp
    none.prior_pos = None
    none.d[:, 1:] = np.nan
    r = api.get_algorithm("ekf-separated")(none, {"accel_sigma": 0.1})
    assert len(r.t) == 0 and r.extras["initialised"] is False
    assert np.all(r.status[:, 0] == api.NOT_PROCESSED) and np.all(r.status[:, 1:] == api.MISSING)


def test_chi2_quantile_equals_scipy_stats_without_importing_it():
    """filtering.chi2_ppf computes scipy.stats' chi2.ppf from scipy.special (the import of
    scipy.stats costs localize 0.5 s): the same floats, bit for bit, over the probabilities
    and dofs the estimators use (gates, the initial fit's test, NIS intervals)."""
    from scipy.stats import chi2

    from uwbloc.core.estimators.filtering import chi2_ppf

    for p in (0.0, 0.025, 0.5, 0.9, 0.95, 0.975, 0.99, 0.999, 0.9999, 1 - 1e-9):
        for k in (1, 2, 3, 4, 7, 100, 9354):
            assert chi2_ppf(p, k) == float(chi2.ppf(p, k)), (p, k)


@pytest.mark.parametrize("dim", [2, 3])
def test_rts_kernel_equals_filterpy_rts_smoother(dim):
    """The RTS backward pass (kernels.rts_nb, loops and an eliminated solve) against filterpy's
    KalmanFilter.rts_smoother on the same filtered states: uneven steps, one zero step."""
    from filterpy.kalman import KalmanFilter

    from uwbloc.core.estimators.kernels import rts_nb

    rng = np.random.default_rng(dim)
    S, E = 2 * dim, 300
    t = np.cumsum(rng.uniform(0.02, 0.3, E))
    t[120] = t[119]                      # two epochs at one time: F = I, Q = 0
    xf = rng.normal(size=(E, S))
    Pf = np.empty((E, S, S))
    for e in range(E):
        G = rng.normal(size=(S, S))
        Pf[e] = G @ G.T * 0.01 + np.eye(S) * 1e-3
    Fs = np.empty((E, S, S))
    Qs = np.empty((E, S, S))
    xp = np.empty((E, S))
    Pp = np.empty((E, S, S))
    xp[0], Pp[0], Fs[0], Qs[0] = xf[0], Pf[0], np.eye(S), np.zeros((S, S))
    for e in range(1, E):
        dt = t[e] - t[e - 1]
        Fs[e] = transition(dt, dim)
        Qs[e] = process_noise(dt, dim, 0.7, MODELS[DEFAULTS.motion_model]) if dt > 0 else np.zeros((S, S))
        xp[e] = Fs[e] @ xf[e - 1]
        Pp[e] = Fs[e] @ Pf[e - 1] @ Fs[e].T + Qs[e]
    xs, Ps = rts_nb(t, xf, Pf, xp, Pp, 0, dim, 0.7, 0)
    kf = KalmanFilter(dim_x=S, dim_z=1)
    xs_ref, Ps_ref, _, _ = kf.rts_smoother(xf.copy(), Pf.copy(), Fs, Qs)
    assert np.allclose(xs, xs_ref, rtol=1e-10, atol=1e-12)
    assert np.allclose(Ps, Ps_ref, rtol=1e-10, atol=1e-12)
    assert not np.allclose(xs[:-1], xf[:-1])     # it smoothed
    # e_first: epochs before it are left as filtered
    xs2, _ = rts_nb(t, xf, Pf, xp, Pp, 50, dim, 0.7, 0)
    assert np.array_equal(xs2[:50], xf[:50]) and np.allclose(xs2[50:], xs[50:])


def test_the_set_weights_cholesky_solves_like_lapack():
    """The robust set weights' written-out Cholesky (kernels._cholesky / _cholesky_solve, in
    place of numba's np.linalg calls) solves SPD systems of the filters' sizes to rounding, and
    reports a matrix that is not positive definite (the caller then takes np.linalg)."""
    from uwbloc.core.estimators import kernels

    rng = np.random.default_rng(12)
    for n in (2, 4, 6):
        for _ in range(50):
            M = rng.normal(size=(n, n))
            A = M @ M.T + 1e-3 * np.eye(n)
            b = rng.normal(size=n)
            C = np.empty((n, n))
            out = np.empty(n)
            assert kernels._cholesky(A, C)
            kernels._cholesky_solve(C, b, out)
            want = np.linalg.solve(A, b)
            assert np.allclose(out, want, rtol=1e-9, atol=1e-12 * np.abs(want).max())
        bad = np.diag(np.r_[1.0, -1.0, np.ones(n - 2)])
        assert not kernels._cholesky(bad, np.empty((n, n)))
        assert not kernels._cholesky(np.zeros((n, n)), np.empty((n, n)))


@pytest.mark.parametrize("loss,gate", [(0, np.inf), (1, 9.0), (2, 4.0)])
def test_update_on_a_span_with_reused_buffers_equals_the_one_set_update(loss, gate):
    """The filter loops' update (kernels.update_span_nb: ranges a0:b0 of whole arrays, work
    arrays reused from set to set) gives exactly the bits of the one-set update_nb on sliced
    copies, whatever an earlier, larger set left in the buffers."""
    from uwbloc.core.estimators import kernels

    rng = np.random.default_rng(5)
    dim, S_ = 2, 4
    anchors = np.array([[0.0, 0.0], [8.0, 0.0], [8.0, 6.0], [0.0, 6.0], [4.0, 9.0]])
    dz = np.full(5, 1.2)
    M = 40
    r_anchor = rng.integers(0, 5, M).astype(np.int64)
    pos = np.array([3.3, 2.2])
    r_d = np.hypot(np.linalg.norm(anchors[r_anchor] - pos, axis=1), dz[r_anchor]) + rng.normal(0.0, 0.1, M)
    r_d[[3, 10, 16]] += 2.5              # outliers, in the sets that have company
    r_var = rng.uniform(0.01, 0.09, M)
    bufs = kernels.update_scratch(8, S_)
    for b in bufs:                       # garbage left by an earlier set
        b[...] = rng.normal(size=b.shape) if b.dtype != np.bool_ else True
    outs = [np.full(M, 7, np.int8)] + [np.full(M, np.nan) for _ in range(4)]
    x0 = np.array([3.0, 2.5, 0.1, -0.2])
    P0 = np.diag([0.5, 0.4, 0.1, 0.1])
    for a0, b0 in [(0, 8), (8, 9), (9, 14), (14, 14), (14, 20)]:   # 8 ranges first: the buffers' size
        x1, P1 = x0.copy(), P0.copy()
        want = [o[a0:b0].copy() for o in outs]
        r1 = kernels.update_nb(x1, P1, r_anchor[a0:b0].copy(), r_d[a0:b0].copy(), r_var[a0:b0].copy(), anchors, dz,
                               dim, gate, loss, 1.5, 3, True, *want)
        x2, P2 = x0.copy(), P0.copy()
        r2 = kernels.update_span_nb(x2, P2, a0, b0, r_anchor, r_d, r_var, a0, anchors, dz, dim, gate, loss, 1.5, 3,
                                    True, *outs, *bufs)
        assert r1 == r2
        assert np.array_equal(x1, x2) and np.array_equal(P1, P2)
        for w, o in zip(want, outs):
            assert np.array_equal(w, o[a0:b0], equal_nan=True)
        if b0 > a0:
            assert not np.array_equal(x2, x0)   # it updated


@pytest.mark.parametrize("name", ["ekf-separated", "ekf-separated-robust", "ekf-robust"])
def test_a_pass_without_the_filtered_moments_gives_the_same_ranges_figures(name):
    """filter_pass(store_filt=False), what the noise identification's likelihood passes run:
    the filtered states and covariances are not kept, and every per-range and per-epoch figure
    (innovations, variances, statuses, weights, NIS) is the bits of the pass that keeps them."""
    from uwbloc.core.estimators.filtering import filter_pass
    from uwbloc.core.estimators.params import variant

    inp, _ = sim_input(4, nlos_rate=0.1)
    p = variant(name, {})
    form = "normal" if name == "ekf-robust" else "separated"
    full = filter_pass(inp, p, form)
    lean = filter_pass(inp, p, form, store_filt=False)
    assert full.out.Pf.shape[0] == len(full.t_ep) > 100 and lean.out.Pf.shape[0] == lean.out.xf.shape[0] == 1
    assert np.isfinite(full.out.Pf[-1]).all()
    for f in ("status", "innovation", "weight", "rnis", "s", "nis", "dof", "logdet"):
        assert np.array_equal(getattr(full.out, f), getattr(lean.out, f), equal_nan=True), f
    assert (full.out.resets, full.out.run, full.e_first) == (lean.out.resets, lean.out.run, lean.e_first)
    assert np.isfinite(lean.out.innovation).sum() > 0.8 * len(lean.r_d)
