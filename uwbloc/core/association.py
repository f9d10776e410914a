"""Associate estimates with ground truth: interpolation, gaps, lever arms, clock offset.

Pure numpy/scipy (no file I/O). Conventions:

- Ground truth lives on its own clock and at its own rate: ``t_truth`` (s, strictly
  increasing), body positions ``pos`` (n,3), optional body orientation ``quat`` (n,4,
  x y z w, body -> world) and optional velocity ``vel`` (n,3).
- Estimates live on the UWB clock. ``t_truth = t_uwb + offset`` (the sign convention of
  ``[ground_truth] clock_offset_s``).
- Truth is interpolated to each estimate time: linearly for position and velocity,
  by spherical linear interpolation (slerp) for the orientation. Never by snapping to the
  nearest sample: an estimate that falls between two truth samples further apart than
  ``max_gap_s`` lies in a *gap* and is excluded (counted, and the gaps are reported); an
  estimate before the first or after the last truth sample is *outside* and excluded.
- The tag antenna sits at ``lever`` (body frame) on the tracked body:
  ``tag = body_pos + R(q) @ lever``. Without an orientation the lever arm cannot be rotated;
  it is then applied as a world-frame offset (correct for a vertical stick, as in thesis 7.2)
  and the caller is told (``lever_rotated = False``).

Clock offset estimation (:func:`estimate_offset`): the trajectory-error cost
``J(tau) = mean ||p_est(t) - p_truth(t + tau)||^2`` over a coarse grid, then a fine grid
around the best coarse point, then a parabola through the best fine point and its two
neighbours. Its uncertainty is given two ways: from the curvature of the cost (Gauss-Newton:
var = 2 s^2 / J''(tau) with J the *sum* of squares and s^2 the residual variance per
component; assumes independent errors, so it is optimistic for filter output whose errors
are correlated in time) and from a moving-block bootstrap over epochs (blocks long enough
to carry the error correlation), which is the one reported as ``std_s``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

OK = "ok"
OUTSIDE = "outside_truth"
GAP = "truth_gap"
STATUSES = (OK, OUTSIDE, GAP)


@dataclass
class TruthSeries:
    """Ground truth arrays on the truth clock (see module docstring)."""

    t: np.ndarray
    pos: np.ndarray
    quat: np.ndarray | None = None
    vel: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=float)
        self.pos = np.asarray(self.pos, dtype=float).reshape(-1, 3)
        if self.quat is not None:
            self.quat = np.asarray(self.quat, dtype=float).reshape(-1, 4)
        if self.vel is not None:
            self.vel = np.asarray(self.vel, dtype=float).reshape(-1, 3)
        n = len(self.t)
        if len(self.pos) != n or (self.quat is not None and len(self.quat) != n) or (
                self.vel is not None and len(self.vel) != n):
            raise ValueError("truth arrays must have the same length")
        if n < 2:
            raise ValueError(f"ground truth needs at least 2 samples, got {n}")
        if not np.all(np.diff(self.t) > 0):
            raise ValueError("ground truth times must be strictly increasing")

    @property
    def period_s(self) -> float:
        """Median sampling period (s)."""
        return float(np.median(np.diff(self.t)))


def default_max_gap(truth: TruthSeries, periods: float = 4.0) -> float:
    """Default gap threshold: ``periods`` median truth periods."""
    return periods * truth.period_s


def find_gaps(t: np.ndarray, max_gap_s: float) -> list[tuple[float, float]]:
    """(start, end) of every interval between consecutive truth samples longer than max_gap_s."""
    d = np.diff(t)
    idx = np.nonzero(d > max_gap_s)[0]
    return [(float(t[i]), float(t[i + 1])) for i in idx]


def segment_velocity(t: np.ndarray, pos: np.ndarray, max_gap_s: float) -> np.ndarray:
    """Velocity by differentiating positions (np.gradient: central differences, one-sided
    at the ends) separately inside each gap-free segment, so no derivative spans a gap.
    A segment of a single sample gets NaN."""
    vel = np.full_like(pos, np.nan)
    breaks = np.nonzero(np.diff(t) > max_gap_s)[0] + 1
    for seg in np.split(np.arange(len(t)), breaks):
        if len(seg) >= 2:
            vel[seg] = np.gradient(pos[seg], t[seg], axis=0)
    return vel


def _normalize(q: np.ndarray) -> np.ndarray:
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Row-wise spherical linear interpolation between unit quaternions (x y z w), u in [0,1].

    Takes the short way (flips q1 when the dot product is negative); falls back to a
    normalised linear blend when the two are almost equal (angle < ~1e-6 rad)."""
    q0 = _normalize(np.asarray(q0, float))
    q1 = _normalize(np.asarray(q1, float))
    u = np.asarray(u, float)[:, None]
    dot = np.sum(q0 * q1, axis=1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.sin(theta)
    small = sin_t < 1e-6
    safe = np.where(small, 1.0, sin_t)
    w0 = np.where(small, 1.0 - u, np.sin((1.0 - u) * theta) / safe)
    w1 = np.where(small, u, np.sin(u * theta) / safe)
    return _normalize(w0 * q0 + w1 * q1)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate body vector(s) v by unit quaternion(s) q (x y z w, body -> world)."""
    q = np.asarray(q, float).reshape(-1, 4)
    v = np.broadcast_to(np.asarray(v, float), (len(q), 3))
    xyz, w = q[:, :3], q[:, 3:4]
    t = 2.0 * np.cross(xyz, v)
    return v + w * t + np.cross(xyz, t)


@dataclass
class Association:
    """Truth at the estimate times (UWB clock ``t``), with a status per estimate."""

    t: np.ndarray             # estimate times (UWB clock)
    t_truth: np.ndarray       # t + offset
    status: np.ndarray        # object array of OK / OUTSIDE / GAP
    pos: np.ndarray           # (n,3) tag position (lever arm applied); NaN where not OK
    vel: np.ndarray           # (n,3) tag velocity; NaN where unknown
    quat: np.ndarray | None   # (n,4) body orientation, or None
    lever_rotated: bool
    gaps: list[tuple[float, float]] = field(default_factory=list)

    @property
    def ok(self) -> np.ndarray:
        return self.status == OK

    def counts(self) -> dict[str, int]:
        return {s: int(np.sum(self.status == s)) for s in STATUSES}


def associate(truth: TruthSeries, t_est: np.ndarray, *, offset_s: float = 0.0, max_gap_s: float | None = None,
              lever: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 0.0)) -> Association:
    """Interpolate ``truth`` to the estimate times ``t_est`` (UWB clock) + ``offset_s``.

    Position and velocity: linear between the two bracketing samples; orientation: slerp.
    Velocity comes from the truth when it has one, else from :func:`segment_velocity`
    (positions differentiated inside gap-free segments). With a lever arm and an
    orientation the angular rate's contribution to the tag velocity is included by
    differentiating the interpolated tag positions' truth-side samples (the tag track is
    built at the truth samples first, then interpolated).
    """
    t_est = np.asarray(t_est, float)
    tq = t_est + float(offset_s)
    tt = truth.t
    gap = default_max_gap(truth) if max_gap_s is None else float(max_gap_s)
    lever = np.asarray(lever, float).reshape(3)
    has_lever = bool(np.any(lever != 0.0))

    # tag track at the truth samples: body + R(q) lever
    if has_lever and truth.quat is not None:
        tag_pos = truth.pos + quat_rotate(truth.quat, lever)
        rotated = True
    else:
        tag_pos = truth.pos + lever
        rotated = truth.quat is not None or not has_lever
    if truth.vel is not None and not (has_lever and truth.quat is not None):
        tag_vel = truth.vel
    else:  # differentiate (also when a rotating lever arm adds omega x r)
        tag_vel = segment_velocity(tt, tag_pos, gap)

    n = len(tq)
    status = np.full(n, OK, dtype=object)
    outside = (tq < tt[0]) | (tq > tt[-1]) | ~np.isfinite(tq)
    # right bracket index k: tt[k-1] <= tq < tt[k] (tq == tt[-1] -> last interval)
    k = np.clip(np.searchsorted(tt, np.where(outside, tt[0], tq), side="right"), 1, len(tt) - 1)
    dt = tt[k] - tt[k - 1]
    in_gap = ~outside & (dt > gap)
    # an estimate exactly on a truth sample is never in a gap
    exact = ~outside & ((tq == tt[k - 1]) | (tq == tt[k]))
    in_gap &= ~exact
    status[outside] = OUTSIDE
    status[in_gap] = GAP
    ok = status == OK

    u = np.where(ok, (tq - tt[k - 1]) / dt, 0.0)
    pos = np.full((n, 3), np.nan)
    vel = np.full((n, 3), np.nan)
    pos[ok] = tag_pos[k[ok] - 1] + u[ok, None] * (tag_pos[k[ok]] - tag_pos[k[ok] - 1])
    vel[ok] = tag_vel[k[ok] - 1] + u[ok, None] * (tag_vel[k[ok]] - tag_vel[k[ok] - 1])
    quat = None
    if truth.quat is not None:
        quat = np.full((n, 4), np.nan)
        if ok.any():
            quat[ok] = slerp(truth.quat[k[ok] - 1], truth.quat[k[ok]], u[ok])
    return Association(t=t_est, t_truth=tq, status=status, pos=pos, vel=vel, quat=quat,
                       lever_rotated=rotated, gaps=find_gaps(tt, gap))


# --- clock offset ---------------------------------------------------------------------

@dataclass
class OffsetEstimate:
    offset_s: float
    std_s: float                 # moving-block bootstrap (reported)
    std_curvature_s: float       # from the cost's curvature (independent-errors assumption)
    cost_m2: float               # mean squared error at the optimum
    n: int                       # epochs used
    grid_s: np.ndarray           # fine grid
    cost_grid_m2: np.ndarray     # mean squared error on the fine grid
    at_bound: bool               # optimum on the edge of the search range (not trustworthy)


class _Interp:
    """Linear interpolation of a track (truth times ``tt``, positions ``track``) at query
    times; NaN outside the span or in a gap (the same rules as :func:`associate`, position
    only: the offset search's inner loop, called once per offset). The differences of the
    times and positions and the gap flags are computed once, so each call gathers one time
    and one position row per query (the same floats as ``tt[k] - tt[k-1]`` and
    ``track[k] - track[k-1]`` taken per call)."""

    def __init__(self, tt: np.ndarray, track: np.ndarray, gap: float):
        self.tt, self.track = tt, track
        self.dtt = np.diff(tt)
        self.dtrack = np.diff(track, axis=0)
        self.big = self.dtt > gap
        self.any_big = bool(self.big.any())

    def __call__(self, tq: np.ndarray) -> np.ndarray:
        tt = self.tt
        if len(tt) < 2:   # no interval to interpolate in
            return np.full((len(tq), self.track.shape[1]), np.nan)
        outside = (tq < tt[0]) | (tq > tt[-1])
        k1 = np.clip(np.searchsorted(tt, np.where(outside, tt[0], tq), side="right"), 1, len(tt) - 1) - 1
        t1 = tt[k1]
        if self.any_big:
            bad = outside | (self.big[k1] & (tq != t1) & (tq != tt[k1 + 1]))
        else:
            bad = outside
        u = ((tq - t1) / self.dtt[k1])[:, None]
        out = self.track[k1] + u * self.dtrack[k1]
        out[bad] = np.nan
        return out


def _sq_err_matrix(truth: TruthSeries, tracks: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                   offsets: np.ndarray, max_gap_s: float | None, dims: int) -> np.ndarray:
    """Squared errors (len(offsets), n_epochs) over all tracks; NaN where not associated."""
    gap = default_max_gap(truth) if max_gap_s is None else float(max_gap_s)
    prepared = []
    for t, p, lever in tracks:
        lever = np.asarray(lever, float).reshape(3)
        if np.any(lever != 0) and truth.quat is not None:
            track = truth.pos + quat_rotate(truth.quat, lever)
        else:
            track = truth.pos + lever
        prepared.append((np.asarray(t, float), np.asarray(p, float)[:, :dims], _Interp(truth.t, track[:, :dims], gap)))
    rows = []
    for tau in offsets:
        parts = [np.sum((p - at(t + float(tau))) ** 2, axis=1) for t, p, at in prepared]
        rows.append(np.concatenate(parts))
    return np.vstack(rows)


def _parabola_vertex(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Vertex (x*, curvature y'') of the parabola through 3 equally spaced points."""
    h = x[1] - x[0]
    denom = y[0] - 2 * y[1] + y[2]
    if denom <= 0:
        return float(x[1]), 0.0
    xs = x[1] + 0.5 * h * (y[0] - y[2]) / denom
    return float(np.clip(xs, x[0], x[2])), float(denom / h**2)


def _argmin_refined(grid: np.ndarray, cost: np.ndarray) -> tuple[float, float, bool]:
    i = int(np.nanargmin(cost))
    if i == 0 or i == len(grid) - 1:
        return float(grid[i]), 0.0, True
    xs, curv = _parabola_vertex(grid[i - 1:i + 2], cost[i - 1:i + 2])
    return xs, curv, False


def estimate_offset(truth: TruthSeries, tracks: list[tuple[np.ndarray, np.ndarray, np.ndarray]], *,
                    search_s: float = 1.0, coarse_step_s: float | None = None, fine_step_s: float | None = None,
                    max_gap_s: float | None = None, dims: int = 3, n_boot: int = 200,
                    block_s: float = 5.0, seed: int = 0) -> OffsetEstimate:
    """Offset tau (t_truth = t_uwb + tau) minimising the trajectory error over ``[-search_s, search_s]``.

    ``tracks``: (t_est, pos_est (n,3), lever (3,)) per estimator and tag, pooled.
    The coarse step defaults to half the truth period (>= 1 ms) and the fine step to a
    twentieth of the coarse one; only epochs associated at every fine-grid offset are used
    for the fine search and the bootstrap, so the cost compares the same pairs throughout.
    """
    if not tracks or sum(len(t) for t, _, _ in tracks) < 3:
        raise ValueError("need at least 3 estimates to estimate a clock offset")
    t_all = np.concatenate([np.asarray(t, float) for t, _, _ in tracks])
    return _fit_offset(lambda offs: _sq_err_matrix(truth, tracks, offs, max_gap_s, dims), t_all, truth,
                       search_s, coarse_step_s, fine_step_s, dims, n_boot, block_s, seed)


def estimate_offset_from_ranges(truth: TruthSeries, t: np.ndarray, d: np.ndarray, anchor_pos: np.ndarray,
                                link: np.ndarray, lever: np.ndarray, *, search_s: float = 1.0,
                                max_gap_s: float | None = None, clip_m: float = 0.5, n_boot: int = 200,
                                dims: int = 3,
                                block_s: float = 5.0, seed: int = 0) -> OffsetEstimate:
    """Offset from range residuals against the true path (independent of any estimator).

    Residual of range i at offset tau: ``r_i = d_i - ||tag(t_i + tau) - anchor_i||`` with the
    tag antenna's true track (lever arm through the orientation, per row ``lever`` (n,3)).
    Each link's (``link`` ids: tag and anchor) median residual is removed (held fixed over
    the search: taken at tau = 0, then again at the first pass' optimum for a second pass),
    so an uncalibrated constant bias does not pull the offset; the cost is the mean of
    ``min(r^2, clip_m^2)`` (NLOS outliers bounded). The grid/parabola/bootstrap are those of
    :func:`estimate_offset`. ``dims = 2``: planar distances (anchor heights unknown).
    """
    t = np.asarray(t, float)
    d = np.asarray(d, float)
    A = np.asarray(anchor_pos, float).reshape(-1, 3)
    lever = np.asarray(lever, float).reshape(-1, 3)
    link = np.asarray(link)
    if len(t) < 3:
        raise ValueError("need at least 3 ranges to estimate a clock offset")
    gap = default_max_gap(truth) if max_gap_s is None else float(max_gap_s)
    groups = []
    for lv in np.unique(lever, axis=0):
        rows = np.nonzero(np.all(lever == lv, axis=1))[0]
        if np.any(lv != 0) and truth.quat is not None:
            track = truth.pos + quat_rotate(truth.quat, lv)
        else:
            track = truth.pos + lv
        groups.append((rows, _Interp(truth.t, track, gap)))
    links = [np.nonzero(link == u)[0] for u in np.unique(link)]

    def residuals(tau: float) -> np.ndarray:
        r = np.empty(len(t))
        for rows, at in groups:
            p = at(t[rows] + float(tau))
            r[rows] = d[rows] - np.linalg.norm((p - A[rows])[:, :dims], axis=1)
        return r

    def link_bias(tau: float) -> np.ndarray:
        r = residuals(tau)
        b = np.zeros(len(t))
        for rows in links:
            fin = np.isfinite(r[rows])
            b[rows] = np.median(r[rows][fin]) if fin.any() else 0.0
        return b

    def make_err(bias: np.ndarray):
        def err_fn(offs: np.ndarray) -> np.ndarray:
            out = np.empty((len(offs), len(t)))
            for k, tau in enumerate(offs):
                r = residuals(tau) - bias
                out[k] = np.minimum(r * r, clip_m * clip_m)
            return out
        return err_fn

    # the per-link bias is held fixed while tau varies (a median re-taken at every tau
    # makes the cost jump at fine scale): first at tau = 0, then at the first pass' optimum
    first = _fit_offset(make_err(link_bias(0.0)), t, truth, search_s, None, None, 1, 0, block_s, seed)
    return _fit_offset(make_err(link_bias(first.offset_s)), t, truth, search_s, None, None, 1, n_boot, block_s, seed)


def _fit_offset(err_fn, t_all: np.ndarray, truth: TruthSeries, search_s: float, coarse_step_s: float | None,
                fine_step_s: float | None, dims: int, n_boot: int, block_s: float, seed: int) -> OffsetEstimate:
    """Coarse grid -> fine grid -> parabola; curvature and moving-block bootstrap std.

    ``err_fn(offsets) -> (len(offsets), n)`` squared errors per epoch (NaN = not associated)."""
    coarse = coarse_step_s or max(0.5 * truth.period_s, search_s / 200.0, 1e-3)
    coarse = min(coarse, search_s / 2)
    fine = fine_step_s or coarse / 20.0
    grid_c = np.arange(-search_s, search_s + coarse / 2, coarse)
    e_c = err_fn(grid_c)
    valid_frac = np.mean(np.isfinite(e_c), axis=1)
    if valid_frac.max() == 0:
        raise ValueError("no estimate overlaps the ground truth at any offset in the search range")
    with np.errstate(invalid="ignore"):
        cost_c = np.where(valid_frac > 0.5 * valid_frac.max(), np.nanmean(e_c, axis=1), np.nan)
    i = int(np.nanargmin(cost_c))
    lo, hi = grid_c[max(i - 1, 0)], grid_c[min(i + 1, len(grid_c) - 1)]
    grid_f = np.arange(lo, hi + fine / 2, fine)
    e_f = err_fn(grid_f)
    cols = np.all(np.isfinite(e_f), axis=0)
    if cols.sum() < 3:
        raise ValueError("too few estimates overlap the ground truth to estimate a clock offset")
    e_f = e_f[:, cols]
    cost_f = e_f.mean(axis=1)
    tau, curv_mean, at_edge = _argmin_refined(grid_f, cost_f)
    at_bound = bool(at_edge and (i == 0 or i == len(grid_c) - 1))
    n = int(cols.sum())
    # curvature: J_sum = n * J_mean; s^2 per component = J_min_sum / (dims*n - 1)
    j_min = float(np.min(cost_f))
    s2 = j_min * n / max(dims * n - 1, 1)
    std_curv = float(np.sqrt(2 * s2 / (n * curv_mean))) if curv_mean > 0 else float("inf")
    # moving-block bootstrap over epochs (in time order)
    t_ok = np.asarray(t_all, float)[cols]
    order = np.argsort(t_ok, kind="stable")
    e_o = e_f[:, order]
    dt_med = float(np.median(np.diff(t_ok[order]))) if n > 1 else 1.0
    blk = int(np.clip(round(block_s / max(dt_med, 1e-9)), 1, max(n // 4, 1)))
    rng = np.random.default_rng(seed)
    n_blocks = int(np.ceil(n / blk))
    taus = []
    csum = np.concatenate([np.zeros((len(grid_f), 1)), np.cumsum(e_o, axis=1)], axis=1)
    for _ in range(n_boot):
        starts = rng.integers(0, n - blk + 1, size=n_blocks)
        c = np.sum(csum[:, starts + blk] - csum[:, starts], axis=1)
        taus.append(_argmin_refined(grid_f, c)[0])
    std_boot = float(np.std(taus, ddof=1)) if n_boot > 1 else float("nan")
    return OffsetEstimate(offset_s=tau, std_s=std_boot, std_curvature_s=std_curv,
                          cost_m2=float(np.interp(tau, grid_f, cost_f)), n=n, grid_s=grid_f,
                          cost_grid_m2=cost_f, at_bound=at_bound)
