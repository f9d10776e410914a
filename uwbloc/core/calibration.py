"""Range calibration (thesis chapter 5): per-point statistics, the linear range model and
the per-node noise model. Pure numpy in, numpy/dataclasses out; no file I/O.

Model direction. The thesis prints Eq. 5.1 as ``d_meas = a1 * d_true + a2``, but Table
5.3 is reproduced from Table 5.1 only by the opposite regression, ``d_true = a1 * d_meas
+ a2`` (see tests/test_calibration_thesis.py). uwbloc fits and stores that direction
(``DIRECTION``): it is the one applying needs (corrected = a1 * measured + a2) and the
least-squares errors sit where the noise is (the trimmed means), not in the surveyed
distances... up to the small error-in-variables effect, which is negligible here
(trimmed means of hundreds of samples).

Per point (one link at one true distance):
- trimmed sample: sort, drop ``int(trim_fraction * n)`` values on each side (the thesis'
  "highest and lowest 5 %"; same cut as ``scipy.stats.trim_mean``);
- trimmed mean, mean absolute deviation about it, std (ddof=1), median, count;
- normality: D'Agostino-Pearson K^2 (``scipy.stats.normaltest``) on the *untrimmed*
  valid sample. The question the thesis asks of Fig. 5.2 is "normal, or heavy-tailed
  from multipath?"; K^2 combines skewness and kurtosis, i.e. exactly asymmetric and heavy
  tails. Trimming first would remove the tails under test (and a trimmed normal sample
  is not normal, so any test rejects it at large n). MATLAB's ``ztest`` used in the
  thesis tests a mean with a known sigma, not normality. K^2 needs n >= 20 here.

Per node: least squares on the (trimmed mean, true distance) pairs, with standard errors
(needs >= 3 points), residuals, R^2. Noise: ``sigma_m`` = mean of the node's MADs over
the distances (thesis 5.2, Table 5.4); a linear ``sigma(d) = b0 + b1 d`` replaces the
constant when its AICc is lower by more than 2 (needs >= 4 points; both models fitted by least
squares to the per-point MADs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

# scipy.stats costs ~1 s to import (more under load) and every CLI command imported this
# module at start-up: it is imported where it is used, in the two functions below.

DIRECTION = "true_from_meas"
NORMALITY_TEST = "dagostino_pearson_k2"
MIN_NORMALITY_N = 20
AIC_MARGIN = 2.0  # the linear sigma model must beat the constant by this much AICc


class CalibrationInputError(ValueError):
    """Input that cannot be calibrated at all (empty, mismatched arrays)."""


@dataclass
class PointStats:
    n: int
    n_used: int
    trimmed_mean: float
    mean: float
    median: float
    std: float
    mad: float
    sigma_normal: float      # std / c(trim): consistent estimate of a normal sample's sigma
    normality_stat: float
    normality_p: float
    valid: bool
    reason: str | None


def trimmed(x: np.ndarray, trim_fraction: float) -> np.ndarray:
    """Sorted sample without ``int(trim_fraction * n)`` values on each side."""
    x = np.sort(np.asarray(x, dtype=float))
    k = int(trim_fraction * x.size)
    return x[k:x.size - k] if k else x


def point_stats(x: np.ndarray, trim_fraction: float = 0.05, min_samples: int = 10) -> PointStats:
    """Statistics of one calibration point's valid samples (finite values only)."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    n = int(x.size)
    nan = math.nan
    if n == 0:
        return PointStats(0, 0, nan, nan, nan, nan, nan, nan, nan, nan, False, "no_samples")
    t = trimmed(x, trim_fraction)
    tm = float(t.mean())
    mad = float(np.abs(t - tm).mean())
    std = float(t.std(ddof=1)) if t.size > 1 else nan
    reason = None
    valid = True
    if n < min_samples:
        valid, reason = False, f"too_few_samples (n={n} < {min_samples})"
    stat = p = nan
    if x.max() == x.min():
        tm, mad, std = float(x[0]), 0.0, (0.0 if t.size > 1 else nan)
    if x.max() == x.min() and valid:
        # a constant sample: its mean is usable, its spread says nothing about the noise
        reason = "identical_samples (no spread: normality cannot be tested)"
    elif n >= MIN_NORMALITY_N:
        from scipy import stats as _st  # lazy: scipy.stats (~1.4 s), only for this test

        r = _st.normaltest(x)
        stat, p = float(r.statistic), float(r.pvalue)
    k = (n - t.size) // 2
    sn = std / trimmed_std_factor(k / n) if n and math.isfinite(std) else nan
    return PointStats(n, int(t.size), tm, float(x.mean()), float(np.median(x)), std, mad, sn, stat, p, valid, reason)


def trimmed_std_factor(f: float) -> float:
    """Std of a standard normal with a fraction ``f`` cut from each tail (1 for f = 0).

    Dividing a trimmed sample's std by it estimates the untrimmed sigma (0.789 for 5 %)."""
    if f <= 0:
        return 1.0
    from scipy import stats as _st  # lazy: scipy.stats (~1.4 s), only for trimmed samples

    z = float(_st.norm.ppf(1.0 - f))
    return math.sqrt(1.0 - 2.0 * z * float(_st.norm.pdf(z)) / (1.0 - 2.0 * f))


@dataclass
class LinearFit:
    """``y = a1 * x + a2`` by least squares (x: measured, y: true for DIRECTION)."""

    a1: float
    a2: float
    a1_se: float
    a2_se: float
    r2: float
    rmse: float
    residuals: np.ndarray
    n: int
    valid: bool
    reason: str | None

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.a1 * np.asarray(x, dtype=float) + self.a2


def fit_linear(x: np.ndarray, y: np.ndarray, x_se: np.ndarray | None = None) -> LinearFit:
    """Ordinary least squares line with standard errors, residuals (y - fit), R^2.

    Fewer than 2 distinct x: invalid (a1, a2 NaN) with a reason. Exactly 2 points: a1, a2
    valid, standard errors NaN (no degrees of freedom), reason says so.

    ``x_se``: the standard error of each x (a calibration point's mean: its samples' sigma /
    sqrt(n)). The standard errors are then the larger of the residuals' (the scatter the fit
    shows, n - 2 degrees of freedom) and the one those errors imply (each propagated to y
    through the slope). With five points the residuals' estimate has three degrees of
    freedom, and a line that happens to pass close to the five means reports far less than
    the samples allow: `uwbloc simulate --calibration --seed 1500` gave 0x1 a1_se 6e-5 for an
    error of 7.7e-4 (2.6 of the samples' 2.9e-4).
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    xs = np.full(x.shape, np.nan) if x_se is None else np.asarray(x_se, dtype=float)
    ok = np.isfinite(x) & np.isfinite(y)
    x, y, xs = x[ok], y[ok], xs[ok]
    n = int(x.size)
    nan = math.nan
    if n == 0:
        return LinearFit(nan, nan, nan, nan, nan, nan, np.empty(0), 0, False, "no_points")
    if np.unique(x).size < 2 or np.unique(y).size < 2:
        return LinearFit(nan, nan, nan, nan, nan, nan, np.full(n, nan), n, False,
                         "single_distance (a1, a2 need >= 2 different distances)")
    xm, ym = x.mean(), y.mean()
    sxx = float(((x - xm) ** 2).sum())
    a1 = float(((x - xm) * (y - ym)).sum() / sxx)
    a2 = float(ym - a1 * xm)
    res = y - (a1 * x + a2)
    rss = float((res ** 2).sum())
    tss = float(((y - ym) ** 2).sum())
    r2 = 1.0 - rss / tss if tss > 0 else nan
    rmse = math.sqrt(rss / n)
    if n >= 3:
        s2 = rss / (n - 2)
        v1, v2 = s2 / sxx, s2 * (1.0 / n + xm ** 2 / sxx)
        if np.all(np.isfinite(xs)):   # the samples' own error, through the slope into y
            w = (x - xm) / sxx
            sd2 = (a1 * xs) ** 2
            v1 = max(v1, float(np.sum(w * w * sd2)))
            v2 = max(v2, float(np.sum((1.0 / n - xm * w) ** 2 * sd2)))
        a1_se, a2_se = math.sqrt(v1), math.sqrt(v2)
        reason = None
    else:
        a1_se = a2_se = nan
        reason = "two_points (standard errors need >= 3 distances)"
    return LinearFit(a1, a2, a1_se, a2_se, r2, rmse, res, n, True, reason)


@dataclass
class SigmaModel:
    sigma: float             # thesis constant: mean of the per-point spreads
    model: str               # "constant" | "linear"
    b0: float
    b1: float
    floor: float             # smallest per-point spread: the linear model never goes below it
    aic_constant: float
    aic_linear: float
    valid: bool
    reason: str | None

    def __call__(self, d: np.ndarray) -> np.ndarray:
        d = np.asarray(d, dtype=float)
        if self.model == "linear":
            return np.maximum(self.b0 + self.b1 * d, self.floor)
        return np.full(d.shape, self.sigma)


def _aicc(rss: float, n: int, k: int) -> float:
    if n - k - 1 <= 0:
        return math.nan
    rss = max(rss, 1e-300)
    return n * math.log(rss / n) + 2 * k + 2 * k * (k + 1) / (n - k - 1)


def fit_sigma(d_true: np.ndarray, spread: np.ndarray) -> SigmaModel:
    """Constant sigma = mean spread (thesis), or linear in d when its AICc is lower."""
    d = np.asarray(d_true, dtype=float)
    s = np.asarray(spread, dtype=float)
    ok = np.isfinite(d) & np.isfinite(s)
    d, s = d[ok], s[ok]
    n = int(s.size)
    nan = math.nan
    if n == 0:
        return SigmaModel(nan, "constant", nan, nan, nan, nan, nan, False, "no_points")
    sigma = float(s.mean())
    if sigma <= 1e-12:
        return SigmaModel(nan, "constant", nan, nan, nan, nan, nan, False,
                          "zero_spread (all samples identical: sigma cannot be determined)")
    aic_c = _aicc(float(((s - sigma) ** 2).sum()), n, 1)
    aic_l = nan
    model, b0, b1 = "constant", sigma, 0.0
    if n >= 4 and np.unique(d).size >= 3:
        lf = fit_linear(d, s)
        if lf.valid:
            aic_l = _aicc(float((lf.residuals ** 2).sum()), n, 2)
            if math.isfinite(aic_l) and (not math.isfinite(aic_c) or aic_l < aic_c - AIC_MARGIN) and lf.a1 > 0:
                model, b0, b1 = "linear", lf.a2, lf.a1
    floor = float(s[s > 0].min()) if np.any(s > 0) else sigma
    reason = None if n >= 2 else "one_point (sigma from a single distance)"
    return SigmaModel(sigma, model, b0, b1, floor, aic_c, aic_l, True, reason)


# --- the whole fit over long-format samples ---------------------------------------

@dataclass
class CalibrationResult:
    points: dict[str, np.ndarray]          # per (tag, node, point): CALIB_STATS columns
    models: dict[str, np.ndarray]          # per (tag, node) incl. tag "*": CALIBRATION columns
    warnings: list[str] = field(default_factory=list)


def _factorize(labels) -> tuple[np.ndarray, list[str]]:
    """Integer codes and the distinct labels (as str) of a label column.

    Accepts a pyarrow (chunked) dictionary array (what the ranges tables hold: no work),
    any pyarrow string array, or a numpy array (hash-encoded by Arrow).
    """
    import pyarrow as pa  # lazy: pyarrow, only for Arrow labels; core needs numpy only

    if isinstance(labels, pa.ChunkedArray):
        labels = labels.combine_chunks()
    if not isinstance(labels, pa.Array):
        labels = np.asarray(labels)
        labels = pa.array(labels if labels.dtype == object else labels.astype(str), type=pa.string())
    if not pa.types.is_dictionary(labels.type):
        labels = labels.cast(pa.string()).dictionary_encode()
    if labels.null_count:
        raise CalibrationInputError("tag, node and point labels must not be null")
    return (labels.indices.to_numpy(zero_copy_only=False).astype(np.int64),
            [str(x) for x in labels.dictionary.to_pylist()])


def _group_starts(keys: np.ndarray) -> np.ndarray:
    return np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])


def calibrate(tag: np.ndarray, node: np.ndarray, point: np.ndarray, d_true: np.ndarray,
              d_meas: np.ndarray, *, trim_fraction: float = 0.05, min_samples: int = 10,
              min_points: int = 2, pool_tags: bool = True) -> CalibrationResult:
    """Fit every link from long-format samples (one row per valid range).

    ``point`` labels the calibration point (e.g. the raw file): samples of one (tag, node,
    point) share one true distance. Label columns: numpy arrays or pyarrow (dictionary)
    arrays (the ranges tables' own columns: no re-encoding). Returns CALIB_STATS and CALIBRATION columns (metres).
    Tag ``"*"`` rows pool every tag's points per node (written when ``pool_tags``).
    """
    d_true = np.asarray(d_true, dtype=float)
    d_meas = np.asarray(d_meas, dtype=float)
    n = len(tag)
    if not (len(node) == len(point) == d_true.size == d_meas.size == n):
        raise CalibrationInputError("tag, node, point, d_true, d_meas must have the same length")
    if not 0.0 <= trim_fraction < 0.5:
        raise CalibrationInputError(f"trim_fraction must be in [0, 0.5), got {trim_fraction}")
    warnings: list[str] = []
    # integer group codes (hash factorisation in Arrow: fast on millions of labels)
    (tc, tn), (nc, nn), (pc, pn) = (_factorize(tag), _factorize(node), _factorize(point))
    gcode = (tc * len(nn) + nc) * len(pn) + pc
    order = np.argsort(gcode, kind="stable")
    g_s, meas_s, true_s = gcode[order], d_meas[order], d_true[order]
    starts = _group_starts(g_s) if n else np.empty(0, dtype=int)
    ends = np.r_[starts[1:], n] if n else starts
    P: dict[str, list] = {c: [] for c in ("tag", "node", "point", "d_true_m", "n", "n_used", "trimmed_mean_m",
                                          "mean_m", "median_m", "std_m", "mad_m", "sigma_normal_m", "bias_m", "normality_test",
                                          "normality_stat", "normality_p", "residual_m", "valid", "reason")}
    for s, e in zip(starts, ends):
        j = order[s]
        tg, nd, pt = tn[tc[j]], nn[nc[j]], pn[pc[j]]
        dt = true_s[s:e]
        if not np.all(dt == dt[0]):
            raise CalibrationInputError(f"{tg}:{nd} point {pt!r}: samples carry different true distances")
        ps = point_stats(meas_s[s:e], trim_fraction, min_samples)
        if ps.reason:
            warnings.append(f"{tg}:{nd} at {dt[0]:.3f} m ({pt}): {ps.reason}")
        for c, v in (("tag", tg), ("node", nd), ("point", pt), ("d_true_m", float(dt[0])), ("n", ps.n),
                     ("n_used", ps.n_used), ("trimmed_mean_m", ps.trimmed_mean), ("mean_m", ps.mean),
                     ("median_m", ps.median), ("std_m", ps.std), ("mad_m", ps.mad), ("sigma_normal_m", ps.sigma_normal),
                     ("bias_m", ps.trimmed_mean - float(dt[0])), ("normality_test", NORMALITY_TEST),
                     ("normality_stat", ps.normality_stat), ("normality_p", ps.normality_p),
                     ("residual_m", math.nan), ("valid", ps.valid), ("reason", ps.reason)):
            P[c].append(v)
    pts = {c: np.array(v, dtype=object if c in ("tag", "node", "point", "normality_test", "reason") else None)
           for c, v in P.items()}
    if pts["tag"].size == 0:
        pts = {c: np.array([], dtype=object) for c in P}
    else:  # present points by link, then true distance
        o = np.lexsort((pts["point"].astype(str), pts["d_true_m"].astype(float), pts["node"].astype(str),
                        pts["tag"].astype(str)))
        pts = {c: v[o] for c, v in pts.items()}

    M: dict[str, list] = {c: [] for c in ("tag", "node", "direction", "a1", "a2_m", "a1_se", "a2_se_m", "r2",
                                          "rmse_m", "n_points", "n_samples", "d_min_m", "d_max_m", "fit_valid",
                                          "fit_reason", "sigma_m", "sigma_normal_m", "sigma_model", "sigma_b0_m",
                                          "sigma_b1", "sigma_floor_m", "sigma_aic_constant", "sigma_aic_linear",
                                          "sigma_valid", "sigma_reason", "valid")}
    links = sorted({(t, nd) for t, nd in zip(pts["tag"], pts["node"])})
    for t in sorted({t for t, _ in links}):
        tag_points = set(pts["point"][pts["tag"] == t])
        for t2, nd in links:
            if t2 == t:
                lack = sorted(tag_points - set(pts["point"][(pts["tag"] == t) & (pts["node"] == nd)]))
                if lack:
                    warnings.append(f"{t}:{nd}: no ranges at {len(lack)} calibration point(s) where tag {t} has "
                                    f"others: {', '.join(lack[:5])}" + (" ..." if len(lack) > 5 else ""))
    groups: list[tuple[str, str, np.ndarray]] = []
    for t, nd in links:
        groups.append((t, nd, (pts["tag"] == t) & (pts["node"] == nd)))
    if pool_tags and links:
        for nd in sorted({nd for _, nd in links}):
            groups.append(("*", nd, pts["node"] == nd))
    for t, nd, sel in groups:
        ok = sel & pts["valid"].astype(bool) if sel.size else sel
        x = pts["trimmed_mean_m"][ok].astype(float) if ok.any() else np.empty(0)
        y = pts["d_true_m"][ok].astype(float) if ok.any() else np.empty(0)
        # each point's mean has the standard error of its samples: sigma / sqrt(samples used)
        x_se = (pts["sigma_normal_m"][ok].astype(float) / np.sqrt(np.maximum(pts["n_used"][ok].astype(float), 1.0))
                if ok.any() else np.empty(0))
        lf = fit_linear(x, y, x_se)
        reason = lf.reason
        if lf.valid and lf.n < min_points:
            lf = LinearFit(math.nan, math.nan, math.nan, math.nan, math.nan, math.nan, lf.residuals, lf.n, False,
                           f"too_few_points (n={lf.n} < min_points={min_points})")
            reason = lf.reason
        if not ok.any():
            reason = "no_valid_points (every calibration point of this link is invalid)"
        if lf.valid and t != "*":
            pts["residual_m"][np.flatnonzero(ok)] = lf.residuals
        sm = fit_sigma(y, pts["mad_m"][ok].astype(float) if ok.any() else np.empty(0))
        if not ok.any():
            sm.valid, sm.reason = False, reason
        if not lf.valid or reason or not sm.valid or sm.reason:
            parts = [r for r in (None if lf.valid and not reason else f"a1, a2: {reason}",
                                 None if sm.valid and not sm.reason else f"sigma: {sm.reason}") if r]
            if parts and t != "*":
                warnings.append(f"{t}:{nd}: " + "; ".join(parts))
        stds = pts["sigma_normal_m"][ok].astype(float) if ok.any() else np.empty(0)
        stds = stds[np.isfinite(stds)]
        vals = (t, nd, DIRECTION, lf.a1, lf.a2, lf.a1_se, lf.a2_se, lf.r2, lf.rmse, int(ok.sum()),
                int(pts["n"][ok].astype(int).sum()) if ok.any() else 0,
                float(y.min()) if y.size else math.nan, float(y.max()) if y.size else math.nan,
                bool(lf.valid), reason, sm.sigma, float(stds.mean()) if stds.size else math.nan, sm.model,
                sm.b0, sm.b1, sm.floor, sm.aic_constant, sm.aic_linear, bool(sm.valid), sm.reason,
                bool(lf.valid and sm.valid))
        for c, v in zip(M, vals):
            M[c].append(v)
    models = {c: np.array(v, dtype=object if c in ("tag", "node", "direction", "fit_reason", "sigma_model",
                                                   "sigma_reason") else None) for c, v in M.items()}
    if not groups:
        models = {c: np.array([], dtype=object) for c in M}
    return CalibrationResult(pts, models, warnings)


# --- applying -----------------------------------------------------------------------

def correct(d_meas: np.ndarray, a1: np.ndarray | float, a2: np.ndarray | float,
            direction: str = DIRECTION) -> np.ndarray:
    """Corrected (estimated true) distance from a measured one under a stored model."""
    d = np.asarray(d_meas, dtype=float)
    if direction == "true_from_meas":
        return a1 * d + a2
    if direction == "meas_from_true":
        return (d - a2) / a1
    raise ValueError(f"unknown model direction {direction!r}")


def sigma_at(d: np.ndarray, model: np.ndarray, sigma: np.ndarray, b0: np.ndarray, b1: np.ndarray,
             floor: np.ndarray) -> np.ndarray:
    """Per-range sigma from per-range model parameters (arrays aligned with ``d``)."""
    d = np.asarray(d, dtype=float)
    lin = np.asarray(model) == "linear"
    out = np.asarray(sigma, dtype=float).copy()
    if lin.any():
        out[lin] = np.maximum(np.asarray(b0, float)[lin] + np.asarray(b1, float)[lin] * d[lin],
                              np.asarray(floor, float)[lin])
    return out


def apply_models(tags, nodes, d: np.ndarray, models: dict[str, list] | None, fallback_sigma: float,
                 sigma_model: str = "calibrated", fallback_node: str | None = None, sigma_source: str = "thesis"):
    """Corrected distances, sigmas, and the nodes that had no valid model.

    ``models``: the columns of a calibration table (schema CALIBRATION, e.g.
    ``table.to_pydict()``); per range the (tag, node) row, else (``*``, node), else the same
    for ``fallback_node``. ``tags``, ``nodes``: label columns (numpy, or Arrow dictionary
    columns: then nothing is re-encoded). Work is per distinct (tag, node), then two gathers.
    """
    d = np.asarray(d, dtype=float)
    n = d.size
    sigma = np.full(n, fallback_sigma)
    out = d.astype(float).copy()
    missing: set[str] = set()
    if models is None or n == 0:
        return out, sigma, missing
    # distinct (tag, node) pairs -> model row; inv maps each range to its pair
    tc, tn = _factorize(tags)
    nc, nn = _factorize(nodes)
    pair_code = tc * len(nn) + nc
    present = np.flatnonzero(np.bincount(pair_code, minlength=len(tn) * len(nn)))
    remap = np.zeros(len(tn) * len(nn), dtype=np.int64)
    remap[present] = np.arange(present.size)
    inv = remap[pair_code]
    uniq = [(tn[u // len(nn)], nn[u % len(nn)]) for u in present]
    a1, a2, direction, s0, b0, b1, fl, model = _pair_models(models, uniq, fallback_sigma, sigma_model,
                                                            fallback_node, sigma_source, missing)
    # every model as d_true = A * d_meas + B (meas_from_true inverted); pass-through: A=1, B=0
    fwd = direction == "true_from_meas"
    ok = np.isfinite(a1)
    A = np.where(ok, np.where(fwd, a1, 1.0 / a1), 1.0)
    B = np.where(ok, np.where(fwd, a2, -a2 / a1), 0.0)
    out = A[inv] * d + B[inv]
    # the spreads were measured on d_meas; the corrected distance A * d_meas + B has |A| times them
    if (model == "linear").any():
        sigma = sigma_at(out, model[inv], s0[inv], b0[inv], b1[inv], fl[inv]) * np.abs(A)[inv]
    else:
        sigma = (s0 * np.abs(A))[inv]
    return out, sigma, missing


def _pair_models(c: dict[str, list], uniq: list[tuple[str, str]], fallback_sigma: float, sigma_model: str,
                 fallback_node: str | None, sigma_source: str, missing: set[str]):
    """Per distinct (tag, node): range model (a1, a2, direction) and sigma model (s0, b0, b1,
    floor, kind); nodes without a valid range model are added to ``missing``."""
    lut = {(t, nd): i for i, (t, nd, v) in enumerate(zip(c["tag"], c["node"], c["fit_valid"])) if v}
    slut = {(t, nd): i for i, (t, nd, v) in enumerate(zip(c["tag"], c["node"], c["sigma_valid"])) if v}
    k = len(uniq)
    a1 = np.full(k, np.nan); a2 = np.full(k, np.nan); direction = np.full(k, DIRECTION, dtype=object)
    s0 = np.full(k, fallback_sigma); b0 = np.zeros(k); b1 = np.zeros(k); fl = np.zeros(k)
    model = np.full(k, "constant", dtype=object)
    for j, (tg, nd) in enumerate(uniq):
        i = _lookup(lut, tg, nd, fallback_node)
        if i is None:
            missing.add(nd)
        else:
            a1[j], a2[j], direction[j] = c["a1"][i], c["a2_m"][i], c["direction"][i]
        i = _lookup(slut, tg, nd, fallback_node)
        if i is not None and c["sigma_m"][i] is not None:
            s0[j] = c["sigma_m"][i]
            scale = 1.0
            if sigma_source == "normal" and c["sigma_normal_m"][i] is not None:
                scale = c["sigma_normal_m"][i] / c["sigma_m"][i]
                s0[j] = c["sigma_normal_m"][i]
            if sigma_model == "calibrated" and c["sigma_model"][i] == "linear":
                model[j], b0[j], b1[j], fl[j] = ("linear", scale * c["sigma_b0_m"][i], scale * c["sigma_b1"][i],
                                                 scale * c["sigma_floor_m"][i])
    return a1, a2, direction, s0, b0, b1, fl, model


def _lookup(lut: dict, tag: str, node: str, fallback_node: str | None):
    for k in ((tag, node), ("*", node)) + (((tag, fallback_node), ("*", fallback_node)) if fallback_node else ()):
        if k in lut:
            return lut[k]
    return None

def pose_distance(pose, anchor_xyz, lever_arm) -> float:
    """True distance of a calibration point with a surveyed body pose ``[x, y, z, yaw_rad]``:
    |anchor - (p + Rz(yaw) lever_arm)| in 3D (``[[raw]] pose``, docs/calibration.md)."""
    x, y, z, yaw = pose
    lever = np.array(lever_arm)
    c, s = math.cos(yaw), math.sin(yaw)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    p = np.array([x, y, z]) + rz @ lever
    return float(np.linalg.norm(np.array(anchor_xyz) - p))
