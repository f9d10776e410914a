"""What ``uwbloc run`` does, decided before any stage runs.

:func:`plan_run` loads every experiment named, validates its whole configuration up front
(every stage's options, with the ``--set`` overrides applied), and finds the experiments it
depends on: an input a stage hashes that lies in *another* experiment's ``artifacts/<stage>/``
(``[apply] calibration``, ``[twr] antenna_delays_from``, ...) makes that experiment a
dependency, to be brought up to that stage first. The result is an ordered list of
:class:`Step` (dependencies first, each experiment once), which :func:`execute` runs.

An unknown stage name, a referenced folder that is not an experiment, a dependency cycle
or a config error stop the run before anything is written.
"""

from __future__ import annotations

import copy
import difflib
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from uwbloc import config
from uwbloc.config import CONFIG_NAME, Experiment, load_experiment
from uwbloc.errors import ConfigError, StageInputError, UwblocError
from uwbloc.pipeline.base import REGISTRY, StageResult, input_files, load_stages, run_stage, stages_in_order


@dataclass
class Step:
    """Run the stages of one experiment up to ``until`` (a stage name; None = all)."""

    root: Path
    until: str | None
    named: bool  # given on the command line (else: needed by one that was)
    needed_by: list[str] = field(default_factory=list)
    stages: list[str] = field(default_factory=list)  # the stages that apply, in order, up to `until`


def stage_names() -> list[str]:
    load_stages()
    return [s.name for s in stages_in_order()]


def check_stage_name(name: str | None, option: str = "--until") -> None:
    if name is None:
        return
    names = stage_names()
    if name not in names:
        close = difflib.get_close_matches(name, names, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise UwblocError(f"{option} {name!r}: no such stage{hint}; stages: {', '.join(names)}")


def parse_run_overrides(items: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """``{"localize.algorithms": [...]}`` -> ``{"localize": {"algorithms": [...]}}``.

    On ``run`` an override names its table: ``--set SECTION.KEY=VALUE`` (``--set
    score.windows='[[0, 50]]'``); the table is a stage's own (``[localize]``) or a shared one
    (``[timing]``, ``[twr]``, ...)."""
    out: dict[str, dict[str, Any]] = {}
    for k, v in items.items():
        sec, dot, key = k.partition(".")
        if not dot or not sec or not key:
            raise UwblocError(f"--set {k}=...: on 'run' the key names its table, e.g. --set localize.algorithms="
                              "'[\"rts\"]' (SECTION.KEY=VALUE)")
        out.setdefault(sec, {})[key] = v
    return out


def _with_overrides(exp: Experiment, overrides: dict[str, dict[str, Any]]) -> Experiment:
    if not overrides:
        return exp
    exp = copy.copy(exp)
    exp.data = dict(exp.data)
    for sec, kv in overrides.items():
        cur = exp.data.get(sec, {})
        if not isinstance(cur, dict):
            raise UwblocError(f"--set {sec}.*: [{sec}] in {exp.config_path} is not a table")
        exp.data[sec] = {**cur, **kv}
    return exp


def load_for_run(root: Path, overrides: dict[str, dict[str, Any]] | None) -> Experiment:
    return _with_overrides(load_experiment(root), overrides or {})


def _stages_up_to(exp: Experiment, until: str | None) -> list[str]:
    out = []
    limit = REGISTRY[until].order if until else None
    for s in stages_in_order():
        if limit is not None and s.order > limit:
            break
        if s.applies_to(exp):
            out.append(s.name)
    return out


def validate_experiment(folder: str | Path | Experiment) -> Experiment:
    """The whole ``experiment.toml`` checked before any stage runs: the file-level rules of
    :func:`uwbloc.config.validate_experiment`, handed the stage registry (every stage's table
    is a known table; every stage that applies validates its options)."""
    load_stages()
    return config.validate_experiment(folder, stages_in_order())


def validate(exp: Experiment, stages: list[str]) -> None:
    """Every option of every stage that will run, checked now (a typo in ``[score]`` stops
    the run before ingest): the whole-file validation (:func:`validate_experiment`) and
    every stage's own ``params`` validator (each checks its table's unknown keys). A
    missing input of another experiment (not made yet) is not a config error: it is
    made by the dependency step or reported when the stage runs."""
    validate_experiment(exp)
    for name in stages:
        st = REGISTRY[name]
        if st.params is None:
            continue
        try:
            st.params(exp)
        except ConfigError:
            raise
        except StageInputError:
            pass


def _dependencies(exp: Experiment, stages: list[str]) -> dict[Path, str]:
    """Other experiments whose artifacts these stages read: {root: latest stage needed}."""
    me = exp.root.resolve()
    deps: dict[Path, str] = {}
    for name in stages:
        for p in input_files(REGISTRY[name], exp):
            parts = Path(p).resolve().parts
            if "artifacts" not in parts:
                continue
            i = len(parts) - 1 - parts[::-1].index("artifacts")
            if len(parts) < i + 2:
                continue
            root, stage = Path(*parts[:i]), parts[i + 1]
            if root == me:
                continue
            if not (root / CONFIG_NAME).exists():
                raise UwblocError(f"{exp.config_path}: stage '{name}' reads {p}, but {root} is not an experiment "
                                  f"folder (no {CONFIG_NAME}): check the path in the config")
            if stage not in REGISTRY:
                continue
            prev = deps.get(root)
            if prev is None or REGISTRY[stage].order > REGISTRY[prev].order:
                deps[root] = stage
    return deps


def _later(a: str | None, b: str | None) -> str | None:
    """The later of two stage limits (None = every stage)."""
    if a is None or b is None:
        return None
    return a if REGISTRY[a].order >= REGISTRY[b].order else b


def _walk_dependencies(named: list[Path], shown: dict[Path, Path], until: str | None,
                       overrides: dict[str, dict[str, Any]] | None):
    """Every experiment the named ones need, how far each must go, who needs it, and the
    dependency edges {root: {dependency: latest stage needed}}."""
    limit: dict[Path, str | None] = {r: until for r in named}
    needed_by: dict[Path, list[str]] = {r: [] for r in named}
    exps: dict[Path, Experiment] = {}
    edges: dict[Path, dict[Path, str]] = {}
    work = list(named)
    while work:
        root = work.pop(0)
        if root not in exps:
            exps[root] = load_for_run(root, overrides if root in shown else None)
        stages = _stages_up_to(exps[root], limit[root])
        edges[root] = _dependencies(exps[root], stages)
        for dep, dep_stage in edges[root].items():
            needed_by.setdefault(dep, [])
            if str(shown.get(root, root)) not in needed_by[dep]:
                needed_by[dep].append(str(shown.get(root, root)))
            new = _later(limit[dep], dep_stage) if dep in limit else dep_stage
            if dep not in limit or new != limit[dep]:
                limit[dep] = new
                work.append(dep)
    return exps, limit, needed_by, edges


def _dependency_order(named: list[Path], edges: dict[Path, dict[Path, str]]) -> list[Path]:
    """Dependencies first, the named order otherwise; a cycle is an error."""
    order: list[Path] = []
    state: dict[Path, int] = {}
    path: list[Path] = []

    def visit(root: Path) -> None:
        if state.get(root) == 2:
            return
        if state.get(root) == 1:
            cycle = " -> ".join(str(r) for r in path[path.index(root):] + [root])
            raise UwblocError(f"experiments depend on each other in a cycle: {cycle}")
        state[root] = 1
        path.append(root)
        for dep in sorted(edges[root]):
            visit(dep)
        path.pop()
        state[root] = 2
        order.append(root)

    for r in named:
        visit(r)
    return order


def plan_run(folders: list[Path], until: str | None = None,
             overrides: dict[str, dict[str, Any]] | None = None) -> list[Step]:
    """The ordered steps for ``uwbloc run FOLDERS``: dependencies first, all validated.

    1. how far each experiment must go: a named one to ``until``; one another needs, to
       the stage whose artifacts are read (further if named too);
    2. every experiment's config validated for the stages it will run;
    3. a dependency-first order (named order otherwise), a cycle being an error."""
    load_stages()
    check_stage_name(until)
    shown = {Path(f).resolve(): Path(f) for f in folders}
    named = list(shown)
    exps, limit, needed_by, edges = _walk_dependencies(named, shown, until, overrides)
    steps = []
    for r in _dependency_order(named, edges):
        stages = _stages_up_to(exps[r], limit[r])
        validate(exps[r], stages)
        steps.append(Step(shown.get(r, _display(r)), limit[r], r in shown, needed_by.get(r, []), stages))
    return steps


def _display(p: Path) -> Path:
    try:
        rel = os.path.relpath(p)
    except ValueError:
        return p
    return Path(rel) if not rel.startswith("..") else p


def execute(steps: list[Step], force: bool = False, quiet: bool = False,
            overrides: dict[str, dict[str, Any]] | None = None) -> Iterator[tuple[Step, str, StageResult]]:
    """Run the planned steps; ``force`` applies to the experiments named, not to their
    dependencies (those run only when stale)."""
    for step in steps:
        for name in step.stages:
            exp = load_for_run(step.root, overrides if step.named else None)
            r = run_stage(exp, name, force=force and step.named, quiet=quiet)
            yield step, name, r
