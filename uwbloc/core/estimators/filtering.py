"""The shared EKF loop behind ekf-normal, ekf-separated, ekf-robust, their separated robust
variant and the RTS smoother: epochs, initialisation, result assembly.

An *epoch* is one update time with its ranges (CSR arrays): in normal form one epoch per
measurement set (at ``t_set``, all its valid ranges); in separated form one epoch per valid
range (at its ``t_node``). :func:`~uwbloc.core.estimators.kernels.run_filter` (numba) runs
predict/update over the epochs and stores the filtered (and, for the smoother, predicted)
states and covariances; the per-set estimates are then read off the epochs (see
ekf_separated.py for the reporting time).

Parameters: one record, :class:`~uwbloc.core.estimators.params.FilterParams` (its module
lists every key and default); the variants differ by the overrides in ``params.VARIANTS``.

Initialisation (:func:`initial_state`), from any stream, in bounded time:

1. a prior position in the input, else
2. scanning forward from the first range, at most ``init_max_tries`` attempts: a set with
   >= D + 1 valid ranges is fitted alone (multilateration, the thesis' start); otherwise the
   ranges of the window ``[t, t + init_window_s]`` are fitted with a constant-velocity model
   (position and velocity at the window's last range; each range at its own time), which
   starts one-range-per-set logs, individually stamped ranges and fast motion alike (a set
   whose own fit fails is tried as a window too). A fit must pass the chi-square test of its
   residuals (``init_gate_prob``); after a failed attempt the scan moves on by half a window;
3. when every attempt failed the test, the attempt with the smallest residual per degree of
   freedom starts the filter (``extras["init"] = "relaxed"``) rather than no estimate at all.

Several local minima of a fit (a mirror image, e.g. far from a clustered anchor set) are
resolved by a plain-EKF look-ahead of ``init_lookahead_s`` (:func:`_pick_hypothesis`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from uwbloc.core.estimators import api, losses
from uwbloc.core.estimators.api import EstimatorInput, EstimatorResult
from uwbloc.core.estimators.kernels import predict_rows_nb, run_filter, rts_nb
from uwbloc.core.estimators.losses import LOG2PI
from uwbloc.core.estimators.motion import MODELS, process_noise, transition
from uwbloc.core.estimators.params import FilterParams, variant
from uwbloc.core.estimators.ranging import multilaterate, vertical_offsets


def resolve_params(params: dict[str, Any]) -> dict[str, Any]:
    """Validated filter parameters as a dict (defaults from :class:`FilterParams`)."""
    return FilterParams.from_dict(params, ignore=("smooth", "base")).as_dict()


def chi2_ppf(prob: float, dof: int) -> float:
    """The chi-square quantile, computed as scipy.stats' ``chi2.ppf`` computes it (its
    ``chi2_gen._ppf`` is ``2 gammaincinv(dof / 2, prob)``), from scipy.special: importing
    scipy.stats costs 0.5-0.6 s more (seconds under load) and localize paid it on every run."""
    from scipy.special import gammaincinv  # lazy: scipy.special (~0.2 s), only when a quantile is computed

    return float(2.0 * gammaincinv(dof / 2.0, prob))


def gate_threshold(gate_prob: float) -> float:
    return chi2_ppf(gate_prob, 1) if gate_prob > 0 else np.inf


# ------------------------------------------------------------------------------ epochs
def build_epochs(inp: EstimatorInput, form: str):
    """-> (t_ep (E,), ep_ptr (E+1,), ep_set (E,), r_set, r_anchor, r_d, r_sigma) (M ranges)."""
    valid = inp.valid()
    n, N = valid.shape
    ks, js = np.nonzero(valid)  # row-major: set order, then anchor column order
    if form == "normal":
        counts = valid.sum(axis=1)
        ep_ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        t_ep = inp.t_set.astype(float)
        ep_set = np.arange(n, dtype=np.int64)
    elif form == "separated":
        tn = range_time(inp, ks, js)
        order = np.lexsort((js, ks, tn))  # by time, then set, then column
        ks, js, tn = ks[order], js[order], tn[order]
        t_ep = tn.astype(float)
        ep_ptr = np.arange(len(ks) + 1, dtype=np.int64)
        ep_set = ks.astype(np.int64)
    else:
        raise ValueError(f"form: {form!r}")
    return (t_ep, ep_ptr, ep_set, ks.astype(np.int64), js.astype(np.int64),
            np.ascontiguousarray(inp.d[ks, js], dtype=float), np.ascontiguousarray(inp.sigma[ks, js], dtype=float))


def range_time(inp: EstimatorInput, ks: np.ndarray, js: np.ndarray) -> np.ndarray:
    """The time of range (k, j): its t_node, else its set's time."""
    tn = inp.t_node[ks, js]
    return np.where(np.isfinite(tn), tn, inp.t_set[ks])


def filter_args(inp: EstimatorInput, p: FilterParams, dz: np.ndarray) -> dict:
    """The kernel keywords that depend on the parameters only (not on the epochs)."""
    return dict(anchors=np.ascontiguousarray(np.nan_to_num(inp.anchors, nan=0.0), dtype=float), dz=dz,
                dim=inp.dimension, sigma_a=p.accel_sigma * np.sqrt(p.q_factor), model=MODELS[p.motion_model])


# ---------------------------------------------------------------------- initialisation
@dataclass
class Init:
    """An initial state: x0, P0 at time t, from the ranges in ``mask`` (None for a prior);
    ``k`` is the set row of the latest range used (the normal form starts after it)."""

    x0: np.ndarray
    P0: np.ndarray
    k: int
    mask: np.ndarray | None
    t: float
    kind: str            # "prior", "set" (one set's multilateration) or "window" (constant-velocity fit)
    tries: int = 0
    relaxed: bool = False  # no attempt passed the residual test: the best one was taken


def _single_set(inp, p: FilterParams, dz, k, valid, rs):
    """Candidates [(x0, P0, ssr/dof)] from set k's ranges alone (velocity 0 +- init_vel_sigma)."""
    D = inp.dimension
    d = np.where(valid[k], inp.d[k], np.nan)
    fits = multilaterate(d, inp.sigma[k] * rs, inp.anchors, dz, D, all_minima=True)
    m = int(np.isfinite(d).sum())
    out = []
    for pos, cov, ssr in fits:
        x0 = np.zeros(2 * D)
        P0 = np.zeros((2 * D, 2 * D))
        x0[:D], P0[:D, :D] = pos, cov
        P0[D:, D:] = np.eye(D) * p.init_vel_sigma ** 2
        out.append((x0, P0, float(ssr), m - D))
    mask = np.zeros_like(valid)
    mask[k] = valid[k]
    times = range_time(inp, np.full(int(valid[k].sum()), k), np.nonzero(valid[k])[0])
    return out, mask, float(np.mean(times)) if len(times) else float(inp.t_set[k])


def _window(inp, p: FilterParams, dz, valid, t_a, rs):
    """Constant-velocity fit of the ranges in [t_a, t_a + init_window_s]: candidates
    [(x0, P0, ssr, dof)] of (position, velocity) at the window's last range time, the mask of
    those ranges, that time and the set row of the last range. Each range is modelled at its
    own time, ``d_i = || p + v (t_i - t_end) - a_j ||`` (+ dz in 2D with heights), with the
    velocity prior N(0, init_vel_sigma^2); Gauss-Newton from the multilateration of each
    anchor's latest range in the window (all its local minima)."""
    D = inp.dimension
    ks, js = np.nonzero(valid)
    t = range_time(inp, ks, js)
    sel = (t >= t_a) & (t <= t_a + p.init_window_s)
    ks, js, t = ks[sel], js[sel], t[sel]
    m = len(ks)
    if m < 2 * D + 1 or len(np.unique(js)) < D + 1:
        return [], None, None, None
    t_end = float(t.max())
    d = inp.d[ks, js]
    sg = inp.sigma[ks, js] * rs
    A = np.nan_to_num(inp.anchors)
    # latest range per anchor: the start positions
    N = inp.n_anchors
    dl = np.full(N, np.nan)
    sl = np.full(N, np.nan)
    o = np.argsort(t, kind="stable")
    dl[js[o]] = d[o]
    sl[js[o]] = sg[o]
    starts = multilaterate(dl, sl, inp.anchors, dz, D, all_minima=True)
    tau = t - t_end
    vs = p.init_vel_sigma
    out = []
    for pos, _, _ in starts:
        x = np.concatenate([pos, np.zeros(D)])
        for _ in range(30):
            q = x[:D][None, :] + tau[:, None] * x[D:][None, :]
            diff = q - A[js, :D]
            h = np.sqrt(np.sum(diff ** 2, axis=1) + (dz[js] ** 2 if D == 2 else 0.0))
            u = diff / np.maximum(h, 1e-9)[:, None]
            J = np.hstack([u, u * tau[:, None]]) / sg[:, None]
            r = (d - h) / sg
            Jp = np.vstack([J, np.hstack([np.zeros((D, D)), np.eye(D) / vs])])
            rp = np.concatenate([r, -x[D:] / vs])
            try:
                dx = np.linalg.lstsq(Jp, rp, rcond=None)[0]
            except np.linalg.LinAlgError:
                break
            x = x + dx
            if np.max(np.abs(dx)) < 1e-6:
                break
        q = x[:D][None, :] + tau[:, None] * x[D:][None, :]
        h = np.sqrt(np.sum((q - A[js, :D]) ** 2, axis=1) + (dz[js] ** 2 if D == 2 else 0.0))
        u = (q - A[js, :D]) / np.maximum(h, 1e-9)[:, None]
        J = np.hstack([u, u * tau[:, None]]) / sg[:, None]
        info = J.T @ J
        info[D:, D:] += np.eye(D) / vs ** 2
        try:
            P0 = np.linalg.inv(info)
        except np.linalg.LinAlgError:
            continue
        if not np.all(np.isfinite(P0)) or np.any(np.diag(P0) <= 0):
            continue
        ssr = float(np.sum(((d - h) / sg) ** 2))
        if any(np.linalg.norm(x[:D] - c[0][:D]) < 0.1 for c in out):
            continue
        out.append((x, 0.5 * (P0 + P0.T), ssr, m - D))
    out.sort(key=lambda c: c[2])
    mask = np.zeros_like(valid)
    mask[ks, js] = True
    k_last = int(ks[np.argmax(t)])
    return out, mask, t_end, k_last


def _pick_hypothesis(inp, p: FilterParams, dz, cands, k, t0):
    """Among candidate initial states (local minima of one fit, e.g. a tag far from a
    clustered anchor set and its mirror image), keep the one under which the plain EKF
    explains the next ``init_lookahead_s`` seconds of ranges best (innovation
    log-likelihood). Offline logs allow this look-ahead; a single fit cannot tell."""
    if len(cands) == 1:
        return cands[0]
    t_ep, ep_ptr, _, _, r_anchor, r_d, r_sigma = build_epochs(inp, "normal")
    E = int(np.searchsorted(t_ep, t0 + p.init_lookahead_s, side="right"))
    if E <= k + 1:
        return cands[0]
    M = int(ep_ptr[E])
    best, best_ll = cands[0], -np.inf
    for c in cands:
        out = run_filter(t_ep=t_ep[:E], ep_ptr=ep_ptr[:E + 1], r_anchor=r_anchor[:M], r_d=r_d[:M],
                         r_var=r_sigma[:M] ** 2 * p.r_factor, x0=c[0], P0=c[1], e0=k + 1, t0=t0,
                         reset_vvar=p.init_vel_sigma ** 2, min_full=inp.dimension, **filter_args(inp, p, dz))
        ok = out.dof > 0
        ll = float(-0.5 * np.sum(out.nis[ok] + out.logdet[ok] + out.dof[ok] * LOG2PI))
        if np.isfinite(ll) and ll > best_ll:
            best, best_ll = c, ll
    return best


def initial_state(inp: EstimatorInput, p: FilterParams | dict, dz: np.ndarray) -> Init | None:
    """The filter's initial state (see the module docstring), or None without any fit."""
    if isinstance(p, dict):
        p = FilterParams.from_dict(p, ignore=("smooth", "base"))
    D = inp.dimension
    S = 2 * D
    if inp.prior_pos is not None:
        x0 = np.zeros(S)
        P0 = np.zeros((S, S))
        x0[:D] = np.asarray(inp.prior_pos, float)[:D]
        if inp.prior_vel is not None:
            x0[D:] = np.asarray(inp.prior_vel, float)[:D]
        P0[:D, :D] = np.eye(D) * p.init_pos_sigma ** 2
        P0[D:, D:] = np.eye(D) * p.init_vel_sigma ** 2
        t = float(inp.t_set[0]) if inp.n_sets else 0.0
        return Init(x0, P0, 0, None, t, "prior")
    valid = inp.valid()
    n = inp.n_sets
    rows = np.nonzero(valid.any(axis=1))[0]
    if not len(rows):
        return None
    rs = np.sqrt(p.r_factor)
    nvalid = valid.sum(axis=1)
    best = None   # (ssr/dof, cands, mask, t, k) of the failed attempts: the relaxed start
    tries = 0
    i = 0
    while i < len(rows) and tries < max(int(p.init_max_tries), 1):
        k = int(rows[i])
        # a set that fixes a position alone (the thesis' start), then, if it cannot or its fit
        # fails the test (e.g. fast motion across its slots), the window opening at its
        # earliest range
        attempts = ("set", "window") if nvalid[k] >= D + 1 else ("window",)
        for kind in attempts:
            tries += 1
            if kind == "set":
                cands, mask, t, kk = (*_single_set(inp, p, dz, k, valid, rs), k)
            else:
                t_a = float(np.min(range_time(inp, np.full(int(nvalid[k]), k), np.nonzero(valid[k])[0])))
                cands, mask, t, kk = _window(inp, p, dz, valid, t_a, rs)
            passed = [c for c in cands
                      if c[3] <= 0 or p.init_gate_prob <= 0 or c[2] <= chi2_ppf(p.init_gate_prob, c[3])]
            if passed:
                x0, P0, *_ = _pick_hypothesis(inp, p, dz, passed, kk, float(inp.t_set[kk]))
                return Init(x0, P0, kk, mask, t, kind, tries)
            if cands:
                score = cands[0][2] / max(cands[0][3], 1)
                if best is None or score < best[0]:
                    best = (score, cands, mask, t, kk, kind)
        # move on: half a window
        t_next = float(inp.t_set[k]) + 0.5 * p.init_window_s
        i = max(i + 1, int(np.searchsorted(inp.t_set[rows], t_next, side="left")))
    if best is None:
        return None
    score, cands, mask, t, kk, kind = best
    x0, P0, *_ = _pick_hypothesis(inp, p, dz, cands, kk, float(inp.t_set[kk]))
    return Init(x0, _relaxed_cov(P0, score, D), kk, mask, t, kind, tries, relaxed=True)


def _relaxed_cov(P0: np.ndarray, score: float, D: int) -> np.ndarray:
    """The covariance of a fit that failed its residual test (a relaxed start): its residuals
    are ``score`` = ssr / dof times what the ranges' sigmas say, so the sigmas understate its
    error by sqrt(score) and so does the position's covariance computed from them. It is
    rescaled by that factor (the a-posteriori variance of unit weight, the standard estimate
    of a least-squares fit's error when the weights' scale is wrong). The congruence
    T P0 T, T = diag(sqrt(f) for the position, 1 for the velocity), keeps it positive
    definite and leaves the velocity's prior-bounded part. A start from biased ranges (no
    calibration: metres of error, a 0.1 m sigma) otherwise began metres off with a
    centimetre-sized covariance, and the filter never recovered (seed 1004 of `uwbloc
    simulate`: 230 m)."""
    f = max(float(score), 1.0)
    T = np.ones(len(P0))
    T[:D] = math.sqrt(f)
    return P0 * T[:, None] * T[None, :]


def _sets_from_epochs(inp, t_ep, ep_set, e_first, form, lead: int = 0):
    """For each set k: the epoch whose state it reports (-1 if none) and the dt to t_set;
    ``lead``: epochs before the sets' own (a chunk's carried epoch)."""
    n = inp.n_sets
    if form == "normal":
        e_k = np.arange(n) + lead
    else:
        # last epoch (in time order) at or before the set's time
        e_k = np.searchsorted(t_ep, inp.t_set, side="right") - 1
    e_k = np.where(e_k >= e_first, e_k, -1)
    dt = np.where(e_k >= 0, inp.t_set - t_ep[np.maximum(e_k, 0)], 0.0) if len(t_ep) else np.zeros(n)
    return e_k, np.maximum(dt, 0.0)


@dataclass
class Pass:
    """One forward filter pass (and optional RTS backward pass) at the epoch level."""

    p: FilterParams
    form: str
    init: Init
    t_ep: np.ndarray       # (E,) epoch times (the first epoch the initial state sits at: its time)
    ep_set: np.ndarray     # (E,)
    r_set: np.ndarray      # (M,) set row of each range, in epoch order
    r_anchor: np.ndarray   # (M,)
    r_d: np.ndarray        # (M,)
    r_var: np.ndarray      # (M,) R of each range (sigma^2 r_factor)
    ep_ptr: np.ndarray     # (E+1,)
    e_first: int           # first epoch with a state
    out: Any               # kernels.FilterOutput (status already marks the initialisation's ranges used)
    xs: np.ndarray         # (E, 2D) smoothed (= filtered without smooth)
    Ps: np.ndarray
    sigma_a: float
    model: int
    in_init: np.ndarray | None   # (M,) bool: ranges the initialisation used

    @property
    def lead(self) -> int:
        """Epochs before the sets' own: 1 for a chunk's carried epoch."""
        return 1 if self.init.kind == "carried" else 0


class _Moments(NamedTuple):
    """What a smoothed chunk's result needs of its forward pass (kernels.FilterOutput's names)."""

    status: np.ndarray
    innovation: np.ndarray
    weight: np.ndarray
    nis: np.ndarray
    dof: np.ndarray


@dataclass
class _Smoothed:
    """A chunk of a chunked smoother after its backward pass (what :meth:`EkfChunks._result` reads of a Pass)."""

    t_ep: np.ndarray
    ep_set: np.ndarray
    e_first: int
    xs: np.ndarray
    Ps: np.ndarray
    r_set: np.ndarray
    r_anchor: np.ndarray
    out: _Moments
    sigma_a: float
    model: int
    lead: int


@dataclass
class Carry:
    """The filter at the end of a time chunk, what the next chunk starts from: the filtered
    state (x, P) of the chunk's last epoch, that epoch's time ``t`` and the re-acquisition
    counter (updates lost in a row, ``gate_reset``)."""

    x: np.ndarray
    P: np.ndarray
    t: float
    run: int


def filter_pass(inp: EstimatorInput, p: FilterParams, form: str, smooth: bool = False,
                init: Init | None = None, epochs: tuple | None = None, carry: Carry | None = None,
                store_pred: bool = False, store_filt: bool = True) -> Pass | None:
    """The epochs, the initial state and the filter (+ RTS) over them; None when the filter
    cannot be initialised. ``init`` and ``epochs`` (:func:`build_epochs`' tuple, e.g. with
    rescaled sigmas) reuse what an earlier pass computed (the noise identification).

    ``carry``: the input is a later time chunk of a tag's sets (:class:`EkfChunks`); the pass
    starts from the carried state at an extra first epoch (its time, no ranges), which
    reports it to the chunk's sets that come before their first range. ``store_pred``: keep
    the predicted moments without smoothing (a chunked smoother's forward pass). ``store_filt``
    false (no smoothing): the filtered moments are not kept (``xs`` and ``Ps`` are 1-row
    dummies), for a pass that reads only the ranges' innovations (a likelihood)."""
    D = inp.dimension
    dz = vertical_offsets(inp.anchors, D, inp.tag_height)
    t_ep, ep_ptr, ep_set, r_set, r_anchor, r_d, r_sigma = epochs if epochs is not None else build_epochs(inp, form)
    if carry is not None:
        if smooth:
            raise ValueError("filter_pass: a smoother needs the whole recording, not a carried chunk")
        t_ep = np.concatenate([[carry.t], t_ep])
        ep_ptr = np.concatenate([[0], ep_ptr]).astype(np.int64)
        ep_set = np.concatenate([[-1], ep_set]).astype(np.int64)
        init = Init(carry.x, carry.P, -1, None, carry.t, "carried")
    elif init is None:
        init = initial_state(inp, p, dz) if len(t_ep) else None
    if init is None:
        return None
    x0, P0, k_init, init_mask = init.x0, init.P0, init.k, init.mask
    used_by_init = init_mask is not None
    kw = filter_args(inp, p, dz)
    sigma_a, model = kw["sigma_a"], kw["model"]
    r_var = r_sigma**2 * p.r_factor
    in_init = init_mask[r_set, r_anchor] if used_by_init else None
    if carry is not None:
        e0, t0 = 1, float(carry.t)
    elif used_by_init:
        if form == "normal":
            # start after the initial set; a window fit's state is carried to that set's time
            e0, t0 = k_init + 1, float(inp.t_set[k_init])
            if init.kind == "window" and t0 > init.t:
                F = transition(t0 - init.t, D)
                x0, P0 = F @ x0, F @ P0 @ F.T + process_noise(t0 - init.t, D, sigma_a, model)
        else:  # after the last range the initialisation used, from the fit's time
            e0 = int(np.nonzero(in_init)[0].max()) + 1
            t0 = float(init.t)
    else:
        e0, t0 = 0, float(t_ep[0]) if form == "separated" else float(inp.t_set[0])
    kept = store_filt or smooth   # the smoother reads the filtered moments
    out = run_filter(t_ep=t_ep, ep_ptr=ep_ptr, r_anchor=r_anchor, r_d=r_d, r_var=r_var, x0=x0, P0=P0, e0=e0, t0=t0,
                     gate=gate_threshold(p.gate_prob), loss=losses.code(p.loss), loss_c=p.c, n_iter=p.irls_iters,
                     gate_reset=p.gate_reset, reset_var=p.reset_sigma ** 2, reset_vvar=p.init_vel_sigma ** 2,
                     min_full=D if form == "normal" else 1, store_pred=smooth or store_pred,
                     ep_set=ep_set if (form == "separated" and p.robust_set) else None,
                     run0=carry.run if carry is not None else 0, store_filt=kept, **kw)
    xf, Pf, xp, Pp = out.xf, out.Pf, out.xp, out.Pp
    if carry is not None:    # the extra epoch reports the carried state
        e_first = 0
        if kept:
            xf[0], Pf[0] = x0, P0
    elif used_by_init:
        out.status[in_init] = api.USED
        # the initial set reports the initial state itself
        e_first = k_init if form == "normal" else e0 - 1
        if kept:
            xf[e_first], Pf[e_first] = x0, P0
        if smooth or store_pred:
            xp[e_first], Pp[e_first] = x0, P0
        if form == "separated":
            t_ep = t_ep.copy()
            t_ep[e_first] = t0
    else:
        e_first = 0
    xs, Ps = xf, Pf
    if smooth:
        xs, Ps = rts_nb(t_ep, xf, Pf, xp, Pp, e_first, D, sigma_a, model)
    return Pass(p, form, init, t_ep, ep_set, r_set, r_anchor, r_d, r_var, ep_ptr, e_first, out, xs, Ps, sigma_a,
                model, in_init)


def run_ekf(inp: EstimatorInput, params: dict, form: str, algorithm: str, smooth: bool = False,
            variant: str | None = None) -> EstimatorResult:
    """Run one EKF variant (and optionally the RTS smoother) on one tag's sets.

    ``variant`` (an entry of ``params.VARIANTS``) supplies the plain/robust defaults under
    the caller's ``params``; without it ``params`` is taken as it is. The same as
    :class:`EkfChunks` over one chunk."""
    ch = EkfChunks(inp, params, form, algorithm, smooth, variant)
    res = ch.run(0, inp.n_sets)
    res.extras = ch.extras()
    return res


_CUT_ROWS = 1 << 15   # sets per block in chunk_cuts (a building-day tag's (sets x anchors) floats are 83 MB each)


def chunk_cuts(inp: EstimatorInput, size: int, first: int = 0) -> list[int]:
    """Set rows where a tag's sets can be cut into time chunks of about ``size`` sets for a
    filter that carries its state from one chunk to the next (:class:`EkfChunks`), with the
    same numbers as one pass over all of them: every range time and set time before a cut is
    earlier than every one after it, so the epochs of a chunk are the whole pass's epochs
    between the cuts and a set's reporting epoch is in its own chunk or is the carried one.
    No cut at or before ``first`` (the last set the initialisation uses). -> increasing rows
    in (first, n)."""
    n = inp.n_sets
    if size <= 0 or n <= size:
        return []
    valid = inp.valid()
    row_hi, row_lo = np.empty(n), np.empty(n)   # each set's latest and earliest range time
    for a in range(0, n, _CUT_ROWS):   # a block of sets at a time: no float (sets x anchors) temporaries
        tn = inp.t_node[a:a + _CUT_ROWS]
        has_t = np.isfinite(tn) & valid[a:a + _CUT_ROWS]
        row_hi[a:a + len(tn)] = np.where(has_t, tn, -np.inf).max(axis=1)
        row_lo[a:a + len(tn)] = np.where(has_t, tn, np.inf).min(axis=1)
    t_set = inp.t_set.astype(float)
    before = np.maximum.accumulate(np.maximum(row_hi, t_set))            # max time of sets <= k
    after = np.minimum.accumulate(np.minimum(row_lo, t_set)[::-1])[::-1]  # min time of sets >= k
    ok = np.zeros(n, bool)
    ok[1:] = before[:-1] < after[1:]
    ok[: first + 1] = False
    cuts, nxt = [], size
    for k in np.flatnonzero(ok):
        if k >= nxt:
            cuts.append(int(k))
            nxt = k + size
    return cuts


class EkfChunks:
    """One EKF variant over a tag's sets in time chunks, the state carried from one chunk to
    the next (:class:`Carry`): :meth:`run` on the chunks in order, cut at
    :func:`chunk_cuts`, gives for each chunk's sets exactly the numbers one pass over the
    whole recording gives (tests/test_chunked_filter.py), holding one chunk's epochs and
    results at a time; :meth:`extras` the whole pass's summary figures. The initialisation is
    found on the whole input (it reads only its start).

    The smoother (``smooth``, :meth:`results`): the forward pass over the chunks in order, each
    chunk's epochs (filtered and predicted moments) kept in ``keep`` (a mapping, e.g. on disk),
    then the backward pass over them in reverse, each chunk's epochs followed by the next
    chunk's first epoch with its smoothed moments: exactly the one-pass smoother's numbers
    (no seam: the backward recursion is the same, only where it is held changes)."""

    def __init__(self, inp: EstimatorInput, params: dict, form: str, algorithm: str, smooth: bool = False,
                 variant: str | None = None):
        inp.validate()
        self.inp, self.form, self.algorithm, self.smooth = inp, form, algorithm, smooth
        self.p = _variant(variant, params) if variant else FilterParams.from_dict(params, ignore=("smooth", "base"))
        self.init: Init | None = None
        if (inp.n_sets > 0) if form == "normal" else bool(inp.valid().any()):   # one epoch or more
            self.init = initial_state(inp, self.p, vertical_offsets(inp.anchors, inp.dimension, inp.tag_height))
        self.carry: Carry | None = None
        self.next_row = 0
        self.resets = 0
        self.counts = np.zeros(4, np.int64)     # updates, ranges used, gated, down-weighted
        self.nis: list[np.ndarray] = []
        self.dof: list[np.ndarray] = []
        self.ll: list[np.ndarray] = []
        self.extra_params: dict[str, Any] = {}   # the caller's additions to each result's params and the extras
        self.extra_extras: dict[str, Any] = {}

    def first_row(self) -> int:
        """The last set row the initialisation uses (no cut at or before it)."""
        if self.init is None or self.init.mask is None:
            return max(self.init.k, 0) if self.init is not None else 0
        rows = np.flatnonzero(self.init.mask.any(axis=1))
        return int(max(rows.max(), self.init.k)) if len(rows) else int(self.init.k)

    def cuts(self, size: int) -> list[tuple[int, int]]:
        """The chunks (set rows lo, hi) of about ``size`` sets, in order."""
        b = [0, *chunk_cuts(self.inp, size, self.first_row()), self.inp.n_sets]
        return list(zip(b[:-1], b[1:]))

    def run(self, lo: int, hi: int) -> EstimatorResult:
        """The result for sets lo..hi-1 (``set_row`` counts from lo); chunks in order, from 0
        (a smoother: the whole input only; in chunks, :meth:`results`)."""
        whole = (lo, hi) == (0, self.inp.n_sets)
        if self.smooth and not whole:
            raise ValueError("EkfChunks.run: a smoother's chunks come from results()")
        inp, res, fp = self._forward(lo, hi, False)
        if fp is not None:
            self._result(inp, fp, res)
        return res

    def results(self, cuts: list[tuple[int, int]], keep=None):
        """Every chunk's result: yields (chunk number, lo, hi, result); a filter's in order, a
        smoother's (more than one chunk) last first, after the forward pass over all."""
        if not self.smooth or len(cuts) == 1:
            for c, (lo, hi) in enumerate(cuts):
                yield c, lo, hi, self.run(lo, hi)
            return
        keep = {} if keep is None else keep
        heads = []
        for c, (lo, hi) in enumerate(cuts):
            _, res, fp = self._forward(lo, hi, True)
            heads.append(res)
            if fp is not None:
                o = fp.out
                keep[c] = (fp.t_ep, fp.ep_set, fp.r_set, fp.r_anchor, o.xf, o.Pf, o.xp, o.Pp, o.status, o.innovation,
                           o.weight, o.nis, o.dof, np.array([fp.e_first, fp.lead]))
        D = self.inp.dimension
        kw = filter_args(self.inp, self.p, np.zeros(0))
        nxt = None   # the next chunk's first epoch: (t, x^s, P^s, x^-, P^-)
        for c in range(len(cuts) - 1, -1, -1):
            lo, hi = cuts[c]
            res = heads[c]
            if c not in keep:
                yield c, lo, hi, res
                continue
            t_ep, ep_set, r_set, r_anchor, xf, Pf, xp, Pp, st, inn, w, nis, dof, (e_first, lead) = keep.pop(c)
            xs, Ps = rts_continued(t_ep, xf, Pf, xp, Pp, int(e_first), nxt, D, kw["sigma_a"], kw["model"])
            if len(t_ep) > lead:   # the chunk's first epoch of its own, for the chunk before
                nxt = (t_ep[lead], xs[lead], Ps[lead], xp[lead], Pp[lead])
            out = _Moments(st, inn, w, nis, dof)
            fp = _Smoothed(t_ep, ep_set, int(e_first), xs, Ps, r_set, r_anchor, out, kw["sigma_a"], kw["model"],
                           int(lead))
            self._result(self.inp.rows(lo, hi), fp, res)
            yield c, lo, hi, res

    def _forward(self, lo: int, hi: int, store_pred: bool):
        """The forward pass over sets lo..hi-1 (chunks in order): -> (the chunk's input, its
        result without estimates yet, the Pass or None), the summary figures and the carry updated."""
        if lo != self.next_row:
            raise ValueError(f"EkfChunks.run: chunk from set {lo}, expected {self.next_row}")
        self.next_row = hi
        inp = self.inp if (lo, hi) == (0, self.inp.n_sets) else self.inp.rows(lo, hi)
        res = api.empty_result(self.algorithm, inp, 0)
        res.params = {**self.p.as_dict(), **self.extra_params}
        res.smoothed = self.smooth
        if self.init is None or (self.carry is None and self.form == "separated" and not inp.valid().any()):
            return inp, res, None   # (a prior's start: no epoch in this chunk, the filter starts at the first range)
        if self.carry is None:
            init = self.init if inp is self.inp else _init_rows(self.init, lo, hi)
            fp = filter_pass(inp, self.p, self.form, self.smooth and not store_pred, init=init, store_pred=store_pred)
        else:
            fp = filter_pass(inp, self.p, self.form, carry=self.carry, store_pred=store_pred)
        out = fp.out
        ok = out.dof > 0
        self.nis.append(out.nis[ok])
        self.dof.append(out.dof[ok])
        self.ll.append(-0.5 * (out.nis[ok] + out.logdet[ok] + out.dof[ok] * LOG2PI))
        self.counts += [int(ok.sum()), int((out.status == api.USED).sum()), int((out.status == api.GATED).sum()),
                        int((out.status == api.DOWNWEIGHTED).sum())]
        self.resets += int(out.resets)
        self.carry = Carry(out.xf[-1].copy(), out.Pf[-1].copy(), float(fp.t_ep[-1]), int(out.run))
        return inp, res, fp

    def _result(self, inp: EstimatorInput, fp: Pass, res: EstimatorResult) -> None:
        """A pass's per-set estimates and per-range arrays into ``res`` (the chunk's)."""
        D = inp.dimension
        n, N = inp.d.shape
        out, form = fp.out, self.form
        t_ep, ep_set, e_first, xs, Ps = fp.t_ep, fp.ep_set, fp.e_first, fp.xs, fp.Ps
        r_set, r_anchor = fp.r_set, fp.r_anchor
        e_k, dt = _sets_from_epochs(inp, t_ep, ep_set, e_first, form, fp.lead)
        rows = np.nonzero(e_k >= 0)[0]
        X = xs[e_k[rows]].copy()
        P = Ps[e_k[rows]].copy()
        # predict each reported state over its (small) dt to the set time: the filter's own
        # prediction step, compiled (a Python loop of matrix products was ~16 us a set)
        predict_rows_nb(X, P, np.ascontiguousarray(dt[rows], dtype=np.float64), D, float(fp.sigma_a), int(fp.model))
        m = len(rows)
        pos = np.zeros((m, 3))
        vel = np.zeros((m, 3))
        cov_pos = np.full((m, 3, 3), np.nan)
        cov_vel = np.full((m, 3, 3), np.nan)
        pos[:, :D] = X[:, :D]
        vel[:, :D] = X[:, D:]
        cov_pos[:, :D, :D] = P[:, :D, :D]
        cov_vel[:, :D, :D] = P[:, D:, D:]
        if D == 2:
            pos[:, 2] = inp.tag_height if inp.tag_height is not None else 0.0
            cov_pos[:, 2, 2] = cov_pos[:, 0, 2] = cov_pos[:, 2, 0] = cov_pos[:, 1, 2] = cov_pos[:, 2, 1] = 0.0
            cov_vel[:, 2, :] = cov_vel[:, :, 2] = 0.0
        # per-range arrays back to (n, N)
        status = res.status
        status[r_set, r_anchor] = out.status
        innovation = np.full((n, N), np.nan)
        innovation[r_set, r_anchor] = out.innovation
        weight = np.full((n, N), np.nan)
        weight[r_set, r_anchor] = out.weight
        # per-set NIS / counts (the carried epoch has no update)
        set_nis = np.zeros(n)
        set_dof = np.zeros(n, np.int64)
        ok = out.dof > 0
        np.add.at(set_nis, ep_set[ok], out.nis[ok])
        np.add.at(set_dof, ep_set[ok], out.dof[ok])
        n_used = (status == api.USED).sum(axis=1)
        n_rej = ((status == api.GATED) | (status == api.DOWNWEIGHTED)).sum(axis=1)
        nis = np.where(set_dof > 0, set_nis, np.nan)
        res.t = inp.t_set[rows].astype(float)
        res.set_row = rows.astype(np.int64)
        res.pos, res.vel, res.cov_pos, res.cov_vel = pos, vel, cov_pos, cov_vel
        res.nis, res.nis_dof = nis[rows], set_dof[rows]
        res.n_used, res.n_rejected = n_used[rows].astype(np.int64), n_rej[rows].astype(np.int64)
        res.status, res.innovation, res.weight = status, innovation, weight

    def extras(self) -> dict[str, Any]:
        """The whole pass's summary figures (after the last chunk): the sums over every chunk's
        epochs taken as one pass takes them (numpy's pairwise sum of the same array)."""
        if self.init is None:
            return {"initialised": False, **self.extra_extras}
        init = self.init
        nis, dof, ll = (np.concatenate(a) for a in (self.nis, self.dof, self.ll))
        tot_dof = int(dof.sum())
        ex = {
            "initialised": True, "form": self.form, "init_set_row": int(init.k), "init_t": float(init.t),
            "init": {"set": "multilateration", "window": "window"}.get(init.kind, init.kind)
            + (" (relaxed)" if init.relaxed else ""), "init_tries": int(init.tries),
            "n_updates": int(self.counts[0]), "n_ranges_used": int(self.counts[1]),
            "n_gated": int(self.counts[2]), "n_downweighted": int(self.counts[3]),
            "gate_resets": self.resets, "mean_nis_per_dof": float(nis.sum() / tot_dof) if tot_dof else None,
            "log_likelihood": float(ll.sum()) if len(ll) else None, "nis_total_dof": tot_dof,
        }
        if tot_dof:
            lo, hi = nis_interval(tot_dof)
            ex.update(nis_interval_lo=lo, nis_interval_hi=hi, nis_consistent=bool(lo <= ex["mean_nis_per_dof"] <= hi))
        return {**ex, **self.extra_extras}


def rts_continued(t_ep, xf, Pf, xp, Pp, e_first: int, nxt, dim: int, sigma_a: float, model: int):
    """:func:`~uwbloc.core.estimators.kernels.rts_nb` over one time chunk's epochs followed by
    the next chunk's first epoch, ``nxt = (t, x^s, P^s, x^-, P^-)`` (None: the last chunk),
    which is where the one-pass recursion is when it reaches them -> the chunk's (x^s, P^s)."""
    m = len(t_ep)
    if nxt is not None:
        t_ep, xf, Pf, xp, Pp = (np.concatenate([a, np.asarray(b)[None]]) for a, b in zip((t_ep, xf, Pf, xp, Pp), nxt))
    xs, Ps = rts_nb(np.ascontiguousarray(t_ep, dtype=np.float64), xf, Pf, xp, Pp, e_first, dim, sigma_a, model)
    return xs[:m], Ps[:m]


def chunked(form: str, algorithm: str):
    """A registered EKF variant's ``chunks`` factory (api.AlgorithmInfo)."""
    return lambda inp, params: EkfChunks(inp, params, form, algorithm, variant=algorithm)


def _init_rows(init: Init, lo: int, hi: int) -> Init:
    """The initialisation seen from the chunk of sets lo..hi-1 (the first: lo = 0)."""
    mask = None if init.mask is None else init.mask[lo:hi]
    return Init(init.x0, init.P0, init.k - lo, mask, init.t, init.kind, init.tries, init.relaxed)


def nis_interval(dof: int, prob: float = 0.95) -> tuple[float, float]:
    """Two-sided chi-square interval of the mean NIS per dof of ``dof`` independent scalar
    innovations of a consistent filter (chi2(dof) / dof)."""
    a = 0.5 * (1.0 - prob)
    return chi2_ppf(a, dof) / dof, chi2_ppf(1.0 - a, dof) / dof


def _variant(name: str, params: dict) -> FilterParams:
    return variant(name, params, ignore=("smooth", "base"))
