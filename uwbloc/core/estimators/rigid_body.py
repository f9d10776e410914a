"""Rigid-body estimators: several tags on one body, all their ranges in one filter.

``rigid-ekf`` (forward EKF) and ``rigid-rts`` (plus a Rauch-Tung-Striebel smoother) track
the *body* with state ``[x, y, yaw, vx, vy, omega]`` (constant velocity and turn rate,
discrete white-noise acceleration ``accel_sigma`` m/s^2 per axis and ``yaw_accel_sigma``
rad/s^2); a range of tag j to anchor a is

    h = || p + R(yaw) l_j - a ||     (2D with known heights: dz = tag height - anchor z)

with l_j the tag's lever arm (``[[tags]] lever_arm``). Every set of every tag updates the
same state (sets at one time are one update), so a recording with T tags gets ~T times
the ranges per degree of freedom of a per-tag filter, and the tags' independent range
errors average out. Each tag's output is the body pose mapped to that tag
(p + R l_j, its velocity and covariance), at that tag's set times, so scoring per tag is
unchanged. Used when the experiment has >= 2 tags with lever arms (LIAS: 3 tags on a
trolley); with one tag it is an ordinary CV filter with an unobservable heading.

Why hand-written: no library filter handles a varying number of ranges per update with a
rigid-body range model (filterpy needs an R of matching size each call and has no RTS
for an EKF; see DEVELOPERS.md); the loop is plain numpy (6x6 states, ~40k updates in a
few seconds), not numba, because it runs once per experiment: ``rigid-rts`` reuses the
forward pass ``rigid-ekf`` ran on the same inputs and settings.

Robustness: a range whose normalised innovation exceeds ``chi2.ppf(gate_prob, 1)`` is
gated (status GATED), except during the first ``warmup`` updates.

This module is multi-tag: the localize stage calls ``fn(inputs, params)`` once with every
tag's :class:`EstimatorInput` (registered ``multi_tag=True``) and ``params["lever_arms"]``
= {tag: [x, y, z]}; it returns one :class:`EstimatorResult` per input, in order.
"""

from __future__ import annotations

import hashlib
import math
import pickle
from typing import Any

import numpy as np

from uwbloc.core.estimators.params import DEFAULTS as FILTER_DEFAULTS

from uwbloc.core.estimators.api import GATED, MISSING, NO_ANCHOR, NOT_PROCESSED, USED, EstimatorInput, \
    EstimatorResult, register_algorithm

DEFAULTS = {"accel_sigma": FILTER_DEFAULTS.accel_sigma, "yaw_accel_sigma": 1.0, "gate_prob": 0.9999, "warmup": 20,
            "init_vel_sigma": 1.0, "r_factor": 1.0, "q_factor": 1.0, "motion_model": FILTER_DEFAULTS.motion_model}


def _F(dt: float) -> np.ndarray:
    F = np.eye(6)
    F[0, 3] = F[1, 4] = F[2, 5] = dt
    return F


def _Q(dt: float, qa: float, qy: float, model: str = "continuous") -> np.ndarray:
    """Q(dt) of (x, y, yaw) and their rates: the family's WNA models (motion.py)."""
    Q = np.zeros((6, 6))
    a, b, c = (dt ** 3 / 3, dt ** 2 / 2, dt) if model == "continuous" else (dt ** 4 / 4, dt ** 3 / 2, dt ** 2)
    for i, q in ((0, qa), (1, qa), (2, qy)):
        Q[i, i] = a * q
        Q[i, i + 3] = Q[i + 3, i] = b * q
        Q[i + 3, i + 3] = c * q
    return Q


def _h(s: np.ndarray, lev: np.ndarray, A: np.ndarray, dz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predicted ranges (m,) and Jacobian (m, 6) for lever arms lev (m, 2), anchors A (m, 2)."""
    c, sn = math.cos(s[2]), math.sin(s[2])
    rx = c * lev[:, 0] - sn * lev[:, 1]
    ry = sn * lev[:, 0] + c * lev[:, 1]
    ex = s[0] + rx - A[:, 0]
    ey = s[1] + ry - A[:, 1]
    h = np.sqrt(ex * ex + ey * ey + dz * dz)
    h = np.maximum(h, 1e-6)
    H = np.zeros((len(h), 6))
    H[:, 0] = ex / h
    H[:, 1] = ey / h
    H[:, 2] = (ex * (-ry) + ey * rx) / h
    return h, H


def _init_pose(d, sig, lev, A, dz) -> tuple[np.ndarray, np.ndarray] | None:
    """Gauss-Newton on (x, y, yaw) from a few headings; best cost wins."""
    if len(d) < 4:
        return None
    best = None
    c0 = A.mean(axis=0)
    for yaw0 in np.arange(0, 2 * np.pi, np.pi / 4):
        s = np.array([c0[0] + 0.1, c0[1] + 0.1, yaw0, 0, 0, 0], float)
        for _ in range(30):
            h, H = _h(s, lev, A, dz)
            J = H[:, :3] / sig[:, None]
            r = (d - h) / sig
            try:
                step = np.linalg.lstsq(J, r, rcond=None)[0]
            except np.linalg.LinAlgError:
                break
            s[:3] += step
            if np.linalg.norm(step) < 1e-6:
                break
        h, H = _h(s, lev, A, dz)
        cost = float(np.sum(((d - h) / sig) ** 2))
        if best is None or cost < best[0]:
            J = H[:, :3] / sig[:, None]
            try:
                P = np.linalg.inv(J.T @ J)
            except np.linalg.LinAlgError:
                continue
            best = (cost, s.copy(), P)
    if best is None:
        return None
    return best[1], best[2]


def _settings(params: dict[str, Any]) -> tuple[dict, dict, float, float, float, float, int]:
    p = dict(DEFAULTS)
    p.update({k: v for k, v in params.items() if k in DEFAULTS})
    levers = params.get("lever_arms", {}) or {}
    qa = (float(p["accel_sigma"]) ** 2) * float(p["q_factor"])
    qy = (float(p["yaw_accel_sigma"]) ** 2) * float(p["q_factor"])
    rf = float(p["r_factor"])
    from uwbloc.core.estimators.filtering import chi2_ppf   # lazy: filtering loads the numba kernels

    gate = chi2_ppf(float(p["gate_prob"]), 1) if float(p["gate_prob"]) < 1 else np.inf
    return p, levers, qa, qy, rf, gate, int(p["warmup"])


# The forward pass of the last call and its key: ``rigid-rts`` is ``rigid-ekf``'s forward pass
# plus a smoother, and the localize stage runs both on the same inputs and settings, so the
# second call reuses the first's pass instead of repeating the ~40 000-event loop. The key is
# the settings the pass reads (the DEFAULTS keys and the lever arms) and a digest of every
# input array it reads, so an input changed in place between two calls is a miss, not a stale
# result; hashing them costs ~10 ms on LIAS.
_LAST: tuple[bytes, Any] | None = None


def _forward_key(inputs: list[EstimatorInput], params: dict[str, Any]) -> bytes:
    p, levers = _settings(params)[:2]
    h = hashlib.blake2b(pickle.dumps((sorted(p.items()), sorted((str(k), np.asarray(v, float).tolist())
                                                                 for k, v in levers.items()))), digest_size=20)
    for inp in inputs:
        h.update(pickle.dumps((inp.tag, inp.tag_height, inp.n_sets, inp.n_anchors)))
        for a in (inp.t_set, inp.d, inp.sigma, inp.anchors, inp.anchor_known):
            a = np.ascontiguousarray(a)
            h.update(pickle.dumps((a.dtype.str, a.shape)))
            h.update(a.tobytes())
    return h.digest()


def _forward_cached(inputs: list[EstimatorInput], params: dict[str, Any]):
    global _LAST
    key = _forward_key(inputs, params)
    if _LAST is not None and _LAST[0] == key:
        return _LAST[1]
    fw = _forward(inputs, params)
    _LAST = (key, fw)
    return fw


def _forward(inputs: list[EstimatorInput], params: dict[str, Any]) -> dict[str, Any]:
    """The EKF over every tag's sets (one body state): per event the filtered state and
    covariance, NIS and counts; per tag the statuses and innovations of its ranges."""
    p, levers, qa, qy, rf, gate, warmup = _settings(params)

    # events: unique set times over all tags; each holds (input index, set row) pairs
    ev_t, ev_i, ev_k = [], [], []
    for i, inp in enumerate(inputs):
        ev_t.append(inp.t_set)
        ev_i.append(np.full(inp.n_sets, i))
        ev_k.append(np.arange(inp.n_sets))
    t_all = np.concatenate(ev_t) if ev_t else np.zeros(0)
    i_all = np.concatenate(ev_i).astype(int) if ev_i else np.zeros(0, int)
    k_all = np.concatenate(ev_k).astype(int) if ev_k else np.zeros(0, int)
    order = np.lexsort((i_all, t_all))
    t_all, i_all, k_all = t_all[order], i_all[order], k_all[order]
    uniq_t, start = np.unique(t_all, return_index=True)
    bounds = np.r_[start, len(t_all)]

    prep = []
    for inp in inputs:
        usable = inp.anchor_usable()
        lev = np.asarray(levers.get(inp.tag, (0.0, 0.0, 0.0)), float)
        dz = np.zeros(inp.n_anchors)
        if inp.tag_height is not None:
            az = inp.anchors[:, 2]
            dz = np.where(np.isfinite(az), inp.tag_height - az, 0.0)
        prep.append((usable, lev, dz))

    n_ev = len(uniq_t)
    xs_f = np.full((n_ev, 6), np.nan)
    Ps_f = np.full((n_ev, 6, 6), np.nan)
    status = [np.where(inp.valid(), NOT_PROCESSED, MISSING).astype(np.int8) for inp in inputs]
    for st, inp, (usable, _, _) in zip(status, inputs, prep):
        st[:, ~usable] = np.where(np.isfinite(inp.d[:, ~usable]), NO_ANCHOR, MISSING)
    innov = [np.full(inp.d.shape, np.nan) for inp in inputs]
    ev_nis = np.full(n_ev, np.nan)
    ev_dof = np.zeros(n_ev, int)
    ev_used = np.zeros(n_ev, int)
    ev_rej = np.zeros(n_ev, int)

    # every usable range of every set, gathered once into flat arrays in event order: per tag in
    # (set, anchor) order, then stably sorted by the set's place in t_all, so each event's ranges
    # (its slice [m_start[e], m_start[e + 1])) come in the order, and with the values, that
    # gathering them event by event gave (sets of the event in t_all order, anchors ascending)
    ev_of = np.repeat(np.arange(n_ev), np.diff(bounds))   # event of each t_all entry
    pieces = []
    for i, (inp, (usable, lev_i, dz_i)) in enumerate(zip(inputs, prep)):
        ok = np.isfinite(inp.d) & (inp.d > 0) & np.isfinite(inp.sigma) & (inp.sigma > 0) & usable[None, :]
        kk, jj = np.nonzero(ok)
        place = np.empty(inp.n_sets, np.int64)
        place[k_all[i_all == i]] = np.flatnonzero(i_all == i)
        pieces.append((np.full(len(kk), i), kk, jj, inp.d[kk, jj], inp.sigma[kk, jj] * math.sqrt(rf),
                       np.tile(lev_i[:2], (len(kk), 1)), inp.anchors[jj, :2], dz_i[jj], place[kk]))
    G_i, G_k, G_j, G_d, G_sg, G_lev, G_A, G_dz, G_place = (np.concatenate(c) for c in zip(*pieces))
    order = np.argsort(G_place, kind="stable")
    G_i, G_k, G_j, G_d, G_sg, G_lev, G_A, G_dz = (c[order] for c in (G_i, G_k, G_j, G_d, G_sg, G_lev, G_A, G_dz))
    m_start = np.searchsorted(ev_of[G_place[order]], np.arange(n_ev + 1))
    G_v = np.full(len(G_k), np.nan)          # innovation, filled when the event is processed
    G_use = np.zeros(len(G_k), bool)
    G_done = np.zeros(len(G_k), bool)

    x = None
    P = None
    t_prev = None
    n_upd = 0
    for e in range(n_ev):
        sl = slice(int(m_start[e]), int(m_start[e + 1]))
        if sl.start == sl.stop:
            continue
        d, sg, lev, A, dz = G_d[sl], G_sg[sl], G_lev[sl], G_A[sl], G_dz[sl]
        if x is None:
            ini = _init_pose(d, sg, lev, A, dz)
            if ini is None:
                continue
            x = ini[0]
            P = np.zeros((6, 6))
            P[:3, :3] = ini[1] + np.diag([1e-4, 1e-4, 1e-3])
            P[3, 3] = P[4, 4] = float(p["init_vel_sigma"]) ** 2
            P[5, 5] = 1.0
            t_prev = uniq_t[e]
        dt = float(uniq_t[e] - t_prev)
        if dt > 0:
            F = _F(dt)
            x = F @ x
            P = F @ P @ F.T + _Q(dt, qa, qy, p["motion_model"])
        t_prev = uniq_t[e]
        h, H = _h(x, lev, A, dz)
        v = d - h
        S_diag = np.einsum("ij,jk,ik->i", H, P, H) + sg ** 2
        nis_i = v * v / S_diag
        use = np.ones(len(v), bool) if n_upd < warmup else nis_i <= gate
        G_v[sl], G_use[sl], G_done[sl] = v, use, True
        ev_rej[e] = int((~use).sum())
        if use.any():
            Hu, vu = H[use], v[use]
            S = Hu @ P @ Hu.T + np.diag(sg[use] ** 2)
            try:
                Si = np.linalg.inv(S)
            except np.linalg.LinAlgError:
                continue
            K = P @ Hu.T @ Si
            x = x + K @ vu
            IKH = np.eye(6) - K @ Hu
            P = IKH @ P @ IKH.T + K @ np.diag(sg[use] ** 2) @ K.T
            ev_nis[e] = float(vu @ Si @ vu)
            ev_dof[e] = int(use.sum())
            ev_used[e] = int(use.sum())
            n_upd += 1
        xs_f[e], Ps_f[e] = x, P

    for i in range(len(inputs)):   # the innovations and statuses of the processed events
        m = (G_i == i) & G_done
        innov[i][G_k[m], G_j[m]] = G_v[m]
        status[i][G_k[m], G_j[m]] = np.where(G_use[m], USED, GATED)
    return dict(uniq_t=uniq_t, xs_f=xs_f, Ps_f=Ps_f, status=status, innov=innov, ev_nis=ev_nis, ev_dof=ev_dof,
                i_all=i_all, k_all=k_all, ev_of=ev_of, prep=prep, n_upd=n_upd)


def _run(inputs: list[EstimatorInput], params: dict[str, Any], smooth: bool, name: str) -> list[EstimatorResult]:
    if not inputs:
        return []
    p, _, qa, qy, _, _, _ = _settings(params)
    fw = _forward_cached(inputs, params)
    uniq_t, xs_f, Ps_f, ev_nis, ev_dof = fw["uniq_t"], fw["xs_f"], fw["Ps_f"], fw["ev_nis"], fw["ev_dof"]
    i_all, k_all, ev_of, prep, n_upd = fw["i_all"], fw["k_all"], fw["ev_of"], fw["prep"], fw["n_upd"]
    n_ev = len(uniq_t)

    xs, Ps = xs_f.copy(), Ps_f.copy()
    if smooth:
        nxt = None  # index of the next event with a filtered state
        for e in range(n_ev - 1, -1, -1):
            if not np.isfinite(xs_f[e, 0]):
                continue
            if nxt is not None:
                dt = float(uniq_t[nxt] - uniq_t[e])
                F = _F(dt)
                Pp = F @ Ps_f[e] @ F.T + _Q(dt, qa, qy, p["motion_model"]) if dt > 0 else Ps_f[e]
                try:
                    C = Ps_f[e] @ F.T @ np.linalg.inv(Pp)
                except np.linalg.LinAlgError:
                    nxt = e
                    continue
                xs[e] = xs_f[e] + C @ (xs[nxt] - F @ xs_f[e])
                Ps[e] = Ps_f[e] + C @ (Ps[nxt] - Pp) @ C.T
            nxt = e

    # map the body track to each tag at its own sets
    results = []
    for i, inp in enumerate(inputs):
        sel = np.nonzero(i_all == i)[0]
        kk = k_all[sel]
        ee = ev_of[sel]
        ok = np.isfinite(xs[ee, 0])
        kk, ee = kk[ok], ee[ok]
        order = np.argsort(kk)
        kk, ee = kk[order], ee[order]
        m = len(kk)
        _, lev, _ = prep[i]
        pos = np.full((m, 3), np.nan)
        vel = np.full((m, 3), np.nan)
        cov = np.full((m, 3, 3), np.nan)
        covv = np.full((m, 3, 3), np.nan)
        for q, e in enumerate(ee):
            s = xs[e]
            c, sn = math.cos(s[2]), math.sin(s[2])
            rx, ry = c * lev[0] - sn * lev[1], sn * lev[0] + c * lev[1]
            pos[q, :2] = (s[0] + rx, s[1] + ry)
            pos[q, 2] = inp.tag_height if inp.tag_height is not None else 0.0
            vel[q, :2] = (s[3] - s[5] * ry, s[4] + s[5] * rx)
            vel[q, 2] = 0.0
            J = np.array([[1, 0, -ry], [0, 1, rx]])
            cov[q, :2, :2] = J @ Ps[e][:3, :3] @ J.T
            Jv = np.array([[1, 0, -ry], [0, 1, rx]])
            covv[q, :2, :2] = Jv @ Ps[e][3:, 3:] @ Jv.T
        st = fw["status"][i].copy()   # each result owns its arrays (the pass is shared)
        nis = np.full(m, np.nan)
        dof = np.zeros(m, int)
        nu = np.zeros(m, int)
        nr = np.zeros(m, int)
        for q, (k, e) in enumerate(zip(kk, ee)):
            used_k = st[k] == USED
            nu[q] = int(used_k.sum())
            nr[q] = int((st[k] == GATED).sum())
            nis[q] = ev_nis[e]
            dof[q] = ev_dof[e]
        results.append(EstimatorResult(
            algorithm=name, tag=inp.tag, t=inp.t_set[kk].astype(float), set_row=kk.astype(np.int64), pos=pos,
            vel=vel, cov_pos=cov, cov_vel=covv, nis=nis, nis_dof=dof, n_used=nu, n_rejected=nr, status=st,
            innovation=fw["innov"][i].copy(), smoothed=smooth,
            params={k: p[k] for k in DEFAULTS},
            extras={"body_updates": int(n_upd), "n_gated": int((st == GATED).sum()), "n_downweighted": 0,
                    "mean_nis_per_dof": round(float(np.nansum(ev_nis) / max(1, ev_dof.sum())), 4)}))
    return results


@register_algorithm("rigid-ekf", "rigid body (x, y, yaw): every tag's ranges in one EKF (lever arms)",
                    multi_tag=True, params="filter", extra_params=("lever_arms",), bound=None)
def rigid_ekf(inputs, params):
    return _run(list(inputs), params, smooth=False, name="rigid-ekf")


@register_algorithm("rigid-rts", "rigid body (x, y, yaw): EKF over every tag's ranges + RTS smoother",
                    multi_tag=True, params="filter", extra_params=("lever_arms",), bound=None)
def rigid_rts(inputs, params):
    return _run(list(inputs), params, smooth=True, name="rigid-rts")

