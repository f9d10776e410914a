"""Helpers shared by importers: in-place file references and writing the config.

The TOML writer is :class:`uwbloc.io.toml_writer.TomlDoc`; every file written is read
back with tomllib and load_experiment by the importer before it returns.
"""

from __future__ import annotations

import os
from pathlib import Path

from uwbloc.config import CONFIG_NAME, load_experiment
from uwbloc.errors import UwblocError
from uwbloc.io.toml_writer import TomlDoc

__all__ = ["TomlDoc", "finish", "ref"]


def ref(file: Path, exp_dir: Path) -> str:
    """How an experiment at ``exp_dir`` refers to ``file`` in place: a relative path when
    both live under one tree (the repository and ../shared), else absolute."""
    file = Path(file).resolve()
    d = Path(exp_dir).resolve()
    try:
        common = os.path.commonpath([file, d])
        r = os.path.relpath(file, d)
    except ValueError:
        return str(file)
    return str(file) if common == os.path.sep else r


def finish(out: Path, doc: TomlDoc) -> Path:
    """Write ``out/experiment.toml`` and check it loads as an experiment."""
    out.mkdir(parents=True, exist_ok=True)
    p = doc.write(out / CONFIG_NAME)
    load_experiment(out)
    return out


# --- experiment options every importer accepts (docs/import.md, "Experiment options") -----------

EXPERIMENT_KEYS = ("tag_height", "tag_heights", "lever_arm", "lever_arms", "windows", "anchor_height", "score_dimension")


def _number(v, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or v != v:
        raise UwblocError(f"{what}: expected a number, got {v!r}")
    return float(v)


def _vector(v, what: str) -> list[float]:
    if not isinstance(v, list) or len(v) not in (2, 3):
        raise UwblocError(f"{what}: expected [x, y] or [x, y, z] in metres, got {v!r}")
    out = [_number(x, what) for x in v]
    return out + [0.0] * (3 - len(out))


def tag_tables(tags: list[str], o: dict) -> list[dict]:
    """``[[tags]]`` items: ``tag_height`` / ``lever_arm`` for every tag, ``tag_heights`` /
    ``lever_arms`` (tables keyed by tag id) per tag; a key naming a tag the log does not
    have is an error (a typo would otherwise be ignored)."""
    per_h = o.get("tag_heights", {}) or {}
    per_l = o.get("lever_arms", {}) or {}
    for what, d in (("tag_heights", per_h), ("lever_arms", per_l)):
        if not isinstance(d, dict):
            raise UwblocError(f"{what}: expected a table {{ TAG = value }}, got {d!r}")
        bad = sorted(set(map(str, d)) - set(tags))
        if bad:
            raise UwblocError(f"{what}: tag {bad[0]!r} is not in the log (tags: {', '.join(tags)})")
    out = []
    for t in tags:
        item: dict = {"id": t}
        lv = per_l.get(t, o.get("lever_arm"))
        if lv is not None:
            item["lever_arm"] = _vector(lv, f"lever_arm of tag {t}")
        h = per_h.get(t, o.get("tag_height"))
        if h is not None:
            item["height"] = _number(h, f"tag_height of tag {t}")
        out.append(item)
    return out


def anchor_z(anchors: list[tuple], o: dict) -> list[tuple]:
    """``anchor_height``: the height (m) of every anchor whose file gave none."""
    if "anchor_height" not in o:
        return anchors
    z = _number(o["anchor_height"], "anchor_height")
    return [(a, x, y, z if az is None else az) for a, x, y, az in anchors]


def score_table(o: dict) -> dict | None:
    """``[score]`` from ``windows`` ([[t0, t1], ...], UWB clock) and ``score_dimension``."""
    sc: dict = {}
    if "windows" in o:
        w = o["windows"]
        if not isinstance(w, list) or not all(isinstance(x, list) and len(x) == 2 for x in w):
            raise UwblocError(f"windows: expected [[t0, t1], ...] (seconds, UWB clock), got {w!r}")
        sc["windows"] = [[_number(a, "windows"), _number(b, "windows")] for a, b in w]
        if any(not a < b for a, b in sc["windows"]):
            raise UwblocError(f"windows: each window needs t0 < t1, got {w!r}")
    if "score_dimension" in o:
        sc["dimension"] = int(_number(o["score_dimension"], "score_dimension"))
    return sc or None


_warnings: list[str] = []


def warn(msg: str) -> None:
    """A warning about the imported recording; ``uwbloc import`` prints them after the run."""
    _warnings.append(msg)


def take_warnings() -> list[str]:
    out = list(_warnings)
    _warnings.clear()
    return out
