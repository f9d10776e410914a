"""Readers for raw range logs and ground-truth files, one module per format.

A module registers its readers with :func:`range_reader` / :func:`truth_reader` under
the ``format`` name used in ``experiment.toml`` (``[[raw]] format = ...``,
``[ground_truth] format = ...``). Readers do I/O and parsing only and return plain
numpy data; they never drop a line silently (see :class:`ParsedLog`).
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from uwbloc.errors import UwblocError


@dataclass
class ParsedLog:
    """What a range reader returns for one raw file.

    ``columns``: arrays for the ``ranges`` table (uwbloc.schemas.ranges.RANGES) except
    ``source``, one entry per (measurement set, node): set_index (local to this file,
    0..), t_package, tag, node, slot, n_slots, distance_m, valid, reason, method, line.
    ``quarantine``: (line, raw bytes, reason code, detail) for every rejected line.
    ``skipped``: counts of lines that are neither data nor errors, by kind (header,
    comment, blank, a record type that is not a range, ...).
    Accounting invariant: lines_total == lines_accepted + len(quarantine) + sum(skipped).
    """

    columns: dict[str, np.ndarray]
    quarantine: list[tuple[int, bytes, str, str | None]]
    lines_total: int
    lines_accepted: int
    skipped: dict[str, int] = field(default_factory=dict)
    extras: dict[str, Any] = field(default_factory=dict)
    # a reader of a big file may give its columns in parts instead (an iterator of column
    # dicts, sets never split, set_index continuing): then ``columns`` is empty
    parts: Any = None

    def iter_columns(self):
        """The columns, in one or more parts (consumes :attr:`parts`)."""
        if self.parts is None:
            yield self.columns
            return
        parts, self.parts = self.parts, None
        yield from parts

    def check_accounting(self) -> None:
        n = self.lines_accepted + len(self.quarantine) + sum(self.skipped.values())
        if n != self.lines_total:
            raise AssertionError(f"line accounting broken: {self.lines_total} lines, {n} accounted for")


@dataclass
class Truth:
    """Ground truth of the tracked body, in its own clock (seconds).

    ``quat``: body orientation as (x, y, z, w), rotating body-frame vectors into the world
    frame, or None when the source has no orientation (then lever arms cannot be rotated).
    """

    t: np.ndarray
    pos: np.ndarray
    quat: np.ndarray | None = None
    vel: np.ndarray | None = None
    frame: str = "world"
    extras: dict[str, Any] = field(default_factory=dict)


RangeReader = Callable[..., ParsedLog]   # (raw: RawLog, exp: Experiment) -> ParsedLog
TruthReader = Callable[..., Truth]       # (gt: GroundTruth, exp: Experiment) -> Truth

RANGE_READERS: dict[str, RangeReader] = {}
TRUTH_READERS: dict[str, TruthReader] = {}
# the option keys of each format's [[raw]] / [ground_truth] table (None: not declared, then the
# up-front config check leaves that table's keys to the reader)
RANGE_READER_KEYS: dict[str, frozenset[str] | None] = {}
TRUTH_READER_KEYS: dict[str, frozenset[str] | None] = {}
# keys every [[raw]] table may carry whatever its format: ingest's and calibration's
COMMON_RAW_KEYS = frozenset({"file", "format", "max_distance_m", "true_distance_m", "pose"})
COMMON_TRUTH_KEYS = frozenset({"file", "format", "clock_offset_s"})
_loaded = False


def range_reader(name: str, keys: tuple[str, ...] | None = None):
    """Register a range reader; ``keys``: its own ``[[raw]]`` option keys (besides the common ones)."""
    def deco(f: RangeReader) -> RangeReader:
        RANGE_READERS[name] = f
        RANGE_READER_KEYS[name] = None if keys is None else COMMON_RAW_KEYS | frozenset(keys)
        return f
    return deco


def truth_reader(name: str, keys: tuple[str, ...] | None = None):
    """Register a truth reader; ``keys``: its own ``[ground_truth]`` option keys."""
    def deco(f: TruthReader) -> TruthReader:
        TRUTH_READERS[name] = f
        TRUTH_READER_KEYS[name] = None if keys is None else COMMON_TRUTH_KEYS | frozenset(keys)
        return f
    return deco


def _load() -> None:
    global _loaded
    if _loaded:
        return
    for m in pkgutil.iter_modules(__path__):
        importlib.import_module(f"uwbloc.io.formats.{m.name}")
    _loaded = True


def get_range_reader(name: str, where: str = "") -> RangeReader:
    _load()
    if name not in RANGE_READERS:
        raise UwblocError(f"{where}unknown raw log format {name!r}; known: {', '.join(sorted(RANGE_READERS))}")
    return RANGE_READERS[name]


def known_range_formats() -> list[str]:
    _load()
    return sorted(RANGE_READERS)


def known_truth_formats() -> list[str]:
    _load()
    return sorted(TRUTH_READERS)


def get_truth_reader(name: str, where: str = "") -> TruthReader:
    _load()
    if name not in TRUTH_READERS:
        raise UwblocError(f"{where}unknown ground-truth format {name!r}; known: {', '.join(sorted(TRUTH_READERS))}")
    return TRUTH_READERS[name]
