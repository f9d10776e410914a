"""Fan-out (issue 13): 8 recordings through ``uwbloc run`` serially and on a 2-worker Dask
LocalCluster (``--engine local --workers 2``), wall time of each in the same run, and the
bytes of every artifact compared. Also the building-day generator's throughput and memory.

The recordings are single-tag building-days (``uwbloc simulate-building --tags 1``), each
run ingest -> stamp -> trim -> apply -> localize (ekf-separated) -> score. Both runs are
real CLI processes started the same way (so both pay the interpreter start-up; the cluster
run also pays starting the scheduler and two worker processes), on fresh copies of the same
folders, importing a frozen copy of the package; after one untimed warm-up run, serial and
cluster runs alternate ``REPEAT`` times and the best of each counts. Target: serial /
cluster >= 1.7 with identical bytes. On a 2-core machine the ratio is bounded by the cores
other processes leave free: the entry records the load average before and after.

Then the same recordings ``LONG_HOURS`` long, serial and cluster once each: the cluster's
start-up is fixed, so its share (and the ratio's shortfall) shrinks as the recordings grow.

Building-day generation: ``write_building`` for 100 tags at 10 Hz over ``GEN_MINUTES``
minutes, in a child process: sets per second and the peak RSS growth (``VmHWM`` after a reset
through ``/proc/self/clear_refs``) for two durations, whose ratio shows whether memory stays
flat as the day gets longer.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

N_RECORDINGS = 8
HOURS = 0.2             # 12 min, 7200 sets per recording at 10 Hz (a short experiment). At 3 min (1800
                        # sets, the size until 2026-12-22) the cluster's fixed start-up (~3 s: the
                        # scheduler, two worker processes importing the pipeline and loading the
                        # compiled kernels) is a quarter of the parallel run: 1.36x on an idle machine
REPEAT = 2
LONG_HOURS = 0.8        # the same 8 recordings 4x longer (48 min, 28 800 sets each), once each way: how the
                        # ratio grows as the cluster's fixed start-up weighs less (the stages halved on 12-24,
                        # so at 12 min the start-up is a larger share than before)
GEN_MINUTES = (2, 8)    # building-day generation: two durations, 100 tags


def _cli(*args, cwd: Path, pkg: Path | None = None) -> None:
    env = dict(os.environ, MPLBACKEND="Agg")
    if pkg is not None:
        env["PYTHONPATH"] = str(pkg)
    subprocess.run([sys.executable, "-m", "uwbloc", *map(str, args)], cwd=cwd, env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _frozen(d: Path) -> Path:
    """A copy of the package the timed runs import (PYTHONPATH, cwd outside the tree): the stage
    fingerprints hash uwbloc's source, so an edit in the tree between the serial and the
    cluster run would change every artifact's provenance."""
    pkg = d / "pkg"
    shutil.copytree(Path(__file__).resolve().parent.parent / "uwbloc", pkg / "uwbloc",
                    ignore=shutil.ignore_patterns("__pycache__"))
    return pkg


def _artifacts(folder: Path) -> dict[str, str]:
    """Every artifact's SHA-256 by path (read in blocks: a 10^6-set slice's artifacts held as bytes
    made this process, and the peaks of the processes it then started, gigabytes larger)."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and "artifacts" in p.parts and p.name != ".lock":
            with open(p, "rb") as f:
                out[p.relative_to(folder).as_posix()] = hashlib.file_digest(f, "sha256").hexdigest()
    return out


_GEN_CHILD = r"""
import json, sys, time
from uwbloc.io.building_experiment import BuildingOptions, write_building
def hwm():
    with open("/proc/self/status") as f:
        for ln in f:
            if ln.startswith("VmHWM:"):
                return int(ln.split()[1]) * 1024
def rss():
    with open("/proc/self/status") as f:
        for ln in f:
            if ln.startswith("VmRSS:"):
                return int(ln.split()[1]) * 1024
write_building(sys.argv[1] + "-warm", BuildingOptions(seed=1, tags=100, hours=1 / 60))   # imports, first block
try:
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
except OSError:
    pass
before = rss()
t0 = time.perf_counter()
c = write_building(sys.argv[1], BuildingOptions(seed=1, tags=100, hours=float(sys.argv[2]) / 60))
dt = time.perf_counter() - t0
print(json.dumps({"sets": c["sets"], "seconds": dt, "rss_growth": hwm() - before}))
"""


def _generation(d: Path) -> list[dict]:
    res = []
    for minutes in GEN_MINUTES:
        p = subprocess.run([sys.executable, "-c", _GEN_CHILD, str(d / f"gen{minutes}"), str(minutes)],
                           capture_output=True, text=True, check=True)
        res.append(json.loads(p.stdout.strip().splitlines()[-1]))
        shutil.rmtree(d / f"gen{minutes}", ignore_errors=True)
        shutil.rmtree(d / f"gen{minutes}-warm", ignore_errors=True)
    a, b = res
    return [
        {"name": "building-day generation (100 tags, 10 Hz)", "value": b["sets"] / b["seconds"], "unit": "sets/s",
         "target": "informational (86.4 M sets = one building-day)",
         "detail": {"runs": res, "day_estimate_s": 86_400_000 / (b["sets"] / b["seconds"])}},
        {"name": f"building-day generation peak RSS growth, {GEN_MINUTES[1]} vs {GEN_MINUTES[0]} min",
         "value": b["rss_growth"] / 2**20, "unit": "MiB", "baseline": a["rss_growth"] / 2**20,
         "ratio": a["rss_growth"] / b["rss_growth"] if b["rss_growth"] else None,
         "target": f"flat: the {GEN_MINUTES[1]}-min peak <= 1.25x the {GEN_MINUTES[0]}-min one",
         "met": b["rss_growth"] <= 1.25 * a["rss_growth"] + 8 * 2**20},
    ]


def _timed(pkg: Path, d: Path, src: Path, name: str, engine_args: list[str]) -> tuple[float, Path]:
    dst = d / name
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst)
    t0 = time.perf_counter()
    _cli("run", dst, "--until", "score", "-q", *engine_args, cwd=d, pkg=pkg)
    return time.perf_counter() - t0, dst


def run() -> list[dict]:
    with tempfile.TemporaryDirectory(prefix="uwbloc-bench-scale-") as tmp:
        d = Path(tmp)
        pkg = _frozen(d)
        src = d / "recordings"
        src.mkdir()
        for i in range(N_RECORDINGS):
            _cli("simulate-building", src / f"day{i}", "--seed", str(i + 1), "--tags", "1", "--hours", str(HOURS),
                 "-q", cwd=d, pkg=pkg)
        # warm-up (numba's on-disk cache, page cache) on a copy of one recording, not timed
        warm = d / "warm"
        warm.mkdir()
        shutil.copytree(src / "day0", warm / "day0")
        _cli("run", warm, "--until", "score", "-q", cwd=d, pkg=pkg)
        # alternate the two, REPEAT times each, best of each (the machine is shared: its load drifts)
        load0 = os.getloadavg()
        t_serial, t_cluster = [], []
        for r in range(REPEAT):
            t, serial = _timed(pkg, d, src, f"serial{r}", [])
            t_serial.append(t)
            t, cluster = _timed(pkg, d, src, f"cluster{r}", ["--engine", "local", "--workers", "2"])
            t_cluster.append(t)
        load1 = os.getloadavg()
        a, b = _artifacts(serial), _artifacts(cluster)
        same = sorted(a) == sorted(b) and all(a[k] == b[k] for k in a)
        ratio = min(t_serial) / min(t_cluster)
        out = [{"name": f"{N_RECORDINGS} recordings: serial vs 2-worker LocalCluster", "value": min(t_cluster),
                "unit": "s", "baseline": min(t_serial), "ratio": ratio, "target": ">= 1.7x, same bytes",
                "met": bool(ratio >= 1.7 and same),
                "detail": {"same_bytes": same, "files": len(a), "serial_s": t_serial, "cluster_s": t_cluster,
                           "loadavg_before": load0, "loadavg_after": load1, "cpus": os.cpu_count()}}]
        out += _longer(pkg, d)
        out += _generation(d)
        return out


def _longer(pkg: Path, d: Path) -> list[dict]:
    """The 8 recordings at ``LONG_HOURS``: serial then cluster, once each, bytes compared."""
    src = d / "long"
    src.mkdir()
    for i in range(N_RECORDINGS):
        _cli("simulate-building", src / f"day{i}", "--seed", str(i + 1), "--tags", "1", "--hours", str(LONG_HOURS),
             "-q", cwd=d, pkg=pkg)
    t_s, serial = _timed(pkg, d, src, "long-serial", [])
    t_c, cluster = _timed(pkg, d, src, "long-cluster", ["--engine", "local", "--workers", "2"])
    a, b = _artifacts(serial), _artifacts(cluster)
    same = sorted(a) == sorted(b) and all(a[k] == b[k] for k in a)
    return [{"name": f"{N_RECORDINGS} recordings of {LONG_HOURS * 60:.0f} min: serial vs 2-worker LocalCluster",
             "value": t_c, "unit": "s", "baseline": t_s, "ratio": t_s / t_c, "target": ">= 1.7x, same bytes",
             "met": bool(t_s / t_c >= 1.7 and same), "detail": {"same_bytes": same, "files": len(a),
                                                               "loadavg": os.getloadavg()}}]


if __name__ == "__main__":
    for e in run():
        print(json.dumps(e, default=str))
