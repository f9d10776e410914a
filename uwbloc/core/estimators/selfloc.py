r"""Calibration-free self-localization (thesis 6.3, 7.2): anchors and tag points together.

Problem
-------
n anchors with unknown positions a_i, m tag points with unknown positions p_j and the
available ranges d_k between anchor i_k and point j_k (missing ranges are simply absent:
the problem is in long format, one row per range). We solve (thesis Eqs. 6.10/6.11,
weighted, optionally robust)

    min_{a, p}  sum_k  rho( r_k^2 ),   r_k = ( sqrt(|a_{i_k} - p_{j_k}|^2 + dz_k^2) - d_k ) / sigma_k

with coordinates in D = 2 or 3 dimensions. ``dz_k`` is 0 in plain 2D/3D; in "2D with known
heights" (anchors at known z_i, tag points at known z_j, as in the LIAS dataset) it is
z_i - z_j and only the horizontal coordinates are unknown.

Gauge
-----
Ranges are invariant under rigid motions (and reflections) of the whole configuration,
so the local solution is only defined up to that gauge: 3 degrees of freedom in 2D
(with or without known heights: translation in x, y and rotation about z), 6 in 3D. We
remove it explicitly by working in a canonical frame: anchor g0 at the origin, anchor g1
on the +x axis (3D: anchor g2 in the x-y half plane y > 0), and leaving those pinned
coordinates out of the parameter vector (3 resp. 6 pinned numbers). The Jacobian then
has full column rank for a generic configuration, which LM, LSMR and the Cramér-Rao
bound (J^T J)^-1 all need. The reflection is a discrete ambiguity the ranges cannot
resolve: it is decided by the known anchors (below).

Counting (thesis Eq. 6.9): with k available ranges the thesis' degree of freedom is
M = D*n + D*m - k (2n + 2m - nm for a complete 2D data set). M > 0 means
under-determined: we refuse with a clear error (:class:`SelfLocError`). (The count
ignores the gauge, so it is conservative by 3 / 6.) Every anchor needs >= D + 1 ranges
and every point >= ``min_ranges`` (default D + 1; points with fewer are left out and
counted, thesis 7.2: "only measurements with more than 2 distance values are used").

Jacobian (sparse, analytic)
---------------------------
With u_k = (a_i - p_j) / rho_k, rho_k = sqrt(|a_i - p_j|^2 + dz_k^2):

    dr_k / da_i = u_k / sigma_k,   dr_k / dp_j = -u_k / sigma_k,

so row k has at most 2D non-zeros: J is (k x D(n+m)) with 2Dk entries, and 10 000 tag
points are solved by the trust-region reflective method with the LSMR subproblem solver
(``scipy.optimize.least_squares(method="trf", tr_solver="lsmr")``) in seconds. MINPACK's
Levenberg-Marquardt (``method="lm"``, the thesis' algorithm) needs a dense Jacobian and
only the linear loss: ``method="auto"`` uses it for small plain problems and trf
otherwise; a robust loss (huber, soft_l1, cauchy, arctan; scale ``f_scale`` in units of
sigma) always uses trf, with each iteration's model the IRLS one (:func:`_rho_irls`).

Initialisation (avoiding local minima)
--------------------------------------
1. A well-spread subset of the points (thesis 7.2: distant points; "1 of every 20" gives a
   better solution with m = 4 than many close points): farthest-point sampling in range
   space, using |d_i - d_j|_inf <= |p_i - p_j| (triangle inequality) as the distance
   proxy, or every ``stride``-th point.
2. Classical MDS (Torgerson) on the completed distance matrix of anchors + subset: the
   anchor-point block is measured (horizontal part in the known-heights case); the
   missing blocks are completed with the midpoint of the triangle bounds
   max_t |d_it - d_jt| <= |x_i - x_j| <= min_t (d_it + d_jt), and missing anchor-point
   entries likewise through the anchors. Then LM on the subset problem from the MDS
   start and from ``n_starts`` random starts; the lowest cost wins.
3. Every point is trilaterated from the subset's anchors (linear least squares in
   (p, |p|^2), then Gauss-Newton), and the full joint problem is solved.

Global frame
------------
With >= 3 anchors of known position (the thesis: >= 3 in 2D, 4 in 3D; we need D + 1) the
rigid (or similarity, ``transform="similarity"``) transform local -> global is fitted by
Umeyama (:mod:`uwbloc.core.geometry`) to the solution and to its mirror image; the
candidate with the lower RMS residual at the known anchors wins (both residuals are
reported; when they are within a factor 2 the known anchors are nearly collinear and a
warning is recorded). ``known="fix"`` then re-solves the joint problem in the global frame
with the known anchors held at their given positions (no gauge left): the statistically
efficient use of the known positions (its anchor errors reach the Cramér-Rao bound of that
problem, see tests/test_selfloc.py); ``known="align"`` (default, the thesis) stops after the
transform.

Cost history: the cost 0.5 * sum rho(r_k^2) at every accepted iterate (trf: the
optimiser's callback; lm: the running minimum of the evaluated costs, since MINPACK only
accepts steps that lower the cost), per solve phase.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares

from uwbloc.core.geometry import MirrorAlignment, align_resolving_mirror
from uwbloc.errors import UwblocError

LOSSES = ("linear", "huber", "soft_l1", "cauchy", "arctan")
METHODS = ("auto", "lm", "trf")
DENSE_LM_MAX_ENTRIES = 150_000     # k * n_params above which "auto" leaves MINPACK's dense LM for sparse trf


class SelfLocError(UwblocError):
    """The self-localization problem cannot be solved as posed (too few points, ranges, anchors)."""


@dataclass
class Problem:
    """Long-format range data: range k between anchor ``anchor_idx[k]`` and point ``point_idx[k]``.

    ``anchor_z`` (n,) and ``point_z`` (m,) given together with ``dim=2`` select the
    known-heights model; otherwise dz = 0.
    """

    n_anchors: int
    n_points: int
    anchor_idx: np.ndarray
    point_idx: np.ndarray
    d: np.ndarray
    dim: int = 2
    sigma: np.ndarray | None = None
    anchor_z: np.ndarray | None = None
    point_z: np.ndarray | None = None
    point_group: np.ndarray | None = None   # (m,) int >= 0, e.g. the tag of each point (group biases)

    def __post_init__(self):
        self.anchor_idx = np.asarray(self.anchor_idx, dtype=np.int64)
        self.point_idx = np.asarray(self.point_idx, dtype=np.int64)
        self.d = np.asarray(self.d, dtype=float)
        if self.dim not in (2, 3):
            raise SelfLocError(f"self-localization: dimension {self.dim}, expected 2 or 3")
        if not (self.anchor_idx.shape == self.point_idx.shape == self.d.shape):
            raise SelfLocError("self-localization: anchor_idx, point_idx and d must have the same length")
        self.sigma_given = self.sigma is not None   # False: unit weights (no early stop of the multi-start)
        self.sigma = np.ones_like(self.d) if self.sigma is None else np.asarray(self.sigma, dtype=float)
        if self.heights and self.dim != 2:
            raise SelfLocError("self-localization: known heights are for dim=2 (use dim=3 for free z)")
        if (self.anchor_z is None) != (self.point_z is None):
            raise SelfLocError("self-localization: known heights need both anchor_z and point_z")

    @property
    def heights(self) -> bool:
        return self.anchor_z is not None and self.point_z is not None

    @property
    def dz(self) -> np.ndarray:
        if not self.heights:
            return np.zeros_like(self.d)
        return np.asarray(self.anchor_z, float)[self.anchor_idx] - np.asarray(self.point_z, float)[self.point_idx]

    def subset(self, point_mask: np.ndarray) -> tuple["Problem", np.ndarray]:
        """The problem restricted to the points in ``point_mask``; returns (problem, old index of each new point)."""
        keep_pts = np.flatnonzero(point_mask)
        new_index = np.full(self.n_points, -1, np.int64)
        new_index[keep_pts] = np.arange(len(keep_pts))
        rows = new_index[self.point_idx] >= 0
        sub = Problem(self.n_anchors, len(keep_pts), self.anchor_idx[rows], new_index[self.point_idx[rows]],
                      self.d[rows], self.dim, self.sigma[rows],
                      self.anchor_z, None if self.point_z is None else np.asarray(self.point_z)[keep_pts],
                      None if self.point_group is None else np.asarray(self.point_group)[keep_pts])
        sub.sigma_given = self.sigma_given
        return sub, keep_pts

    @classmethod
    def from_matrix(cls, D: np.ndarray, dim: int = 2, sigma: np.ndarray | float | None = None,
                    anchor_z=None, point_z=None) -> "Problem":
        """From an (m, n) matrix of ranges (row = tag point, column = anchor; NaN = missing)."""
        D = np.asarray(D, dtype=float)
        ok = np.isfinite(D) & (D > 0)
        j, i = np.nonzero(ok)
        s = None
        if sigma is not None:
            S = np.broadcast_to(np.asarray(sigma, dtype=float), D.shape)
            s = S[j, i]
        return cls(D.shape[1], D.shape[0], i, j, D[j, i], dim, s, anchor_z, point_z)


@dataclass
class Options:
    method: str = "auto"          # auto | lm | trf
    loss: str = "linear"          # linear | huber | soft_l1 | cauchy | arctan
    f_scale: float = 3.0          # robust loss scale, in units of sigma
    min_ranges: int | None = None  # per point; default dim + 1
    init_points: int = 40         # size of the initialisation subset
    stride: int | None = None     # take every stride-th point for the subset instead of FPS
    n_starts: int = 8             # random restarts of the subset problem besides MDS
    seed: int = 0
    transform: str = "rigid"      # rigid | similarity
    known: str = "align"          # align (thesis) | fix (re-solve with known anchors held)
    bias: str = "none"            # none | anchor | anchor+group: range offsets estimated jointly
    # evaluations of each solve: converged solves take 4-7 (simulated and LIAS, plain loss), robust ones
    # end linearly (docs/selfloc.md); an uncalibrated biased run never met ftol and took 100 x n
    # (35 900 evaluations, 58 s on 200 sets) before this bound
    max_nfev: int | None = 200
    ftol: float = 1e-10
    xtol: float = 1e-10
    gtol: float = 1e-10

    def validate(self) -> None:
        if self.method not in METHODS:
            raise SelfLocError(f"self-localization: method {self.method!r}, expected one of {METHODS}")
        if self.loss not in LOSSES:
            raise SelfLocError(f"self-localization: loss {self.loss!r}, expected one of {LOSSES}")
        if self.method == "lm" and self.loss != "linear":
            raise SelfLocError("self-localization: method 'lm' supports only loss 'linear' "
                               "(use method 'trf' or 'auto' with a robust loss)")
        if self.transform not in ("rigid", "similarity"):
            raise SelfLocError(f"self-localization: transform {self.transform!r}, expected 'rigid' or 'similarity'")
        if self.bias not in ("none", "anchor", "anchor+group"):
            raise SelfLocError(f"self-localization: bias {self.bias!r}, expected 'none', 'anchor' or 'anchor+group'")
        if self.known not in ("align", "fix"):
            raise SelfLocError(f"self-localization: known {self.known!r}, expected 'align' or 'fix'")


@dataclass
class Solution:
    anchors: np.ndarray              # (n, D) in the output frame (global when aligned, else local)
    points: np.ndarray               # (m, D), NaN for points left out
    point_used: np.ndarray           # (m,) bool
    residuals: np.ndarray            # (k,) range residual in metres (fitted - measured... r*sigma), NaN for unused ranges
    cost: float
    cost_history: dict[str, list[float]]
    nfev: int
    method: str
    frame: str                       # "global" | "local"
    alignment: MirrorAlignment | None = None
    anchors_local: np.ndarray | None = None
    warnings: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)

    def history(self) -> list[float]:
        out: list[float] = []
        for k in ("subset", "full", "fixed"):
            out += self.cost_history.get(k, [])
        return out


# ----------------------------------------------------------------------------- model
class _Model:
    """Residuals and sparse Jacobian for a fixed problem and a fixed set of pinned coordinates.

    Parameter vector x = [free coordinates (row-major over nodes), range biases]. With
    ``bias="anchor"`` every anchor i has a range offset b_i (r = rho + b_i - d); with
    ``"anchor+group"`` also every point group g > 0 (e.g. a tag) an offset c_g (c_0 = 0:
    only the sums b_i + c_g are identifiable). dr/db_i = dr/dc_g = 1/sigma.
    """

    def __init__(self, prob: Problem, pinned: np.ndarray, X_pinned: np.ndarray, bias: str = "none",
                 bias0: np.ndarray | None = None):
        self.prob = prob
        D = prob.dim
        N = prob.n_anchors + prob.n_points
        self.D, self.N = D, N
        self.free = ~pinned                       # (N, D) bool
        self.X0 = X_pinned.copy()                 # holds pinned values
        col = np.full((N, D), -1, np.int64)
        col[self.free] = np.arange(int(self.free.sum()))
        self.n_coord = int(self.free.sum())
        n = prob.n_anchors
        self.bias = bias
        self.G = int(prob.point_group.max()) + 1 if (bias == "anchor+group" and prob.point_group is not None
                                                     and len(prob.point_group)) else 1
        self.n_bias = 0 if bias == "none" else n + (self.G - 1 if bias == "anchor+group" else 0)
        self.n_params = self.n_coord + self.n_bias
        self.ia = prob.anchor_idx
        self.jp = prob.n_anchors + prob.point_idx
        self.w = 1.0 / prob.sigma
        self.dz2 = prob.dz ** 2
        k = len(prob.d)
        parts = [col[self.ia], col[self.jp]]
        if bias != "none":
            parts.append((self.n_coord + self.ia)[:, None])
        if bias == "anchor+group" and self.G > 1:
            g = np.asarray(prob.point_group, np.int64)[prob.point_idx]
            self.gk = g
            parts.append(np.where(g > 0, self.n_coord + n + g - 1, -1)[:, None])
        cols = np.concatenate(parts, axis=1)
        self.width = cols.shape[1]
        self.entry_ok = cols >= 0
        rows = np.repeat(np.arange(k), self.width).reshape(k, self.width)
        r, c = rows[self.entry_ok], cols[self.entry_ok]
        order = np.lexsort((c, r))
        self._order = order
        self._indices = c[order].astype(np.int32)
        self._indptr = np.concatenate([[0], np.cumsum(np.bincount(r, minlength=k))]).astype(np.int32)
        self.k = k
        self.b0 = np.zeros(self.n_bias) if bias0 is None or self.n_bias == 0 else np.asarray(bias0, float)[: self.n_bias]

    def unpack(self, x: np.ndarray) -> np.ndarray:
        X = self.X0.copy()
        X[self.free] = x[: self.n_coord]
        return X

    def biases(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(anchor offsets (n,), group offsets (G,)) in metres (zeros without bias)."""
        n = self.prob.n_anchors
        ba = np.zeros(n)
        bg = np.zeros(self.G)
        if self.n_bias:
            ba = x[self.n_coord: self.n_coord + n].copy()
            if self.bias == "anchor+group":
                bg[1:] = x[self.n_coord + n:]
        return ba, bg

    def pack(self, X: np.ndarray, b: np.ndarray | None = None) -> np.ndarray:
        return np.concatenate([X[self.free], self.b0 if b is None else b])

    def _range_bias(self, x):
        if not self.n_bias:
            return 0.0
        ba, bg = self.biases(x)
        out = ba[self.ia]
        if self.bias == "anchor+group" and self.G > 1:
            out = out + bg[self.gk]
        return out

    def _geom(self, x):
        X = self.unpack(x)
        diff = X[self.ia] - X[self.jp]
        rho = np.sqrt(np.sum(diff * diff, axis=1) + self.dz2)
        return diff, rho

    def fun(self, x):
        diff, rho = self._geom(x)
        return (rho + self._range_bias(x) - self.prob.d) * self.w

    def jac_sparse(self, x):
        diff, rho = self._geom(x)
        u = diff * (self.w / np.maximum(rho, 1e-12))[:, None]
        parts = [u, -u]
        if self.width > 2 * self.D:
            parts.append(np.repeat(self.w[:, None], self.width - 2 * self.D, axis=1))
        vals = np.concatenate(parts, axis=1)[self.entry_ok][self._order]
        return sp.csr_matrix((vals, self._indices, self._indptr), shape=(self.k, self.n_params))

    def jac_dense(self, x):
        return self.jac_sparse(x).toarray()


def _rho_irls(loss: str):
    """scipy ``least_squares`` loss callable for a robust ``loss``: scipy's rho(z) and rho'(z)
    with rho''(z) set to 0, i.e. the Gauss-Newton model of each iteration is the IRLS one
    (Jacobian rows and residuals scaled by sqrt(rho')). The cost, hence the minimiser, is
    unchanged. scipy's string losses use the Triggs curvature correction rho' + 2 z rho'',
    which is 0 (huber) or negative (cauchy, arctan) for z > 1 and is then clamped to eps:
    the outliers' Jacobian rows vanish while their scaled residuals explode, the LSMR
    subproblem stops early and the trust region shrinks. On LIAS (9000 points, huber) the
    joint solve then stalled after 23 evaluations at first-order optimality 4.6e5 (fast) or
    crawled for 778 (mid). Ceres (internal/ceres/corrector.cc) does the same: plain
    sqrt(rho') scaling whenever rho'' <= 0, which holds for all of these losses."""

    def fn(z):
        rho = np.empty((3, z.size))
        if loss == "huber":
            inl = z <= 1.0
            sz = np.sqrt(np.maximum(z, 1e-300))
            rho[0] = np.where(inl, z, 2.0 * sz - 1.0)
            rho[1] = np.where(inl, 1.0, 1.0 / sz)
        elif loss == "soft_l1":
            t = np.sqrt(1.0 + z)
            rho[0] = 2.0 * (t - 1.0)
            rho[1] = 1.0 / t
        elif loss == "cauchy":
            rho[0] = np.log1p(z)
            rho[1] = 1.0 / (1.0 + z)
        elif loss == "arctan":
            rho[0] = np.arctan(z)
            rho[1] = 1.0 / (1.0 + z * z)
        else:
            raise SelfLocError(f"self-localization: no robust form for loss {loss!r}")
        rho[2] = 0.0
        return rho

    return fn


def _solve(model: _Model, x0: np.ndarray, opt: Options, dense: bool | None = None) -> tuple[np.ndarray, Any, list[float], str]:
    method = opt.method
    entries = model.k * model.n_params
    if method == "auto":
        method = "lm" if (opt.loss == "linear" and entries <= DENSE_LM_MAX_ENTRIES and model.k >= model.n_params) else "trf"
    if method == "lm" and model.k < model.n_params:
        method = "trf"   # MINPACK lm needs at least as many residuals as parameters
    hist: list[float] = []
    kw = dict(ftol=opt.ftol, xtol=opt.xtol, gtol=opt.gtol, max_nfev=opt.max_nfev)
    if method == "lm":
        best = [math.inf]

        def fun(x):
            r = model.fun(x)
            c = 0.5 * float(r @ r)
            if c < best[0]:
                best[0] = c
                hist.append(c)
            return r

        res = least_squares(fun, x0, jac=lambda x: model.jac_dense(x), method="lm", x_scale="jac", **kw)
    else:
        use_dense = bool(dense)
        cb = lambda intermediate_result: hist.append(float(intermediate_result.cost))
        loss = opt.loss if opt.loss == "linear" else _rho_irls(opt.loss)
        if use_dense:
            res = least_squares(model.fun, x0, jac=model.jac_dense, method="trf", tr_solver="exact",
                                loss=loss, f_scale=opt.f_scale, x_scale="jac", callback=cb, **kw)
        else:
            res = least_squares(model.fun, x0, jac=model.jac_sparse, method="trf", tr_solver="lsmr",
                                loss=loss, f_scale=opt.f_scale, x_scale="jac", callback=cb, **kw)
        if not hist or hist[-1] != float(res.cost):
            hist.append(float(res.cost))
    return res.x, res, hist, method


# -------------------------------------------------------------------- initialisation
def _range_matrix(prob: Problem, horizontal: bool = True) -> np.ndarray:
    """(m, n) matrix of ranges (NaN = missing); horizontal part in the known-heights case."""
    M = np.full((prob.n_points, prob.n_anchors), np.nan)
    d = prob.d
    if horizontal and prob.heights:
        d = np.sqrt(np.maximum(d * d - prob.dz ** 2, 0.0))
    M[prob.point_idx, prob.anchor_idx] = d
    return M


def select_spread_points(R: np.ndarray, count: int, rng: np.random.Generator | None = None) -> np.ndarray:
    """Farthest-point sampling of rows of the range matrix R (m, n), distance proxy
    max_i |R[a, i] - R[b, i]| over anchors seen by both (a lower bound on |p_a - p_b|).
    Prefers rows with the most ranges; returns sorted row indices."""
    m = R.shape[0]
    if count >= m:
        return np.arange(m)
    nvalid = np.sum(np.isfinite(R), axis=1)
    cand = np.flatnonzero(nvalid == nvalid.max())
    if len(cand) < count:
        cand = np.flatnonzero(nvalid >= np.sort(nvalid)[::-1][min(count * 4, m) - 1])
    Rc = R[cand]
    first = int(np.argmax(np.nansum(Rc, axis=1)))
    chosen = [first]
    dmin = np.full(len(cand), np.inf)
    for _ in range(count - 1):
        diff = np.abs(Rc - Rc[chosen[-1]])
        dist = np.where(np.all(np.isnan(diff), axis=1), 0.0, np.nanmax(np.where(np.isnan(diff), -np.inf, diff), axis=1))
        dmin = np.minimum(dmin, dist)
        dmin[chosen] = -1.0
        chosen.append(int(np.argmax(dmin)))
    return np.sort(cand[np.array(chosen)])


def complete_distances(R: np.ndarray) -> np.ndarray:
    """Full (n+m) x (n+m) distance matrix (anchors first) from the (m, n) anchor-point
    ranges R; missing blocks/entries from the midpoint of the triangle bounds."""
    m, n = R.shape
    N = n + m
    Dm = np.zeros((N, N))
    Rf = R.copy()

    def bounds(A):  # A (p, q): bounds on distances between columns through rows
        lo = np.nanmax(np.abs(A[:, :, None] - A[:, None, :]), axis=0)
        hi = np.nanmin(A[:, :, None] + A[:, None, :], axis=0)
        return lo, hi

    with np.errstate(all="ignore"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            lo, hi = bounds(Rf)                 # anchor-anchor through points
            AA = 0.5 * (lo + hi)
            lo, hi = bounds(Rf.T)               # point-point through anchors
            PP = 0.5 * (lo + hi)
    fallback = np.nanmax(R) if np.isfinite(R).any() else 1.0
    AA = np.where(np.isfinite(AA), AA, fallback)
    PP = np.where(np.isfinite(PP), PP, fallback)
    # missing anchor-point entries: midpoint of bounds through the other anchors
    miss = ~np.isfinite(Rf)
    if miss.any():
        for j, i in zip(*np.nonzero(miss)):
            others = np.isfinite(R[j])
            if others.any():
                lo = np.max(np.abs(R[j, others] - AA[i, others]))
                hi = np.min(R[j, others] + AA[i, others])
                Rf[j, i] = 0.5 * (lo + hi)
            else:
                Rf[j, i] = fallback
    Dm[:n, :n] = AA
    Dm[n:, n:] = PP
    Dm[:n, n:] = Rf.T
    Dm[n:, :n] = Rf
    np.fill_diagonal(Dm, 0.0)
    return Dm


def classical_mds(Dm: np.ndarray, dim: int) -> np.ndarray:
    """Torgerson MDS: X = V_d sqrt(L_d) from the double-centred -1/2 J D^2 J."""
    N = Dm.shape[0]
    J = np.eye(N) - 1.0 / N
    B = -0.5 * J @ (Dm ** 2) @ J
    w, V = np.linalg.eigh(B)
    idx = np.argsort(w)[::-1][:dim]
    return V[:, idx] * np.sqrt(np.maximum(w[idx], 1e-12))


def trilaterate(anchors: np.ndarray, R: np.ndarray, dz: np.ndarray | None = None, iters: int = 10) -> np.ndarray:
    """Positions (m, D) of points from known anchors (n, D) and ranges R (m, n) (NaN missing):
    linear LS in (p, |p|^2) (needs >= D + 1 ranges), then Gauss-Newton; vectorised over points.
    ``dz`` (m, n): known vertical offsets (horizontal model)."""
    m, n = R.shape
    D = anchors.shape[1]
    ok = np.isfinite(R)
    dz2 = np.zeros_like(R) if dz is None else dz ** 2
    h2 = np.where(ok, np.maximum(np.nan_to_num(R) ** 2 - dz2, 0.0), 0.0)
    w = ok.astype(float)
    # -2 a_i^T p + s = h_i^2 - |a_i|^2 with s = |p|^2
    A = np.concatenate([-2 * anchors, np.ones((n, 1))], axis=1)          # (n, D+1)
    b = h2 - np.sum(anchors ** 2, axis=1)[None, :]                       # (m, n)
    AtA = np.einsum("mn,ni,nj->mij", w, A, A) + 1e-9 * np.eye(D + 1)
    Atb = np.einsum("mn,ni,mn->mi", w, A, b)
    sol = np.linalg.solve(AtA, Atb[..., None])[..., 0]
    P = sol[:, :D]
    bad = ~np.all(np.isfinite(P), axis=1)
    P[bad] = anchors.mean(0)
    for _ in range(iters):
        diff = P[:, None, :] - anchors[None, :, :]                       # (m, n, D)
        rho = np.sqrt(np.sum(diff ** 2, axis=2) + dz2)
        r = np.where(ok, rho - np.nan_to_num(R), 0.0)
        Jm = diff / np.maximum(rho, 1e-9)[..., None] * w[..., None]
        H = np.einsum("mni,mnj->mij", Jm, Jm) + 1e-9 * np.eye(D)
        g = np.einsum("mni,mn->mi", Jm, r)
        step = np.linalg.solve(H, g[..., None])[..., 0]
        P = P - step
        if np.max(np.abs(step)) < 1e-10:
            break
    return P


# ------------------------------------------------------------------------- gauge
def _gauge_anchors(prob: Problem) -> list[int]:
    """Anchors that fix the gauge: the most-ranged anchor, then the most-ranged others."""
    cnt = np.bincount(prob.anchor_idx, minlength=prob.n_anchors)
    return [int(i) for i in np.argsort(-cnt, kind="stable")[: (3 if prob.dim == 3 else 2)]]


def canonical_frame(X: np.ndarray, g: list[int], dim: int, heights: bool) -> tuple[np.ndarray, np.ndarray]:
    """Rigidly move X so that X[g0] = 0, X[g1] on +x, (3D) X[g2] in the x-y plane with y > 0.
    Returns (X_canonical, pinned mask)."""
    X = X - X[g[0]]
    N, D = X.shape
    e1 = X[g[1]] / max(np.linalg.norm(X[g[1]]), 1e-12)
    if D == 2:
        R = np.array([[e1[0], e1[1]], [-e1[1], e1[0]]])
    else:
        v = X[g[2]] - (X[g[2]] @ e1) * e1
        e2 = v / max(np.linalg.norm(v), 1e-12)
        R = np.stack([e1, e2, np.cross(e1, e2)])
    X = X @ R.T
    pinned = np.zeros((N, D), bool)
    pinned[g[0], :] = True
    pinned[g[1], 1:] = True
    if D == 3:
        pinned[g[2], 2] = True
    return X, pinned


# ------------------------------------------------------------------------ checks
def check_problem(prob: Problem, min_ranges: int | None = None) -> tuple[np.ndarray, list[str]]:
    """Points usable (>= min_ranges ranges) and the count check (thesis Eq. 6.9).
    Raises SelfLocError with the reason when the problem is under-determined."""
    D, n = prob.dim, prob.n_anchors
    mr = (D + 1) if min_ranges is None else int(min_ranges)
    notes = []
    cnt_p = np.bincount(prob.point_idx, minlength=prob.n_points)
    used = cnt_p >= mr
    if (~used).any():
        notes.append(f"{int((~used).sum())} of {prob.n_points} tag points have fewer than {mr} ranges: left out")
    rows = used[prob.point_idx]
    k = int(rows.sum())
    m = int(used.sum())
    if n < D + 1:
        raise SelfLocError(f"self-localization needs at least {D + 1} anchors in {D}D, got {n}")
    M = D * n + D * m - k
    if M > 0:
        raise SelfLocError(
            f"self-localization is under-determined: M(n,m) = {D}n + {D}m - k = {D}*{n} + {D}*{m} - {k} = {M} > 0 "
            f"(thesis Eq. 6.9; n anchors, m tag points with >= {mr} ranges, k ranges); "
            f"more tag points are needed (complete {D}D data: m >= {math.ceil(D * n / (n - D)) if n > D else 'inf'})")
    cnt_a = np.bincount(prob.anchor_idx[rows], minlength=n)
    if np.any(cnt_a < D + 1):
        i = int(np.argmin(cnt_a))
        raise SelfLocError(f"self-localization: anchor #{i} has only {int(cnt_a[i])} ranges to usable tag points "
                           f"(needs >= {D + 1})")
    return used, notes


# ------------------------------------------------------------------------ solver
def solve_local(prob: Problem, opt: Options | None = None, X_init: np.ndarray | None = None,
                _phase: str = "full") -> tuple[np.ndarray, dict]:
    """Solve the joint problem in the canonical local frame. Returns (X (n+m, D), info)."""
    opt = opt or Options()
    g = _gauge_anchors(prob)
    Xc, pinned = canonical_frame(X_init, g, prob.dim, prob.heights)
    model = _Model(prob, pinned, Xc, "none" if _phase == "subset" else opt.bias)
    x, res, hist, method = _solve(model, model.pack(Xc), opt)
    ba, bg = model.biases(x)
    return model.unpack(x), {"cost": float(res.cost), "history": hist, "nfev": int(res.nfev), "method": method,
                             "status": int(res.status), "n_params": model.n_params, "bias": (ba, bg),
                             "bias_vec": x[model.n_coord:]}


def initialise(prob: Problem, opt: Options) -> tuple[np.ndarray, dict]:
    """Initial anchors (n, D) from a spread subset: MDS + multi-start LM (see module doc)."""
    rng = np.random.default_rng(opt.seed)
    R = _range_matrix(prob)                       # horizontal ranges (known heights) for MDS
    R_raw = _range_matrix(prob, horizontal=False)  # measured ranges for trilateration
    if opt.stride:
        sub = np.arange(0, prob.n_points, int(opt.stride))
    else:
        sub = select_spread_points(R, max(opt.init_points, prob.dim + 2))
    mask = np.zeros(prob.n_points, bool)
    mask[sub] = True
    sprob, keep = prob.subset(mask)
    # starts are capped at 200 evaluations: from a good start LM converges in a few tens
    sopt = Options(**{**opt.__dict__, "method": "trf" if opt.loss != "linear" else "auto",
                      "max_nfev": opt.max_nfev or 200})
    n = prob.n_anchors
    starts = []
    Dm = complete_distances(R[keep])
    X_mds = classical_mds(Dm, prob.dim)
    starts.append(("mds", X_mds))
    scale = float(np.nanmax(R)) if np.isfinite(R).any() else 1.0
    dzs = None if not prob.heights else _dz_matrix(sprob)
    for s in range(opt.n_starts):
        # random anchors, then alternating trilateration (points from anchors, anchors from
        # points): each half-step is solved globally, which pulls the start into a good basin
        A = rng.uniform(-scale, scale, size=(n, prob.dim))
        for _ in range(3):
            P = trilaterate(A, R_raw[keep], dzs)
            A = trilaterate(P, R_raw[keep].T, None if dzs is None else dzs.T)
        P = trilaterate(A, R_raw[keep], dzs)
        starts.append((f"random{s}", np.concatenate([A, P], axis=0)))
    best = None
    tried = []
    # a start whose cost is what the noise explains (reduced chi-square <= 2 with the whitened
    # residuals) is taken without trying the remaining starts
    dof = max(len(sprob.d) - (prob.dim * (n + sprob.n_points) - (6 if prob.dim == 3 else 3)), 1)
    good_enough = float(dof) if prob.sigma_given else -1.0   # cost = 0.5 chi2 -> chi2 / dof <= 2
    for name, X0 in starts:
        try:
            X, info = solve_local(sprob, sopt, X0, _phase="subset")
        except (np.linalg.LinAlgError, ValueError):
            continue
        tried.append((name, info["cost"]))
        if best is None or info["cost"] < best[1]["cost"] - 1e-12:
            best = (name, info, X)
        if best[1]["cost"] <= good_enough:
            break
    if best is None:
        raise SelfLocError("self-localization: the initialisation failed from every start")
    name, info, X = best
    return X[:n], {"start": name, "subset_points": int(len(keep)), "subset_cost": info["cost"],
                   "history": info["history"], "starts": tried}


def _dz_matrix(prob: Problem) -> np.ndarray:
    return np.asarray(prob.anchor_z, float)[None, :] - np.asarray(prob.point_z, float)[:, None]


def solve(prob: Problem, opt: Options | None = None, known: dict[int, np.ndarray] | None = None,
          X_init: np.ndarray | None = None) -> Solution:
    """Self-localization: anchors and points from ranges only, then into the global frame.

    ``known``: {anchor index: position (D,)} of anchors with known positions (for the
    transform; >= D + 1 of them, else the solution stays in the local frame).
    ``X_init``: optional (n + m, D) start (skips the initialisation).
    """
    opt = opt or Options()
    opt.validate()
    t0 = time.perf_counter()
    used, notes = check_problem(prob, opt.min_ranges)
    uprob, keep = prob.subset(used)
    R = _range_matrix(uprob, horizontal=False)
    hist: dict[str, list[float]] = {}
    info: dict[str, Any] = {}
    if X_init is None:
        A0, iinfo = initialise(uprob, opt)
        hist["subset"] = iinfo.pop("history")
        info["init"] = iinfo
        P0 = trilaterate(A0, R, _dz_matrix(uprob) if uprob.heights else None)
        X0 = np.concatenate([A0, P0], axis=0)
    else:
        X0 = np.asarray(X_init, float)
        X0 = np.concatenate([X0[: prob.n_anchors], X0[prob.n_anchors:][keep]], axis=0)
    t1 = time.perf_counter()
    X, finfo = solve_local(uprob, opt, X0)
    t2 = time.perf_counter()
    hist["full"] = finfo["history"]
    n = prob.n_anchors
    warnings_: list[str] = list(notes)
    alignment = None
    frame = "local"
    A_local = X[:n].copy()
    cost, nfev, method = finfo["cost"], finfo["nfev"], finfo["method"]
    if known and len(known) >= prob.dim + 1:
        ids = sorted(known)
        dst = np.array([np.asarray(known[i], float)[: prob.dim] for i in ids])
        alignment = align_resolving_mirror(X[ids], dst, with_scale=opt.transform == "similarity")
        if alignment.ambiguity > 0.5:
            warnings_.append(f"mirror ambiguity: residual {alignment.rms:.3g} m vs mirror {alignment.rms_other:.3g} m "
                             "(known anchors nearly collinear?)")
        X = alignment.transform.apply(X)
        frame = "global"
        if opt.known == "fix":
            pinned = np.zeros_like(X, dtype=bool)
            pinned[ids] = True
            Xf = X.copy()
            Xf[ids] = dst
            model = _Model(uprob, pinned, Xf, opt.bias, finfo["bias_vec"])
            x, res, h, method = _solve(model, model.pack(Xf), opt)
            X = model.unpack(x)
            finfo["bias"] = model.biases(x)
            hist["fixed"] = h
            cost, nfev = float(res.cost), nfev + int(res.nfev)
    elif known:
        warnings_.append(f"only {len(known)} known anchors: need {prob.dim + 1} for the transform; result in local frame")
    t3 = time.perf_counter()
    pts = np.full((prob.n_points, prob.dim), np.nan)
    pts[keep] = X[n:]
    res_m = np.full(len(prob.d), np.nan)
    rows = used[prob.point_idx]
    diff = X[uprob.anchor_idx] - X[n + uprob.point_idx]
    ba, bg = finfo["bias"]
    rb = ba[uprob.anchor_idx] + (bg[np.asarray(uprob.point_group, np.int64)[uprob.point_idx]]
                                 if uprob.point_group is not None and len(bg) > 1 else 0.0)
    res_m[rows] = np.sqrt(np.sum(diff ** 2, axis=1) + uprob.dz ** 2) + rb - uprob.d
    info.update(anchor_bias=ba, group_bias=bg, n_params=finfo["n_params"], n_ranges=int(rows.sum()), n_points_used=int(used.sum()),
                status=finfo["status"])
    return Solution(anchors=X[:n], points=pts, point_used=used, residuals=res_m, cost=cost, cost_history=hist,
                    nfev=nfev, method=method, frame=frame, alignment=alignment, anchors_local=A_local,
                    warnings=warnings_, timings={"init_s": t1 - t0, "solve_s": t2 - t1, "align_s": t3 - t2},
                    info=info)


# --------------------------------------------------------------------- theory (CRB)
def crb_fixed(prob: Problem, X_true: np.ndarray, fixed: list[int]) -> np.ndarray:
    """Cramér-Rao bound of the joint problem with anchors ``fixed`` known (no gauge left):
    covariance (J^T J)^-1 of the free coordinates (whitened residuals, J at the truth),
    returned as an (n + m, D, D) array of per-node marginal blocks (zeros for fixed anchors)."""
    pinned = np.zeros_like(X_true, dtype=bool)
    pinned[fixed] = True
    model = _Model(prob, pinned, X_true)
    J = model.jac_dense(model.pack(X_true))
    C = np.linalg.inv(J.T @ J)
    col = np.full(X_true.shape, -1)
    col[model.free] = np.arange(model.n_params)
    out = np.zeros((X_true.shape[0], X_true.shape[1], X_true.shape[1]))
    for a in range(X_true.shape[0]):
        if model.free[a].all():
            c = col[a]
            out[a] = C[np.ix_(c, c)]
    return out


# ---------------------------------------------------------------- estimator API adapter
from uwbloc.core.estimators import api as _api  # noqa: E402

PARAM_KEYS = ("method", "robust", "f_scale", "min_ranges", "init_points", "stride", "n_starts", "seed",
              "transform", "known", "known_anchors", "max_nfev", "max_points", "bias")
# keys the localize stage passes to every algorithm (filter defaults): not ours, ignored
_FOREIGN_KEYS = ("accel_sigma", "q_factor", "r_factor", "motion_model", "gate_prob", "loss", "loss_c", "irls_iters",
                 "gate_reset", "init_vel_sigma", "lever_arms")


def _robust_weight(r_whitened: np.ndarray, loss: str, f_scale: float) -> np.ndarray:
    """IRLS weight rho'(z), z = (r / f_scale)^2, of scipy's loss functions (1 = full weight)."""
    z = (r_whitened / f_scale) ** 2
    if loss == "linear":
        return np.ones_like(z)
    if loss == "huber":
        return np.where(z <= 1, 1.0, 1.0 / np.sqrt(np.maximum(z, 1e-300)))
    if loss == "soft_l1":
        return 1.0 / np.sqrt(1.0 + z)
    if loss == "cauchy":
        return 1.0 / (1.0 + z)
    return 1.0 / (1.0 + z * z)   # arctan


def options_from_params(params: dict) -> tuple[Options, list[str] | None, int | None]:
    """Validate ``[localize.selfloc]`` parameters; raises ValueError naming the bad key."""
    unknown = sorted(set(params) - set(PARAM_KEYS) - set(_FOREIGN_KEYS))
    if unknown:
        raise ValueError(f"selfloc: unknown parameter {unknown[0]!r}; known: {', '.join(PARAM_KEYS)}")
    o = Options()

    def num(k, typ, lo):
        v = params[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (typ is int and not isinstance(v, int)) or v < lo:
            raise ValueError(f"selfloc: {k} = {v!r}, expected {'an integer' if typ is int else 'a number'} >= {lo}")
        return typ(v)

    if "method" in params:
        o.method = str(params["method"])
    if "robust" in params:
        o.loss = str(params["robust"])
        if o.loss not in LOSSES:
            raise ValueError(f"selfloc: robust = {o.loss!r}, expected one of {', '.join(LOSSES)}")
    for k, typ, lo in (("f_scale", float, 1e-9), ("min_ranges", int, 2), ("init_points", int, 3), ("stride", int, 1),
                       ("n_starts", int, 0), ("seed", int, 0), ("max_nfev", int, 1)):
        if k in params:
            setattr(o, k, num(k, typ, lo))
    if "transform" in params:
        o.transform = str(params["transform"])
    if "known" in params:
        o.known = str(params["known"])
    if "bias" in params:
        o.bias = str(params["bias"])
    if o.method == "lm" and o.loss != "linear":
        raise ValueError("selfloc: method 'lm' supports only robust = 'linear' (use method 'trf' or 'auto')")
    try:
        o.validate()
    except SelfLocError as e:
        raise ValueError(str(e)) from None
    ka = params.get("known_anchors")
    if ka is not None and (not isinstance(ka, list) or not all(isinstance(x, str) for x in ka)):
        raise ValueError(f"selfloc: known_anchors = {ka!r}, expected a list of anchor ids")
    mp = num("max_points", int, 1) if "max_points" in params else None
    return o, ka, mp


def estimate_multi(inps: list, params: dict) -> list:
    """Self-localization over every tag at once (shared anchors): one result per tag."""
    opt, known_ids, max_points = options_from_params(dict(params))
    inp0 = inps[0]
    N = inp0.n_anchors
    dim = inp0.dimension
    ids = list(inp0.anchor_ids)
    A = np.asarray(inp0.anchors, float)
    heights = dim == 2 and all(x.tag_height is not None for x in inps)
    if heights:
        az = A[:, 2].copy()
        if not np.isfinite(az).any():
            heights = False
        else:
            az[~np.isfinite(az)] = np.nanmedian(az)
    # long-format ranges over all tags; point = (tag, set)
    ai, pi, dd, ss, pz, owner = [], [], [], [], [], []
    base = 0
    stride_rows = []
    for ti, inp in enumerate(inps):
        n = inp.n_sets
        rows = np.arange(n)
        if max_points and n > max_points:
            rows = np.unique(np.linspace(0, n - 1, max_points).round().astype(np.int64))
        stride_rows.append(rows)
        D = inp.d[rows]
        S = inp.sigma[rows]
        ok = np.isfinite(D) & (D > 0) & np.isfinite(S) & (S > 0)
        k, j = np.nonzero(ok)
        ai.append(j)
        pi.append(base + k)
        dd.append(D[k, j])
        ss.append(S[k, j])
        pz.append(np.full(len(rows), inp.tag_height if heights else 0.0))
        owner.append(np.full(len(rows), ti))
        base += len(rows)
    prob = Problem(N, base, np.concatenate(ai), np.concatenate(pi), np.concatenate(dd), dim, np.concatenate(ss),
                   az if heights else None, np.concatenate(pz) if heights else None)
    if known_ids is None:
        kn = [j for j in range(N) if inp0.anchor_known[j] and np.all(np.isfinite(A[j, :dim]))]
    else:
        missing = [a for a in known_ids if a not in ids]
        if missing:
            raise ValueError(f"selfloc: known_anchors names {missing[0]!r}, not an anchor (anchors: {', '.join(ids)})")
        kn = [ids.index(a) for a in known_ids]
        bad = [ids[j] for j in kn if not np.all(np.isfinite(A[j, :dim]))]
        if bad:
            raise ValueError(f"selfloc: known anchor {bad[0]!r} has no position in [[anchors]]")
    if len(kn) < dim + 1:
        raise ValueError(f"selfloc: needs >= {dim + 1} anchors with known positions for the global frame, "
                         f"got {len(kn)} ({', '.join(ids[j] for j in kn) or 'none'})")
    try:  # (no wall time in the result: artifacts must be the same bytes on every run)
        sol = solve(prob, opt, known={j: A[j, :dim] for j in kn})
    except SelfLocError as e:
        raise ValueError(str(e)) from None
    # anchors (N, 3) and their errors against the configured positions (Table 7.1)
    anchors_est = np.full((N, 3), np.nan)
    anchors_est[:, :dim] = sol.anchors
    if dim == 2:
        anchors_est[:, 2] = az if heights else A[:, 2]
    err = {}
    for j, a in enumerate(ids):
        if np.all(np.isfinite(A[j, :dim])):
            err[a] = float(np.linalg.norm(sol.anchors[j] - A[j, :dim]))
    unknown_err = [err[ids[j]] for j in range(N) if j not in kn and ids[j] in err]
    extras: dict[str, Any] = {
        "selfloc_cost": sol.cost, "selfloc_nfev": sol.nfev, "selfloc_method": sol.method,
        "selfloc_points": int(sol.info["n_points_used"]),
        "selfloc_ranges": int(sol.info["n_ranges"]), "selfloc_known_anchors": ",".join(ids[j] for j in kn),
        "selfloc_mirrored": bool(sol.alignment.mirrored), "selfloc_align_rms_m": sol.alignment.rms,
        "selfloc_mirror_rms_m": sol.alignment.rms_other, "selfloc_init_start": sol.info["init"]["start"],
        "selfloc_residual_rms_m": float(np.sqrt(np.nanmean(sol.residuals ** 2))),
        "selfloc_unknown_anchor_err_max_m": max(unknown_err) if unknown_err else None,
        "selfloc_unknown_anchor_err_rms_m": float(np.sqrt(np.mean(np.square(unknown_err)))) if unknown_err else None,
        "selfloc_warnings": "; ".join(sol.warnings),
        # cost per accepted iterate, per phase (the summary keeps only scalars and strings)
        "selfloc_cost_history": ";".join(f"{ph}:" + ",".join(f"{c:.6g}" for c in sol.cost_history.get(ph, []))
                                         for ph in ("subset", "full", "fixed") if sol.cost_history.get(ph)),
    }
    for a, e in err.items():
        extras[f"anchor_err_{a}_m"] = e
    # per-point conditional covariance (given the anchors): inverse of the point's information block
    X = sol.points
    n_pts = prob.n_points
    out = []
    w_all = np.full(len(prob.d), np.nan)
    rwhite = sol.residuals / prob.sigma
    ok_r = np.isfinite(rwhite)
    w_all[ok_r] = _robust_weight(rwhite[ok_r], opt.loss, opt.f_scale)
    Info = np.zeros((n_pts, dim, dim))
    okp = ok_r & sol.point_used[prob.point_idx]
    diff = sol.anchors[prob.anchor_idx[okp]] - X[prob.point_idx[okp]]
    rho = np.sqrt(np.sum(diff ** 2, axis=1) + prob.dz[okp] ** 2)
    u = diff / rho[:, None] / prob.sigma[okp][:, None]
    np.add.at(Info, prob.point_idx[okp], u[:, :, None] * u[:, None, :] * w_all[okp][:, None, None])
    base = 0
    for ti, inp in enumerate(inps):
        rows = stride_rows[ti]
        sel = np.arange(base, base + len(rows))
        base += len(rows)
        usedp = sol.point_used[sel]
        m = int(usedp.sum())
        res = _api.empty_result("selfloc", inp, m)
        pts_i = sel[usedp]
        res.t = np.asarray(inp.t_set, float)[rows[usedp]]
        res.set_row = rows[usedp].astype(np.int64)
        res.pos[:, :dim] = X[pts_i]
        if dim == 2:
            res.pos[:, 2] = inp.tag_height if heights else 0.0
        with np.errstate(all="ignore"):
            C = np.linalg.pinv(Info[pts_i])
        res.cov_pos[:, :dim, :dim] = C
        n_, N_ = inp.d.shape
        status = np.where(np.isfinite(inp.d) & (inp.d > 0), _api.NOT_PROCESSED, _api.MISSING).astype(np.int8)
        innov = np.full((n_, N_), np.nan)
        weight = np.full((n_, N_), np.nan)
        rr = np.isin(prob.point_idx, pts_i)
        loc = np.searchsorted(sel, prob.point_idx[rr])
        set_rows = rows[loc]
        cols = prob.anchor_idx[rr]
        wv = w_all[rr]
        status[set_rows, cols] = np.where(wv < 0.5, _api.DOWNWEIGHTED, _api.USED)
        innov[set_rows, cols] = -sol.residuals[rr]
        weight[set_rows, cols] = wv
        res.status, res.innovation = status, innov
        res.weight = weight if opt.loss != "linear" else None
        nis = np.zeros(n_pts)
        np.add.at(nis, prob.point_idx[rr], (rwhite[rr] ** 2) * w_all[rr])
        cnt = np.bincount(prob.point_idx[rr], minlength=n_pts)
        rej = np.bincount(prob.point_idx[rr], weights=(wv < 0.5).astype(float), minlength=n_pts)
        res.nis = nis[pts_i]
        res.nis_dof = cnt[pts_i].astype(np.int64)
        res.n_used = (cnt[pts_i] - rej[pts_i]).astype(np.int64)
        res.n_rejected = rej[pts_i].astype(np.int64)
        res.anchors_est = anchors_est.copy()
        res.cost_history = sol.history()
        res.params = {**{k: v for k, v in opt.__dict__.items()}, "known_anchors": [ids[j] for j in kn],
                      "heights": heights, "max_points": max_points}
        res.extras = dict(extras)
        out.append(res)
    return out


@_api.register_algorithm("selfloc", "calibration-free self-localization: anchors and tag points jointly "
                                    "(LM / sparse trust region), then into the global frame from >= 3 known anchors",
                             multi_tag=True, params=(), bound=None, raw_ranges=True)
def estimate(inp, params: dict):
    """One tag's input -> its result; a list of inputs (all tags, shared anchors) -> list of results."""
    if isinstance(inp, (list, tuple)):
        return estimate_multi(list(inp), params)
    return estimate_multi([inp], params)[0]

