"""A building-day's growth (issue 13): 100 tags at 10 Hz through ``uwbloc run X --until score``
(ingest -> stamp -> trim -> apply -> localize (ekf-separated) -> score) at several sizes, in
the same run: wall time and the peak RSS of the ``uwbloc`` process (``wait4``'s
``ru_maxrss``) per size, and the growth exponents between the smallest and the largest
size (time: target <= 1.05 from 1e5 to 1e7 sets, judged only when the sizes span that range;
memory: target flat and <= 2 GB). Then the largest
size again on a 2-worker LocalCluster (``--engine local --workers 2``: the folder's tags are
tasks of their own), against the serial run, with the bytes of every artifact compared.

Then one tag's growth, which the 100-tag sizes hide until 1e7 (there a tag has 10^5 sets):
``uwbloc localize`` of a single-tag day of ``TAG_SETS`` sets, its time less a run with nothing
to do (the process start-up), and the exponent between the two. A loop that indexed a whole
array once per set made localize quadratic in a tag's length (one tag's 10^5 sets 17.4 s
instead of 6.3 s) and showed only in a 10^7-set run; this entry shows it in a minute.

The sizes are ``SETS``; ``UWBLOC_BENCH_BUILDING_SETS=10000,100000,1000000`` sets others (10^6
sets take about 3 min here). Every run is a real CLI process importing a frozen
copy of the package, on a fresh copy of the generated folder, after one untimed warm-up.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.bench_scale import _artifacts, _frozen

SETS = (10_000, 100_000)
TAG_SETS = (10_000, 100_000)   # one tag's sets (17 min and 2.8 h at 10 Hz)
TAGS, RATE_HZ = 100, 10
DAY_SETS = TAGS * RATE_HZ * 86_400


def _sizes() -> tuple[int, ...]:
    env = os.environ.get("UWBLOC_BENCH_BUILDING_SETS")
    return tuple(int(x) for x in env.split(",")) if env else SETS


def _env(pkg: Path) -> dict:
    return dict(os.environ, MPLBACKEND="Agg", PYTHONPATH=str(pkg))


# A child's ru_maxrss (wait4) counts the address space it was spawned from: Linux carries the
# parent's resident size over the fork/exec into the child's high-water mark (a 1.5 GB parent
# gives `python -c pass` a peak of 1514 MB). This harness grows (it reads artifacts), and a
# stop-28 run reported 2769 MiB for a one-tag localize of 0.6 GB. So each uwbloc process is
# started by a small launcher process (~10 MB) and its peak is the launcher's wait4 of it.
_LAUNCH = ("import os, subprocess, sys\n"
           "p = subprocess.Popen(sys.argv[1:], stdout=subprocess.DEVNULL)\n"
           "_, status, ru = os.wait4(p.pid, 0)\n"
           "print(ru.ru_maxrss * 1024)\n"
           "sys.exit(os.waitstatus_to_exitcode(status))\n")


def _timed(pkg: Path, folder: Path, *args: str) -> tuple[float, int]:
    """(wall seconds, peak RSS bytes) of one ``uwbloc`` process (through ``_LAUNCH``)."""
    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-c", _LAUNCH, sys.executable, "-m", "uwbloc", *args], cwd=folder.parent,
                         env=_env(pkg), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out, err = p.communicate()
    dt = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"uwbloc {' '.join(args)} exited {p.returncode}: {err.decode()[-2000:]}")
    return dt, int(out.decode().split()[-1])


def _fresh(src: Path, dst: Path) -> Path:
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("artifacts"))
    return dst


def run() -> list[dict]:
    sizes = _sizes()
    with tempfile.TemporaryDirectory(prefix="uwbloc-bench-building-") as tmp:
        d = Path(tmp)
        pkg = _frozen(d)
        runs = []
        for i, n in enumerate(sizes):
            src = d / f"gen{n}"
            _timed(pkg, src, "simulate-building", str(src), "--seed", str(31 + i), "--tags", str(TAGS),
                   "--hours", repr(n / (TAGS * RATE_HZ * 3600.0)), "-q")
            if i == 0:   # warm-up: numba's on-disk cache, the page cache
                _timed(pkg, d / "warm", "run", str(_fresh(src, d / "warm")), "--until", "score", "-q")
            t, rss = _timed(pkg, d / f"run{n}", "run", str(_fresh(src, d / f"run{n}")), "--until", "score", "-q")
            runs.append({"sets": n, "seconds": t, "peak_rss_bytes": rss})
        a, b = runs[0], runs[-1]
        grow = math.log(b["sets"] / a["sets"])
        t_exp = math.log(b["seconds"] / a["seconds"]) / grow if grow else float("nan")
        m_exp = math.log(b["peak_rss_bytes"] / a["peak_rss_bytes"]) / grow if grow else float("nan")
        judged = a["sets"] <= 100_000 and b["sets"] >= 10_000_000   # the target's range (below it, fixed costs weigh)
        day_s = b["seconds"] * (DAY_SETS / b["sets"]) ** max(t_exp, 1.0)
        n = b["sets"]
        cl = _fresh(d / f"gen{n}", d / f"cluster{n}")
        t_cl, rss_cl = _timed(pkg, cl, "run", str(cl), "--until", "score", "-q", "--engine", "local", "--workers", "2")
        x, y = _artifacts(d / f"run{n}"), _artifacts(cl)
        same = sorted(x) == sorted(y) and all(x[k] == y[k] for k in x)
        out = [{"name": f"building-day slice, {r['sets']} sets (100 tags, 10 Hz): run --until score", "value": r["seconds"],
                "unit": "s", "target": "informational", "detail": {"peak_rss_GB": r["peak_rss_bytes"] / 1e9}}
               for r in runs]
        out += [
            {"name": f"building-day time growth exponent, {a['sets']} -> {b['sets']} sets", "value": t_exp, "unit": "",
             "target": "<= 1.05 (from 1e5 to 1e7 sets)", "met": bool(t_exp <= 1.05) if judged else None,
             "detail": {"runs": runs, "day_estimate_s": day_s, "day_target_s": 900}},
            {"name": f"building-day peak memory growth exponent, {a['sets']} -> {b['sets']} sets", "value": m_exp,
             "unit": "", "target": "flat (<= 0.1) and <= 2 GB", "met": bool(m_exp <= 0.1 and b["peak_rss_bytes"] <= 2e9),
             "detail": {"peak_rss_GB": [r["peak_rss_bytes"] / 1e9 for r in runs]}},
            {"name": f"building-day slice, {n} sets: serial vs 2-worker LocalCluster (tags as tasks)", "value": t_cl,
             "unit": "s", "baseline": b["seconds"], "ratio": b["seconds"] / t_cl, "target": "informational, same bytes",
             "met": same, "detail": {"same_bytes": same, "files": len(x), "cluster_peak_rss_GB": rss_cl / 1e9,
                                     "loadavg": os.getloadavg(), "cpus": os.cpu_count()}},
        ]
        out.append(_one_tag(pkg, d))
        return out


def _one_tag(pkg: Path, d: Path) -> dict:
    """One tag's localize at ``TAG_SETS`` sets: seconds above the start-up, and their exponent;
    the peak RSS of each (informational: the tag's input is held whole, its estimators run in
    time chunks)."""
    secs, peaks = [], []
    for i, n in enumerate(TAG_SETS):
        src = d / f"tag{n}"
        _timed(pkg, src, "simulate-building", str(src), "--seed", str(41 + i), "--tags", "1",
               "--hours", repr(n / (RATE_HZ * 3600.0)), "-q")
        _timed(pkg, src, "run", str(src), "--until", "localize", "-q")      # inputs, and the warm-up
        t, peak = _timed(pkg, src, "localize", str(src), "--force", "-q")
        t0, _ = _timed(pkg, src, "localize", str(src), "-q")                # fresh: start-up only
        secs.append(max(t - t0, 1e-3))
        peaks.append(round(peak / 2**20, 1))
    exp = math.log(secs[1] / secs[0]) / math.log(TAG_SETS[1] / TAG_SETS[0])
    return {"name": f"one tag's localize growth exponent, {TAG_SETS[0]} -> {TAG_SETS[1]} sets", "value": exp,
            "unit": "", "target": "<= 1.05 (linear in a tag's length)", "met": bool(exp <= 1.05),
            "detail": {"seconds_above_start_up": secs, "peak_rss_mib": peaks}}


if __name__ == "__main__":
    import json

    for e in run():
        print(json.dumps(e, default=str))
