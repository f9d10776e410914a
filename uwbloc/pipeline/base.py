"""The stage runner: fingerprints, skip-when-fresh, atomic artifacts, summary.json.

A stage is a function ``run(ctx) -> dict`` registered with :func:`register`. The runner

1. loads the experiment, computes the stage's *fingerprint* (uwbloc version, stage
   parameters, content hashes of its input files, fingerprints of upstream stages);
2. skips the stage when ``artifacts/<stage>/summary.json`` has the same fingerprint and
   every output it lists is present with the recorded hash (then it touches the summary
   so ``make`` sees it fresh: make and the CLI agree on what is stale);
3. otherwise runs it; every file the stage writes goes through ``ctx`` and is written
   to a temporary name and renamed, and ``summary.json`` (which lists the outputs and
   their hashes) is written last. A run killed half-way leaves each file old or new and a
   summary that no longer matches, so the next run redoes the stage.

Artifacts are deterministic (no wall-clock times or absolute paths inside), so a parallel
``make -j2`` and a serial run write the same bytes.
"""

from __future__ import annotations

import contextlib
import contextvars
import fcntl
import fnmatch
import hashlib
import importlib
import json
import os
import pkgutil
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

import uwbloc.pipeline
from uwbloc import __version__
from uwbloc.config import Experiment, load_experiment
from uwbloc.errors import StageInputError
from uwbloc.io import atomic, heap, parquet
from uwbloc.io.partitions import PartitionStore
from uwbloc.io.partitions import remove_all as remove_partitions
from uwbloc.io.safe_names import check_inside
from uwbloc.schemas import SCHEMA_VERSION

if TYPE_CHECKING:
    from uwbloc.io.mcap_io import Recording

SUMMARY = "summary.json"


@dataclass(frozen=True)
class Output:
    """One file a stage writes into ``artifacts/<stage>/``: a name, or a glob (``fnmatch``) for
    a family of files (one per estimator and tag, one per figure).

    name:    file name relative to the stage folder, or a glob
    what:    one line for the docs
    always:  written on every run (the runner checks it was); False for files that depend on
             the data or the options (a glob is never checked: its family may be empty)
    """

    name: str
    what: str = ""
    always: bool = True

    def matches(self, filename: str) -> bool:
        return fnmatch.fnmatchcase(filename, self.name)

    @property
    def checked(self) -> bool:
        return self.always and not any(c in self.name for c in "*?[")


class UndeclaredOutput(RuntimeError):
    """A stage wrote, or a reader asked for, a file that the stage's ``outputs`` do not declare
    (a programming error: the declaration is the contract between stages)."""


@dataclass
class Stage:
    """A pipeline stage.

    name:       CLI command and artifacts folder name
    run:        ``run(ctx) -> dict`` (the stage-specific part of summary.json)
    help:       one line for ``--help``
    kinds:      experiment kinds the stage applies to
    upstream:   stages whose artifacts it reads (only those that apply to the experiment)
    inputs:     ``inputs(exp) -> list[Path]``: further files it reads (raw logs, other
                experiments' summaries, ground truth); hashed into the fingerprint
    params:     ``params(exp) -> dict``: the options it uses (validated); fingerprinted
    applies:    ``applies(exp) -> bool``, further restricting ``kinds``
    table:      ``table(summary) -> list[(label, value)]`` for the short printed table
    outputs:    the files it writes (:class:`Output`), besides ``summary.json``: the runner
                refuses a file not declared here (``ctx.path``) and a run that did not write an
                ``always`` one, and a stage reading another's file (``ctx.input_path``) must
                name one that stage declares
    """

    name: str
    run: Callable[["StageContext"], dict]
    help: str = ""
    kinds: tuple[str, ...] = ("localization", "calibration")
    upstream: tuple[str, ...] = ()
    inputs: Callable[[Experiment], list[Path]] | None = None
    params: Callable[[Experiment], dict] | None = None
    applies: Callable[[Experiment], bool] | None = None
    table: Callable[[dict], list[tuple[str, Any]]] | None = None
    outputs: tuple[Output, ...] = ()
    order: int = 100

    def declares(self, filename: str) -> bool:
        return filename == SUMMARY or any(o.matches(filename) for o in self.outputs)

    def applies_to(self, exp: Experiment) -> bool:
        if exp.kind not in self.kinds:
            return False
        return self.applies(exp) if self.applies else True


REGISTRY: dict[str, Stage] = {}

# canonical order; stages not listed run after these, by their ``order``
STAGE_ORDER = ["ingest", "stamp", "trim", "calibrate", "apply", "localize", "score", "report"]


def register(stage: Stage) -> Stage:
    if stage.name in STAGE_ORDER:
        stage.order = STAGE_ORDER.index(stage.name)
    REGISTRY[stage.name] = stage
    return stage


def stages_in_order() -> list[Stage]:
    return sorted(REGISTRY.values(), key=lambda s: (s.order, s.name))


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


def _rel(path: Path, root: Path) -> str:
    try:
        return os.path.relpath(path.resolve(), root.resolve())
    except ValueError:
        return str(path)


class StageContext:
    """What a stage's ``run`` gets: the experiment, its params, and artifact writers."""

    def __init__(self, exp: Experiment, stage: Stage, params: dict, provenance: dict, quiet: bool = False,
                 force: bool = False):
        self.exp = exp
        self.force = force
        self.stage = stage
        self.name = stage.name
        self.params = params
        self.provenance = provenance
        self.out_dir = exp.stage_dir(stage.name)
        self.outputs: dict[str, Path] = {}
        self.warnings: list[str] = []
        self.quiet = quiet

    # --- reading upstream artifacts -------------------------------------------------
    def input_path(self, stage: str, filename: str, exp: Experiment | None = None) -> Path:
        e = exp or self.exp
        if stage in REGISTRY and not REGISTRY[stage].declares(filename):
            raise UndeclaredOutput(f"stage '{self.name}' reads {stage}/{filename}, which stage '{stage}' does not "
                                   "declare in its outputs")
        p = e.stage_dir(stage) / filename
        if not p.exists():
            raise StageInputError(f"{e.root}: stage '{self.name}' needs {p} (run 'uwbloc {stage} {e.root}' first)")
        return p

    def read_table(self, stage: str, name: str, exp: Experiment | None = None,
                   columns: list[str] | None = None) -> pa.Table:
        """An upstream table (only ``columns``, those present, when given)."""
        path = self.input_path(stage, f"{name}.parquet", exp)
        if columns is not None:
            have = set(parquet.read_schema(path).names)
            columns = [c for c in columns if c in have]
        return parquet.read_table(path, columns)

    def iter_table(self, stage: str, name: str, rows: int = 1 << 17, columns: list[str] | None = None,
                   exp: Experiment | None = None) -> Iterator[pa.Table]:
        """An upstream table in pieces of at most ``rows`` rows, in file order (streaming stages)."""
        return parquet.iter_tables(self.input_path(stage, f"{name}.parquet", exp), rows, columns)

    def read_summary(self, stage: str, exp: Experiment | None = None) -> dict:
        return json.loads(self.input_path(stage, SUMMARY, exp).read_text())

    # --- writing artifacts ---------------------------------------------------------
    def path(self, filename: str) -> Path:
        """Register an output file (figure, table, text) and return its final path.

        Write it atomically (``uwbloc.io.atomic``); the runner hashes it at the end.
        ``filename`` must resolve inside the stage folder (no ``..``, absolute path or
        symlink out of it): a name built from an id goes through
        :func:`uwbloc.io.safe_names.safe_name`; anything else raises ``UnsafePathError``.
        """
        if not self.stage.declares(filename):
            raise UndeclaredOutput(f"stage '{self.name}' writes {filename}, which its Stage.outputs do not declare")
        self.out_dir.mkdir(parents=True, exist_ok=True)
        p = check_inside(self.out_dir, filename)
        p.parent.mkdir(parents=True, exist_ok=True)
        check_inside(self.out_dir, filename)  # again: a parent may be a symlink made meanwhile
        self.outputs[filename] = p
        return p

    def write_table(self, name: str, table: Any, schema: pa.Schema, schema_name: str | None = None) -> Path:
        p = self.path(f"{name}.parquet")
        prov = dict(self.provenance, table=name)
        parquet.write_table(p, table, schema, schema_name or name, prov)
        return p

    def partitions(self) -> PartitionStore:
        """The stage's partitions (:mod:`uwbloc.io.partitions`): complete units of an earlier,
        killed run with the same fingerprint are reused (none when the run is forced)."""
        return PartitionStore(self.out_dir, self.provenance["fingerprint"], resume=not self.force)

    def table_writer(self, name: str, schema: pa.Schema, schema_name: str | None = None) -> parquet.TableWriter:
        """``<name>.parquet`` written piece by piece (``with ctx.table_writer(...) as w: w.add(t)``):
        :class:`uwbloc.io.parquet.TableWriter`, with ``write_table``'s metadata."""
        return parquet.TableWriter(self.path(f"{name}.parquet"), schema, schema_name or name,
                                   dict(self.provenance, table=name))

    def recording(self, name: str | None = None, metadata: dict[str, str] | None = None) -> Recording:
        from uwbloc.io.mcap_io import Recording  # lazy: mcap (~0.05 s), only for the stages that write MCAP

        p = self.path(f"{name or self.name}.mcap")
        md = {"experiment": self.exp.name, "fingerprint": self.provenance["fingerprint"]}
        md.update(metadata or {})
        return Recording(p, stage=self.name, metadata=md)

    def write_json(self, filename: str, obj: Any) -> Path:
        p = self.path(filename)
        atomic.write_text(p, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")
        return p

    def write_text(self, filename: str, text: str) -> Path:
        p = self.path(filename)
        atomic.write_text(p, text)
        return p

    def warn(self, msg: str) -> None:
        self.warnings.append(msg)

    def progress(self, it: Iterable, total: int | None = None, description: str = "") -> Iterator:
        """Wrap long loops in a rich progress bar (silent when quiet or not a terminal)."""
        if self.quiet or not _is_tty():
            yield from it
            return
        from rich.progress import track  # lazy: rich.progress (~0.04 s), only for a bar on a terminal

        yield from track(it, total=total, description=description or self.name, transient=True)


def _is_tty() -> bool:
    return sys.stderr.isatty()


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def stage_params(stage: Stage, exp: Experiment) -> dict:
    return stage.params(exp) if stage.params else {}


def upstream_of(stage: Stage, exp: Experiment) -> list[str]:
    return [u for u in stage.upstream if u in REGISTRY and REGISTRY[u].applies_to(exp)]


def input_files(stage: Stage, exp: Experiment) -> list[Path]:
    files = [exp.config_path]
    if stage.inputs:
        files += [Path(p) for p in stage.inputs(exp)]
    return files


_CODE_HASH: str | None = None


def code_hash() -> str:
    """Hash of uwbloc's own source: a code change makes every stage stale (as in make)."""
    global _CODE_HASH
    if _CODE_HASH is None:
        h = hashlib.sha256()
        pkg = Path(__file__).resolve().parent.parent
        for p in sorted(pkg.rglob("*.py")) + sorted(pkg.rglob("*.json")):
            h.update(str(p.relative_to(pkg)).encode())
            h.update(p.read_bytes())
        _CODE_HASH = h.hexdigest()
    return _CODE_HASH


def fingerprint(stage: Stage, exp: Experiment, params: dict) -> tuple[str, dict]:
    inputs: dict[str, str] = {}
    for p in input_files(stage, exp):
        if not p.exists():
            raise StageInputError(f"{exp.config_path}: stage '{stage.name}' needs input file {p}, which does not exist")
        if not p.is_file():   # the input-file rule: never hash (read) a directory, device or FIFO
            raise StageInputError(f"{exp.config_path}: stage '{stage.name}': input {p} is not a regular file "
                                  "(directories, devices and FIFOs are refused)")
        key = _rel(p, exp.root)
        inputs[key] = _upstream_fp(p) if p.name == SUMMARY else sha256_file(p)
    for u in upstream_of(stage, exp):
        s = exp.stage_dir(u) / SUMMARY
        if not s.exists():
            raise StageInputError(f"{exp.root}: stage '{stage.name}' needs stage '{u}' first "
                                  f"(run 'uwbloc {u} {exp.root}' or 'uwbloc run {exp.root}')")
        inputs[f"stage:{u}"] = _upstream_fp(s)
    doc = {"uwbloc": __version__, "code": code_hash(), "schema": SCHEMA_VERSION, "stage": stage.name, "params": params, "inputs": inputs}
    fp = hashlib.sha256(json.dumps(doc, sort_keys=True, default=_json_default).encode()).hexdigest()
    return fp, inputs


def _upstream_fp(summary: Path) -> str:
    try:
        return json.loads(summary.read_text())["provenance"]["fingerprint"]
    except (ValueError, KeyError):
        return sha256_file(summary)


def is_fresh(exp: Experiment, stage: Stage, fp: str) -> bool:
    s = exp.stage_dir(stage.name) / SUMMARY
    if not s.exists():
        return False
    try:
        doc = json.loads(s.read_text())
    except ValueError:
        return False
    prov = doc.get("provenance", {})
    if prov.get("fingerprint") != fp:
        return False
    for name, meta in prov.get("outputs", {}).items():
        p = exp.stage_dir(stage.name) / name
        if not p.exists() or p.stat().st_size != meta.get("bytes") or sha256_file(p) != meta.get("sha256"):
            return False
    return True


@dataclass
class StageResult:
    stage: str
    experiment: Path
    skipped: bool
    summary: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    elapsed_s: float = 0.0


LOCK_NAME = ".lock"
_HELD: dict[str, list] = {}   # experiment root -> [fd, depth] (re-entrant within one process)


@contextlib.contextmanager
def experiment_lock(exp: Experiment, quiet: bool = False) -> Iterator[None]:
    """Hold the experiment's lock (``artifacts/.lock``, an exclusive ``flock``) while a stage
    runs, so two runs of one folder never interleave inside a stage (each one's clean-up
    would delete the other's in-flight temporaries). A second run *waits* for the first,
    saying so once on stderr; the kernel drops the lock of a killed process, so a SIGKILL
    never leaves a stale lock. Re-entrant within one process."""
    key = str(exp.root.resolve())
    held = _HELD.get(key)
    if held is not None:
        held[1] += 1
        try:
            yield
        finally:
            held[1] -= 1
        return
    exp.artifacts.mkdir(parents=True, exist_ok=True)
    path = exp.artifacts / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                other = os.pread(fd, 64, 0).decode("ascii", "replace").strip() or "?"
            except OSError:
                other = "?"
            if not quiet:
                print(f"uwbloc: {exp.root}: waiting for another run of this experiment (pid {other}) to finish a stage",
                      file=sys.stderr, flush=True)
            fcntl.flock(fd, fcntl.LOCK_EX)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        _HELD[key] = [fd, 1]
        try:
            yield
        finally:
            del _HELD[key]
            os.ftruncate(fd, 0)   # the pid only while held: artifacts stay byte-identical between runs
    finally:
        os.close(fd)   # closing the descriptor releases the flock


def run_stage(folder: str | Path | Experiment, name: str, force: bool = False, quiet: bool = False,
              overrides: dict[str, Any] | None = None) -> StageResult:
    """Run one stage on one experiment folder (skipping it when fresh), holding the
    experiment's lock (:func:`experiment_lock`) from the freshness check to the summary."""
    exp = folder if isinstance(folder, Experiment) else load_experiment(folder)
    if overrides:
        sec = dict(exp.data.get(name, {}))
        sec.update(overrides)
        exp.data[name] = sec
    if name in REGISTRY and REGISTRY[name].applies_to(exp):
        with experiment_lock(exp, quiet):
            return _run_stage(exp, name, force, quiet)
    return _run_stage(exp, name, force, quiet)


def _run_stage(exp: Experiment, name: str, force: bool, quiet: bool) -> StageResult:
    if name not in REGISTRY:
        raise StageInputError(f"unknown stage {name!r}; stages: {', '.join(s.name for s in stages_in_order())}")
    stage = REGISTRY[name]
    if not stage.applies_to(exp):
        return StageResult(name, exp.root, skipped=True, summary={"not_applicable": exp.kind})
    params = stage_params(stage, exp)
    fp, inputs = fingerprint(stage, exp, params)
    out_dir = exp.stage_dir(name)
    summary_path = out_dir / SUMMARY
    if not force and is_fresh(exp, stage, fp):
        remove_partitions(out_dir)   # left by a kill between the summary and their removal
        os.utime(summary_path)
        doc = json.loads(summary_path.read_text())
        return StageResult(name, exp.root, skipped=True, summary=doc)
    atomic.clean_temporaries(out_dir)
    previous = _listed_outputs(summary_path)
    prov = {"uwbloc_version": __version__, "schema_version": SCHEMA_VERSION, "stage": name,
            "experiment": exp.name, "params": params, "inputs": inputs, "fingerprint": fp}
    ctx = StageContext(exp, stage, params, prov, quiet=quiet, force=force)
    t0 = time.perf_counter()
    try:
        body = stage.run(ctx) or {}
        elapsed = time.perf_counter() - t0
    finally:   # the next stage of a run starts from its own working set, not this one's free pages
        heap.release()
    missing = [o.name for o in stage.outputs if o.checked and o.name not in ctx.outputs]
    if missing:   # before the summary: the stage is not recorded as done
        raise UndeclaredOutput(f"stage '{name}' did not write its declared output(s) {', '.join(missing)}")
    outputs = {n: {"sha256": sha256_file(p), "bytes": p.stat().st_size} for n, p in sorted(ctx.outputs.items())}
    doc = dict(body)
    if ctx.warnings:
        doc["warnings"] = ctx.warnings
    doc["provenance"] = dict(prov, outputs=outputs)
    stale = _remove_stale(out_dir, previous, set(outputs))
    if stale:
        doc["stale_outputs_removed"] = stale
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic.write_text(summary_path, json.dumps(doc, indent=2, sort_keys=True, default=_json_default) + "\n")
    remove_partitions(out_dir)
    return StageResult(name, exp.root, skipped=False, summary=doc, warnings=ctx.warnings, elapsed_s=elapsed)


def _listed_outputs(summary_path: Path) -> list[str]:
    """The outputs the previous run of a stage listed in its summary (none if unreadable)."""
    try:
        return sorted(json.loads(summary_path.read_text())["provenance"]["outputs"])
    except (OSError, ValueError, KeyError, TypeError):
        return []


def _remove_stale(out_dir: Path, previous: list[str], current: set[str]) -> list[str]:
    """Delete the files an earlier run of this stage wrote (listed in its summary) that this
    run no longer writes (e.g. an estimator dropped from the config: its TUM files), so an
    artifact folder holds exactly what its summary lists. Only files the stage itself listed
    are touched; emptied sub-folders go too. Done before the new summary is written: a kill
    in between leaves a summary whose outputs are missing, which is simply not fresh."""
    removed = []
    root = out_dir.resolve()
    for name in previous:
        if name in current or name == SUMMARY:
            continue
        p = (out_dir / name).resolve()
        if root not in p.parents or not p.is_file():
            continue
        p.unlink()
        removed.append(name)
        d = p.parent
        while d != root and d.is_dir() and not any(d.iterdir()):
            d.rmdir()
            d = d.parent
    return removed


# The map a stage's independent units run through (localize: one job per tag): None runs them
# here, one after the other; a cluster run sets one that hands them to its workers
# (uwbloc.scale.fanout). A context variable, so a threaded worker's tasks do not share it.
_UNIT_MAP: contextvars.ContextVar[Callable | None] = contextvars.ContextVar("uwbloc_unit_map", default=None)


@contextlib.contextmanager
def unit_map(fn: Callable[[Callable, list], Iterator] | None) -> Iterator[None]:
    """Run the stages' units through ``fn(unit, jobs) -> results in job order`` in this context."""
    token = _UNIT_MAP.set(fn)
    try:
        yield
    finally:
        _UNIT_MAP.reset(token)


def units_run_here(n: int, local: bool = False) -> bool:
    """True when :func:`map_units` with these ``n`` and ``local`` runs the units in this
    process (no cluster's unit map is set, or it would not be used)."""
    return _UNIT_MAP.get() is None or local or n < 2


def map_units(unit: Callable[[Any], Any], jobs: Iterable, n: int, local: bool = False,
              here: Callable[[Any], Any] | None = None) -> Iterator:
    """``unit(job)`` for every job, results in job order: through the context's unit map (a
    cluster's workers) when one is set, there are two or more jobs and ``local`` is False;
    else here, one job at a time, through ``here`` when given (the same unit with this
    process's caches). ``jobs`` may be a generator: the map takes jobs as it has room for them
    (here one at a time; a cluster a few per worker), so they need not all be in memory."""
    if units_run_here(n, local):
        return map(here or unit, jobs)
    return _UNIT_MAP.get()(unit, iter(jobs))


def load_stages() -> None:
    """Import every module of ``uwbloc.pipeline`` so their stages register."""
    for m in pkgutil.iter_modules(uwbloc.pipeline.__path__):
        if m.name not in ("base", "runner") and not m.name.startswith("_"):
            importlib.import_module(f"uwbloc.pipeline.{m.name}")
