"""EKF in separated form (thesis 6.2): one scalar update per range, at the range's own time.

The ranges of a set are measured one after the other (~30 ms apart, Fig. 6.1); the stamp
stage gives each its time ``t_node``. Every valid range becomes its own epoch, epochs are
sorted by time (stable: ties keep set then slot order), and the filter predicts over the
variable interval between consecutive ranges (``Q(dt)`` of Eq. 6.4 with that dt) and then
updates with the single range:

    s = H_j P^- H_j^T + R_j,   K = P^- H_j^T / s,   x^+ = x^- + K y_j,
    P^+ = (I - K H_j) P^- (I - K H_j)^T + K R_j K^T

(the batch update of :mod:`~uwbloc.core.estimators.ekf_normal` with m = 1). The estimate
reported for a set is the state after its last range (in time order, any set), predicted to
the set's time ``t_set`` (mean only plus Q for the covariance), so the normal and separated
trajectories share time stamps and can be scored alike. A set's NIS is the sum of its
ranges' scalar NIS (dof = number of ranges used).

Note the separated form sees one range per update, so a single outlier moves the state
with nothing to contradict it in the same update (thesis 6.2, last paragraph): use
``ekf-separated-robust`` (gating + reweighting) on real data.
"""

from __future__ import annotations

from uwbloc.core.estimators.api import EstimatorInput, EstimatorResult, register_algorithm
from uwbloc.core.estimators.filtering import chunked, run_ekf


@register_algorithm("ekf-separated", "EKF in separated form (thesis 6.2): one update per range at its own time",
                    bound="filter-separated", params="filter",
                    chunks=chunked("separated", "ekf-separated"))
def ekf_separated(inp: EstimatorInput, params: dict) -> EstimatorResult:
    return run_ekf(inp, params, form="separated", algorithm="ekf-separated", variant="ekf-separated")
