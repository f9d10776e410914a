"""Robust losses of the estimator family: one definition, one constant per loss.

Every robust estimator of :mod:`uwbloc.core.estimators` (the robust EKFs' IRLS update, the
batch smoothers' IRLS Gauss-Newton, the noise identification) takes its loss from here.
A loss is written for a *standardised* residual ``r = e / sigma`` as

    rho(r)    the loss (rho(r) ~ r^2 / 2 near 0, so the Gaussian case is the limit)
    w(r)      the IRLS weight psi(r) / r, psi = rho' (1 = full weight)

=========  ===========  =========================================================================
loss       c (default)  weight w(r)
=========  ===========  =========================================================================
none       -            1
huber      1.345        1 for |r| <= c, c / |r| beyond (convex; 95 % efficiency at the Gaussian)
gm         4.0          1 / (1 + (r/c)^2)^2 (Geman-McClure, redescending)
hampel     2, 4, 8      Hampel's three-part redescending psi: 1 for |r| <= a, a / |r| up to b,
                        a (c - |r|) / ((c - b) |r|) up to c, 0 beyond (a, b, c = c * (1, 2, 4))
=========  ===========  =========================================================================

The constants are the textbook ones, not tuned on a recording: Huber's 1.345 (95 %
asymptotic efficiency under Gaussian noise), Hampel's (2, 4, 8) (the defaults of Hampel et
al. 1986 and R's ``MASS::psi.hampel``). **Geman-McClure: c = 4** in every estimator (it was
2, 3 or 4 in different places before); with c = 4 a 1 m NLOS excess at sigma 0.1 m gets
w ~ 2e-4.

Which loss each robust EKF uses (``params.VARIANTS``), measured on the simulator (12 seeds,
true noise given; RMSE relative to the plain filter on Gaussian data, and to the clean
filter bound with 10 % heavy-tailed NLOS; ``bench/bench_selftune.py`` prints these figures):

- ``ekf-robust`` (normal form, IRLS on the posterior residuals of a whole set): Hampel.
  Geman-McClure c = 4 was its loss before; on the CLI's default path (noise identified,
  ``uwbloc simulate --no-bias [--nlos-rate 0.1]`` + ``uwbloc run``, seeds 3000-3029, none
  used for any default) Geman-McClure cost 1.004-1.035x ekf-normal's RMSE on clean data
  (10 seeds; above the 1.02x a robust variant may cost) and Hampel 0.999-1.010x; under
  10 % heavy-tailed NLOS (30 seeds) Hampel's pooled RMSE is 1.013x Geman-McClure's (worst
  seed 1.10x), both 0.50x ekf-normal's, and no seed diverged (an earlier measurement, with
  the true noise given and before the identification, had one seed in 20 at 4x). On real
  recordings whose identified R is inflated for correlated errors (Hanyang) the
  standardised residuals are ~0.3 and Geman-McClure's weight (0.99 there) alone made
  ekf-robust worse than ekf-normal (0.6895 vs 0.6878 m); Hampel's is exactly 1.
- ``ekf-separated-robust`` (one range per update): Hampel. Weighted once by its
  prior-standardised innovation it reached 1.006x clean but 1.96x under NLOS (a lone range
  cannot be judged by the other ranges of its set); since the weights of a set's ranges come
  from a joint IRLS over the set (``robust_set``, each range at its own time), on the CLI's
  default path (seeds 1000-1003, noise identified): 1.000-1.003x the plain filter clean,
  1.32-1.51x the clean bound under 10 % NLOS. Geman-McClure would cost 1.039x on every clean
  recording (its weight is already 0.88 at |r| = 1, a redescending loss with a flat core loses
  nothing there).

The numba kernel :func:`uwbloc.core.estimators.kernels.weight_nb` implements the same
weights with the integer codes :data:`CODES` (``tests/test_losses.py`` checks that the two
agree to 1e-12).
"""

from __future__ import annotations

import numpy as np

CODES = {"none": 0, "huber": 1, "gm": 2, "hampel": 3}
DEFAULT_C = {"none": 0.0, "huber": 1.345, "gm": 4.0, "hampel": 2.0}
HAMPEL_B, HAMPEL_C = 2.0, 4.0   # Hampel's b and c as multiples of a: (a, b, c) = (2, 4, 8) for a = 2
LOG2PI = float(np.log(2.0 * np.pi))


def check(loss: str) -> str:
    if loss not in CODES:
        raise ValueError(f"loss: expected one of {sorted(CODES)}, got {loss!r}")
    return loss


def code(loss: str) -> int:
    return CODES[check(loss)]


def constant(loss: str, c: float | None = None) -> float:
    """The tuning constant: ``c`` when given, else the loss's default."""
    return float(DEFAULT_C[check(loss)] if c is None else c)


def weight(r: np.ndarray, loss: str, c: float | None = None) -> np.ndarray:
    """IRLS weight psi(r) / r of standardised residuals r."""
    r = np.asarray(r, float)
    c = constant(loss, c)
    a = np.abs(r)
    if loss == "huber":
        return np.where(a <= c, 1.0, c / np.maximum(a, 1e-300))
    if loss == "gm":
        return 1.0 / (1.0 + (r / c) ** 2) ** 2
    if loss == "hampel":
        b, cc = HAMPEL_B * c, HAMPEL_C * c
        am = np.maximum(a, 1e-300)
        return np.where(a <= c, 1.0, np.where(a <= b, c / am, np.where(a <= cc, c * (cc - a) / ((cc - b) * am), 0.0)))
    return np.ones_like(r)


def rho(r: np.ndarray, loss: str, c: float | None = None) -> np.ndarray:
    """The loss rho(r) (rho ~ r^2 / 2 near 0)."""
    r = np.asarray(r, float)
    c = constant(loss, c)
    a = np.abs(r)
    if loss == "huber":
        return np.where(a <= c, 0.5 * r * r, c * a - 0.5 * c * c)
    if loss == "gm":
        u = (r / c) ** 2
        return 0.5 * c * c * u / (1.0 + u)
    if loss == "hampel":
        b, cc = HAMPEL_B * c, HAMPEL_C * c
        r1 = 0.5 * r * r
        r2 = c * a - 0.5 * c * c
        rb = c * b - 0.5 * c * c
        r3 = rb + c * ((cc - b) / 2.0 - (cc - np.minimum(a, cc)) ** 2 / (2.0 * (cc - b)))
        return np.where(a <= c, r1, np.where(a <= b, r2, r3))
    return 0.5 * r * r


def rho_w(r: np.ndarray, loss: str, c: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(rho(r), w(r)) in one call."""
    return rho(r, loss, c), weight(r, loss, c)
