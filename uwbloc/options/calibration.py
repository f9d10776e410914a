"""The true distances of a calibration experiment's raw files (``[[raw]]`` keys), read by
the calibrate stage (range fit and antenna-delay fit) and by the report's TWR section.

- ``[[raw]] true_distance_m = 4.0``                      every range in the file
- ``[[raw]] true_distance_m = { "T1:0x1" = 4.0, ... }``  per (tag, node) link; a key
  ``"*:<node>"`` or ``"<node>"`` matches any tag
- ``[[raw]] pose = [x, y, z, yaw_rad]``                  surveyed body pose: true distance =
  |anchor - (p + Rz(yaw) lever_arm)| in 3D (anchors' z default 0, with a warning)

:func:`raw_truth_spec` validates one ``[[raw]]`` entry into a JSON-able spec (fingerprinted
by calibrate), :func:`match_sources` maps a table's ``source`` values back to ``[[raw]]``
indices, :func:`true_distance` evaluates a spec for one (tag, node) link (the pose geometry is
:func:`uwbloc.core.calibration.pose_distance`).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from uwbloc.config import Experiment
from uwbloc.core.calibration import pose_distance
from uwbloc.errors import ConfigError, StageInputError


def raw_truth_spec(exp: Experiment, i: int) -> dict:
    """Validated true-distance spec of raw[i] (JSON-able, so it is fingerprinted)."""
    r = exp.raw[i]
    key = f"raw[{i}]"
    o = r.options
    has_d, has_p = "true_distance_m" in o, "pose" in o
    if has_d == has_p:
        raise ConfigError(exp.config_path, f"{key}.true_distance_m",
                          "exactly one of true_distance_m (number or {\"tag:node\" = m} table) or pose = [x, y, z, yaw_rad]"
                          " on every [[raw]] of a calibration experiment", o.get("true_distance_m", o.get("pose")))
    if has_d:
        v = o["true_distance_m"]
        if isinstance(v, dict):
            out = {}
            for k, x in v.items():
                if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) or x < 0:
                    raise ConfigError(exp.config_path, f"{key}.true_distance_m.{k}", "a distance in metres >= 0", x)
                out[str(k)] = float(x)
            return {"links": out}
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise ConfigError(exp.config_path, f"{key}.true_distance_m", "a distance in metres >= 0", v)
        return {"distance": float(v)}
    v = o["pose"]
    if (not isinstance(v, list) or len(v) != 4
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
        raise ConfigError(exp.config_path, f"{key}.pose", "a list [x, y, z, yaw_rad] of 4 numbers", v)
    return {"pose": [float(x) for x in v]}


def _source_aliases(exp: Experiment, i: int) -> set[str]:
    r = exp.raw[i]
    out = {str(r.file), os.path.relpath(r.file, exp.root), r.file.name}
    raw_cfg = exp.data.get("raw", [])
    if i < len(raw_cfg) and isinstance(raw_cfg[i], dict) and isinstance(raw_cfg[i].get("file"), str):
        out.add(raw_cfg[i]["file"])
    try:
        out.add(str(r.file.resolve()))
    except OSError:
        pass
    return out


def match_sources(exp: Experiment, sources: list[str]) -> dict[str, int]:
    """Map each ``source`` value of the ranges table to its [[raw]] index."""
    out: dict[str, int] = {}
    aliases = [_source_aliases(exp, i) for i in range(len(exp.raw))]
    for s in sources:
        hits = [i for i, a in enumerate(aliases) if s in a]
        if len(hits) != 1:
            hits = [i for i, a in enumerate(aliases) if Path(s).name in {Path(x).name for x in a}]
        if len(hits) != 1:
            raise StageInputError(f"{exp.config_path}: cannot tell which [[raw]] entry the ranges of source {s!r} "
                                  f"come from ({len(hits)} candidates)")
        out[s] = hits[0]
    return out


def true_distance(exp: Experiment, spec: dict, tag: str, node: str, warn) -> float:
    """True distance of the (tag, node) link under ``spec`` (NaN when unknown)."""
    if "distance" in spec:
        return spec["distance"]
    if "links" in spec:
        links = spec["links"]
        for k in (f"{tag}:{node}", f"*:{node}", node):
            if k in links:
                return links[k]
        return math.nan
    anchors = {a.id: a for a in exp.anchors}
    a = anchors.get(node)
    if a is None or not a.known or a.x is None or a.y is None:
        return math.nan
    tags = {t.id: t for t in exp.tags}
    lever = tags[tag].lever_arm if tag in tags else (0.0, 0.0, 0.0)
    if tag not in tags:
        warn(f"tag {tag} not in [[tags]]: lever arm taken as 0")
    az = a.z if a.z is not None else 0.0
    return pose_distance(spec["pose"], (a.x, a.y, az), lever)
