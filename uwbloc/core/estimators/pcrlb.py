"""Posterior Cramer-Rao lower bound (PCRLB) for the range-only tracking problem.

Tichavsky, Muravchik and Nehorai (1998) give the recursion of the Fisher information
matrix J_k of the state for x_k = f(x_{k-1}) + w_k, z_k = h(x_k) + v_k. With the linear
WNA dynamics F(dt), Gaussian process noise Q(dt) (:mod:`~uwbloc.core.estimators.motion`)
and additive Gaussian range noise R_k = diag(sigma_j^2) of the ranges present at step k,

    J_k = D22 - D21 (J_{k-1} + D11)^-1 D12,   D11 = F^T Q^-1 F, D12 = -F^T Q^-1 = D21^T,
                                               D22 = Q^-1 + E[H_k^T R_k^-1 H_k]

which by the matrix inversion lemma equals

    J_k = (Q + F J_{k-1}^-1 F^T)^-1 + E[H_k^T R_k^-1 H_k]

the form used here, because the thesis' piecewise-constant Q (Eq. 6.4) is singular
(rank D for a 2D-dimensional state). The expectation over the state is replaced by the
value on the true trajectory (H_k evaluated at the true position: the usual "conditional"
evaluation for one simulated path; averaging over >= 20 seeds approximates the expectation).
The missing pattern enters through which ranges are present at step k (absent = no term).
J_0 = P_0^-1 of the filter's prior (the filter must be started from x_0 ~ N(truth, P_0) for
the bound to apply).

- Normal form: one step per set, all its ranges at the set time (the same assumption the
  normal-form EKF makes).
- Separated form: one step per range at its own time (the separated EKF's model), and the
  bound at a set time is the last step's J predicted over the remaining interval.

Returns per set the bound covariance on position (B_k = [J_k^-1]_pp); the RMSE bound of a
run is sqrt(mean_k trace B_k).
"""

from __future__ import annotations

import numpy as np

from uwbloc.core.estimators.filtering import chunk_cuts, rts_continued
from uwbloc.core.estimators.kernels import bound_forward_nb
from uwbloc.core.estimators.motion import CONTINUOUS, PIECEWISE, process_noise, transition
from uwbloc.core.estimators.ranging import predicted_ranges, vertical_offsets


def pcrlb(t_set: np.ndarray, truth_at: "callable", present: np.ndarray, sigma: np.ndarray, anchors: np.ndarray,
          dz: np.ndarray, dim: int, sigma_a: float, P0: np.ndarray, model: int = 0,
          form: str = "normal", t_node: np.ndarray | None = None) -> np.ndarray:
    """Bound covariance of the position per set, (n, dim, dim).

    truth_at(t) -> (len(t), dim) true positions at times t; present (n, N) bool: range
    used (valid in the data the filter sees); sigma (n, N) range std (m). The recursion
    starts at the first set (normal) or first range (separated) with J = P0^-1 at t_set[0]
    (normal) / the first range time (separated), i.e. where the filter's prior is placed.
    """
    n, N = present.shape
    S = 2 * dim
    if form == "normal":
        times = np.asarray(t_set, float)
        steps = [(times[k], np.nonzero(present[k])[0], k) for k in range(n)]
    else:
        ks, js = np.nonzero(present)
        tn = t_node[ks, js]
        order = np.lexsort((js, ks, tn))
        steps = [(tn[i], np.array([js[i]]), ks[i]) for i in order]
    step_t = np.array([s[0] for s in steps])
    step_pos = truth_at(step_t) if len(steps) else np.zeros((0, dim))
    # covariance form of the recursion: Pb = J^-1
    Pb = P0.copy()
    t_prev = step_t[0] if (form != "normal" and len(steps)) else float(t_set[0])
    out_step = np.zeros((len(steps), S, S))
    for i, (t, js, k) in enumerate(steps):
        dt = t - t_prev
        if dt > 0:
            F = transition(dt, dim)
            Pb = F @ Pb @ F.T + process_noise(dt, dim, sigma_a, model)
            t_prev = t
        if len(js):
            p = step_pos[i]
            h = predicted_ranges(p[None, :], anchors[js], dz[js], dim)[0]
            H = np.zeros((len(js), S))
            H[:, :dim] = (p[None, :dim] - anchors[js, :dim]) / np.maximum(h, 1e-9)[:, None]
            Jk = np.linalg.inv(Pb) + H.T @ (H / sigma[k, js][:, None] ** 2)
            Pb = np.linalg.inv(Jk)
            Pb = 0.5 * (Pb + Pb.T)
        out_step[i] = Pb
    # per set: last step at or before t_set, predicted to t_set
    B = np.full((n, dim, dim), np.nan)
    if form == "normal":
        for k in range(n):
            B[k] = out_step[k][:dim, :dim]
        return B
    e_k = np.searchsorted(step_t, t_set, side="right") - 1
    for k in range(n):
        if e_k[k] < 0:
            continue
        Pk = out_step[e_k[k]]
        dt = t_set[k] - step_t[e_k[k]]
        if dt > 0:
            F = transition(dt, dim)
            Pk = F @ Pk @ F.T + process_noise(dt, dim, sigma_a, model)
        B[k] = Pk[:dim, :dim]
    return B


def rmse_bound(B: np.ndarray) -> float:
    """sqrt(mean_k trace B_k) over the sets with a bound."""
    return rmse_of_traces(np.trace(B, axis1=1, axis2=2))


# ------------------------------------------------------------------ pipeline helpers
def bound_for_input(inp, truth_at, sim: dict, fparams: dict, form: str) -> np.ndarray:
    """Bound per set (n, D, D) for a localize input of a simulated experiment.

    Q from ``[simulation] accel_sigma_mps2`` (piecewise model, as the simulator's DWNA),
    R from ``[simulation] sigma_m`` per node (else the input's sigma), the missing pattern =
    the ranges the filter sees (valid in apply/ranges.parquet). The recursion starts where
    the filters' multilateration initialisation does (first set with >= D + 1 ranges) with
    J_0 = the information of that set's ranges about the position at the truth plus the
    velocity prior ``init_vel_sigma``; earlier sets get NaN.
    """
    D = inp.dimension
    S = 2 * D
    valid = inp.valid()
    sigma = _true_sigma(inp, sim)
    dz = vertical_offsets(inp.anchors, D, inp.tag_height)
    A = np.nan_to_num(inp.anchors)
    cand = np.nonzero(valid.sum(axis=1) >= D + 1)[0]
    n = inp.n_sets
    if not len(cand):
        return np.full((n, D, D), np.nan)
    k0 = int(cand[0])
    js = np.nonzero(valid[k0])[0]
    t_init = float(inp.t_set[k0]) if form == "normal" else float(np.mean(inp.t_node[k0, js]))
    P0 = _initial_covariance(truth_at, t_init, np.full(len(js), k0), js, sigma, A, dz, D, fparams)
    pres = valid.copy()
    pres[: k0 + 1] = False
    acc = float(sim.get("accel_sigma_mps2", fparams.get("accel_sigma", 0.5)))
    model = 1 if sim.get("motion_model") == "cwna" else 0
    t_set = inp.t_set.copy()
    tn = inp.t_node.copy()
    # the recursion starts at t_init with P0: put the initial set's time there
    if form == "normal":
        B = pcrlb(t_set[k0:], truth_at, pres[k0:], sigma[k0:], A, dz, D, acc, P0, model, "normal")
    else:  # the recursion starts from P0 at t_init, then one step per range
        B = _separated_from(t_set[k0:], tn[k0:], pres[k0:], sigma[k0:], A, dz, D, acc, P0, t_init, truth_at, model)
    out = np.full((n, D, D), np.nan)
    out[k0:] = B
    out[k0] = P0[:D, :D]
    return out


def kind_bounds(inp, truth_at, sim: dict, fparams: dict) -> dict[str, np.ndarray]:
    """The bound of each estimator kind per set, ``{"filter": (n, D, D), "smoother": (n, D, D)}``,
    for a localize input of a simulated experiment (:class:`BoundChunks` in one piece).

    One recursion over the true process of the simulation (``[simulation] motion_model``:
    ``cwna`` = the continuous WNA, exact on any grid; ``dwna`` = the thesis' piecewise
    model, applied per step as the filters do), with a step at every valid range's own time
    (the information of that range, H at the true position) and a measurement-free step at
    every set time, started as :func:`bound_for_input` (J_0 at the first set with >= D + 1
    ranges). ``filter`` is the causal bound at the set times (the PCRLB of any filter that
    sees the same ranges: for ranges taken at the set time it equals the normal-form bound),
    ``smoother`` the fixed-interval bound: the RTS covariance recursion over the same steps,

        C_i = P_i F_i+1^T (P^-_i+1)^-1,    P^s_i = P_i + C_i (P^s_i+1 - P^-_i+1) C_i^T

    which is the inverse of the whole trajectory's Fisher information restricted to the step
    (the Bayesian CRLB of a smoother for a linear-Gaussian model with H at the truth).
    """
    bc = BoundChunks(inp, truth_at, sim, fparams)
    n, D = inp.n_sets, inp.dimension
    out = {"filter": np.full((n, D, D), np.nan), "smoother": np.full((n, D, D), np.nan)}
    if bc.k0 is None:
        return out
    out["filter"][:] = bc.forward(0, n)
    for lo, hi, B in bc.backward([(0, n)]):
        out["smoother"][lo:hi] = B
    return out


def rmse_of_traces(tr: np.ndarray) -> float:
    """sqrt(mean_k trace B_k) over the sets with a bound, from the traces (:func:`rmse_bound`)."""
    tr = tr[np.isfinite(tr)]
    return float(np.sqrt(tr.mean())) if len(tr) else float("nan")


class BoundChunks:
    """:func:`kind_bounds`' recursions over a tag's sets in time chunks (the cuts of
    :func:`uwbloc.core.estimators.filtering.chunk_cuts`), with the same numbers as in one
    piece: the forward (filter) recursion carries its covariance from one chunk to the next;
    the backward (smoother) pass runs over the chunks in reverse, each chunk's steps followed
    by the next chunk's first step with its smoothed covariance, which is exactly where the
    one-piece pass is when it reaches them. The forward steps wait for the backward pass in
    ``keep`` (a mapping: chunk number -> (times, P^-, P); the caller may keep them on disk).
    ``k0 is None``: no set or first second of ranges starts the recursion (no bound)."""

    def __init__(self, inp, truth_at, sim: dict, fparams: dict, keep=None):
        self.inp, self.truth_at = inp, truth_at
        self.keep = {} if keep is None else keep
        D = self.D = inp.dimension
        valid = inp.valid()
        self.sim = sim   # the true sigmas and a range's time are taken a chunk's sets at a time (_sigma,
        # _tn): (sets x anchors) copies of a building-day tag were 83 MB each
        self.dz = vertical_offsets(inp.anchors, D, inp.tag_height)
        self.A = np.nan_to_num(inp.anchors)
        self.model = CONTINUOUS if sim.get("motion_model") == "cwna" else PIECEWISE
        self.acc = float(sim.get("accel_sigma_mps2", fparams.get("accel_sigma", 0.5)))
        self.k0 = None
        cand = np.nonzero(valid.sum(axis=1) >= D + 1)[0]
        if len(cand):   # J_0 from the first set that fixes a position alone
            k0 = int(cand[0])
            ks0, js0 = np.full(int(valid[k0].sum()), k0), np.nonzero(valid[k0])[0]
        else:           # no such set (one range per set): the ranges of the first second
            ks_all, js_all = np.nonzero(valid)
            if not len(ks_all):
                return
            t_all = self._tn(ks_all, js_all)
            first = t_all <= t_all.min() + float(fparams.get("init_window_s", 1.0))
            if len(np.unique(js_all[first])) < D + 1:
                return
            ks0, js0 = ks_all[first], js_all[first]
            k0 = int(ks0.max())
        self.k0 = k0
        self.t_init = float(np.mean(self._tn(ks0, js0)))
        self.P = _initial_covariance(truth_at, self.t_init, ks0, js0, self._sigma(0, k0 + 1), self.A, self.dz, D,
                                     fparams)
        self.t = self.t_init
        self.pres = valid
        self.chunks: list[tuple[int, int]] = []

    def _tn(self, ks: np.ndarray, js: np.ndarray) -> np.ndarray:
        """Range (ks, js)'s time, its set's time where the range has none."""
        t = self.inp.t_node[ks, js]
        return np.where(np.isfinite(t), t, self.inp.t_set[ks])

    def _sigma(self, lo: int, hi: int) -> np.ndarray:
        """Sets lo..hi-1's true sigmas (:func:`_true_sigma`)."""
        return _true_sigma(self.inp.rows(lo, hi), self.sim)

    def cuts(self, size: int) -> list[tuple[int, int]]:
        """Chunks (set rows lo, hi) of about ``size`` sets; the first holds the start (k0)."""
        n = self.inp.n_sets
        b = [0, *(chunk_cuts(self.inp, size, self.k0) if self.k0 is not None else []), n]
        return list(zip(b[:-1], b[1:]))

    def forward(self, lo: int, hi: int) -> np.ndarray:
        """The filter bound (hi - lo, D, D) of sets lo..hi-1 (chunks in order, from 0); NaN
        before the start."""
        D, k0 = self.D, self.k0
        B = np.full((hi - lo, D, D), np.nan)
        pres = self.pres[lo:hi].copy()
        pres[: max(k0 + 1 - lo, 0)] = False
        ks, js = np.nonzero(pres)
        ks = ks + lo
        # steps: (time, set row, anchor or -1 for a set time); at equal times the ranges come
        # before the set's step (lexsort's last key is the first: time, then ranges first), so the
        # bound at a set time holds the ranges taken at that time (simultaneous ranges, slot_s = 0)
        s0 = max(k0, lo)
        st = np.concatenate([self._tn(ks, js), self.inp.t_set[s0:hi]])
        sk = np.concatenate([ks, np.arange(s0, hi)])
        sj = np.concatenate([js, np.full(max(hi - s0, 0), -1)])
        order = np.lexsort((sj, sk, sj < 0, st))
        st, sk, sj = st[order], sk[order], sj[order]
        keep = st >= self.t_init
        st, sk, sj = st[keep], sk[keep], sj[keep]
        pos = self.truth_at(st) if len(st) else np.zeros((0, D))
        # the recursions compiled (kernels.py): a building-day has ~10^6 steps per 100 tags, which
        # cost ~30 us each as numpy matrix products in a Python loop
        f64 = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
        Pp, Pf = bound_forward_nb(f64(st), np.ascontiguousarray(sk - lo, dtype=np.int64),   # rows of the chunk's sigmas
                                  np.ascontiguousarray(sj, dtype=np.int64), f64(np.asarray(pos).reshape(len(st), D)),
                                  f64(self.A), f64(self.dz), f64(self._sigma(lo, hi)), f64(self.P), float(self.t), D,
                                  self.acc, self.model)
        at_set = np.nonzero(sj < 0)[0]
        B[sk[at_set] - lo] = Pf[at_set][:, :D, :D]
        if len(st):
            self.P, self.t = Pf[-1].copy(), float(st[-1])
        self.keep[len(self.chunks)] = (st, Pp, Pf, sk[at_set], at_set)
        self.chunks.append((lo, hi))
        return B

    def backward(self, cuts: list[tuple[int, int]]):
        """The smoother bound per chunk, last chunk first: yields (lo, hi, (hi - lo, D, D))
        (after :meth:`forward` over every chunk of ``cuts``)."""
        if self.chunks != list(cuts):
            raise ValueError("BoundChunks.backward: run forward over the same chunks first")
        D, S = self.D, 2 * self.D
        nxt = None   # the next chunk's first step: (time, x^s, P^s, x^-, P^-); the states stay zero
        zero = np.zeros(S)
        for c in range(len(cuts) - 1, -1, -1):
            lo, hi = cuts[c]
            st, Pp, Pf, rows, at_set = self.keep.pop(c)
            zeros = np.zeros((len(st), S))
            Ps = rts_continued(st, zeros, Pf, zeros, Pp, 0, nxt, D, self.acc, self.model)[1]
            B = np.full((hi - lo, D, D), np.nan)
            B[rows - lo] = Ps[at_set][:, :D, :D]
            if len(st):   # (a chunk without steps of its own passes the next one's on)
                nxt = (st[0], zero, Ps[0], zero, Pp[0])
            yield lo, hi, B

    def traces(self, cuts: list[tuple[int, int]]) -> dict[str, np.ndarray]:
        """Both bounds' trace per set, ``{"filter": (n,), "smoother": (n,)}`` (NaN: none)."""
        n = self.inp.n_sets
        out = {"filter": np.full(n, np.nan), "smoother": np.full(n, np.nan)}
        if self.k0 is None:
            return out
        for lo, hi in cuts:
            out["filter"][lo:hi] = np.trace(self.forward(lo, hi), axis1=1, axis2=2)
        for lo, hi, B in self.backward(cuts):
            out["smoother"][lo:hi] = np.trace(B, axis1=1, axis2=2)
        return out


def truth_interpolator(sim: dict, t: np.ndarray, pos: np.ndarray, vel: np.ndarray):
    """The true position at any time from the truth's samples: exact on the dwna path; the
    cubic Hermite (the conditional mean, within millimetres over 0.5 s) for the cwna walk."""
    if sim.get("motion_model") == "cwna":
        from uwbloc.core.simulate import hermite_at  # lazy: ~15 ms, cwna only (every localize imports pcrlb)

        t = np.asarray(t, float)
        pos = np.asarray(pos, float)
        vel = np.asarray(vel, float)
        return lambda tq: hermite_at(t, pos, vel, np.asarray(tq, float))
    return dwna_truth_interpolator(t, pos, vel)


def _true_sigma(inp, sim: dict) -> np.ndarray:
    """The input's sigma with each node's simulated sigma (``[simulation] sigma_m``) where known."""
    sig_node = sim.get("sigma_m", {}) if isinstance(sim.get("sigma_m"), dict) else {}
    sigma = inp.sigma.copy()
    for j, aid in enumerate(inp.anchor_ids):
        if aid in sig_node:
            sigma[:, j] = float(sig_node[aid])
    return sigma


def _initial_covariance(truth_at, t_init, ks, js, sigma, A, dz, D, fparams) -> np.ndarray:
    """P_0 = J_0^-1: the information of ranges (ks, js) about the position at the truth at
    t_init, plus the velocity prior N(0, init_vel_sigma^2) (the filters' initialisation)."""
    p = truth_at(np.array([t_init]))[0]
    h = predicted_ranges(p[None, :D], A[js], dz[js], D)[0]
    H = (p[None, :D] - A[js, :D]) / np.maximum(h, 1e-9)[:, None]
    J0 = np.zeros((2 * D, 2 * D))
    J0[:D, :D] = H.T @ (H / sigma[ks, js][:, None] ** 2)
    J0[D:, D:] = np.eye(D) / float(fparams.get("init_vel_sigma", 1.0)) ** 2
    return np.linalg.inv(J0)


def _separated_from(t_set, t_node, present, sigma, A, dz, D, acc, P0, t_init, truth_at, model=0):
    ks, js = np.nonzero(present)
    tn = t_node[ks, js]
    order = np.lexsort((js, ks, tn))
    S = 2 * D
    Pb = P0.copy()
    t_prev = t_init
    st = []
    sP = []
    pos = truth_at(tn[order]) if len(order) else np.zeros((0, D))
    for ii, i in enumerate(order):
        t = tn[i]
        dt = t - t_prev
        if dt > 0:
            F = transition(dt, D)
            Pb = F @ Pb @ F.T + process_noise(dt, D, acc, model)
            t_prev = t
        j = js[i]
        pp = pos[ii]
        h = predicted_ranges(pp[None, :D], A[[j]], dz[[j]], D)[0]
        H = np.zeros((1, S))
        H[0, :D] = (pp[:D] - A[j, :D]) / max(h[0], 1e-9)
        Pb = np.linalg.inv(np.linalg.inv(Pb) + H.T @ H / sigma[ks[i], j] ** 2)
        Pb = 0.5 * (Pb + Pb.T)
        st.append(t)
        sP.append(Pb.copy())
    st = np.array([t_init] + st)
    sP = [P0] + sP
    e_k = np.searchsorted(st, t_set, side="right") - 1
    B = np.full((len(t_set), D, D), np.nan)
    for k in range(len(t_set)):
        if e_k[k] < 0:
            continue
        Pk = sP[e_k[k]]
        dt = t_set[k] - st[e_k[k]]
        if dt > 0:
            F = transition(dt, D)
            Pk = F @ Pk @ F.T + process_noise(dt, D, acc, model)
        B[k] = Pk[:D, :D]
    return B


def dwna_truth_interpolator(t: np.ndarray, pos: np.ndarray, vel: np.ndarray):
    """Exact position on a piecewise-constant-acceleration path from its samples (t, p, v):
    a_j = (v_{j+1} - v_j) / dt_j, p(t) = p_j + v_j tau + a_j tau^2 / 2 (constant velocity
    outside the samples)."""
    t = np.asarray(t, float)
    pos = np.asarray(pos, float)
    vel = np.asarray(vel, float)
    acc = np.diff(vel, axis=0) / np.diff(t)[:, None]
    acc = np.vstack([acc, np.zeros((1, pos.shape[1]))])

    def at(tq: np.ndarray) -> np.ndarray:
        tq = np.asarray(tq, float)
        j = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, len(t) - 1)
        tau = tq - t[j]
        a = np.where((tq < t[0])[:, None] | (j == len(t) - 1)[:, None], 0.0, acc[j])
        return pos[j] + vel[j] * tau[:, None] + 0.5 * a * tau[:, None] ** 2

    return at
