"""The ``[twr]`` table of experiment.toml and a one-call conversion for ingest.

```toml
[twr]
method = "ds"                   # default for T records whose method is "cfg": ss | ds | sds
tick_s = 1.5650040064102564e-11 # device time unit (default DW1000: 1/(128*499.2 MHz))
wrap_bits = 40                  # counter width
max_distance_m = 300.0          # longer distances are rejected (twr_implausible_distance)
reply_tolerance_ppm = 100.0     # a reply may exceed its round by this much (clock offsets)
antenna_delay_ticks = { "0x1" = 16450.0, "0x2" = 16431.5 }   # per node (anchor) id; a tag id
                                # may be given too (its delay applies to the tag's timestamps)
antenna_delays_from = "../cal"  # or: the delays a calibration experiment's calibrate stage
                                # fitted (its artifacts/calibrate/antenna_delays.parquet);
                                # entries of antenna_delay_ticks override single nodes
```

Every key is optional. The serial reader (``uwbloc.io.formats.uwbloc_serial``) calls
:func:`twr_options` and :func:`convert` (both pure apart from reading ``exp`` and, with
``antenna_delays_from``, the other experiment's delays table), the ingest stage fingerprints
:meth:`TwrOptions.params`, calibrate fits the delays and the report's TWR section converts
every exchange with each method.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from uwbloc.config import Experiment
from uwbloc.core import twr as core
from uwbloc.errors import ConfigError, StageInputError

SECTION = "twr"


@dataclass(frozen=True)
class TwrOptions:
    method: str = "ds"
    tick_s: float = core.DW1000_TICK_S
    wrap_bits: int = 40
    max_distance_m: float = core.DEFAULT_MAX_DISTANCE_M
    reply_tolerance_ppm: float = core.DEFAULT_REPLY_TOLERANCE_PPM
    antenna_delay_ticks: dict[str, float] = field(default_factory=dict)
    delays_from: str | None = None  # the calibration experiment the delays came from (as configured)

    def params(self) -> dict:
        """JSON-able, for a stage's fingerprinted params."""
        return {"method": self.method, "tick_s": self.tick_s, "wrap_bits": self.wrap_bits,
                "max_distance_m": self.max_distance_m, "reply_tolerance_ppm": self.reply_tolerance_ppm,
                "antenna_delay_ticks": dict(sorted(self.antenna_delay_ticks.items())),
                "antenna_delays_from": self.delays_from}


def delays_file(exp: Experiment):
    """The antenna_delays.parquet ``[twr] antenna_delays_from`` points to, or None."""
    ref = exp.data.get(SECTION, {}).get("antenna_delays_from") if isinstance(exp.data.get(SECTION), dict) else None
    if not isinstance(ref, str):
        return None
    return (exp.root / ref).resolve() / "artifacts" / "calibrate" / "antenna_delays.parquet"


def _fitted_delays(exp: Experiment, ref: str) -> dict[str, float]:
    import pyarrow.parquet as pq  # lazy: pyarrow.parquet, only when the delays come from another experiment

    path = delays_file(exp)
    source = path.parents[2]  # <experiment>/artifacts/calibrate/antenna_delays.parquet
    if source == exp.root.resolve():
        raise ConfigError(exp.config_path, "twr.antenna_delays_from", "another (calibration) experiment", ref)
    if not path.exists():
        raise StageInputError(f"{exp.config_path}: [twr] antenna_delays_from = {ref!r}: {path} does not exist; "
                              f"run the calibration experiment first (uwbloc run {source})")
    rows = pq.read_table(path, columns=["node", "delay_ticks"]).to_pylist()
    return {str(r["node"]): float(r["delay_ticks"]) for r in rows if r["delay_ticks"] is not None}


def twr_options(exp: Experiment) -> TwrOptions:
    """Validate ``[twr]``; errors name the file and key."""
    s = exp.section(SECTION)
    method = s.str("method", "ds", choices=core.METHODS)
    tick_s = s.float("tick_s", core.DW1000_TICK_S, min=0.0, min_exclusive=True)
    wrap_bits = s.int("wrap_bits", 40, min=8)
    if wrap_bits > 62:
        raise ConfigError(exp.config_path, "twr.wrap_bits", "an integer <= 62", wrap_bits)
    max_d = s.float("max_distance_m", core.DEFAULT_MAX_DISTANCE_M, min=0.0, min_exclusive=True)
    tol = s.float("reply_tolerance_ppm", core.DEFAULT_REPLY_TOLERANCE_PPM, min=0.0)
    delays_sec = s.sub("antenna_delay_ticks")
    explicit: dict[str, float] = {}
    for k in list(delays_sec.data):
        explicit[str(k)] = delays_sec.float(k)
    ref = s.str("antenna_delays_from", None)
    known = set(exp.anchor_ids()) | {t.id for t in exp.tags}
    delays: dict[str, float] = {}
    if ref is not None:
        delays = {k: v for k, v in _fitted_delays(exp, ref).items() if k in known}
    delays.update(explicit)
    unknown = sorted(set(explicit) - known)
    if unknown:
        raise ConfigError(exp.config_path, f"twr.antenna_delay_ticks.{unknown[0]}",
                          "an anchor or tag id of this experiment (" + ", ".join(sorted(known)) + ")")
    s.check_unknown()
    return TwrOptions(method, tick_s, wrap_bits, max_d, tol, delays, ref)


def resolve_methods(opts: TwrOptions, method) -> np.ndarray:
    """Record methods (``ss``/``ds``/``sds``/``cfg``) -> object array, ``cfg`` replaced by the
    configured default."""
    m = np.asarray(method, dtype=object)
    if m.ndim == 0:
        m = np.array([m.item()], dtype=object)
    return np.where(m == "cfg", opts.method, m)


def convert(opts: TwrOptions, method, node, tag, poll_tx, poll_rx, resp_tx, resp_rx, final_tx, final_rx):
    """Distances of ``n`` exchanges with the configured tick, wrap, delays and limits.

    ``method``: per exchange ``ss``/``ds``/``sds``/``cfg`` (or one str); ``node``/``tag``: ids
    (str arrays); timestamps int64 arrays, -1 = missing. Returns ``(method_resolved object[n],
    tof_s float64[n], distance_m float64[n], reason object[n])``.
    """
    node = np.asarray(node).astype(str)
    tag = np.asarray(tag).astype(str)
    n = node.shape[0]
    m = resolve_methods(opts, method)
    if m.shape[0] == 1 and n != 1:
        m = np.full(n, m[0], dtype=object)
    d_anchor = np.array([opts.antenna_delay_ticks.get(x, 0.0) for x in node], dtype=np.float64) \
        if opts.antenna_delay_ticks else 0.0
    d_tag = np.array([opts.antenna_delay_ticks.get(x, 0.0) for x in tag], dtype=np.float64) \
        if opts.antenna_delay_ticks else 0.0
    dist, reason, tof = core.distances_from_timestamps(
        m, poll_tx, poll_rx, resp_tx, resp_rx, final_tx, final_rx, tick_s=opts.tick_s,
        wrap_bits=opts.wrap_bits, antenna_delay_ticks=d_anchor, tag_antenna_delay_ticks=d_tag,
        max_distance_m=opts.max_distance_m, reply_tolerance_ppm=opts.reply_tolerance_ppm, return_tof=True)
    return m, tof, dist, reason
