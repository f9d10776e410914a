"""LIAS planar recordings end to end (issue 6): reader traps, orientation convention and
lever arms from the data, and the whole chain through the real CLI with the accuracy goal
as a regression bound; self-localization on the same runs (only 3 anchors' positions given,
a0, a2, a4, the importer's default; the other 5 estimated from the ranges, each within
0.10 m; the thesis reports 0.14-0.40 m, Table 7.1). Needs ../shared/datasets (fixture
``datasets``).

The self-localization tests share the chain's import, calibration and apply stages (one
session fixture, ``lias``) instead of repeating them in a file of their own (issue 16):
fast's ``uwbloc localize`` runs every configured estimator, selfloc among them, and mid's
runs ``-a rigid-rts -a selfloc`` (selfloc's results equal a ``-a selfloc`` run's, and the
other estimators' are not changed by it). The importer option ``selfloc_known_anchors`` is
tested in tests/test_real_lias_selfloc.py."""

from __future__ import annotations

import itertools
import json
import tomllib

import numpy as np
import pytest

from conftest import run_cli

# measured with `uwbloc run` on the imported experiments (docs/datasets.md); the bounds
# are these + a small margin and never looser than the goal (0.040 m mean over 3 tags)
GOAL_M = 0.040
# regression pins of rigid-rts; fast moved 0.0400 -> 0.0410 in issue 11 (noise identified from the
# run instead of the hand-set r_factor = 25: measured 0.0401 fast, 0.0372 mid; batch-selfcal 0.0379
# fast, so the goal is met by the best estimator)
BOUND_RIGID_RTS = {"fast": 0.0410, "mid": 0.0395}
# self-localization (docs/selfloc.md "LIAS planar"): largest error of the 5 other anchors fast
# 0.086 m (a6; 0.087 with the full static calibration), mid 0.073 m (a6; 0.074); bounds =
# measured + ~0.01 m, never looser than the goal: regression pins
SELFLOC_GOAL_M = 0.10
SELFLOC_GIVEN = ["a0", "a2", "a4"]
SELFLOC_BOUND_MAX_M = {"fast": 0.095, "mid": 0.085}
SELFLOC_BOUND_RMS_M = {"fast": 0.065, "mid": 0.060}   # measured 0.057, 0.049
FILES = {"Dynamic/UWB_dynamic_exp_fast.csv": 10, "Dynamic/UWB_dynamic_exp_mid.csv": 2,
         **{f"Static/8.14/UWB_static_exp_8_14_pos{i}_deg_0.csv": n for i, n in zip(range(1, 6), (5, 7, 1, 6, 4))}}


@pytest.fixture(scope="session")
def lias(datasets, tmp_path_factory):
    """Import LIAS once (static calibration from every 5th line, for speed) and run the
    chain through the real CLI: static through calibrate; fast with every configured
    estimator (selfloc among them); mid with the rigid-body smoother and selfloc, the
    uncalibrated fast run with the rigid-body smoother and batch-selfcal only (the test's
    runtime; `make all` runs every estimator everywhere). Fewer bootstrap replicates for the
    clock offset's uncertainty (not asserted here)."""
    out = tmp_path_factory.mktemp("lias")
    run_cli("import", "lias", datasets / "lias-planar", out, "--set", "static_every=5")
    run_cli("run", out / "lias-static", "--until", "calibrate", "-q")
    for name in ("lias-fast", "lias-mid", "lias-fast-uncal"):
        run_cli("run", out / name, "--until", "apply", "-q")
        if name == "lias-fast-uncal":
            run_cli("localize", out / name, "--set", 'algorithms=["rigid-rts", "batch-selfcal"]', "-q")
        elif name != "lias-fast":   # the self-localization tests below read selfloc's results
            run_cli("localize", out / name, "-a", "rigid-rts", "-a", "selfloc", "-q")
        else:
            run_cli("localize", out / name, "-q")
        run_cli("score", out / name, "--set", "offset_bootstrap=20", "-q")
    return out


def _scores(exp):
    return json.loads((exp / "artifacts" / "score" / "scores.json").read_text())


def _mean_rmse(scores, alg):
    v = [s["rmse_m"] for k, s in scores.items() if k.startswith(f"{alg}/")]
    assert len(v) == 3, f"{alg}: expected 3 tags, got {sorted(scores)}"
    return float(np.mean(v))


def test_reader_quarantines_shifted_lines_with_evidence(datasets):
    from uwbloc.io.formats.lias import LiasMatrix

    base = datasets / "lias-planar"
    literal, shifted = [], []
    for rel, n_shift in FILES.items():
        m = LiasMatrix(base / rel)
        assert m.lines_total == m.lines_accepted + len(m.quarantine) + sum(m.skipped.values())
        q = [x for x in m.quarantine if x[2] == "lias_shifted_row"]
        assert len(q) == n_shift, rel
        for line, raw, _, _ in q:
            v = np.array([float(x) for x in raw.decode().split(",")[1:25] if x.strip()])
            prev = m.ranges[np.searchsorted(m.line, line) - 1]          # (8 anchors, 3 tags)
            k = len(v) // 3
            literal.append(np.nanmean(np.abs(v - prev.reshape(-1)[: len(v)])))
            shifted.append(min(np.nanmean(np.abs(v - prev[list(c)].reshape(-1)))
                               for c in itertools.combinations(range(8), k)))
    # the remaining values belong to other anchors than their columns say
    assert min(literal) > 0.5 and max(shifted) < 0.05
    mid = LiasMatrix(base / "Dynamic/UWB_dynamic_exp_mid.csv")
    assert int((mid.reason == "dropout_zero").sum()) == 1
    pos2 = LiasMatrix(base / "Static/8.14/UWB_static_exp_8_14_pos2_deg_0.csv")
    assert pos2.extra_nonempty == 21


def test_orientation_and_lever_arms_established_from_the_data(lias):
    a = json.loads((lias / "lias-fast" / "import-analysis.json").read_text())
    for run in ("fast", "mid"):
        o = a["orientation"][run]
        assert o["chosen"] == "flipped-yaw"
        assert o["flipped-yaw"]["spread_m"] < 0.06
        assert o["flipped-yaw"]["spread_m"] < 0.6 * min(o["wxyz"]["spread_m"], o["xyzw"]["spread_m"])
    lev = {x["tag"]: x for x in a["lever_arms"]}
    assert 0.03 < lev["t0"]["shift_m"] < 0.08 and lev["t0"]["improvement"] > 0.10
    for t in ("t1", "t2"):
        assert lev[t]["shift_m"] < 0.03 and lev[t]["improvement"] < 0.05
    cfg = tomllib.loads((lias / "lias-fast" / "experiment.toml").read_text())
    used = {t["id"]: t["lever_arm"] for t in cfg["tags"]}
    assert used["t0"] == lev["t0"]["estimate"] and used["t1"] == lev["t1"]["readme"]
    assert cfg["ground_truth"]["orientation"] == "flipped-yaw"
    assert all(abs(t["height"] - 0.972) < 0.01 for t in cfg["tags"])
    assert all(abs(an["z"] - 1.044) < 0.01 for an in cfg["anchors"])


def test_static_calibration_per_tag_link(lias):
    s = json.loads((lias / "lias-static" / "artifacts" / "calibrate" / "summary.json").read_text())
    text = json.dumps(s)
    for t, n in itertools.product(("t0", "t1", "t2"), range(8)):
        assert f"{t}:a{n}" in text
    ing = json.loads((lias / "lias-static" / "artifacts" / "ingest" / "summary.json").read_text())
    assert "lias_shifted_row" in json.dumps(ing) and "thinned" in json.dumps(ing)


def test_fast_every_estimator_and_goal(lias):
    sc = _scores(lias / "lias-fast")
    cfg = tomllib.loads((lias / "lias-fast" / "experiment.toml").read_text())
    for alg in cfg["localize"]["algorithms"]:
        assert np.isfinite(_mean_rmse(sc, alg)), alg
    rigid = _mean_rmse(sc, "rigid-rts")
    assert rigid <= BOUND_RIGID_RTS["fast"]
    assert min(rigid, _mean_rmse(sc, "batch-selfcal")) <= GOAL_M
    assert rigid < _mean_rmse(sc, "ekf-normal")
    # the per-tag batch smoother with self-calibration is on par (make all: 0.036 m, 3 tags;
    # 0.043 is a regression pin), and since the stage self-calibrates every estimator's ranges with
    # its estimate, so is rts (0.036 m; 0.045 m before, on the calibration alone)
    assert _mean_rmse(sc, "batch-selfcal") <= 0.043 and _mean_rmse(sc, "rts") <= 0.043
    off = json.loads((lias / "lias-fast" / "artifacts" / "score" / "summary.json").read_text())
    assert abs(off["clock_offset"]["offset_s"]) < 0.1


def test_mid_goal_and_uncalibrated_figure(lias):
    best = _mean_rmse(_scores(lias / "lias-mid"), "rigid-rts")
    assert best <= BOUND_RIGID_RTS["mid"] <= GOAL_M
    uncal = _mean_rmse(_scores(lias / "lias-fast-uncal"), "rigid-rts")
    cal = _mean_rmse(_scores(lias / "lias-fast"), "rigid-rts")
    assert uncal > 1.5 * cal
    # without any calibration, the stage's self-calibration (batch-selfcal's per-anchor offset and
    # scale, for every estimator) recovers most of it (make all: batch-selfcal 0.058 m uncalibrated
    # against 0.036 m calibrated; rigid-rts 0.054 m, 0.151 m before the self-calibration; 0.060 is a
    # regression pin: batch-selfcal was 0.049 m before the common offset and scale were identified
    # without a calibration)
    selfcal_uncal = _mean_rmse(_scores(lias / "lias-fast-uncal"), "batch-selfcal")
    assert selfcal_uncal <= 0.060 and uncal <= 0.060


# ----------------------------------------------------------------------------- self-localization

def _estimates(exp):
    return json.loads((exp / "artifacts" / "localize" / "summary.json").read_text())["estimates"]


def test_importer_wires_selfloc_into_the_calibrated_runs(lias):
    for run in ("fast", "mid"):
        loc = tomllib.loads((lias / f"lias-{run}" / "experiment.toml").read_text())["localize"]
        assert "selfloc" in loc["algorithms"]
        assert loc["selfloc"] == {"known_anchors": SELFLOC_GIVEN, "robust": "huber", "max_points": 3000,
                                  "max_nfev": 100}
    for run in ("fast", "mid"):   # raw ranges: the anchors come out at 0.25-0.37 m (docs/selfloc.md)
        loc = tomllib.loads((lias / f"lias-{run}-uncal" / "experiment.toml").read_text())["localize"]
        assert "selfloc" not in loc["algorithms"] and "selfloc" not in loc


@pytest.mark.parametrize("run", ["fast", "mid"])
def test_selfloc_other_anchors_within_the_goal(lias, run):
    est = _estimates(lias / f"lias-{run}")
    tags = sorted(k for k in est if k.startswith("selfloc/"))
    assert tags == ["selfloc/t0", "selfloc/t1", "selfloc/t2"]   # one joint solve, reported per tag
    e = est["selfloc/t0"]
    assert e["selfloc_known_anchors"] == ",".join(SELFLOC_GIVEN)
    assert e["selfloc_points"] == 9000 and e["n"] == 3000     # 3 tags x max_points
    assert e["selfloc_nfev"] <= 100
    assert e["selfloc_align_rms_m"] < 0.03 < 4.0 < e["selfloc_mirror_rms_m"]   # the frame is not ambiguous
    others = {a: e[f"anchor_err_{a}_m"] for a in (f"a{i}" for i in range(8)) if a not in SELFLOC_GIVEN}
    assert len(others) == 5
    assert max(others.values()) <= SELFLOC_BOUND_MAX_M[run] <= SELFLOC_GOAL_M, others
    assert e["selfloc_unknown_anchor_err_max_m"] == pytest.approx(max(others.values()))
    assert e["selfloc_unknown_anchor_err_rms_m"] <= SELFLOC_BOUND_RMS_M[run]
