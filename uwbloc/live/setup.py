"""What capture and live need from an experiment folder: anchors, tags, timing, limits.

An experiment that is about to be captured has no ``[[raw]]`` log yet, which
``load_experiment`` rejects (after it has validated everything else). Then the values are
read from the same, already validated, TOML.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uwbloc.config import load_experiment
from uwbloc.errors import ConfigError
from uwbloc.options.ingest import ingest_options


@dataclass
class LiveConfig:
    root: Path
    anchor_ids: list[str]
    anchors: np.ndarray               # (N, 3), NaN = unknown
    tags: list[str] | None            # None: any tag is accepted (no [[tags]] table)
    tag_height: dict[str, float | None]
    dimension: int
    slot_s: float
    max_distance_m: float
    sigma_m: float                    # [apply] sigma_m (fallback range sigma)


def load(folder: str | Path) -> LiveConfig:
    root = Path(folder)
    try:
        exp = load_experiment(root)
    except ConfigError as e:
        if e.key != "raw":
            raise
        return _from_toml(root)

    o = ingest_options(exp)
    A = np.array([[np.nan if v is None else float(v) for v in (a.x, a.y, a.z)] if a.known else [np.nan] * 3
                  for a in exp.anchors], float).reshape(-1, 3)
    ap = exp.data.get("apply", {}) if isinstance(exp.data.get("apply", {}), dict) else {}
    return LiveConfig(exp.root, exp.anchor_ids(), A, o["tags"], {t.id: t.height for t in exp.tags}, exp.dimension,
                      exp.slot_s, float(o["max_distance_m"]), float(ap.get("sigma_m", 0.10)))


def _from_toml(root: Path) -> LiveConfig:
    path = root / "experiment.toml"
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    ids, rows = [], []
    for a in data.get("anchors", []):
        ids.append(str(a["id"]))
        known = a.get("known", True) and "x" in a and "y" in a
        rows.append([float(a["x"]), float(a["y"]), float(a["z"]) if "z" in a else np.nan] if known else [np.nan] * 3)
    tags = [str(t["id"]) for t in data.get("tags", [])] if "tags" in data else None
    heights = {str(t["id"]): t.get("height") for t in data.get("tags", [])}
    ing = data.get("ingest", {})
    return LiveConfig(root, ids, np.array(rows, float).reshape(-1, 3), tags, heights,
                      int(data.get("experiment", {}).get("dimension", 2)),
                      float(data.get("timing", {}).get("slot_s", 0.030)),
                      float(ing.get("max_distance_m", 500.0)), float(data.get("apply", {}).get("sigma_m", 0.10)))
