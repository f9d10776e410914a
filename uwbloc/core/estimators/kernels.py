"""Every numba-compiled loop of the estimators, in one module.

numba's on-disk cache (``cache=True``) keys a compiled function on *its own* source file,
so a kernel that calls a kernel from another file keeps running the stale callee after
that file changes. Keeping all kernels in this one file makes any edit recompile all of
them. The maths of each kernel is documented in the module that uses it:

- :func:`predict_nb`             motion.py (WNA prediction, Eqs. 6.2-6.4)
- :func:`range_and_jacobian_nb`  ranging.py (Eqs. 6.5, 6.7)
- :func:`weight_nb`              robust.py (Huber / Geman-McClure IRLS weights)
- :func:`update_nb`              ekf_normal.py (batch update; gating and IRLS: robust.py)
- :func:`filter_epochs`          filtering.py (the predict/update loop over epochs)
- :func:`rts_nb`                 rts.py (RTS backward pass; also the smoothing bound's)
- :func:`bound_forward_nb`       pcrlb.py (the PCRLB's covariance recursion along the truth)
- :func:`grid_kernel`            tuning.py (G filters in one call)

Why numba: the filters are sequential recursions (each step needs the previous posterior),
so numpy cannot vectorise them over time; a plain-Python loop with small numpy matrices
costs tens of microseconds per step (as filterpy does), the compiled loop about one.
Every kernel is compiled ``nogil``: it touches no Python object, so a thread can run one
while the interpreter goes on (the localize stage sets the next tags' noise up in threads
while it estimates the current one: ``uwbloc.pipeline.localize._set_up_ahead``).
"""

from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np

# A range whose final robust weight is below this counts as down-weighted (status 3,
# "downweighted"; not "fully used" for the re-acquisition rule), in every estimator: the
# filters' kernels here, the online filter (uwbloc.live.online) and the batch smoothers. It
# lives in this file because numba freezes a global into the compiled (and cached) kernel:
# the cache is invalidated by this file's changes, not by another module's.
FULL_WEIGHT = 0.5

@nb.njit(cache=True, nogil=True)
def predict_nb(x, P, dt, dim, sigma_a, model):
    """In place: x <- F x, P <- F P F^T + Q (explicit loops: F is identity plus a dt block)."""
    S = 2 * dim
    q = sigma_a * sigma_a
    if model == 0:
        qa, qb, qc = q * dt**4 / 4.0, q * dt**3 / 2.0, q * dt**2
    else:
        qa, qb, qc = q * dt**3 / 3.0, q * dt**2 / 2.0, q * dt
    for i in range(dim):
        x[i] += dt * x[dim + i]
    # P <- F P  (rows i < dim get dt * row dim+i added)
    for i in range(dim):
        for j in range(S):
            P[i, j] += dt * P[dim + i, j]
    # P <- P F^T (columns j < dim get dt * column dim+j added)
    for j in range(dim):
        for i in range(S):
            P[i, j] += dt * P[i, dim + j]
    for i in range(dim):
        P[i, i] += qa
        P[i, dim + i] += qb
        P[dim + i, i] += qb
        P[dim + i, dim + i] += qc


@nb.njit(cache=True, nogil=True)
def predict_rows_nb(X, P, dt, dim, sigma_a, model):
    """In place, row by row: (X[i], P[i]) predicted over dt[i] where dt[i] > 0 (the reported
    states to their set times; a Python loop of matrix products cost ~16 us a set)."""
    for i in range(X.shape[0]):
        if dt[i] > 0:
            predict_nb(X[i], P[i], dt[i], dim, sigma_a, model)


@nb.njit(cache=True, nogil=True)
def range_and_jacobian_nb(x, anchors, dz, j, dim, Hrow):
    """Return h_j(x); write dh_j/dx into Hrow (length 2*dim, velocity part zero)."""
    r2 = 0.0
    for i in range(dim):
        di = x[i] - anchors[j, i]
        r2 += di * di
    if dim == 2:
        r2 += dz[j] * dz[j]
    r = np.sqrt(r2)
    rr = r if r > 1e-9 else 1e-9
    for i in range(2 * dim):
        Hrow[i] = 0.0
    for i in range(dim):
        Hrow[i] = (x[i] - anchors[j, i]) / rr
    return r


@nb.njit(cache=True, nogil=True)
def weight_nb(r, loss, c):
    """IRLS weight psi(r)/r for a standardised residual r: losses.py's ``weight`` with its
    integer codes (0 none, 1 Huber, 2 Geman-McClure, 3 Hampel (c, 2c, 4c))."""
    a = abs(r)
    if loss == 1:
        return 1.0 if a <= c else c / a
    if loss == 2:
        u = r / c
        return 1.0 / ((1.0 + u * u) * (1.0 + u * u))
    if loss == 3:
        if a <= c:
            return 1.0
        b = 2.0 * c
        cc = 4.0 * c
        if a <= b:
            return c / a
        if a <= cc:
            return c * (cc - a) / ((cc - b) * a)
        return 0.0
    return 1.0


@nb.njit(cache=True, nogil=True)
def _scalar_pass(x0, P0, H, y, var, v0, m, w, keep, S_, xo, Po, PHt):
    """Kalman update of (x0, P0) with the kept ranges, processed one scalar at a time.

    With R diagonal and every H_j, y_j taken at the prior x^- (no re-linearisation), the
    sequential scalar updates give exactly the batch update x^+ = x^- + K y,
    P^+ = (I - K H) P^- (I - K H)^T + K R K^T of ekf_normal.py (a standard identity), with no
    matrix inverse; the innovation y_j is corrected for the earlier steps,
    y_j' = y_j - H_j (x - x^-), and yields the batch NIS and log det S as
    sum y_j'^2 / s_j' and sum log s_j' (innovations decomposition). Writes (xo, Po);
    returns (nis, logdet). The first ``m`` rows of ``H``, ``y``, ``w``, ``keep`` are the set's
    (scratch buffers may be longer); its variances are ``var[v0:v0 + m]``.
    """
    for a in range(S_):
        xo[a] = x0[a]
        for b in range(S_):
            Po[a, b] = P0[a, b]
    nis = 0.0
    logdet = 0.0
    for k in range(m):
        if not keep[k]:
            continue
        r = var[v0 + k] / w[k]
        yy = y[k]
        for a in range(S_):
            yy -= H[k, a] * (xo[a] - x0[a])
        s = r
        for a in range(S_):
            acc = 0.0
            for b in range(S_):
                acc += Po[a, b] * H[k, b]
            PHt[a] = acc
            s += H[k, a] * acc
        for a in range(S_):
            xo[a] += PHt[a] * yy / s
        for a in range(S_):
            for b in range(S_):
                Po[a, b] -= PHt[a] * PHt[b] / s
        nis += yy * yy / s
        logdet += np.log(s)
    return nis, logdet


@nb.njit(cache=True, nogil=True)
def update_nb(x, P, idx, d, var, anchors, dz, dim, gate, loss, loss_c, n_iter, use_gate,
              out_status, out_innov, out_weight, out_rnis, out_s):
    """EKF update of (x, P) in place with the ranges d[k] to anchors idx[k] (one set).

    var: measurement variances (already scaled by r_factor). gate: chi-square threshold on
    each range's scalar NIS (inf = off; use_gate False suspends it). Writes per-range
    status (0 used, 2 gated, 3 downweighted), innovation, weight, scalar NIS and the prior
    innovation variance s_k = H_k P^- H_k^T + var_k (unweighted: the noise identification's
    likelihood uses it).
    Returns (nis, dof, logdet S, n_full) of the update (zeros when nothing was used);
    n_full = ranges used with weight >= FULL_WEIGHT (0.5). The maths: ekf_normal.py (batch form, computed
    as sequential scalar updates: :func:`_scalar_pass`) and robust.py (gate, IRLS).

    This is the one-set entry point (the online filter's): it allocates the work arrays and
    calls :func:`update_span_nb`, which the filter loops call with buffers they reuse.
    """
    S_ = 2 * dim
    m = idx.shape[0]
    return update_span_nb(x, P, 0, m, idx, d, var, 0, anchors, dz, dim, gate, loss, loss_c, n_iter, use_gate,
                          out_status, out_innov, out_weight, out_rnis, out_s, *update_scratch(m, S_))


@nb.njit(cache=True, nogil=True)
def update_scratch(m, S_):
    """Work arrays of :func:`update_span_nb` for sets of up to ``m`` ranges."""
    return (np.zeros((max(m, 1), S_)), np.zeros(max(m, 1)), np.ones(max(m, 1)), np.zeros(max(m, 1), dtype=np.bool_),
            np.zeros(S_), np.empty(S_), np.empty((S_, S_)), np.empty(S_))


@nb.njit(cache=True, nogil=True)
def epoch_scratch(ep_ptr, e0, S_):
    """:func:`update_scratch` for the largest of epochs e0.. (ranges ``ep_ptr[e]:ep_ptr[e + 1]``)."""
    m = 1
    for e in range(e0, ep_ptr.shape[0] - 1):
        m = max(m, ep_ptr[e + 1] - ep_ptr[e])
    return update_scratch(m, S_)


@nb.njit(cache=True, nogil=True)
def update_span_nb(x, P, a0, b0, r_anchor, r_d, var, v0, anchors, dz, dim, gate, loss, loss_c, n_iter, use_gate,
                   out_status, out_innov, out_weight, out_rnis, out_s, H, y, w, keep, hrow, xo, Po, PHt):
    """:func:`update_nb` on the ranges ``a0:b0`` of whole arrays (``r_anchor``, ``r_d`` and the
    outputs; their variances ``var[v0:v0 + b0 - a0]``), with work arrays from
    :func:`update_scratch`. The same arithmetic in the same order: a filter pass calls it once
    per epoch without slicing its arrays or allocating (the noise identification's passes,
    separated form, took about a quarter less time without them: 0.18-0.21 -> 0.13-0.15 s a
    tag of 1000 simulated sets)."""
    S_ = 2 * dim
    m = b0 - a0
    for k in range(m):
        w[k] = 1.0
        keep[k] = False
    nk = 0
    for k in range(m):
        h = range_and_jacobian_nb(x, anchors, dz, r_anchor[a0 + k], dim, hrow)
        y[k] = r_d[a0 + k] - h
        s = var[v0 + k]
        for a in range(S_):
            H[k, a] = hrow[a]
        for a in range(dim):
            for b in range(dim):
                s += hrow[a] * P[a, b] * hrow[b]
        out_innov[a0 + k] = y[k]
        out_rnis[a0 + k] = y[k] * y[k] / s
        out_s[a0 + k] = s
        if use_gate and out_rnis[a0 + k] > gate:
            out_status[a0 + k] = 2
            out_weight[a0 + k] = 0.0
        else:
            keep[k] = True
            nk += 1
            if loss > 0:
                # prior-standardised weight: kept by a lone range (no redundancy for the
                # posterior residual to judge it by), replaced by IRLS otherwise
                wa = weight_nb(y[k] / np.sqrt(s), loss, loss_c)
                w[k] = wa if wa > 1e-12 else 1e-12
    if nk == 0:
        return 0.0, 0, 0.0, 0
    if loss > 0 and nk > 1:
        for k in range(m):
            w[k] = 1.0
    iters = n_iter if (loss > 0 and nk > 1) else 1
    nis = 0.0
    logdet = 0.0
    for it in range(iters):
        nis, logdet = _scalar_pass(x, P, H, y, var, v0, m, w, keep, S_, xo, Po, PHt)
        if it < iters - 1:
            for k in range(m):
                if keep[k]:
                    e = y[k]
                    for a in range(S_):
                        e -= H[k, a] * (xo[a] - x[a])
                    wa = weight_nb(e / np.sqrt(var[v0 + k]), loss, loss_c)
                    w[k] = wa if wa > 1e-12 else 1e-12
    for a in range(S_):
        x[a] = xo[a]
        for b in range(S_):
            P[a, b] = 0.5 * (Po[a, b] + Po[b, a])
    n_full = 0
    for k in range(m):
        if keep[k]:
            out_weight[a0 + k] = w[k]
            out_status[a0 + k] = 0 if w[k] >= FULL_WEIGHT else 3
            if w[k] >= FULL_WEIGHT:
                n_full += 1
    return nis, nk, logdet, n_full


@nb.njit(cache=True, nogil=True)
def set_start_nb(x, P, t_now, t_ep, ep_ptr, e_lo, e_hi, r_anchor, r_d, r_var, anchors, dz, dim, sigma_a, model,
                 loss, loss_c, n_iter, run, gate_reset, reset_var, reset_vvar, w_out):
    """The robust separated-form filter (``robust_set``) before the ranges of epochs
    e_lo..e_hi-1 of a set update (x, P) at ``t_now``, ``run`` updates lost in a row: a
    re-acquisition that is due (``gate_reset``, robust.py) happens first
    (:func:`reacquire_nb`), so that the ranges are judged against the widened prior, not the
    stale one that rejected them; then their weights into ``w_out`` (:func:`set_weights_nb`)
    and the widening they ask for (a manoeuvre: P / lam). Called at a set's start by the
    offline filter and the live one. (A filter lost within a set re-acquires there with
    :func:`reacquire_nb` alone, on the whole set's ranges: the rest of the set keeps its
    weights, since judging a few ranges again under the wide prior let NLOS ones take over: 30 %
    NLOS, 8 anchors, seeds 12061-12065, 0.052 -> 0.114 m.) -> (run, 1 if it re-acquired: the
    caller suspends the gate once)."""
    reacq = 0
    if gate_reset > 0 and run >= gate_reset:
        reacq = 1
        run = 0
        reacquire_nb(x, P, ep_ptr, e_lo, e_hi, r_anchor, r_d, r_var, anchors, dz, dim, reset_var, reset_vvar, loss,
                     loss_c)
    lam = set_weights_nb(x, P, t_now, t_ep, ep_ptr, e_lo, e_hi, r_anchor, r_d, r_var, anchors, dz, dim, sigma_a,
                         model, loss, loss_c, n_iter, w_out)
    if lam < 1.0:   # the set says the prior was wrong (a manoeuvre): widen it
        for i in range(2 * dim):
            for j in range(2 * dim):
                P[i, j] /= lam
    return run, reacq


@nb.njit(cache=True, nogil=True)
def reacquire_nb(x, P, ep_ptr, e_lo, e_hi, r_anchor, r_d, r_var, anchors, dz, dim, reset_var, reset_vvar, loss,
                 loss_c):
    """Re-acquisition before the ranges of epochs e_lo..e_hi-1: the position prior widened by
    ``reset_var`` and the velocity's by ``reset_vvar`` (robust.py), and, when there are more
    of those ranges than the state has dimensions, the position moved to their own robust
    fit if that lies beyond the widening's reach (more than ``reset_sigma`` from x) and more
    of the ranges agree with it than with x, more than half of them. The fit: Gauss-Newton
    least squares from x (the ranges taken at once), then IRLS with the filter's loss; a
    range agrees with a position when its loss weight there is at least FULL_WEIGHT. Why: a
    filter lost by more than the widening sees every range as an outlier even under the
    widened prior and stays lost (seen: 100-150 m off, 41 re-acquisitions in a row, on a fast
    tag reflected at the walls of a 30 m room); nearer, the widened prior lets the ranges
    decide. The least-squares fit alone was not enough of a test: it explains the ranges
    better than x always, and one heavy NLOS excess drags it metres away (8 anchors, 15 %
    Lomax(1) NLOS, seed 12104: 0.030 -> 0.279 m with it)."""
    a0 = ep_ptr[e_lo]
    m = ep_ptr[e_hi] - a0
    for i in range(dim):
        P[i, i] += reset_var
        P[dim + i, dim + i] += reset_vvar
    if m <= 2 * dim:   # as many ranges as the state has dimensions fit a wrong point as well (set_weights_nb)
        return
    p = x.copy()
    hrow = np.zeros(2 * dim)
    A = np.empty((dim, dim))
    g = np.empty(dim)
    C = np.empty((dim, dim))
    dp = np.empty(dim)
    robust = False   # least-squares steps until converged (20 at most), then 10 reweighted ones
    n_rob = 0
    for it in range(30):
        if it >= 20:
            robust = True
        if robust:
            n_rob += 1
            if n_rob > 10:
                break
        for i in range(dim):
            g[i] = 0.0
            for j in range(dim):
                A[i, j] = 0.0
        for k in range(a0, a0 + m):
            r = r_d[k] - range_and_jacobian_nb(p, anchors, dz, r_anchor[k], dim, hrow)
            c = 1.0 / r_var[k]
            if robust:
                c *= max(weight_nb(r / np.sqrt(r_var[k]), loss, loss_c), 1e-12)
            for i in range(dim):
                g[i] += c * hrow[i] * r
                for j in range(dim):
                    A[i, j] += c * hrow[i] * hrow[j]
        if not _cholesky(A, C):
            return
        _cholesky_solve(C, g, dp)
        step = 0.0
        for i in range(dim):
            p[i] += dp[i]
            step += dp[i] * dp[i]
        if step < 1e-8:
            robust = True
    agree_p = 0
    agree_x = 0
    for k in range(a0, a0 + m):
        sd = np.sqrt(r_var[k])
        if weight_nb((r_d[k] - range_and_jacobian_nb(p, anchors, dz, r_anchor[k], dim, hrow)) / sd, loss,
                     loss_c) >= FULL_WEIGHT:
            agree_p += 1
        if weight_nb((r_d[k] - range_and_jacobian_nb(x, anchors, dz, r_anchor[k], dim, hrow)) / sd, loss,
                     loss_c) >= FULL_WEIGHT:
            agree_x += 1
    moved = 0.0
    for i in range(dim):
        moved += (p[i] - x[i]) ** 2
    if moved > reset_var and agree_p > agree_x and 2 * agree_p > m:
        for i in range(dim):
            x[i] = p[i]


@nb.njit(cache=True, nogil=True)
def set_weights_nb(x, P, t_now, t_ep, ep_ptr, e_lo, e_hi, r_anchor, r_d, r_var, anchors, dz, dim, sigma_a, model,
                   loss, loss_c, n_iter, w_out):
    """Robust weights of one set's ranges (epochs e_lo..e_hi-1, each at its own time) from a
    joint IRLS over the set, before any of them updates the state: the ranges are linearised
    at the prior mean carried to their own times, ``y_k = H_k F_k dx + v_k`` with ``dx`` the
    state error at ``t_now`` (prior ``P``) and ``v_k ~ N(0, var_k + H_k Q_k H_k^T)`` (the
    process noise from ``t_now`` to the range's time, its correlation between ranges
    neglected), and the weights are the loss's on the posterior residuals standardised by
    ``sqrt(var_k + H_k Q_k H_k^T)``, their noise without the state's uncertainty (the normal
    form's IRLS, whose ranges have no Q_k, uses ``sqrt(var_k)``). A range is judged by the other ranges of its
    set, which a lone prior-standardised innovation cannot do. Writes w_out[a:b]; returns the
    factor ``lam`` (<= 1) on the prior's information that the set supports: below 1 when most of
    the set disagrees with the prior but agrees with itself once the prior is widened (a
    manoeuvre, e.g. a turn at a wall), and the caller then divides P by it."""
    S_ = 2 * dim
    a0 = ep_ptr[e_lo]
    m = ep_ptr[e_hi] - a0
    Ht = np.zeros((m, S_))
    y = np.zeros(m)
    V = np.zeros(m)
    hrow = np.zeros(S_)
    xi = np.empty(S_)
    Qi = np.zeros((S_, S_))
    for ee in range(e_lo, e_hi):
        dt = t_ep[ee] - t_now
        if dt < 0.0:
            dt = 0.0
        for i in range(S_):
            xi[i] = x[i]
            for j in range(S_):
                Qi[i, j] = 0.0
        predict_nb(xi, Qi, dt, dim, sigma_a, model)   # xi = F x, Qi = F 0 F^T + Q = Q(dt)
        for k in range(ep_ptr[ee], ep_ptr[ee + 1]):
            kk = k - a0
            h = range_and_jacobian_nb(xi, anchors, dz, r_anchor[k], dim, hrow)
            y[kk] = r_d[k] - h
            q = 0.0
            for i in range(dim):
                for j in range(dim):
                    q += hrow[i] * Qi[i, j] * hrow[j]
            V[kk] = r_var[k] + q
            # H F: position part hrow, velocity part dt * hrow (F = [[I, dt I], [0, I]])
            for i in range(dim):
                Ht[kk, i] = hrow[i]
                Ht[kk, dim + i] = dt * hrow[i]
    w = np.ones(m)
    C = np.empty((S_, S_))
    Pinv = np.empty((S_, S_))
    if _cholesky(P, C):
        e_i = np.empty(S_)
        col = np.empty(S_)
        for j in range(S_):
            for i in range(S_):
                e_i[i] = 1.0 if i == j else 0.0
            _cholesky_solve(C, e_i, col)
            for i in range(S_):
                Pinv[i, j] = col[i]
    else:
        Pinv = np.linalg.inv(P)
    dx = np.empty(S_)
    m2 = _set_irls(Pinv, 1.0, Ht, y, V, m, S_, loss, loss_c, n_iter, w, C, dx)
    lam = 1.0
    if m > S_ and 2 * _n_full(w, m) < m and m2 > S_:
        # Most of the set disagrees with the prior: a manoeuvre the motion model did not predict
        # (the prior is wrong), or outliers among the ranges? A set with more ranges than the
        # state has dimensions can tell (fewer can fit any outlier). Its weights again, with the
        # prior's information scaled by lam so that the unweighted fit's shift, under that
        # widened prior, is as far from the prior as the state's dimension (covariance matching,
        # a few fixed-point steps). If then most ranges agree and the set's likelihood prefers
        # the wide prior (_set_loglik: a few outliers lose more under it than they gain), the
        # prior was wrong, and the caller widens P by 1 / lam before the set's updates.
        w2 = np.empty(m)
        lam2 = S_ / m2
        for _ in range(4):   # the fixed point: the shift under the widened prior itself at that distance
            lam2 = min(1.0, S_ / max(_set_irls(Pinv, lam2, Ht, y, V, m, S_, loss, loss_c, 1, w2, C, dx), 1e-300))
        _set_irls(Pinv, lam2, Ht, y, V, m, S_, loss, loss_c, n_iter, w2, C, dx)
        if 2 * _n_full(w2, m) > m and _set_loglik(P, lam2, Ht, y, V, m, S_) > _set_loglik(P, 1.0, Ht, y, V, m, S_):
            lam = lam2
            for kk in range(m):
                w[kk] = w2[kk]
    for kk in range(m):
        w_out[a0 + kk] = w[kk]
    return lam


@nb.njit(cache=True, nogil=True)
def _set_loglik(P, lam, Ht, y, V, m, S_):
    """The set's contaminated-Gaussian log-likelihood (as the noise identification's, per range:
    log[N(y; 0, s) + N(3 sqrt(V); 0, V)], s = H (P / lam) H^T + V) under the prior P / lam."""
    ll = 0.0
    for kk in range(m):
        q = 0.0
        for i in range(S_):
            for j in range(S_):
                q += Ht[kk, i] * P[i, j] * Ht[kk, j]
        s = q / lam + V[kk]
        a = -0.5 * y[kk] * y[kk] / s - 0.5 * np.log(s)
        b = -4.5 - 0.5 * np.log(V[kk])
        ll += max(a, b) + np.log1p(np.exp(-abs(a - b)))
    return ll


@nb.njit(cache=True, nogil=True)
def _n_full(w, m):
    n = 0
    for k in range(m):
        if w[k] >= FULL_WEIGHT:
            n += 1
    return n


@nb.njit(cache=True, nogil=True)
def _set_irls(Pinv, lam, Ht, y, V, m, S_, loss, loss_c, n_iter, w, C, dx):
    """The joint IRLS of :func:`set_weights_nb` with the prior information ``lam * Pinv``:
    weights into ``w`` (starting from ones); returns the prior Mahalanobis distance squared of
    the first, unweighted solution (dx^T Pinv dx)."""
    for kk in range(m):
        w[kk] = 1.0
    L = np.empty((S_, S_))
    g = np.empty(S_)
    m2 = 0.0
    for it in range(n_iter):
        for i in range(S_):
            g[i] = 0.0
            for j in range(S_):
                L[i, j] = lam * Pinv[i, j]
        for kk in range(m):
            c = w[kk] / V[kk]
            for i in range(S_):
                g[i] += c * Ht[kk, i] * y[kk]
                for j in range(S_):
                    L[i, j] += c * Ht[kk, i] * Ht[kk, j]
        if _cholesky(L, C):
            _cholesky_solve(C, g, dx)
        else:
            dx[:] = np.linalg.solve(L, g)
        if it == 0:
            for i in range(S_):
                for j in range(S_):
                    m2 += dx[i] * Pinv[i, j] * dx[j]
        for kk in range(m):
            e = y[kk]
            for i in range(S_):
                e -= Ht[kk, i] * dx[i]
            wa = weight_nb(e / np.sqrt(V[kk]), loss, loss_c)
            w[kk] = wa if wa > 1e-12 else 1e-12
    return m2


@nb.njit(cache=True, nogil=True)
def _cholesky(A, C):
    """Lower Cholesky factor of the symmetric ``A`` into ``C``; False when ``A`` is not
    numerically positive definite. Written out because numba's ``np.linalg`` calls (LAPACK
    through copies and checks) cost more than the 4x4 / 6x6 algebra itself: without them the
    robust separated filter takes about a third less time per set (6.6 -> 4.1 us)."""
    n = A.shape[0]
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= C[j, k] * C[j, k]
        if not s > 0.0:
            return False
        d = np.sqrt(s)
        C[j, j] = d
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= C[i, k] * C[j, k]
            C[i, j] = s / d
    return True


@nb.njit(cache=True, nogil=True)
def _cholesky_solve(C, b, out):
    """``out`` = A^-1 b for A = C C^T (``C`` from :func:`_cholesky`)."""
    n = C.shape[0]
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= C[i, k] * out[k]
        out[i] = s / C[i, i]
    for i in range(n - 1, -1, -1):
        s = out[i]
        for k in range(i + 1, n):
            s -= C[k, i] * out[k]
        out[i] = s / C[i, i]


@nb.njit(cache=True, nogil=True)
def filter_epochs(t_ep, ep_ptr, r_anchor, r_d, r_var, anchors, dz, dim, x0, P0, e0, t0,
                  sigma_a, model, gate, loss, loss_c, n_iter, gate_reset, reset_var, reset_vvar, min_full, store_pred,
                  ep_set, by_set, run0, store_filt):
    """Predict/update over epochs e0..E-1 starting from (x0, P0) at time t0, with ``run0``
    updates already lost in a row (the re-acquisition counter a chunk carries to the next).

    Per epoch e (time t_e, ranges ep_ptr[e]:ep_ptr[e+1]):

        x^- = F(dt) x,  P^- = F(dt) P F(dt)^T + Q(dt),   dt = t_e - t_{e-1}    (predict_nb, Eq. 6.4)
        x, P = update_nb(x^-, P^-, ranges of e)                                  (Eqs. 6.5-6.8)

    with the re-acquisition rule of robust.py (``gate_reset``). Call it through
    :func:`run_filter` (keywords in, :class:`FilterOutput` out). ``store_filt`` false: the
    filtered moments are not kept (1-row dummies; a likelihood pass reads only the ranges'
    innovations and variances).
    """
    E = t_ep.shape[0]
    M = r_d.shape[0]
    S_ = 2 * dim
    Ef = E if store_filt else 1
    xf = np.full((Ef, S_), np.nan)
    Pf = np.full((Ef, S_, S_), np.nan)
    Ep = E if store_pred else 1
    xp = np.full((Ep, S_), np.nan)
    Pp = np.full((Ep, S_, S_), np.nan)
    status = np.full(M, 4, dtype=np.int8)
    innov = np.full(M, np.nan)
    weight = np.full(M, np.nan)
    rnis = np.full(M, np.nan)
    rs = np.full(M, np.nan)
    nis = np.full(E, np.nan)
    dof = np.zeros(E, dtype=np.int64)
    logdet = np.zeros(E)
    x = x0.copy()
    P = P0.copy()
    t_prev = t0
    run = run0
    ungated = False
    resets = 0
    wset = np.ones(M)
    H, y, w, keep, hrow, xo, Po, PHt = epoch_scratch(ep_ptr, e0, S_)
    vw = np.empty(H.shape[0])
    set_end = e0          # by_set: epochs e < set_end belong to the set whose weights are in wset
    set_multi = False     # ... and that set has more than one range (else: per-range weights)
    set_lo = e0           # its first epoch
    for e in range(e0, E):
        if by_set and loss > 0 and e >= set_end:
            set_lo = e
            set_end = e + 1
            while set_end < E and ep_set[set_end] == ep_set[e]:
                set_end += 1
            set_multi = ep_ptr[set_end] - ep_ptr[e] > 1
            if set_multi:
                run, reacq = set_start_nb(x, P, t_prev, t_ep, ep_ptr, e, set_end, r_anchor, r_d, r_var, anchors, dz,
                                          dim, sigma_a, model, loss, loss_c, n_iter, run, gate_reset, reset_var,
                                          reset_vvar, wset)
                if reacq:
                    resets += 1
                    ungated = True
        dt = t_ep[e] - t_prev
        if dt > 0.0:
            predict_nb(x, P, dt, dim, sigma_a, model)
            t_prev = t_ep[e]
        if store_pred:
            xp[e, :] = x
            Pp[e, :, :] = P
        a = ep_ptr[e]
        b = ep_ptr[e + 1]
        if b > a:
            use_gate = not ungated
            ungated = False
            if gate_reset > 0 and run >= gate_reset:
                # lost: every range of the last gate_reset updates was gated or down-weighted.
                # Re-acquire: suspend the gate once and widen the position prior so the
                # ranges (not the stale prior) decide; IRLS still rejects outliers among them.
                use_gate = False
                resets += 1
                run = 0
                if set_multi:   # within a set: the set's ranges may re-fit the position (the weights stay)
                    reacquire_nb(x, P, ep_ptr, set_lo, set_end, r_anchor, r_d, r_var, anchors, dz, dim, reset_var,
                                 reset_vvar, loss, loss_c)
                else:
                    for i in range(dim):
                        P[i, i] += reset_var
                        P[dim + i, dim + i] += reset_vvar
            if set_multi:
                # weights from the set (set_weights_nb): the update takes R / w, no per-range loss
                for k in range(a, b):
                    vw[k - a] = r_var[k] / wset[k]
                nv, nd, ld, nf = update_span_nb(x, P, a, b, r_anchor, r_d, vw, 0, anchors, dz, dim, gate, 0,
                                                loss_c, 1, use_gate, status, innov, weight, rnis, rs,
                                                H, y, w, keep, hrow, xo, Po, PHt)
                nf = 0
                for k in range(a, b):
                    if status[k] == 0:
                        weight[k] = wset[k]
                        rs[k] = rs[k] - vw[k - a] + r_var[k]     # the unweighted prior variance
                        if wset[k] < FULL_WEIGHT:
                            status[k] = 3
                        else:
                            nf += 1
            else:
                nv, nd, ld, nf = update_span_nb(x, P, a, b, r_anchor, r_d, r_var, a, anchors, dz, dim, gate, loss,
                                                loss_c, n_iter, use_gate, status, innov, weight, rnis, rs,
                                                H, y, w, keep, hrow, xo, Po, PHt)
            # lost = some ranges rejected and fewer than min_full (or all present) fully used
            if nf < b - a and nf < min_full:
                run += 1
            else:
                run = 0
            if nd > 0:
                nis[e] = nv
                dof[e] = nd
                logdet[e] = ld
        if store_filt:
            xf[e, :] = x
            Pf[e, :, :] = P
    return xf, Pf, xp, Pp, status, innov, weight, rnis, rs, nis, dof, logdet, resets, run


class FilterOutput(NamedTuple):
    """What :func:`run_filter` returns (E epochs, M ranges)."""

    xf: np.ndarray        # (E, 2D) filtered states (NaN before e0; store_filt only, else a 1-row dummy)
    Pf: np.ndarray        # (E, 2D, 2D)
    xp: np.ndarray        # (E, 2D) predicted states (store_pred only; else a 1-row dummy)
    Pp: np.ndarray
    status: np.ndarray    # (M,) int8 per range: 0 used, 2 gated, 3 down-weighted, 4 not processed
    innovation: np.ndarray  # (M,) d - h(x^-)
    weight: np.ndarray    # (M,) IRLS weight
    rnis: np.ndarray      # (M,) scalar NIS y^2 / s of each range (prior)
    s: np.ndarray         # (M,) prior innovation variance H P^- H^T + R (unweighted)
    nis: np.ndarray       # (E,) NIS of the epoch's update
    dof: np.ndarray       # (E,) scalar innovations in it
    logdet: np.ndarray    # (E,) log det S of the update
    resets: int           # re-acquisitions (gate_reset rule)
    run: int              # updates lost in a row at the end (the counter of the gate_reset rule)


def run_filter(*, t_ep, ep_ptr, r_anchor, r_d, r_var, anchors, dz, dim, x0, P0, e0, t0, sigma_a, model,
               gate=np.inf, loss=0, loss_c=0.0, n_iter=1, gate_reset=0, reset_var=0.0, reset_vvar=0.0,
               min_full=1, store_pred=False, ep_set=None, run0=0, store_filt=True) -> FilterOutput:
    """Keyword front of :func:`filter_epochs` (numba dispatches on positions)."""
    return FilterOutput(*filter_epochs(t_ep, ep_ptr, r_anchor, r_d, r_var, anchors, dz, int(dim), x0, P0, int(e0),
                                       float(t0), float(sigma_a), int(model), float(gate), int(loss), float(loss_c),
                                       int(n_iter), int(gate_reset), float(reset_var), float(reset_vvar),
                                       int(min_full), bool(store_pred),
                                       np.zeros(len(t_ep), np.int64) if ep_set is None else np.asarray(ep_set, np.int64),
                                       ep_set is not None, int(run0), bool(store_filt)))


@nb.njit(cache=True, nogil=True)
def rts_nb(t_ep, xf, Pf, xp, Pp, e_first, dim, sigma_a, model):
    """Rauch-Tung-Striebel backward pass over the filter's stored epochs:

        C_e  = P_f[e] F^T P_p[e+1]^-1
        x_s[e] = x_f[e] + C_e (x_s[e+1] - x_p[e+1])
        P_s[e] = P_f[e] + C_e (P_s[e+1] - P_p[e+1]) C_e^T

    with F = [[I, dt I], [0, I]] (dt = t[e+1] - t[e], >= 0). Written as loops over the
    (2 dim)^2 entries into buffers allocated once: F^T is applied by its structure (column c
    of P_f F^T is P_f[:, c] + dt P_f[:, c + dim] for a position column), and C_e comes from
    solving P_p[e+1] C_e^T = (P_f[e] F^T)^T by Gaussian elimination with partial pivoting (no
    explicit inverse). With small matrix products through BLAS and LAPACK's inverse, each
    epoch paid ~5 us of call and allocation overhead (noise identification runs this pass
    dozens of times per tag)."""
    E, S_ = xf.shape
    xs = xf.copy()
    Ps = Pf.copy()
    A = np.empty((S_, S_))     # P_f[e] F^T, then C_e
    M = np.empty((S_, S_))     # P_p[e+1], eliminated in place
    B = np.empty((S_, S_))     # (P_f[e] F^T)^T, solved in place into C_e^T
    D = np.empty((S_, S_))     # P_s[e+1] - P_p[e+1], then C_e D
    dx = np.empty(S_)
    for e in range(E - 2, e_first - 1, -1):
        dt = t_ep[e + 1] - t_ep[e]
        if dt < 0.0:
            dt = 0.0
        for r in range(S_):
            for c in range(S_):
                v = Pf[e, r, c]
                if c < dim:
                    v += dt * Pf[e, r, c + dim]
                B[c, r] = v
                M[r, c] = Pp[e + 1, r, c]
        # solve M X = B (X = C_e^T): forward elimination with partial pivoting, back substitution
        for k in range(S_):
            piv = k
            big = abs(M[k, k])
            for r in range(k + 1, S_):
                if abs(M[r, k]) > big:
                    big = abs(M[r, k])
                    piv = r
            if big == 0.0:
                raise ValueError("RTS: singular predicted covariance")
            if piv != k:
                for c in range(S_):
                    tmp = M[k, c]
                    M[k, c] = M[piv, c]
                    M[piv, c] = tmp
                    tmp = B[k, c]
                    B[k, c] = B[piv, c]
                    B[piv, c] = tmp
            for r in range(k + 1, S_):
                f = M[r, k] / M[k, k]
                if f != 0.0:
                    for c in range(k, S_):
                        M[r, c] -= f * M[k, c]
                    for c in range(S_):
                        B[r, c] -= f * B[k, c]
        for k in range(S_ - 1, -1, -1):
            for c in range(S_):
                v = B[k, c]
                for j in range(k + 1, S_):
                    v -= M[k, j] * B[j, c]
                B[k, c] = v / M[k, k]
        for r in range(S_):          # C_e = X^T
            for c in range(S_):
                A[r, c] = B[c, r]
        for i in range(S_):
            dx[i] = xs[e + 1, i] - xp[e + 1, i]
        for r in range(S_):
            v = xf[e, r]
            for c in range(S_):
                v += A[r, c] * dx[c]
            xs[e, r] = v
        for r in range(S_):          # D = C_e (P_s[e+1] - P_p[e+1])
            for c in range(S_):
                v = 0.0
                for k in range(S_):
                    v += A[r, k] * (Ps[e + 1, k, c] - Pp[e + 1, k, c])
                D[r, c] = v
        for r in range(S_):          # P_s[e] = P_f[e] + D C_e^T
            for c in range(S_):
                v = Pf[e, r, c]
                for k in range(S_):
                    v += D[r, k] * A[c, k]
                Ps[e, r, c] = v
    return xs, Ps


@nb.njit(cache=True, nogil=True)
def bound_forward_nb(st, sk, sj, pos, anchors, dz, sigma, P0, t_init, dim, sigma_a, model):
    """The forward recursion of :func:`uwbloc.core.estimators.pcrlb.kind_bounds`: the PCRLB's
    information recursion in covariance form along the true trajectory, one step per time
    ``st[i]`` (a range, ``sj[i]`` = its anchor, or a set time, ``sj[i] = -1``):

        P^-_i = F(dt) P_{i-1} F(dt)^T + Q(dt),   dt = st[i] - t_prev   (skipped when dt = 0)
        range step:  H = dh_j/dx at the true position pos[i] (velocity part 0),
                     s = H P^- H^T + sigma[sk[i], j]^2,   P_i = P^- - (P^- H^T)(P^- H^T)^T / s
        set step:    P_i = P^-

    (K H P = P H^T H P / s, P symmetric), each P_i symmetrised. Starts from ``P0`` at
    ``t_init``. Returns ``(Pp, Pf)``, (m, 2 dim, 2 dim): the covariance before and after each
    step's range; the smoothing bound is :func:`rts_nb` over the same steps."""
    m = st.shape[0]
    S_ = 2 * dim
    Pp = np.zeros((m, S_, S_))
    Pf = np.zeros((m, S_, S_))
    P = P0.copy()
    x = np.zeros(S_)           # predict_nb moves a state too: zeros stay zeros
    xx = np.zeros(S_)
    H = np.zeros(S_)
    PH = np.zeros(S_)
    t_prev = t_init
    for i in range(m):
        dt = st[i] - t_prev
        if dt > 0.0:
            predict_nb(x, P, dt, dim, sigma_a, model)
            t_prev = st[i]
        Pp[i] = P
        j = sj[i]
        if j >= 0:
            for q in range(dim):
                xx[q] = pos[i, q]
            range_and_jacobian_nb(xx, anchors, dz, j, dim, H)
            for r in range(S_):
                v = 0.0
                for c in range(dim):
                    v += P[r, c] * H[c]
                PH[r] = v
            s = sigma[sk[i], j] * sigma[sk[i], j]
            for c in range(dim):
                s += H[c] * PH[c]
            for r in range(S_):
                for c in range(S_):
                    P[r, c] -= PH[r] * PH[c] / s
            for r in range(S_):
                for c in range(r + 1, S_):
                    v = 0.5 * (P[r, c] + P[c, r])
                    P[r, c] = v
                    P[c, r] = v
        Pf[i] = P
    return Pp, Pf


@nb.njit(cache=True, nogil=True)
def grid_kernel(t_ep, ep_ptr, ep_set, r_anchor, r_d, r_var0, anchors, dz, dim, x0, P0, e0, t0, sigma_a0, model,
                gate, loss, loss_c, n_iter, gate_reset, reset_var, reset_vvar, qf, rf, truth_set, has_truth):
    """For each grid point g: (sum squared position error, n scored, loglik, sum NIS, dof)."""
    G = qf.shape[0]
    E = t_ep.shape[0]
    S_ = 2 * dim
    out = np.zeros((G, 5))
    M = r_d.shape[0]
    st = np.zeros(M, dtype=np.int8)
    inn = np.zeros(M)
    wt = np.zeros(M)
    rn = np.zeros(M)
    rsv = np.zeros(M)
    H, y, w, keep, hrow, xo, Po, PHt = epoch_scratch(ep_ptr, e0, S_)
    for g in range(G):
        x = x0.copy()
        P = P0.copy()
        sa = sigma_a0 * np.sqrt(qf[g])
        rv = r_var0 * rf[g]
        t_prev = t0
        run = 0
        sse = 0.0
        cnt = 0.0
        ll = 0.0
        snis = 0.0
        sdof = 0.0
        for e in range(e0, E):
            dt = t_ep[e] - t_prev
            if dt > 0.0:
                predict_nb(x, P, dt, dim, sa, model)
                t_prev = t_ep[e]
            a = ep_ptr[e]
            b = ep_ptr[e + 1]
            if b > a:
                use_gate = True
                if gate_reset > 0 and run >= gate_reset:
                    use_gate = False
                    run = 0
                    for i in range(dim):
                        P[i, i] += reset_var
                        P[dim + i, dim + i] += reset_vvar
                nv, nd, ld, nf = update_span_nb(x, P, a, b, r_anchor, r_d, rv, a, anchors, dz, dim, gate, loss, loss_c,
                                                n_iter, use_gate, st, inn, wt, rn, rsv, H, y, w, keep, hrow, xo, Po, PHt)
                if nf < b - a and nf < dim:
                    run += 1
                else:
                    run = 0
                if nd > 0:
                    ll += -0.5 * (nv + ld + nd * 1.8378770664093453)
                    snis += nv
                    sdof += nd
            if has_truth:
                k = ep_set[e]
                if np.isfinite(truth_set[k, 0]):
                    s = 0.0
                    for i in range(dim):
                        di = x[i] - truth_set[k, i]
                        s += di * di
                    sse += s
                    cnt += 1.0
        out[g, 0] = sse
        out[g, 1] = cnt
        out[g, 2] = ll
        out[g, 3] = snis
        out[g, 4] = sdof
    return out


@nb.njit(cache=True, nogil=True)
def grid_plain_kernel(t_ep, ep_ptr, ep_set, r_anchor, r_d, r_var0, anchors, dz, dim, x0, P0, e0, t0, sigma_a0, model,
                      qf, rf, truth_set, has_truth):
    """The plain normal-form EKF (no gate, no robust loss) for G grid points at once.

    Same arithmetic as filter_epochs/update_nb (prediction, then the set's ranges as
    sequential scalar updates linearised at the prior), but every state and covariance
    entry is an array over the grid axis g, innermost and contiguous, so each step is one
    vectorisable loop over G instead of G separate filter passes. Returns, per g: (sum
    squared position error, n scored, log-likelihood, sum NIS, dof).
    """
    G = qf.shape[0]
    E = t_ep.shape[0]
    S_ = 2 * dim
    X = np.empty((S_, G))
    P = np.empty((S_, S_, G))
    for a in range(S_):
        for g in range(G):
            X[a, g] = x0[a]
        for b in range(S_):
            for g in range(G):
                P[a, b, g] = P0[a, b]
    q2 = np.empty(G)
    for g in range(G):
        q2[g] = sigma_a0 * sigma_a0 * qf[g]
    mmax = 1
    for e in range(E):
        if ep_ptr[e + 1] - ep_ptr[e] > mmax:
            mmax = ep_ptr[e + 1] - ep_ptr[e]
    Hb = np.empty((mmax, dim, G))
    yb = np.empty((mmax, G))
    X0 = np.empty((S_, G))
    PHt = np.empty((S_, G))
    yy = np.empty(G)
    s = np.empty(G)
    out = np.zeros((G, 5))
    t_prev = t0
    for e in range(e0, E):
        dt = t_ep[e] - t_prev
        if dt > 0.0:
            t_prev = t_ep[e]
            if model == 0:
                ca, cb, cc = dt**4 / 4.0, dt**3 / 2.0, dt**2
            else:
                ca, cb, cc = dt**3 / 3.0, dt**2 / 2.0, dt
            for i in range(dim):
                for g in range(G):
                    X[i, g] += dt * X[dim + i, g]
            for i in range(dim):
                for j in range(S_):
                    for g in range(G):
                        P[i, j, g] += dt * P[dim + i, j, g]
            for j in range(dim):
                for i in range(S_):
                    for g in range(G):
                        P[i, j, g] += dt * P[i, dim + j, g]
            for i in range(dim):
                for g in range(G):
                    P[i, i, g] += q2[g] * ca
                    P[i, dim + i, g] += q2[g] * cb
                    P[dim + i, i, g] += q2[g] * cb
                    P[dim + i, dim + i, g] += q2[g] * cc
        a0 = ep_ptr[e]
        m = ep_ptr[e + 1] - a0
        if m > 0:
            for k in range(m):
                j = r_anchor[a0 + k]
                for g in range(G):
                    s[g] = dz[j] * dz[j] if dim == 2 else 0.0
                for i in range(dim):
                    for g in range(G):
                        di = X[i, g] - anchors[j, i]
                        s[g] += di * di
                for g in range(G):
                    s[g] = np.sqrt(s[g])
                    yb[k, g] = r_d[a0 + k] - s[g]
                    if s[g] < 1e-9:
                        s[g] = 1e-9
                for i in range(dim):
                    for g in range(G):
                        Hb[k, i, g] = (X[i, g] - anchors[j, i]) / s[g]
            for a in range(S_):
                for g in range(G):
                    X0[a, g] = X[a, g]
            for k in range(m):
                for g in range(G):
                    yy[g] = yb[k, g]
                for i in range(dim):
                    for g in range(G):
                        yy[g] -= Hb[k, i, g] * (X[i, g] - X0[i, g])
                for a in range(S_):
                    for g in range(G):
                        PHt[a, g] = 0.0
                    for b in range(dim):
                        for g in range(G):
                            PHt[a, g] += P[a, b, g] * Hb[k, b, g]
                for g in range(G):
                    s[g] = r_var0[a0 + k] * rf[g]
                for i in range(dim):
                    for g in range(G):
                        s[g] += Hb[k, i, g] * PHt[i, g]
                for a in range(S_):
                    for g in range(G):
                        X[a, g] += PHt[a, g] * yy[g] / s[g]
                for a in range(S_):
                    for b in range(S_):
                        for g in range(G):
                            P[a, b, g] -= PHt[a, g] * PHt[b, g] / s[g]
                for g in range(G):
                    v = yy[g] * yy[g] / s[g]
                    out[g, 2] += -0.5 * (v + np.log(s[g]) + 1.8378770664093453)
                    out[g, 3] += v
                    out[g, 4] += 1.0
        if has_truth:
            k = ep_set[e]
            if np.isfinite(truth_set[k, 0]):
                for g in range(G):
                    acc = 0.0
                    for i in range(dim):
                        di = X[i, g] - truth_set[k, i]
                        acc += di * di
                    out[g, 0] += acc
                    out[g, 1] += 1.0
    return out
