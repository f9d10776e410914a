"""Error metrics of an estimated trajectory against associated ground truth (thesis 7.1.2).

Pure numpy/scipy. Position RMSE is Eq. 7.3, ``sqrt(sum ||p_hat_i - p_i||^2 / n)``, and
velocity RMSE Eq. 7.4 the same on velocities (the thesis prints the estimate twice in 7.4;
the intended difference is estimate minus truth). Min/max/median/p95 are of the absolute
error ``||p_hat_i - p_i||``. ``dims`` = 2 scores x, y only; 3 scores x, y, z.
The 95th percentile uses linear interpolation between order statistics (numpy default).
"""

from __future__ import annotations

import math

import numpy as np

METRIC_KEYS = ("rmse_m", "min_m", "max_m", "median_m", "p95_m", "vel_rmse_mps", "n")


def error_vectors(est: np.ndarray, ref: np.ndarray, dims: int) -> np.ndarray:
    """Per-epoch error vectors est - ref, (n,3); components beyond ``dims`` set to 0."""
    e = np.asarray(est, float)[:, :3] - np.asarray(ref, float)[:, :3]
    if dims == 2:
        e = e.copy()
        e[:, 2] = 0.0
    return e


def norms(e: np.ndarray) -> np.ndarray:
    return np.sqrt(np.sum(np.asarray(e, float) ** 2, axis=1))


def rmse(err_norm: np.ndarray) -> float:
    """Eq. 7.3 / 7.4 over finite entries; NaN when there are none."""
    x = np.asarray(err_norm, float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if len(x) else math.nan


def summarize(err_norm: np.ndarray, vel_err_norm: np.ndarray | None = None) -> dict[str, float | int]:
    """The contract's metrics: rmse_m, min_m, max_m, median_m, p95_m, vel_rmse_mps, n."""
    x = np.asarray(err_norm, float)
    x = x[np.isfinite(x)]
    n = int(len(x))
    if n == 0:
        out: dict[str, float | int] = {k: math.nan for k in METRIC_KEYS}
        out["n"] = 0
        return out
    v = math.nan if vel_err_norm is None else rmse(vel_err_norm)
    return {"rmse_m": rmse(x), "min_m": float(x.min()), "max_m": float(x.max()),
            "median_m": float(np.median(x)), "p95_m": float(np.percentile(x, 95)),
            "vel_rmse_mps": v, "n": n}


def normality(x: np.ndarray) -> dict[str, float | str]:
    """Normality check of signed errors (one axis): mean, std and a test p-value.

    Shapiro-Wilk for n <= 5000 (its validity range in scipy), D'Agostino-Pearson K^2
    above; the test name is returned with the p-value. NaN p-value when n < 8.
    """
    from scipy import stats  # lazy: scipy.stats (~1.4 s), only for this test

    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    n = len(x)
    res: dict[str, float | str] = {"n": n, "mean": float(np.mean(x)) if n else math.nan,
                                   "std": float(np.std(x, ddof=1)) if n > 1 else math.nan,
                                   "test": "", "p_value": math.nan}
    if n < 8 or np.ptp(x) == 0:
        return res
    if n <= 5000:
        res["test"], res["p_value"] = "Shapiro-Wilk", float(stats.shapiro(x).pvalue)
    else:
        res["test"], res["p_value"] = "D'Agostino-Pearson", float(stats.normaltest(x).pvalue)
    return res


def in_windows(t: np.ndarray, windows: list[tuple[float, float]]) -> list[np.ndarray]:
    """Boolean masks of ``t`` inside each closed window [t0, t1]."""
    t = np.asarray(t, float)
    return [(t >= a) & (t <= b) for a, b in windows]
