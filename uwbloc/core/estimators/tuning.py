"""Q-factor / R-factor grid search (thesis 7.2), batched.

The thesis tunes the filters by scaling the process noise Q and measurement noise R with
factors and keeping the pair with the lowest RMSE. Here the grid is ``q_factors x
r_factors`` (G points) and the criterion is selectable:

- ``rmse``: position RMSE against ground truth at the set times (needs truth);
- ``loglik``: innovation log-likelihood sum_k -1/2 (y_k^T S_k^-1 y_k + log det S_k + m_k log 2 pi)
  (no truth needed; maximised);
- ``nis``: NIS consistency |mean NIS per dof - 1| (no truth needed; minimised).

Batching: the plain filter (no gate, no robust loss: what ``ekf-normal`` runs) goes through
:func:`~uwbloc.core.estimators.kernels.grid_plain_kernel`, which carries all G states and
covariances as arrays over the grid axis (innermost, contiguous) and advances them together
set by set, so every arithmetic step is one vectorisable loop over G; epochs, the initial
state and the truth at the set times are prepared once, and only the criteria are
accumulated (no per-epoch states, covariances or per-range statuses). Gated/robust variants
use :func:`~uwbloc.core.estimators.kernels.grid_kernel` (one compiled pass per grid point,
still without the per-run preparation and result assembly). ``bench/bench_filter.py``
measures both against one ``ekf-normal`` call per grid point. No thread parallelism: the
project's machines are shared.

For a linear Kalman filter, scaling Q and R by the same factor leaves the gain unchanged
(the RMSE depends on q/r only, up to the prior and the gate); the log-likelihood does not,
which is why the grid keeps both axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uwbloc.core.estimators import losses
from uwbloc.core.estimators.api import EstimatorInput
from uwbloc.core.estimators.filtering import build_epochs, gate_threshold, initial_state, resolve_params
from uwbloc.core.estimators.kernels import grid_kernel, grid_plain_kernel
from uwbloc.core.estimators.motion import MODELS
from uwbloc.core.estimators.ranging import vertical_offsets

CRITERIA = ("rmse", "loglik", "nis")
DEFAULT_Q_FACTORS = (0.1, 0.3, 1.0, 3.0, 10.0)
DEFAULT_R_FACTORS = (0.3, 0.5, 1.0, 2.0, 4.0)





@dataclass
class TuningResult:
    q_factors: np.ndarray   # (G,)
    r_factors: np.ndarray   # (G,)
    rmse: np.ndarray        # (G,) NaN without truth
    loglik: np.ndarray
    nis_per_dof: np.ndarray
    criterion: str
    best: int               # index of the best grid point

    def rows(self) -> list[dict]:
        return [{"q_factor": float(q), "r_factor": float(r), "rmse_m": float(e), "loglik": float(l),
                 "nis_per_dof": float(n), "best": i == self.best}
                for i, (q, r, e, l, n) in enumerate(zip(self.q_factors, self.r_factors, self.rmse, self.loglik,
                                                         self.nis_per_dof))]


def tune_grid(inp: EstimatorInput, params: dict, q_factors=DEFAULT_Q_FACTORS, r_factors=DEFAULT_R_FACTORS,
              criterion: str = "loglik", truth_pos_set: np.ndarray | None = None) -> TuningResult | None:
    """Normal-form EKF over the grid; ``truth_pos_set (n, D)`` true positions at t_set (NaN = none).

    Returns None when the filter cannot be initialised. ``params`` as for the filters
    (gate/loss included: tune the variant you will run).
    """
    if criterion not in CRITERIA:
        raise ValueError(f"criterion: expected one of {CRITERIA}, got {criterion!r}")
    if criterion == "rmse" and truth_pos_set is None:
        raise ValueError("criterion 'rmse' needs ground truth")
    p = resolve_params(params)
    D = inp.dimension
    dz = vertical_offsets(inp.anchors, D, inp.tag_height)
    anchors = np.ascontiguousarray(np.nan_to_num(inp.anchors, nan=0.0), dtype=float)
    t_ep, ep_ptr, ep_set, r_set, r_anchor, r_d, r_sigma = build_epochs(inp, "normal")
    init = initial_state(inp, {**p, "r_factor": 1.0}, dz)
    if init is None:
        return None
    x0, P0, k_init, init_mask = init.x0, init.P0, init.k, init.mask
    e0, t0 = (k_init + 1, float(inp.t_set[k_init])) if init_mask is not None else (0, float(inp.t_set[0]))
    Q, R = np.meshgrid(np.asarray(q_factors, float), np.asarray(r_factors, float), indexing="ij")
    qf, rf = Q.ravel(), R.ravel()
    has_truth = truth_pos_set is not None
    truth = np.ascontiguousarray(truth_pos_set if has_truth else np.zeros((inp.n_sets, D)), dtype=float)
    if losses.code(p["loss"]) == 0 and float(p["gate_prob"]) == 0.0:  # plain EKF: all G filters vectorised
        out = grid_plain_kernel(t_ep, ep_ptr, ep_set, r_anchor, r_d, r_sigma**2, anchors, dz, D, x0, P0, e0, t0,
                                float(p["accel_sigma"]), MODELS[p["motion_model"]], qf, rf, truth, has_truth)
    else:
        out = grid_kernel(t_ep, ep_ptr, ep_set, r_anchor, r_d, r_sigma**2, anchors, dz, D, x0, P0, e0, t0,
                      float(p["accel_sigma"]), MODELS[p["motion_model"]], gate_threshold(float(p["gate_prob"])),
                          losses.code(p["loss"]), float(p["loss_c"]), int(p["irls_iters"]), int(p["gate_reset"]),
                          float(p["reset_sigma"]) ** 2, float(p["init_vel_sigma"]) ** 2, qf, rf,
                          truth, has_truth)
    rmse = np.where(out[:, 1] > 0, np.sqrt(out[:, 0] / np.maximum(out[:, 1], 1)), np.nan) if has_truth else np.full(len(qf), np.nan)
    nis = np.where(out[:, 4] > 0, out[:, 3] / np.maximum(out[:, 4], 1), np.nan)
    ll = out[:, 2]
    crit_vals = {"rmse": rmse, "loglik": ll, "nis": nis}[criterion]
    if not np.any(np.isfinite(crit_vals)):
        raise ValueError(f"tuning criterion {criterion!r}: no grid point has a value (for rmse: the ground truth "
                         "does not overlap the ranges' times)")
    if criterion == "rmse":
        best = int(np.nanargmin(rmse))
    elif criterion == "loglik":
        best = int(np.nanargmax(ll))
    else:
        best = int(np.nanargmin(np.abs(nis - 1.0)))
    return TuningResult(qf, rf, rmse, ll, nis, criterion, best)
