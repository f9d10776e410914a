"""The batch smoother's solver against scipy.optimize.least_squares on the same objective.

``batch`` (uwbloc/core/estimators/batch.py) hand-writes a damped Gauss-Newton on the sparse
normal equations (SuperLU on the block-tridiagonal trajectory block, Schur complement for
the per-anchor nuisance parameters) instead of calling ``least_squares``. This benchmark is
the evidence for that choice: both minimise the identical objective (linear loss: the
stacked residuals of ``_Problem.stacked``, checked equal to ``_Problem.cost``), from the
same start (the RTS smoother), on a simulated Hanyang-like geometry (4 anchors in a ~2 m
cluster, tag out to ~40 m: the lateral direction is ~1000x weaker than the radial one) with
per-anchor biases and scale errors to self-calibrate. ``least_squares`` gets the sparse
Jacobian (``trf``, ``tr_solver="lsmr"``, the only sparse option) and the same stopping
tolerance on the step; we report time and the final cost each reaches.
"""

from __future__ import annotations

import time

import numpy as np


def _problem(seed: int = 3):
    """Hanyang-like: 4 anchors in a ~2 m cluster, the tag drives out to 40 m at 1.2 m/s and
    comes back in a zigzag (+-5 m laterally, 5 m steps), ranges at 10 Hz per anchor with
    0.05 m noise, a per-anchor bias (std 3 cm) and scale error (std 0.1 %), 10 % missing."""
    from uwbloc.core.estimators.api import EstimatorInput

    rng = np.random.default_rng(seed)
    A = np.array([[2.5775, 0.87, 1.97], [2.5775, -0.87, 1.97], [2.5775, -0.87, 0.5], [0.69, 0.87, 0.5]])
    way = [(-2.5, -4.0), (40.0, -4.0)]
    x = 40.0
    while x > 10.0:
        way += [(x, 5.0), (x - 5.0, 5.0), (x - 5.0, -5.0)] if len(way) % 2 == 0 else [(x, -5.0), (x - 5.0, -5.0), (x - 5.0, 5.0)]
        x -= 5.0
    way += [(-2.5, -4.0)]
    W = np.array(way)
    seg = np.hypot(*np.diff(W, axis=0).T)
    s_way = np.concatenate([[0.0], np.cumsum(seg)])
    t_end = s_way[-1] / 1.2
    t = np.arange(0.0, t_end, 0.1)
    s_t = 0.5 * s_way[-1] * (1 - np.cos(np.pi * t / t_end))  # smooth start and stop
    P = np.c_[np.interp(s_t, s_way, W[:, 0]), np.interp(s_t, s_way, W[:, 1])]
    from scipy.ndimage import gaussian_filter1d
    P = gaussian_filter1d(P, 10, axis=0)  # round the corners (1 s)
    N = 4
    bias, scale = rng.normal(0, 0.03, N), rng.normal(0, 0.001, N)
    r = np.sqrt(((P[:, None, :] - A[None, :, :2]) ** 2).sum(-1) + (1.0 - A[None, :, 2]) ** 2)
    d = r * (1 + scale) + bias + rng.normal(0, 0.05, r.shape)
    d[rng.random(d.shape) < 0.1] = np.nan
    n = len(t)
    t_node = t[:, None] - 0.01 * (N - np.arange(N))[None, :]
    return EstimatorInput(tag="T1", t_set=t, t_node=np.where(np.isfinite(d), t_node, np.nan), d=d,
                          sigma=np.full((n, N), 0.05), anchors=A, anchor_known=np.ones(N, bool),
                          anchor_ids=["3", "5", "9", "12"], dimension=2, tag_height=1.0,
                          set_index=np.arange(n, dtype=np.int64))


def run() -> list[dict]:
    from scipy.optimize import least_squares

    from uwbloc.core.estimators import batch as B

    inp = _problem()
    params = {"loss": "none", "sigma_floor_m": 0.0, "accel_sigma": 0.5, **B.SELFCAL_DEFAULTS}
    p = B.resolve_params(params)
    B.run_batch(inp, params, "batch-selfcal")  # JIT / import warm-up
    t0 = time.perf_counter()
    ours = B.run_batch(inp, params, "batch-selfcal")
    t_ours = time.perf_counter() - t0
    prob = B._Problem(inp, p)
    X0 = B._initial_trajectory(inp, p, prob)
    x0 = np.concatenate([X0.reshape(-1), np.zeros(prob.nth)])
    f0, _ = prob.stacked(x0)
    assert abs(0.5 * f0 @ f0 - prob.cost(x0)) <= 1e-9 * max(prob.cost(x0), 1.0), "stacked residuals != cost"
    t0 = time.perf_counter()
    ls = least_squares(lambda x: prob.stacked(x)[0], x0, jac=lambda x: prob.stacked(x)[1], method="trf",
                       tr_solver="lsmr", xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=200)
    t_ls = time.perf_counter() - t0
    c_ours = ours.cost_history[-1]
    c_ls = float(prob.cost(ls.x))
    ratio = t_ls / t_ours
    return [{"name": "batch-selfcal solve, Hanyang-like run (4 clustered anchors, 10 Hz, ~160 s) (s)", "value": t_ours,
             "unit": "s", "baseline": t_ls, "ratio": ratio,
             "target": f">= 5x faster than least_squares trf/lsmr on the same objective and no worse a cost "
                       f"(ours {c_ours:.2f} in {len(ours.cost_history) - 1} iterations, theirs {c_ls:.2f} "
                       f"in {ls.nfev} evaluations)",
             "met": bool(ratio >= 5 and c_ours <= c_ls * (1 + 1e-6))}]
