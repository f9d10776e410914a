"""Shared fixtures: the CLI as a real subprocess, the public datasets, scratch folders; and the
test layers (markers e2e / real / browser given at collection, see docs/testing.md)."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DATASETS = (ROOT / ".." / "shared" / "datasets").resolve()
DATA = ROOT / "data"


def run_cli(*args: str | os.PathLike, check: bool = True, cwd: Path | None = None):
    """Run ``python -m uwbloc ARGS`` as a real process; return CompletedProcess (text).

    No timeout: a stage run that finishes is never hung, and on a loaded CI machine a timeout
    only turned a slow run into a failure (issue 16)."""
    env = dict(os.environ, MPLBACKEND="Agg")
    p = subprocess.run([sys.executable, "-m", "uwbloc", *map(str, args)], capture_output=True, text=True,
                       cwd=cwd or ROOT, env=env)
    if check and p.returncode != 0:
        raise AssertionError(f"uwbloc {' '.join(map(str, args))} exited {p.returncode}\n"
                             f"stdout:\n{p.stdout}\nstderr:\n{p.stderr}")
    return p


def run_cli_inprocess(*args: str | os.PathLike, check: bool = True, cwd: Path | None = None):
    """``uwbloc ARGS`` in this process: ``uwbloc.cli.app.main`` (the entry point of ``python -m
    uwbloc``, with its one-line errors and exit codes) inside typer's CliRunner isolation
    (stdout, stderr and the environment swapped); return a CompletedProcess like run_cli's.
    ``main`` rather than ``CliRunner.invoke(app)``: the error handling lives in ``main``, so
    invoking ``app`` would give other exit codes and messages than the real command.
    Its stages fingerprint with this process's hash of uwbloc's source (base.code_hash, computed
    once per process): a "(fresh, skipped)" check must not follow a real process's run of the
    same stage, since others' edits to the tree in between make the two hashes differ."""
    import contextlib
    import traceback

    from typer.testing import CliRunner

    from uwbloc.cli.app import main

    argv = [str(a) for a in args]
    with contextlib.chdir(cwd or ROOT), CliRunner().isolation(env={"MPLBACKEND": "Agg"}) as (out, err, _):
        try:
            main(argv)
            code = 0
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        except Exception:  # what the interpreter does with an uncaught exception (--debug)
            sys.stderr.write(traceback.format_exc())
            code = 1
        sys.stdout.flush()
        sys.stderr.flush()
        stdout, stderr = out.getvalue().decode(), err.getvalue().decode()
    p = subprocess.CompletedProcess(["uwbloc", *argv], code, stdout, stderr)
    if check and code != 0:
        raise AssertionError(f"uwbloc {' '.join(argv)} exited {code} (in-process)\n"
                             f"stdout:\n{stdout}\nstderr:\n{stderr}")
    return p


@pytest.fixture
def cli():
    return run_cli


@pytest.fixture(params=["subprocess", "inprocess"])
def cli_either(request):
    """A cheap CLI test run both ways: as a real process (e2e, like `cli`) and in this process
    (run_cli_inprocess, in the fast layer)."""
    return run_cli if request.param == "subprocess" else run_cli_inprocess


@pytest.fixture(scope="session")
def datasets() -> Path:
    if not DATASETS.is_dir():
        pytest.skip(f"public datasets not found at {DATASETS} (see ../shared/datasets/README.md)")
    return DATASETS


# --- test layers (issue 16, docs/testing.md) --------------------------------------------------
# Each test gets its layer's markers at collection, so that `make test-fast` (in-process only)
# leaves out the others without anyone having to remember a decorator:
#   e2e      starts a real process: the uwbloc CLI (the `cli` fixture, run_cli, scale_helpers.run,
#            the subprocess half of `cli_either`),
#            `python -c`, make, go, node/npm, a Dask LocalCluster's workers
#   real     reads the public recordings in ../shared/datasets (the `datasets` fixture)
#   browser  drives a real headless Chromium (selenium's webdriver)
#   slow     long: given by hand (`pytest.mark.slow`) or in NAMED_MARKS below
# The decision looks at the fixtures a test requests (directly or through other fixtures) and at
# the global names used by the code of the test, of its fixtures and of the tests/ functions these
# call (followed recursively, nested functions included): `subprocess`, `run_cli`, ... there means a
# process is started. NAMED_MARKS is for what that cannot see, and for the slow ones.

_FIXTURE_MARKS = {"cli": "e2e", "datasets": "real"}
_NAME_MARKS = {"run_cli": "e2e", "subprocess": "e2e", "Popen": "e2e", "uwbloc_cmd": "e2e",
               "LocalCluster": "e2e", "webdriver": "browser"}
# By name, where the scan cannot see it or a test is too slow for the fast layer (keep it short and
# say why): "module" (every test in it), "module::function" (every parametrization) or
# "module::function[params]" (one) -> markers.
# The seconds are a call's duration in the fast layer (nice -n 10, 2 cores shared, load about 2).
NAMED_MARKS: dict[str, tuple[str, ...]] = {
    # uwbloc.live runs the noise identification in a child process (`python -m uwbloc.live._identify`)
    "test_live::test_noise_identification_runs_when_the_estimators_have_it": ("e2e",),
    # slow: Monte Carlo checks of an estimator against its bound, many seeds each
    "test_filters::test_separated_form_against_its_own_bound": ("slow",),             # 42 s, separated PCRLB
    "test_filters::test_robust_within_1_5_of_clean_bound_with_10_percent_nlos": ("slow",),  # 10 s
    "test_selftune::test_robust_variants_never_hurt_and_help_under_nlos": ("slow",),  # 42 s, 4 seeds x 4 runs
    "test_selftune::test_default_path_reaches_each_estimators_own_bound": ("slow",),  # 23 s, 4 seeds x 4 algs
    "test_selftune::test_noise_identified_from_the_data_within_10_percent": ("slow",),  # 5.6 s
    "test_batch::test_gaussian_wna_data_at_the_smoother_bound": ("slow",),           # 12 s + 18 s
    "test_batch::test_huber_robust_to_gross_positive_outliers": ("slow",),           # 7.7 s
    "test_selfloc::test_noisy_anchor_errors_match_the_cramer_rao_bound": ("slow",),  # 7.3 s, 24 trials
    "test_selfloc::test_robust_loss_resists_outliers": ("slow",),                    # 5.3 s
    # with the 10 % NLOS one above, the tests of test_filters' normal_clean fixture (20 seeds, 11-12 s set-up)
    "test_filters::test_normal_form_within_5_percent_of_pcrlb": ("slow",),
    "test_filters::test_smoother_below_filter_bound": ("slow",),
    # slow: one long computation each (seconds measured as above)
    "test_filters::test_multilateration_initialisation_without_prior": ("slow",),    # 8 s: simulate seed 4
    "test_rigid_body::test_rigid_rts_beats_per_tag_filter_on_known_truth": ("slow",),  # 6.8 s
    "test_selfloc::test_exact_data_exact_recovery_with_missing[3-False]": ("slow",),  # 5.8 s (others < 1 s)
    "test_fuzz::test_fuzz_every_format": ("slow",),                                  # 7.6 s, 297 logs
    "test_emulator::test_fit_recovers_parameters_from_their_rates": ("slow",),       # 7.3 s
}
# The test files that take longest (seconds of a 2-worker `make test` on the 2-core machine), longest
# first: see pytest_collection_modifyitems. An order only; a file missing here runs after these.
LONG_FILES_FIRST = (
    "test_real_lias",          # ~170 s: LIAS imported and run through score, selfloc included (session fixture)
    "test_report",             # ~75 s: make -j2 all against a serial run
    "test_scale_resume",       # ~90 s: five SIGKILLs, serial and on a Dask cluster
    "test_scale_fanout",       # ~35 s
    "test_hanyang",            # ~35 s
    "test_selftune",
    "test_filters",
    "test_hostile",
    "test_capture",
    "test_localize",
)
_TESTS_DIR = str(Path(__file__).resolve().parent)


def _code_names(code, out: set) -> None:
    out.update(code.co_names)
    for c in code.co_consts:   # nested functions, lambdas, comprehensions
        if hasattr(c, "co_names"):
            _code_names(c, out)


def _names_used(fn, seen: set) -> set:
    """Global names used by ``fn`` and by the functions of tests/ that it calls, recursively."""
    fn = getattr(fn, "__wrapped__", fn)
    code = getattr(fn, "__code__", None)
    if code is None or code in seen:
        return set()
    seen.add(code)
    names: set = set()
    _code_names(code, names)
    g = getattr(fn, "__globals__", {})
    for n in list(names):
        f = g.get(n)
        c = getattr(f, "__code__", None)
        if c is not None and c.co_filename.startswith(_TESTS_DIR):
            names |= _names_used(f, seen)
    return names


def _our_fixture(d) -> bool:   # a fixture of tests/ (not pytest's tmp_path & co), cli_either aside
    code = getattr(d.func, "__code__", None)
    return code is not None and code.co_filename.startswith(_TESTS_DIR) and d.argname != "cli_either"


def layer_marks(item) -> set[str]:
    module = item.module.__name__.rsplit(".", 1)[-1]
    marks = set()
    for key in (module, f"{module}::{item.originalname}", f"{module}::{item.name}"):
        marks |= set(NAMED_MARKS.get(key, ()))
    marks |= {m for f, m in _FIXTURE_MARKS.items() if f in item.fixturenames}
    seen: set = set()
    names = _names_used(item.function, seen)
    for defs in item._fixtureinfo.name2fixturedefs.values():
        for d in defs:
            if _our_fixture(d):
                names |= _names_used(d.func, seen)
    marks |= {m for n, m in _NAME_MARKS.items() if n in names}
    callspec = getattr(item, "callspec", None)
    if callspec is not None and callspec.params.get("cli_either") == "subprocess":
        marks.add("e2e")
    if item.get_closest_marker("datasets"):
        marks.add("real")
    return marks


@pytest.hookimpl(tryfirst=True)   # before -m deselects by these markers
def pytest_collection_modifyitems(config, items):
    seen = set()
    for item in items:
        if not isinstance(item, pytest.Function):
            continue
        module = item.module.__name__.rsplit(".", 1)[-1]
        seen |= {module, f"{module}::{item.originalname}", f"{module}::{item.name}"}
        for m in sorted(layer_marks(item) - {m.name for m in item.iter_markers()}):
            item.add_marker(m)
    # longest files first: `make test` hands whole files to its workers (pytest-xdist --dist loadfile) in
    # this order, so the long ones start at once and the short ones fill in around them, instead of a
    # long file starting last and running alone at the end
    rank = {m: i for i, m in enumerate(LONG_FILES_FIRST)}
    items.sort(key=lambda it: rank.get(it.module.__name__.rsplit(".", 1)[-1], len(rank)) if isinstance(
        it, pytest.Function) else len(rank))
    whole_modules = not any("::" in a for a in config.args)   # not when single tests were named
    for key in NAMED_MARKS:   # a renamed test would silently leave its layer
        if whole_modules and key not in seen and key.split("::")[0] in seen:
            warnings.warn(pytest.PytestWarning(f"tests/conftest.py NAMED_MARKS: {key!r} names no collected test"))


# The classification checks itself: a test without `e2e` that starts a process (the interpreter's
# "subprocess.Popen" audit event, during its set-up or its call) fails and names the command, so a
# new helper the name scan does not know cannot slip a process into the fast layer.
_started: list | None = None


# the processes the layers are about: an interpreter (the CLI, `python -c`, a stage's child) and
# the tools the e2e tests drive. Helpers that libraries start on their own (matplotlib's fc-list
# when it builds its font cache on a fresh machine, ctypes' ldconfig, ...) are not counted.
_WATCHED = {"make", "go", "node", "npm", "npx", "uwbloc", "chromium", "chromedriver", "evo_ape", "evo_traj"}


def _watched(argv) -> bool:
    exe = os.path.basename(str(argv[0] if isinstance(argv, (list, tuple)) and argv else argv))
    return exe == os.path.basename(sys.executable) or exe.startswith("python") or exe in _WATCHED


def _audit(event: str, args: tuple) -> None:
    if event == "subprocess.Popen" and _started is not None and _watched(args[1]):
        _started.append(args[1])


sys.addaudithook(_audit)


def _watch_processes(item):
    global _started
    _started = None if item.get_closest_marker("e2e") else []
    try:
        res = yield
    finally:
        started, _started = _started, None
    if started:
        pytest.fail(f"{item.nodeid} starts a process but is not marked e2e (tests/conftest.py, "
                    f"docs/testing.md): {started[0]!r}", pytrace=False)
    return res


pytest_runtest_setup = pytest.hookimpl(wrapper=True)(_watch_processes)
pytest_runtest_call = pytest.hookimpl(wrapper=True)(_watch_processes)
