"""The EKF family's parameters: one record, one place for every default.

``ekf-normal``, ``ekf-separated``, ``ekf-robust``, ``ekf-separated-robust``, ``rts`` (and the
filters that start the batch smoothers and the rigid-body filters) read their parameters
from :class:`FilterParams`; a variant differs from the plain filter only by the overrides
in :data:`VARIANTS`. The localize stage validates ``[localize]`` into the same record, so
a default written here is the default everywhere (``tests/test_params.py`` checks that
every registered algorithm's defaults come from this module).

=================  =========  ==========================================================
accel_sigma        0.5        white-noise acceleration std per axis (m/s^2), Eq. 6.3. The
                              localize stage identifies it from the data unless written
                              (:mod:`~uwbloc.core.estimators.noise`)
q_factor           1.0        Q multiplier (tuning, thesis 7.2): Q = q_factor Q(accel_sigma)
r_factor           1.0        R multiplier: R = r_factor diag(sigma_j^2)
motion_model       continuous "continuous" WNA (closed under splitting a step: right for ranges at any
                              times, one per set or many) or "piecewise" (thesis Eq. 6.4)
gate_prob          0          chi-square gate probability per range (0 = no gate)
loss               none       :mod:`~uwbloc.core.estimators.losses`: none, huber, gm, hampel
loss_c             None       loss tuning constant in sigmas (None = the loss's default)
irls_iters         5          IRLS iterations per update (robust losses only)
gate_reset         5          re-acquire after this many updates in a row with a rejection and fewer than D
                              (normal form) / 1 (separated) fully weighted ranges (0 = never):
                              gate off once, position variance += reset_sigma^2, velocity
                              variance += init_vel_sigma^2
reset_sigma        10.0       (m) see gate_reset
robust_set         False      separated form with a loss: the weights of a set's ranges come from a
                              joint IRLS over the set before any of them updates the state (each range
                              at its own time; kernels.set_weights_nb), a lone range keeps its
                              prior-standardised weight. True in ekf-separated-robust
init_gate_prob     0.999      an initial fit must pass a chi-square test of its residuals at this
                              probability (fits with more ranges than unknowns)
init_window_s      1.0        initialisation window (s): a constant-velocity fit of the ranges of
                              the first such window when no single set fixes the position
init_max_tries     40         initialisation attempts (sets or windows) before giving up
init_lookahead_s   30.0       when the initial fit has several local minima (a mirror image),
                              the one whose plain-EKF run explains the next this-many seconds
                              best (innovation log-likelihood) starts the filter
init_pos_sigma     1.0        prior position std (m) when the input has prior_pos
init_vel_sigma     1.0        initial velocity std (m/s)
=================  =========  ==========================================================
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from uwbloc.core.estimators import losses

MOTION_MODELS = ("piecewise", "continuous")


@dataclass(frozen=True)
class FilterParams:
    accel_sigma: float = 0.5
    q_factor: float = 1.0
    r_factor: float = 1.0
    motion_model: str = "continuous"
    gate_prob: float = 0.0
    loss: str = "none"
    loss_c: float | None = None
    irls_iters: int = 5
    gate_reset: int = 5
    robust_set: bool = False
    reset_sigma: float = 10.0
    init_gate_prob: float = 0.999
    init_window_s: float = 1.0
    init_max_tries: int = 40
    init_lookahead_s: float = 30.0
    init_pos_sigma: float = 1.0
    init_vel_sigma: float = 1.0

    def __post_init__(self) -> None:
        losses.check(self.loss)
        if self.motion_model not in MOTION_MODELS:
            raise ValueError(f"motion_model: expected one of {list(MOTION_MODELS)}, got {self.motion_model!r}")
        if not 0.0 <= float(self.gate_prob) < 1.0:
            raise ValueError(f"gate_prob: expected 0 <= p < 1, got {self.gate_prob}")
        if not 0.0 <= float(self.init_gate_prob) < 1.0:
            raise ValueError(f"init_gate_prob: expected 0 <= p < 1, got {self.init_gate_prob}")
        for k in ("accel_sigma", "q_factor", "r_factor", "init_window_s", "init_pos_sigma", "init_vel_sigma"):
            if not float(getattr(self, k)) > 0:
                raise ValueError(f"{k}: expected > 0, got {getattr(self, k)}")
        for k in ("irls_iters", "gate_reset", "init_max_tries"):
            if int(getattr(self, k)) < 0:
                raise ValueError(f"{k}: expected >= 0, got {getattr(self, k)}")

    @property
    def c(self) -> float:
        """The loss constant in effect."""
        return losses.constant(self.loss, self.loss_c)

    def replace(self, **kw: Any) -> "FilterParams":
        return replace(self, **kw)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["loss_c"] = self.c
        return d

    @classmethod
    def from_dict(cls, params: dict[str, Any], base: "FilterParams | None" = None,
                  ignore: tuple[str, ...] = ()) -> "FilterParams":
        """Validated record from a dict (None values keep the default); unknown keys raise."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(params) - names - set(ignore))
        if unknown:
            raise ValueError(f"unknown filter parameter(s): {unknown}")
        kw = {k: v for k, v in params.items() if k in names and v is not None}
        return replace(base or cls(), **kw)


NAMES = tuple(f.name for f in fields(FilterParams))
DEFAULTS = FilterParams()
# the robust variants: IRLS with Hampel's redescending loss (flat core: full weight within
# 2 sigma, so nothing is lost on Gaussian data; losses.py says why), the gate off (robust.py)
ROBUST = {"loss": "hampel", "gate_prob": 0.0, "irls_iters": 5, "gate_reset": 5}
ROBUST_SEPARATED = {**ROBUST, "robust_set": True}
PLAIN = {"loss": "none", "gate_prob": 0.0}
# the parameters every estimator of the family shares with the batch smoothers
COMMON = ("accel_sigma", "q_factor", "r_factor")

# what localize runs when [localize] algorithms is not written (importers and `uwbloc simulate`
# write this list plus what their data allows: selfloc, the rigid-body estimators)
DEFAULT_ALGORITHMS = ("ekf-normal", "ekf-separated", "ekf-robust", "ekf-separated-robust", "rts", "batch",
                      "batch-selfcal")

# algorithm -> (form, robust)
VARIANTS = {"ekf-normal": ("normal", False), "ekf-separated": ("separated", False),
            "ekf-robust": ("normal", True), "ekf-separated-robust": ("separated", True)}
OVERRIDES = {"ekf-normal": PLAIN, "ekf-separated": PLAIN, "ekf-robust": ROBUST,
             "ekf-separated-robust": ROBUST_SEPARATED}


def variant(name: str, params: dict[str, Any], ignore: tuple[str, ...] = ()) -> FilterParams:
    """The record of EKF variant ``name`` with the caller's ``params`` on top."""
    return FilterParams.from_dict({**OVERRIDES[name], **params}, ignore=ignore)
