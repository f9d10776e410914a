"""The batch MAP smoother (``batch``, ``batch-selfcal``) against theory and ground truth.

- Linear algebra: the block-tridiagonal selected inversion against ``np.linalg.inv``; the
  gradient of the normal equations against a numerical gradient of the cost; at
  zero-residual data the Gauss-Newton information matrix against the numerical Hessian;
  the reported marginal covariances against a dense inverse of that matrix.
- Ground truth: exact ranges along a constant-velocity path are recovered exactly (the
  truth has zero cost), along a curved path to ~mm (2D with known heights, and 3D).
- Theory: on data drawn from the estimator's own generative model (continuous WNA truth,
  Gaussian ranges, no sigma floor) the RMSE equals the smoother Cramer-Rao bound computed
  independently (dense information matrix of the exact WNA model on the truth grid), the
  position/velocity NEES is ~1 per dof, the RMSE matches the RTS smoother's and lies well
  below the filter PCRLB.
- Self-calibration with injected per-anchor bias and scale (clustered Hanyang-like anchors
  and an ordinary square), gross NLOS-like outliers, and the result/parameter contract.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
from uwbloc.core.estimators import api, batch, pcrlb, synthetic
from uwbloc.core.estimators.api import EstimatorInput
from uwbloc.core.estimators.motion import process_noise, transition
from uwbloc.core.estimators.ranging import vertical_offsets

api.load_algorithms()
BATCH = api.get_algorithm("batch")
SELFCAL = api.get_algorithm("batch-selfcal")


# ------------------------------------------------------------------------------ helpers
def input_from_path(path, t_set, anchors, rng, sigma=0.05, noise=None, slot=0.03, bias=None, scale=None,
                    p_missing=0.05, dim=2, tag_height=None):
    """Ranges to ``anchors`` along a deterministic path p(t) (vectorised, (m, >=dim)), range j
    of a set measured at t_set - (N - j) slot. d = (1 + s_j) r + b_j + N(0, noise^2)."""
    A = np.asarray(anchors, float)
    N, n = len(A), len(t_set)
    noise = sigma if noise is None else noise
    tn = t_set[:, None] - (N - np.arange(N))[None, :] * slot
    P = path(tn.ravel()).reshape(n, N, -1)[:, :, :dim]
    r2 = np.sum((P - A[None, :, :dim]) ** 2, axis=-1)
    if dim == 2 and tag_height is not None:
        r2 = r2 + (tag_height - A[None, :, 2]) ** 2
    d = np.sqrt(r2)
    if scale is not None:
        d = d * (1.0 + np.asarray(scale))[None, :]
    if bias is not None:
        d = d + np.asarray(bias)[None, :]
    d = d + rng.standard_normal(d.shape) * noise
    miss = rng.random(d.shape) < p_missing
    d[miss] = np.nan
    tn[miss] = np.nan
    inp = EstimatorInput(tag="T1", t_set=np.asarray(t_set, float).copy(), t_node=tn, d=d,
                         sigma=np.full((n, N), float(sigma)), anchors=A.copy(), anchor_known=np.ones(N, bool),
                         anchor_ids=[f"A{j}" for j in range(N)], dimension=dim, tag_height=tag_height, slot_s=slot,
                         set_index=np.arange(n))
    return inp, path(np.asarray(t_set, float))[:, :dim]


def rmse(res, truth_set):
    D = truth_set.shape[1]
    e = res.pos[:, :D] - truth_set[res.set_row]
    return float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))


def random_spd_block_tridiag(rng, K, S):
    """M = L L^T with L block lower-bidiagonal (well conditioned): SPD and block tridiagonal."""
    n = K * S
    L = np.zeros((n, n))
    for k in range(K):
        L[k * S:(k + 1) * S, k * S:(k + 1) * S] = np.tril(rng.standard_normal((S, S))) * 0.3 + 1.5 * np.eye(S)
        if k:
            L[k * S:(k + 1) * S, (k - 1) * S:k * S] = rng.standard_normal((S, S)) * 0.7
    return L @ L.T


def small_problem(dim=2, nuisance=True, loss="none", seed=0):
    """A ~25-knot problem whose ranges fall between knots (slot 30 ms, knots every 0.25 s)."""
    if dim == 2:
        A = np.array([[0, 0, 2.5], [20, 0, 0.3], [20, 20, 2.5], [0, 20, 0.3]], float)
        run = synthetic.generate(seed, n_sets=12, dt=0.5, anchors=A, accel_sigma=0.3, sigma=0.1, model=1,
                                 x0=(8, 9, 0.5, 0.3), p_missing=0.1, slot_s=0.03, tag_height=1.0)
    else:
        A = np.array([[0, 0, 2.5], [20, 0, 0.3], [20, 20, 2.5], [0, 20, 0.3], [10, -5, 1.5]], float)
        run = synthetic.generate(seed, n_sets=12, dt=0.5, anchors=A, accel_sigma=0.3, sigma=0.1, model=1,
                                 x0=(8, 9, 1.0, 0.5, 0.3, 0.0), p_missing=0.1, slot_s=0.03, dim=3)
    prm = {"knot_s": 0.25, "loss": loss, "sigma_floor_m": 0.0, "accel_sigma": 0.3}
    if nuisance:
        prm.update(anchor_bias_sigma=0.1, anchor_scale_sigma=0.001)
    p = batch.resolve_params(prm)
    prob = batch._Problem(run.inp, p)
    rng = np.random.default_rng(seed + 100)
    D = dim
    X = np.zeros((prob.K, prob.S))
    idx = np.clip(np.searchsorted(run.grid_t, prob.tk), 0, len(run.grid_t) - 1)
    X[:, :D] = run.grid_x[idx, :D] + rng.normal(0, 0.3, (prob.K, D))
    X[:, D:] = run.grid_x[idx, D:] + rng.normal(0, 0.3, (prob.K, D))
    th = np.concatenate([rng.normal(0, 0.05, prob.nb), rng.normal(0, 1e-3, prob.ns)])
    return run, p, prob, np.concatenate([X.ravel(), th])


def full_information(prob, x):
    A, B, C, g, _ = prob.normal_equations(x)
    H = np.block([[A.toarray(), B], [B.T, C]])
    return H, g


def fd_steps(prob, x):
    h = np.full(len(x), 1e-6)
    h[prob.nt + prob.nb:] = 1e-9       # scale parameters (~1e-3)
    return h


# --------------------------------------------------------------------- linear algebra
@pytest.mark.parametrize("K,S", [(1, 4), (2, 2), (7, 4), (16, 6), (40, 4)])
def test_block_tridiag_inverse_equals_dense_inverse(K, S):
    rng = np.random.default_rng(K * 10 + S)
    M = random_spd_block_tridiag(rng, K, S)
    Dg = np.stack([M[k * S:(k + 1) * S, k * S:(k + 1) * S] for k in range(K)])
    U = np.stack([M[k * S:(k + 1) * S, (k + 1) * S:(k + 2) * S] for k in range(K - 1)]) if K > 1 \
        else np.zeros((0, S, S))
    G, Gu = batch.block_tridiag_inverse(Dg, U)
    Minv = np.linalg.inv(M)
    assert G.shape == (K, S, S) and Gu.shape == (K - 1, S, S)
    for k in range(K):
        np.testing.assert_allclose(G[k], Minv[k * S:(k + 1) * S, k * S:(k + 1) * S], rtol=1e-9, atol=1e-12)
    for k in range(K - 1):
        np.testing.assert_allclose(Gu[k], Minv[k * S:(k + 1) * S, (k + 1) * S:(k + 2) * S], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("dim,nuisance,loss", [(2, False, "none"), (2, True, "none"), (3, True, "none"),
                                               (2, True, "huber")])
def test_gradient_is_minus_numerical_gradient_of_cost(dim, nuisance, loss):
    run, p, prob, x = small_problem(dim, nuisance, loss)
    assert prob.nth == (2 * run.inp.n_anchors if nuisance else 0)
    assert np.any(prob.tau > 0.05)  # ranges between knots: the Hermite weights are exercised
    _, _, _, g, w = prob.normal_equations(x)
    if loss == "huber":
        assert 0.1 < np.mean(w < 1) < 0.9  # both branches of the Huber loss are exercised
    h = fd_steps(prob, x)
    num = np.zeros(len(x))
    for i in range(len(x)):
        xp, xm = x.copy(), x.copy()
        xp[i] += h[i]
        xm[i] -= h[i]
        num[i] = (prob.cost(xp) - prob.cost(xm)) / (2 * h[i])
    scale = np.max(np.abs(num))
    assert scale > 1.0  # a point well away from the optimum
    np.testing.assert_allclose(g, -num, rtol=1e-5, atol=1e-6 * scale)


@pytest.mark.parametrize("dim", [2, 3])
def test_information_matrix_is_the_hessian_at_zero_residual(dim):
    """Ranges replaced by the model's own prediction at x*: there Gauss-Newton is exact, so
    [[A, B], [B^T, C]] must equal the numerical Hessian (the derivative of -g)."""
    run, p, prob, x = small_problem(dim, True, "none", seed=1)
    prob.d = prob.range_model(x)[0].copy()
    H, _ = full_information(prob, x)
    h = fd_steps(prob, x) * 10
    Hn = np.zeros_like(H)
    for i in range(len(x)):
        xp, xm = x.copy(), x.copy()
        xp[i] += h[i]
        xm[i] -= h[i]
        Hn[:, i] = -(prob.normal_equations(xp)[3] - prob.normal_equations(xm)[3]) / (2 * h[i])
    np.testing.assert_allclose(H, Hn, rtol=1e-5, atol=1e-6 * np.abs(H).max())
    np.testing.assert_allclose(H, H.T, atol=1e-9 * np.abs(H).max())
    # the Schur-complement step solves the full (damped) normal equations
    A, B, C, g, _ = prob.normal_equations(x + 0.01)
    Hx = np.block([[A.toarray(), B], [B.T, C]])
    for lam in (0.0, 1e-3, 10.0):
        dx = prob.solve_step(A, B, C, g, lam)
        np.testing.assert_allclose(dx, np.linalg.solve(Hx + lam * np.diag(np.diag(Hx)), g), rtol=1e-6,
                                   atol=1e-8 * np.abs(dx).max())


@pytest.mark.parametrize("dim", [2, 3])
def test_motion_prior_is_the_continuous_wna(dim):
    """Jm^T Jm (whitened motion residuals) is the information of the chain x_k+1 = F(h) x_k + w,
    w ~ N(0, Q(h)) with motion.py's continuous-WNA Q, q = accel_sigma^2 q_factor; and the
    residual vector is consistent with the constant Jacobian (the prior is linear)."""
    run, p, prob, x = small_problem(dim, False, "none")
    p2 = {**p, "q_factor": 2.5}
    prob = batch._Problem(run.inp, p2)
    K, S, D, h = prob.K, prob.S, prob.D, prob.h
    F = transition(h, D)
    Qi = np.linalg.inv(process_noise(h, D, p["accel_sigma"] * np.sqrt(2.5), 1))
    J = np.zeros((K * S, K * S))
    for k in range(K - 1):
        i, j = slice(k * S, (k + 1) * S), slice((k + 1) * S, (k + 2) * S)
        J[i, i] += F.T @ Qi @ F
        J[i, j] -= F.T @ Qi
        J[j, i] -= Qi @ F
        J[j, j] += Qi
    np.testing.assert_allclose((prob.Jm.T @ prob.Jm).toarray(), J, rtol=1e-9, atol=1e-9 * np.abs(J).max())
    np.testing.assert_allclose(prob.motion_residual(x[:prob.nt].reshape(K, S)), prob.Jm @ x[:prob.nt], rtol=1e-9,
                               atol=1e-9)


def test_reported_covariances_equal_dense_inverse():
    """cov_pos / cov_vel at the set times and the nuisance stds equal the dense inverse of the
    full information matrix pushed through the (linear) interpolation to the set times."""
    run, p, prob, x = small_problem(2, True, "none", seed=2)
    inp = run.inp
    res = batch._result(inp, p, prob, x, [prob.cost(x)], True, 0, "batch", api.empty_result("batch", inp, 0))
    H, _ = full_information(prob, x)
    Hi = np.linalg.inv(H)
    D, n = prob.D, inp.n_sets
    k, tau = prob._locate(inp.t_set.astype(float))
    assert np.any((tau > 0.05) & (tau < 0.95))
    # the interpolation's matrices, column by column from unit knot vectors (it is linear)
    Lp = np.zeros((n, D, len(x)))
    Lv = np.zeros((n, D, len(x)))
    for i in range(prob.nt):
        e = np.zeros(prob.nt)
        e[i] = 1.0
        E = e.reshape(prob.K, prob.S)
        Lp[:, :, i] = prob.positions(E, k, tau)
        Lv[:, :, i] = prob.positions(E, k, tau, deriv=True)
    cp = np.einsum("nai,ij,nbj->nab", Lp, Hi, Lp)
    cv = np.einsum("nai,ij,nbj->nab", Lv, Hi, Lv)
    np.testing.assert_allclose(res.cov_pos[:, :D, :D], cp, rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(res.cov_vel[:, :D, :D], cv, rtol=1e-7, atol=1e-12)
    sd = np.sqrt(np.diag(Hi)[prob.nt:])
    np.testing.assert_allclose(list(res.extras["anchor_bias_std_m"].values()), sd[:prob.nb], rtol=1e-7)
    np.testing.assert_allclose(list(res.extras["anchor_scale_std"].values()), sd[prob.nb:], rtol=1e-7)


# ----------------------------------------------------------------------- exact data
A_HEIGHTS = np.array([[0, 0, 2.5], [20, 0, 0.3], [20, 20, 2.5], [0, 20, 0.3], [10, -5, 1.5], [10, 25, 3.0]], float)


def straight(t):
    t = np.asarray(t, float)
    return np.stack([3.0 + 0.6 * t, 4.0 + 0.25 * t, 1.1 + 0.01 * t], axis=-1)


def curved(t):
    t = np.asarray(t, float)
    return np.stack([10 + 6 * np.cos(0.2 * t), 10 + 5 * np.sin(0.25 * t), 1.2 + 0.3 * np.sin(0.15 * t)], axis=-1)


@pytest.mark.parametrize("dim", [2, 3])
def test_exact_ranges_constant_velocity_recovered_exactly(dim):
    """The truth has zero cost (no acceleration, no residual; the weak velocity prior at the
    first knot made negligible): the MAP estimate is the truth, at every set, including both
    ends and ranges between knots."""
    rng = np.random.default_rng(11)
    t_set = 1.0 + np.arange(0, 30, 0.2)
    inp, truth = input_from_path(straight, t_set, A_HEIGHTS, rng, sigma=0.05, noise=0.0, dim=dim,
                                 tag_height=1.0 if dim == 2 else None, p_missing=0.1)
    res = BATCH(inp, {"accel_sigma": 0.5, "sigma_floor_m": 0.0, "init_vel_sigma": 1e4})
    err = np.abs(res.pos[:, :dim] - truth[res.set_row])
    vtrue = np.array([0.6, 0.25, 0.01])[:dim]
    print(f"{dim}D constant velocity: max |error| {err.max():.2e} m")
    assert err.max() < 1e-6
    assert np.abs(res.vel[:, :dim] - vtrue).max() < 1e-6
    assert res.extras["converged"] and res.extras["residual_rms_m"] < 1e-6


@pytest.mark.parametrize("dim", [2, 3])
def test_exact_ranges_curved_path_to_mm(dim):
    rng = np.random.default_rng(12)
    t_set = 1.0 + np.arange(0, 60, 0.2)
    inp, truth = input_from_path(curved, t_set, A_HEIGHTS, rng, sigma=0.05, noise=0.0, dim=dim,
                                 tag_height=1.0 if dim == 2 else None, p_missing=0.1)
    res = BATCH(inp, {"accel_sigma": 0.5, "sigma_floor_m": 0.0})
    err = np.linalg.norm(res.pos[:, :dim] - truth[res.set_row], axis=1)
    inner = (res.t > t_set[0] + 2) & (res.t < t_set[-1] - 2)
    print(f"{dim}D curved: RMSE {np.sqrt(np.mean(err ** 2)) * 1e3:.2f} mm, "
          f"interior max {err[inner].max() * 1e3:.2f} mm, "
          f"overall max {err.max() * 1e3:.2f} mm")
    # the WNA prior pulls the track towards straight lines only where the data are one-sided
    # (the first/last second); in the interior the curved path is recovered to < 2 mm
    assert err[inner].max() < 2e-3
    assert np.sqrt(np.mean(err ** 2)) < 2e-3
    assert err.max() < 2e-2
    if dim == 2:
        assert np.all(res.pos[:, 2] == 1.0)


# ------------------------------------------------------------ theory: Gaussian WNA data
ACC, SIG, N_SEEDS = 0.3, 0.1, 20


def smoother_bound(run, sigma, accel, vel0_sigma):
    """Smoother CRLB at the set times, built independently of batch.py: the information matrix
    of the exact continuous-WNA model with one state at every time of the truth grid (every
    set and range time), range Jacobians at the true positions, the batch's weak velocity
    prior at the first state, no position prior; diagonal blocks of its inverse."""
    inp = run.inp
    D = inp.dimension
    S = 2 * D
    grid = run.grid_t
    G = len(grid)
    J = np.zeros((G, S, S))
    Ju = np.zeros((G - 1, S, S))
    for i in range(G - 1):
        dt = grid[i + 1] - grid[i]
        F = transition(dt, D)
        Qi = np.linalg.inv(process_noise(dt, D, accel, 1))
        J[i] += F.T @ Qi @ F
        Ju[i] -= F.T @ Qi
        J[i + 1] += Qi
    J[0, D:, D:] += np.eye(D) / vel0_sigma ** 2
    dz = vertical_offsets(inp.anchors, D, inp.tag_height)
    ks, js = np.nonzero(inp.valid())
    gi = np.searchsorted(grid, inp.t_node[ks, js])
    for i, j, k in zip(gi, js, ks):
        p = run.grid_x[i, :D]
        diff = p - inp.anchors[j, :D]
        r = np.sqrt(diff @ diff + dz[j] ** 2)
        H = diff / r
        J[i, :D, :D] += np.outer(H, H) / sigma[k, j] ** 2
    # selected inversion (block_tridiag_inverse is checked against np.linalg.inv above)
    Gd, _ = batch.block_tridiag_inverse(J, Ju)
    Bk = Gd[np.searchsorted(grid, inp.t_set)]
    return Bk[:, :D, :D], Bk[:, D:, D:]


def gaussian_figures(slot_s):
    out = {k: [] for k in ("batch", "huber", "rts", "nees_p", "nees_v", "tr_cov", "bound", "filter_bound")}
    for seed in range(N_SEEDS):
        run = synthetic.generate(seed, n_sets=200, dt=0.5, accel_sigma=ACC, sigma=SIG, model=1, x0=(75, 75, 0.5, 0.3),
                                 p_missing=0.1, slot_s=slot_s)
        inp = run.inp
        truth, vtruth = run.truth_pos_set, run.truth_vel_set
        rb = BATCH(inp, {"accel_sigma": ACC, "sigma_floor_m": 0.0, "loss": "none"})
        rh = BATCH(inp, {"accel_sigma": ACC, "sigma_floor_m": 0.0})
        base = "ekf-normal" if slot_s == 0 else "ekf-separated"
        rr = api.get_algorithm("rts")(inp, {"accel_sigma": ACC, "base": base, "motion_model": "continuous"})
        assert rb.extras["converged"] and len(rb.t) == inp.n_sets
        e = rb.pos[:, :2] - truth[rb.set_row]
        ev = rb.vel[:, :2] - vtruth[rb.set_row]
        out["batch"].append(np.sum(e ** 2, axis=1))
        out["huber"].append(np.sum((rh.pos[:, :2] - truth[rh.set_row]) ** 2, axis=1))
        out["rts"].append(np.sum((rr.pos[:, :2] - truth[rr.set_row]) ** 2, axis=1))
        out["nees_p"].append(np.einsum("ni,ni->n", e, np.linalg.solve(rb.cov_pos[:, :2, :2], e[:, :, None])[:, :, 0]))
        out["nees_v"].append(np.einsum("ni,ni->n", ev, np.linalg.solve(rb.cov_vel[:, :2, :2], ev[:, :, None])[:, :, 0]))
        out["tr_cov"].append(np.trace(rb.cov_pos[:, :2, :2], axis1=1, axis2=2))
        Bp, _ = smoother_bound(run, inp.sigma, ACC, batch.BATCH_DEFAULTS["init_vel_sigma"])
        out["bound"].append(np.trace(Bp, axis1=1, axis2=2))
        form = "normal" if slot_s == 0 else "separated"
        Bf = pcrlb.pcrlb(inp.t_set, run.truth_at, inp.valid(), inp.sigma, inp.anchors, np.zeros(4), 2, ACC,
                         np.eye(4), model=1, form=form, t_node=inp.t_node)
        out["filter_bound"].append(np.trace(Bf, axis1=1, axis2=2))
    f = {k: float(np.sqrt(np.mean(np.concatenate(out[k])))) for k in ("batch", "huber", "rts", "tr_cov", "bound",
                                                                          "filter_bound")}
    f["nees_p"] = float(np.mean(np.concatenate(out["nees_p"]))) / 2
    f["nees_v"] = float(np.mean(np.concatenate(out["nees_v"]))) / 2
    return f


@pytest.mark.parametrize("slot_s", [0.0, 0.03])
def test_gaussian_wna_data_at_the_smoother_bound(slot_s):
    f = gaussian_figures(slot_s)
    print(f"slot {slot_s * 1e3:.0f} ms, {N_SEEDS} seeds x 200 sets: batch RMSE {f['batch']:.4f} m, "
          f"huber {f['huber']:.4f} m, "
          f"rts {f['rts']:.4f} m (batch/rts {f['batch'] / f['rts']:.4f}); smoother CRLB {f['bound']:.4f} m "
          f"(batch/CRLB {f['batch'] / f['bound']:.3f}), reported sqrt(mean tr cov) {f['tr_cov']:.4f} m; "
          f"NEES/dof pos {f['nees_p']:.3f} vel {f['nees_v']:.3f}; filter PCRLB {f['filter_bound']:.4f} m "
          f"(batch/filter bound {f['batch'] / f['filter_bound']:.3f})")
    # the MAP smoother of the exact generative model is efficient: RMSE at its CRLB, and the
    # covariance it reports is that bound (evaluated at the estimate instead of the truth)
    assert 0.9 < f["batch"] / f["bound"] < 1.1
    assert f["tr_cov"] == pytest.approx(f["bound"], rel=0.02)
    assert 0.8 < f["nees_p"] < 1.25
    assert 0.8 < f["nees_v"] < 1.25
    # the same model as an RTS smoother over the (near-linear) EKF: the same accuracy
    assert f["batch"] <= 1.03 * f["rts"]
    # Huber costs little on Gaussian data
    assert f["huber"] <= 1.03 * f["batch"]
    # a smoother uses the future too: well below the causal filter's bound
    assert f["batch"] < 0.8 * f["filter_bound"]


# ------------------------------------------------------------------ self-calibration
CLUSTER = np.array([[0, 0, 1.8], [1.9, 0, 1.2], [1.9, 1.7, 1.8], [0, 1.7, 1.2]], float)   # Hanyang-like
SQUARE = np.array([[0, 0, 2.0], [20, 0, 0.5], [20, 20, 2.0], [0, 20, 0.5]], float)
BIAS = np.array([0.05, -0.05, 0.03, -0.03])
SCALE = np.array([1e-3, -1e-3, 5e-4, -5e-4])
SELFCAL_PRIOR = batch.SELFCAL_DEFAULTS


def rosette(t):
    """Out from 3 m to 40 m and back every 60 s while the bearing turns (passes near the cluster)."""
    t = np.asarray(t, float)
    r = 3.0 + 37.0 * 0.5 * (1 - np.cos(2 * np.pi * t / 60.0))
    phi = 2 * np.pi * 0.37 * t / 60.0 + 0.3
    return np.stack([r * np.cos(phi), r * np.sin(phi)], axis=-1)


def wander(t):
    t = np.asarray(t, float)
    return np.stack([10 + 7 * np.cos(0.15 * t) + 2 * np.sin(0.37 * t),
                     10 + 7 * np.sin(0.15 * t) + 1.5 * np.cos(0.23 * t)], axis=-1)


@pytest.mark.parametrize("name,anchors,path,duration,max_ratio,max_ddiff",
                         [("cluster", CLUSTER, rosette, 180.0, 0.7, 0.015),
                          ("square", SQUARE, wander, 120.0, 0.85, 0.03)])
def test_selfcal_recovers_bias_and_scale(name, anchors, path, duration, max_ratio, max_ddiff):
    t_set = 1.0 + np.arange(0, duration, 0.2)
    inp, truth = input_from_path(path, t_set, anchors, np.random.default_rng(0), sigma=0.05, bias=BIAS, scale=SCALE,
                                 tag_height=1.0)
    clean, _ = input_from_path(path, t_set, anchors, np.random.default_rng(0), sigma=0.05, tag_height=1.0)
    prm = {"accel_sigma": 0.5, "sigma_floor_m": 0.0}
    # the posterior under the fixed prior (the model and its stds); the default, whose prior
    # the evidence sizes, is held to the same trajectory figures below
    rs = SELFCAL(inp, {**prm, "nuisance_prior": "fixed"})
    rd = SELFCAL(inp, prm)
    rb = BATCH(inp, prm)
    r0 = BATCH(clean, prm)
    rs.validate(inp)
    assert rs.extras["converged"]
    ids = inp.anchor_ids
    b = np.array([rs.extras["anchor_bias_m"][i] for i in ids])
    bs = np.array([rs.extras["anchor_bias_std_m"][i] for i in ids])
    s = np.array([rs.extras["anchor_scale"][i] for i in ids])
    ss = np.array([rs.extras["anchor_scale_std"][i] for i in ids])
    zb, zs = (b - BIAS) / bs, (s - SCALE) / ss
    ddiff = (b - b.mean()) - (BIAS - BIAS.mean())
    e_s, e_b, e_0 = rmse(rs, truth), rmse(rb, truth), rmse(r0, truth)
    print(f"{name}: bias err {np.round((b - BIAS) * 1e3, 1)} mm, std {np.round(bs * 1e3, 1)} mm, z {np.round(zb, 2)}; "
          f"differential bias err {np.round(ddiff * 1e3, 1)} mm; scale err {np.round((s - SCALE) * 1e6)} ppm, "
          f"std {np.round(ss * 1e6)} ppm, z {np.round(zs, 2)}; RMSE selfcal {e_s:.4f} m, batch {e_b:.4f} m, "
          f"batch on bias-free data {e_0:.4f} m")
    assert np.all(np.abs(zb) < 3) and np.all(np.abs(zs) < 3)
    # the data do inform them: the posterior std is well below the prior's (0.1 m, 0.001)
    assert np.all(bs < 0.5 * SELFCAL_PRIOR["anchor_bias_sigma"])
    assert np.all(ss < 0.8 * SELFCAL_PRIOR["anchor_scale_sigma"])
    # the differential part (what turns the bearing; 10 cm peak to peak injected) is recovered
    # to 1.5 cm with the clustered anchors, to 3 cm (~3 of its ~1 cm std) with the square
    assert np.abs(ddiff).max() < max_ddiff
    # the trajectory: clearly better than the batch that cannot absorb the errors, and close
    # to what the batch achieves on the same data without them
    assert e_s < max_ratio * e_b
    assert e_s < 1.2 * e_0
    e_d = rmse(rd, truth)
    print(f"{name}: default (evidence) RMSE {e_d:.4f} m, prior {rd.extras['nuisance_prior']}")
    assert e_d < max_ratio * e_b and e_d < 1.2 * e_0



def test_log_evidence_is_the_marginal_likelihood():
    """log_evidence against the Gaussian integral done by quadrature, in 2-D, with a singular
    data information (one direction unobserved)."""
    H = np.array([[4.0, 0.0], [0.0, 0.0]])
    g = np.array([1.5, 0.0])
    Lam = np.diag([1 / 0.3 ** 2, 1 / 0.7 ** 2])
    u = np.linspace(-6, 6, 1201)
    T1, T2 = np.meshgrid(u, u, indexing="ij")
    th = np.stack([T1, T2], -1)
    lik = np.exp(-0.5 * np.einsum("...i,ij,...j", th, H, th) + th @ g)
    prior = np.exp(-0.5 * np.einsum("...i,ij,...j", th, Lam, th)) * np.sqrt(np.linalg.det(Lam)) / (2 * np.pi)
    Z = float(np.sum(lik * prior) * (u[1] - u[0]) ** 2)
    assert batch.log_evidence(H, g, Lam) == pytest.approx(np.log(Z), abs=1e-6)


def test_evidence_sizes_the_nuisance_prior_from_the_data():
    """The default (nuisance_prior = "evidence") picks the differential stds from the data: planted
    differential offsets (10 cm peak to peak) and scales (2000 ppm), observable with the
    clustered anchors and a path from 3 to 40 m (with the square geometry the scale is barely
    separable from the offset, and the evidence rightly drops it), give stds of their size,
    bias-free ranges give stds far below the fixed defaults; a std the user writes is kept; "fixed"
    keeps the defaults. The trajectory on bias-free data is then no worse than with the
    fixed prior (the point of the identification)."""
    t_set = 1.0 + np.arange(0, 180.0, 0.2)
    prm = {"accel_sigma": 0.5, "sigma_floor_m": 0.0}
    biased, truth = input_from_path(rosette, t_set, CLUSTER, np.random.default_rng(3), sigma=0.05, bias=BIAS,
                                    scale=SCALE, tag_height=1.0)
    clean, _ = input_from_path(rosette, t_set, CLUSTER, np.random.default_rng(3), sigma=0.05, tag_height=1.0)
    rb, rc = SELFCAL(biased, prm), SELFCAL(clean, prm)
    eb, ec = rb.extras["nuisance_prior"], rc.extras["nuisance_prior"]
    assert eb["rounds"] >= 1
    assert eb["identified"] == "anchor_bias_sigma, anchor_scale_sigma"
    # the common parts' stds are one number seen once each: kept at their a-priori size
    for r in (eb, ec):
        assert r["anchor_bias_common_sigma"] == SELFCAL_PRIOR["anchor_bias_common_sigma"]
        assert r["anchor_scale_common_sigma"] == SELFCAL_PRIOR["anchor_scale_sigma"]
    d_rms, s_rms = float(np.std(BIAS)), float(np.std(SCALE))
    print("biased:", eb, "clean:", ec)
    assert 0.3 * d_rms < eb["anchor_bias_sigma"] < 3 * d_rms
    assert 0.3 * s_rms < eb["anchor_scale_sigma"] < 3 * s_rms
    assert ec["anchor_bias_sigma"] < 0.2 * d_rms and ec["anchor_scale_sigma"] < 0.2 * s_rms
    # the estimates follow: bias-free ranges get (nearly) equal offsets and scales across anchors,
    # planted ones their differential part
    for key, planted in (("anchor_bias_m", BIAS), ("anchor_scale", SCALE)):
        assert np.ptp(list(rc.extras[key].values())) < 0.1 * np.ptp(planted)
        assert np.ptp(list(rb.extras[key].values())) > 0.5 * np.ptp(planted)
    fixed = SELFCAL(clean, {**prm, "nuisance_prior": "fixed"})
    assert "nuisance_prior" not in fixed.extras
    assert rmse(rc, truth) <= rmse(fixed, truth) * 1.01
    # a written std is not identified
    kept = SELFCAL(clean, {**prm, "anchor_bias_sigma": 0.08})
    assert "anchor_bias_sigma" not in kept.extras["nuisance_prior"]["identified"]
    assert kept.extras["nuisance_prior"]["anchor_bias_sigma"] == 0.08
    with pytest.raises(ValueError, match="nuisance_prior"):
        SELFCAL(clean, {**prm, "nuisance_prior": "guess"})


# ------------------------------------------------------------------------- outliers
A5 = np.array([[0, 0, 0], [30, 0, 0], [30, 30, 0], [0, 30, 0], [15, -5, 0]], float)


def test_huber_robust_to_gross_positive_outliers():
    prm = {"accel_sigma": 0.3, "sigma_floor_m": 0.0}
    sse = {k: {0.05: [], 0.1: []} for k in ("clean", "huber", "none", "gm")}
    frac_dw, frac_clean_dw = [], []
    for seed in range(4):
        run = synthetic.generate(seed, n_sets=300, dt=0.2, anchors=A5, accel_sigma=0.3, sigma=0.1, model=1,
                                 x0=(15, 15, 0.5, 0.3), p_missing=0.05, slot_s=0.03)
        inp = run.inp
        r = BATCH(inp, prm)
        for rate in (0.05, 0.1):
            sse["clean"][rate].append(np.sum((r.pos[:, :2] - run.truth_pos_set[r.set_row]) ** 2, axis=1))
            rng = np.random.default_rng(100 + seed)
            bad = copy.deepcopy(inp)
            out = (rng.random(bad.d.shape) < rate) & np.isfinite(bad.d)
            bad.d[out] += rng.uniform(1.0, 3.0, int(out.sum()))
            for key, loss in (("huber", "huber"), ("none", "none"), ("gm", "gm")):
                res = BATCH(bad, {**prm, "loss": loss})
                sse[key][rate].append(np.sum((res.pos[:, :2] - run.truth_pos_set[res.set_row]) ** 2, axis=1))
                if key == "huber":
                    assert res.extras["converged"]
                    frac_dw.append(np.mean(res.status[out] == api.DOWNWEIGHTED))
                    frac_clean_dw.append(np.mean(res.status[np.isfinite(bad.d) & ~out] == api.DOWNWEIGHTED))
                    assert np.all(res.weight[out] < 0.5)
    f = {k: {rate: float(np.sqrt(np.mean(np.concatenate(v)))) for rate, v in d.items()} for k, d in sse.items()}
    for rate in (0.05, 0.1):
        print(f"{rate:.0%} outliers +1..3 m: RMSE clean {f['clean'][rate]:.4f} m, huber {f['huber'][rate]:.4f} m "
              f"({f['huber'][rate] / f['clean'][rate]:.3f}x), gm {f['gm'][rate]:.4f} m "
              f"({f['gm'][rate] / f['clean'][rate]:.3f}x), none {f['none'][rate]:.4f} m "
              f"({f['none'][rate] / f['clean'][rate]:.2f}x)")
        assert f["huber"][rate] <= 1.3 * f["clean"][rate]
        assert f["gm"][rate] <= 1.15 * f["clean"][rate]
        assert f["none"][rate] > 3 * f["huber"][rate]
    print(f"outliers down-weighted: min {min(frac_dw):.3f}; clean ranges down-weighted: max {max(frac_clean_dw):.4f}")
    assert min(frac_dw) == 1.0
    # a clean range is down-weighted (w < 0.5) only beyond 2 c = 2.69 sigma: ~0.7 %
    assert max(frac_clean_dw) < 0.03


# --------------------------------------------------------------------- the contract
def contract_input():
    run = synthetic.generate(4, n_sets=150, dt=0.2, anchors=A5, accel_sigma=0.3, sigma=0.1, model=1,
                             x0=(15, 15, 0.5, 0.3), p_missing=0.1, slot_s=0.03, tag_height=1.2)
    inp = run.inp
    inp.d[20, 1] = -1.0       # invalid: non-positive
    inp.sigma[30, 2] = np.nan  # invalid: no sigma
    inp.d[40:45, 0] += 2.0    # a short NLOS burst
    inp.anchor_known[4] = False  # anchor 4 unknown: its ranges must not be used
    return run, inp


@pytest.mark.parametrize("alg", ["batch", "batch-selfcal"])
def test_result_contract(alg):
    run, inp = contract_input()
    before = copy.deepcopy(inp)
    res = api.get_algorithm(alg)(inp, {"accel_sigma": 0.3})
    res.validate(inp)
    # the input is not modified
    for name in ("t_set", "t_node", "d", "sigma", "anchors", "anchor_known"):
        np.testing.assert_array_equal(getattr(inp, name), getattr(before, name))
    assert res.algorithm == alg and res.smoothed
    np.testing.assert_array_equal(res.t, inp.t_set)
    np.testing.assert_array_equal(res.set_row, np.arange(inp.n_sets))
    valid = inp.valid()
    st = res.status
    assert np.all(np.isin(st[valid], [api.USED, api.DOWNWEIGHTED]))
    assert np.all(st[:, :4][~valid[:, :4]] == api.MISSING)
    assert st[20, 1] == api.MISSING and st[30, 2] == api.MISSING
    assert np.all(np.isin(st[:, 4], [api.NO_ANCHOR, api.MISSING])) and np.any(st[:, 4] == api.NO_ANCHOR)
    assert np.all(st[40:45, 0][valid[40:45, 0]] == api.DOWNWEIGHTED)
    np.testing.assert_array_equal(res.n_used, (st == api.USED).sum(axis=1))
    np.testing.assert_array_equal(res.n_rejected, (st == api.DOWNWEIGHTED).sum(axis=1))
    np.testing.assert_array_equal(res.nis_dof, res.n_used)
    assert np.all(np.isfinite(res.innovation[valid])) and np.all(np.isnan(res.innovation[~valid]))
    assert np.all((res.weight[valid] > 0) & (res.weight[valid] <= 1))
    # cost non-increasing, converged, finite symmetric positive-definite covariances
    h = np.asarray(res.cost_history)
    assert len(h) >= 2 and np.all(np.diff(h) <= 1e-9 * np.abs(h[:-1]))
    # (batch-selfcal: the last solve's history, under the prior the evidence chose, starts from
    # the previous round's solution, so it may be flat)
    assert h[-1] < h[0] if alg == "batch" else h[-1] <= h[0]
    assert res.extras["converged"] and res.extras["final_cost"] == pytest.approx(h[-1])
    C = res.cov_pos[:, :2, :2]
    np.testing.assert_allclose(C, np.transpose(C, (0, 2, 1)), atol=1e-12)
    assert np.all(np.linalg.eigvalsh(C) > 0) and np.all(np.linalg.eigvalsh(res.cov_vel[:, :2, :2]) > 0)
    assert np.all(res.pos[:, 2] == 1.2)
    assert rmse(res, run.truth_pos_set) < 0.15
    if alg == "batch-selfcal":
        assert res.params["anchor_bias_sigma"] == batch.SELFCAL_DEFAULTS["anchor_bias_sigma"]
        assert set(res.extras["anchor_bias_m"]) == set(inp.anchor_ids)
    else:
        assert "anchor_bias_m" not in res.extras and res.params["anchor_bias_sigma"] == 0.0


def test_registry_and_no_usable_range():
    assert {"batch", "batch-selfcal"} <= set(api.ALGORITHMS)
    assert api.info("batch").params == ("accel_sigma", "q_factor", "r_factor")
    # batch-selfcal is also told whether the stage identified the noise (it identifies it again)
    assert api.info("batch-selfcal").params == ("accel_sigma", "q_factor", "r_factor", "identify_sigma",
                                                "identify_accel", "calibrated")
    assert api.info("batch").bound == "smoother"
    run, inp = contract_input()
    inp.d[:] = np.nan
    res = BATCH(inp, {})
    res.validate(inp)
    assert len(res.t) == 0 and res.extras["initialised"] is False
    assert np.all(res.status == api.MISSING)


@pytest.mark.parametrize("params,key", [({"acel_sigma": 0.3}, "acel_sigma"), ({"knot_s": 0.0}, "knot_s"),
                                        ({"knot_s": -0.1}, "knot_s"), ({"loss": "foo"}, "loss"),
                                        ({"accel_sigma": 0}, "accel_sigma"), ({"sigma_floor_m": -1}, "sigma_floor_m"),
                                        ({"max_iters": 0}, "max_iters"),
                                        ({"anchor_bias_sigma": 0.1, "anchor_bias_common_sigma": 0},
                                         "anchor_bias_common_sigma")])
def test_bad_parameters_raise_naming_the_key(params, key):
    run = synthetic.generate(0, n_sets=20, accel_sigma=0.1)
    for alg in (BATCH, SELFCAL):
        with pytest.raises(ValueError, match=key):
            alg(run.inp, params)
    if params.get("loss") == "foo":
        with pytest.raises(ValueError, match="foo"):
            BATCH(run.inp, params)


def test_the_evidence_takes_a_rounded_information_as_positive_semidefinite():
    """The data's information on the offsets and scales (a Schur complement) is positive
    semidefinite, but rounding can leave it slightly indefinite on very little data (the
    15-set table43 log through `uwbloc run`: batch-selfcal failed with 'Matrix is not positive
    definite'). batch._psd projects it; the evidence is then defined for the weakest prior."""
    rng = np.random.default_rng(5)
    V = np.linalg.qr(rng.normal(size=(4, 4)))[0]
    H = (V * np.array([3.0, 1.0, 1e-3, -1e-9])) @ V.T        # one eigenvalue rounded below 0
    Lam = np.eye(4) * 1e-10                                   # the weakest prior the search tries
    with pytest.raises(np.linalg.LinAlgError):
        batch.log_evidence(H, np.ones(4), Lam)
    Hp = batch._psd(H)
    assert np.linalg.eigvalsh(Hp).min() >= -1e-15 and np.allclose(Hp, H, atol=1e-8)
    assert np.isfinite(batch.log_evidence(Hp, np.ones(4), Lam))
    P = (V * np.array([3.0, 1.0, 1e-3, 1e-6])) @ V.T
    assert batch._psd(P) is P                                  # already positive: unchanged
