"""Scoring: truth association, metrics, truth readers, the score stage, agreement with evo."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from uwbloc.core import association as asc
from uwbloc.core import metrics

sys.path.insert(0, str(Path(__file__).parent))
from conftest import run_cli_inprocess  # noqa: E402
from scoring_helpers import body_truth, tag_track, write_experiment  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
EVO_APE = Path(sys.executable).parent / "evo_ape"


# --- core: association ---------------------------------------------------------------

def test_linear_interpolation_is_exact_for_linear_motion_and_not_snapped():
    t = np.arange(0.0, 10.0, 0.1)
    pos = np.c_[2.0 * t + 1.0, -0.5 * t, 0 * t + 0.3]
    tr = asc.TruthSeries(t, pos)
    te = np.array([0.05, 1.234, 5.0, 9.85])
    a = asc.associate(tr, te)
    np.testing.assert_allclose(a.pos, np.c_[2.0 * te + 1.0, -0.5 * te, 0 * te + 0.3], atol=1e-12)
    # velocity differentiated from positions
    np.testing.assert_allclose(a.vel[:, :2], np.tile([2.0, -0.5], (4, 1)), atol=1e-9)
    assert a.counts() == {"ok": 4, "outside_truth": 0, "truth_gap": 0}


def test_gaps_and_span_are_excluded_and_counted():
    t = np.r_[np.arange(0.0, 2.0, 0.01), np.arange(3.0, 5.0, 0.01)]   # 1 s gap
    tr = asc.TruthSeries(t, np.c_[t, t, t])
    te = np.array([-0.1, 0.5, 2.5, 2.995, 3.5, 4.999, 6.0])
    a = asc.associate(tr, te)
    assert list(a.status) == ["outside_truth", "ok", "truth_gap", "truth_gap", "ok", "outside_truth", "outside_truth"]
    assert np.all(np.isnan(a.pos[~a.ok]))
    assert a.gaps == [(pytest.approx(1.99), pytest.approx(3.0))]
    # a larger threshold bridges the gap (then it interpolates linearly across it)
    b = asc.associate(tr, te, max_gap_s=2.0)
    assert b.counts()["truth_gap"] == 0
    assert asc.default_max_gap(tr) == pytest.approx(0.04)


def test_slerp_and_lever_arm_through_orientation():
    t, pos, q, yaw = body_truth()
    lever = np.array([0.3, -0.1, 0.05])
    tr = asc.TruthSeries(t, pos, q)
    te = np.linspace(1.0, 50.0, 333)
    a = asc.associate(tr, te, lever=lever)
    assert a.lever_rotated
    ref = tag_track(te, np.c_[[np.interp(te, t, pos[:, j]) for j in range(3)]].T, np.interp(te, t, yaw), lever)
    assert np.max(np.abs(a.pos - ref)) < 2e-4  # interpolation error of a curved path at 100 Hz
    yaw_i = 2 * np.arctan2(a.quat[:, 2], a.quat[:, 3])
    np.testing.assert_allclose(np.angle(np.exp(1j * (yaw_i - np.interp(te, t, yaw)))), 0, atol=1e-4)
    # slerp midpoint of a 90 degree turn is the 45 degree rotation
    q0 = np.array([[0, 0, 0, 1.0]])
    q1 = np.array([[0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)]])
    np.testing.assert_allclose(asc.slerp(q0, q1, np.array([0.5])), [[0, 0, math.sin(math.pi / 8), math.cos(math.pi / 8)]])
    # without orientation the lever arm is a world-frame offset, and the caller is told
    b = asc.associate(asc.TruthSeries(t, pos), te, lever=lever)
    assert not b.lever_rotated


@pytest.mark.parametrize("true_offset", [-0.31, 0.0, 0.137])
def test_clock_offset_estimate_recovers_a_known_offset(true_offset):
    t, pos, q, yaw = body_truth()
    tr = asc.TruthSeries(t, pos, q)
    rng = np.random.default_rng(3)
    te_truth = np.arange(1.0, 55.0, 0.1)
    est = np.c_[[np.interp(te_truth, t, pos[:, j]) for j in range(3)]].T + rng.normal(0, 0.05, (len(te_truth), 3))
    o = asc.estimate_offset(tr, [(te_truth - true_offset, est, np.zeros(3))], dims=2, n_boot=100)
    assert abs(o.offset_s - true_offset) < max(4 * o.std_s, 0.005)
    assert 0 < o.std_s < 0.02 and not o.at_bound


def test_offset_at_search_bound_is_flagged():
    t, pos, q, _ = body_truth()
    tr = asc.TruthSeries(t, pos, q)
    te = np.arange(5.0, 50.0, 0.1)
    est = np.c_[[np.interp(te, t, pos[:, j]) for j in range(3)]].T
    o = asc.estimate_offset(tr, [(te - 0.8, est, np.zeros(3))], search_s=0.3, dims=2, n_boot=10)
    assert o.at_bound


# --- core: metrics -------------------------------------------------------------------

def test_summarize_matches_definitions():
    e = np.array([0.1, 0.2, 0.3, 0.4, 1.0])
    s = metrics.summarize(e, np.array([1.0, 1.0, 1.0, 1.0, 1.0]))
    assert s["rmse_m"] == pytest.approx(math.sqrt((0.01 + 0.04 + 0.09 + 0.16 + 1.0) / 5))
    assert (s["min_m"], s["max_m"], s["median_m"], s["n"]) == (0.1, 1.0, 0.3, 5)
    assert s["p95_m"] == pytest.approx(0.4 + 0.8 * 0.6)
    assert s["vel_rmse_mps"] == 1.0
    assert metrics.summarize(np.array([]))["n"] == 0
    ev = metrics.error_vectors(np.array([[1.0, 1.0, 5.0]]), np.array([[0.0, 0.0, 0.0]]), 2)
    assert metrics.norms(ev)[0] == pytest.approx(math.sqrt(2))


def test_normality_check_separates_gaussian_from_uniform():
    rng = np.random.default_rng(0)
    assert metrics.normality(rng.normal(0, 1, 2000))["p_value"] > 0.01
    assert metrics.normality(rng.uniform(-1, 1, 2000))["p_value"] < 1e-6


# --- readers -------------------------------------------------------------------------

def test_tum_reader_counts_bad_lines(tmp_path):
    from uwbloc.io.formats import get_truth_reader
    from uwbloc.config import GroundTruth

    p = tmp_path / "gt.tum"
    p.write_text("# comment\n0.0 1 2 3 0 0 0 1\n0.1 1 2 3 0 0 0 2\nbad line\n0.1 5 5 5 0 0 0 1\n"
                 "0.2 1 2 3 0 0 0 0\n0.3 1 2 nan 0 0 0 1\n\n0.4 2 2 3 0 0 1 1\n")
    tr = get_truth_reader("tum")(GroundTruth(p, "tum", 0.0, {}), None)
    assert list(tr.t) == [0.0, 0.1, 0.4]
    np.testing.assert_allclose(np.linalg.norm(tr.quat, axis=1), 1.0)
    reasons = dict(tr.extras["rejected"])
    assert set(reasons) == {4, 5, 6, 7}
    assert reasons[5] == "time_not_increasing" and reasons[6] == "zero quaternion"
    assert tr.extras["lines_total"] == 9


def test_tum_written_a_block_at_a_time_round_trips_exactly(tmp_path):
    """score's TUM files are written a block of rows at a time (tum._tum_blocks): blocks of 7
    rows give the text of one line per row with 17 significant digits, which the TUM reader
    reads back to the same floats."""
    from uwbloc.config import GroundTruth
    from uwbloc.io.formats import get_truth_reader
    from uwbloc.io.formats.tum import _tum_blocks, format_tum, write_tum

    rng = np.random.default_rng(4)
    t = np.cumsum(rng.uniform(0.01, 0.2, 50)) + 1.7e9
    pos, q = rng.normal(size=(50, 3)) * 30, rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    for quat, tail in ((None, lambda r: " 0 0 0 1"), (q, lambda r: " " + " ".join("%.17g" % v for v in q[r]))):
        want = "# timestamp tx ty tz qx qy qz qw\n" + "".join(
            " ".join("%.17g" % v for v in (t[r], *pos[r])) + tail(r) + "\n" for r in range(50))
        assert "".join(_tum_blocks(t, pos, quat, rows=7)) == format_tum(t, pos, quat) == want
    write_tum(tmp_path / "a.tum", t, pos, q)
    assert (tmp_path / "a.tum").read_text() == format_tum(t, pos, q)
    tr = get_truth_reader("tum")(GroundTruth(tmp_path / "a.tum", "tum", 0.0, {}), None)
    assert tr.t.tobytes() == t.tobytes() and tr.pos.tobytes() == pos.tobytes()
    assert format_tum(t[:0], pos[:0]) == "# timestamp tx ty tz qx qy qz qw\n"


def test_csv_truth_reader_units_yaw_and_errors(tmp_path, cli):
    write_experiment(tmp_path / "e", truth_format="csv")
    from uwbloc.config import load_experiment
    from uwbloc.pipeline.score import load_truth

    exp = load_experiment(tmp_path / "e")
    truth, series = load_truth(exp)
    t, pos, q, yaw = body_truth()
    np.testing.assert_allclose(truth.t, t, atol=1e-9)
    np.testing.assert_allclose(truth.pos[:, :2], pos[:, :2], atol=1e-6)
    assert np.all(truth.pos[:, 2] == 0.3)
    np.testing.assert_allclose(np.abs(np.sum(truth.quat * q, axis=1)), 1.0, atol=1e-9)
    assert [r[0] for r in truth.extras["rejected"]] == [6]
    # a typo in the mapping is a clear config error through the CLI
    cfg = (tmp_path / "e" / "experiment.toml")
    cfg.write_text(cfg.read_text().replace('yaw = "heading_deg"', 'yaww = "heading_deg"'))
    r = cli("score", tmp_path / "e", check=False)
    assert r.returncode == 2 and "ground_truth.columns.yaww" in "".join(r.stderr.split())


# --- the stage -----------------------------------------------------------------------

def _scores(folder: Path) -> dict:
    return json.loads((folder / "artifacts" / "score" / "scores.json").read_text())


def test_score_stage_matches_independent_errors_with_gap_windows_and_lever(tmp_path, cli):
    folder = tmp_path / "exp"
    errs = write_experiment(folder, offset=0.2, clock_offset_cfg="0.2", lever=(0.2, 0.1, 0.0),
                            gap=(20.0, 22.0), extra='[score]\nwindows = [[10.0, 30.0]]\n')
    cli("score", folder)
    sc = _scores(folder)
    assert sorted(sc) == ["ekf-normal/T1", "rts/T1"]
    for alg, e in errs.items():
        s = sc[f"{alg}/T1"]
        keep = e["keep"]
        assert s["n"] == int(keep.sum()) and s["n_truth_gap"] == int((~keep).sum()) > 10
        assert s["rmse_m"] == pytest.approx(math.sqrt(np.mean(e["err"][keep] ** 2)), rel=2e-3)
        assert s["max_m"] == pytest.approx(e["err"][keep].max(), abs=1e-3)
        assert s["vel_rmse_mps"] == pytest.approx(math.sqrt(np.mean(e["vel_err"][keep] ** 2)), rel=0.05)
        assert set(s) >= {"rmse_m", "min_m", "max_m", "median_m", "p95_m", "vel_rmse_mps", "n"}
    win = json.loads((folder / "artifacts" / "score" / "windows.json").read_text())
    e = errs["ekf-normal"]
    m = (e["t_truth"] - 0.2 >= 10.0) & (e["t_truth"] - 0.2 <= 30.0) & e["keep"]
    assert win["ekf-normal/T1"][0]["n"] == int(m.sum())
    assert win["ekf-normal/T1"][0]["rmse_m"] == pytest.approx(math.sqrt(np.mean(e["err"][m] ** 2)), rel=2e-3)
    tab = pq.read_table(folder / "artifacts" / "score" / "errors.parquet")
    assert tab.num_rows == sum(len(v["err"]) for v in errs.values())
    assert set(tab.column("status").cast("string").to_pylist()) == {"ok", "truth_gap"}
    # MCAP: error channel readable with numeric fields, poses on foxglove.PoseInFrame
    from uwbloc.io.mcap_io import read_messages

    kinds = {}
    for topic, schema, _, msg in read_messages(folder / "artifacts" / "score" / "score.mcap"):
        kinds.setdefault((topic, schema), 0)
        kinds[(topic, schema)] += 1
        if schema == "uwbloc.PositionError":
            assert isinstance(msg["error_m"], float)
    assert kinds[("/score/ekf-normal/T1/error", "uwbloc.PositionError")] == sc["ekf-normal/T1"]["n"]
    assert ("/score/truth/T1/pose", "foxglove.PoseInFrame") in kinds


def test_score_stage_estimates_the_clock_offset(tmp_path, cli):
    folder = tmp_path / "exp"
    write_experiment(folder, offset=-0.27, clock_offset_cfg='"estimate"')
    cli("score", folder)
    summ = json.loads((folder / "artifacts" / "score" / "summary.json").read_text())
    off = summ["clock_offset"]
    assert off["mode"] == "estimated"
    assert abs(off["offset_s"] - (-0.27)) < max(4 * off["std_s"], 0.005)
    assert off["std_s"] > 0 and off["std_curvature_s"] > 0


def test_clock_offset_from_range_residuals_and_crosscheck(tmp_path, cli):
    """Ranges with a constant per-link bias and 3 cm noise, 0.18 s clock offset: the range
    method finds it independently of the estimates, and agrees with the trajectory method."""
    folder = tmp_path / "exp"
    write_experiment(folder, offset=0.18, clock_offset_cfg='"estimate"', ranges=True, lever=(0.1, 0.0, 0.0),
                     extra='[score]\noffset_method = "ranges"\noffset_bootstrap = 50\n')
    cli("score", folder)
    off = json.loads((folder / "artifacts" / "score" / "summary.json").read_text())["clock_offset"]
    assert off["method"] == "ranges"
    assert abs(off["ranges"]["offset_s"] - 0.18) < max(4 * off["ranges"]["std_s"], 0.005)
    assert off["offset_s"] == off["ranges"]["offset_s"]
    assert abs(off["trajectory"]["offset_s"] - 0.18) < max(4 * off["trajectory"]["std_s"], 0.005)
    assert off["ranges"]["residual_rms_m"] < 0.05  # bias removed per link: only the noise is left


def test_bad_score_options_are_config_errors(tmp_path, cli):
    folder = tmp_path / "exp"
    write_experiment(folder, extra='[score]\nwindows = [[5.0, 1.0]]\n')
    r = cli("score", folder, check=False)
    assert r.returncode == 2 and "score.windows[0]" in "".join(r.stderr.split())
    # in this process (the same main(), exit code and message; no second process start)
    r = run_cli_inprocess("score", folder, "--set", "windows=[]", "--set", "dimensoin=3", check=False)
    assert r.returncode == 2 and "score.dimensoin" in "".join(r.stderr.split())


# --- evo agreement -------------------------------------------------------------------

@pytest.mark.parametrize("dimension", [2, 3])
def test_evo_ape_agrees_with_uwbloc_score(tmp_path, cli, dimension):
    """The real evo_ape, on the exported associated pairs, gives uwbloc's RMSE to 1e-6 m.

    Options: ``-r trans_part`` (translation error only), no ``-a``/``-s`` (no alignment or
    scale correction), ``--t_max_diff 1e-9`` (pairs only with identical timestamps, which
    the two files share by construction, so evo does no association of its own)."""
    assert EVO_APE.exists(), f"evo_ape not installed in {EVO_APE.parent} (pip install -e '.[dev]')"
    folder = tmp_path / "exp"
    write_experiment(folder, offset=0.1, clock_offset_cfg='"estimate"', lever=(0.2, 0.0, 0.1), gap=(30.0, 31.0),
                     extra=f'[score]\ndimension = {dimension}\n')
    cli("score", folder)
    sc = _scores(folder)
    for key, s in sc.items():
        safe = key.replace("/", "_")
        tum = folder / "artifacts" / "score" / "tum"
        res = tmp_path / f"{safe}.zip"
        subprocess.run([str(EVO_APE), "tum", str(tum / f"{safe}_ref.tum"), str(tum / f"{safe}_est.tum"),
                        "-r", "trans_part", "--t_max_diff", "1e-9", "--save_results", str(res), "--no_warnings"],
                       check=True, capture_output=True, text=True, cwd=tmp_path)
        with zipfile.ZipFile(res) as z:
            stats = json.loads(z.read("stats.json"))
            n_evo = len(np.load(z.open("error_array.npy")))
        assert n_evo == s["n"]
        assert abs(stats["rmse"] - s["rmse_m"]) < 1e-6
        assert abs(stats["max"] - s["max_m"]) < 1e-6 and abs(stats["min"] - s["min_m"]) < 1e-6
        assert abs(stats["median"] - s["median_m"]) < 1e-6


def test_self_localization_anchor_errors_table_7_1(tmp_path, cli):
    """anchors.parquet as localize writes it (configured rows + estimated rows): each
    estimated anchor's error against its configured position; configured rows not scored."""
    import pyarrow as pa

    folder = tmp_path / "exp"
    write_experiment(folder, algorithms=("selfloc",), sigma=(0.05,))
    shift = {"A": (0.03, -0.04), "B": (0.0, 0.1), "C": (-0.2, 0.0), "D": (0.0, 0.0)}
    true = {"A": (0.0, 0.0), "B": (6.0, 0.0), "C": (6.0, 5.0), "D": (0.0, 5.0)}
    rows = {"algorithm": [], "node": [], "x": [], "y": [], "z": [], "known": [], "estimated": []}
    for alg, est in (("config", False), ("selfloc", True)):
        for k, (x, y) in true.items():
            dx, dy = shift[k] if est else (0.0, 0.0)
            rows["algorithm"].append(alg)
            rows["node"].append(k)
            rows["x"].append(x + dx)
            rows["y"].append(y + dy)
            rows["z"].append(0.0)
            rows["known"].append(True)
            rows["estimated"].append(est)
    pq.write_table(pa.table(rows), folder / "artifacts" / "localize" / "anchors.parquet")
    cli("score", folder)
    summ = json.loads((folder / "artifacts" / "score" / "summary.json").read_text())
    assert set(summ["anchors"]) == {"selfloc"}
    for k, (dx, dy) in shift.items():
        assert summ["anchors"]["selfloc"][k] == pytest.approx(math.hypot(dx, dy), abs=1e-12)
    tab = pq.read_table(folder / "artifacts" / "score" / "anchor_errors.parquet")
    assert tab.num_rows == 4 and set(tab.column("algorithm").to_pylist()) == {"selfloc"}
    assert _scores(folder)["selfloc/T1"]["n"] > 500


def test_estimates_outside_the_truth_are_counted_or_a_clear_error(tmp_path, cli):
    folder = tmp_path / "exp"
    write_experiment(folder, offset=100.0, clock_offset_cfg="0.0")  # UWB clock 100 s behind: no overlap
    cli("score", folder)
    s = _scores(folder)["ekf-normal/T1"]
    assert s["n"] == 0 and s["rmse_m"] is None and s["n_outside_truth"] == s["n_total"] > 0
    cfg = folder / "experiment.toml"
    cfg.write_text(cfg.read_text().replace("clock_offset_s = 0.0", 'clock_offset_s = "estimate"'))
    r = cli("score", folder, check=False)
    assert r.returncode == 2 and "cannot estimate the clock offset" in " ".join(r.stderr.split())
