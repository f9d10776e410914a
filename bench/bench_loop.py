"""The everyday loop (issue 12): CLI start-up, fresh re-runs, ``uwbloc run``, the report.

Every command is a real process (``python -m uwbloc``) on a frozen copy of the package
(PYTHONPATH, ahead of the editable install: a tree edited meanwhile would change the code
hash every stage fingerprints and so make nothing fresh), on fresh copies of ``data/`` in
``bench/work/loop``. Baselines in the same run: ``python -c "import numpy"`` for start-up.

- ``uwbloc --help``: target <= 0.3 s and <= 3x the numpy import (best of 5);
- a fresh stage re-run (nothing to do): ``uwbloc ingest`` and ``uwbloc report``, target <= 0.5 s;
- ``uwbloc run`` on fresh copies of sim-calibration + sim-default, report included: <= 10 s;
- the report stage alone on sim-default (``--force``, best of 3): <= 3 s;
- with ``BENCH_MAKE_ALL=1``: ``make all`` over a copy of data/ (and the public recordings
  when ../shared/datasets is there) from clean, <= 3 min, then again with nothing stale, <= 2 s.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
WORK = ROOT / "bench" / "work" / "loop"


def _env(code: Path) -> dict:
    return dict(os.environ, PYTHONPATH=str(code), MPLBACKEND="Agg")


def _wall(cmd: list[str], env: dict, cwd: Path = ROOT) -> float:
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed:\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}")
    return dt


def _best(cmd, env, repeat=5) -> float:
    return min(_wall(cmd, env) for _ in range(repeat))


def _fresh_copy(dst: Path) -> Path:
    if dst.exists():
        shutil.rmtree(dst)
    for name in ("sim-calibration", "sim-default"):
        shutil.copytree(ROOT / "data" / name, dst / name, ignore=shutil.ignore_patterns("artifacts"))
    return dst


def run() -> list[dict]:
    if WORK.exists():
        shutil.rmtree(WORK)
    code = WORK / "code"
    shutil.copytree(ROOT / "uwbloc", code / "uwbloc", ignore=shutil.ignore_patterns("__pycache__"))
    env = _env(code)
    py = sys.executable
    uw = [py, "-m", "uwbloc"]
    _wall(uw + ["--help"], env)  # compile the byte code once
    out = []

    numpy_s = _best([py, "-c", "import numpy"], env)
    help_s = _best(uw + ["--help"], env)
    out.append({"name": "uwbloc --help", "value": help_s, "unit": "s", "baseline": numpy_s,
                "ratio": numpy_s / help_s, "target": "<= 0.3 s and <= 3x import numpy",
                "met": help_s <= 0.3 and help_s <= 3 * numpy_s})

    data = _fresh_copy(WORK / "run")
    run_s = _wall(uw + ["run", "-q", str(data / "sim-calibration"), str(data / "sim-default")], env)
    out.append({"name": "uwbloc run sim-calibration + sim-default (fresh copies, report included)", "value": run_s,
                "unit": "s", "target": "<= 10 s", "met": run_s <= 10.0})

    exp = data / "sim-default"
    for stage in ("ingest", "report"):
        s = _best(uw + [stage, "-q", str(exp)], env)
        out.append({"name": f"fresh re-run, nothing to do: uwbloc {stage} sim-default", "value": s, "unit": "s",
                    "baseline": numpy_s, "target": "<= 0.5 s", "met": s <= 0.5})
    noop = _best(uw + ["run", "-q", str(data / "sim-calibration"), str(exp)], env, repeat=3)
    out.append({"name": "fresh run, nothing to do: uwbloc run sim-calibration sim-default (11 stages)", "value": noop,
                "unit": "s", "baseline": numpy_s, "target": "(issue: 7.4 s before)", "met": None})
    rep = _best(uw + ["report", "-q", "--force", str(exp)], env, repeat=3)
    n_alg = len(__import__("tomllib").loads((exp / "experiment.toml").read_text())["localize"]["algorithms"])
    out.append({"name": f"report stage alone, sim-default ({n_alg} estimators, PNG)", "value": rep, "unit": "s",
                "target": "<= 3 s", "met": rep <= 3.0})

    if os.environ.get("BENCH_MAKE_ALL") == "1":
        d = WORK / "all"
        shutil.copytree(ROOT / "data", d / "data", ignore=shutil.ignore_patterns("artifacts", ".rules.mk", "*.stamp",
                                                                                 "real-*"))
        shutil.copytree(ROOT / "examples", d / "examples")   # csv-demo reads ../../examples/csv-demo/*.csv
        mk = ["make", "-C", str(ROOT), "-j2", "all", f"DATA={d / 'data'}", f"RULES={d / 'rules.mk'}",
              f"IMPORT_STAMP={d / 'imported.stamp'}", f"CODE_STAMP={d / 'code.stamp'}", f"REPORTS={d / 'reports'}"]
        full = _wall(mk, env)
        again = _best(mk, env, repeat=3)
        out.append({"name": "make -j2 all over data/ (+ public recordings) from clean", "value": full, "unit": "s",
                    "target": "<= 180 s", "met": full <= 180.0})
        out.append({"name": "make -j2 all, nothing stale", "value": again, "unit": "s", "target": "<= 2 s",
                    "met": again <= 2.0})
    return out
