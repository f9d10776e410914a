"""Robust batch MAP smoother over the whole trajectory ("batch"), optionally self-calibrating
a range bias and scale per anchor ("batch-selfcal").

Model
-----
The trajectory is a white-noise-acceleration (WNA) Gaussian process, represented by its
states ``x_k = [p_k, v_k]`` at knots ``t_k = t_0 + k h`` (``knot_s`` = h, 0.1 s by default).
Between two knots the WNA prior's conditional mean is the cubic Hermite spline of the two
knot states (Barfoot, Tong & Sarkka, "Batch continuous-time trajectory estimation as
exactly sparse Gaussian process regression", RSS 2014), so a range measured at any time
``t`` in ``[t_k, t_k+1)`` is predicted from ``x_k`` and ``x_k+1`` only:

    p(t) = h00(tau) p_k + h10(tau) h v_k + h01(tau) p_k+1 + h11(tau) h v_k+1,  tau = (t - t_k)/h
    h00 = 2tau^3 - 3tau^2 + 1, h10 = tau^3 - 2tau^2 + tau, h01 = -2tau^3 + 3tau^2, h11 = tau^3 - tau^2

No range is moved to a set time or a filter epoch: each keeps its own ``t_node``.

The estimate minimises, over all knot states and the nuisance parameters theta,

    sum_i rho( (d_i - (1 + s_j) ||p(t_i) - a_j|| - b_j) / sigma_i )          ranges, j = anchor of i
  + 1/2 sum_k || L^-1 [p_k+1 - p_k - h v_k ; v_k+1 - v_k] ||^2                   WNA prior per axis,
                                    Q(h) = q [[h^3/3, h^2/2], [h^2/2, h]] = L L^T, q = accel_sigma^2 q_factor
  + 1/2 theta^T Lambda theta                                                   nuisance prior

with ``rho`` the Huber loss (:mod:`~uwbloc.core.estimators.losses`: ``loss_c`` = 1.345 sigmas;
"gm" Geman-McClure, "hampel") and ``sigma_i = max(sigma_m * sqrt(r_factor), sigma_floor_m)``.
There is no fixed floor (``sigma_floor_m = 0``): the localize stage identifies each anchor's
range sigma from the run itself (:mod:`~uwbloc.core.estimators.noise`), so the sigma of a
static calibration, which measures only the noise at rest (Hanyang: 0.017 m, while in motion
the multipath error is several times that and correlated over seconds), is rescaled by the
data rather than floored at a constant (the 0.1 m floor of earlier versions was chosen on
the Hanyang runs). ``sigma_floor_m`` remains available as a setting.

Per-anchor self-calibration (``batch-selfcal``)
-----------------------------------------------
``anchor_bias_sigma`` > 0 adds a constant range offset ``b_j`` per anchor,
``anchor_scale_sigma`` > 0 a relative scale error ``s_j`` (first-order distance-dependent
error). The prior splits each into a *differential* part (between anchors, std
``anchor_*_sigma``) and a *common* part (all anchors together, std ``anchor_*_common_sigma``):

    Lambda = (I - 11^T/N) / sigma_diff^2 + (11^T/N) / sigma_common^2

because the two are observable very differently: with anchors clustered (Hanyang: 4
anchors in a 2 m cluster, tag up to 50 m away) a 1 cm *differential* error turns a bearing
by 1/174 rad, 0.26 m at 45 m, yet is observable from the whole trajectory (the tag passes
the anchors at 2-7 m and moves laterally far away), while a *common* offset only moves the
tag radially and is mostly fixed by the upstream calibration. These are estimator states,
not a calibration fitted against ground truth: nothing here sees the truth.

The differential stds are not fixed constants either (``nuisance_prior = "evidence"``, the
default): a fixed prior far wider than the actual residual error lets the estimator trade
trajectory error for spurious offsets (the 0.1 m / 0.001 prior after a 3-8 m calibration
cost 5-10 % of RMSE on the simulations). After a first solve with the defaults above as a
generous start, each differential std the user did not write is chosen by type-II maximum
likelihood (empirical Bayes, MacKay 1992): the data's information on theta with the
trajectory eliminated (Schur complement, ``H``) and theta's estimate give the Laplace
evidence of the prior, :func:`log_evidence`, maximised over the log stds within
``HYPER_RANGE`` of their defaults; the problem is solved again with that prior, until the
optimum is within 5 % of the stds in use (at most 4 rounds). Offsets present in the data
make their std large (the prior gets out of the way), a calibrated set makes it small (the
estimator stops spending data on it). The common stds stay as written or defaulted (see
:func:`_free_hyper`). The chosen stds, the rounds and which keys were identified are in
``extras["nuisance_prior"]`` (the localize summary). ``nuisance_prior = "fixed"`` keeps the
written/default stds.

Solver
------
Iteratively reweighted Gauss-Newton with Levenberg damping on the sparse normal equations.
With a WNA prior and Hermite interpolation the trajectory block ``A`` of the information
matrix is block-tridiagonal (4 x 4 blocks in 2D); the nuisance parameters couple to all
knots, so they are eliminated with a Schur complement (``A`` factorised once per step with
SuperLU). Why not ``scipy.optimize.least_squares``: its sparse path solves each step with
LSMR, an iterative solver that converges poorly on this ill-conditioned problem (the
lateral direction far from a clustered anchor set is ~1000x weaker than the radial one),
and its robust loss would also apply to the motion prior. The marginal covariances (per
knot, then per set by the interpolation) come from the block-tridiagonal selected
inversion of ``A`` (an RTS-like forward/backward recursion, :func:`block_tridiag_inverse`)
plus the nuisance correction ``M Sc^-1 M^T`` (``M = A^-1 B``); scipy has no selected
inversion.

Initialisation: the ``rts`` smoother (robust separated-form EKF + RTS), interpolated to the
knots; without one (no initialisation possible) the result is empty like the filters'.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from uwbloc.core.estimators import api, kernels, losses
from uwbloc.core.estimators.api import EstimatorInput, EstimatorResult, register_algorithm
from uwbloc.core.estimators.filtering import run_ekf
from uwbloc.core.estimators.noise import identify_noise
from uwbloc.core.estimators.params import COMMON, DEFAULTS as FILTER_DEFAULTS
from uwbloc.core.estimators.ranging import vertical_offsets

BATCH_DEFAULTS: dict[str, Any] = {
    **{k: getattr(FILTER_DEFAULTS, k) for k in COMMON},
    "knot_s": 0.1, "sigma_floor_m": 0.0, "loss": "huber", "loss_c": None,
    "max_iters": 50, "tol_m": 1e-4,
    "anchor_bias_sigma": 0.0, "anchor_bias_common_sigma": 0.05,
    "anchor_scale_sigma": 0.0, "anchor_scale_common_sigma": None,
    "init_vel_sigma": 10.0, "nuisance_prior": "evidence",
    "identify_sigma": False, "identify_accel": False, "calibrated": True,
}
SELFCAL_DEFAULTS = {"anchor_bias_sigma": 0.1, "anchor_bias_common_sigma": 0.05, "anchor_scale_sigma": 0.001}
# the common filter parameters of [localize] this estimator takes (the localize stage
# passes exactly these; filter-only keys such as gate_prob do not apply to a batch solve)
COMMON_PARAMS = COMMON
# ... and batch-selfcal also whether the stage identified the noise it hands in (it identifies
# it again once its offsets and scales are known: see _noise_rounds), and whether the ranges
# were calibrated upstream (if not, the common offset and scale are identified too: _free_hyper)
SELFCAL_PARAMS = COMMON + ("identify_sigma", "identify_accel", "calibrated")
# at most this many re-identifications of the noise under the estimated offsets and scales
# (each: one identify_noise and one solve); it stops earlier when the noise moves < 5 %
NOISE_ROUNDS = 3


def resolve_params(params: dict[str, Any], defaults: dict[str, Any] | None = None) -> dict[str, Any]:
    p = dict(BATCH_DEFAULTS)
    p.update(defaults or {})
    unknown = set(params) - set(p)
    if unknown:
        raise ValueError(f"unknown batch parameter(s): {sorted(unknown)}; known: {sorted(p)}")
    p.update({k: v for k, v in params.items() if v is not None})
    p["loss_c"] = losses.constant(p["loss"], p["loss_c"])
    if p["anchor_scale_common_sigma"] is None:
        p["anchor_scale_common_sigma"] = p["anchor_scale_sigma"]
    for k in ("knot_s", "accel_sigma", "q_factor", "r_factor"):
        if not float(p[k]) > 0:
            raise ValueError(f"{k}: expected > 0, got {p[k]}")
    for k in ("sigma_floor_m", "anchor_bias_sigma", "anchor_scale_sigma", "tol_m"):
        if float(p[k]) < 0:
            raise ValueError(f"{k}: expected >= 0, got {p[k]}")
    for k, on in (("anchor_bias_common_sigma", "anchor_bias_sigma"), ("anchor_scale_common_sigma", "anchor_scale_sigma")):
        if float(p[on]) > 0 and not float(p[k]) > 0:
            raise ValueError(f"{k}: expected > 0 when {on} > 0, got {p[k]}")
    if p["nuisance_prior"] not in ("evidence", "fixed"):
        raise ValueError(f"nuisance_prior: expected 'evidence' or 'fixed', got {p['nuisance_prior']!r}")
    if int(p["max_iters"]) < 1:
        raise ValueError(f"max_iters: expected >= 1, got {p['max_iters']}")
    return p


# ------------------------------------------------------------------------ robust loss
def _rho_w(e: np.ndarray, loss: str, c: float) -> tuple[np.ndarray, np.ndarray]:
    """(rho(e), IRLS weight psi(e)/e) for standardised residuals e (losses.py)."""
    return losses.rho_w(e, loss, c)


def hermite(tau: np.ndarray):
    """Cubic Hermite basis (h00, h10, h01, h11) and its tau-derivatives."""
    t2, t3 = tau * tau, tau * tau * tau
    b = (2 * t3 - 3 * t2 + 1, t3 - 2 * t2 + tau, -2 * t3 + 3 * t2, t3 - t2)
    db = (6 * t2 - 6 * tau, 3 * t2 - 4 * tau + 1, -6 * t2 + 6 * tau, 3 * t2 - 2 * tau)
    return b, db


def nuisance_prior(n: int, sigma_diff: float, sigma_common: float) -> np.ndarray:
    """Information matrix of n per-anchor parameters: differential std sigma_diff, common std
    sigma_common (see the module docstring)."""
    J = np.ones((n, n)) / n
    return (np.eye(n) - J) / sigma_diff ** 2 + J / sigma_common ** 2


def block_tridiag_inverse(Dg: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Diagonal blocks G_kk (K, S, S) and super-diagonal blocks G_k,k+1 (K-1, S, S) of the
    inverse of the SPD block-tridiagonal matrix with diagonal blocks ``Dg`` and upper blocks
    ``U`` (U[k] = A[k, k+1]). Forward Schur complements, then the backward recursion

        G_K-1 = S_K-1^-1,   G_k,k+1 = -S_k^-1 U_k G_k+1,   G_k = S_k^-1 - G_k,k+1 U_k^T S_k^-1

    (the RTS smoother's recursion in information form). O(K S^3)."""
    K, S, _ = Dg.shape
    Si = np.empty_like(Dg)
    Si[0] = np.linalg.inv(Dg[0])
    for k in range(1, K):
        Si[k] = np.linalg.inv(Dg[k] - U[k - 1].T @ Si[k - 1] @ U[k - 1])
    G = np.empty_like(Dg)
    Gu = np.empty((max(K - 1, 0), S, S))
    G[K - 1] = Si[K - 1]
    for k in range(K - 2, -1, -1):
        Gu[k] = -Si[k] @ U[k] @ G[k + 1]
        G[k] = Si[k] - Gu[k] @ U[k].T @ Si[k]
    return G, Gu


# --------------------------------------------------------------------------- problem
class _Problem:
    """The least-squares problem of one tag: ranges, knots, nuisance layout, prior."""

    def __init__(self, inp: EstimatorInput, p: dict):
        D = inp.dimension
        self.D, self.S = D, 2 * D
        valid = inp.valid()
        ks, js = np.nonzero(valid)
        t = inp.t_node[ks, js]
        t = np.where(np.isfinite(t), t, inp.t_set[ks])
        o = np.argsort(t, kind="stable")
        self.ks, self.js, self.t = ks[o], js[o], t[o].astype(float)
        self.d = inp.d[self.ks, self.js].astype(float)
        sig = inp.sigma[self.ks, self.js] * np.sqrt(float(p["r_factor"]))
        self.sig = np.maximum(sig, float(p["sigma_floor_m"]))
        self.anchors = np.nan_to_num(inp.anchors, nan=0.0)
        self.dz = vertical_offsets(inp.anchors, D, inp.tag_height)
        self.h = float(p["knot_s"])
        t_lo = min(float(self.t[0]), float(np.nanmin(inp.t_set)))
        t_hi = max(float(self.t[-1]), float(np.nanmax(inp.t_set)))
        self.t0 = t_lo
        self.K = max(int(np.ceil((t_hi - t_lo) / self.h)) + 1, 2)
        self.tk = self.t0 + self.h * np.arange(self.K)
        self.kr, self.tau = self._locate(self.t)
        N = inp.n_anchors
        self.N = N
        nb = N if float(p["anchor_bias_sigma"]) > 0 else 0
        ns = N if float(p["anchor_scale_sigma"]) > 0 else 0
        self.nb, self.ns, self.nth = nb, ns, nb + ns
        self.nt = self.K * self.S
        Lam = np.zeros((self.nth, self.nth))
        if nb:
            Lam[:nb, :nb] = nuisance_prior(N, float(p["anchor_bias_sigma"]), float(p["anchor_bias_common_sigma"]))
        if ns:
            Lam[nb:, nb:] = nuisance_prior(N, float(p["anchor_scale_sigma"]), float(p["anchor_scale_common_sigma"]))
        self.Lam = Lam
        self.loss, self.c = p["loss"], float(p["loss_c"])
        q = float(p["accel_sigma"]) ** 2 * float(p["q_factor"])
        h = self.h
        Q = q * np.array([[h ** 3 / 3, h ** 2 / 2], [h ** 2 / 2, h]])
        self.Li = np.linalg.inv(np.linalg.cholesky(Q))
        self.v0_info = 1.0 / float(p["init_vel_sigma"]) ** 2
        self.Jm = self._motion_jacobian()

    def _locate(self, t):
        k = np.clip(np.floor((t - self.t0) / self.h).astype(np.int64), 0, self.K - 2)
        return k, (t - self.tk[k]) / self.h

    def _motion_jacobian(self) -> sp.csr_matrix:
        """Whitened WNA residual rows (constant): per interval and axis, 2 rows."""
        D, S, K, h = self.D, self.S, self.K, self.h
        E = np.array([[-1.0, -h, 1.0, 0.0], [0.0, -1.0, 0.0, 1.0]])  # over [p_k, v_k, p_k+1, v_k+1]
        W = self.Li @ E
        kk = np.arange(K - 1)
        rows, cols, vals = [], [], []
        for a in range(D):
            cidx = (kk * S + a, kk * S + D + a, (kk + 1) * S + a, (kk + 1) * S + D + a)
            for r in range(2):
                ri = 2 * D * kk + 2 * a + r
                for ci in range(4):
                    rows.append(ri)
                    cols.append(cidx[ci])
                    vals.append(np.full(K - 1, W[r, ci]))
        return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(2 * D * (K - 1), self.nt))

    def motion_residual(self, X: np.ndarray) -> np.ndarray:
        D, h = self.D, self.h
        dp = X[1:, :D] - X[:-1, :D] - h * X[:-1, D:]
        dv = X[1:, D:] - X[:-1, D:]
        e = np.stack([dp, dv], axis=-1)            # (K-1, D, 2)
        return np.einsum("ij,kaj->kai", self.Li, e).reshape(-1)

    def positions(self, X: np.ndarray, k: np.ndarray, tau: np.ndarray, deriv: bool = False) -> np.ndarray:
        D, h = self.D, self.h
        (b00, b10, b01, b11), (d00, d10, d01, d11) = hermite(tau)
        if deriv:
            return (d00[:, None] * X[k, :D] + d10[:, None] * h * X[k, D:] + d01[:, None] * X[k + 1, :D]
                    + d11[:, None] * h * X[k + 1, D:]) / h
        return (b00[:, None] * X[k, :D] + b10[:, None] * h * X[k, D:] + b01[:, None] * X[k + 1, :D]
                + b11[:, None] * h * X[k + 1, D:])

    def range_model(self, x: np.ndarray):
        """-> (predicted ranges, geometric ranges, unit vectors (M, D), scale factors)."""
        D = self.D
        X = x[:self.nt].reshape(self.K, self.S)
        P = self.positions(X, self.kr, self.tau)
        diff = P - self.anchors[self.js, :D]
        r2 = np.sum(diff * diff, axis=1)
        if D == 2:
            r2 = r2 + self.dz[self.js] ** 2
        rr = np.maximum(np.sqrt(r2), 1e-9)
        th = x[self.nt:]
        bias = th[:self.nb][self.js] if self.nb else 0.0
        scale = 1.0 + (th[self.nb:][self.js] if self.ns else 0.0)
        return scale * rr + bias, rr, diff / rr[:, None], scale

    def cost(self, x: np.ndarray) -> float:
        pred = self.range_model(x)[0]
        rho, _ = _rho_w((self.d - pred) / self.sig, self.loss, self.c)
        X = x[:self.nt].reshape(self.K, self.S)
        em = self.motion_residual(X)
        th = x[self.nt:]
        v0 = X[0, self.D:]
        return float(rho.sum() + 0.5 * em @ em + 0.5 * th @ self.Lam @ th + 0.5 * self.v0_info * v0 @ v0)

    def _range_jacobian(self, u, scale, rr, row_scale) -> sp.csr_matrix:
        """d(prediction)/d(state, theta) of every range, each row times ``row_scale``: the
        Hermite weights of the two bracketing knots times the unit vector (times the scale
        factor), then the anchor's bias (1) and scale (the geometric range) columns."""
        D, S = self.D, self.S
        M = len(self.d)
        (b00, b10, b01, b11), _ = hermite(self.tau)
        ridx = np.arange(M)
        rows, cols, vals = [], [], []
        k = self.kr
        for a in range(D):
            ua = u[:, a] * scale * row_scale
            for base, col, coef in ((k, a, b00), (k, D + a, b10 * self.h), (k + 1, a, b01), (k + 1, D + a, b11 * self.h)):
                rows.append(ridx)
                cols.append(base * S + col)
                vals.append(ua * coef)
        if self.nb:
            rows.append(ridx)
            cols.append(self.nt + self.js)
            vals.append(row_scale)
        if self.ns:
            rows.append(ridx)
            cols.append(self.nt + self.nb + self.js)
            vals.append(row_scale * rr)
        return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(M, self.nt + self.nth))

    def normal_equations(self, x: np.ndarray):
        """-> (A (sparse, trajectory block), B (nt, nth) dense, C (nth, nth), g (n,), weights)."""
        D, S = self.D, self.S
        pred, rr, u, scale = self.range_model(x)
        e = (self.d - pred) / self.sig
        _, w = _rho_w(e, self.loss, self.c)
        sw = np.sqrt(w) / self.sig
        Jr = self._range_jacobian(u, scale, rr, sw)
        rres = (self.d - pred) * sw
        X = x[:self.nt].reshape(self.K, S)
        mres = self.motion_residual(X)
        Jm = self.Jm
        H = (Jr.T @ Jr).tocsc()
        g = Jr.T @ rres
        At = H[:self.nt, :self.nt] + (Jm.T @ Jm)
        g[:self.nt] -= Jm.T @ mres
        # weak prior on the first knot's velocity (defined start for a log that begins in a gap)
        iv = np.arange(D, S)
        At = At + sp.csr_matrix((np.full(D, self.v0_info), (iv, iv)), shape=At.shape)
        g[iv] -= self.v0_info * X[0, D:]
        B = H[:self.nt, self.nt:].toarray()
        C = H[self.nt:, self.nt:].toarray() + self.Lam
        g[self.nt:] -= self.Lam @ x[self.nt:]
        return At.tocsc(), B, C, g, w

    def stacked(self, x: np.ndarray) -> tuple[np.ndarray, sp.csr_matrix]:
        """The whole objective as one residual vector f and its sparse Jacobian, for the
        linear loss (``cost = f @ f / 2``): the form ``scipy.optimize.least_squares`` takes.
        The benchmark solves the same problem with it (bench/bench_batch.py)."""
        D, S = self.D, self.S
        pred, rr, u, scale = self.range_model(x)
        isg = 1.0 / self.sig
        n = self.nt + self.nth
        Jr = self._range_jacobian(u, scale, rr, isg)
        X = x[:self.nt].reshape(self.K, S)
        Jm = sp.hstack([self.Jm, sp.csr_matrix((self.Jm.shape[0], self.nth))])
        iv = np.arange(D, S)
        Jv = sp.csr_matrix((np.full(D, np.sqrt(self.v0_info)), (np.arange(D), iv)), shape=(D, n))
        parts_f = [(pred - self.d) * isg, self.motion_residual(X), np.sqrt(self.v0_info) * X[0, D:]]
        parts_J = [Jr, Jm, Jv]
        if self.nth:
            R = np.linalg.cholesky(self.Lam).T  # Lam = R^T R
            parts_f.append(R @ x[self.nt:])
            parts_J.append(sp.hstack([sp.csr_matrix((self.nth, self.nt)), sp.csr_matrix(R)]))
        return np.concatenate(parts_f), sp.vstack(parts_J).tocsr()

    def solve_step(self, A, B, C, g, lam: float):
        """Damped step (A + lam diag A) dx = g with the nuisance block eliminated."""
        Ad = A + sp.diags(lam * A.diagonal() + 1e-12) if lam > 0 else A + sp.diags(np.full(A.shape[0], 1e-12))
        lu = splu(Ad.tocsc())
        ga = g[:self.nt]
        if not self.nth:
            return lu.solve(ga)
        Cd = C + np.diag(lam * np.diag(C)) if lam > 0 else C
        AiB = lu.solve(B)
        Aig = lu.solve(ga)
        db = np.linalg.solve(Cd - B.T @ AiB, g[self.nt:] - B.T @ Aig)
        return np.concatenate([Aig - AiB @ db, db])


def _initial_trajectory(inp: EstimatorInput, p: dict, prob: _Problem):
    fp = {**{k: p[k] for k in COMMON}, "robust_set": False}   # the start as measured (see rts.py)
    r0 = run_ekf(inp, fp, form="separated", algorithm="rts", smooth=True, variant="ekf-separated-robust")
    if len(r0.t) < 2:
        return None
    D = prob.D
    o = np.argsort(r0.t, kind="stable")
    t, P, V = r0.t[o], r0.pos[o, :D], r0.vel[o, :D]
    X = np.zeros((prob.K, prob.S))
    for a in range(D):
        X[:, a] = np.interp(prob.tk, t, P[:, a])
        X[:, D + a] = np.interp(prob.tk, t, np.nan_to_num(V[:, a]))
    return X


def run_batch(inp: EstimatorInput, params: dict, algorithm: str, defaults: dict | None = None) -> EstimatorResult:
    inp.validate()
    p = resolve_params(params, defaults)
    res = api.empty_result(algorithm, inp, 0)
    res.params = p
    if not inp.valid().any():
        res.extras = {"initialised": False}
        return res
    prob = _Problem(inp, p)
    X0 = _initial_trajectory(inp, p, prob)
    if X0 is None:
        res.extras = {"initialised": False}
        return res
    x = np.concatenate([X0.reshape(-1), np.zeros(prob.nth)])
    reid = bool(prob.nth and (p["identify_sigma"] or p["identify_accel"]))
    if reid and p["identify_sigma"]:
        inp = pooled_sigma(inp)
        prob = _Problem(inp, p)
    x, hist, converged, it, evidence = _solve(prob, x, p, params)
    noise = None
    if reid:
        inp, p, prob, x, hist, converged, it, evidence, noise = _noise_rounds(
            inp, p, params, prob, x, (hist, converged, it, evidence))
        res.params = p
    res = _result(inp, p, prob, x, hist, converged, it, algorithm, res)
    if evidence is not None:
        res.extras["nuisance_prior"] = evidence
    if noise is not None:
        res.extras.update(noise)
    return res


def _solve(prob: _Problem, x: np.ndarray, p: dict, params: dict):
    """Gauss-Newton from ``x``, then the nuisance prior's evidence rounds where they apply
    -> (x, cost history, converged, iterations, the evidence's record or None)."""
    x, hist, converged, it = _gauss_newton(prob, x, p)
    evidence = None
    if prob.nth and p["nuisance_prior"] == "evidence":
        free = _free_hyper(prob, params)
        if free:
            x, hist, converged, it, evidence = _evidence_rounds(prob, x, p, free, hist, converged, it)
    return x, hist, converged, it, evidence


def pooled_sigma(inp: EstimatorInput) -> EstimatorInput:
    """``inp`` with every anchor's sigma moved to a common level: each anchor's ranges keep
    their shape (a calibration's sigma model) and its median becomes the geometric mean of the
    anchors' medians. The start of batch-selfcal's noise rounds (:func:`_noise_rounds`): the
    stage's per-anchor sigmas were identified without offsets and scales, and where the ranges
    carry them the identification gives the anchors that disagree most a large sigma (up to
    the ratio bound, noise.SIGMA_RATIO_MAX), which would hide from the self-calibration
    exactly the anchors it has to correct."""
    med = inp.median_sigma()
    ok = np.isfinite(med)   # a valid range's sigma is > 0
    if not ok.any():
        return inp
    g = float(np.exp(np.mean(np.log(med[ok]))))
    f = np.where(ok, g / np.where(ok, med, 1.0), 1.0)
    return replace(inp, sigma=inp.sigma * f[None, :])


def corrected_ranges(inp: EstimatorInput, bias: np.ndarray | None, scale: np.ndarray | None) -> EstimatorInput:
    """``inp`` with each anchor's ranges freed of an estimated offset ``b_j`` and scale error
    ``s_j`` (the model's ``d = (1 + s_j) r + b_j``, inverted: ``r = (d - b_j) / (1 + s_j)``)."""
    N = inp.n_anchors
    b = np.zeros(N) if bias is None else np.asarray(bias, float)
    s = np.zeros(N) if scale is None else np.asarray(scale, float)
    return replace(inp, d=(inp.d - b[None, :]) / (1.0 + s[None, :]))


def _noise_rounds(inp: EstimatorInput, p: dict, params: dict, prob: _Problem, x: np.ndarray, solved: tuple):
    """The noise identified again once the offsets and scales are estimated (coordinate ascent
    on the joint likelihood of the noise and the nuisance parameters).

    The stage identifies each anchor's range sigma and the process noise from the ranges as
    they come (:mod:`~uwbloc.core.estimators.noise`). Where a calibration is missing or
    extrapolated (a 3-8 m calibration used at 150 m leaves a scale error of a few 1e-4, i.e.
    several centimetres), the part of the range error that is an offset or a scale is still
    in them: the identification reads it as noise (several times the calibration's sigma, and
    correlated over time, so its colored-error inflation adds to it), and a smoother that
    does estimate the offset and scale then weighs its ranges by a sigma that includes what it
    has removed. So: the ranges corrected by the current estimate (:func:`corrected_ranges`)
    go through the same identification (with the same trimming, colored-error test and bounds),
    the problem is solved again from the current solution with the noise it gives, and this
    repeats until the sigmas and the process noise move by less than 5 % (at most
    ``NOISE_ROUNDS``). The first solve (run_batch) has every anchor at one sigma level
    (:func:`pooled_sigma`); the rounds give each its own back. Without offsets and scales in
    the data they end at the stage's sigmas. Only what the stage identified
    (``identify_sigma``, ``identify_accel``) is identified again: a noise the user wrote stays.

    -> (input with the sigmas in use, params, problem, x, cost history, converged, iterations,
    evidence record, the extras that record the rounds: ``noise_reidentified``, and the median
    sigma in use per anchor, ``noise_sigma_m``)."""
    hist, converged, it, evidence = solved
    ids = list(inp.anchor_ids)
    do_s, do_a = bool(p["identify_sigma"]), bool(p["identify_accel"])
    moves: list[float] = []
    for _ in range(NOISE_ROUNDS):
        th = x[prob.nt:]
        corr = corrected_ranges(inp, th[:prob.nb] if prob.nb else None, th[prob.nb:] if prob.ns else None)
        nz = identify_noise(corr, {"accel_sigma": float(p["accel_sigma"]), "q_factor": float(p["q_factor"])},
                            sigma=do_s, accel=do_a)
        if nz is None:
            break
        s = np.where(np.isfinite(nz.scale), nz.scale, 1.0) if do_s else np.ones(inp.n_anchors)
        a = float(nz.accel_sigma) if do_a else float(p["accel_sigma"])
        moves.append(max(float(np.max(np.abs(np.log(s)))), abs(math.log(a / float(p["accel_sigma"])))))
        if moves[-1] <= 0.05:
            break
        inp = replace(inp, sigma=inp.sigma * s[None, :])
        p = {**p, "accel_sigma": a}
        prob = _Problem(inp, p)
        x, hist, converged, it2, evidence = _solve(prob, x, p, params)
        it += it2
    med = inp.median_sigma()
    rec = {"noise_reidentified": {
               "method": "identify_noise on the ranges corrected by the estimated offsets and scales",
               "identified": ", ".join(k for k, on in (("sigma", do_s), ("accel", do_a)) if on),
               "rounds": len(moves), "solves": sum(m > 0.05 for m in moves),
               "last_change": moves[-1] if moves else None, "accel_sigma": float(p["accel_sigma"])},
           "noise_sigma_m": {ids[j]: float(med[j]) for j in range(len(ids)) if np.isfinite(med[j])}}
    return inp, p, prob, x, hist, converged, it, evidence, rec


def _gauss_newton(prob: _Problem, x: np.ndarray, p: dict):
    """Iteratively reweighted Gauss-Newton from ``x`` -> (x, cost history, converged, iterations)."""
    cost = prob.cost(x)
    hist = [cost]
    converged, it = False, 0
    for it in range(1, int(p["max_iters"]) + 1):
        A, B, C, g, w = prob.normal_equations(x)
        # the Gauss-Newton step first; when it does not lower the cost, Levenberg damping
        # lam * diag(A), lam = 1e-6, 1e-4, ... (a damping kept on across iterations throttles
        # the weak lateral direction of a clustered-anchor geometry for dozens of iterations)
        dx, cn = None, cost
        for lam in (0.0,) + tuple(1e-6 * 100.0 ** i for i in range(8)):
            step = prob.solve_step(A, B, C, g, lam)
            c_try = prob.cost(x + step)
            if np.isfinite(c_try) and c_try <= cost:
                dx, cn = step, c_try
                break
        if dx is None:  # no damping lowers the cost: at a minimum to working precision
            converged = True
            break
        x, decrease, cost = x + dx, cost - cn, cn
        hist.append(cost)
        if float(np.max(np.abs(dx))) < float(p["tol_m"]) or decrease <= 1e-10 * max(cost, 1.0):
            converged = True
            break
    return x, hist, converged, it


# ------------------------------------------------------------- nuisance prior by evidence
# The prior's four standard deviations (bias and scale, differential and common), in the
# order _lam_of reads them; a key the user writes is kept as written.
HYPER = ("anchor_bias_sigma", "anchor_bias_common_sigma", "anchor_scale_sigma", "anchor_scale_common_sigma")
# search range of each identified std, as factors of its default (the default is a generous
# a-priori size, not a value fitted to any recording): 1e-3 of it is zero in practice (0.1 mm,
# 1 ppm) and keeps the prior's information finite; 100x is far beyond any UWB link's error
HYPER_RANGE = (1e-3, 1e2)
# ... except the common stds (identified only without a calibration, _free_hyper): at most 10x their
# defaults, 0.5 m and 1 %. The common offset and the common scale trade against each other wherever the
# ranges span a narrow band (a tag inside a room, far from every anchor): with 100x, uwbloc simulate
# --seed 12020 --anchors 6 --tag-height 1.2 --area 40 --boundary reflect ran off along that direction to
# scales of +280 % and offsets of -76 m (11.8 m RMSE); with 10x, 0.157 m. A Gaussian prior of that size
# still lets the data show more (the 6-anchor seed 12006's common scale, -2.4 %, is estimated)
HYPER_RANGE_COMMON = 1e1


def _free_hyper(prob: _Problem, params: dict) -> tuple[int, ...]:
    """Indices (into HYPER) the evidence identifies: the *differential* stds of the parameters
    the problem has, where the caller did not write them, and the *common* ones too when the
    ranges were not calibrated upstream (``calibrated`` False).

    With a calibration, the common parts stay as written or defaulted: the calibration fitted
    them against measured distances, while the evidence of a common part is one number seen
    once, a single-sample variance estimate (and with clustered anchors nearly confounded with
    the tag's range), so its type-II ML is no better than the a-priori size (docs/batch.md). A
    common scale std left unset is then the differential one's starting value, as
    resolve_params sets it, and stays there: tying it to the identified differential std lets a
    large differential scale (LIAS: ~1 %, the link errors are not linear in range) rescale the
    whole geometry (0.038 -> 0.056 m there).

    Without a calibration nothing upstream fixed them, and the defaults (0.05 m, 1e-3) are
    then a strong prior at zero against offsets and scales of the thesis' nodes' size (their
    means -0.35 m and -0.7 % for the four of Table 5.3): uwbloc simulate --seed 12006 --anchors 6,
    whose nodes' mean scale is -2.4 %, ended 1.50 m off (94x its bound) in a wrong minimum,
    0.018 m with the common stds identified as well. The evidence then sizes them from the
    run (from HYPER_RANGE[0] to HYPER_RANGE_COMMON times the defaults: up to 0.5 m and 1 %)."""
    common = not bool(params.get("calibrated", True))
    have = (prob.nb > 0, common and prob.nb > 0, prob.ns > 0, common and prob.ns > 0)
    return tuple(i for i, k in enumerate(HYPER) if have[i] and params.get(k) is None)


def _lam_of(prob: _Problem, sig: np.ndarray) -> np.ndarray:
    Lam = np.zeros((prob.nth, prob.nth))
    if prob.nb:
        Lam[:prob.nb, :prob.nb] = nuisance_prior(prob.N, sig[0], sig[1])
    if prob.ns:
        Lam[prob.nb:, prob.nb:] = nuisance_prior(prob.N, sig[2], sig[3])
    return Lam


def log_evidence(H: np.ndarray, g: np.ndarray, Lam: np.ndarray) -> float:
    """Laplace (linear-Gaussian) log marginal likelihood of the nuisance prior ``Lam``, up to a
    constant: the data's information ``H`` on theta (trajectory eliminated) and its gradient
    at theta = 0, ``g``, give exp(-theta^T H theta / 2 + g^T theta) as the data's likelihood of
    theta, and its integral against N(0, Lam^-1) is

        log Z = 1/2 log|Lam| - 1/2 log|H + Lam| + 1/2 g^T (H + Lam)^-1 g

    (MacKay, "Bayesian interpolation", 1992: the evidence for a regulariser). Defined for a
    singular H (a parameter the data do not see costs nothing and gains nothing)."""
    P = H + Lam
    c = np.linalg.cholesky(P)
    y = np.linalg.solve(c, g)
    l_lam = np.linalg.slogdet(Lam)[1]
    return float(0.5 * l_lam - np.sum(np.log(np.diag(c))) + 0.5 * y @ y)


def _psd(H: np.ndarray) -> np.ndarray:
    """``H`` projected onto the positive semidefinite matrices (negative eigenvalues set to 0).
    The data's information on the nuisance parameters is a Schur complement of a positive
    semidefinite matrix, so it is one too in exact arithmetic. On very little data (a 15-set
    log) rounding leaves eigenvalues slightly below zero, and ``H + Lam`` then failed its
    Cholesky factorisation for the weakest priors the evidence search tries."""
    w, V = np.linalg.eigh(H)
    if w.min() >= 0.0:
        return H
    return (V * np.maximum(w, 0.0)) @ V.T


def _evidence_rounds(prob: _Problem, x, p, free, hist, converged, it, rounds: int = 4):
    """Type-II maximum likelihood of the nuisance prior's free stds (empirical Bayes): at the
    solution, the data's information on theta is the Schur complement of the trajectory block,
    H = C - Lam - B^T A^-1 B, and its gradient at theta = 0 is g = (H + Lam) theta*; the free
    log stds maximise :func:`log_evidence` within HYPER_RANGE of their defaults; the problem
    is solved again from the current solution with that prior, until the optimum is within 5 %
    of the stds in use (those and their solution are returned: the reported prior is the one
    the estimate was solved with)."""
    from scipy.optimize import minimize   # lazy: scipy.optimize costs ~0.3 s and only batch-selfcal needs it

    sig0 = np.array([float(p[k]) for k in HYPER])
    sig = sig0.copy()
    free = np.asarray(free)
    top = np.array([HYPER_RANGE[1], HYPER_RANGE_COMMON, HYPER_RANGE[1], HYPER_RANGE_COMMON])
    lo, hi = np.log(sig0[free] * HYPER_RANGE[0]), np.log(sig0[free] * top[free])
    n_rounds, moved = 0, np.inf
    while n_rounds < rounds and moved > 0.05:
        A, B, C, g, _ = prob.normal_equations(x)
        lu = splu((A + sp.diags(np.full(A.shape[0], 1e-12))).tocsc())
        H = C - prob.Lam - B.T @ lu.solve(B)
        H = _psd(0.5 * (H + H.T))
        gd = (H + prob.Lam) @ x[prob.nt:]

        def with_(z):
            s = sig.copy()
            s[free] = np.exp(z)
            return s

        def neg(z):
            return -log_evidence(H, gd, _lam_of(prob, with_(z)))

        z0 = np.clip(np.log(sig[free]), lo, hi)
        opt = minimize(neg, z0, method="L-BFGS-B", bounds=list(zip(lo, hi)))
        new = with_(opt.x)
        moved = float(np.max(np.abs(np.log(new[free] / sig[free]))))
        n_rounds += 1
        if moved <= 0.05:   # the prior in use is within 5 % of the evidence's optimum: keep it and its solution
            break
        sig = new
        prob.Lam = _lam_of(prob, sig)
        # the history kept is the last solve's: the objective (its prior) changes per round
        x, hist, converged, it2 = _gauss_newton(prob, x, p)
        it += it2
    ev = {"method": "evidence (type-II ML, Laplace)", "rounds": n_rounds,
          "identified": ", ".join(HYPER[i] for i in free)}
    ev.update({k: float(sig[i]) for i, k in enumerate(HYPER) if (i < 2 and prob.nb) or (i >= 2 and prob.ns)})
    return x, hist, converged, it, ev


def _result(inp, p, prob: _Problem, x, hist, converged, iters, algorithm, res) -> EstimatorResult:
    D, S, K = prob.D, prob.S, prob.K
    A, B, C, _, w = prob.normal_equations(x)
    # marginal covariances: block-tridiagonal selected inversion of A + nuisance correction
    Ac = A.tocoo()
    bi, bj = Ac.row // S, Ac.col // S
    Dg = np.zeros((K, S, S))
    U = np.zeros((max(K - 1, 1), S, S))
    m_d = bi == bj
    np.add.at(Dg, (bi[m_d], Ac.row[m_d] % S, Ac.col[m_d] % S), Ac.data[m_d])
    m_u = bj == bi + 1
    np.add.at(U, (bi[m_u], Ac.row[m_u] % S, Ac.col[m_u] % S), Ac.data[m_u])
    G, Gu = block_tridiag_inverse(Dg, U[:K - 1])
    cov_th = None
    if prob.nth:
        lu = splu((A + sp.diags(np.full(A.shape[0], 1e-12))).tocsc())
        Mx = lu.solve(B)                                 # A^-1 B  (nt, nth)
        Sc_inv = np.linalg.inv(C - B.T @ Mx)
        cov_th = Sc_inv
        Mk = Mx.reshape(K, S, prob.nth)
        G = G + np.einsum("kan,nm,kbm->kab", Mk, Sc_inv, Mk)
        Gu = Gu + np.einsum("kan,nm,kbm->kab", Mk[:-1], Sc_inv, Mk[1:])
    X = x[:prob.nt].reshape(K, S)
    # per set: state at t_set by the Hermite interpolation, covariance through it
    ts = inp.t_set.astype(float)
    k, tau = prob._locate(ts)
    pos = np.zeros((len(ts), 3))
    vel = np.zeros((len(ts), 3))
    pos[:, :D] = prob.positions(X, k, tau)
    vel[:, :D] = prob.positions(X, k, tau, deriv=True)
    (b00, b10, b01, b11), (d00, d10, d01, d11) = hermite(tau)
    h = prob.h
    n = len(ts)
    def lin(c0, c1, c2, c3):  # (n, D, 2S): the set's p (or v) from [x_k, x_k+1]
        L = np.zeros((n, D, 2 * S))
        for a in range(D):
            L[:, a, a], L[:, a, D + a], L[:, a, S + a], L[:, a, S + D + a] = c0, c1 * h, c2, c3 * h
        return L

    Lp = lin(b00, b10, b01, b11)
    Lv = lin(d00 / h, d10 / h, d01 / h, d11 / h)
    Gk = np.zeros((n, 2 * S, 2 * S))
    Gk[:, :S, :S] = G[k]
    Gk[:, S:, S:] = G[k + 1]
    Gk[:, :S, S:] = Gu[k]
    Gk[:, S:, :S] = np.transpose(Gu[k], (0, 2, 1))
    cov_pos = np.full((n, 3, 3), np.nan)
    cov_vel = np.full((n, 3, 3), np.nan)
    cov_pos[:, :D, :D] = np.einsum("nai,nij,nbj->nab", Lp, Gk, Lp)
    cov_vel[:, :D, :D] = np.einsum("nai,nij,nbj->nab", Lv, Gk, Lv)
    if D == 2:
        pos[:, 2] = inp.tag_height if inp.tag_height is not None else 0.0
        cov_pos[:, 2, :] = cov_pos[:, :, 2] = 0.0
        cov_vel[:, 2, :] = cov_vel[:, :, 2] = 0.0
    # per-range status, residual, weight; per-set NIS of the used ranges
    pred = prob.range_model(x)[0]
    resid = prob.d - pred
    e = resid / prob.sig
    used = w >= kernels.FULL_WEIGHT
    st = res.status
    st[prob.ks, prob.js] = np.where(used, api.USED, api.DOWNWEIGHTED)
    innov = np.full(inp.d.shape, np.nan)
    innov[prob.ks, prob.js] = resid
    wt = np.full(inp.d.shape, np.nan)
    wt[prob.ks, prob.js] = w
    nis = np.zeros(n)
    dof = np.zeros(n, np.int64)
    np.add.at(nis, prob.ks[used], e[used] ** 2)
    np.add.at(dof, prob.ks[used], 1)
    n_used = (st == api.USED).sum(axis=1)
    n_rej = (st == api.DOWNWEIGHTED).sum(axis=1)
    res.t = ts
    res.set_row = np.arange(n, dtype=np.int64)
    res.pos, res.vel, res.cov_pos, res.cov_vel = pos, vel, cov_pos, cov_vel
    res.nis = np.where(dof > 0, nis, np.nan)
    res.nis_dof = dof
    res.n_used, res.n_rejected = n_used.astype(np.int64), n_rej.astype(np.int64)
    res.status, res.innovation, res.weight = st, innov, wt
    res.cost_history = [float(c) for c in hist]
    res.smoothed = True
    ids = list(inp.anchor_ids)
    extras: dict[str, Any] = {
        "initialised": True, "init": "rts", "converged": bool(converged), "iterations": int(iters),
        "n_knots": int(K), "knot_s": h, "final_cost": float(hist[-1]),
        "n_ranges_used": int(used.sum()), "n_downweighted": int((~used).sum()),
        "residual_rms_m": float(np.sqrt(np.mean(resid[used] ** 2))) if used.any() else None,
    }
    th = x[prob.nt:]
    if prob.nb:
        extras["anchor_bias_m"] = {ids[i]: float(th[i]) for i in range(prob.N)}
        extras["anchor_bias_std_m"] = {ids[i]: float(np.sqrt(cov_th[i, i])) for i in range(prob.N)}
    if prob.ns:
        o = prob.nb
        extras["anchor_scale"] = {ids[i]: float(th[o + i]) for i in range(prob.N)}
        extras["anchor_scale_std"] = {ids[i]: float(np.sqrt(cov_th[o + i, o + i])) for i in range(prob.N)}
    res.extras = extras
    return res


@register_algorithm("batch", "robust batch MAP smoother: WNA Gaussian-process trajectory, Huber IRLS, sparse Gauss-Newton",
                    params=COMMON_PARAMS, bound="smoother")
def batch(inp: EstimatorInput, params: dict) -> EstimatorResult:
    return run_batch(inp, params, "batch")


@register_algorithm("batch-selfcal", "batch smoother that also estimates a range bias and scale per anchor",
                    params=SELFCAL_PARAMS, bound="smoother")
def batch_selfcal(inp: EstimatorInput, params: dict) -> EstimatorResult:
    return run_batch(inp, params, "batch-selfcal", SELFCAL_DEFAULTS)

