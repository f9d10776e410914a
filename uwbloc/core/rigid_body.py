"""Rigid-body geometry for multi-tag recordings: orientation conventions, lever arms,
range residuals against motion-capture truth, and a least-squares lever-arm fit.

Pure numpy/scipy (no file I/O). Used by the LIAS importer to establish, from the data,
how the motion-capture quaternion must be read and where the tags sit on the body
(docs/datasets.md has the analysis and the numbers).

Conventions: quaternions are (x, y, z, w), rotating body-frame vectors into the world
frame; yaw is the heading of the body x axis (rad, counter-clockwise from world x).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# the ways a four-component "rotation" column group can be read (see quat_from_components)
CONVENTIONS = ("flipped-yaw", "wxyz", "xyzw")


def quat_from_yaw(yaw: np.ndarray) -> np.ndarray:
    """(n,) yaw (rad) -> (n, 4) quaternion (x, y, z, w) of a pure rotation about world z."""
    yaw = np.asarray(yaw, dtype=float)
    q = np.zeros((yaw.size, 4))
    q[:, 2] = np.sin(yaw / 2)
    q[:, 3] = np.cos(yaw / 2)
    return q


def yaw_from_quat(q: np.ndarray) -> np.ndarray:
    """(n, 4) quaternion (x, y, z, w) -> heading of the rotated body x axis (rad)."""
    x, y, z, w = np.asarray(q, dtype=float).T
    return np.arctan2(2 * (x * y + z * w), 1 - 2 * (y * y + z * z))


def quat_from_components(c: np.ndarray, convention: str) -> np.ndarray:
    """The four raw columns ``c`` (n, 4), in file order, read with ``convention``:

    - ``"wxyz"``: literally (w, x, y, z);  ``"xyzw"``: literally (x, y, z, w);
    - ``"flipped-yaw"``: components 1 and 4 are ~0 (the tracked body frame is z-down), the
      heading is yaw = 2*atan2(c3, c2); returned as the pure-yaw rotation of a z-up body
      frame (the frame in which the lever arms are given, unmirrored).
    """
    c = np.asarray(c, dtype=float)
    if convention == "wxyz":
        q = c[:, [1, 2, 3, 0]]
    elif convention == "xyzw":
        q = c.copy()
    elif convention == "flipped-yaw":
        return quat_from_yaw(2 * np.arctan2(c[:, 2], c[:, 1]))
    else:
        raise ValueError(f"unknown orientation convention {convention!r}; known: {', '.join(CONVENTIONS)}")
    n = np.linalg.norm(q, axis=1, keepdims=True)
    return q / np.where(n > 0, n, 1.0)


def rotation_matrices(q: np.ndarray) -> np.ndarray:
    """(n, 4) unit quaternions (x, y, z, w) -> (n, 3, 3) rotation matrices (body -> world)."""
    x, y, z, w = np.asarray(q, dtype=float).T
    R = np.empty((len(x), 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - z * w)
    R[:, 0, 2] = 2 * (x * z + y * w)
    R[:, 1, 0] = 2 * (x * y + z * w)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - x * w)
    R[:, 2, 0] = 2 * (x * z - y * w)
    R[:, 2, 1] = 2 * (y * z + x * w)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def slerp_quats(t_src: np.ndarray, q_src: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Quaternions at times ``t`` by spherical interpolation of (t_src, q_src); clamped at the ends."""
    t_src = np.asarray(t_src, float)
    q = np.asarray(q_src, float).copy()
    # make consecutive quaternions lie in the same hemisphere
    flip = np.cumsum(np.r_[0, (np.sum(q[1:] * q[:-1], axis=1) < 0).astype(int)]) % 2 == 1
    q[flip] *= -1
    i = np.clip(np.searchsorted(t_src, t) - 1, 0, len(t_src) - 2)
    dt = t_src[i + 1] - t_src[i]
    u = np.clip((t - t_src[i]) / np.where(dt > 0, dt, 1.0), 0.0, 1.0)[:, None]
    a, b = q[i], q[i + 1]
    dot = np.clip(np.sum(a * b, axis=1, keepdims=True), -1.0, 1.0)
    th = np.arccos(dot)
    s = np.sin(th)
    small = s < 1e-9
    wa = np.where(small, 1 - u, np.sin((1 - u) * th) / np.where(small, 1, s))
    wb = np.where(small, u, np.sin(u * th) / np.where(small, 1, s))
    out = wa * a + wb * b
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def tag_positions(pos: np.ndarray, q: np.ndarray, lever: np.ndarray) -> np.ndarray:
    """World positions of a tag at ``lever`` (3,) in the body frame: pos + R(q) @ lever."""
    return np.asarray(pos, float) + rotation_matrices(q) @ np.asarray(lever, float)


@dataclass
class Poses:
    """Body poses at the range times of one recording (n rows) and its ranges.

    ``ranges`` (n, n_anchors, n_tags) in metres, NaN = missing; ``group`` names the
    recording/session (per-link biases are fitted per group).
    """

    pos: np.ndarray      # (n, 3)
    yaw: np.ndarray      # (n,)
    ranges: np.ndarray   # (n, N, T)
    group: str = "run"


def link_residuals(poses: Poses, anchors: np.ndarray, levers: np.ndarray) -> np.ndarray:
    """(n, N, T) measured minus geometric range (3D) for every tag and anchor."""
    q = quat_from_yaw(poses.yaw)
    out = np.full(poses.ranges.shape, np.nan)
    for j in range(poses.ranges.shape[2]):
        tp = tag_positions(poses.pos, q, levers[j])
        d = np.linalg.norm(tp[:, None, :] - anchors[None, :, :], axis=2)
        out[:, :, j] = poses.ranges[:, :, j] - d
    return out


def residual_spread(res: np.ndarray) -> float:
    """Median absolute residual after removing each link's median (robust; per-link bias free)."""
    med = np.nanmedian(res, axis=0, keepdims=True)
    return float(np.nanmedian(np.abs(res - med)))


@dataclass
class LeverFit:
    tag: int
    given: tuple[float, float, float]
    estimate: tuple[float, float, float]
    spread_given: float     # robust residual scale (m) with the given lever arm, biases refitted
    spread_estimate: float  # same with the estimated lever arm
    n: int                  # ranges used

    @property
    def shift_m(self) -> float:
        return float(np.hypot(self.estimate[0] - self.given[0], self.estimate[1] - self.given[1]))

    @property
    def improvement(self) -> float:
        """Relative reduction of the residual scale by the estimate (0.1 = 10 % smaller)."""
        return 1.0 - self.spread_estimate / self.spread_given if self.spread_given > 0 else 0.0


def fit_lever_arms(data: list[Poses], anchors: np.ndarray, levers: np.ndarray, *,
                   f_scale: float = 0.05, max_rows: int = 1500,
                   score_groups: tuple[str, ...] | None = None) -> list[LeverFit]:
    """Least-squares planar lever arm (x, y) per tag, jointly with a constant range bias per
    (group, anchor) link, over every recording in ``data`` (robust soft-L1 loss).

    The lever arm's z stays as given (a planar body's z is not observable from near-planar
    geometry). Each recording is thinned to at most ``max_rows`` rows (evenly spaced).
    Returns, per tag, the given and estimated lever arm and the robust residual scale
    (median |residual|) with each, biases refitted for both so the comparison is fair,
    computed over the recordings of ``score_groups`` (default: all) -- a lever arm is
    only observable where the body rotates, so the comparison belongs on moving data.
    """
    from scipy.optimize import least_squares  # lazy: scipy.optimize (~0.6 s), only for this fit

    groups = sorted({p.group for p in data})
    N = anchors.shape[0]
    thinned = []
    for p in data:
        step = max(1, len(p.yaw) // max_rows)
        thinned.append(Poses(p.pos[::step], p.yaw[::step], p.ranges[::step], p.group))
    fits = []
    for j in range(levers.shape[0]):
        lz = float(levers[j, 2])

        def resid(lx: float, ly: float, b: np.ndarray, only: tuple[str, ...] | None = None) -> np.ndarray:
            out = []
            for p in thinned:
                if only is not None and p.group not in only:
                    continue
                g = groups.index(p.group)
                c, s = np.cos(p.yaw), np.sin(p.yaw)
                tp = p.pos + np.c_[c * lx - s * ly, s * lx + c * ly, np.full(len(c), lz)]
                d = np.linalg.norm(tp[:, None, :] - anchors[None], axis=2)
                r = p.ranges[:, :, j] - d - b[g * N:(g + 1) * N][None, :]
                out.append(r[np.isfinite(r)])
            return np.concatenate(out)

        nb = len(groups) * N
        b0 = np.full(nb, 0.1)
        given = levers[j]
        fg = least_squares(lambda b: resid(given[0], given[1], b), b0, loss="soft_l1", f_scale=f_scale)
        fe = least_squares(lambda p: resid(p[0], p[1], p[2:]), np.r_[given[:2], fg.x],
                           loss="soft_l1", f_scale=f_scale)
        rg = resid(given[0], given[1], fg.x, score_groups)
        re = resid(fe.x[0], fe.x[1], fe.x[2:], score_groups)
        fits.append(LeverFit(j, tuple(map(float, given)), (float(fe.x[0]), float(fe.x[1]), lz),
                             float(np.median(np.abs(rg))), float(np.median(np.abs(re))), int(fe.fun.size)))
    return fits


def estimate_time_offset(t_uwb: np.ndarray, ranges: np.ndarray, t_truth: np.ndarray, pos: np.ndarray,
                         yaw: np.ndarray, anchors: np.ndarray, levers: np.ndarray, *,
                         span_s: float = 1.0, step_s: float = 0.01) -> tuple[float, float]:
    """Offset (s, added to UWB times to get truth times) minimising the bias-free residual
    spread over a grid in [-span_s, span_s]. Returns (offset, spread at the offset)."""
    yaw_u = np.unwrap(yaw)
    best = (0.0, np.inf)
    step = max(1, len(t_uwb) // 4000)
    tu, rr = t_uwb[::step], ranges[::step]
    for off in np.arange(-span_s, span_s + step_s / 2, step_s):
        tt = tu + off
        m = (tt > t_truth[0]) & (tt < t_truth[-1])
        if m.sum() < 10:
            continue
        p = Poses(np.stack([np.interp(tt[m], t_truth, pos[:, k]) for k in range(3)], 1),
                  np.interp(tt[m], t_truth, yaw_u), rr[m])
        s = residual_spread(link_residuals(p, anchors, levers))
        if s < best[1]:
            best = (float(off), s)
    return best
