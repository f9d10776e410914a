"""The estimator interface: what the localize stage hands an estimator and what it gets back.

Every estimator (EKF normal form, separated form, robust EKF, RTS smoother,
self-localization, ...) is a function ``estimate(inp: EstimatorInput, params: dict) ->
EstimatorResult`` registered under a name with :func:`register_algorithm`. The localize
stage builds one :class:`EstimatorInput` per tag from ``apply/ranges.parquet`` (pure
numpy: no file I/O in the core), calls the configured algorithms and writes their
results.

Conventions
-----------
- One row per *measurement set* (one distance message of one tag), time-ordered.
  ``N`` = number of anchors (columns, in the order of ``anchor_ids``).
- ``d[k, j]`` is the (calibrated) distance of set k to anchor j in metres; NaN when the
  range is missing or was marked invalid upstream (ingest/trim). ``sigma[k, j]`` its
  standard deviation (m), from the calibration (or ``[apply] sigma_m``).
- ``t_set[k]`` the set's time (host package time, s); ``t_node[k, j]`` the time of the
  individual range (stamp stage, s); NaN where no range exists.
- Anchors: ``anchors (N, 3)`` in the world frame, NaN where unknown (z NaN = unknown height);
  ``anchor_known[j]`` says whether anchor j's position may be used as known.
- ``dimension`` 2 or 3. In 2D with known heights (``tag_height`` not None and anchor z
  known), the range model is sqrt(dx^2 + dy^2 + dz^2) with dz = z_anchor - tag_height
  constant; otherwise planar (dz = 0). See :mod:`uwbloc.core.estimators.ranging`.
- A result has one estimate per *set* (``set_row[i]`` = index of the input set it belongs
  to; an estimator may skip sets before it is initialised). ``t[i]`` is the estimate's
  time (the set time for the normal form; the last range's time for the separated form,
  then predicted to ``t_set``: see each module).
- Per-range status (``status (n, N)`` int8) uses the codes in :data:`STATUS`; the reason
  string for each code is :data:`STATUS_REASON` (null for "used").

A registered callable must not modify its input and must return arrays of the shapes
documented in :class:`EstimatorResult` (``validate()`` checks them; the stage calls it).
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

import uwbloc.core.estimators as _estimators

# ---------------------------------------------------------------------------- statuses
USED = 0            # range entered the update with full weight
MISSING = 1         # no valid range in the input (NaN): nothing to use
GATED = 2           # rejected by the NIS / chi-square innovation gate
DOWNWEIGHTED = 3    # used, but with a robust weight < 0.5 (IRLS: counted as rejected)
NOT_PROCESSED = 4   # valid range the estimator did not reach (e.g. before initialisation)
NO_ANCHOR = 5       # the anchor's position is unknown to this estimator

STATUS = {USED: "used", MISSING: "missing", GATED: "gated", DOWNWEIGHTED: "downweighted",
          NOT_PROCESSED: "not_processed", NO_ANCHOR: "anchor_unknown"}
STATUS_REASON: dict[int, str | None] = {
    USED: None, MISSING: "missing_or_invalid", GATED: "nis_gate", DOWNWEIGHTED: "robust_downweight",
    NOT_PROCESSED: "not_processed", NO_ANCHOR: "anchor_unknown"}


@dataclass
class EstimatorInput:
    """One tag's measurement sets, time-ordered (see the module docstring)."""

    tag: str
    t_set: np.ndarray            # (n,) float64 s
    t_node: np.ndarray           # (n, N) float64 s, NaN where no range
    d: np.ndarray                # (n, N) float64 m, NaN = missing/invalid
    sigma: np.ndarray            # (n, N) float64 m
    anchors: np.ndarray          # (N, 3) float64 m, NaN unknown
    anchor_known: np.ndarray     # (N,) bool
    anchor_ids: list[str]
    dimension: int = 2           # 2 or 3
    tag_height: float | None = None   # known tag antenna height (2D with known heights)
    slot_s: float = 0.03         # nominal time between two ranges of a set
    set_index: np.ndarray | None = None  # (n,) int64, the sets' set_index in the ranges table
    prior_pos: np.ndarray | None = None  # (3,) initial position, if known (e.g. from config)
    prior_vel: np.ndarray | None = None  # (3,)
    truth_t: np.ndarray | None = None    # ground truth, for tuning with the RMSE criterion only
    truth_pos: np.ndarray | None = None  # (m, 3)
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def n_sets(self) -> int:
        return int(self.d.shape[0])

    @property
    def n_anchors(self) -> int:
        return int(self.d.shape[1])

    def valid(self) -> np.ndarray:
        """(n, N) bool: range present, finite, positive, and anchor position usable."""
        ok = np.isfinite(self.d) & (self.d > 0) & np.isfinite(self.sigma) & (self.sigma > 0)
        return ok & self.anchor_usable()[None, :]

    def median_sigma(self) -> np.ndarray:
        """(N,) the median sigma of each anchor's valid ranges (NaN for an anchor without any)."""
        valid = self.valid()
        return np.array([float(np.median(self.sigma[valid[:, j], j])) if valid[:, j].any() else np.nan
                         for j in range(self.n_anchors)])

    def anchor_usable(self) -> np.ndarray:
        return self.anchor_known & np.all(np.isfinite(self.anchors[:, :2]), axis=1)

    def rows(self, lo: int, hi: int) -> "EstimatorInput":
        """Sets lo..hi-1 (a time chunk; the per-set arrays are views, the rest shared)."""
        per_set = {f: getattr(self, f)[lo:hi] for f in ("t_set", "t_node", "d", "sigma")}
        if self.set_index is not None:
            per_set["set_index"] = self.set_index[lo:hi]
        return replace(self, **per_set)

    def validate(self) -> None:
        n, N = self.d.shape
        for name, shape in (("t_set", (n,)), ("t_node", (n, N)), ("sigma", (n, N)), ("anchors", (N, 3)),
                            ("anchor_known", (N,))):
            a = getattr(self, name)
            if a.shape != shape:
                raise ValueError(f"EstimatorInput.{name}: shape {a.shape}, expected {shape}")
        if len(self.anchor_ids) != N:
            raise ValueError(f"EstimatorInput.anchor_ids: {len(self.anchor_ids)} ids for {N} anchors")
        if self.dimension not in (2, 3):
            raise ValueError(f"EstimatorInput.dimension: {self.dimension}, expected 2 or 3")
        if n > 1 and np.any(np.diff(self.t_set) < 0):
            raise ValueError("EstimatorInput.t_set: not time-ordered")


@dataclass
class EstimatorResult:
    """One estimator's output for one tag. m = number of estimates, n/N as in the input."""

    algorithm: str
    tag: str
    t: np.ndarray                 # (m,) s
    set_row: np.ndarray           # (m,) int64: input set (row of d) this estimate belongs to
    pos: np.ndarray               # (m, 3) m (z = tag height or 0 in 2D)
    vel: np.ndarray               # (m, 3) m/s (NaN when the estimator has no velocity)
    cov_pos: np.ndarray           # (m, 3, 3) position covariance (NaN where unknown, e.g. z in 2D)
    cov_vel: np.ndarray           # (m, 3, 3) velocity covariance
    nis: np.ndarray               # (m,) normalised innovation squared of the set (sum over used ranges)
    nis_dof: np.ndarray           # (m,) int: number of scalar innovations in nis
    n_used: np.ndarray            # (m,) int
    n_rejected: np.ndarray        # (m,) int (gated + downweighted)
    status: np.ndarray            # (n, N) int8 codes in STATUS
    innovation: np.ndarray        # (n, N) float m: d - h(x_pred) (NaN where not computed)
    weight: np.ndarray | None = None       # (n, N) robust weight (1 = full), if robust
    anchors_est: np.ndarray | None = None  # (N, 3) estimated anchor positions (self-localization)
    cost_history: list[float] | None = None  # cost per iteration (optimisers)
    smoothed: bool = False
    params: dict[str, Any] = field(default_factory=dict)   # parameters actually used
    extras: dict[str, Any] = field(default_factory=dict)   # JSON-able summary figures

    def validate(self, inp: EstimatorInput) -> None:
        m = len(self.t)
        n, N = inp.d.shape
        for name, shape in (("set_row", (m,)), ("pos", (m, 3)), ("vel", (m, 3)), ("cov_pos", (m, 3, 3)),
                            ("cov_vel", (m, 3, 3)), ("nis", (m,)), ("nis_dof", (m,)), ("n_used", (m,)),
                            ("n_rejected", (m,)), ("status", (n, N)), ("innovation", (n, N))):
            a = np.asarray(getattr(self, name))
            if a.shape != shape:
                raise ValueError(f"{self.algorithm}: result.{name} has shape {a.shape}, expected {shape}")
        if self.anchors_est is not None and np.asarray(self.anchors_est).shape != (N, 3):
            raise ValueError(f"{self.algorithm}: result.anchors_est shape {np.shape(self.anchors_est)}, expected {(N, 3)}")

    def reasons(self) -> np.ndarray:
        """(n, N) object array of reason strings (None where used)."""
        out = np.empty(self.status.shape, dtype=object)
        for code, r in STATUS_REASON.items():
            out[self.status == code] = r
        return out


Estimator = Callable[[EstimatorInput, dict[str, Any]], EstimatorResult]


@dataclass(frozen=True)
class AlgorithmInfo:
    """What the localize stage needs to know of a registered algorithm.

    - ``multi_tag``: called once with the list of every tag's input (joint estimators:
      rigid body, self-localization) and returns a list of results, one per tag.
    - ``params``: which of the stage's common ``[localize]`` parameters it takes: ``"filter"``
      = every :class:`~uwbloc.core.estimators.params.FilterParams` key (the EKF family), a
      tuple of key names (e.g. the batch smoothers: accel_sigma, q_factor, r_factor), or ``()``.
    - ``extra_params``: further keys its ``[localize.<name>]`` table may hold.
    - ``bound``: the Cramer-Rao bound of its own kind that the score stage compares it with:
      ``"filter-normal"``, ``"filter-separated"`` (a causal filter's PCRLB), ``"smoother"``
      (the fixed-interval smoothing bound) or None (no bound: e.g. self-localization).
    - ``chunks``: ``chunks(inp, params)`` -> a runner over time chunks with the state carried
      (:class:`~uwbloc.core.estimators.filtering.EkfChunks`: ``cuts(size)``, ``run(lo, hi)``,
      ``extras()``), for causal filters; None: the whole recording in one call.
    - ``raw_ranges``: it takes each tag's ranges as apply wrote them, not the localize stage's
      self-calibrated ones (``[localize] self_calibrate``): an estimator calibration-free by
      design (selfloc: the anchors' positions come from the ranges, so a correction computed
      at the configured positions does not apply to it).
    """

    name: str
    fn: Callable
    help: str
    multi_tag: bool = False
    params: str | tuple[str, ...] = ()
    extra_params: tuple[str, ...] = ()
    bound: str | None = None
    chunks: Callable | None = None
    raw_ranges: bool = False


ALGORITHMS: dict[str, Estimator] = {}
ALGORITHM_HELP: dict[str, str] = {}
INFO: dict[str, AlgorithmInfo] = {}
BOUND_KINDS = ("filter-normal", "filter-separated", "smoother")


def register_algorithm(name: str, help: str = "", *, multi_tag: bool = False,
                       params: str | tuple[str, ...] = (), extra_params: tuple[str, ...] = (),
                       bound: str | None = None, chunks: Callable | None = None,
                       raw_ranges: bool = False) -> Callable[[Estimator], Estimator]:
    """Decorator: ``@register_algorithm("ekf-normal", "one update per set", params="filter",
    bound="filter-normal")`` (see :class:`AlgorithmInfo`)."""
    if bound is not None and bound not in BOUND_KINDS:
        raise ValueError(f"bound: expected one of {BOUND_KINDS} or None, got {bound!r}")

    def deco(fn: Estimator) -> Estimator:
        h = help or (fn.__doc__ or "").strip().split("\n")[0]
        ALGORITHMS[name] = fn
        ALGORITHM_HELP[name] = h
        INFO[name] = AlgorithmInfo(name, fn, h, multi_tag, params, tuple(extra_params), bound, chunks, raw_ranges)
        return fn

    return deco


def info(name: str) -> AlgorithmInfo:
    load_algorithms()
    if name not in INFO:
        raise KeyError(f"unknown localization algorithm {name!r}; known: {', '.join(sorted(INFO))}")
    return INFO[name]


def load_algorithms() -> None:
    """Import every module of ``uwbloc.core.estimators`` so their algorithms register."""
    for m in pkgutil.iter_modules(_estimators.__path__):
        if not m.name.startswith("_") and m.name != "api":
            importlib.import_module(f"uwbloc.core.estimators.{m.name}")


def get_algorithm(name: str) -> Estimator:
    load_algorithms()
    if name not in ALGORITHMS:
        raise KeyError(f"unknown localization algorithm {name!r}; known: {', '.join(sorted(ALGORITHMS))}")
    return ALGORITHMS[name]


def empty_result(algorithm: str, inp: EstimatorInput, m: int = 0) -> EstimatorResult:
    """A result with m estimates, all NaN / zero, and every range MISSING or NOT_PROCESSED."""
    n, N = inp.d.shape
    status = np.where(inp.valid(), NOT_PROCESSED, MISSING).astype(np.int8)
    status[:, ~inp.anchor_usable()] = np.where(np.isfinite(inp.d[:, ~inp.anchor_usable()]), NO_ANCHOR, MISSING)
    nan3 = np.full((m, 3), np.nan)
    return EstimatorResult(
        algorithm=algorithm, tag=inp.tag, t=np.full(m, np.nan), set_row=np.zeros(m, np.int64),
        pos=nan3.copy(), vel=nan3.copy(), cov_pos=np.full((m, 3, 3), np.nan), cov_vel=np.full((m, 3, 3), np.nan),
        nis=np.full(m, np.nan), nis_dof=np.zeros(m, np.int64), n_used=np.zeros(m, np.int64),
        n_rejected=np.zeros(m, np.int64), status=status, innovation=np.full((n, N), np.nan))
