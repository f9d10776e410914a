"""Simulated UWB experiments after thesis 7.1 (pure core: numpy in, numpy out, no file I/O).

Localization (:func:`simulate_localization`):

- Motion (``motion_model``): white-noise acceleration per axis, in one of two forms.
  ``"cwna"`` (default): the *continuous* white-noise acceleration model (Bar-Shalom 6.2.2)
  with power spectral density ``q = accel_sigma^2`` ((m/s^2)^2/Hz), sampled exactly on the
  grid of every instant that matters (each polled slot's measurement time and each package
  time): over a step h, ``[p, v] += [h v, 0] + w``, ``w ~ N(0, q [[h^3/3, h^2/2], [h^2/2, h]])``.
  The model is closed under splitting a step, so the filters' process model (the same
  continuous WNA, their default) and the Cramer-Rao bound are exact for it whatever the
  range timing; ``accel_sigma = 0.07`` by default (q dt = the thesis' sigma^2 dt^2 for
  sigma = 0.1, dt = 0.5: the same velocity diffusion per point). ``"dwna"``: the thesis'
  random walk, the discrete WNA (piecewise-constant acceleration, Bar-Shalom's "DWNA"):
  ``a_j ~ N(0, accel_sigma^2)`` held on ``[t_j, t_j + dt)``, so ``v_{j+1} = v_j + a_j dt``,
  ``p_{j+1} = p_j + v_j dt + a_j dt^2 / 2`` (accel_sigma 0.1). Either way x0 = (0, 0, 1, 1),
  dt = 0.5 s, 1000 points (speeds stay near walking pace).
- Area: 4 anchors at the corners of a 150 m x 150 m square. A free random walk starting at
  1.4 m/s drifts ~700 m in 500 s, so the walk is *conditioned* on staying inside: walks are
  drawn from the seeded generator until one fits in the square (placed on the walk's
  bounding-box centre, corners rounded to whole metres) with every point >= 2 m from every
  anchor (thesis 7.1: the 2 m non-linear range, Ch. 5). Each accepted walk is an exact
  sample of the model; ``tries`` records how many were drawn (~1 in 230 is accepted with the
  defaults).
- Timing: set j's package (host receive) time is ``t0 + j*dt``; the range to the k-th polled
  node (1-based, N nodes) is *measured* at ``t_package - (N - k + 1) * slot`` (thesis 6.2),
  and the true distance is taken at that instant (exact: a grid point of the cwna walk, or
  on the dwna's piecewise-quadratic path; before the first point the walk is extended
  backwards at constant velocity).
- Ranges: ``d_meas = bias(d_true) + N(0, sigma_i^2) [+ NLOS excess]``, sigma_i = Table 5.4 (the
  row means of Table 5.2). Bias (optional): the inverse of the Table 5.3 fit, which was made
  as ``d_true = a1 * d_meas + a2``, so ``d_meas = (d_true - a2) / a1``. NLOS (optional): with
  probability ``nlos_rate`` a range gets a positive heavy-tailed excess
  ``nlos_scale * Lomax(shape)`` (Pareto II; with the default shape 2 its mean is
  ``nlos_scale`` and its variance is infinite).
- Missing ranges: ``"table4.4"`` (default) draws the number of valid ranges per set from
  Table 4.4 'after' (a 5-node system: P(0..5) = .025 .035 .025 .035 .380 .500) and which
  slots are missing uniformly; with N < 5 nodes the set is the first N of 5 virtual slots
  (so every range is obtained with probability 0.842, the thesis' total rate), with N > 5
  groups of 5 virtual slots are drawn independently. A number r instead makes every range
  missing independently with probability r.

Calibration (:func:`simulate_calibration`): static runs at 3, 4, 5, 6, 8 m, 500 samples
per node, nodes 0x1..0x5, the same bias and noise model, no missing ranges by default.

Random streams: one ``np.random.SeedSequence(seed)`` spawns independent generators for the
walk, the range noise, the missing pattern and the NLOS draws, so switching NLOS or the
missing model on or off leaves the walk and the Gaussian noise of a seed unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

THESIS_NODES = ("0x1", "0x2", "0x3", "0x4", "0x5")
MOTION_MODELS = ("cwna", "dwna")
# the accel_sigma default of each model: cwna's q = 0.07^2 diffuses the velocity per 0.5 s
# point as the thesis' dwna with 0.1 m/s^2 does (q dt = sigma^2 dt^2)
DEFAULT_ACCEL = {"cwna": 0.07, "dwna": 0.1}

# Table 5.2: mean absolute deviation (mm) of the 500 measurements at 3, 4, 5, 6, 8 m
# (the 0x5 row was scattered by the text extraction; its values are in the brief/contract).
TABLE_5_2_MM = {
    "0x1": (13.79756356, 19.79696095, 23.58175072, 32.87968254, 36.31420704),
    "0x2": (14.78109439, 28.31876132, 20.16019611, 24.99978655, 60.55987019),
    "0x3": (35.24565744, 17.65892267, 23.15005579, 27.23908388, 38.23885009),
    "0x4": (27.3274639, 24.95432066, 23.8170593, 19.61810201, 43.83018061),
    "0x5": (16.56360633, 17.24939965, 19.86685415, 28.50148578, 36.95113573),
}
# Table 5.4 (lost in the extraction): each node's deviation = mean of its Table 5.2 row.
TABLE_5_4_SIGMA_M = {k: round(float(np.mean(v)) / 1000.0, 12) for k, v in TABLE_5_2_MM.items()}
# Table 5.3: d_true = a1 * d_meas + a2 (a2 in metres). Note: for 0x5 a least-squares fit of
# Table 5.1's trimmed means gives a1 = 1.0920, a2 = -946.9 mm, not the printed 1.074 / -796 mm
# (the other four rows reproduce); the printed values are used, as the contract says.
TABLE_5_3 = {
    "0x1": (1.052, -0.688),
    "0x2": (0.989, -0.218),
    "0x3": (0.973, -0.159),
    "0x4": (1.017, -0.339),
    "0x5": (1.074, -0.796),
}
# Table 4.4, row 'after': P(n valid ranges in a set of 5), n = 0..5.
TABLE_4_4_AFTER = (0.025, 0.035, 0.025, 0.035, 0.380, 0.500)
CALIBRATION_DISTANCES_M = (3.0, 4.0, 5.0, 6.0, 8.0)


@dataclass(frozen=True)
class SimParams:
    """Every parameter of a simulated experiment (recorded in ``[simulation]``)."""

    seed: int = 0
    n_points: int = 1000
    dt_s: float = 0.5
    x0: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 1.0)
    accel_sigma_mps2: float = 0.07
    motion_model: str = "cwna"         # "cwna" (continuous WNA, exact) or "dwna" (thesis 7.1)
    area_m: float = 150.0
    min_anchor_distance_m: float = 2.0
    t0_s: float = 1.0
    slot_s: float = 0.030
    tag: str = "T1"
    nodes: tuple[str, ...] = ("0x1", "0x2", "0x3", "0x4")
    sigma_m: dict[str, float] = field(default_factory=lambda: dict(TABLE_5_4_SIGMA_M))
    missing: str | float = "table4.4"   # "table4.4" or a per-range missing probability
    bias: bool = True
    calib: dict[str, tuple[float, float]] = field(default_factory=lambda: dict(TABLE_5_3))
    nlos_rate: float = 0.0
    nlos_scale_m: float = 1.0
    nlos_shape: float = 2.0
    max_tries: int = 200_000
    # calibration mode
    calibration_distances_m: tuple[float, ...] = CALIBRATION_DISTANCES_M
    samples_per_node: int = 500

    def validate(self) -> None:
        if self.n_points < 2:
            raise ValueError("n_points must be >= 2")
        if not (self.dt_s > 0 and self.accel_sigma_mps2 >= 0 and self.area_m > 0 and self.slot_s >= 0):
            raise ValueError("dt_s, area_m must be > 0; accel_sigma_mps2, slot_s >= 0")
        if self.motion_model not in MOTION_MODELS:
            raise ValueError(f"motion_model must be one of {MOTION_MODELS}")
        if self.slot_s * len(self.nodes) >= self.dt_s:
            raise ValueError("the slots of one set must fit in one sampling interval (N * slot < dt)")
        if not (0.0 <= self.nlos_rate <= 1.0) or self.nlos_scale_m < 0 or self.nlos_shape <= 0:
            raise ValueError("nlos_rate must be in [0, 1], nlos_scale_m >= 0, nlos_shape > 0")
        if isinstance(self.missing, str):
            if self.missing != "table4.4":
                raise ValueError("missing must be 'table4.4' or a probability")
        elif not (0.0 <= float(self.missing) <= 1.0):
            raise ValueError("missing rate must be in [0, 1]")
        for n in self.nodes:
            if n not in self.sigma_m:
                raise ValueError(f"no range sigma for node {n!r}")
            if self.bias and n not in self.calib:
                raise ValueError(f"no calibration (a1, a2) for node {n!r} (use bias=False)")


@dataclass
class Walk:
    t: np.ndarray      # (n,) point times (s)
    pos: np.ndarray    # (n, 2)
    vel: np.ndarray    # (n, 2)
    acc: np.ndarray | None  # (n - 1, 2) acceleration held on [t_j, t_j+1) (dwna; None for cwna)
    tries: int = 1
    # cwna: the walk on its whole grid (every slot and package time), where it is exact
    t_grid: np.ndarray | None = None
    pos_grid: np.ndarray | None = None
    vel_grid: np.ndarray | None = None


@dataclass
class LocalizationSim:
    params: SimParams
    walk: Walk
    anchors: dict[str, tuple[float, float]]
    t_package: np.ndarray          # (n,)
    t_meas: np.ndarray             # (n, N) measurement time of each range
    d_true: np.ndarray             # (n, N) true distance at t_meas (m)
    d_meas: np.ndarray             # (n, N) measured distance (m), NaN = missing
    nlos: np.ndarray               # (n, N) bool: NLOS excess added
    n_valid_hist: np.ndarray       # (N + 1,) sets with 0..N valid ranges


@dataclass
class CalibrationRun:
    true_distance_m: float
    t_package: np.ndarray          # (samples,)
    d_meas: np.ndarray             # (samples, N), NaN = missing
    nlos: np.ndarray


@dataclass
class CalibrationSim:
    params: SimParams
    nodes: tuple[str, ...]
    runs: list[CalibrationRun]


def _streams(seed: int) -> dict[str, np.random.Generator]:
    names = ("walk", "noise", "missing", "nlos")
    return {n: np.random.default_rng(s) for n, s in zip(names, np.random.SeedSequence(int(seed)).spawn(len(names)))}


def random_walks(rng: np.random.Generator, n_walks: int, n: int, dt: float, x0, accel_sigma: float):
    """``n_walks`` DWNA walks at once: pos, vel (n_walks, n, 2), acc (n_walks, n - 1, 2)."""
    x0 = np.asarray(x0, float)
    acc = rng.normal(0.0, accel_sigma, size=(n_walks, n - 1, 2))
    vel = np.empty((n_walks, n, 2))
    vel[:, 0] = x0[2:4]
    vel[:, 1:] = x0[2:4] + np.cumsum(acc * dt, axis=1)
    pos = np.empty((n_walks, n, 2))
    pos[:, 0] = x0[0:2]
    pos[:, 1:] = x0[0:2] + np.cumsum(vel[:, :-1] * dt + 0.5 * acc * dt * dt, axis=1)
    return pos, vel, acc


def square_anchors(pos: np.ndarray, area: float, min_dist: float) -> np.ndarray | None:
    """Corners (ll, lr, ur, ul) of the whole-metre square of side ``area`` centred on the
    walk's bounding box, or None when the walk leaves it or comes within ``min_dist`` of a corner."""
    lo = np.floor((pos.min(axis=0) + pos.max(axis=0)) / 2.0 - area / 2.0)
    hi = lo + area
    if (pos < lo).any() or (pos > hi).any():
        return None
    corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    d = np.linalg.norm(pos[:, None, :] - corners[None, :, :], axis=2)
    if d.min() < min_dist:
        return None
    return corners


def cwna_walks(rng: np.random.Generator, n_walks: int, t_grid: np.ndarray, x0, q: float):
    """``n_walks`` continuous-WNA walks sampled exactly on ``t_grid``: pos, vel (n_walks, G, 2)."""
    x0 = np.asarray(x0, float)
    h = np.diff(t_grid)
    z = rng.normal(0.0, 1.0, size=(n_walks, len(h), 2, 2))
    sq = np.sqrt(q)
    # Cholesky of q [[h^3/3, h^2/2], [h^2/2, h]] = L L^T: L = sqrt(q) [[sqrt(h^3/3), 0], [sqrt(3h)/2, sqrt(h)/2]]
    wp = sq * np.sqrt(h ** 3 / 3.0)[None, :, None] * z[..., 0]
    wv = sq * (np.sqrt(3.0 * h) / 2.0)[None, :, None] * z[..., 0] + sq * (np.sqrt(h) / 2.0)[None, :, None] * z[..., 1]
    vel = np.empty((n_walks, len(t_grid), 2))
    vel[:, 0] = x0[2:4]
    vel[:, 1:] = x0[2:4] + np.cumsum(wv, axis=1)
    pos = np.empty((n_walks, len(t_grid), 2))
    pos[:, 0] = x0[0:2]
    pos[:, 1:] = x0[0:2] + np.cumsum(h[None, :, None] * vel[:, :-1] + wp, axis=1)
    return pos, vel


def walk_grid(p: SimParams) -> tuple[np.ndarray, np.ndarray]:
    """(t_grid, index of each package time in it): every slot's measurement time and every
    package time, from the first package time on (earlier slots: constant velocity backwards)."""
    t = p.t0_s + p.dt_s * np.arange(p.n_points)
    n_nodes = len(p.nodes)
    k = np.arange(1, n_nodes + 1)
    slots = (t[:, None] - (n_nodes - k + 1)[None, :] * p.slot_s).ravel()
    g = np.unique(np.concatenate([t, slots[slots > t[0]]]))
    return g, np.searchsorted(g, t)


def conditioned_walk(p: SimParams, rng: np.random.Generator, batch: int = 256) -> tuple[Walk, np.ndarray]:
    """The first walk drawn from ``rng`` that fits the square (see module doc)."""
    tried = 0
    t = p.t0_s + p.dt_s * np.arange(p.n_points)
    if p.motion_model == "cwna":
        g, at = walk_grid(p)
        batch = max(8, min(batch, int(2e7 // (len(g) * 8))))
    while tried < p.max_tries:
        if p.motion_model == "cwna":
            pos_g, vel_g = cwna_walks(rng, batch, g, p.x0, p.accel_sigma_mps2 ** 2)
            pos, vel, acc = pos_g[:, at], vel_g[:, at], None
        else:
            pos, vel, acc = random_walks(rng, batch, p.n_points, p.dt_s, p.x0, p.accel_sigma_mps2)
        ext = pos.max(axis=1) - pos.min(axis=1)
        for i in np.flatnonzero((ext <= p.area_m).all(axis=1)):
            corners = square_anchors(pos[i], p.area_m, p.min_anchor_distance_m)
            if corners is not None:
                w = Walk(t, pos[i].copy(), vel[i].copy(), None if acc is None else acc[i].copy(),
                         tries=tried + int(i) + 1)
                if p.motion_model == "cwna":
                    w.t_grid, w.pos_grid, w.vel_grid = g, pos_g[i].copy(), vel_g[i].copy()
                return w, corners
        tried += batch
    raise ValueError(f"no random walk of {p.n_points} points with accel_sigma={p.accel_sigma_mps2} m/s^2 stayed "
                     f"inside a {p.area_m} m square in {tried} tries: fewer points, a larger area or another "
                     f"accel sigma")


def position_at(walk: Walk, tq: np.ndarray) -> np.ndarray:
    """Exact position of the walk at times ``tq`` (any shape).

    dwna: on the piecewise-constant-acceleration path; cwna: at the walk's grid points
    (exact), between them the cubic Hermite of the two ends' positions and velocities (the
    conditional mean of the continuous WNA). Before the first point: constant velocity
    backwards; after the last: constant velocity."""
    tq = np.asarray(tq, float)
    flat = tq.ravel()
    if walk.t_grid is not None:
        out = hermite_at(walk.t_grid, walk.pos_grid, walk.vel_grid, flat)
        return out.reshape(tq.shape + (2,))
    t = walk.t
    j = np.clip(np.searchsorted(t, flat, side="right") - 1, 0, len(t) - 1)
    tau = flat - t[j]
    a = np.vstack([walk.acc, np.zeros((1, 2))])[j]
    a = np.where((flat < t[0])[:, None] | (j == len(t) - 1)[:, None], 0.0, a)
    out = walk.pos[j] + walk.vel[j] * tau[:, None] + 0.5 * a * (tau * tau)[:, None]
    return out.reshape(tq.shape + (2,))


def hermite_at(t: np.ndarray, pos: np.ndarray, vel: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """Cubic Hermite interpolation of samples (t, pos, vel) at tq (exact at the samples; constant
    velocity outside them)."""
    tq = np.asarray(tq, float)
    j = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, len(t) - 2)
    h = t[j + 1] - t[j]
    s = np.clip((tq - t[j]) / h, 0.0, 1.0)[:, None]
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    out = h00 * pos[j] + h10 * h[:, None] * vel[j] + h01 * pos[j + 1] + h11 * h[:, None] * vel[j + 1]
    before = tq < t[0]
    after = tq > t[-1]
    out[before] = pos[0] + vel[0] * (tq[before] - t[0])[:, None]
    out[after] = pos[-1] + vel[-1] * (tq[after] - t[-1])[:, None]
    return out


def missing_mask(rng: np.random.Generator, n_sets: int, n_nodes: int, model: str | float) -> np.ndarray:
    """(n_sets, n_nodes) bool: True = range obtained (see module doc for the models)."""
    if not isinstance(model, str):
        return rng.random((n_sets, n_nodes)) >= float(model)
    probs = np.asarray(TABLE_4_4_AFTER, float)
    probs = probs / probs.sum()
    groups = -(-n_nodes // 5)
    n_ok = rng.choice(6, size=(n_sets, groups), p=probs)
    ranks = np.argsort(np.argsort(rng.random((n_sets, groups, 5)), axis=2), axis=2)
    ok = ranks < n_ok[:, :, None]
    return ok.reshape(n_sets, groups * 5)[:, :n_nodes]


def expected_valid_distribution(n_nodes: int, model: str | float = "table4.4") -> np.ndarray:
    """P(k valid ranges in a set of ``n_nodes``), k = 0..n_nodes, under :func:`missing_mask`'s model.

    Table 4.4 thinned to fewer than 5 nodes is hypergeometric:
    ``P_N(k) = sum_n P5(n) C(n, k) C(5 - n, N - k) / C(5, N)``; more nodes convolve groups of 5."""
    from math import comb

    if not isinstance(model, str):
        q = 1.0 - float(model)
        return np.array([comb(n_nodes, k) * q ** k * (1 - q) ** (n_nodes - k) for k in range(n_nodes + 1)])
    p5 = np.asarray(TABLE_4_4_AFTER, float) / sum(TABLE_4_4_AFTER)

    def group(m: int) -> np.ndarray:
        return np.array([sum(p5[n] * comb(n, k) * comb(5 - n, m - k) for n in range(6)) / comb(5, m)
                         for k in range(m + 1)])

    out = np.array([1.0])
    left = n_nodes
    while left > 0:
        m = min(5, left)
        out = np.convolve(out, group(m))
        left -= m
    return out


def biased(d_true: np.ndarray, nodes: tuple[str, ...], calib: dict[str, tuple[float, float]]) -> np.ndarray:
    """d_meas = (d_true - a2) / a1 per node (columns of ``d_true`` in ``nodes`` order)."""
    a1 = np.array([calib[n][0] for n in nodes])
    a2 = np.array([calib[n][1] for n in nodes])
    return (d_true - a2) / a1


def nlos_excess(rng: np.random.Generator, shape: tuple[int, ...], rate: float, scale: float,
                tail: float) -> tuple[np.ndarray, np.ndarray]:
    """(mask, excess): which ranges are NLOS, and their positive Lomax(tail) * scale excess."""
    u_hit = rng.random(shape)
    u_size = rng.random(shape)
    mask = u_hit < rate
    excess = np.where(mask, scale * ((1.0 - u_size) ** (-1.0 / tail) - 1.0), 0.0)
    return mask, excess


def _measure(p: SimParams, d_true: np.ndarray, nodes: tuple[str, ...], streams, missing) -> tuple[np.ndarray, np.ndarray]:
    sig = np.array([p.sigma_m[n] for n in nodes])
    d = biased(d_true, nodes, p.calib) if p.bias else d_true.copy()
    d = d + streams["noise"].normal(0.0, 1.0, size=d.shape) * sig
    mask, exc = nlos_excess(streams["nlos"], d.shape, p.nlos_rate, p.nlos_scale_m, p.nlos_shape)
    d = d + exc
    ok = missing_mask(streams["missing"], d.shape[0], d.shape[1], missing) if missing is not None else \
        np.ones(d.shape, bool)
    d = np.where(ok, d, np.nan)
    return d, mask & ok


def simulate_localization(p: SimParams) -> LocalizationSim:
    """A 2D localization experiment (thesis 7.1); deterministic in ``p``."""
    p.validate()
    s = _streams(p.seed)
    walk, corners = conditioned_walk(p, s["walk"])
    nodes = tuple(p.nodes)
    if len(nodes) != 4:
        raise ValueError("the thesis 7.1 set-up has 4 anchors (one per corner)")
    anchors = {n: (float(c[0]), float(c[1])) for n, c in zip(nodes, corners)}
    n_nodes = len(nodes)
    k = np.arange(1, n_nodes + 1)
    t_pkg = walk.t.copy()
    t_meas = t_pkg[:, None] - (n_nodes - k + 1)[None, :] * p.slot_s
    xy = position_at(walk, t_meas)                          # (n, N, 2)
    d_true = np.linalg.norm(xy - corners[None, :, :], axis=2)
    d_meas, nlos = _measure(p, d_true, nodes, s, p.missing)
    n_valid = np.isfinite(d_meas).sum(axis=1)
    hist = np.bincount(n_valid, minlength=n_nodes + 1)
    return LocalizationSim(p, walk, anchors, t_pkg, t_meas, d_true, d_meas, nlos, hist)


def simulate_calibration(p: SimParams, nodes: tuple[str, ...] = THESIS_NODES,
                         missing: str | float | None = None) -> CalibrationSim:
    """Static runs at ``p.calibration_distances_m``, ``p.samples_per_node`` sets per run, every
    node at the run's true distance; same bias, noise and NLOS model; no missing ranges unless
    ``missing`` is given. Deterministic in (p, nodes, missing)."""
    p = replace(p, nodes=tuple(nodes))
    p.validate()
    s = _streams(p.seed)
    runs = []
    t = p.t0_s + p.dt_s * np.arange(p.samples_per_node)
    for dist in p.calibration_distances_m:
        d_true = np.full((p.samples_per_node, len(nodes)), float(dist))
        d, nl = _measure(p, d_true, tuple(nodes), s, missing)
        runs.append(CalibrationRun(float(dist), t.copy(), d, nl))
    return CalibrationSim(p, tuple(nodes), runs)


def to_mm(d_m: np.ndarray) -> list[list[int | None]]:
    """Metres -> whole millimetres as the firmware prints them (None = missing)."""
    out = []
    for row in np.asarray(d_m, float):
        out.append([None if not np.isfinite(v) else int(np.rint(v * 1000.0)) for v in row])
    return out


def describe(p: SimParams) -> dict[str, Any]:
    """The ``[simulation]`` table of the experiment (everything needed for the PCRLB)."""
    nodes = list(p.nodes)
    d: dict[str, Any] = {
        "seed": int(p.seed),
        "motion_model": p.motion_model,
        "n_points": int(p.n_points),
        "dt_s": float(p.dt_s),
        "t0_s": float(p.t0_s),
        "x0": [float(v) for v in p.x0],
        "accel_sigma_mps2": float(p.accel_sigma_mps2),
        "area_m": float(p.area_m),
        "min_anchor_distance_m": float(p.min_anchor_distance_m),
        "slot_s": float(p.slot_s),
        "sigma_m": {n: float(p.sigma_m[n]) for n in nodes},
        "missing": p.missing if isinstance(p.missing, str) else float(p.missing),
        "bias": bool(p.bias),
        "nlos_rate": float(p.nlos_rate),
        "nlos_scale_m": float(p.nlos_scale_m),
        "nlos_shape": float(p.nlos_shape),
    }
    if p.missing == "table4.4":
        d["missing_p_after"] = [float(v) for v in TABLE_4_4_AFTER]
    if p.bias:
        d["bias_model"] = "d_meas = (d_true - a2) / a1"
        d["a1"] = {n: float(p.calib[n][0]) for n in nodes}
        d["a2_m"] = {n: float(p.calib[n][1]) for n in nodes}
    return d
