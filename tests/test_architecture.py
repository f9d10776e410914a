"""The architecture rules of issue 16, read from the source.

The import graph: no upward imports between the layers and no import circles (every
import, module-level or in a function). Layers: ``core`` (pure: imports only core and
uwbloc.errors) < ``options`` (config, core, errors only) < ``io`` / ``schemas`` (never
pipeline, report, cli) < ``pipeline`` < ``cli``; ``report`` reads artifacts (never pipeline,
cli or the estimators).

Thin stages: no function in ``uwbloc/pipeline/`` longer than ``MAX_FUNCTION_LINES``.

Imports at module level: a function-local import says why on its line (``LAZY_MARK``: a heavy
module the CLI's start-up must not pay, an optional one, a cycle).

Each ``KNOWN_*`` set (and ``PENDING``) lists what still breaks a rule, to be removed as it is
fixed: a test fails on anything not listed *and* on a listed entry that is gone, so a list can
only shrink.
"""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

PKG = Path(__file__).resolve().parent.parent / "uwbloc"

# none left: the readers and report sections take their options from uwbloc.options, the
# config validation gets the stage registry handed in (uwbloc.pipeline.plan.validate_experiment)
KNOWN_UPWARD: set[tuple[str, str]] = set()
KNOWN_CYCLES: set[frozenset[str]] = set()

MAX_FUNCTION_LINES = 60
# (module file under uwbloc/pipeline/, function name): functions still longer than that
KNOWN_LONG: set[tuple[str, str]] = set()

# "Module-level imports except where an import is heavy and the reason is written beside it":
# an import inside a function (or class body) carries LAZY_MARK and its reason on its line, e.g.
# ``import polars as pl  # lazy: polars (~0.4 s), only for the tables``
LAZY_MARK = "# lazy:"
# files (relative to the repository) whose function-local imports are not all annotated yet
PENDING: set[str] = set()


def _modules() -> dict[str, Path]:
    mods = {}
    for p in PKG.rglob("*.py"):
        parts = p.relative_to(PKG.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        mods[name] = p
    return mods


def import_graph() -> dict[str, set[str]]:
    mods = _modules()
    graph: dict[str, set[str]] = {}
    for m, p in mods.items():
        deps: set[str] = set()
        pkg = m if p.name == "__init__.py" else m.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                deps |= {a.name for a in node.names if a.name.startswith("uwbloc")}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = pkg.split(".")
                    up = up[: len(up) - (node.level - 1)]
                    base = ".".join(up + ([base] if base else []))
                if base.startswith("uwbloc"):
                    for a in node.names:
                        full = f"{base}.{a.name}"
                        deps.add(full if full in mods else base)
        graph[m] = {d for d in deps if d in mods and d != m}
    return graph


def _layer(m: str) -> str:
    parts = m.split(".")
    return parts[1] if len(parts) > 1 else ""


def upward(graph: dict[str, set[str]]) -> set[tuple[str, str]]:
    bad = set()
    for m, deps in graph.items():
        lm = _layer(m)
        for d in deps:
            ld = _layer(d)
            if lm == "core" and ld not in ("core", "errors"):
                bad.add((m, d))
            elif lm == "options" and ld not in ("options", "config", "core", "errors"):
                bad.add((m, d))   # uwbloc/options/__init__.py: config, core and errors only
            elif lm in ("io", "schemas") and ld in ("pipeline", "report", "cli", "importers"):
                bad.add((m, d))
            elif lm == "report" and (ld in ("pipeline", "cli") or d.startswith("uwbloc.core.estimators")):
                bad.add((m, d))
            elif lm == "pipeline" and ld == "cli":
                bad.add((m, d))
    return bad


def cycles(graph: dict[str, set[str]]) -> set[frozenset[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: set[frozenset[str]] = set()

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.add(frozenset(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_checker_finds_an_upward_import_and_a_circle():
    g = {"uwbloc.core.a": {"uwbloc.io.b"}, "uwbloc.io.b": {"uwbloc.core.a"}, "uwbloc.report.c": {"uwbloc.pipeline.d"},
         "uwbloc.pipeline.d": set(), "uwbloc.options.e": {"uwbloc.config", "uwbloc.core.a", "uwbloc.io.b"},
         "uwbloc.config": set()}
    assert upward(g) == {("uwbloc.core.a", "uwbloc.io.b"), ("uwbloc.report.c", "uwbloc.pipeline.d"),
                         ("uwbloc.options.e", "uwbloc.io.b")}
    assert cycles(g) == {frozenset({"uwbloc.core.a", "uwbloc.io.b"})}


def test_no_new_upward_imports_and_no_new_circles():
    g = import_graph()
    assert len(g) > 50
    up = upward(g)
    assert up - KNOWN_UPWARD == set(), f"new upward imports: {sorted(up - KNOWN_UPWARD)}"
    assert KNOWN_UPWARD - up == set(), f"fixed (remove from KNOWN_UPWARD): {sorted(KNOWN_UPWARD - up)}"
    cyc = cycles(g)
    assert cyc - KNOWN_CYCLES == set(), f"new import circles: {[sorted(c) for c in cyc - KNOWN_CYCLES]}"
    assert KNOWN_CYCLES - cyc == set(), f"fixed (remove from KNOWN_CYCLES): {[sorted(c) for c in KNOWN_CYCLES - cyc]}"


def test_the_estimator_family_has_no_circle_and_core_stays_pure():
    g = import_graph()
    est = {m for m in g if m.startswith("uwbloc.core")}
    assert not any(c & est for c in cycles(g))
    assert not {(m, d) for m, d in upward(g) if m in est}


def long_functions(source: str, limit: int = MAX_FUNCTION_LINES) -> dict[str, int]:
    """{qualified name: lines} of every function (nested and methods too) longer than
    ``limit`` lines, from its ``def`` (decorators not counted) to its last line."""
    out: dict[str, int] = {}

    def walk(node: ast.AST, prefix: str) -> None:
        for ch in ast.iter_child_nodes(node):
            if isinstance(ch, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = ch.end_lineno - ch.lineno + 1
                if n > limit:
                    out[prefix + ch.name] = n
                walk(ch, f"{prefix}{ch.name}.")
            elif isinstance(ch, ast.ClassDef):
                walk(ch, f"{prefix}{ch.name}.")
            else:
                walk(ch, prefix)

    walk(ast.parse(source), "")
    return out


def test_the_length_checker_counts_nested_functions_and_methods():
    body = "\n".join(f"    x{i} = {i}" for i in range(61))
    src = (f"def short():\n    return 1\n\ndef long():\n{body}\n\n"
           f"class C:\n    def m(self):\n    {body.replace(chr(10), chr(10) + '    ')}\n\n"
           f"def outer():\n    def inner():\n    {body.replace(chr(10), chr(10) + '    ')}\n    return inner\n")
    found = long_functions(src)
    assert found == {"long": 62, "C.m": 62, "outer": 64, "outer.inner": 62}, found
    assert long_functions(src, limit=100) == {}


def test_no_long_functions_in_the_pipeline():
    found = {}
    modules = sorted((PKG / "pipeline").glob("*.py"))
    assert len(modules) > 8
    for p in modules:
        for name, n in long_functions(p.read_text(encoding="utf-8")).items():
            found[(p.name, name)] = n
    new = {k: v for k, v in found.items() if k not in KNOWN_LONG}
    assert not new, f"functions over {MAX_FUNCTION_LINES} lines in uwbloc/pipeline/: {new}"
    gone = KNOWN_LONG - set(found)
    assert not gone, f"shortened (remove from KNOWN_LONG): {sorted(gone)}"


def unannotated_local_imports(source: str) -> list[tuple[int, str]]:
    """(line, statement) of every import inside a function or class body (nested ones too)
    without ``LAZY_MARK`` and a reason on one of its lines."""
    lines = source.splitlines()
    out: list[tuple[int, str]] = []

    def walk(node: ast.AST, local: bool) -> None:
        for ch in ast.iter_child_nodes(node):
            if local and isinstance(ch, (ast.Import, ast.ImportFrom)):
                text = lines[ch.lineno - 1: ch.end_lineno]
                if not any(re.search(re.escape(LAZY_MARK) + r" *\S", t) for t in text):
                    out.append((ch.lineno, text[0].strip()))
            walk(ch, local or isinstance(ch, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)))

    walk(ast.parse(source), False)
    return out


def test_the_import_checker_sees_local_imports_and_their_reasons():
    src = ("import json\ntry:\n    import tomllib\nexcept ImportError:\n    tomllib = None\n\n"
           "def f():\n    import re\n    from os import (path,  # lazy: a reason\n                    sep)\n"
           "    import polars as pl  # lazy:\n    def g():\n        import csv  # lazy: heavy\n"
           "        from x import y  # heavy: another convention\n    return re\n\n"
           "class C:\n    def m(self):\n        import abc\n")
    assert unannotated_local_imports(src) == [(8, "import re"), (11, "import polars as pl  # lazy:"),
                                              (14, "from x import y  # heavy: another convention"),
                                              (19, "import abc")]


def test_every_function_local_import_says_why():
    found: dict[str, list[tuple[int, str]]] = {}
    for p in sorted(PKG.rglob("*.py")):
        bad = unannotated_local_imports(p.read_text(encoding="utf-8"))
        if bad:
            found[p.relative_to(PKG.parent).as_posix()] = bad
    new = {f: v for f, v in found.items() if f not in PENDING}
    assert not new, ("function-local imports without a '# lazy: <reason>' comment (hoist them to module "
                     f"level, or say why they stay): {new}")
    done = PENDING - set(found)
    assert not done, f"annotated (remove from PENDING): {sorted(done)}"
