"""Experiment folders and their config file (``experiment.toml``).

An experiment folder is self-described by one TOML file. This module validates the
parts every stage shares (experiment, anchors, tags, raw logs, timing, ground truth)
and gives each stage a :class:`Section` validator for its own table (``[trim]``,
``[localize]``, ...), so that a stage's options are checked where they are used, and
every error names the file, the key and what was expected.

The full format is documented in README.md ("Experiment folders").
"""

from __future__ import annotations

import glob
import math
import os
import stat
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from uwbloc.errors import ConfigError, StageInputError
from uwbloc.io.safe_names import safe_name

CONFIG_NAME = "experiment.toml"
KINDS = ("localization", "calibration")
_MISSING = object()


class Section:
    """Typed access to one TOML table with errors that name file and key.

    ``prefix`` is the dotted key of the table (``"trim"``, ``"raw[0]"``) used in messages.
    Unknown keys are reported by :meth:`check_unknown` so typos do not pass silently.
    """

    def __init__(self, path: Path, prefix: str, data: dict[str, Any] | None):
        self.path = path
        self.prefix = prefix
        self.data = dict(data or {})
        self._seen: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def has(self, name: str) -> bool:
        return name in self.data

    def _get(self, name: str, default: Any) -> Any:
        self._seen.add(name)
        if name not in self.data:
            if default is _MISSING:
                raise ConfigError(self.path, self.key(name), "a value (the key is required)")
            return default
        return self.data[name]

    def str(self, name: str, default: Any = _MISSING, choices: tuple[str, ...] | None = None) -> str:
        v = self._get(name, default)
        if v is default and default is not _MISSING:
            return v
        if not isinstance(v, str):
            raise ConfigError(self.path, self.key(name), "a string", v)
        if choices is not None and v not in choices:
            raise ConfigError(self.path, self.key(name), "one of " + ", ".join(map(repr, choices)), v)
        return v

    def float(self, name: str, default: Any = _MISSING, *, min: float | None = None,
              max: float | None = None, min_exclusive: bool = False) -> float:
        v = self._get(name, default)
        if v is default and default is not _MISSING:
            return v
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
            raise ConfigError(self.path, self.key(name), "a finite number", v)
        v = float(v)
        if min is not None and (v < min or (min_exclusive and v == min)):
            raise ConfigError(self.path, self.key(name), f"a number {'>' if min_exclusive else '>='} {min}", v)
        if max is not None and v > max:
            raise ConfigError(self.path, self.key(name), f"a number <= {max}", v)
        return v

    def int(self, name: str, default: Any = _MISSING, *, min: int | None = None) -> int:
        v = self._get(name, default)
        if v is default and default is not _MISSING:
            return v
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(self.path, self.key(name), "an integer", v)
        if min is not None and v < min:
            raise ConfigError(self.path, self.key(name), f"an integer >= {min}", v)
        return v

    def bool(self, name: str, default: Any = _MISSING) -> bool:
        v = self._get(name, default)
        if v is default and default is not _MISSING:
            return v
        if not isinstance(v, bool):
            raise ConfigError(self.path, self.key(name), "true or false", v)
        return v

    def list(self, name: str, default: Any = _MISSING, item: type | tuple[type, ...] | None = None) -> list:
        v = self._get(name, default)
        if v is default and default is not _MISSING:
            return v
        if not isinstance(v, list):
            raise ConfigError(self.path, self.key(name), "a list", v)
        if item is not None:
            for i, x in enumerate(v):
                if isinstance(x, bool) and bool not in (item if isinstance(item, tuple) else (item,)):
                    raise ConfigError(self.path, f"{self.key(name)}[{i}]", f"a {item}", x)
                if not isinstance(x, item):
                    raise ConfigError(self.path, f"{self.key(name)}[{i}]", f"a {getattr(item, '__name__', item)}", x)
        return v

    def vector(self, name: str, n: int | tuple[int, ...], default: Any = _MISSING) -> tuple[float, ...]:
        v = self._get(name, default)
        if v is default and default is not _MISSING:
            return v
        ns = (n,) if isinstance(n, int) else n
        if (not isinstance(v, list) or len(v) not in ns
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
            raise ConfigError(self.path, self.key(name), f"a list of {' or '.join(map(str, ns))} numbers", v)
        return tuple(float(x) for x in v)

    def raw(self, name: str, default: Any = _MISSING) -> Any:
        return self._get(name, default)

    def path_value(self, name: str, base: Path, default: Any = _MISSING) -> Path:
        v = self.str(name, default)
        if v is default and default is not _MISSING:
            return v
        return (base / v).resolve() if not Path(v).is_absolute() else Path(v)

    def sub(self, name: str) -> "Section":
        v = self._get(name, {})
        if not isinstance(v, dict):
            raise ConfigError(self.path, self.key(name), "a table", v)
        return Section(self.path, self.key(name), v)

    def check_unknown(self, allowed_extra: tuple[str, ...] = ()) -> None:
        unknown = set(self.data) - self._seen - set(allowed_extra)
        if unknown:
            k = sorted(unknown)[0]
            raise ConfigError(self.path, self.key(k), "no such key here (typo?); known keys: "
                              + ", ".join(sorted(self._seen | set(allowed_extra))))


@dataclass(frozen=True)
class Anchor:
    id: str
    x: float | None
    y: float | None
    z: float | None
    known: bool

    @property
    def position(self) -> tuple[float, float, float]:
        return (self.x if self.x is not None else math.nan,
                self.y if self.y is not None else math.nan,
                self.z if self.z is not None else math.nan)


@dataclass(frozen=True)
class Tag:
    id: str
    lever_arm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    height: float | None = None  # known antenna height (m) for 2D localization with heights


@dataclass(frozen=True)
class RawLog:
    """One raw input file. ``options`` keeps the format-specific keys for the reader."""

    file: Path
    format: str
    options: dict[str, Any]
    index: int  # position in [[raw]], used in messages as raw[index]

    def section(self, cfg_path: Path) -> Section:
        return Section(cfg_path, f"raw[{self.index}]", self.options)


@dataclass(frozen=True)
class GroundTruth:
    file: Path
    format: str
    clock_offset: float | str  # seconds added to UWB times to get truth times, or "estimate"
    options: dict[str, Any]

    @property
    def per_tag(self) -> bool:
        """A file name holding ``{tag}``: one truth file per tag."""
        return "{tag}" in str(self.file)

    def file_for(self, tag: str) -> Path:
        """The truth file of ``tag``: ``{tag}`` replaced by the tag's safe file name (an id from
        the data never becomes a path on its own); the one file when there is no ``{tag}``."""
        if not self.per_tag:
            return self.file

        return Path(str(self.file).replace("{tag}", safe_name(tag)))

    def files(self) -> list[Path]:
        """The truth files there are: the one file, or every file a ``{tag}`` name matches."""
        if not self.per_tag:
            return [self.file]
        return sorted(Path(x) for x in glob.glob(glob.escape(str(self.file)).replace("{tag}", "*")))

    def for_tag(self, tag: str) -> "GroundTruth":
        """This table with ``file`` = the tag's own file (what a truth reader is handed)."""
        return replace(self, file=self.file_for(tag)) if self.per_tag else self


@dataclass
class Experiment:
    """A loaded, validated experiment folder."""

    root: Path
    config_path: Path
    name: str
    kind: str
    description: str
    dimension: int
    anchors: list[Anchor]
    tags: list[Tag]
    raw: list[RawLog]
    slot_s: float
    ground_truth: GroundTruth | None
    data: dict[str, Any] = field(repr=False)

    @property
    def artifacts(self) -> Path:
        return self.root / "artifacts"

    def stage_dir(self, stage: str) -> Path:
        return self.artifacts / stage

    def section(self, name: str) -> Section:
        """Validator for a stage's own table, e.g. ``exp.section("trim")``."""
        v = self.data.get(name, {})
        if not isinstance(v, dict):
            raise ConfigError(self.config_path, name, "a table", v)
        return Section(self.config_path, name, v)

    def anchor_ids(self) -> list[str]:
        return [a.id for a in self.anchors]

    def resolve(self, p: str | Path) -> Path:
        p = Path(p)
        return p if p.is_absolute() else (self.root / p)


def _id(v: Any) -> str | None:
    if isinstance(v, str) and v.strip():
        return v.strip()
    if isinstance(v, int) and not isinstance(v, bool):
        return str(v)
    return None


def load_experiment(folder: str | Path) -> Experiment:
    """Load and validate ``folder/experiment.toml``; raise :class:`ConfigError` on bad input."""
    root = Path(folder)
    if root.name == CONFIG_NAME and root.is_file():
        root = root.parent
    path = root / CONFIG_NAME
    if not path.exists():
        raise ConfigError(path, "(file)", f"an experiment config file named {CONFIG_NAME} in {root}")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as e:
        raise ConfigError(path, "(file)", "UTF-8 text", str(e)) from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(path, "(syntax)", f"valid TOML ({e})") from None

    top = Section(path, "", data)
    ex = top.sub("experiment")
    if "experiment" not in data:
        raise ConfigError(path, "experiment", "an [experiment] table with at least 'name' and 'kind'")
    name = ex.str("name")
    kind = ex.str("kind", choices=KINDS)
    description = ex.str("description", "")
    dimension = ex.int("dimension", 2)
    if dimension not in (2, 3):
        raise ConfigError(path, "experiment.dimension", "2 or 3", dimension)
    ex.check_unknown()

    anchors: list[Anchor] = []
    raw_anchors = top.list("anchors", [])
    seen: set[str] = set()
    for i, a in enumerate(raw_anchors):
        if not isinstance(a, dict):
            raise ConfigError(path, f"anchors[{i}]", "a table with id, x, y")
        s = Section(path, f"anchors[{i}]", a)
        aid = _id(s.raw("id"))
        if aid is None:
            raise ConfigError(path, f"anchors[{i}].id", "a non-empty string or integer", a.get("id"))
        if aid in seen:
            raise ConfigError(path, f"anchors[{i}].id", "a unique anchor id", aid)
        seen.add(aid)
        known = s.bool("known", True)
        if known:
            x, y = s.float("x"), s.float("y")
        else:
            x, y = s.float("x", None), s.float("y", None)
        z = s.float("z", None)
        s.check_unknown()
        anchors.append(Anchor(aid, x, y, z, known))
    if kind == "localization" and len(anchors) < 3:
        raise ConfigError(path, "anchors", "at least 3 [[anchors]] for a localization experiment", len(anchors))

    tags: list[Tag] = []
    seen_tags: set[str] = set()
    for i, t in enumerate(top.list("tags", [])):
        if not isinstance(t, dict):
            raise ConfigError(path, f"tags[{i}]", "a table with id")
        s = Section(path, f"tags[{i}]", t)
        tid = _id(s.raw("id"))
        if tid is None:
            raise ConfigError(path, f"tags[{i}].id", "a non-empty string or integer", t.get("id"))
        if tid in seen_tags:
            raise ConfigError(path, f"tags[{i}].id", "a unique tag id", tid)
        seen_tags.add(tid)
        lever = s.vector("lever_arm", (2, 3), (0.0, 0.0, 0.0))
        if len(lever) == 2:
            lever = (lever[0], lever[1], 0.0)
        height = s.float("height", None)
        s.check_unknown()
        tags.append(Tag(tid, lever, height))
    if not tags:
        tags = [Tag("T1")]

    raws: list[RawLog] = []
    raw_list = top.list("raw", [])
    if not raw_list:
        raise ConfigError(path, "raw", "at least one [[raw]] table with 'file' and 'format'")
    for i, r in enumerate(raw_list):
        if not isinstance(r, dict):
            raise ConfigError(path, f"raw[{i}]", "a table with file and format")
        s = Section(path, f"raw[{i}]", r)
        f = s.str("file")
        fmt = s.str("format")
        opts = {k: v for k, v in r.items() if k not in ("file", "format")}
        raws.append(RawLog(_resolve(root, f), fmt, opts, i))

    timing = top.sub("timing")
    slot_s = timing.float("slot_s", 0.030, min=0.0)
    timing.check_unknown()

    gt = None
    if "ground_truth" in data:
        g = top.sub("ground_truth")
        gfile = g.str("file")
        gfmt = g.str("format")
        off = g.raw("clock_offset_s", 0.0)
        if isinstance(off, str):
            if off != "estimate":
                raise ConfigError(path, "ground_truth.clock_offset_s", "a number of seconds or \"estimate\"", off)
        elif isinstance(off, bool) or not isinstance(off, (int, float)):
            raise ConfigError(path, "ground_truth.clock_offset_s", "a number of seconds or \"estimate\"", off)
        else:
            off = float(off)
        opts = {k: v for k, v in data["ground_truth"].items() if k not in ("file", "format", "clock_offset_s")}
        gt = GroundTruth(_resolve(root, gfile), gfmt, off, opts)

    return Experiment(root=root, config_path=path, name=name, kind=kind, description=description,
                      dimension=dimension, anchors=anchors, tags=tags, raw=raws, slot_s=slot_s,
                      ground_truth=gt, data=data)


def _resolve(root: Path, p: str) -> Path:
    q = Path(p)
    return q if q.is_absolute() else (root / q)


def find_experiments(folder: str | Path) -> list[Path]:
    """Every experiment folder directly below ``folder`` (those holding experiment.toml), sorted."""
    base = Path(folder)
    if (base / CONFIG_NAME).exists():
        return [base]
    return sorted(p.parent for p in base.glob(f"*/{CONFIG_NAME}"))


# --------------------------------------------------------------------------------------
# the whole config, validated up front (``uwbloc run`` calls this before any stage runs)

#: top-level tables read by shared code; every stage's own table is allowed too
SHARED_TABLES = ("experiment", "anchors", "tags", "raw", "timing", "ground_truth")
#: tables written by ``uwbloc simulate`` / TWR tools and read by stages or the report
EXTRA_TABLES = ("twr", "simulation", "twr_simulation")
#: formats whose [[raw]] table names the one tag of the whole file (option key)
FIXED_TAG_OPTION = {"table43-csv": "tag", "hanyang-static": "tag", "hanyang-ros": "tag", "librsf": "tag",
                    "long-csv": "tag_value"}


def check_input_file(path: Path, what: str, cfg: Path | None = None) -> None:
    """The input-file rule (docs/ingest.md): an input must exist and be a regular file
    (a symlink to one is fine; a directory, device, FIFO or socket is refused, so that
    ``/dev/zero`` cannot hang a run). Absolute and outside-the-folder paths are allowed
    (ingest lists them in its summary). Raises :class:`ConfigError`."""
    cfg = cfg or path
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise ConfigError(cfg, what, "an existing file", str(path)) from None
    except OSError as e:
        raise ConfigError(cfg, what, f"a readable file ({e.strerror})", str(path)) from None
    if not stat.S_ISREG(st.st_mode):
        kind = ("a directory" if stat.S_ISDIR(st.st_mode) else "a device" if stat.S_ISCHR(st.st_mode)
                or stat.S_ISBLK(st.st_mode) else "a FIFO" if stat.S_ISFIFO(st.st_mode) else "not a regular file")
        raise ConfigError(cfg, what, f"a regular file (this is {kind})", str(path))


def validate_experiment(folder: str | Path | Experiment, stages: Sequence[Any]) -> Experiment:
    """Validate the whole ``experiment.toml`` of ``folder`` before any stage runs.

    ``stages``: the stage registry in order, handed in by the caller (the pipeline's
    :func:`uwbloc.pipeline.plan.validate_experiment` passes ``stages_in_order()``), so that
    this module never imports the pipeline. Each has ``name``, ``applies_to(exp)`` and
    ``params`` (``params(exp) -> dict`` or None).

    Beyond :func:`load_experiment` (shared keys, duplicate anchor and tag ids): no unknown
    top-level table; every ``[[raw]]`` names a known format, only that format's option keys
    (and the common ones), and a regular file; ``[ground_truth]`` a known format, its keys and
    a regular file; a fixed-tag format's tag is a ``[[tags]]`` id and every ``[[tags]]`` id
    can get ranges; every stage that applies validates its own table (``params``, the same
    validators the stages use). Raises :class:`ConfigError` (one line) on the first problem.
    """
    from uwbloc.io.formats import (RANGE_READER_KEYS, TRUTH_READER_KEYS, known_range_formats,
                                   known_truth_formats)  # lazy: io.formats imports numpy; config is on every command's start-up path

    exp = folder if isinstance(folder, Experiment) else load_experiment(folder)
    path = exp.config_path
    allowed = set(SHARED_TABLES) | set(EXTRA_TABLES) | {st.name for st in stages}
    for k in exp.data:
        if k not in allowed:
            raise ConfigError(path, k, "no such table (typo?); known tables: " + ", ".join(sorted(allowed)))
    rfmts, tfmts = known_range_formats(), known_truth_formats()
    declared = [t.id for t in exp.tags] if "tags" in exp.data else None
    fixed: list[str | None] = []
    for raw in exp.raw:
        key = f"raw[{raw.index}]"
        if raw.format not in rfmts:
            raise ConfigError(path, f"{key}.format", "one of " + ", ".join(map(repr, rfmts)), raw.format)
        keys = RANGE_READER_KEYS.get(raw.format)
        if keys is not None:
            for k in sorted(set(raw.options) | {"file", "format"}):
                if k not in keys:
                    raise ConfigError(path, f"{key}.{k}", f"no such key for format {raw.format!r} (typo?); known keys: "
                                      + ", ".join(sorted(keys)))
        check_input_file(raw.file, f"{key}.file", path)
        opt = FIXED_TAG_OPTION.get(raw.format)
        if opt is None or (raw.format == "long-csv" and opt not in raw.options):
            fixed.append(None)
            continue
        tv = raw.options.get(opt, exp.tags[0].id)
        if isinstance(tv, bool) or not isinstance(tv, (str, int)):
            raise ConfigError(path, f"{key}.{opt}", "a tag id (string)", tv)
        if declared is not None and str(tv) not in declared:
            raise ConfigError(path, f"{key}.{opt}", "one of the [[tags]] ids (" + ", ".join(declared) + ")", tv)
        fixed.append(str(tv))
    if declared is not None and fixed and all(f is not None for f in fixed):
        for i, t in enumerate(declared):
            if t not in fixed:
                raise ConfigError(path, f"tags[{i}].id", "a tag some [[raw]] file gives ranges for (the files' tags: "
                                  + ", ".join(sorted(set(f for f in fixed if f))) + ")", t)
    gt = exp.ground_truth
    if gt is not None:
        if gt.format not in tfmts:
            raise ConfigError(path, "ground_truth.format", "one of " + ", ".join(map(repr, tfmts)), gt.format)
        keys = TRUTH_READER_KEYS.get(gt.format)
        if keys is not None:
            for k in sorted(set(gt.options)):
                if k not in keys:
                    raise ConfigError(path, f"ground_truth.{k}", f"no such key for format {gt.format!r} (typo?); "
                                      "known keys: " + ", ".join(sorted(keys)))
        if gt.per_tag:   # one truth file per tag: at least one must be there
            if not gt.files():
                raise ConfigError(path, "ground_truth.file", "a file name whose {tag} matches a file of some tag",
                                  str(gt.file))
        else:
            check_input_file(gt.file, "ground_truth.file", path)
    for st in stages:
        if not st.applies_to(exp) or st.params is None:
            continue
        try:
            st.params(exp)
        except StageInputError:
            pass   # needs another experiment's artifacts: checked when the stage runs
    return exp
