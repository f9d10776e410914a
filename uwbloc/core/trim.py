"""Outlier trimming of range series (thesis 6.4, left as TODO there). Pure numpy.

Rules, applied in this order to rows that are still valid (a row keeps the first reason
that rejects it; nothing is removed):

1. ``trim_missing``      distance is null/NaN/inf.
2. ``trim_negative``     distance < ``min_distance_m`` (default 0: physically impossible).
3. ``trim_above_max``    distance > the node's ``max_distance_m`` (site size).
4. ``trim_median_jump``  running-median test per (tag, node) series in time order: a
   range is an outlier when ``|d - median| > max(k_mad * 1.4826 * MAD, min_deviation_m)``,
   median and MAD (median absolute deviation) over a centred window of ``window`` valid
   neighbours of the same series (itself included; fewer at the ends). 1.4826 * MAD is
   the normal-consistent robust std; the floor ``min_deviation_m`` keeps quantised or
   very quiet series (MAD = 0) from losing every sample that differs by one step. A
   centred median follows a moving tag (the median of a linear trend is its centre), so
   the test rejects spikes (multipath, bad packets), not motion. Series shorter than
   ``min_series`` are left to rules 1-3.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

REASONS = ("trim_missing", "trim_negative", "trim_above_max", "trim_median_jump")


@dataclass(frozen=True)
class TrimRules:
    min_distance_m: float = 0.0
    max_distance_m: float = 300.0
    median_test: bool = True
    window: int = 15
    k_mad: float = 5.0
    min_deviation_m: float = 0.3
    min_series: int = 5


def running_median_outliers(d: np.ndarray, window: int, k_mad: float, min_deviation_m: float) -> np.ndarray:
    """Boolean outlier mask for one series (all finite), centred window of ``window``."""
    d = np.asarray(d, dtype=float)
    n = d.size
    if n == 0:
        return np.zeros(0, dtype=bool)
    w = max(1, min(int(window), n))
    med = _centred_median(d, w)
    # scale from the residuals about the running median, not from the raw window: a moving
    # tag's trend inside the window would otherwise inflate the MAD (0.3 m at 0.8 m/s, 10 Hz)
    r = np.abs(d - med)
    mad = _centred_median(r, w)
    thr = np.maximum(k_mad * 1.4826 * mad, min_deviation_m)
    return r > thr


_MEDIAN_ROWS = 1 << 16   # windows per np.median call (a building-day series of 576 000 ranges: 69 MB of windows at once)


def _centred_median(x: np.ndarray, w: int) -> np.ndarray:
    """Median of the centred window of ``w`` samples around each one (fewer at the ends).

    Windows at the ends are NaN-padded and take ``nanmedian`` (numpy's masked-array path,
    slow per row); the full windows inside take ``median``, which for an odd ``w`` selects
    the same middle element (the same float), at a fraction of the cost."""
    half = w // 2
    pad = np.concatenate([np.full(half, np.nan), x, np.full(w - 1 - half, np.nan)])
    view = sliding_window_view(pad, w)          # row i of the view is centred on x[i]
    n = len(x)
    lo, hi = half, n - (w - 1 - half)           # rows whose window has no padding
    if w % 2 == 0 or hi - lo < 1:
        return np.nanmedian(view, axis=1)
    out = np.empty(n)
    for a in range(lo, hi, _MEDIAN_ROWS):   # np.median copies its rows' windows: a block of them at a time
        b = min(a + _MEDIAN_ROWS, hi)
        out[a:b] = np.median(view[a:b], axis=1)
    out[:lo] = np.nanmedian(view[:lo], axis=1)
    out[hi:] = np.nanmedian(view[hi:], axis=1)
    return out


def trim(series_key: np.ndarray, t: np.ndarray, d: np.ndarray, valid: np.ndarray,
         max_distance_m: np.ndarray | float, rules: TrimRules = TrimRules()) -> np.ndarray:
    """Reason code per row (None = keep) for rows that are valid on input.

    ``series_key``: one label or integer code per row (e.g. "tag|node"); ``t``: time used for ordering;
    ``max_distance_m``: scalar or per-row bound. Rows already invalid get None (their
    earlier reason stays with the caller).
    """
    d = np.asarray(d, dtype=float)
    n = d.size
    valid = np.asarray(valid, dtype=bool).copy()
    reason = np.full(n, None, dtype=object)
    maxd = np.broadcast_to(np.asarray(max_distance_m, dtype=float), (n,))

    def mark(mask: np.ndarray, code: str) -> None:
        m = mask & valid
        reason[m] = code
        valid[m] = False

    mark(~np.isfinite(d), "trim_missing")
    with np.errstate(invalid="ignore"):
        mark(d < rules.min_distance_m, "trim_negative")
        mark(d > maxd, "trim_above_max")
    if rules.median_test and n:
        keys = np.asarray(series_key)
        if not np.issubdtype(keys.dtype, np.integer):
            keys = np.unique(keys.astype(str), return_inverse=True)[1]
        order = np.lexsort((np.arange(n), np.asarray(t, dtype=float), keys))
        ks = keys[order]
        starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
        ends = np.r_[starts[1:], n]
        for s, e in zip(starts, ends):
            idx = order[s:e]
            idx = idx[valid[idx]]
            if idx.size < rules.min_series:
                continue
            out = running_median_outliers(d[idx], rules.window, rules.k_mad, rules.min_deviation_m)
            reason[idx[out]] = "trim_median_jump"
    return reason
