"""Anchor self-survey: anchor positions from anchor-to-anchor ranges (pure numpy/scipy).

Many UWB systems range between the anchors too, so the anchors can survey themselves.
:func:`survey` estimates the planar anchor positions from such ranges (several per pair,
some garbage) with 0, 1, 2 or more anchors known; :func:`crb` is the Cramer-Rao bound of
the same problem, so an estimate can be checked against theory.

Frame convention (the distances fix the anchors only up to a rigid motion and a mirror
image, so the known anchors, and where they do not suffice this convention, fix the frame):

- 0 known: the ``origin`` anchor is at (0, 0), the ``axis`` anchor on the +x axis
  (y = 0, x > 0), the ``side`` anchor at y > 0. Defaults: the first three anchors in the
  order given. Free parameters: x of ``axis``, x and y of every other anchor.
- 1 known: the known anchor keeps its position, the ``axis`` anchor lies on the line
  through it parallel to +x (y = y_known, x > x_known), the ``side`` anchor at y > y_known.
- 2 known: both keep their positions; the ``side`` anchor lies to the left of the directed
  line from the first known anchor to the second (the mirror image fits the ranges as
  well: give ``side_left=False`` for the other one), or, when rough positions of the other
  anchors are given (``guess``), the one of the two mirror images closer to them.
- 3 or more known (not collinear): nothing else is needed.

Model: ``d = ||p_i - p_j|| + e`` (planar; with anchor heights ``z`` the 3D distance with
the heights fixed), ``e ~ N(0, sigma^2)``. Solution: classical multidimensional scaling of
the pairwise median distances (missing pairs by shortest paths) for the start, brought into
the frame; a Huber-loss least-squares fit (scipy ``least_squares``, ``f_scale`` = 2 sigma)
robust to garbage rows; then rows beyond ``reject_k`` standard deviations are rejected and
the fit is repeated with the plain squared loss on the rest (as efficient as least squares
on clean data: it reaches the bound, tests/test_anchor_survey.py). Every input row is
accounted for: used, or rejected with its residual.

Why by hand: no maintained library solves anchor self-calibration with this frame
convention, robust loss and bound; scipy does the optimisation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class SurveyResult:
    ids: list[str]
    positions: np.ndarray        # (N, 2) m, in the frame of the convention / the known anchors
    cov: np.ndarray              # (N, 2, 2) m^2: each anchor's position covariance (0 for fixed coordinates)
    known: np.ndarray            # (N,) bool
    used: np.ndarray             # (R,) bool: row used in the final fit
    residual_m: np.ndarray       # (R,) m: range minus the fitted distance
    sigma_m: float               # the range sigma used (given, or estimated from the inliers)
    frame: str                   # the convention that fixed the frame
    cost: float
    n_iterations: int
    extras: dict = field(default_factory=dict)


def _params_layout(n: int, known: np.ndarray, origin: int, axis: int) -> tuple[list[tuple[int, int]], str]:
    """Which (anchor, coordinate) are free parameters, and the name of the convention."""
    nk = int(known.sum())
    free = []
    for k in range(n):
        if known[k]:
            continue
        if nk == 0 and k == origin:
            continue
        if nk <= 1 and k == axis:
            free.append((k, 0))  # on the axis: x only
            continue
        free += [(k, 0), (k, 1)]
    name = {0: "origin-axis-side", 1: "known-axis-side", 2: "two-known-side"}.get(nk, "known")
    return free, name


def _assemble(theta: np.ndarray, base: np.ndarray, free: list[tuple[int, int]]) -> np.ndarray:
    P = base.copy()
    for v, (k, c) in zip(theta, free):
        P[k, c] = v
    return P


def _distances(P: np.ndarray, i: np.ndarray, j: np.ndarray, dz2: np.ndarray) -> np.ndarray:
    diff = P[i] - P[j]
    return np.sqrt(np.sum(diff * diff, axis=1) + dz2)


def _jacobian(P: np.ndarray, i: np.ndarray, j: np.ndarray, dz2: np.ndarray, free: list[tuple[int, int]],
              w: np.ndarray) -> np.ndarray:
    diff = P[i] - P[j]
    r = np.sqrt(np.sum(diff * diff, axis=1) + dz2)
    u = diff / np.maximum(r, 1e-12)[:, None]
    J = np.zeros((len(i), len(free)))
    col = {kc: n for n, kc in enumerate(free)}
    for (k, c), n in col.items():
        J[:, n] = np.where(i == k, u[:, c], 0.0) - np.where(j == k, u[:, c], 0.0)
    return J * w[:, None]


def _mds(n: int, i: np.ndarray, j: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Planar start from the pairwise median distances (classical MDS; missing pairs by
    shortest paths through measured ones)."""
    D = np.full((n, n), np.inf)
    np.fill_diagonal(D, 0.0)
    for a in range(n):
        for b in range(a + 1, n):
            m = ((i == a) & (j == b)) | ((i == b) & (j == a))
            if m.any():
                D[a, b] = D[b, a] = float(np.median(d[m]))
    for k in range(n):  # Floyd-Warshall for unmeasured pairs
        D = np.minimum(D, D[:, k:k + 1] + D[k:k + 1, :])
    if not np.all(np.isfinite(D)):
        raise ValueError("the anchor-to-anchor ranges do not connect every anchor")
    J = np.eye(n) - 1.0 / n
    B = -0.5 * J @ (D ** 2) @ J
    vals, vecs = np.linalg.eigh(B)
    top = np.argsort(vals)[::-1][:2]
    return vecs[:, top] * np.sqrt(np.maximum(vals[top], 0.0))


def _to_frame(P: np.ndarray, known_pos: np.ndarray, known: np.ndarray, origin: int, axis: int, side: int,
              side_left: bool) -> np.ndarray:
    """A rigid motion (and mirror) of P that puts it into the convention's frame."""
    nk = int(known.sum())
    if nk >= 2:
        # Procrustes on the known anchors (with reflection allowed), then the side rule for 2
        kk = np.nonzero(known)[0]
        A, B = P[kk], known_pos[kk]
        ca, cb = A.mean(0), B.mean(0)
        U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
        R = U @ Vt
        Q = (P - ca) @ R + cb
        if nk == 2:
            a, b = known_pos[kk[0]], known_pos[kk[1]]
            cross = (b[0] - a[0]) * (Q[side, 1] - a[1]) - (b[1] - a[1]) * (Q[side, 0] - a[0])
            if (cross > 0) != side_left:  # mirror across the line through the two known anchors
                t = (b - a) / np.linalg.norm(b - a)
                rel = Q - a
                Q = a + 2 * np.outer(rel @ t, t) - rel
        return Q
    o = known_pos[np.nonzero(known)[0][0]] if nk == 1 else np.zeros(2)
    anchor0 = np.nonzero(known)[0][0] if nk == 1 else origin
    Q = P - P[anchor0]
    ang = np.arctan2(Q[axis, 1], Q[axis, 0])
    c, s = np.cos(-ang), np.sin(-ang)
    Q = Q @ np.array([[c, s], [-s, c]])
    if Q[side, 1] < 0:
        Q[:, 1] = -Q[:, 1]
    return Q + o


def survey(ids: list[str], i, j, d, sigma: float | None = None, known: dict[str, tuple[float, float]] | None = None,
           heights=None, origin: str | None = None, axis: str | None = None, side: str | None = None,
           side_left: bool = True, guess: dict[str, tuple[float, float]] | None = None, reject_k: float = 4.0,
           max_nfev: int = 200) -> SurveyResult:
    """Planar anchor positions from anchor-to-anchor ranges.

    ``ids`` the anchors; ``i``, ``j`` (R,) indices into ``ids`` of each row's two anchors;
    ``d`` (R,) ranges (m; NaN rows are counted as unused); ``sigma`` the range standard
    deviation (None: estimated robustly from the residuals); ``known`` id -> (x, y) of the
    anchors whose position is known; ``heights`` (N,) anchor heights (m) when the ranges are
    3D (NaN/None = same height); ``origin``/``axis``/``side`` ids for the frame convention
    (module docstring). ``guess``: rough positions of unknown anchors; with 2 known
    anchors they choose between the solution and its mirror image (instead of ``side``).
    """
    from scipy.optimize import least_squares  # lazy: scipy.optimize (~0.6 s), only for this fit

    n = len(ids)
    idx = {a: k for k, a in enumerate(ids)}
    i = np.asarray(i, np.int64)
    j = np.asarray(j, np.int64)
    d = np.asarray(d, float)
    if not (i.shape == j.shape == d.shape):
        raise ValueError("i, j and d need the same length")
    if n < 3:
        raise ValueError("a survey needs at least 3 anchors")
    known = known or {}
    bad = [k for k in known if k not in idx]
    if bad:
        raise ValueError(f"known anchor {bad[0]!r} is not among the anchors {ids}")
    kmask = np.array([a in known for a in ids])
    kpos = np.array([known.get(a, (np.nan, np.nan)) for a in ids], float)
    z = np.zeros(n) if heights is None else np.nan_to_num(np.asarray(heights, float))
    ok_row = np.isfinite(d) & (d > 0) & (i != j) & (i >= 0) & (j >= 0) & (i < n) & (j < n)
    dz2 = (z[np.clip(i, 0, n - 1)] - z[np.clip(j, 0, n - 1)]) ** 2
    unknown_left = [k for k in range(n) if not kmask[k]]
    o = idx[origin] if origin is not None else (unknown_left[0] if unknown_left else 0)
    ax_candidates = [k for k in range(n) if k != o and not kmask[k]]
    ax = idx[axis] if axis is not None else (ax_candidates[0] if ax_candidates else 0)
    sd_candidates = [k for k in range(n) if k not in (o, ax) and not kmask[k]]
    sd = idx[side] if side is not None else (sd_candidates[0] if sd_candidates else 0)
    if int(kmask.sum()) == 1:
        ax_c = [k for k in range(n) if not kmask[k]]
        ax = idx[axis] if axis is not None else ax_c[0]
        sd = idx[side] if side is not None else next(k for k in ax_c if k != ax)
    free, frame = _params_layout(n, kmask, o, ax)

    ii, jj = i[ok_row], j[ok_row]
    # range to the plane: remove the height difference for the start
    dd = np.sqrt(np.maximum(d[ok_row] ** 2 - dz2[ok_row], 1e-6))
    P0 = _to_frame(_mds(n, ii, jj, dd), kpos, kmask, o, ax, sd, side_left)
    mirror_by = None
    if int(kmask.sum()) == 2 and guess:
        g = [(idx[a], np.asarray(v, float)) for a, v in guess.items() if a in idx and not kmask[idx[a]]]
        if g:
            P1 = _to_frame(_mds(n, ii, jj, dd), kpos, kmask, o, ax, sd, not side_left)
            c0 = sum(float(np.sum((P0[k] - v) ** 2)) for k, v in g)
            c1 = sum(float(np.sum((P1[k] - v) ** 2)) for k, v in g)
            if c1 < c0:
                P0 = P1
            mirror_by = "guess"
    base = np.where(kmask[:, None], kpos, 0.0)
    if int(kmask.sum()) == 1:
        base[ax, 1] = kpos[kmask][0, 1]  # the axis anchor: on the line y = y_known
    theta0 = np.array([P0[k, c] for k, c in free])
    s_scale = sigma if sigma is not None else max(0.01 * float(np.median(dd)), 1e-3)

    def fun(th, rows, scale):
        P = _assemble(th, base, free)
        return (_distances(P, ii[rows], jj[rows], dz2[ok_row][rows]) - d[ok_row][rows]) / scale

    def jac(th, rows, scale):
        P = _assemble(th, base, free)
        return _jacobian(P, ii[rows], jj[rows], dz2[ok_row][rows], free, np.full(int(np.sum(rows)), 1.0 / scale))

    allr = np.ones(len(ii), bool)
    r1 = least_squares(fun, theta0, jac=jac, args=(allr, s_scale), loss="huber", f_scale=2.0, max_nfev=max_nfev,
                       method="trf")
    res = fun(r1.x, allr, 1.0)  # residuals in metres
    if sigma is None:
        med = np.median(res)
        sig = float(1.4826 * np.median(np.abs(res - med)))
        sig = max(sig, 1e-6)
    else:
        sig = float(sigma)
    inl = np.abs(res) <= reject_k * sig
    r2 = least_squares(fun, r1.x, jac=jac, args=(inl, sig), loss="linear", max_nfev=max_nfev, method="trf")
    P = _assemble(r2.x, base, free)
    if int(kmask.sum()) <= 1:  # keep the side convention: the mirror image fits the ranges equally
        y0 = kpos[kmask][0, 1] if kmask.any() else 0.0
        if P[sd, 1] < y0:
            P[:, 1] = 2 * y0 - P[:, 1]
            r2.x = np.array([P[k, c] for k, c in free])
    Jf = _jacobian(P, ii[inl], jj[inl], dz2[ok_row][inl], free, np.full(int(inl.sum()), 1.0 / sig))
    cov_t = np.linalg.pinv(Jf.T @ Jf)
    cov = np.zeros((n, 2, 2))
    for a, (ka, ca) in enumerate(free):
        for b, (kb, cb) in enumerate(free):
            if ka == kb:
                cov[ka, ca, cb] = cov_t[a, b]
    used = np.zeros(len(d), bool)
    used[np.nonzero(ok_row)[0][inl]] = True
    resid = np.full(len(d), np.nan)
    resid[ok_row] = _distances(P, ii, jj, dz2[ok_row]) - d[ok_row]
    resid = -resid  # range minus the fitted distance
    return SurveyResult(ids=list(ids), positions=P, cov=cov, known=kmask, used=used, residual_m=resid, sigma_m=sig,
                        frame=frame, cost=float(r2.cost), n_iterations=int(r1.nfev + r2.nfev),
                        extras={"origin": ids[o], "axis": ids[ax], "side": ids[sd], "mirror_by": mirror_by or "side",
                                "rows": int(len(d)), "rows_used": int(used.sum()),
                                "rows_rejected": int(ok_row.sum() - inl.sum()), "rows_invalid": int((~ok_row).sum())})


def to_convention_frame(P: np.ndarray, ids: list[str], known: dict | None = None, origin: str | None = None,
                        axis: str | None = None, side: str | None = None, side_left: bool = True) -> np.ndarray:
    """True positions ``P`` (N, 2) expressed in the survey's frame (for scoring an estimate
    against the truth with 0 or 1 known anchors, where the frame is the convention's)."""
    n = len(ids)
    idx = {a: k for k, a in enumerate(ids)}
    known = known or {}
    kmask = np.array([a in known for a in ids])
    kpos = np.array([known.get(a, (np.nan, np.nan)) for a in ids], float)
    unknown = [k for k in range(n) if not kmask[k]]
    o = idx[origin] if origin is not None else unknown[0]
    if int(kmask.sum()) == 1:
        ax = idx[axis] if axis is not None else unknown[0]
        sd = idx[side] if side is not None else next(k for k in unknown if k != ax)
    else:
        ax = idx[axis] if axis is not None else next(k for k in unknown if k != o)
        sd = idx[side] if side is not None else next(k for k in unknown if k not in (o, ax))
    return _to_frame(np.asarray(P, float), kpos, kmask, o, ax, sd, side_left)


def crb(ids: list[str], P: np.ndarray, i, j, sigma: float, known: dict | None = None, heights=None,
        origin: str | None = None, axis: str | None = None) -> np.ndarray:
    """Cramer-Rao bound (N, 2, 2) of each anchor's position for rows (i, j) with noise
    ``sigma`` at the true positions ``P`` (in the convention's frame), with the same free
    parameters as :func:`survey` (fixed coordinates have zero bound)."""
    n = len(ids)
    idx = {a: k for k, a in enumerate(ids)}
    known = known or {}
    kmask = np.array([a in known for a in ids])
    unknown = [k for k in range(n) if not kmask[k]]
    o = idx[origin] if origin is not None else (unknown[0] if unknown else 0)
    if int(kmask.sum()) == 1:
        ax = idx[axis] if axis is not None else unknown[0]
    else:
        cands = [k for k in unknown if k != o]
        ax = idx[axis] if axis is not None else (cands[0] if cands else 0)
    free, _ = _params_layout(n, kmask, o, ax)
    i = np.asarray(i, np.int64)
    j = np.asarray(j, np.int64)
    z = np.zeros(n) if heights is None else np.nan_to_num(np.asarray(heights, float))
    J = _jacobian(np.asarray(P, float), i, j, (z[i] - z[j]) ** 2, free, np.full(len(i), 1.0 / sigma))
    C = np.linalg.inv(J.T @ J)
    out = np.zeros((n, 2, 2))
    for a, (ka, ca) in enumerate(free):
        for b, (kb, cb) in enumerate(free):
            if ka == kb:
                out[ka, ca, cb] = C[a, b]
    return out
