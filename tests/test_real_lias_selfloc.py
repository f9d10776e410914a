"""Self-localization on LIAS through the real pipeline (issue 6): only 3 anchors' positions
given (a0, a2, a4, the importer's default), the other 5 estimated from the ranges, each
within 0.10 m (the thesis reports 0.14-0.40 m, Table 7.1).

`uwbloc import lias` into tmp_path (static calibration from every 5th line, as in
tests/test_real_lias.py), the static run through calibrate, fast and mid through apply, then
`uwbloc localize -a selfloc` with the [localize.selfloc] table the importer wrote (huber,
max_points = 3000, max_nfev = 100). Runtime ~45-60 s on 2 shared cores (import 8 s,
calibration 3 s, apply ~5 s and selfloc's localize stage ~11 s per run); the other
estimators of these runs are tested in tests/test_real_lias.py. Needs ../shared/datasets
(fixture ``datasets``)."""

from __future__ import annotations

import json
import tomllib

import pytest

from conftest import run_cli

GOAL_M = 0.10
GIVEN = ["a0", "a2", "a4"]
# measured through this pipeline (docs/selfloc.md "LIAS planar"): largest error of the 5 other
# anchors fast 0.086 m (a6; 0.087 with the full static calibration), mid 0.073 m (a6; 0.074);
# bounds = measured + ~0.01 m, never looser than the goal: regression pins
BOUND_MAX_M = {"fast": 0.095, "mid": 0.085}
BOUND_RMS_M = {"fast": 0.065, "mid": 0.060}   # measured 0.057, 0.049


@pytest.fixture(scope="module")
def lias_selfloc(datasets, tmp_path_factory):
    out = tmp_path_factory.mktemp("lias-selfloc")
    run_cli("import", "lias", datasets / "lias-planar", out, "--set", "static_every=5")
    run_cli("run", out / "lias-static", "--until", "calibrate", "-q")
    for run in ("fast", "mid"):
        run_cli("run", out / f"lias-{run}", "--until", "apply", "-q")
        run_cli("localize", out / f"lias-{run}", "-a", "selfloc", "-q")
    return out


def _estimates(exp):
    return json.loads((exp / "artifacts" / "localize" / "summary.json").read_text())["estimates"]


def test_importer_wires_selfloc_into_the_calibrated_runs(lias_selfloc):
    for run in ("fast", "mid"):
        loc = tomllib.loads((lias_selfloc / f"lias-{run}" / "experiment.toml").read_text())["localize"]
        assert "selfloc" in loc["algorithms"]
        assert loc["selfloc"] == {"known_anchors": GIVEN, "robust": "huber", "max_points": 3000, "max_nfev": 100}
    for run in ("fast", "mid"):   # raw ranges: the anchors come out at 0.25-0.37 m (docs/selfloc.md)
        loc = tomllib.loads((lias_selfloc / f"lias-{run}-uncal" / "experiment.toml").read_text())["localize"]
        assert "selfloc" not in loc["algorithms"] and "selfloc" not in loc


@pytest.mark.parametrize("run", ["fast", "mid"])
def test_other_anchors_within_the_goal(lias_selfloc, run):
    est = _estimates(lias_selfloc / f"lias-{run}")
    tags = sorted(k for k in est if k.startswith("selfloc/"))
    assert tags == ["selfloc/t0", "selfloc/t1", "selfloc/t2"]   # one joint solve, reported per tag
    e = est["selfloc/t0"]
    assert e["selfloc_known_anchors"] == ",".join(GIVEN)
    assert e["selfloc_points"] == 9000 and e["n"] == 3000     # 3 tags x max_points
    assert e["selfloc_nfev"] <= 100
    assert e["selfloc_align_rms_m"] < 0.03 < 4.0 < e["selfloc_mirror_rms_m"]   # the frame is not ambiguous
    others = {a: e[f"anchor_err_{a}_m"] for a in (f"a{i}" for i in range(8)) if a not in GIVEN}
    assert len(others) == 5
    assert max(others.values()) <= BOUND_MAX_M[run] <= GOAL_M, others
    assert e["selfloc_unknown_anchor_err_max_m"] == pytest.approx(max(others.values()))
    assert e["selfloc_unknown_anchor_err_rms_m"] <= BOUND_RMS_M[run]


def test_importer_option_selfloc_known_anchors(datasets, tmp_path):
    src = datasets / "lias-planar"
    # a bad choice fails before anything is written
    for bad in ('["a0", "a2"]', '["a0", "a2", "a9"]', '["a0", "a0", "a2"]'):
        p = run_cli("import", "lias", src, tmp_path / "bad", "--set", "part=fast", "--set",
                    f"selfloc_known_anchors={bad}", check=False)
        assert p.returncode != 0 and "selfloc_known_anchors" in p.stderr + p.stdout, bad
        assert not (tmp_path / "bad").exists()
    run_cli("import", "lias", src, tmp_path / "other", "--set", "part=fast", "--set", "lever_arms=readme",
            "--set", 'selfloc_known_anchors=["a1", "a3", "a6"]')
    loc = tomllib.loads((tmp_path / "other" / "experiment.toml").read_text())["localize"]
    assert loc["selfloc"]["known_anchors"] == ["a1", "a3", "a6"]
    run_cli("import", "lias", src, tmp_path / "none", "--set", "part=fast", "--set", "lever_arms=readme",
            "--set", "selfloc_known_anchors=[]")
    loc = tomllib.loads((tmp_path / "none" / "experiment.toml").read_text())["localize"]
    assert "selfloc" not in loc["algorithms"] and "selfloc" not in loc
