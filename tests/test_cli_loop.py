"""The everyday loop (issue 12): a CLI that starts at once, ``run`` that does what it says.

Real CLI processes on real experiment folders (small simulated runs).
"""

from __future__ import annotations

import subprocess
import sys

from conftest import run_cli, run_cli_inprocess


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
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "HEAVY []" in p.stdout, p.stdout[-2000:]
    for stage in ("ingest", "stamp", "trim", "calibrate", "apply", "localize", "score", "report", "run"):
        assert stage in p.stdout
    assert "--debug" in p.stdout


def test_the_command_never_imports_pandas(tmp_path):
    """pyarrow imports pandas (when installed, as in a dev install) on its first pa.array() only to
    test for pandas objects: 0.24 s of every stage's process. The command hides it (cli.app.entry);
    a stage that writes Parquet and MCAP still runs, and pandas is never loaded."""
    exp = tmp_path / "s"
    p = subprocess.run([sys.executable, "-X", "importtime", "-m", "uwbloc", "simulate", exp, "--seed", "3",
                        "--points", "30"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-2000:]
    p = subprocess.run([sys.executable, "-X", "importtime", "-m", "uwbloc", "ingest", exp, "-q"], capture_output=True,
                       text=True)
    assert p.returncode == 0, p.stderr[-2000:]
    assert (exp / "artifacts" / "ingest" / "ranges.parquet").exists()
    loaded = [ln for ln in p.stderr.splitlines() if ln.startswith("import time:") and ln.split("|")[-1].strip()
              .startswith("pandas") and int(ln.split("|")[1]) > 1000]
    assert not loaded, loaded
    # only the command's own process: main() called from Python leaves the import system alone
    from uwbloc.cli import app

    run_cli_inprocess("--help")
    assert app._NoPandas not in sys.meta_path
    assert app._NoPandas.find_spec("numpy") is None


def test_missing_folder_is_named_as_missing(tmp_path, cli_either):
    p = cli_either("ingest", tmp_path / "nope", check=False)
    assert p.returncode == 2
    assert "no such folder" in p.stderr and "experiment.toml" not in p.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    p = cli_either("ingest", empty, check=False)
    assert p.returncode == 2 and "no experiment.toml" in p.stderr


# --- uwbloc run --------------------------------------------------------------------------

import json  # noqa: E402
import os  # noqa: E402
import re  # noqa: E402
import shutil  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

FAST = '["ekf-normal", "rts"]'  # two quick estimators keep these runs short


@pytest.fixture(scope="module")
def sims(tmp_path_factory):
    """A calibration experiment and a localization experiment that references it (60 points)."""
    base = tmp_path_factory.mktemp("loop")
    run_cli("simulate", base / "cal", "--seed", "5", "--calibration")
    run_cli("simulate", base / "loc", "--seed", "1", "--points", "60", "--calibration-ref", "../cal")
    cfg = base / "loc" / "experiment.toml"
    cfg.write_text(re.sub(r"(?m)^algorithms = .*$", f"algorithms = {FAST}", cfg.read_text()))
    return base


def _fresh(sims: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "d"
    for name in ("cal", "loc"):
        shutil.copytree(sims / name, dst / name, ignore=shutil.ignore_patterns("artifacts"))
    return dst


def _stages_done(exp: Path) -> list[str]:
    a = exp / "artifacts"
    return sorted(p.parent.name for p in a.glob("*/summary.json")) if a.exists() else []


def test_run_brings_the_referenced_calibration_up_first(sims, tmp_path):
    d = _fresh(sims, tmp_path)
    p = run_cli("run", d / "loc")  # only the localization experiment is named
    assert "is needed by" in p.stdout and "up to calibrate" in p.stdout
    assert _stages_done(d / "cal") == ["calibrate", "ingest", "trim"]  # as far as loc needs, no report
    assert _stages_done(d / "loc") == ["apply", "ingest", "localize", "report", "score", "stamp", "trim"]
    apply_sum = json.loads((d / "loc" / "artifacts" / "apply" / "summary.json").read_text())
    assert apply_sum["calibration"] == "../cal"


def test_until_stops_after_the_stage_whether_or_not_it_ran(sims, tmp_path):
    d = _fresh(sims, tmp_path)
    run_cli("run", d, "--until", "score", "-q")
    # cal has no score stage: its report must not run either
    assert "report" not in _stages_done(d / "cal") and "report" not in _stages_done(d / "loc")
    assert "score" in _stages_done(d / "loc")
    p = run_cli("run", d, "--until", "score")  # all fresh now: still stops after score
    assert "score:" in p.stdout and "report:" not in p.stdout
    assert "report" not in _stages_done(d / "loc")


def test_unknown_stage_and_bad_config_stop_before_anything_runs(sims, tmp_path):
    d = _fresh(sims, tmp_path)
    p = run_cli("run", d / "loc", "--until", "localise", check=False)
    assert p.returncode == 2 and "no such stage" in p.stderr and "'localize'" in p.stderr
    cfg = d / "loc" / "experiment.toml"
    cfg.write_text(cfg.read_text() + "\n[score]\nwindowz = [[0.0, 10.0]]\n")
    p = run_cli("run", d / "loc", check=False)
    assert p.returncode == 2 and "score.windowz" in p.stderr
    assert _stages_done(d / "loc") == [] and _stages_done(d / "cal") == []  # nothing ran


def test_reference_to_a_folder_that_is_no_experiment(sims, tmp_path):
    d = _fresh(sims, tmp_path)
    cfg = d / "loc" / "experiment.toml"
    cfg.write_text(cfg.read_text().replace('calibration = "../cal"', 'calibration = "../nowhere"'))
    p = run_cli("run", d / "loc", check=False)
    assert p.returncode == 2 and "nowhere" in p.stderr and "not an experiment folder" in p.stderr
    assert _stages_done(d / "loc") == []


def test_set_on_run_overrides_a_stage_option(sims, tmp_path):
    d = _fresh(sims, tmp_path)
    run_cli("run", d / "loc", "--until", "localize", "--set", 'localize.algorithms=["rts"]', "-q")
    s = json.loads((d / "loc" / "artifacts" / "localize" / "summary.json").read_text())
    assert s["algorithms"] == ["rts"]
    p = run_cli("run", d / "loc", "--set", "algorithms=1", check=False)
    assert p.returncode == 2 and "SECTION.KEY" in p.stderr


def test_progress_on_a_terminal_and_none_when_piped(sims, tmp_path):
    d = _fresh(sims, tmp_path)
    p = run_cli("run", d / "loc", "--until", "trim")
    assert "\x1b[" not in p.stdout and "━" not in p.stdout  # piped: no progress bar, no escapes
    import pty

    d2 = _fresh(sims, tmp_path / "tty")
    master, slave = pty.openpty()  # stdout is a pseudo-terminal (no fork of this multi-threaded process)
    proc = subprocess.Popen([sys.executable, "-m", "uwbloc", "run", str(d2 / "loc"), "--until", "localize"],
                            stdin=subprocess.DEVNULL, stdout=slave, stderr=slave, env=dict(os.environ, COLUMNS="120"))
    os.close(slave)
    chunks = []
    while True:
        try:
            b = os.read(master, 65536)
        except OSError:  # EIO: the child closed the terminal
            break
        if not b:
            break
        chunks.append(b)
    os.close(master)
    rc = proc.wait()
    text = b"".join(chunks).decode("utf-8", "replace")
    assert rc == 0, text[-2000:]
    assert "localize: " in text and "━" in text  # the bar, naming the running stage
    p = run_cli("run", d2 / "loc", "--until", "localize", "-q")
    assert p.stdout == ""


# --- generated results, the README's routes -------------------------------------------------

from conftest import ROOT  # noqa: E402


def test_results_table_to_its_own_file(tmp_path):
    p = tmp_path / "data" / "real-x" / "artifacts" / "score"
    p.mkdir(parents=True)
    (p / "scores.json").write_text(json.dumps({"rts/T1": {"rmse_m": 0.123, "median_m": 0.1, "p95_m": 0.2,
                                                          "max_m": 0.3, "n": 7}}))
    out = tmp_path / "reports" / "results.md"
    run_cli("results-table", tmp_path / "data", "--out", out)
    text = out.read_text()
    assert text.startswith("# Results on the public recordings") and "| real-x | whole run | rts | 0.123 |" in text


def test_make_all_writes_no_tracked_file(tmp_path):
    """`make all`'s own recipe (printed by make -n, the stage rules left out) writes the
    index and the results table under REPORTS, never README.md; `make readme` is the
    explicit way to refresh the tracked copy (docs/results.md)."""
    stamps = {}
    for name in ("UWBLOC_STAMP", "IMPORT_STAMP", "CODE_STAMP", "RULES"):  # newer than everything: nothing remade
        f = tmp_path / name
        f.write_text("")
        stamps[name] = str(f)
    args = ["make", "-n", "-C", str(ROOT), "ALL_STAGES="] + [f"{k}={v}" for k, v in stamps.items()]
    p = subprocess.run(args + ["all", f"DATASETS={ROOT}"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "results-table" in p.stdout and "--out reports/results.md" in p.stdout
    assert "README" not in p.stdout and "--readme" not in p.stdout
    p = subprocess.run(args + ["readme", f"DATASETS={ROOT}"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "--readme docs/results.md" in p.stdout


def test_readme_has_one_csv_demo_route_and_it_gives_the_committed_config(tmp_path):
    import tomllib

    readme = (ROOT / "README.md").read_text()
    cmds = re.findall(r"(?m)^uwbloc import csv .*$", readme)
    assert len(cmds) == 1, cmds
    args = cmds[0].split("#")[0].split()[3:]
    assert args[0] == "examples/csv-demo" and "--set" not in args  # the mapping lives in import.toml
    run_cli("import", "csv", ROOT / args[0], tmp_path / "demo")
    mine = tomllib.loads((tmp_path / "demo" / "experiment.toml").read_text())
    committed = tomllib.loads((ROOT / "data" / "csv-demo" / "experiment.toml").read_text())
    for sec in ("apply", "anchors", "tags", "timing"):
        assert mine.get(sec) == committed.get(sec), sec  # same noise options, anchors, tags: one route, one result


def test_index_cards_clip_descriptions_at_a_word_boundary():
    from uwbloc.cli.commands.report_index import clip_words

    text = "simulated random walk (thesis 7.1): 1000 points every 0.5 s in a 150 m square, 4 corner anchors"
    assert clip_words(text, 200) == text
    c = clip_words(text, 40)
    assert len(c) <= 40 and c.endswith("…") and text.startswith(c[:-1])
    assert text[len(c) - 1] in " ,;:.-"  # the text goes on with a space or punctuation: not cut mid-word
    assert clip_words("x" * 100, 10) == "x" * 9 + "…"  # one long word: cut, marked


def test_loading_only_a_stages_modules_gives_the_same_fingerprint(sims):
    """A stage command imports its stage and the upstream ones only; the fingerprint (what
    decides freshness, for the CLI as for make) must be the one a full load gives."""
    code = ("import sys, json\nfrom uwbloc.config import load_experiment\n"
            "from uwbloc.pipeline import base\n"
            "if sys.argv[1] == 'all':\n    base.load_stages()\nelse:\n"
            "    from uwbloc.cli.app import load_stage_modules\n    load_stage_modules(sys.argv[2])\n"
            "exp = load_experiment(sys.argv[3])\nst = base.REGISTRY[sys.argv[2]]\n"
            "try:\n    fp = base.fingerprint(st, exp, base.stage_params(st, exp))[0]\n"
            "except Exception as e:\n    fp = type(e).__name__ + ': ' + str(e)\n"
            "print(json.dumps([fp, sorted(base.REGISTRY)]))\n")
    for stage in ("ingest", "trim", "apply", "localize", "report"):
        out = {}
        for mode in ("all", "some"):
            p = subprocess.run([sys.executable, "-c", code, mode, stage, str(sims / "loc")], capture_output=True,
                               text=True)
            assert p.returncode == 0, p.stderr
            out[mode] = json.loads(p.stdout.strip().splitlines()[-1])
        assert out["some"][0] == out["all"][0], (stage, out)
        if stage == "ingest":
            assert out["some"][1] == ["ingest"]  # nothing else imported for a fresh ingest


def test_a_stage_summary_prints_brackets_as_text_not_markup(capsys):
    """rich reads "[...]" as markup: a warning's "([apply] calibration)" printed as "( calibration)",
    and a summary cell (or a tag named "[b]x") could lose text or change style. Both are escaped."""
    from types import SimpleNamespace

    from uwbloc.cli import app
    from uwbloc.pipeline.base import load_stages

    load_stages()
    res = SimpleNamespace(summary={"algorithms": ["[bold]tag[/bold]", "[apply]"]}, skipped=False,
                          warnings=["T1: a calibration ([apply] calibration) or checked anchors remove the cause"])
    app.print_summary("localize", "exp", res)
    cap = capsys.readouterr()
    assert "([apply] calibration)" in cap.err
    assert "[bold]tag[/bold], [apply]" in cap.out
