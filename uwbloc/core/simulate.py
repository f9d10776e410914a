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
- Area (``boundary``): ``"condition"`` (default, thesis 7.1): 4 anchors at the corners of a
  150 m x 150 m square. A free random walk starting at 1.4 m/s drifts ~700 m in 500 s, so the
  walk is *conditioned* on staying inside: walks are drawn from the seeded generator until
  one fits in the square (placed on the walk's bounding-box centre, corners rounded to whole
  metres) with every point >= 2 m from every anchor (thesis 7.1: the 2 m non-linear range,
  Ch. 5). Each accepted walk is an exact sample of the model; ``tries`` records how many
  were drawn (~1 in 440 is accepted with the cwna defaults). Small rooms (no free walk stays
  inside): ``"soft"`` fixes the room on the start point and adds a wall spring
  ``k (box - p)`` within ``wall_band_m`` of a line ``min_anchor_distance_m`` inside the
  anchors (smooth turns; :func:`soft_wall_walks`), ``"reflect"`` folds the free walk into that
  box (:func:`reflect`: instantaneous reversals). ``max_speed_mps`` conditions any of them on
  the top speed.
- Anchors: ``len(nodes)`` evenly spaced along the perimeter (:func:`perimeter_anchors`: 4 =
  the corners, 8 = corners and wall midpoints), at z = 0, or at distinct heights in
  0.5-3 m when the geometry has heights: ``dimension = 3`` (the tag's z is its own small
  cwna walk reflected into ``z_band_m``) or 2D with a known ``tag_height_m``.
- Timing: set j's package (host receive) time is ``t0 + j*dt``; the range to the k-th polled
  node (1-based, N nodes) is *measured* at ``t_package - (N - k + 1) * slot`` (thesis 6.2),
  and the true distance is taken at that instant (exact: a grid point of the cwna walk, or
  on the dwna's piecewise-quadratic path; before the first point the walk is extended
  backwards at constant velocity).
  ``timing = "per-range"``: no sets; the tag polls the anchors round-robin, range i to node
  ``i mod N`` at ``t0 + i * range_interval_s``, each its own record (rows of the arrays =
  polling rounds); the truth is given at every range time. ``"rounds"``: the same polling
  (same walk, ranges and noise for a seed) written as one set per round, package time one
  interval after its last range, so the thesis 6.2 rule with ``slot = range_interval_s``
  gives each range its true time (the per-range data grouped in sets, for comparisons).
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
from math import comb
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


TIMINGS = ("sets", "per-range", "rounds")
ROUND_TIMINGS = ("per-range", "rounds")   # the round-robin polling grid
BOUNDARIES = ("condition", "reflect", "soft")
# anchor heights when the set-up has heights (more than the thesis' 4 planar corners)
ANCHOR_Z_BAND_M = (0.5, 3.0)


def node_ids(n: int) -> tuple[str, ...]:
    """The anchor ids of an n-anchor set-up: 0x1 .. 0x<n> (hex, as the thesis numbers its nodes)."""
    return tuple(f"0x{i:x}" for i in range(1, n + 1))


def default_sigmas(nodes) -> dict[str, float]:
    """Table 5.4 per node; nodes beyond 0x5 take the row of ``(i - 1) mod 5`` (0x6 as 0x1, ...)."""
    return {n: TABLE_5_4_SIGMA_M[THESIS_NODES[i % 5]] for i, n in enumerate(nodes)}


def default_calib(nodes) -> dict[str, tuple[float, float]]:
    """Table 5.3 per node, cycled like :func:`default_sigmas` beyond 0x5."""
    return {n: TABLE_5_3[THESIS_NODES[i % 5]] for i, n in enumerate(nodes)}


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
    # timing: "sets" (thesis 6.2: one package per set, ranges one slot apart) or "per-range"
    # (no sets: the tag polls the anchors round-robin, one range every range_interval_s, each
    # range its own record stamped with its own measurement time)
    timing: str = "sets"
    range_interval_s: float = 0.05
    # geometry: 2 (planar, or with heights when tag_height_m is set) or 3 (the tag also walks in z)
    dimension: int = 2
    tag_height_m: float | None = None   # 2D with heights: the tag's known, constant height
    z_band_m: tuple[float, float] = (0.8, 1.8)   # 3D: the tag's z walk is reflected into this band
    accel_sigma_z_mps2: float = 0.02    # 3D: the z walk's white-noise acceleration (sqrt PSD, cwna)
    # "condition": walks drawn until one fits the square (thesis-sized areas); "reflect": the
    # walk is folded into the room (reflected at walls min_anchor_distance_m inside the anchors);
    # "soft": a spring turns the walk within wall_band_m of those walls (smooth turns)
    boundary: str = "condition"
    wall_band_m: float = 3.0
    max_speed_mps: float | None = None  # condition the walk on its top speed (None = no limit)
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
        if self.timing not in TIMINGS:
            raise ValueError(f"timing must be one of {TIMINGS}")
        if self.boundary not in BOUNDARIES:
            raise ValueError(f"boundary must be one of {BOUNDARIES}")
        if self.timing == "sets" and self.slot_s * len(self.nodes) >= self.dt_s:
            raise ValueError("the slots of one set must fit in one sampling interval (N * slot < dt)")
        if self.timing in ROUND_TIMINGS:
            ms = self.range_interval_s * 1000.0
            if not (self.range_interval_s > 0 and abs(ms - round(ms)) < 1e-9):
                raise ValueError("range_interval_s must be > 0 and a whole number of milliseconds "
                                 "(the log stamps times in ms)")
            if self.range_interval_s * len(self.nodes) > (self.n_points - 1) * self.dt_s:
                raise ValueError("the run is shorter than one polling round (more points or a shorter interval)")
        if len(self.nodes) < 3:
            raise ValueError("at least 3 anchors")
        if self.dimension not in (2, 3):
            raise ValueError("dimension must be 2 or 3")
        if self.dimension == 3 and self.tag_height_m is not None:
            raise ValueError("tag_height_m is for 2D with heights; in 3D the tag walks in z (z_band_m)")
        if self.dimension == 3:
            lo, hi = self.z_band_m
            if not (hi > lo) or self.accel_sigma_z_mps2 < 0:
                raise ValueError("z_band_m must be (low, high) with high > low; accel_sigma_z_mps2 >= 0")
            if self.motion_model != "cwna":
                raise ValueError("3D walks use the cwna motion model")
        if self.boundary in ("reflect", "soft"):
            if self.motion_model != "cwna":
                raise ValueError(f"boundary {self.boundary!r} works on the cwna walk's grid: use motion_model cwna")
            if self.area_m <= 2 * self.min_anchor_distance_m:
                raise ValueError("the room must be wider than twice min_anchor_distance_m")
            if self.boundary == "soft" and not (self.wall_band_m > 0
                                                and self.area_m > 2 * (self.min_anchor_distance_m + self.wall_band_m)):
                raise ValueError("boundary 'soft': the room must be wider than 2 * (min_anchor_distance_m + wall_band_m)")
        if self.max_speed_mps is not None and not self.max_speed_mps > float(np.hypot(*self.x0[2:4])):
            raise ValueError("max_speed_mps must exceed the initial speed")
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

    @property
    def has_heights(self) -> bool:
        """Anchors at different heights (ANCHOR_Z_BAND_M) when the geometry has heights: 3D, or
        2D with a known tag height; the thesis' planar set-up otherwise (every z = 0)."""
        return self.dimension == 3 or self.tag_height_m is not None

    def duration_s(self) -> float:
        return (self.n_points - 1) * self.dt_s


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
    # the tag's height: None = planar (z = 0); a number = constant (2D with heights); or the
    # 3D z walk on the grid (z_grid, vz_grid) and at the points (z, vz)
    z: np.ndarray | None = None
    vz: np.ndarray | None = None
    z_grid: np.ndarray | None = None
    vz_grid: np.ndarray | None = None
    tag_height: float | None = None
    reflections: int = 0           # wall reflections (boundary "reflect") or wall turns ("soft")
    max_wall_accel: float = 0.0    # "soft": the largest acceleration the walls applied (m/s^2)


@dataclass
class LocalizationSim:
    params: SimParams
    walk: Walk
    anchors: dict[str, tuple[float, ...]]   # id -> (x, y, z)
    t_package: np.ndarray          # (n,) package time of each set (per-range: each round's last range)
    t_meas: np.ndarray             # (n, N) measurement time of each range
    d_true: np.ndarray             # (n, N) true distance at t_meas (m)
    d_meas: np.ndarray             # (n, N) measured distance (m), NaN = missing
    nlos: np.ndarray               # (n, N) bool: NLOS excess added
    n_valid_hist: np.ndarray       # (N + 1,) sets (per-range: polling rounds) with 0..N valid ranges
    truth_t: np.ndarray | None = None     # truth sample times (sets: package times; per-range: every range time)
    truth_pos: np.ndarray | None = None   # (m, 3)
    truth_vel: np.ndarray | None = None   # (m, 3)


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
    # spawn(k) children depend only on their index: adding "z" last leaves the other four unchanged
    names = ("walk", "noise", "missing", "nlos", "z")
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


def perimeter_anchors(lo: np.ndarray, hi: np.ndarray, n: int, heights: bool) -> np.ndarray:
    """(n, 3): n anchors evenly spaced along the perimeter of the rectangle [lo, hi],
    counter-clockwise from the lower-left corner (n = 4: the corners ll, lr, ur, ul; n = 8:
    corners and wall midpoints, alternating). Heights: z = 0, or (``heights``) n distinct
    heights evenly spaced over :data:`ANCHOR_Z_BAND_M`, assigned in the golden-ratio order
    so that neighbours differ (n = 8: 0.5, 2.29, 1.21, 3.0, 1.93, 0.86, 2.64, 1.57 m), in cm."""
    w, h = float(hi[0] - lo[0]), float(hi[1] - lo[1])
    per = 2 * (w + h)
    out = np.zeros((n, 3))
    for i in range(n):
        s = per * i / n
        if s < w:
            xy = (lo[0] + s, lo[1])
        elif s < w + h:
            xy = (hi[0], lo[1] + (s - w))
        elif s < 2 * w + h:
            xy = (hi[0] - (s - w - h), hi[1])
        else:
            xy = (lo[0], hi[1] - (s - 2 * w - h))
        out[i, :2] = xy
    if heights and n > 1:
        frac = np.mod(np.arange(n) * (np.sqrt(5.0) - 1.0) / 2.0, 1.0)
        rank = np.argsort(np.argsort(frac))
        zlo, zhi = ANCHOR_Z_BAND_M
        out[:, 2] = np.round(zlo + (zhi - zlo) * rank / (n - 1), 2)
    return out


def square_anchors(pos: np.ndarray, area: float, min_dist: float, n: int = 4, heights: bool = False,
                   z: np.ndarray | float = 0.0) -> np.ndarray | None:
    """The anchors (:func:`perimeter_anchors`, (n, 3); n = 4: the corners ll, lr, ur, ul) of
    the whole-metre square of side ``area`` centred on the walk's bounding box, or None when the
    walk leaves it or comes within ``min_dist`` (3D, with the tag height ``z``) of an anchor."""
    lo = np.floor((pos.min(axis=0) + pos.max(axis=0)) / 2.0 - area / 2.0)
    hi = lo + area
    if (pos < lo).any() or (pos > hi).any():
        return None
    anchors = perimeter_anchors(lo, hi, n, heights)
    p3 = np.column_stack([pos, np.broadcast_to(np.asarray(z, float), (len(pos),))])
    d = np.linalg.norm(p3[:, None, :] - anchors[None, :, :], axis=2)
    if d.min() < min_dist:
        return None
    return anchors


def cwna_walks(rng: np.random.Generator, n_walks: int, t_grid: np.ndarray, x0, q: float, axes: int = 2):
    """``n_walks`` continuous-WNA walks sampled exactly on ``t_grid``: pos, vel (n_walks, G, axes)."""
    x0 = np.asarray(x0, float)
    h = np.diff(t_grid)
    z = rng.normal(0.0, 1.0, size=(n_walks, len(h), axes, 2))
    sq = np.sqrt(q)
    # Cholesky of q [[h^3/3, h^2/2], [h^2/2, h]] = L L^T: L = sqrt(q) [[sqrt(h^3/3), 0], [sqrt(3h)/2, sqrt(h)/2]]
    wp = sq * np.sqrt(h ** 3 / 3.0)[None, :, None] * z[..., 0]
    wv = sq * (np.sqrt(3.0 * h) / 2.0)[None, :, None] * z[..., 0] + sq * (np.sqrt(h) / 2.0)[None, :, None] * z[..., 1]
    p0, v0 = x0[0:axes], x0[axes:2 * axes]
    vel = np.empty((n_walks, len(t_grid), axes))
    vel[:, 0] = v0
    vel[:, 1:] = v0 + np.cumsum(wv, axis=1)
    pos = np.empty((n_walks, len(t_grid), axes))
    pos[:, 0] = p0
    pos[:, 1:] = p0 + np.cumsum(h[None, :, None] * vel[:, :-1] + wp, axis=1)
    return pos, vel


def reflect(pos: np.ndarray, vel: np.ndarray, lo, hi) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fold a walk into [lo, hi] per axis (reflection at the walls: the position mirrored, the
    velocity's sign flipped on every odd fold): (pos, vel, number of folds per sample).

    Folding a sample path is the reflected process on the sample times (exact on the grid;
    between grid points the walk is interpolated by the cubic Hermite of the folded samples)."""
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    L = hi - lo
    u = np.mod(pos - lo, 2.0 * L)
    odd = u > L
    p = lo + np.where(odd, 2.0 * L - u, u)
    v = np.where(odd, -vel, vel)
    folds = np.floor((pos - lo) / L).astype(np.int64)
    return p, v, folds


def wall_spring(p: SimParams) -> float:
    """boundary "soft": the spring constant k (1/s^2) of the walls: a tag entering the band at
    the reference speed (max_speed_mps, else 2 m/s) turns within the band, k = (v / band)^2,
    peak acceleration v^2 / band."""
    v = p.max_speed_mps if p.max_speed_mps is not None else 2.0
    return (v / p.wall_band_m) ** 2


def soft_wall_walks(rng: np.random.Generator, n_walks: int, t_grid: np.ndarray, x0, q: float,
                    lo_free, hi_free, k: float):
    """``n_walks`` cwna walks on ``t_grid`` whose acceleration also holds a wall spring: outside
    the free box [lo_free, hi_free] (per axis) a = k * (box - p), pushing the walk back: a smooth
    turn where "reflect" reverses the velocity at once. The white-noise part is the cwna's
    exact increment per step; the spring is added per step as a constant acceleration
    (``v += f h``, ``p += f h^2 / 2``, grid steps of at most a slot or a range interval).
    -> pos, vel (n_walks, G, 2), the spring's acceleration (n_walks, G - 1, 2)."""
    x0 = np.asarray(x0, float)
    h = np.diff(t_grid)
    z = rng.normal(0.0, 1.0, size=(n_walks, len(h), 2, 2))
    sq = np.sqrt(q)
    wp = sq * np.sqrt(h ** 3 / 3.0)[None, :, None] * z[..., 0]
    wv = sq * (np.sqrt(3.0 * h) / 2.0)[None, :, None] * z[..., 0] + sq * (np.sqrt(h) / 2.0)[None, :, None] * z[..., 1]
    lo_free = np.asarray(lo_free, float)
    hi_free = np.asarray(hi_free, float)
    pos = np.empty((n_walks, len(t_grid), 2))
    vel = np.empty((n_walks, len(t_grid), 2))
    f_all = np.empty((n_walks, len(h), 2))
    p_ = np.broadcast_to(x0[0:2], (n_walks, 2)).copy()
    v_ = np.broadcast_to(x0[2:4], (n_walks, 2)).copy()
    pos[:, 0], vel[:, 0] = p_, v_
    for i, hi_ in enumerate(h):
        f = k * (np.clip(p_, lo_free, hi_free) - p_)
        p_ = p_ + hi_ * v_ + 0.5 * hi_ * hi_ * f + wp[:, i]
        v_ = v_ + hi_ * f + wv[:, i]
        pos[:, i + 1], vel[:, i + 1], f_all[:, i] = p_, v_, f
    return pos, vel, f_all


def walk_grid(p: SimParams) -> tuple[np.ndarray, np.ndarray]:
    """(t_grid, index of each package time in it): every range's measurement time and every
    point time, from the first point time on (sets: earlier slots lie before it, and are
    reached by constant velocity backwards)."""
    t = p.t0_s + p.dt_s * np.arange(p.n_points)
    tm = range_times(p)
    g = np.unique(np.round(np.concatenate([t, tm[tm > t[0]].ravel()]), 9))
    return g, np.searchsorted(g, np.round(t, 9))


def range_times(p: SimParams) -> np.ndarray:
    """(rows, N) measurement time of every range. sets: row j = set j, node k (1-based) at
    ``t_package - (N - k + 1) * slot``; per-range: row r = polling round r, node k (0-based)
    at ``t0 + (r N + k) * range_interval`` (whole rounds within the run's duration)."""
    n_nodes = len(p.nodes)
    if p.timing in ROUND_TIMINGS:
        n_rounds = max(1, int(np.floor(p.duration_s() / (n_nodes * p.range_interval_s) + 1e-9)))
        i = np.arange(n_rounds * n_nodes).reshape(n_rounds, n_nodes)
        return np.round(p.t0_s + i * p.range_interval_s, 9)
    t = p.t0_s + p.dt_s * np.arange(p.n_points)
    k = np.arange(1, n_nodes + 1)
    return t[:, None] - (n_nodes - k + 1)[None, :] * p.slot_s


def _room(p: SimParams) -> tuple[np.ndarray, np.ndarray]:
    """boundary "reflect": the whole-metre room of side area_m centred on the start point."""
    lo = np.floor(np.asarray(p.x0[0:2], float) - p.area_m / 2.0)
    return lo, lo + p.area_m


def _z_walk(p: SimParams, rng: np.random.Generator, g: np.ndarray):
    """3D: the tag's z on the grid, a cwna walk (accel_sigma_z) from the band's middle at rest,
    reflected into z_band_m."""
    lo, hi = p.z_band_m
    z0 = 0.5 * (lo + hi)
    zp, zv = cwna_walks(rng, 1, g, (z0, 0.0), p.accel_sigma_z_mps2 ** 2, axes=1)
    zr, vr, _ = reflect(zp[0, :, 0], zv[0, :, 0], lo, hi)
    return zr, vr


def conditioned_walk(p: SimParams, rng: np.random.Generator, batch: int = 256,
                     z_rng: np.random.Generator | None = None) -> tuple[Walk, np.ndarray]:
    """The first walk drawn from ``rng`` that meets the conditions (see module doc); its anchors (N, 3)."""
    tried = 0
    t = p.t0_s + p.dt_s * np.arange(p.n_points)
    n_nodes = len(p.nodes)
    heights = p.has_heights
    zg = vzg = None
    if p.motion_model == "cwna":
        g, at = walk_grid(p)
        batch = max(8, min(batch, int(2e7 // (len(g) * 8))))
        if p.dimension == 3:
            zg, vzg = _z_walk(p, z_rng if z_rng is not None else np.random.default_rng(0), g)
    z_const = 0.0 if p.tag_height_m is None else float(p.tag_height_m)
    if p.boundary in ("reflect", "soft"):
        lo, hi = _room(p)
        anchors = perimeter_anchors(lo, hi, n_nodes, heights)
        m = p.min_anchor_distance_m
        if not ((np.asarray(p.x0[0:2]) > lo + m).all() and (np.asarray(p.x0[0:2]) < hi - m).all()):
            raise ValueError("the start point must lie inside the room, min_anchor_distance_m from its walls")
    while tried < p.max_tries:
        if p.boundary == "soft":
            band = p.wall_band_m
            pos_g, vel_g, f_g = soft_wall_walks(rng, batch, g, p.x0, p.accel_sigma_mps2 ** 2,
                                                lo + m + band, hi - m - band, wall_spring(p))
        elif p.motion_model == "cwna":
            pos_g, vel_g = cwna_walks(rng, batch, g, p.x0, p.accel_sigma_mps2 ** 2)
        else:
            pos_g, vel_g, acc_b = random_walks(rng, batch, p.n_points, p.dt_s, p.x0, p.accel_sigma_mps2)
        ok = np.ones(batch, bool)
        if p.max_speed_mps is not None:
            sp2 = (vel_g ** 2).sum(axis=2)
            if vzg is not None:
                sp2 = sp2 + vzg[None, :] ** 2
            ok &= sp2.max(axis=1) <= p.max_speed_mps ** 2
        if p.boundary == "condition":
            ext = pos_g.max(axis=1) - pos_g.min(axis=1)
            ok &= (ext <= p.area_m).all(axis=1)
        elif p.boundary == "soft":   # the walls' spring must keep the walk min_anchor_distance_m inside
            ok &= ((pos_g >= lo + m) & (pos_g <= hi - m)).all(axis=(1, 2))
        for i in np.flatnonzero(ok):
            refl = 0
            if p.boundary == "reflect":
                pg, vg, folds = reflect(pos_g[i], vel_g[i], lo + m, hi - m)
                refl = int(np.abs(np.diff(folds, axis=0)).sum())
                corners = anchors
            elif p.boundary == "soft":
                pg, vg = pos_g[i], vel_g[i]
                inband = np.abs(f_g[i]) > 0
                refl = int((inband[1:] & ~inband[:-1]).sum() + inband[0].sum())
                corners = anchors
            else:
                pg, vg = pos_g[i], vel_g[i]
                zz = zg if zg is not None else z_const
                corners = square_anchors(pg, p.area_m, p.min_anchor_distance_m, n_nodes, heights, zz)
                if corners is None:
                    continue
            if p.motion_model == "cwna":
                w = Walk(t, pg[at].copy(), vg[at].copy(), None, tries=tried + int(i) + 1,
                         t_grid=g, pos_grid=pg.copy(), vel_grid=vg.copy(), reflections=refl)
                if p.boundary == "soft":
                    w.max_wall_accel = float(np.linalg.norm(f_g[i], axis=1).max())
                if zg is not None:
                    w.z_grid, w.vz_grid, w.z, w.vz = zg, vzg, zg[at], vzg[at]
            else:
                w = Walk(t, pg.copy(), vg.copy(), acc_b[i].copy(), tries=tried + int(i) + 1)
            w.tag_height = p.tag_height_m
            return w, corners
        tried += batch
    what = (f"stayed inside a {p.area_m} m square" if p.boundary == "condition" else
            "stayed in the room" if p.boundary == "reflect" else
            f"was kept {p.min_anchor_distance_m} m inside the room's walls by their spring (wall_band_m "
            f"{p.wall_band_m}): a wider room or band, a lower accel sigma or a higher max speed (firmer walls)")
    if p.max_speed_mps is not None:
        what += f" below {p.max_speed_mps} m/s"
    raise ValueError(f"no random walk of {p.n_points} points with accel_sigma={p.accel_sigma_mps2} m/s^2 {what} "
                     f"in {tried} tries: fewer points, a larger area, another accel sigma"
                     + (" or --boundary soft / reflect (small rooms)" if p.boundary == "condition" else "")
                     + (" or a higher max speed" if p.max_speed_mps is not None else ""))


def position_at(walk: Walk, tq: np.ndarray) -> np.ndarray:
    """Exact horizontal position (x, y) of the walk at times ``tq`` (any shape).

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


def position3_at(walk: Walk, tq: np.ndarray) -> np.ndarray:
    """(x, y, z) at ``tq``: :func:`position_at` plus the tag's height (0 planar, the constant
    tag height, or the 3D z walk on its grid, Hermite in between)."""
    tq = np.asarray(tq, float)
    xy = position_at(walk, tq)
    if walk.z_grid is not None:
        z = hermite_at(walk.t_grid, walk.z_grid[:, None], walk.vz_grid[:, None], tq.ravel())[:, 0].reshape(tq.shape)
    else:
        z = np.full(tq.shape, 0.0 if walk.tag_height is None else float(walk.tag_height))
    return np.concatenate([xy, z[..., None]], axis=-1)


def velocity3_at_grid(walk: Walk, tq: np.ndarray) -> np.ndarray:
    """(vx, vy, vz) at times ``tq`` that are points or grid times of the walk (truth rows)."""
    tq = np.asarray(tq, float)
    if walk.t_grid is not None:
        i = np.searchsorted(walk.t_grid, np.round(tq, 9) - 1e-9)
        i = np.clip(i, 0, len(walk.t_grid) - 1)
        if not np.allclose(walk.t_grid[i], tq, atol=1e-6):
            raise ValueError("velocity requested off the walk's grid")
        v = walk.vel_grid[i]
        vz = walk.vz_grid[i] if walk.vz_grid is not None else np.zeros(len(tq))
    else:
        i = np.searchsorted(walk.t, np.round(tq, 9) - 1e-9)
        if not np.allclose(walk.t[np.clip(i, 0, len(walk.t) - 1)], tq, atol=1e-6):
            raise ValueError("velocity requested off the walk's points")
        v = walk.vel[i]
        vz = np.zeros(len(tq))
    return np.column_stack([v, vz])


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
    """A localization experiment (thesis 7.1 by default; see the module doc for the options);
    deterministic in ``p``."""
    p.validate()
    s = _streams(p.seed)
    nodes = tuple(p.nodes)
    walk, anchors3 = conditioned_walk(p, s["walk"], z_rng=s["z"])
    anchors = {n: tuple(float(v) for v in c) for n, c in zip(nodes, anchors3)}
    t_meas = range_times(p)
    xyz = position3_at(walk, t_meas)                        # (rows, N, 3)
    d_true = np.linalg.norm(xyz - anchors3[None, :, :], axis=2)
    d_meas, nlos = _measure(p, d_true, nodes, s, p.missing)
    n_valid = np.isfinite(d_meas).sum(axis=1)
    hist = np.bincount(n_valid, minlength=len(nodes) + 1)
    if p.timing in ROUND_TIMINGS:
        t_pkg = t_meas[:, -1] + (p.range_interval_s if p.timing == "rounds" else 0.0)
        truth_t = walk.t_grid if walk.t_grid is not None else np.unique(np.concatenate([walk.t, t_meas.ravel()]))
        truth_t = truth_t[truth_t <= t_meas[-1, -1] + 1e-9]
    else:
        t_pkg = walk.t.copy()
        truth_t = walk.t.copy()
    if walk.t_grid is not None:
        truth_pos = position3_at(walk, truth_t)
        truth_vel = velocity3_at_grid(walk, truth_t)
    else:   # dwna: exact anywhere
        truth_pos = position3_at(walk, truth_t)
        j = np.clip(np.searchsorted(walk.t, truth_t, side="right") - 1, 0, len(walk.t) - 1)
        acc = np.vstack([walk.acc, np.zeros((1, 2))])[j]
        truth_vel = np.column_stack([walk.vel[j] + acc * (truth_t - walk.t[j])[:, None], np.zeros(len(truth_t))])
    return LocalizationSim(p, walk, anchors, t_pkg, t_meas, d_true, d_meas, nlos, hist,
                           truth_t, truth_pos, truth_vel)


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
    d.update({"timing": p.timing, "dimension": int(p.dimension), "boundary": p.boundary})
    if p.timing in ROUND_TIMINGS:
        d["range_interval_s"] = float(p.range_interval_s)
    if p.max_speed_mps is not None:
        d["max_speed_mps"] = float(p.max_speed_mps)
    if p.boundary == "soft":
        d["wall_band_m"] = float(p.wall_band_m)
        d["wall_spring_per_s2"] = float(wall_spring(p))
    if p.tag_height_m is not None:
        d["tag_height_m"] = float(p.tag_height_m)
    if p.dimension == 3:
        d["z_band_m"] = [float(v) for v in p.z_band_m]
        d["accel_sigma_z_mps2"] = float(p.accel_sigma_z_mps2)
    if p.missing == "table4.4":
        d["missing_p_after"] = [float(v) for v in TABLE_4_4_AFTER]
    if p.bias:
        d["bias_model"] = "d_meas = (d_true - a2) / a1"
        d["a1"] = {n: float(p.calib[n][0]) for n in nodes}
        d["a2_m"] = {n: float(p.calib[n][1]) for n in nodes}
    return d
