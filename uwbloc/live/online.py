"""Online EKF in separated form (thesis 6.2) and its robust variant, one range at a time.

The offline filters (:mod:`uwbloc.core.estimators.filtering`) run the whole log through
one compiled loop; here the same two numba kernels, :func:`~uwbloc.core.estimators.kernels.predict_nb`
and :func:`~uwbloc.core.estimators.kernels.update_nb`, are called step by step as each
measurement set arrives, so a pose is out as soon as its line is in. Per set:

1. each polled node's time by the slot rule of the stamp stage (thesis 6.2):
   ``t_node = t_set - (N - k + 1) * slot_s`` (k = poll position, N = nodes in the set);
2. per valid range in time order: predict over ``t_node - t_state`` (WNA, Eq. 6.4), update
   with the single range (scalar EKF update; the robust variant reweights it by its
   prior-standardised innovation and applies the re-acquisition rule of robust.py);
3. the state after the set's last range, predicted to ``t_set``, is the set's estimate
   (what the offline filter reports, so both are scored alike).

Initialisation: the first set with at least D + 1 valid ranges whose multilateration
passes the chi-square test of the offline filter (its best local minimum: online there is
no look-ahead to tell a mirror image, the offline filter's ``init_lookahead_s``); the
filter starts at the mean time of those ranges. Logs with fewer ranges per set pool the
latest range of each anchor within ``init_window_s``.

Parameters and their defaults come from the offline definition of each variant, so
``ekf-separated`` and ``ekf-separated-robust`` mean the same online and offline
(``tests/test_live.py`` checks the online estimates against the offline filters').
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from uwbloc.core.estimators import kernels
from uwbloc.core.estimators.api import EstimatorInput
from uwbloc.core.estimators.filtering import chi2_ppf
from uwbloc.core.estimators.motion import MODELS
from uwbloc.core.estimators.ranging import multilaterate, vertical_offsets

ALGORITHMS = ("ekf-separated", "ekf-separated-robust")


def variant_params(name: str, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """The offline filter's parameters of variant ``name`` (with ``overrides``), loss as an
    integer code for the kernels and its constant resolved."""
    overrides = dict(overrides or {})
    if name not in ALGORITHMS:
        raise ValueError(f"online algorithm {name!r}: known {', '.join(ALGORITHMS)}")
    try:  # the parameter record of the estimators (one place for every default)
        from uwbloc.core.estimators import losses  # lazy: optional (an older estimators layout lacks it)
        from uwbloc.core.estimators import params as P  # lazy: optional (an older estimators layout lacks it)

        p = P.variant(name, overrides).as_dict()
        p["loss_code"] = losses.CODES[p["loss"]]
    except ImportError:  # older layout: defaults in filtering.py and robust.py
        from uwbloc.core.estimators.filtering import resolve_params  # lazy: the older layout, only if the above fail
        from uwbloc.core.estimators.robust import LOSSES, ROBUST_DEFAULTS  # lazy: the older layout, as above

        base = dict(ROBUST_DEFAULTS) if name.endswith("robust") else {"gate_prob": 0.0, "loss": "none"}
        p = resolve_params({**base, **overrides})
        p["loss_code"] = LOSSES[p["loss"]]
    return p


def _n_outputs(fn) -> int:
    """Number of per-range output arrays update_nb takes (its signature has grown before)."""
    py = getattr(fn, "py_func", fn)
    names = list(inspect.signature(py).parameters)
    return len(names) - names.index("out_status")


@dataclass
class Estimate:
    """One set's online estimate."""

    algorithm: str
    tag: str
    t: float
    pos: np.ndarray                # (3,)
    vel: np.ndarray                # (3,)
    cov_pos: np.ndarray            # (3, 3)
    nis: float
    nis_dof: int
    n_used: int
    n_rejected: int
    nodes: list[str]
    innovation: list[float | None]
    status: list[str]
    init: bool = False


@dataclass
class _State:
    x: np.ndarray | None = None
    P: np.ndarray | None = None
    t: float = 0.0
    run: int = 0
    resets: int = 0
    ungated: bool = False                      # re-acquired at a set's start: its first update ungated
    args: tuple | None = None                  # (x, kernel arguments with the gate, without)
    args_set: tuple | None = None              # the same with no loss (the set's weights given)
    pool: dict = field(default_factory=dict)   # anchor column -> (t_node, d, sigma) before init


class OnlineFilter:
    """Online separated-form EKFs (one state per tag and algorithm) over fixed anchors.

    ``anchors``: (N, 3) positions (NaN = unknown: such anchors are not used), ``anchor_ids``
    their ids; ``sigma_m``: per-anchor range standard deviation (m), a scalar or (N,);
    ``params``: overrides of the filter parameters (``accel_sigma``, ...).
    """

    def __init__(self, anchors: np.ndarray, anchor_ids: list[str], sigma_m, dimension: int = 2,
                 tag_height: float | None = None, slot_s: float = 0.03,
                 algorithms: tuple[str, ...] = ALGORITHMS, params: dict[str, Any] | None = None,
                 max_distance_m: float = 500.0):
        self.k = kernels
        self.n_out = _n_outputs(kernels.update_nb)
        self.anchor_ids = list(anchor_ids)
        self.col = {a: j for j, a in enumerate(self.anchor_ids)}
        A = np.asarray(anchors, float).reshape(len(self.anchor_ids), 3)
        self.anchors_raw = A
        self.usable = np.all(np.isfinite(A[:, :2]), axis=1)
        self.anchors = np.ascontiguousarray(np.nan_to_num(A, nan=0.0))
        self.D = int(dimension)
        self.dz = vertical_offsets(A, self.D, tag_height)
        self.tag_height = tag_height
        self.slot_s = float(slot_s)
        self.max_distance_m = float(max_distance_m)
        self.sigma = np.broadcast_to(np.asarray(sigma_m, float), (len(self.anchor_ids),)).copy()
        self.algorithms = tuple(algorithms)
        self.overrides = dict(params or {})
        self.params = {a: variant_params(a, self.overrides) for a in self.algorithms}
        self.models = MODELS
        self.states: dict[tuple[str, str], _State] = {}
        self.noise_source = "configured"
        self._const: dict[str, tuple] = {}
        self._fit_cache: tuple = (None, None)
        self._predict = self._update = None     # compiled entry points, once known
        self._status0 = ["missing" if u else "anchor_unknown" for u in self.usable]
        self._scratch = (np.zeros(1, np.int64), np.zeros(1), np.zeros(1),
                         [np.zeros(1, np.int8)] + [np.zeros(1) for _ in range(self.n_out - 1)])

    # ------------------------------------------------------------------ configuration
    def set_noise(self, sigma_m=None, accel_sigma: float | None = None, source: str = "identified") -> None:
        """Switch the range sigmas and/or the acceleration sigma (e.g. after identification)."""
        if sigma_m is not None:
            s = np.asarray(sigma_m, float)
            ok = np.isfinite(s) & (s > 0)
            self.sigma = np.where(ok, s, self.sigma)
        if accel_sigma is not None and np.isfinite(accel_sigma) and accel_sigma > 0:
            self.overrides["accel_sigma"] = float(accel_sigma)
            self.params = {a: variant_params(a, self.overrides) for a in self.algorithms}
        self._const = {}
        self.noise_source = source

    # ------------------------------------------------------------------ one set
    def columns(self, nodes: list[str], mm: list[int]):
        """(columns, distances m, node times offsets) of a set's valid ranges, in poll order."""
        N = len(nodes)
        cols, dist, off = [], [], []
        for k, (nd, v) in enumerate(zip(nodes, mm)):
            j = self.col.get(nd)
            if j is None or v is None or v < 0 or not self.usable[j]:
                continue
            d = v / 1000.0
            if not (0.0 < d <= self.max_distance_m):
                continue
            cols.append(j)
            dist.append(d)
            off.append(0.0 if N == 1 else (N - k) * self.slot_s)   # slot k+1 of N: (N - (k+1) + 1)
        return cols, dist, off

    def process(self, tag: str, t_set: float, nodes: list[str], mm: list[int]) -> list[Estimate]:
        """Feed one measurement set (poll order; mm < 0 = missing); return an estimate per
        initialised algorithm."""
        cols, dist, off = self.columns(nodes, mm)
        out = []
        for alg in self.algorithms:
            st = self.states.get((tag, alg))
            if st is None:
                st = self.states[(tag, alg)] = _State()
            e = self._step(alg, st, tag, float(t_set), cols, dist, off, nodes)
            if e is not None:
                out.append(e)
        return out

    def _init(self, p, st: _State, t_set, cols, dist, off) -> tuple[list[int], float] | None:
        D = self.D
        N = len(self.anchor_ids)
        rs = np.sqrt(float(p["r_factor"]))
        d = np.full(N, np.nan)
        sg = np.full(N, np.nan)
        tn = np.full(N, np.nan)
        if len(cols) >= D + 1:
            d[cols] = dist
            sg[cols] = self.sigma[cols] * rs
            tn[cols] = t_set - np.asarray(off)
            used = list(cols)
        else:
            for j, dd, o in zip(cols, dist, off):
                st.pool[j] = (t_set - o, dd)
            win = float(p["init_window_s"])
            have = [j for j, (tt, _) in st.pool.items() if t_set - tt <= win]
            if len(have) < D + 1:
                return None
            for j in have:
                tn[j], d[j] = st.pool[j]
                sg[j] = self.sigma[j] * rs
            used = have
        key = (d.tobytes(), sg.tobytes())
        if self._fit_cache[0] == key:     # the other algorithm just fitted the same ranges
            fits = self._fit_cache[1]
        else:
            fits = multilaterate(d, sg, self.anchors_raw, self.dz, D, all_minima=True)
            self._fit_cache = (key, fits)
        m = int(np.isfinite(d).sum())
        ok = []
        for pos, cov, ssr in fits or []:
            if p.get("init_gate_prob", 0) and m > D and ssr > chi2_ppf(float(p["init_gate_prob"]), m - D):
                continue
            ok.append((np.array(pos, float), np.array(cov, float)))
        if not ok:
            return None
        pos, cov = ok[0]
        S = 2 * D
        st.x = np.zeros(S)
        st.x[:D] = pos
        st.P = np.zeros((S, S))
        st.P[:D, :D] = cov
        st.P[D:, D:] = np.eye(D) * float(p["init_vel_sigma"]) ** 2
        st.t = float(np.nanmean(tn[used])) if len(cols) >= D + 1 else float(t_set)
        st.pool.clear()
        return used, st.t

    def _consts(self, alg: str) -> tuple:
        """Per-algorithm constants of the step, computed once per parameter change."""
        c = self._const.get(alg)
        if c is None:
            p = self.params[alg]
            gate = np.inf
            if float(p["gate_prob"]) > 0:
                gate = chi2_ppf(float(p["gate_prob"]), 1)
            c = self._const[alg] = (
                float(p["accel_sigma"]) * np.sqrt(float(p["q_factor"])), self.models[p["motion_model"]], gate,
                int(p["loss_code"]), float(p["loss_c"]), int(p["irls_iters"]), int(p["gate_reset"]),
                float(p["reset_sigma"]) ** 2, float(p["init_vel_sigma"]) ** 2,
                (self.sigma ** 2 * float(p["r_factor"])).tolist())
        return c

    def _entry_points(self, x, P, D, gate, loss, loss_c, irls, sigma_a, model) -> None:
        """The kernels' compiled overloads for our argument types, called directly: numba's
        dispatcher otherwise types all 18 arguments on every call (a quarter of the time)."""
        k = self.k
        idx, dd, var, outs = self._scratch
        up = (x, P, idx, dd, var, self.anchors, self.dz, D, gate, loss, loss_c, irls, True, *outs)
        pr = (x, P, 0.0, D, sigma_a, model)
        try:
            for fn, args, name in ((k.update_nb, up, "_update"), (k.predict_nb, pr, "_predict")):
                fn.compile(tuple(fn.typeof_pyval(a) for a in args))
                sig = tuple(fn.typeof_pyval(a) for a in args)
                setattr(self, name, fn.overloads[sig].entry_point)
        except Exception:  # noqa: BLE001 - any numba API difference: the dispatchers themselves
            self._update, self._predict = k.update_nb, k.predict_nb

    def _set_arrays(self, alg, t_set, cols, dist, off, order) -> tuple:
        """A set's ranges ``order`` (indices into ``cols``, earliest first) as the offline filter's
        epochs of one range each: (t_ep, ep_ptr, r_anchor, r_d, r_var)."""
        var_j = self._consts(alg)[-1]
        return (np.array([t_set - off[i] for i in order], float), np.arange(len(order) + 1, dtype=np.int64),
                np.array([cols[i] for i in order], np.int64), np.array([dist[i] for i in order], float),
                np.array([var_j[cols[i]] for i in order], float))

    def _set_weights(self, alg, st: _State, cols, order, arrays: tuple) -> np.ndarray:
        """Robust weights of this set's ranges ``order`` (indices into ``cols``; ``arrays`` from
        :meth:`_set_arrays`) from the joint IRLS of
        :func:`~uwbloc.core.estimators.kernels.set_weights_nb` at the current state, after a
        re-acquisition that is due and with the widening they ask for
        (:func:`~uwbloc.core.estimators.kernels.set_start_nb`, as the offline filter)."""
        sigma_a, model, _, loss, loss_c, irls, gate_reset, reset_var, reset_vvar, _ = self._consts(alg)
        n = len(order)
        w = np.ones(n)
        st.run, reacq = self.k.set_start_nb(st.x, st.P, float(st.t), *arrays[:2], 0, n, *arrays[2:], self.anchors,
                                            self.dz, self.D, sigma_a, model, loss, loss_c, irls, int(st.run),
                                            gate_reset, reset_var, reset_vvar, w)
        st.resets += reacq
        st.ungated = bool(reacq)
        out = np.ones(len(cols))
        for pos_, i in enumerate(order):
            out[i] = w[pos_]
        return out

    def _reacquire(self, alg, st: _State, arrays: tuple) -> None:
        """A re-acquisition within a set (``arrays`` from :meth:`_set_arrays`;
        :func:`~uwbloc.core.estimators.kernels.reacquire_nb`, as the offline filter)."""
        _, _, _, loss, loss_c, _, _, reset_var, reset_vvar, _ = self._consts(alg)
        _, ep_ptr, r_anchor, r_d, r_var = arrays
        self.k.reacquire_nb(st.x, st.P, ep_ptr, 0, len(r_d), r_anchor, r_d, r_var, self.anchors, self.dz, self.D,
                            reset_var, reset_vvar, loss, loss_c)

    def _step(self, alg, st: _State, tag, t_set, cols, dist, off, nodes) -> Estimate | None:
        D = self.D
        k = self.k
        N = len(self.anchor_ids)
        innov: list = [None] * N
        status = list(self._status0)
        sigma_a, model, gate, loss, loss_c, irls, gate_reset, reset_var, reset_vvar, var_j = self._consts(alg)
        nis_sum, dof, n_rej = 0.0, 0, 0
        init = False
        if st.x is None:
            r = self._init(self.params[alg], st, t_set, cols, dist, off)
            if r is None:
                return None
            used, _ = r
            for j in cols:
                status[j] = "used" if j in used else "not_processed"
            init = True
        else:
            idx, dd, var, outs = self._scratch
            x, P = st.x, st.P
            if self._update is None:
                self._entry_points(x, P, D, gate, loss, loss_c, irls, sigma_a, model)
            args = st.args
            if args is None or args[0] is not x:   # the kernels' arguments, built once per state
                base = (x, P, idx, dd, var, self.anchors, self.dz, D, gate, loss, loss_c, irls)
                args = st.args = (x, base + (True, *outs), base + (False, *outs))
            upd, pred = self._update, self._predict
            o_status, o_innov = outs[0], outs[1]
            # earliest range first: the largest offset before t_set (poll order already is)
            order = range(len(cols)) if all(off[i] >= off[i + 1] for i in range(len(off) - 1)) \
                else sorted(range(len(cols)), key=lambda i: -off[i])
            wset = None
            if loss > 0 and len(cols) > 1 and self.params[alg].get("robust_set"):
                # the set's weights before any of its ranges updates (as the offline filter:
                # kernels.set_weights_nb), then R / w and no per-range loss
                set_arrays = self._set_arrays(alg, t_set, cols, dist, off, order)
                wset = self._set_weights(alg, st, cols, order, set_arrays)
                if st.args_set is None or st.args_set[0] is not x:
                    base0 = (x, P, idx, dd, var, self.anchors, self.dz, D, gate, 0, loss_c, 1)
                    st.args_set = (x, base0 + (True, *outs), base0 + (False, *outs))
                args = st.args_set
            for i in order:
                j = cols[i]
                tn = t_set - off[i]
                dt = tn - st.t
                if dt > 0:
                    pred(x, P, dt, D, sigma_a, model)
                    st.t = tn
                a_up = args[1]
                if st.ungated:   # re-acquired at the set's start (kernels.set_start_nb)
                    a_up = args[2]
                    st.ungated = False
                if gate_reset > 0 and st.run >= gate_reset:
                    a_up = args[2]
                    st.resets += 1
                    st.run = 0
                    if wset is not None:   # within a set: the set's ranges may re-fit (as filter_epochs)
                        self._reacquire(alg, st, set_arrays)
                    else:
                        for a in range(D):
                            P[a, a] += reset_var
                            P[D + a, D + a] += reset_vvar
                idx[0] = j
                dd[0] = dist[i]
                var[0] = var_j[j] if wset is None else var_j[j] / wset[i]
                nv, nd, _, nf = upd(*a_up)
                code = o_status.item(0)
                if wset is not None and code == 0:
                    code = 3 if wset[i] < self.k.FULL_WEIGHT else 0
                    nf = 0 if code == 3 else 1
                st.run = st.run + 1 if nf < 1 else 0
                innov[j] = o_innov.item(0)
                status[j] = _STATUS.get(code, "not_processed")
                if code == 2 or code == 3:
                    n_rej += 1
                if nd > 0:
                    nis_sum += nv
                    dof += nd
        # report: the state predicted to the set's time (mean and covariance)
        dt = t_set - st.t
        if dt > 0:
            x = st.x.copy()
            P = st.P.copy()
            (self._predict or k.predict_nb)(x, P, dt, D, sigma_a, model)
        else:
            x, P = st.x, st.P
        cov = np.zeros((3, 3))
        cov[:D, :D] = P[:D, :D]
        if D == 2:
            pos = np.array([x[0], x[1], self.tag_height if self.tag_height is not None else 0.0])
            vel = np.array([x[2], x[3], 0.0])
        else:
            pos, vel = x[:3].copy(), x[3:].copy()
        n_used = status.count("used")
        return Estimate(alg, tag, t_set, pos, vel, cov, nis_sum if dof else float("nan"), dof, n_used, n_rej,
                        self.anchor_ids, innov, status, init)


_STATUS = {0: "used", 2: "gated", 3: "downweighted"}


class SetBuffer:
    """The sets of one tag seen so far, as the offline estimators' input (for the noise
    identification, and for checking the online filter against the offline one)."""

    def __init__(self, anchor_ids: list[str], max_sets: int | None = None):
        self.anchor_ids = list(anchor_ids)
        self.col = {a: j for j, a in enumerate(self.anchor_ids)}
        self.t: list[float] = []
        self.rows: list[np.ndarray] = []
        self.slots: list[np.ndarray] = []
        self.max_sets = max_sets

    def add(self, t_set: float, nodes: list[str], mm: list[int], max_distance_m: float = 500.0) -> None:
        N = len(self.anchor_ids)
        d = np.full(N, np.nan)
        off = np.full(N, np.nan)
        n = len(nodes)
        for k, (nd, v) in enumerate(zip(nodes, mm)):
            j = self.col.get(nd)
            if j is None:
                continue
            off[j] = 0.0 if n == 1 else (n - k)
            if v is not None and v >= 0 and 0 < v / 1000.0 <= max_distance_m:
                d[j] = v / 1000.0
        self.t.append(float(t_set))
        self.rows.append(d)
        self.slots.append(off)
        if self.max_sets and len(self.t) > self.max_sets:
            del self.t[0], self.rows[0], self.slots[0]

    def copy(self) -> "SetBuffer":
        c = SetBuffer(self.anchor_ids, self.max_sets)
        c.t, c.rows, c.slots = list(self.t), list(self.rows), list(self.slots)
        return c

    @property
    def span_s(self) -> float:
        return self.t[-1] - self.t[0] if len(self.t) > 1 else 0.0

    def estimator_input(self, tag: str, anchors: np.ndarray, sigma, dimension: int = 2,
                        tag_height: float | None = None, slot_s: float = 0.03):
        t = np.asarray(self.t)
        d = np.vstack(self.rows) if self.rows else np.zeros((0, len(self.anchor_ids)))
        off = np.vstack(self.slots) if self.slots else d.copy()
        t_node = np.where(np.isfinite(d), t[:, None] - off * slot_s, np.nan)
        N = len(self.anchor_ids)
        sig = np.broadcast_to(np.asarray(sigma, float), (N,))
        A = np.asarray(anchors, float)
        return EstimatorInput(tag=tag, t_set=t, t_node=t_node, d=d, sigma=np.tile(sig, (len(t), 1)),
                              anchors=A, anchor_known=np.all(np.isfinite(A[:, :2]), axis=1),
                              anchor_ids=list(self.anchor_ids), dimension=dimension, tag_height=tag_height,
                              slot_s=slot_s, set_index=np.arange(len(t), dtype=np.int64))


def identify(buf: SetBuffer, tag: str, anchors, sigma, dimension=2, tag_height=None, slot_s=0.03,
             params: dict[str, Any] | None = None):
    """The offline path's noise identification on the data so far, when the estimators
    provide it (``uwbloc.core.estimators.noise.identify_noise``): -> (sigma_m (N,),
    accel_sigma), ``"no_result"`` when it could not identify (e.g. the filter could not be
    started on the data), or None when the function does not exist."""
    try:
        from uwbloc.core.estimators.noise import identify_noise  # lazy: optional (the estimators may lack it)
    except ImportError:
        return None
    inp = buf.estimator_input(tag, anchors, sigma, dimension, tag_height, slot_s)
    names = inspect.signature(identify_noise).parameters
    kw: dict[str, Any] = {}
    if "form" in names:
        kw["form"] = "separated"
    if "params" in names and params:
        kw["params"] = {k: v for k, v in params.items() if k in ("accel_sigma", "motion_model", "q_factor")}
    res = identify_noise(inp, **kw)
    if res is None:
        return "no_result"
    return np.asarray(res.sigma_m, float), float(res.accel_sigma)
