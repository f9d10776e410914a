"""EKF in normal form (thesis 6.1): all valid ranges of a measurement set in one update.

State ``x = [p, v]`` (D = 2 or 3 position axes), white-noise-acceleration prediction
(:mod:`~uwbloc.core.estimators.motion`, Eqs. 6.2-6.4) from the previous set's time to this
set's time ``t_set`` (the thesis' t_package: the ~30 ms spacing of the ranges is ignored).
Update with the m valid ranges of the set (Eqs. 6.5-6.8, Eq. 2.2x of the EKF):

    y = d - h(x^-)                      (m,)     innovation
    H = dh/dx at x^-                    (m, 2D)  rows (p - a_j)^T / h_j, 0   (Eq. 6.7)
    R = diag(r_factor * sigma_j^2)               per-range sigma from the calibration (Eq. 6.8)
    S = H P^- H^T + R,   K = P^- H^T S^-1
    x^+ = x^- + K y,     P^+ = (I - K H) P^- (I - K H)^T + K R K^T   (Joseph form)

No correction when the set has no valid range (prediction only; the thesis' text says
"when one observation contains non-valid distance measurements the correction step would
be skipped", read here as: invalid ranges are left out, a set with none is skipped).
The update is exactly filterpy's ``ExtendedKalmanFilter.update`` (K from ``inv(S)``, Joseph
form), which ``tests/test_filters.py`` checks to 1e-9 on the same data.

Gating and IRLS reweighting (:mod:`~uwbloc.core.estimators.robust`) happen inside
:func:`update_nb` when enabled; the plain ``ekf-normal`` has both off.

Initialisation (both forms, see :func:`uwbloc.core.estimators.filtering.initial_state`):
with a prior position in the input (``prior_pos``) the filter starts there with
``init_pos_sigma`` / ``init_vel_sigma`` and updates from the first set; otherwise at the
first set with >= D + 1 valid ranges, by weighted Gauss-Newton multilateration on that set
(position and its covariance (H^T R^-1 H)^-1), velocity 0 +- ``init_vel_sigma``; that set's
ranges are counted as used (by the initialisation) and filtering starts at the next set.
Sets before the initial one produce no estimate.

Why numba: the filter is a sequential recursion (each step needs the previous posterior),
so numpy cannot vectorise it over time; a plain-Python loop with small numpy matrices costs
~20-50 us per set (as filterpy does); the compiled loop costs ~1 us.
"""

from __future__ import annotations

from uwbloc.core.estimators.api import EstimatorInput, EstimatorResult, register_algorithm
from uwbloc.core.estimators.filtering import chunked, run_ekf
from uwbloc.core.estimators.kernels import update_nb  # noqa: F401  (re-export)
from uwbloc.core.estimators.losses import LOG2PI  # noqa: F401  (re-export)


@register_algorithm("ekf-normal", "EKF in normal form (thesis 6.1): all valid ranges of a set in one update",
                    bound="filter-normal", params="filter",
                    chunks=chunked("normal", "ekf-normal"))
def ekf_normal(inp: EstimatorInput, params: dict) -> EstimatorResult:
    return run_ekf(inp, params, form="normal", algorithm="ekf-normal", variant="ekf-normal")
