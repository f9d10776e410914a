"""Self-tuning defaults on data the pipeline has not seen (issue 11): the default path of a new
user, through the CLI, with no flags: ``uwbloc simulate X --seed S --no-bias`` then ``uwbloc
run X --until score``, over 10 seeds no test or default was tuned on (1000-1009), and

- each estimator's RMSE against the Cramer-Rao bound of its own kind (``scores.json``:
  ``ratio``, ``pcrlb_kind``), pooled over the seeds as sqrt(sum MSE / sum bound MSE);
- the identified range sigma of every anchor against the simulated one (``localize``
  summary ``noise``), the worst relative error over 10 x 4 anchors;
- 10 % heavy-tailed NLOS (``--nlos-rate 0.1``, 5 seeds): the best robust filter and the
  best smoother against the *clean* run's bounds of the same seed;
- the Table 5.3 bias with the shipped 3-8 m calibration (``--calibration-ref`` to a copy of
  data/sim-calibration, 5 seeds): batch-selfcal against the smoothing bound;
- the same with a fresh calibration per seed (``uwbloc simulate C --calibration --seed S+500``,
  what a new user records): its own scale errors, extrapolated to the 150 m square, differ
  from the shipped one's, so one calibration's figure says little about the next;
- the Table 5.3 bias with no calibration at all (5 seeds, reported): batch-selfcal is the
  estimator that can remove it.

Two runs go at a time (the machine has 2 cores). Targets: the issue's "Done when".
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SEEDS = tuple(range(1000, 1010))


def _cli(*args) -> None:
    env = dict(os.environ, MPLBACKEND="Agg")
    p = subprocess.run([sys.executable, "-m", "uwbloc", *map(str, args), "-q"] if args[0] == "run" else
                       [sys.executable, "-m", "uwbloc", *map(str, args)], capture_output=True, text=True, env=env)
    if p.returncode != 0:
        raise RuntimeError(f"uwbloc {' '.join(map(str, args))}: exit {p.returncode}\n{p.stdout}\n{p.stderr}")


def _one(work: Path, seed: int, extra: tuple[str, ...] = (), tag: str = "", add: tuple[str, ...] = ()) -> dict:
    """``add``: estimators run besides the simulated experiment's default list."""
    exp = work / f"s{seed}{tag}"
    _cli("simulate", exp, "--seed", seed, *extra)
    sets = []
    if add:
        algs = tomllib.loads((exp / "experiment.toml").read_text())["localize"]["algorithms"] + list(add)
        sets = ["--set", "localize.algorithms=" + json.dumps(algs)]
    _cli("run", exp, "--until", "score", *sets)
    sc = json.loads((exp / "artifacts/score/scores.json").read_text())
    loc = json.loads((exp / "artifacts/localize/summary.json").read_text())
    sim = tomllib.loads((exp / "experiment.toml").read_text())["simulation"]
    return {"scores": sc, "noise": loc.get("noise", {}), "sim": sim}


def _fresh(work: Path, seed: int) -> dict:
    """A calibration of its own (seed + 500), then the biased experiment calibrated by it."""
    _cli("simulate", work / f"cal{seed}", "--calibration", "--seed", seed + 500)
    return _one(work, seed, ("--calibration-ref", f"../cal{seed}"), "f")


def _pool(runs: list[dict], key: str) -> float | None:
    """sqrt(sum n rmse^2 / sum n bound^2) of ``key`` over the runs (the bound-set figures)."""
    num = den = 0.0
    for r in runs:
        s = r["scores"].get(key)
        if not s or s.get("pcrlb_rmse_m") is None:
            return None
        n = s["n_bound"]
        num += n * s["rmse_bound_sets_m"] ** 2
        den += n * s["pcrlb_rmse_m"] ** 2
    return (num / den) ** 0.5


def _against(runs: list[dict], clean: list[dict], key: str, bound_of: str) -> float:
    """Pooled RMSE of ``key`` in ``runs`` over the clean runs' bound of ``bound_of``."""
    num = den = 0.0
    for r, c in zip(runs, clean):
        s, b = r["scores"][key], c["scores"][bound_of]
        num += s["n"] * s["rmse_m"] ** 2
        den += s["n"] * b["pcrlb_rmse_m"] ** 2
    return (num / den) ** 0.5


def run() -> list[dict]:
    work = Path(tempfile.mkdtemp(prefix="uwbloc-selftune-"))
    try:
        shutil.copytree(ROOT / "data" / "sim-calibration", work / "sim-calibration",
                        ignore=shutil.ignore_patterns("artifacts"))
        with ThreadPoolExecutor(2) as ex:
            clean = list(ex.map(lambda s: _one(work, s, ("--no-bias",)), SEEDS))
            nlos = list(ex.map(lambda s: _one(work, s, ("--no-bias", "--nlos-rate", "0.1"), "n"), SEEDS[:5]))
            biased = list(ex.map(lambda s: _one(work, s, ("--calibration-ref", "../sim-calibration"), "b"),
                                 SEEDS[:5]))
            fresh = list(ex.map(lambda s: _fresh(work, s), SEEDS[:5]))
            uncal = list(ex.map(lambda s: _one(work, s, (), "u"), SEEDS[:5]))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    out = []
    for key, target in (("ekf-separated/T1", 1.05), ("rts/T1", 1.05), ("batch/T1", 1.05),
                        ("batch-selfcal/T1", 1.10), ("ekf-robust/T1", None), ("ekf-normal/T1", None)):
        v = _pool(clean, key)
        kind = clean[0]["scores"][key].get("pcrlb_kind")
        out.append({"name": f"default path, 10 seeds: {key[:-3]} / {kind} bound", "value": v, "unit": "x",
                    "target": f"<= {target}" if target else "(reported)",
                    "met": None if target is None or v is None else v <= target})
    worst = 0.0
    for r in clean:
        for a, e in r["noise"]["T1"]["anchors"].items():
            worst = max(worst, abs(e["sigma_m"] / r["sim"]["sigma_m"][a] - 1.0))
    out.append({"name": "identified sigma, worst of 10 seeds x 4 anchors", "value": 100 * worst, "unit": "% off",
                "target": "<= 10 %", "met": worst <= 0.10})
    # the best robust filter: the default list's (ekf-robust, normal form) or the separated one
    rob_n = _against(nlos, clean[:5], "ekf-robust/T1", "ekf-separated/T1")
    rob_s = _against(nlos, clean[:5], "ekf-separated-robust/T1", "ekf-separated/T1")
    rob = min(rob_n, rob_s)
    out.append({"name": "10 % NLOS: ekf-robust / clean filter bound", "value": rob_n, "unit": "x",
                "target": "(reported)", "met": None})
    out.append({"name": "10 % NLOS: ekf-separated-robust / clean filter bound", "value": rob_s, "unit": "x",
                "target": "(reported)", "met": None})
    sm = min(_against(nlos, clean[:5], k, "rts/T1") for k in ("rts/T1", "batch/T1", "batch-selfcal/T1"))
    out.append({"name": "10 % NLOS: best robust filter / clean filter bound", "value": rob, "unit": "x",
                "target": "<= 1.5", "met": rob <= 1.5})
    out.append({"name": "10 % NLOS: best smoother / clean smoothing bound", "value": sm, "unit": "x",
                "target": "<= 1.5", "met": sm <= 1.5})
    v = _pool(biased, "batch-selfcal/T1")
    out.append({"name": "Table 5.3 bias + 3-8 m calibration: batch-selfcal / smoothing bound", "value": v, "unit": "x",
                "target": "<= 1.10", "met": v is not None and v <= 1.10})
    v = _pool(fresh, "batch-selfcal/T1")
    out.append({"name": "Table 5.3 bias + a fresh 3-8 m calibration per seed: batch-selfcal / smoothing bound",
                "value": v, "unit": "x", "target": "<= 1.10", "met": v is not None and v <= 1.10})
    for key in ("rts/T1", "ekf-separated/T1"):
        out.append({"name": f"Table 5.3 bias + a fresh calibration: {key[:-3]} / its bound", "value": _pool(fresh, key),
                    "unit": "x", "target": "(reported)", "met": None})
    out.append({"name": "Table 5.3 bias, no calibration: batch-selfcal / smoothing bound",
                "value": _pool(uncal, "batch-selfcal/T1"), "unit": "x", "target": "(reported)", "met": None})
    for key in ("rts/T1", "ekf-separated/T1"):   # on the stage's self-calibrated ranges ([localize] self_calibrate)
        out.append({"name": f"Table 5.3 bias, no calibration: {key[:-3]} / its bound", "value": _pool(uncal, key),
                    "unit": "x", "target": "(reported)", "met": None})
    return out
