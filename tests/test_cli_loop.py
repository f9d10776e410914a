"""The everyday loop (issue 12): a CLI that starts at once, ``run`` that does what it says.

Real CLI processes on real experiment folders (small simulated runs).
"""

from __future__ import annotations

import subprocess
import sys

from conftest import run_cli


def test_stage_command_table_matches_the_registry():
    """The CLI builds its stage commands from a static table (so that start-up does not
    import the pipeline); it must list exactly the registered stages, in order, with their help."""
    from uwbloc.cli.stages import STAGE_COMMANDS
    from uwbloc.pipeline.base import load_stages, stages_in_order

    load_stages()
    assert [(s.name, s.help) for s in stages_in_order()] == list(STAGE_COMMANDS)


def test_help_imports_neither_the_pipeline_nor_scipy_nor_pyarrow():
    code = ("import sys\nsys.argv = ['uwbloc', '--help']\nfrom uwbloc.cli.app import main\n"
            "try:\n    main()\nexcept SystemExit:\n    pass\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('scipy', 'pyarrow', 'polars', 'matplotlib', "
            "'numba', 'numpy') or m.startswith('uwbloc.pipeline') or m.startswith('uwbloc.core'))\n"
            "print('HEAVY', bad)\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert "HEAVY []" in p.stdout, p.stdout[-2000:]
    for stage in ("ingest", "stamp", "trim", "calibrate", "apply", "localize", "score", "report", "run"):
        assert stage in p.stdout
    assert "--debug" in p.stdout


def test_missing_folder_is_named_as_missing(tmp_path):
    p = run_cli("ingest", tmp_path / "nope", check=False)
    assert p.returncode == 2
    assert "no such folder" in p.stderr and "experiment.toml" not in p.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    p = run_cli("ingest", empty, check=False)
    assert p.returncode == 2 and "no experiment.toml" in p.stderr
