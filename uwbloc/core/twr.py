"""Distances from raw two-way-ranging (TWR) timestamps: SS-TWR, DS-TWR, SDS-TWR.

Pure numpy, vectorised over exchanges. Roles (thesis 4.1): the ANCHOR (node) sends the
poll (``poll_tx``, anchor clock), the TAG receives it (``poll_rx``, tag clock) and sends the
response (``resp_tx``), the anchor receives the response (``resp_rx``) and sends the final
(``final_tx``), the tag receives the final (``final_rx``). The four intervals, each taken
modulo the counter period ``2**wrap_bits`` (DW1000: 40 bits, ~17.2 s):

    Round1 = resp_rx  - poll_tx   (anchor clock)     Reply1 = resp_tx  - poll_rx  (tag clock)
    Round2 = final_rx - resp_tx   (tag clock)        Reply2 = final_tx - resp_rx  (anchor clock)

Time of flight (ticks):

- ``"ss"``  single-sided, thesis Eq. 2.3:        (Round1 - Reply1) / 2
- ``"ds"``  asymmetric double-sided (DW1000 user manual, ch. 12; Decawave APS013; thesis
  Eq. 2.5 with its typo corrected):  (Round1*Round2 - Reply1*Reply2) / (Round1+Round2+Reply1+Reply2)
- ``"sds"`` symmetric double-sided, thesis Eq. 2.6: (Round1 - Reply2 + Round2 - Reply1) / 4

With clock rate errors e_A (anchor), e_B (tag) (device time = (1 + e) * true time), true
ToF tau and true reply durations r1 (tag), r2 (anchor), the exact results are

    ss :  tau*(1+e_A) + r1*(e_A - e_B)/2
    ds :  tau * 2*(1+e_A)*(1+e_B) / (2 + e_A + e_B)          (~ tau*(1 + (e_A+e_B)/2))
    sds:  tau*(1 + (e_A+e_B)/2) + (r1 - r2)*(e_A - e_B)/4

(:func:`closed_form_tof`; derived in docs/twr.md, checked in tests/test_twr.py).

Antenna delay ("as the DW1000 does"): the chip adds the TX antenna delay to a transmit
timestamp and subtracts the RX antenna delay from a receive timestamp. ``antenna_delay_ticks``
is the delay of the anchor (node) applied to its three timestamps, ``tag_antenna_delay_ticks``
the tag's, applied to the tag's three; each shortens the ToF by (about, for DS exactly
``2*(Round2+Reply1)/sum`` resp. ``2*(Round1+Reply2)/sum`` times) its value. With one tag the
node's fitted delay absorbs the tag's (:func:`fit_antenna_delays`).

Rejections, checked in this order (first wins), reason codes as in
``uwbloc.schemas.twr.REASONS``: a timestamp the method needs is missing (negative, -1 by
convention) -> ``twr_missing_timestamp``; is zero (the DW1000's failed-timestamp value) ->
``twr_zero_timestamp``; a reply interval longer than its round interval (by more than
``reply_tolerance_ppm``, see :data:`DEFAULT_REPLY_TOLERANCE_PPM`) ->
``twr_reply_exceeds_round``; ToF < 0 -> ``twr_negative_tof``; distance above
``max_distance_m`` -> ``twr_implausible_distance``. Missing/zero exchanges get NaN; the
other rejected ones keep their computed distance (for diagnostics).
"""

from __future__ import annotations

from typing import Any

import numpy as np

C = 299_792_458.0
DW1000_TICK_S = 1.0 / (128 * 499.2e6)  # ~15.65 ps
DEFAULT_MAX_DISTANCE_M = 300.0
# Reply and round are counted by different clocks: at short range, with a long reply and
# a large clock offset a healthy Reply may exceed its Round by Reply * (e_B - e_A) (e.g.
# 1.5 ms * 20 ppm = 30 ns > 2 * ToF below 4.5 m). Only replies longer than
# Round * (1 + tolerance) are rejected; 100 ppm covers two +-20 ppm crystals with margin.
DEFAULT_REPLY_TOLERANCE_PPM = 100.0

METHODS = ("ss", "ds", "sds")
_CODE = {"ss": 0, "ds": 1, "sds": 2}

MISSING = "twr_missing_timestamp"
ZERO = "twr_zero_timestamp"
REPLY_EXCEEDS_ROUND = "twr_reply_exceeds_round"
NEGATIVE_TOF = "twr_negative_tof"
IMPLAUSIBLE = "twr_implausible_distance"
REASONS = (MISSING, ZERO, REPLY_EXCEEDS_ROUND, NEGATIVE_TOF, IMPLAUSIBLE)


def method_codes(method: Any, n: int) -> np.ndarray:
    """``method`` (a str or array of "ss"/"ds"/"sds") -> int8 codes 0/1/2, length ``n``."""
    if isinstance(method, str):
        if method not in _CODE:
            raise ValueError(f"unknown TWR method {method!r}; expected one of {', '.join(METHODS)}")
        return np.full(n, _CODE[method], dtype=np.int8)
    m = np.asarray(method)
    if m.shape != (n,):
        raise ValueError(f"method array has shape {m.shape}, expected ({n},)")
    if m.dtype.kind in "iu":
        codes = m.astype(np.int8)
        if codes.size and (codes.min() < 0 or codes.max() > 2):
            raise ValueError("integer method codes must be 0 (ss), 1 (ds) or 2 (sds)")
        return codes
    out = np.full(n, -1, dtype=np.int8)
    for name, code in _CODE.items():
        out[m == name] = code
    if (out < 0).any():
        bad = str(m[out < 0][0])
        raise ValueError(f"unknown TWR method {bad!r}; expected one of {', '.join(METHODS)}")
    return out


def _as_i64(a: Any, n: int | None = None) -> np.ndarray:
    x = np.asarray(a, dtype=np.int64)
    if x.ndim == 0 and n is not None:
        x = np.full(n, int(x), dtype=np.int64)
    return x


def _delay(d: Any, n: int) -> np.ndarray:
    x = np.asarray(d, dtype=np.float64)
    return np.broadcast_to(x, (n,)) if x.ndim == 0 else x


def intervals(poll_tx, poll_rx, resp_tx, resp_rx, final_tx, final_rx, *, wrap_bits: int = 40):
    """The four TWR intervals (int64 ticks, modulo ``2**wrap_bits``):
    ``(round1, reply1, round2, reply2)``. Missing (-1) inputs give garbage: mask them."""
    mask = np.int64((1 << wrap_bits) - 1)
    pt, pr, rt, rr, ft, fr = (_as_i64(a) for a in (poll_tx, poll_rx, resp_tx, resp_rx, final_tx, final_rx))
    round1 = (rr - pt) & mask
    reply1 = (rt - pr) & mask
    round2 = (fr - rt) & mask
    reply2 = (ft - rr) & mask
    return round1, reply1, round2, reply2


def _tof_ticks(codes, round1, reply1, round2, reply2, d_anchor, d_tag):
    """ToF in ticks for every exchange and its method, antenna delays applied to the
    timestamps (anchor: Round1 -= 2d, Reply2 += 2d; tag: Reply1 += 2d, Round2 -= 2d)."""
    R1 = round1.astype(np.float64) - 2.0 * d_anchor
    r2 = reply2.astype(np.float64) + 2.0 * d_anchor
    r1 = reply1.astype(np.float64) + 2.0 * d_tag
    R2 = round2.astype(np.float64) - 2.0 * d_tag
    ss = 0.5 * (R1 - r1)
    # R1*R2 - r1*r2 rewritten as r1*(R2 - r2) + (R1 - r1)*R2: the two products of large
    # intervals (up to 2**40 each) would cancel catastrophically; the differences are small.
    s = R1 + R2 + r1 + r2
    with np.errstate(divide="ignore", invalid="ignore"):
        ds = (r1 * (R2 - r2) + (R1 - r1) * R2) / s
    sds = 0.25 * ((R1 - r2) + (R2 - r1))
    return np.where(codes == 0, ss, np.where(codes == 1, ds, sds))


def distances_from_timestamps(method, poll_tx, poll_rx, resp_tx, resp_rx, final_tx, final_rx, *,
                              tick_s: float, wrap_bits: int = 40, antenna_delay_ticks: Any = 0.0,
                              tag_antenna_delay_ticks: Any = 0.0,
                              max_distance_m: float = DEFAULT_MAX_DISTANCE_M,
                              reply_tolerance_ppm: float = DEFAULT_REPLY_TOLERANCE_PPM,
                              return_tof: bool = False):
    """Distances (m) of ``n`` exchanges from their raw timestamps.

    All timestamp arguments are int64 arrays of length ``n`` (-1 = missing); ``method`` is a
    str or an array of ``"ss"``/``"ds"``/``"sds"``; ``antenna_delay_ticks`` (anchor side) and
    ``tag_antenna_delay_ticks`` are scalars or per-exchange arrays. Returns
    ``(distance_m float64[n], reason object[n])`` (reason None when valid), and
    additionally ``tof_s`` when ``return_tof``.
    """
    if not (tick_s > 0 and np.isfinite(tick_s)):
        raise ValueError(f"tick_s must be a positive number, got {tick_s!r}")
    if not 1 <= int(wrap_bits) <= 62:
        raise ValueError(f"wrap_bits must be in 1..62, got {wrap_bits!r}")
    ts = [_as_i64(a) for a in (poll_tx, poll_rx, resp_tx, resp_rx, final_tx, final_rx)]
    n = ts[0].shape[0] if ts[0].ndim else 1
    ts = [t if t.ndim else np.full(n, int(t), dtype=np.int64) for t in ts]
    for t in ts:
        if t.shape != (n,):
            raise ValueError("all timestamp arrays must have the same length")
    codes = method_codes(method, n)
    d_anchor = _delay(antenna_delay_ticks, n)
    d_tag = _delay(tag_antenna_delay_ticks, n)

    stack = np.stack(ts)  # (6, n)
    needs_final = codes != 0
    needed = np.ones((6, n), dtype=bool)
    needed[4] = needs_final
    needed[5] = needs_final
    missing = ((stack < 0) & needed).any(axis=0)
    zero = ((stack == 0) & needed).any(axis=0) & ~missing

    round1, reply1, round2, reply2 = intervals(*ts, wrap_bits=wrap_bits)
    tol = 1.0 + float(reply_tolerance_ppm) * 1e-6
    exceeds = (reply1 > round1 * tol) | (needs_final & (reply2 > round2 * tol))
    tof_t = _tof_ticks(codes, round1, reply1, round2, reply2, d_anchor, d_tag)
    bad_ts = missing | zero
    tof_t = np.where(bad_ts, np.nan, tof_t)
    tof_s = tof_t * tick_s
    dist = tof_s * C

    reason = np.full(n, None, dtype=object)
    with np.errstate(invalid="ignore"):
        negative = tof_t < 0
        implausible = dist > max_distance_m
    # assign in reverse priority so the first reason in REASONS wins
    reason[implausible] = IMPLAUSIBLE
    reason[negative] = NEGATIVE_TOF
    reason[exceeds & ~bad_ts] = REPLY_EXCEEDS_ROUND
    reason[zero] = ZERO
    reason[missing] = MISSING
    if return_tof:
        return dist, reason, tof_s
    return dist, reason


def closed_form_tof(method: str, tau_s, reply1_s, reply2_s, e_anchor, e_tag):
    """The exact ToF (s) each method reports, in the absence of quantisation and noise, for
    true ToF ``tau_s``, true reply durations ``reply1_s`` (tag), ``reply2_s`` (anchor) and
    clock rate errors ``e_anchor``, ``e_tag`` (fractions, 1 ppm = 1e-6; device time =
    (1 + e) * true time)."""
    tau, r1, r2 = (np.asarray(v, dtype=np.float64) for v in (tau_s, reply1_s, reply2_s))
    ea, eb = float(e_anchor), float(e_tag)
    if method == "ss":
        return tau * (1 + ea) + r1 * (ea - eb) / 2
    if method == "ds":
        return tau * 2 * (1 + ea) * (1 + eb) / (2 + ea + eb)
    if method == "sds":
        return tau * (1 + (ea + eb) / 2) + (r1 - r2) * (ea - eb) / 4
    raise ValueError(f"unknown TWR method {method!r}")


def delay_sensitivity(method, poll_tx, poll_rx, resp_tx, resp_rx, final_tx, final_rx, *,
                      wrap_bits: int = 40) -> np.ndarray:
    """d(ToF)/d(anchor antenna delay) per exchange, negated: 1 for SS and SDS,
    ``2*(Round2 + Reply1)/(Round1 + Round2 + Reply1 + Reply2)`` (~1) for DS."""
    ts = [_as_i64(a) for a in (poll_tx, poll_rx, resp_tx, resp_rx, final_tx, final_rx)]
    n = ts[0].shape[0]
    codes = method_codes(method, n)
    R1, r1, R2, r2 = (x.astype(np.float64) for x in intervals(*ts, wrap_bits=wrap_bits))
    with np.errstate(divide="ignore", invalid="ignore"):
        k_ds = 2.0 * (R2 + r1) / (R1 + R2 + r1 + r2)
    return np.where(codes == 1, k_ds, 1.0)


def fit_antenna_delays(method, poll_tx, poll_rx, resp_tx, resp_rx, final_tx, final_rx, node,
                       true_distance_m, *, tick_s: float, wrap_bits: int = 40,
                       tag_antenna_delay_ticks: Any = 0.0, robust: bool = True,
                       outlier_mads: float = 5.0) -> dict[str, dict[str, float]]:
    """Least-squares antenna delay (ticks) per node from exchanges of known true distance.

    The ToF with delay ``d`` applied is ``tof_raw - k*d`` (``k`` from
    :func:`delay_sensitivity`; linear in ``d`` for every method, exact for SS/SDS and for DS
    to first order in d/interval), so per node ``d = sum(k*(tof_raw - tof_true)) / sum(k^2)``.
    Exchanges rejected before the delay is applied (missing/zero timestamps, reply longer
    than round) are left out. With ``robust``, exchanges whose residual is more than
    ``outlier_mads`` scaled median absolute deviations from the median are dropped and the
    fit is repeated once (NLOS or multipath outliers in a calibration run).

    The fitted delay also absorbs whatever constant ToF bias the method has on these
    exchanges (SS-TWR's Reply1*(e_A - e_B)/2, SDS-TWR's (r1 - r2)(e_A - e_B)/4): it is the
    delay that makes *this* set-up's distances right. Returns ``{node: {"delay_ticks",
    "std_err_ticks", "n", "n_outliers", "rms_residual_m"}}``; ``std_err_ticks`` is NaN with
    fewer than two exchanges.
    """
    node = np.asarray(node).astype(str)
    truth = np.asarray(true_distance_m, dtype=np.float64)
    n = node.shape[0]
    if truth.ndim == 0:
        truth = np.full(n, float(truth))
    ts = [_as_i64(a) for a in (poll_tx, poll_rx, resp_tx, resp_rx, final_tx, final_rx)]
    dist, reason, tof_raw = distances_from_timestamps(
        method, *ts, tick_s=tick_s, wrap_bits=wrap_bits, antenna_delay_ticks=0.0,
        tag_antenna_delay_ticks=tag_antenna_delay_ticks, max_distance_m=np.inf, return_tof=True)
    k = delay_sensitivity(method, *ts, wrap_bits=wrap_bits)
    ok_reason = np.array([r is None or r == NEGATIVE_TOF for r in reason], dtype=bool)
    usable = np.isfinite(tof_raw) & np.isfinite(truth) & ok_reason
    excess_ticks = (tof_raw - truth / C) / tick_s
    out: dict[str, dict[str, float]] = {}
    for nd in sorted(set(node[usable].tolist())):
        sel = usable & (node == nd)
        kk, yy = k[sel], excess_ticks[sel]
        d = float(np.sum(kk * yy) / np.sum(kk * kk))
        n_out = 0
        if robust and kk.size > 4:
            res = yy - kk * d
            mad = 1.4826 * np.median(np.abs(res - np.median(res)))
            keep = np.abs(res - np.median(res)) <= outlier_mads * mad if mad > 0 else np.ones(kk.size, bool)
            n_out = int((~keep).sum())
            if n_out:
                kk, yy = kk[keep], yy[keep]
                d = float(np.sum(kk * yy) / np.sum(kk * kk))
        res = yy - kk * d
        m = int(kk.size)
        se = float(np.sqrt(np.sum(res * res) / (m - 1) / np.sum(kk * kk))) if m > 1 else float("nan")
        out[nd] = {"delay_ticks": d, "std_err_ticks": se, "n": m, "n_outliers": n_out,
                   "rms_residual_m": float(np.sqrt(np.mean(res * res)) * tick_s * C)}
    return out


def truth_distances(t: np.ndarray, truth_t: np.ndarray, truth_pos: np.ndarray, truth_quat: np.ndarray | None,
                    lever: np.ndarray, anchor: np.ndarray) -> np.ndarray:
    """True tag-anchor distance of each exchange at time ``t`` (s, on the truth's clock).

    The truth position (``truth_pos`` (m, 3) at ``truth_t``) is interpolated linearly, the
    tag's lever arm (``lever`` (n, 3), body frame) added, rotated by the nearest truth
    orientation when there is one (``truth_quat`` (m, 4), scalar last); ``anchor`` (n, 3) is
    each exchange's anchor position (NaN: unknown). NaN outside the truth's time span.
    """
    t = np.asarray(t, dtype=float)
    out = np.full(t.shape[0], np.nan)
    inside = np.isfinite(t) & (t >= truth_t[0]) & (t <= truth_t[-1])
    pos = np.stack([np.interp(t[inside], truth_t, truth_pos[:, i]) for i in range(3)], axis=1)
    if truth_quat is None:
        pos = pos + lever[inside]
    else:
        from scipy.spatial.transform import Rotation  # lazy: scipy.spatial.transform (~0.5 s), only for oriented truth

        q = truth_quat[np.clip(np.searchsorted(truth_t, t[inside]), 0, len(truth_t) - 1)]
        pos = pos + Rotation.from_quat(q).apply(lever[inside])
    out[inside] = np.linalg.norm(anchor[inside] - pos, axis=1)
    return out
