"""Noise identification: each anchor's range sigma and the process noise, from the ranges
alone (no ground truth), so that the filters' R and Q come from the recording itself.

Model. Range i to anchor j has standard deviation ``sigma_i = s_j * sigma0_i``, with
``sigma0_i`` what the apply stage gave (a calibration's sigma model, or the constant
fallback ``[apply] sigma_m``) and ``s_j`` a per-anchor scale to identify; the motion is the
filters' white-noise acceleration with std ``accel_sigma`` (in the filters' own motion
model, ``piecewise`` by default). A calibration therefore keeps its *shape* (e.g. a sigma
growing with distance) while the run fixes its *level*: a static calibration measures the
noise at rest, and a moving tag sees several times that (multipath changes with the pose).

Method: maximum likelihood, by alternating two exact conditional steps until both change by
less than ``tol`` (relative) or ``max_iters`` (100; simulations converge in 3-10
iterations; where the anchors' scales trade off along a ridge, as with Hanyang's four
anchors in a 2 m cluster, the alternation creeps: 45 iterations there, and 30, the
earlier cap, stopped it 3 % short):

1. **Q given R** -- the innovation log-likelihood of the separated-form EKF (every range at
   its own time),

       l(accel) = sum_i log[ N(y_i; 0, s_i) + N(3 sqrt(R_i); 0, R_i) ],   s_i = H_i P_i^- H_i^T + R_i

   maximised over log(accel_sigma) with Brent's bounded method (``scipy.optimize``), then
   safeguarded Newton steps. The likelihood is a contaminated Gaussian: each innovation is
   Gaussian or an outlier whose density (that of the range noise alone at 3 sigma, the same
   3 as the EM's trimming) does not depend on Q, so an NLOS excess adds a constant and
   cannot drag the process noise up. (A Huber-robust likelihood, used before, still grows
   with |y|: with 10 % NLOS it identified 0.27-0.36 m/s^2 for a true 0.07; this gives
   0.058-0.061, and on clean data 0.067-0.069 where Huber gave 0.070-0.073.)
2. **R given Q** -- one EM step (Shumway and Stoffer 1982) on the RTS-smoothed states: with
   the smoothed residual ``e_i = d_i - h_i(x_i^s)`` and its smoothed variance
   ``c_i = H_i P_i^s H_i^T``, ``E[v_i^2 | all ranges] = e_i^2 + c_i`` and

       s_j^2 = mean_i (e_i^2 + c_i) / sigma0_i^2          over anchor j's ranges.

   Robust form: residuals beyond 3 standard deviations (``|e_i| > 3 sqrt(sigma_i^2 - c_i)``
   at the current sigma) are left out and the mean of the others is divided by the
   truncated-Gaussian factor ``E[Z^2 | |Z| < 3] = 0.9733``, so that the estimate is
   consistent for Gaussian noise and an NLOS excess does not inflate sigma. The fraction
   left out, minus the Gaussian 0.27 %, is reported as the anchor's outlier fraction.

Colored errors: where an anchor's innovations are not white (lag-one autocorrelation above
3.09 / sqrt(n)), its variance is inflated by the AR(1) factor (1 + rho) / (1 - rho), the excess
pooled over the anchors that show it (:func:`_colored`), and the process noise identified
again; on white data nothing changes.

The forward filter is the robust separated-form EKF (Hampel loss, as ``ekf-separated-robust``)
and it is started once (the filters' initialisation, retried without the residual test
when the input sigma is far too small for the test to pass). The identified ``accel_sigma``
is also identified for the ``continuous`` model (a third 1-D search), which the batch
smoothers' Gaussian-process prior uses.

Uncertainty: ``sigma_se_j = s_j sigma_j / sqrt(2 n_j)`` (the Gaussian standard error of a
standard deviation from n_j residuals) and, for accel_sigma, the curvature of the
log-likelihood in log(accel): ``se = accel / sqrt(-d2 l / d(log accel)^2)``.

Cost: one filter pass per likelihood evaluation (~1 us per range, numba) plus one RTS pass
per EM step; ``max_ranges`` (default 20 000) bounds the identification to the first that
many valid ranges of a long recording (the noise of a stationary setup does not need more:
the standard error of a sigma from 2 500 ranges an anchor is 1.4 %).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from uwbloc.core.estimators import losses
from uwbloc.core.estimators.api import EstimatorInput
from uwbloc.core.estimators.filtering import Init, build_epochs, filter_pass, initial_state
from uwbloc.core.estimators.params import FilterParams, variant
from uwbloc.core.estimators.ranging import vertical_offsets

TRIM_K = 3.0
METHOD = ("ML: Brent/Newton on the contaminated-Gaussian innovation log-likelihood (Q), robust EM on the RTS "
          "residuals (R), alternated; R inflated by (1 + rho) / (1 - rho) where the innovations are not white")
OUTLIER_K = 3.0   # the outlier density of the Q likelihood: the range noise's at this many sigma
# An anchor's identified range sigma at most this many times the least noisy anchor's. The
# anchors of one system share their radios, so their Gaussian range noise differs by far less
# (Table 5.4: 24-30 mm; NLOS is the outlier part, not this sigma). Without the bound the EM has a
# runaway the data cannot stop: an anchor whose ranges disagree with the others (an
# uncalibrated bias) gets a larger sigma, the filter follows it less, its residuals grow, and its
# sigma grows again, to metres, until the filter rests on one or two anchors (two on a line:
# the mirror solution, hundreds of metres off; seen on `uwbloc simulate` runs without their
# calibration). It only acts there: on recordings whose noise the model describes the ratio
# stays near 1 (1.1-1.3 on the simulations).
SIGMA_RATIO_MAX = 10.0


def _truncated_factor(k: float) -> float:
    """E[Z^2 | |Z| < k] for Z ~ N(0, 1)."""
    p_in = math.erf(k / math.sqrt(2.0))
    phi = math.exp(-0.5 * k * k) / math.sqrt(2.0 * math.pi)
    return 1.0 - 2.0 * k * phi / p_in


@dataclass
class NoiseEstimate:
    """The identified noise of one tag's input (see the module docstring)."""

    anchor_ids: list[str]
    scale: np.ndarray          # (N,) s_j (NaN for an anchor without ranges: left at 1 by apply())
    sigma_m: np.ndarray        # (N,) median identified sigma of anchor j's ranges (m)
    sigma_se_m: np.ndarray     # (N,) its standard error
    n_ranges: np.ndarray       # (N,) ranges of anchor j the EM step used
    outlier_fraction: np.ndarray  # (N,) beyond 3 sigma, minus the Gaussian 0.27 %
    accel_sigma: float         # in the filters' motion model
    accel_se: float
    accel_sigma_continuous: float  # the same for the continuous WNA (batch smoothers)
    motion_model: str
    iterations: int
    converged: bool
    loglik: float
    identified: tuple[str, ...]   # which of "sigma", "accel" were identified
    method: str = ""
    history: list[dict[str, Any]] = field(default_factory=list)
    rho: np.ndarray | None = None        # (N,) lag-one autocorrelation of the innovations at the white fit
    inflation: np.ndarray | None = None  # (N,) the variance inflation applied for colored errors (1 = none)
    capped: np.ndarray | None = None     # (N,) the EM's sigma was held at SIGMA_RATIO_MAX x the least noisy's
    set_time_r_factor: float | None = None  # the normal form's own R level (with_set_time_r_factor), if asked

    def apply(self, inp: EstimatorInput) -> EstimatorInput:
        """A copy of ``inp`` with each anchor's sigma scaled by its identified ``s_j``."""
        if "sigma" not in self.identified:
            return inp
        s = np.where(np.isfinite(self.scale), self.scale, 1.0)
        return replace(inp, sigma=inp.sigma * s[None, :])

    def summary(self) -> dict[str, Any]:
        """JSON-able figures for localize/summary.json."""
        def f(v):
            return None if not np.isfinite(v) else round(float(v), 6)

        return {"method": self.method, "identified": list(self.identified), "iterations": self.iterations,
                "converged": self.converged, "motion_model": self.motion_model,
                "accel_sigma": f(self.accel_sigma), "accel_sigma_se": f(self.accel_se),
                "accel_sigma_continuous": f(self.accel_sigma_continuous), "log_likelihood": f(self.loglik),
                "set_time_r_factor": None if self.set_time_r_factor is None else f(self.set_time_r_factor),
                "anchors": {a: {"sigma_m": f(self.sigma_m[j]), "sigma_se_m": f(self.sigma_se_m[j]),
                                "scale": f(self.scale[j]), "n_ranges": int(self.n_ranges[j]),
                                "outlier_fraction": f(self.outlier_fraction[j]),
                                "innovation_autocorrelation": None if self.rho is None else f(self.rho[j]),
                                "colored_inflation": None if self.inflation is None else f(self.inflation[j]),
                                "sigma_capped": None if self.capped is None else bool(self.capped[j])}
                            for j, a in enumerate(self.anchor_ids) if self.n_ranges[j] > 0}}


def first_ranges(inp: EstimatorInput, max_ranges: int) -> EstimatorInput:
    """The input cut to the sets holding its first ``max_ranges`` valid ranges."""
    valid = inp.valid()
    cum = np.cumsum(valid.sum(axis=1))
    if not len(cum) or cum[-1] <= max_ranges:
        return inp
    n = int(np.searchsorted(cum, max_ranges, side="left")) + 1
    return replace(inp, t_set=inp.t_set[:n], t_node=inp.t_node[:n], d=inp.d[:n], sigma=inp.sigma[:n],
                   set_index=None if inp.set_index is None else inp.set_index[:n], truth_t=None, truth_pos=None)


class _Problem:
    def __init__(self, inp: EstimatorInput, p: FilterParams):
        self.inp = inp
        self.p = p
        self.D = inp.dimension
        self.dz = vertical_offsets(inp.anchors, self.D, inp.tag_height)
        self.A = np.nan_to_num(inp.anchors)
        self.init: Init | None = None
        self.epochs = build_epochs(inp, "separated")   # built once: only the sigmas change

    def _epochs(self, s: np.ndarray) -> tuple:
        e = self.epochs
        return (*e[:6], e[6] * s[e[4]])

    def scaled(self, s: np.ndarray) -> EstimatorInput:
        return replace(self.inp, sigma=self.inp.sigma * s[None, :])

    def start(self, s: np.ndarray, accel: float) -> bool:
        inp = self.scaled(s)
        p = self.p.replace(accel_sigma=accel)
        self.init = initial_state(inp, p, self.dz)
        if self.init is None:  # sigma far too small for the residual test: start anyway
            self.init = initial_state(inp, p.replace(init_gate_prob=0.0), self.dz)
        return self.init is not None

    def loglik(self, s: np.ndarray, accel: float, model: str | None = None) -> float:
        p = self.p.replace(accel_sigma=float(accel), **({"motion_model": model} if model else {}))
        fp = filter_pass(self.inp, p, "separated", smooth=False, init=self.init, epochs=self._epochs(s),
                         store_filt=False)   # the ranges' innovations only
        ll, n = _contaminated(fp)   # the outlier density does not depend on Q
        return ll - 0.5 * n * losses.LOG2PI

    def _scales(self, s, j, z, inlier):
        N = self.inp.n_anchors
        s_new = s.copy()
        n = np.zeros(N, np.int64)
        out_frac = np.full(N, np.nan)
        p_out = 1.0 - math.erf(TRIM_K / math.sqrt(2.0))
        for a in range(N):
            m = j == a
            n[a] = int(m.sum())
            mi = m & inlier
            if n[a] < 10 or mi.sum() < 5:
                continue
            s_new[a] = math.sqrt(max(float(np.mean(z[mi])), 1e-12 * s[a] ** 2))
            out_frac[a] = max(0.0, 1.0 - mi.sum() / n[a] - p_out)
        return s_new, n, out_frac

    def whiteness(self, s: np.ndarray, accel: float) -> tuple[np.ndarray, np.ndarray]:
        """Lag-one autocorrelation of each anchor's normalised innovations (consecutive ranges
        of the same anchor, clipped at 3) and their count: ~N(0, 1/n) when the model holds."""
        fp = filter_pass(self.inp, self.p.replace(accel_sigma=float(accel)), "separated", smooth=False,
                         init=self.init, epochs=self._epochs(s), store_filt=False)
        o = fp.out
        ok = np.isfinite(o.s) & (o.s > 0) & np.isfinite(o.innovation)
        if fp.in_init is not None:
            ok &= ~fp.in_init
        N = self.inp.n_anchors
        rho = np.full(N, np.nan)
        cnt = np.zeros(N, np.int64)
        for a in range(N):
            idx = np.nonzero(ok & (fp.r_anchor == a))[0]
            if len(idx) < 20:
                continue
            u = np.clip(o.innovation[idx] / np.sqrt(o.s[idx]), -TRIM_K, TRIM_K)
            u = u - u.mean()
            rho[a] = float(np.sum(u[:-1] * u[1:]) / np.sum(u * u))
            cnt[a] = len(idx)
        return rho, cnt

    def em_sigma(self, s: np.ndarray, accel: float):
        """One robust EM step for the per-anchor scales: -> (s_new, n, outlier fraction)."""
        fp = filter_pass(self.inp, self.p.replace(accel_sigma=float(accel)), "separated", smooth=True, init=self.init,
                         epochs=self._epochs(s))
        D = self.D
        E = len(fp.t_ep)
        ep = np.arange(E)
        use = ep >= fp.e_first
        if fp.in_init is not None:
            use &= ~fp.in_init
        use &= np.all(np.isfinite(fp.xs), axis=1)
        idx = np.nonzero(use)[0]      # separated form: epoch e = range e
        j = fp.r_anchor[idx]
        x = fp.xs[idx, :D]
        diff = x - self.A[j, :D]
        h = np.sqrt(np.sum(diff ** 2, axis=1) + (self.dz[j] ** 2 if D == 2 else 0.0))
        u = diff / np.maximum(h, 1e-9)[:, None]
        c = np.einsum("ni,nij,nj->n", u, fp.Ps[idx, :D, :D], u)
        e = fp.r_d[idx] - h
        sig0 = self.inp.sigma[fp.r_set[idx], j]
        var_now = (sig0 * s[j]) ** 2
        resid_var = np.maximum(var_now - c, 0.05 * var_now)
        inlier = e ** 2 <= TRIM_K ** 2 * resid_var
        # E[e^2 | inlier] = beta (sigma^2 - c): undo the truncation, add the smoothed variance back
        return self._scales(s, j, (e ** 2 / _truncated_factor(TRIM_K) + c) / sig0 ** 2, inlier)


def _bounded(s: np.ndarray, n: np.ndarray, base_sig: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The scales ``s`` with each anchor's sigma (``base_sig * s``) at most SIGMA_RATIO_MAX times
    the least noisy anchor's (anchors with ranges, ``n > 0``); -> (scales, which were held)."""
    ok = (n > 0) & np.isfinite(base_sig) & (base_sig > 0) & np.isfinite(s)
    if ok.sum() < 2:
        return s, np.zeros(len(s), bool)
    top = SIGMA_RATIO_MAX * float(np.min(base_sig[ok] * s[ok]))
    held = ok & (base_sig * s > top)
    return np.where(held, top / np.where(ok, base_sig, 1.0), s), held


def _colored(inp: EstimatorInput, s: np.ndarray, rho: np.ndarray, cnt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The scales for colored range errors: -> (new scales, variance inflation per anchor).

    Where an anchor's innovations are not white (lag-one autocorrelation above its one-sided
    0.1 % threshold 3.09 / sqrt(n)), a filter that models its errors as white needs the
    variance an AR(1) error of that correlation has for an average: (1 + rho) / (1 - rho)
    times the white variance. The excess, sigma_j^2 ((1 + rho_j) / (1 - rho_j) - 1), is a
    property of the environment and the motion (multipath), which the anchors share, and one
    lag-one correlation estimates it poorly per anchor: it is pooled (averaged) over the
    anchors that show it and added to each of their white variances. White data (every
    rho within its threshold) are left as they are."""
    N = len(s)
    hit = np.isfinite(rho) & (cnt > 0) & (rho > 3.09 / np.sqrt(np.maximum(cnt, 1)))
    if not hit.any():
        return s, np.ones(N)
    m = np.array([np.nanmedian(inp.sigma[:, j][np.isfinite(inp.d[:, j])]) if np.isfinite(inp.d[:, j]).any()
                  else np.nan for j in range(N)])
    white = (s * m) ** 2
    r = np.clip(np.nan_to_num(rho), 0.0, 0.95)
    excess = float(np.mean((white * ((1.0 + r) / (1.0 - r) - 1.0))[hit]))
    new = s.copy()
    new[hit] = np.sqrt(white[hit] + excess) / m[hit]
    return new, np.where(hit, (new / s) ** 2, 1.0)


def _brent(f, x0: float, span: float, xatol: float) -> tuple[float, float]:
    """Maximise f(log x) over [log x0 - span, log x0 + span]: -> (x, f)."""
    from scipy.optimize import minimize_scalar  # lazy: scipy.optimize (~0.2-0.4 s), only for the accel search

    lo, hi = math.log(x0) - span, math.log(x0) + span
    r = minimize_scalar(lambda v: -f(math.exp(v)), bounds=(lo, hi), method="bounded", options={"xatol": xatol})
    return math.exp(float(r.x)), -float(r.fun)


def _parabola(f, x: float, h: float = 0.1, step: bool = True) -> tuple[float, float, float]:
    """f at log x - h, log x, log x + h: -> (the parabola's maximiser (clamped to +-0.5 in
    log; x itself with ``step=False``), f there (the middle value when not stepped), the
    curvature d2f / d(log x)^2)."""
    lm, l0, lp = f(x * math.exp(-h)), f(x), f(x * math.exp(h))
    curv = (lp - 2.0 * l0 + lm) / h ** 2
    if not step:
        return x, l0, curv
    tried = [(l0, x), (lm, x * math.exp(-h)), (lp, x * math.exp(h))]
    if curv < 0:
        x_new = x * math.exp(float(np.clip(-(lp - lm) / (2.0 * h) / curv, -0.5, 0.5)))
        tried.append((f(x_new), x_new))
    else:  # not concave here: a bounded search one unit of log either side
        x_new, f_new = _brent(f, x, 1.0, 0.02)
        tried.append((f_new, x_new))
    # safeguarded: never a point worse than one already evaluated (an unguarded Newton step
    # on a likelihood that is not parabolic can jump back and forth between two values forever)
    f_best, x_best = max(tried, key=lambda c: c[0] if math.isfinite(c[0]) else -math.inf)
    return x_best, f_best, curv


def _contaminated(fp, r_scale: float = 1.0) -> tuple[float, int]:
    """The contaminated-Gaussian log-likelihood of a filter pass's range innovations (after its
    initialisation): sum log[N(y; 0, s) + N(OUTLIER_K sqrt(R0); 0, R0)] without the 2 pi terms,
    R0 = the pass's R / ``r_scale``; -> (it, the number of ranges)."""
    o = fp.out
    ok = np.isfinite(o.s) & (o.s > 0) & np.isfinite(o.innovation)
    if fp.in_init is not None:
        ok &= ~fp.in_init
    u = o.innovation[ok] / np.sqrt(o.s[ok])
    inlier = -0.5 * u * u - 0.5 * np.log(o.s[ok])
    outlier = -0.5 * OUTLIER_K ** 2 - 0.5 * np.log(fp.r_var[ok] / r_scale)
    return float(np.sum(np.logaddexp(inlier, outlier))), int(len(u))


# the set-time R factor is searched over [1, SET_TIME_R_MAX] (in log): the normal form only adds a misfit
# to the range noise the separated form identified, so its factor is at least 1
SET_TIME_R_MAX = 1e4


def set_time_r_factor(inp: EstimatorInput, p: FilterParams) -> float | None:
    """The normal form's own measurement-noise level: the factor on R that maximises the
    contaminated-Gaussian likelihood of the normal-form robust EKF's innovations (the model of
    ``ekf-normal`` and ``ekf-robust``), R and Q otherwise as identified; None when that filter
    cannot be started.

    Why: the normal form takes every range of a set at the set's time, while the ranges of a
    set are measured one slot apart (thesis 6.2). For a moving tag each range then misses by
    about its anchor's direction times the velocity times its age, a misfit that the
    separated form (which identified R) does not have: 1.5 m/s and 8 anchors 30 ms apart give
    up to 36 cm against a 2.5 cm range noise. With the separated form's R the plain normal
    form is overconfident (NIS several times its dof), and the robust one down-weights every
    range of a fast set as an outlier and loses the track (on a 40 m room at 3.5 m/s, 84.8 m
    RMSE against 0.66 m for the plain one). This factor is the R that the normal form's own
    innovations support, as the identification does for the separated form; a static tag or
    a set of simultaneous ranges gives about 1.

    Likelihood: per range, ``log[N(y; 0, s) + N(3 sqrt(R0); 0, R0)]`` with ``s`` the prior
    innovation variance under the scaled R and ``R0`` the identified (unscaled) one, so an
    outlier's density does not move with the factor (a composite likelihood: the ranges of
    a set share the prior, whose correlation is neglected); Brent's bounded search over
    log factor in [0, log SET_TIME_R_MAX]."""
    D = inp.dimension
    dz = vertical_offsets(inp.anchors, D, inp.tag_height)
    epochs = build_epochs(inp, "normal")
    init = initial_state(inp, p, dz)
    if init is None:
        init = initial_state(inp, p.replace(init_gate_prob=0.0), dz)
    if init is None:
        return None

    def loglik(rf: float) -> float:
        fp = filter_pass(inp, p.replace(r_factor=p.r_factor * rf), "normal", init=init, epochs=epochs,
                         store_filt=False)
        return _contaminated(fp, rf)[0]   # the outlier density at the identified R

    half = 0.5 * math.log(SET_TIME_R_MAX)
    return _brent(loglik, math.exp(half), half, 0.02)[0]


def _base(params: dict[str, Any] | FilterParams | None) -> FilterParams:
    return params if isinstance(params, FilterParams) else FilterParams.from_dict(
        dict(params or {}), ignore=("smooth", "base"))


def with_set_time_r_factor(noise: NoiseEstimate, inp: EstimatorInput,
                           params: dict[str, Any] | FilterParams | None = None,
                           max_ranges: int = 20_000) -> NoiseEstimate:
    """``noise`` with the normal form's R factor (:func:`set_time_r_factor`) under it: ``inp``
    the input with the identified sigma (``noise.apply``), ``params`` and ``max_ranges`` what
    :func:`identify_noise` was given. Separate from the identification because the localize
    stage identifies a tag's noise twice when it self-calibrates, and only the last one is used."""
    base = _base(params)
    rf = set_time_r_factor(first_ranges(inp, int(max_ranges)), variant("ekf-robust", {
        "accel_sigma": noise.accel_sigma, "motion_model": base.motion_model, "q_factor": base.q_factor,
        "init_vel_sigma": base.init_vel_sigma, "init_window_s": base.init_window_s,
        "init_lookahead_s": base.init_lookahead_s}))
    return replace(noise, set_time_r_factor=rf)


def identify_noise(inp: EstimatorInput, params: dict[str, Any] | FilterParams | None = None, *,
                   sigma: bool = True, accel: bool = True, max_iters: int = 100, tol: float = 0.003,
                   max_ranges: int = 20_000, colored: bool = True) -> NoiseEstimate | None:
    """Identify the per-anchor range sigma (``sigma``) and/or the acceleration std
    (``accel``) of one tag's input; None when the filter cannot be started. ``params``: the
    filter parameters (their ``accel_sigma`` is the start, or the fixed value with
    ``accel=False``; ``motion_model`` the model it is identified in)."""
    base = _base(params)
    p = variant("ekf-separated-robust", {"robust_set": False,   # per-range weights, as measured
                                         "accel_sigma": base.accel_sigma, "motion_model": base.motion_model,
                                         "q_factor": base.q_factor, "init_vel_sigma": base.init_vel_sigma,
                                         "init_window_s": base.init_window_s,
                                         "init_lookahead_s": base.init_lookahead_s})
    work = first_ranges(inp, int(max_ranges))
    prob = _Problem(work, p)
    N = work.n_anchors
    base_sig = work.median_sigma()
    capped = np.zeros(N, bool)

    def step(s, a):   # the EM step, its sigmas held within SIGMA_RATIO_MAX of the least noisy anchor's
        s_new, n_, frac = prob.em_sigma(s, a)
        s_new, capped[:] = _bounded(s_new, n_, base_sig)
        return s_new, n_, frac

    s = np.ones(N)
    a = float(base.accel_sigma)
    if not prob.start(s, a):
        return None
    hist: list[dict[str, Any]] = []
    n = np.zeros(N, np.int64)
    out_frac = np.full(N, np.nan)
    converged = False
    it = 0
    ll = float("nan")
    curv = float("nan")
    for it in range(1, int(max_iters) + 1):
        a_old, s_old = a, s.copy()
        if accel:
            if it == 1:  # far from the optimum: Brent over four decades
                a, ll = _brent(lambda v: prob.loglik(s, v), a, math.log(100.0), 0.05)
            else:        # near it: one parabolic (Newton) step in log(accel) from three evaluations
                a, ll, curv = _parabola(lambda v: prob.loglik(s, v), a)
        if sigma:
            s, n, out_frac = step(s, a)
        hist.append({"iteration": it, "accel_sigma": a, "scale": [float(v) for v in s]})
        ds = float(np.max(np.abs(np.log(s / s_old)))) if sigma else 0.0
        da = abs(math.log(a / a_old)) if accel else 0.0
        if it > 1 and ds < tol and da < 3 * tol:
            converged = True
            break
        if not sigma and it > 1:
            converged = da < 3 * tol
            if converged:
                break
        if it == 1 and sigma:  # the first sigma step changes the scale a lot: restart from it
            prob.start(s, a)
    if not sigma:
        _, n, out_frac = step(s, a)
    # colored range errors (multipath changes slowly with the pose): see _colored()
    rho, cnt = prob.whiteness(s, a)
    vif = np.ones(N)
    if sigma and colored:
        s, vif = _colored(work, s, rho, cnt)
        if np.any(vif > 1.0) and accel:   # the process noise again, under the inflated R
            a, _ = _brent(lambda v: prob.loglik(s, v), a, math.log(30.0), 0.02)
    # the accel's standard error from the curvature of l in log(accel)
    if accel:
        a, ll, curv = _parabola(lambda v: prob.loglik(s, v), a, step=False)
        a_se = a / math.sqrt(-curv) if curv < 0 else float("nan")
        a_cont = a if base.motion_model == "continuous" else _brent(
            lambda v: prob.loglik(s, v, "continuous"), a, math.log(100.0), 0.02)[0]
    else:
        ll = prob.loglik(s, a)
        a_se, a_cont = float("nan"), a
    sig_med = base_sig * s
    scale = np.where(n > 0, s, np.nan)
    se = sig_med / np.sqrt(2.0 * np.maximum(n, 1))
    return NoiseEstimate(anchor_ids=list(work.anchor_ids), scale=scale, sigma_m=np.where(n > 0, sig_med, np.nan),
                         sigma_se_m=np.where(n > 0, se, np.nan), n_ranges=n, outlier_fraction=out_frac,
                         accel_sigma=a, accel_se=a_se, accel_sigma_continuous=a_cont, motion_model=base.motion_model,
                         iterations=it, converged=converged, loglik=ll,
                         identified=tuple(k for k, on in (("sigma", sigma), ("accel", accel)) if on), history=hist,
                         method=METHOD, rho=rho, inflation=vif, capped=capped.copy() if sigma else None)
