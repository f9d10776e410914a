"""Rauch-Tung-Striebel fixed-interval smoother on top of the EKF (offline logs).

The forward pass (any EKF variant of :mod:`~uwbloc.core.estimators.filtering`) stores per
epoch the predicted (x^-_e, P^-_e) and filtered (x_e, P_e) moments; the backward pass is

    C_e   = P_e F_{e+1}^T (P^-_{e+1})^{-1}             F_{e+1} = F(t_{e+1} - t_e)
    x^s_e = x_e + C_e (x^s_{e+1} - x^-_{e+1})
    P^s_e = P_e + C_e (P^s_{e+1} - P^-_{e+1}) C_e^T

(linearised about the forward EKF's estimates, as usual for an "extended" RTS). Since the
pipeline is offline, every estimate uses all ranges before and after it, so the smoothed
track beats every causal filter (checked against the filter's PCRLB in the tests).

``rts`` smooths the **robust separated-form** EKF by default (``base =
"ekf-separated-robust"``: the ranges of a set are ~30 ms apart, which the normal form
ignores, and the smoothed track must beat every filter); set ``base`` to ``ekf-normal``,
``ekf-separated`` or ``ekf-robust`` for the others. The
rejected/down-weighted ranges are those of the forward pass.
"""

from __future__ import annotations

from uwbloc.core.estimators.api import EstimatorInput, EstimatorResult, register_algorithm
from uwbloc.core.estimators.filtering import EkfChunks
from uwbloc.core.estimators.kernels import rts_nb  # noqa: F401  (re-export)
from uwbloc.core.estimators.params import VARIANTS

BASES = VARIANTS


def rts_chunks(inp: EstimatorInput, params: dict) -> EkfChunks:
    """The smoother over time chunks (:class:`~uwbloc.core.estimators.filtering.EkfChunks`:
    the forward pass's epochs kept per chunk, the backward pass over them in reverse)."""
    params = dict(params)
    base = params.pop("base", "ekf-separated-robust")
    if base not in BASES:
        raise ValueError(f"rts base: expected one of {sorted(BASES)}, got {base!r}")
    # the base filter's robust weights stay per range (robust_set False) unless asked: the
    # set weights of ekf-separated-robust are not yet measured under the smoother on the
    # real recordings, whose regression figures were taken with per-range weights
    params = {"robust_set": False, **params}
    ch = EkfChunks(inp, params, BASES[base][0], "rts", smooth=True, variant=base)
    ch.extra_params["base"] = ch.extra_extras["base"] = base
    return ch


@register_algorithm("rts", "RTS smoother over the robust separated-form EKF (base configurable)",
                    bound="smoother", params="filter", extra_params=("base",), chunks=rts_chunks)
def rts(inp: EstimatorInput, params: dict) -> EstimatorResult:
    ch = rts_chunks(inp, params)
    res = ch.run(0, inp.n_sets)
    res.extras = ch.extras()
    return res
