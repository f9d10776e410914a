"""The ``[ingest]`` table (and ``[[raw]] max_distance_m``), read by the ingest stage and
by every range reader of ``uwbloc.io.formats``.

```toml
[ingest]
max_distance_m = 500.0   # a distance above this (m) is absurd: the line is quarantined
fast = true              # vectorised parser for the common D-record shape (false: exact path only)
```
"""

from __future__ import annotations

from uwbloc.config import Experiment, RawLog

DEFAULT_MAX_DISTANCE_M = 500.0


def ingest_options(exp: Experiment, raw: RawLog | None = None, extra: tuple[str, ...] = ()) -> dict:
    """Validated ``[ingest]`` options, with per-file ``[[raw]] max_distance_m``.

    ``[[raw]]`` tables also carry keys of other stages (calibration's ``true_distance_m``,
    ``pose``), so unknown keys there are not reported; ``extra`` is unused (kept for readers).
    """
    s = exp.section("ingest")
    max_d = s.float("max_distance_m", DEFAULT_MAX_DISTANCE_M, min=0.0, min_exclusive=True)
    fast = s.bool("fast", True)
    s.check_unknown()
    if raw is not None:
        r = raw.section(exp.config_path)
        max_d = r.float("max_distance_m", max_d, min=0.0, min_exclusive=True)
    tags = [t.id for t in exp.tags] if "tags" in exp.data else None
    return {"max_distance_m": max_d, "fast": fast, "tags": tags}
