"""A simulated building-day: many tags ranging to a grid of anchors for hours (pure core).

numpy in, numpy out, no file I/O. The day is generated **block by block** (a block is
``BLOCK_S`` = 60 s of every tag), carrying each tag's motion state from one block to the
next, so memory is one block's arrays however long the day is; the writer
(``uwbloc.io.building_experiment``) formats and appends each block as it comes.

The model (documented in docs/scale.md):

- Floor: a ``width_m`` x ``depth_m`` rectangle; ``n_anchors`` anchors on a regular grid
  (``cols`` x ``rows`` cells, an anchor at each cell centre, filled row by row), ids
  ``0x1, 0x2, ...`` (as the thesis' nodes), all at z = 0 (a 2D experiment, as
  ``uwbloc simulate``).
- Motion per tag and axis: the velocity is an Ornstein-Uhlenbeck process sampled at the
  package times, ``v_{j+1} = phi v_j + sqrt(1 - phi^2) speed_sigma eps_j`` with
  ``phi = exp(-dt / tau)`` (stationary std ``speed_sigma``, correlation time ``tau``: people
  walking, stopping, turning; unlike the thesis' DWNA walk its speed stays bounded over a
  day). The acceleration is piecewise constant between package times
  (``a_j = (v_{j+1} - v_j) / dt``), so the free path is piecewise quadratic; walls reflect
  it: the path on the floor is the free path folded into the rectangle (a triangle wave
  per axis, which is an exact mirror reflection; the velocity's sign flips with the fold).
- Timing: tag k ranges every ``dt = 1 / rate_hz`` with its own phase (whole ms, uniform in
  [0, dt)); package (host receive) times are whole milliseconds, as the host prints them
  with 3 decimals. A set polls the ``poll`` anchors nearest to the tag at the package time
  (in anchor order: that order defines the slots); the range to the k-th of N polled
  anchors is measured at ``t_package - (N - k + 1) * slot_s`` (thesis 6.2, as
  ``uwbloc simulate``), its true distance taken on the path at that instant.
- Ranges: ``d = bias(d_true) + N(0, sigma_i^2)``; ``sigma_i`` cycles through Table 5.4's
  five node deviations, ``bias`` (optional) through Table 5.3's fits; missing ranges follow
  Table 4.4 'after' (``uwbloc.core.simulate.missing_mask``). Whole millimetres, >= 0.

Random streams: ``SeedSequence(seed)`` spawns one sequence per tag, which spawns the tag's
start, motion, noise and missing streams; each block draws a fixed number of values from
each, so the day is a function of the parameters alone (not of how it is written), and a
tag's data do not change when tags are added after it.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from uwbloc.core import simulate as sim

BLOCK_S = 60.0                       # generation block (model constant: fixes the random draws)
T0_UNIX_S = 1_767_571_200.0          # 2026-01-05T00:00:00Z: the default start of the day
THESIS_SIGMAS_M = tuple(sim.TABLE_5_4_SIGMA_M[n] for n in sim.THESIS_NODES)
THESIS_BIASES = tuple(sim.TABLE_5_3[n] for n in sim.THESIS_NODES)


@dataclass(frozen=True)
class BuildingParams:
    seed: int
    n_tags: int = 100
    rate_hz: float = 10.0
    duration_s: float = 86_400.0
    n_anchors: int = 12
    width_m: float = 60.0
    depth_m: float = 30.0
    poll: int = 8
    slot_s: float = 0.006
    speed_sigma_mps: float = 0.7
    tau_s: float = 20.0
    bias: bool = False
    missing: str | float = "table4.4"
    t0_s: float = T0_UNIX_S

    @property
    def dt_ms(self) -> int:
        return int(round(1000.0 / self.rate_hz))

    @property
    def n_polled(self) -> int:
        return min(self.poll, self.n_anchors)

    @property
    def sets_per_tag(self) -> int:
        return int(math.floor(self.duration_s * 1000.0 / self.dt_ms + 1e-9))

    @property
    def sets_per_block(self) -> int:
        return int(round(BLOCK_S * 1000.0 / self.dt_ms))

    @property
    def n_blocks(self) -> int:
        return -(-self.sets_per_tag // self.sets_per_block)

    def validate(self) -> None:
        if self.n_tags < 1 or self.n_tags > 9999:
            raise ValueError("tags must be 1..9999")
        if not self.rate_hz > 0 or abs(1000.0 / self.rate_hz - self.dt_ms) > 1e-9 or self.dt_ms < 1:
            raise ValueError(f"rate {self.rate_hz} Hz: the interval 1000/rate must be a whole number of ms")
        if (self.sets_per_block * self.dt_ms) != int(BLOCK_S * 1000):
            raise ValueError(f"rate {self.rate_hz} Hz: the interval must divide {BLOCK_S:g} s")
        if self.sets_per_tag < 1:
            raise ValueError("duration shorter than one ranging interval")
        if self.n_anchors < 3:
            raise ValueError("at least 3 anchors")
        if self.poll < 3:
            raise ValueError("a set polls at least 3 anchors")
        if self.n_polled * self.slot_s * 1000.0 >= self.dt_ms:
            raise ValueError(f"{self.n_polled} slots of {self.slot_s} s do not fit in one {self.dt_ms} ms interval")
        if not (self.width_m > 0 and self.depth_m > 0 and self.speed_sigma_mps >= 0 and self.tau_s > 0
                and self.slot_s >= 0):
            raise ValueError("width, depth, tau must be > 0; speed sigma, slot >= 0")
        if isinstance(self.missing, str):
            if self.missing != "table4.4":
                raise ValueError("missing must be 'table4.4' or a probability")
        elif not 0.0 <= float(self.missing) <= 1.0:
            raise ValueError("missing rate must be in [0, 1]")
        if self.t0_s < 0 or self.t0_s + self.duration_s >= 1e12:
            raise ValueError("t0 out of range (host times have at most 15 significant digits)")


def tag_ids(n: int) -> list[str]:
    return [f"T{i + 1:03d}" for i in range(n)]


def anchor_ids(n: int) -> list[str]:
    return [f"0x{i + 1:x}" for i in range(n)]


def anchor_grid(p: BuildingParams) -> np.ndarray:
    """(n_anchors, 2): cell centres of the most square grid with >= n cells, row by row."""
    n = p.n_anchors
    cols = max(1, int(math.ceil(math.sqrt(n * p.width_m / p.depth_m))))
    rows = -(-n // cols)
    k = np.arange(n)
    x = (k % cols + 0.5) * p.width_m / cols
    y = (k // cols + 0.5) * p.depth_m / rows
    return np.round(np.stack([x, y], axis=1), 3)


def anchor_sigmas(p: BuildingParams) -> np.ndarray:
    return np.array([THESIS_SIGMAS_M[i % 5] for i in range(p.n_anchors)])


def anchor_biases(p: BuildingParams) -> np.ndarray:
    """(n_anchors, 2): (a1, a2) of d_true = a1 d_meas + a2 (identity when bias is off)."""
    if not p.bias:
        return np.tile([1.0, 0.0], (p.n_anchors, 1))
    return np.array([THESIS_BIASES[i % 5] for i in range(p.n_anchors)], float)


def fold(x: np.ndarray, length: float) -> tuple[np.ndarray, np.ndarray]:
    """Mirror-reflect free coordinates into [0, length]: (folded, d folded / d free = +-1)."""
    m = np.mod(x, 2.0 * length)
    up = m <= length
    return np.where(up, m, 2.0 * length - m), np.where(up, 1.0, -1.0)


@dataclass
class Block:
    """One block of the day. Lines are sorted by (t_ms, tag)."""

    index: int
    t_ms: np.ndarray        # (n,) int64 package time, ms (absolute)
    tag: np.ndarray         # (n,) int32 tag index
    seq: np.ndarray         # (n,) int64 the tag's set counter, 1-based
    polled: np.ndarray      # (n, N) int16 anchor indices in poll order
    mm: np.ndarray          # (n, N) int64 distances, -1 = missing
    truth_t_ms: np.ndarray  # (n_tags, m) int64 package times per tag
    truth_pos: np.ndarray   # (n_tags, m, 2) position on the floor at the package times
    truth_vel: np.ndarray   # (n_tags, m, 2) velocity there


class _TagStreams:
    def __init__(self, ss: np.random.SeedSequence):
        start, motion, noise, missing = ss.spawn(4)
        self.start = np.random.default_rng(start)
        self.motion = np.random.default_rng(motion)
        self.noise = np.random.default_rng(noise)
        self.missing = np.random.default_rng(missing)


def blocks(p: BuildingParams) -> Iterator[Block]:
    """The day, one :class:`Block` at a time (memory: one block)."""
    p.validate()
    T, N, A = p.n_tags, p.n_polled, p.n_anchors
    anchors = anchor_grid(p)
    sig = anchor_sigmas(p)
    ab = anchor_biases(p)
    dt = p.dt_ms / 1000.0
    phi = math.exp(-dt / p.tau_s)
    c = math.sqrt(max(0.0, 1.0 - phi * phi)) * p.speed_sigma_mps
    size = np.array([p.width_m, p.depth_m])
    streams = [_TagStreams(s) for s in np.random.SeedSequence(int(p.seed)).spawn(T)]
    # per tag: phase (ms), free position, velocity, last acceleration (for the slots before t_0)
    phase = np.empty(T, np.int64)
    pos = np.empty((T, 2))
    vel = np.empty((T, 2))
    for k, s in enumerate(streams):
        phase[k] = int(s.start.integers(0, p.dt_ms))
        pos[k] = s.start.random(2) * size
        vel[k] = s.start.normal(0.0, p.speed_sigma_mps, 2)
    acc_prev = np.zeros((T, 2))
    t0_ms = int(round(p.t0_s * 1000.0))
    slot_back = (N - np.arange(1, N + 1) + 1) * p.slot_s          # (N,) s before the package time
    M = p.sets_per_block
    for b in range(p.n_blocks):
        j0 = b * M
        m = min(M, p.sets_per_tag - j0)
        # velocities at the m package times of the block (OU recursion, vectorised over tags/axes)
        eps = np.stack([s.motion.standard_normal((M, 2))[:m] for s in streams])       # (T, m, 2)
        v = np.empty((T, m, 2))
        v[:, 0] = vel
        for i in range(1, m):       # the AR(1) recursion, vectorised over tags and axes
            v[:, i] = phi * v[:, i - 1] + c * eps[:, i - 1]
        v_next = phi * v[:, -1] + c * eps[:, m - 1]                                   # velocity at the next block
        acc = np.empty((T, m, 2))
        acc[:, :-1] = (v[:, 1:] - v[:, :-1]) / dt
        acc[:, -1] = (v_next - v[:, -1]) / dt
        steps = np.concatenate([np.zeros((T, 1, 2)), np.cumsum(0.5 * dt * (v[:, :-1] + v[:, 1:]), axis=1)], axis=1)
        p_free = pos[:, None, :] + steps                                              # (T, m, 2)
        # the acceleration held on the interval before each package time
        a_before = np.concatenate([acc_prev[:, None, :], acc[:, :-1]], axis=1)       # (T, m, 2)
        pos = p_free[:, -1] + 0.5 * dt * (v[:, -1] + v_next)
        vel, acc_prev = v_next, acc[:, -1]

        fx, sx = fold(p_free[..., 0], p.width_m)
        fy, sy = fold(p_free[..., 1], p.depth_m)
        floor = np.stack([fx, fy], axis=-1)                                           # (T, m, 2)
        tvel = np.stack([v[..., 0] * sx, v[..., 1] * sy], axis=-1)
        # polled anchors: the N nearest at the package time, in anchor order
        d_pkg = np.linalg.norm(floor[:, :, None, :] - anchors[None, None], axis=-1)    # (T, m, A)
        if N < A:
            near = np.argpartition(d_pkg, N - 1, axis=-1)[..., :N]
            polled = np.sort(near, axis=-1)
        else:
            polled = np.broadcast_to(np.arange(A), (T, m, A)).copy()
        # true distances at the slot instants (backwards from the package time on the quadratic path)
        s_b = slot_back[None, None, :, None]
        p_meas = p_free[:, :, None, :] - v[:, :, None, :] * s_b + 0.5 * a_before[:, :, None, :] * s_b * s_b
        mx, _ = fold(p_meas[..., 0], p.width_m)
        my, _ = fold(p_meas[..., 1], p.depth_m)
        apos = anchors[polled]                                                        # (T, m, N, 2)
        d_true = np.hypot(mx - apos[..., 0], my - apos[..., 1])
        a1, a2 = ab[polled, 0], ab[polled, 1]
        d = (d_true - a2) / a1
        noise = np.stack([s.noise.standard_normal((M, N))[:m] for s in streams])
        d = d + noise * sig[polled]
        ok = np.stack([sim.missing_mask(s.missing, M, N, p.missing)[:m] for s in streams])
        mm = np.where(ok, np.maximum(np.rint(d * 1000.0), 0.0), -1).astype(np.int64)

        j = j0 + np.arange(m)
        t_ms = t0_ms + phase[:, None] + j[None, :] * p.dt_ms                          # (T, m)
        tag = np.broadcast_to(np.arange(T, dtype=np.int32)[:, None], (T, m))
        order = np.lexsort((tag.ravel(), t_ms.ravel()))
        yield Block(index=b, t_ms=t_ms.ravel()[order], tag=tag.ravel()[order],
                    seq=np.broadcast_to(j[None, :] + 1, (T, m)).ravel()[order].astype(np.int64),
                    polled=polled.reshape(T * m, N)[order].astype(np.int16),
                    mm=mm.reshape(T * m, N)[order],
                    truth_t_ms=t_ms, truth_pos=floor, truth_vel=tvel)


def describe(p: BuildingParams) -> dict:
    """The ``[simulation]`` table: every model parameter."""
    d = {
        "seed": int(p.seed), "motion_model": "ou-velocity-reflected", "n_tags": int(p.n_tags),
        "rate_hz": float(p.rate_hz), "duration_s": float(p.duration_s), "t0_s": float(p.t0_s),
        "block_s": BLOCK_S, "width_m": float(p.width_m), "depth_m": float(p.depth_m),
        "n_anchors": int(p.n_anchors), "poll": int(p.n_polled), "slot_s": float(p.slot_s),
        "speed_sigma_mps": float(p.speed_sigma_mps), "tau_s": float(p.tau_s),
        "sigma_m": {a: float(s) for a, s in zip(anchor_ids(p.n_anchors), anchor_sigmas(p))},
        "missing": p.missing if isinstance(p.missing, str) else float(p.missing),
        "bias": bool(p.bias),
    }
    if p.bias:
        ab = anchor_biases(p)
        d["bias_model"] = "d_meas = (d_true - a2) / a1"
        d["a1"] = {a: float(v) for a, v in zip(anchor_ids(p.n_anchors), ab[:, 0])}
        d["a2_m"] = {a: float(v) for a, v in zip(anchor_ids(p.n_anchors), ab[:, 1])}
    return d
