"""The test layers (tests/conftest.py, docs/testing.md): what counts as starting a process, and
that the hand-kept list names real tests."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from conftest import _NAME_MARKS, NAMED_MARKS, _names_used, _watched

HERE = Path(__file__).resolve().parent


# samples for the scan; never called (run_cli is not even defined here). The tests reach them
# through SAMPLES only, so that the scan of the tests themselves does not follow them.
def _calls_cli():
    return run_cli("ingest", "x")  # noqa: F821


def _wraps_subprocess():
    return subprocess.run(["true"])


def _calls_the_wrapper():
    return _wraps_subprocess()


def _nested_lambda():
    return (lambda: subprocess.Popen)()


def _imports_inside():
    from conftest import run_cli

    return run_cli


def _drives_a_browser():
    from selenium import webdriver

    return webdriver


def _pure():
    return sum(x * x for x in range(3))


SAMPLES = {"cli": _calls_cli, "subprocess": _wraps_subprocess, "wrapper": _calls_the_wrapper,
           "lambda": _nested_lambda, "import": _imports_inside, "browser": _drives_a_browser, "pure": _pure}


def _marks(name: str) -> set[str]:
    names = _names_used(SAMPLES[name], set())
    return {m for n, m in _NAME_MARKS.items() if n in names}


def test_the_scan_sees_processes_through_helpers_nested_code_and_local_imports():
    for name in ("cli", "subprocess", "wrapper", "lambda", "import"):
        assert _marks(name) == {"e2e"}, name
    assert _marks("browser") == {"browser"}
    assert _marks("pure") == set()


def test_the_guard_watches_interpreters_and_the_e2e_tools_not_library_helpers():
    for argv in ([sys.executable, "-m", "uwbloc"], ["python3", "-c", "pass"], ["make", "-n"], ["/usr/bin/go", "build"],
                 ["node", "-e", ""], "npm"):
        assert _watched(argv), argv
    for argv in (["fc-list", "--format=%{file}\\n"], ["/sbin/ldconfig", "-p"], ["gcc"], ["true"]):
        assert not _watched(argv), argv


def test_every_named_entry_names_a_test_that_exists():
    for key in NAMED_MARKS:
        module, _, rest = key.partition("::")
        src = (HERE / f"{module}.py").read_text()
        if rest:
            func = re.match(r"\w+", rest).group(0)
            assert re.search(rf"^def {func}\(", src, re.M), key
            if "[" in rest:    # one parametrization: its id must be one pytest would make
                assert "@pytest.mark.parametrize" in src, key
        for m in NAMED_MARKS[key]:
            assert m in {"e2e", "real", "browser", "slow"}, key
