"""A minimal generator of range data that follows the filters' models exactly.

For the estimator tests and benchmarks (the pipeline's simulator is
``uwbloc.core.simulate``; this one exists so the bound checks use *exactly* the model the
PCRLB assumes, with no I/O): WNA truth (:mod:`~uwbloc.core.estimators.motion`) on the grid
of every set time and range time, ranges ``d = ||p(t_node) - a|| + N(0, sigma^2)``, a
missing pattern (i.i.d. with probability ``p_missing``), optional NLOS outliers (with
probability ``nlos_rate`` a positive bias ~ Exponential(mean ``nlos_scale``) is added).
Range j of a set is measured at ``t_set - (N - j) * slot_s`` (thesis 6.2: the last node
one slot before the package time); ``slot_s = 0`` makes the ranges simultaneous.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uwbloc.core.estimators.api import EstimatorInput
from uwbloc.core.estimators.motion import MODELS, process_noise, transition
from uwbloc.core.estimators.params import DEFAULTS


@dataclass
class SynthRun:
    inp: EstimatorInput
    grid_t: np.ndarray       # truth grid (s)
    grid_x: np.ndarray       # (g, 2D) true state on the grid
    truth_pos_set: np.ndarray  # (n, D) true position at each set time
    truth_vel_set: np.ndarray
    nlos: np.ndarray         # (n, N) bool: outlier injected
    x0: np.ndarray           # true initial state (at the first grid time)

    def truth_at(self, t: np.ndarray) -> np.ndarray:
        idx = np.searchsorted(self.grid_t, t)
        idx = np.clip(idx, 0, len(self.grid_t) - 1)
        if not np.allclose(self.grid_t[idx], t, atol=1e-9):
            raise ValueError("truth requested off the generation grid")
        D = self.inp.dimension
        return self.grid_x[idx, :D]


THESIS_ANCHORS = np.array([[0.0, 0.0, 0.0], [150.0, 0.0, 0.0], [150.0, 150.0, 0.0], [0.0, 150.0, 0.0]])


def generate(seed: int, n_sets: int = 1000, dt: float = 0.5, anchors: np.ndarray | None = None,
             sigma: float | np.ndarray = 0.1, accel_sigma: float = 0.5, p_missing: float = 0.1,
             nlos_rate: float = 0.0, nlos_scale: float = 1.0, slot_s: float = 0.0, model: int | None = None,
             x0: tuple[float, ...] = (75.0, 75.0, 1.0, 1.0), dim: int = 2, tag_height: float | None = None,
             prior_sigma: tuple[float, float] | None = (1.0, 1.0)) -> SynthRun:
    if model is None:  # the filters' default process model
        model = MODELS[DEFAULTS.motion_model]
    rng = np.random.default_rng(seed)
    A = THESIS_ANCHORS.copy() if anchors is None else np.asarray(anchors, float)
    N = A.shape[0]
    sig = np.broadcast_to(np.asarray(sigma, float), (N,)).copy()
    t_set = np.arange(n_sets) * dt + (N * slot_s + 1.0)
    t_node = t_set[:, None] - (N - np.arange(N))[None, :] * slot_s
    grid = np.unique(np.concatenate([t_set, t_node.ravel()]))
    S = 2 * dim
    x = np.asarray(x0, float)[:S].copy()
    X = np.zeros((len(grid), S))
    X[0] = x
    x_true0 = x.copy()
    if model == 0:
        # piecewise-constant acceleration a_i on [grid_i, grid_i+1): closed form by cumsum
        h = np.diff(grid)
        a = rng.standard_normal((len(h), dim)) * accel_sigma
        v = np.vstack([x[dim:], x[dim:] + np.cumsum(a * h[:, None], axis=0)])
        dp = v[:-1] * h[:, None] + 0.5 * a * h[:, None] ** 2
        X[:, :dim] = np.vstack([x[:dim], x[:dim] + np.cumsum(dp, axis=0)])
        X[:, dim:] = v
    else:
        for i in range(1, len(grid)):
            h = grid[i] - grid[i - 1]
            w = rng.multivariate_normal(np.zeros(S), process_noise(h, dim, accel_sigma, model), method="svd")
            x = transition(h, dim) @ x + w
            X[i] = x
    run = SynthRun(None, grid, X, None, None, None, x_true0)  # type: ignore[arg-type]
    pn = X[np.searchsorted(grid, t_node.ravel())].reshape(n_sets, N, S)[:, :, :dim]
    diff = pn - A[None, :, :dim]
    r2 = np.sum(diff**2, axis=-1)
    if dim == 2 and tag_height is not None:
        r2 = r2 + (tag_height - A[None, :, 2]) ** 2
    d = np.sqrt(r2) + rng.standard_normal((n_sets, N)) * sig[None, :]
    nlos = rng.random((n_sets, N)) < nlos_rate
    d = d + np.where(nlos, rng.exponential(nlos_scale, (n_sets, N)), 0.0)
    missing = rng.random((n_sets, N)) < p_missing
    d[missing] = np.nan
    tn = t_node.copy()
    tn[missing] = np.nan
    prior_pos = prior_vel = None
    if prior_sigma is not None:
        # the filters' prior: truth at the first *set* time plus N(0, prior_sigma^2)
        xs0 = X[np.searchsorted(grid, t_set[0])] if slot_s == 0 else X[0]
        prior_pos = np.zeros(3)
        prior_vel = np.zeros(3)
        prior_pos[:dim] = xs0[:dim] + rng.standard_normal(dim) * prior_sigma[0]
        prior_vel[:dim] = xs0[dim:] + rng.standard_normal(dim) * prior_sigma[1]
    inp = EstimatorInput(tag="T1", t_set=t_set, t_node=tn, d=d, sigma=np.tile(sig, (n_sets, 1)), anchors=A,
                         anchor_known=np.ones(N, bool), anchor_ids=[f"A{j}" for j in range(N)], dimension=dim,
                         tag_height=tag_height, slot_s=slot_s, set_index=np.arange(n_sets),
                         prior_pos=prior_pos, prior_vel=prior_vel)
    iset = np.searchsorted(grid, t_set)
    run.inp = inp
    run.truth_pos_set = X[iset, :dim]
    run.truth_vel_set = X[iset, dim:]
    run.nlos = nlos
    return run
