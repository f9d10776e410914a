"""Outlier mitigation (thesis 6.4, a TODO there): NIS gating and robust (IRLS) reweighting.

Two mechanisms act inside every EKF update of :mod:`uwbloc.core.estimators.filtering`:

1. **Innovation gating.** For each range j of an update, with prior state x^-, covariance
   P^-, innovation ``y_j = d_j - h_j(x^-)`` and innovation variance
   ``s_j = H_j P^- H_j^T + R_j``, the scalar NIS ``y_j^2 / s_j`` is chi-square with 1 dof
   when the models hold. A range whose NIS exceeds ``chi2.ppf(gate_prob, 1)`` is rejected
   (status ``gated``). So that a filter that has drifted cannot lock itself out, gating is
   suspended for one update after ``gate_reset`` consecutive updates in which every range
   was gated (the node is then re-admitted; the counter is reported).

2. **Robust reweighting (IRLS).** The update becomes the M-estimate

       x^+ = argmin (x - x^-)^T P^-^{-1} (x - x^-) + sum_j rho((d_j - h_j(x)) / sigma_j)

   solved by iteratively reweighted least squares on the linearised model: starting with
   w = 1, ``irls_iters`` times: Kalman update with R_j / w_j, posterior residual
   ``e_j = y_j - H_j (x^+ - x^-)``, ``w_j = psi(r_j) / r_j`` with ``r_j = e_j / sigma_j``. An
   update with a single range (separated form) is weighted once by its prior-standardised
   innovation, ``w = psi(u) / u`` with ``u = y / sqrt(s)``: the posterior residual of a lone
   range is mostly absorbed by the state and says little.
   Losses: :mod:`~uwbloc.core.estimators.losses` (Huber, Geman-McClure c = 4, Hampel's
   three-part redescending psi (2, 4, 8); that module says which variant uses which and
   why). Ranges that end with ``w < 0.5`` are
   counted as rejected (status ``downweighted``). The covariance uses the final weights
   (Joseph form), so a down-weighted node costs little information and is re-admitted as
   soon as its residuals are back to normal: no state is kept per node.

``ekf-robust`` = normal-form EKF with Hampel IRLS (2, 4, 8) and the re-acquisition rule
(it used Geman-McClure c = 4 before; :mod:`~uwbloc.core.estimators.losses` says why it
changed); the gate is available (``gate_prob``) but **off by default**: on the simulator's
heavy-tailed NLOS (10 % of ranges, Lomax excess, mean 1 m) any gate, even at 1 - 1e-9,
made things worse (20 seeds: RMSE/bound 1.35 without the gate, 1.99 with it at 1 - 1e-9,
2.1 at 0.9999): a few small undetectable outliers make the filter briefly overconfident and
biased, the gate then rejects the *good* ranges until the re-acquisition rule fires, while
the redescending loss down-weights smoothly and recovers by itself (those figures were
measured with Geman-McClure). ``ekf-separated-robust`` is the same in separated form, with
the weights of a set's ranges from a joint IRLS over the set (``robust_set``).

Manoeuvres. A redescending loss cannot tell an outlier from a turn the motion model did not
predict (a tag turning at a wall): after the turn every range disagrees with the prior, and a
filter that trusts its prior rejects them all and loses the track, where the plain filter,
which takes every range, follows. Two rules keep the robust variants with the plain ones there:

- ``ekf-robust`` (normal form) runs with the normal form's own R level, which the localize
  stage identifies (:func:`uwbloc.core.estimators.noise.set_time_r_factor`): with the
  separated form's R, the normal form's own misfit (a set's ranges taken at the set's time)
  made every range of a fast set an outlier (a 40 m room at 3.5 m/s: 84.8 m RMSE against
  0.66 m for ekf-normal; with the factor, 0.69 m).
- ``ekf-separated-robust``: when most of a set of more ranges than the state has dimensions
  disagrees with the prior, and the set agrees with itself under a widened prior that its
  likelihood prefers, the prior is widened instead (:func:`~uwbloc.core.estimators.kernels.set_weights_nb`).
  On 30 m rooms with 8 anchors (seed 12013, simulated without bias): 0.160 -> 0.049 m
  (ekf-separated 0.047 m); NLOS sets with 8 anchors kept their figures (30 % NLOS, seeds
  12061-12065: 0.0533 -> 0.0517 m; 15 % Lomax(1): 0.0320 m both).
- Re-acquisition (``gate_reset``) of the set-weighted filter: due at a set's start, it comes
  before the set's weights, which are then judged against the widened prior (before, the
  stale prior rejected the whole set again); and a filter lost beyond the widening's reach
  (``reset_sigma``) moves to the set's own robust fit when more of the set agrees with it
  (:func:`~uwbloc.core.estimators.kernels.reacquire_nb`). Seed 12041 (8 anchors, 30 m
  reflecting room): 14.6 m RMSE, 147 m at worst -> 0.62 m (ekf-separated 0.10 m); 6 anchors,
  40 m, seeds 12081-12083: 318 / 0.277 / 0.149 m -> 0.103 / 0.115 / 0.092 m (ekf-separated
  0.070 / 0.049 / 0.056 m); the NLOS figures above unchanged.

What is still weaker: at walls the robust separated filter stays behind the plain one (the
figures above), and the normal form is far from its bound on fast tags whatever its R.
"""

from __future__ import annotations

from uwbloc.core.estimators import losses
from uwbloc.core.estimators.api import EstimatorInput, EstimatorResult, register_algorithm
from uwbloc.core.estimators.filtering import chunked, run_ekf
from uwbloc.core.estimators.params import ROBUST

# kept names (the loss module is the one definition)
LOSSES = losses.CODES
DEFAULT_C = losses.DEFAULT_C
weight = losses.weight
ROBUST_DEFAULTS = ROBUST


@register_algorithm("ekf-robust", "normal-form EKF with Hampel IRLS reweighting (gate optional)",
                    bound="filter-normal", params="filter",
                    chunks=chunked("normal", "ekf-robust"))
def ekf_robust(inp: EstimatorInput, params: dict) -> EstimatorResult:
    return run_ekf(inp, params, form="normal", algorithm="ekf-robust", variant="ekf-robust")


@register_algorithm("ekf-separated-robust", "separated-form EKF with Hampel IRLS reweighting (gate optional)",
                    bound="filter-separated", params="filter",
                    chunks=chunked("separated", "ekf-separated-robust"))
def ekf_separated_robust(inp: EstimatorInput, params: dict) -> EstimatorResult:
    return run_ekf(inp, params, form="separated", algorithm="ekf-separated-robust", variant="ekf-separated-robust")
