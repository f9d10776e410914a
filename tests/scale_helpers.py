"""Helpers for the scale tests (issue 13): a frozen copy of the package, simulated folders,
the CLI run from that copy, artifact snapshots.

The package is copied before a test's runs because a stage's fingerprint includes the hash
of uwbloc's own source (base.code_hash): in a working tree that others edit while the test
runs, a saved file between two runs would make every stage stale and the comparison
meaningless. With the copy on PYTHONPATH (and the run's cwd outside the tree) every process
of the test, Dask workers included, runs the same source.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def frozen_package(tmp: Path) -> Path:
    dst = tmp / "pkg"
    if not dst.exists():
        shutil.copytree(ROOT / "uwbloc", dst / "uwbloc", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    return dst


def env_for(pkg: Path) -> dict:
    return dict(os.environ, PYTHONPATH=str(pkg), MPLBACKEND="Agg", COLUMNS="400")


def uwbloc_cmd(*args) -> list[str]:
    return [sys.executable, "-m", "uwbloc", *map(str, args)]


def run(pkg: Path, *args, cwd: Path, check: bool = True) -> subprocess.CompletedProcess:
    p = subprocess.run(uwbloc_cmd(*args), capture_output=True, text=True, cwd=cwd, env=env_for(pkg))
    if check and p.returncode != 0:
        raise AssertionError(f"uwbloc {' '.join(map(str, args))} exited {p.returncode}\n{p.stdout}\n{p.stderr}")
    return p


def make_recordings(folder: Path, n: int, minutes: float = 0.6, calibration: bool = True) -> list[Path]:
    """A calibration experiment ``cal`` (``uwbloc simulate --calibration``, optional) and ``n``
    single-tag building-days ``e<i>`` (``uwbloc simulate-building --tags 1``: ekf-separated),
    written in this process; the even ones use ``cal`` (``[apply] calibration``), so they
    depend on it."""
    from uwbloc.io.building_experiment import BuildingOptions, write_building

    folder.mkdir(parents=True, exist_ok=True)
    out = []
    if calibration:
        from uwbloc.io.sim_experiment import SimOptions, write_experiment

        write_experiment(folder / "cal", SimOptions(seed=100, calibration=True))
        out.append(folder / "cal")
    for i in range(n):
        e = folder / f"e{i}"
        write_building(e, BuildingOptions(seed=i + 1, tags=1, hours=minutes / 60.0))
        if calibration and i % 2 == 0:
            cfg = e / "experiment.toml"
            cfg.write_text(cfg.read_text() + '\n[apply]\ncalibration = "../cal"\nfallback_node = "0x1"\n')
        out.append(e)
    return out


def artifact_bytes(folder: Path) -> dict[str, bytes]:
    """Every artifact file's bytes, except ``artifacts/.lock`` (the runner's flock file: it holds the
    pid of the last process that took the lock, run-time state rather than an output)."""
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*"))
            if p.is_file() and "artifacts" in p.relative_to(folder).parts and p.name != ".lock"}


def kill_when(pkg: Path, args: list, cwd: Path, reached, delay_s: float, poll_s: float = 0.02) -> bool:
    """Start ``uwbloc *args`` in a session of its own; SIGKILL its whole process group once
    ``reached()`` holds, plus ``delay_s``. True if it was killed (False: it finished first, and
    successfully)."""
    p = subprocess.Popen(uwbloc_cmd(*args), cwd=cwd, env=env_for(pkg), stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, start_new_session=True)
    try:
        while p.poll() is None and not reached():
            time.sleep(poll_s)
        if p.poll() is None:
            time.sleep(delay_s)
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
            return True
        assert p.returncode == 0, p.stderr.read().decode()
        return False
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        p.stderr.close()
