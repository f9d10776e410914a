"""Calibration, trimming and apply: core on generated samples, stages through the real CLI
on simulated experiment folders (``uwbloc simulate``) and hand-made serial logs."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from conftest import run_cli_inprocess
from uwbloc.core import calibration as cal
from uwbloc.core.trim import TrimRules, running_median_outliers, trim
from uwbloc.io.serial_writer import format_d_record, header


# --- helpers ---------------------------------------------------------------------

def write_log(path: Path, tag: str, nodes: list[str], mm: np.ndarray, t0: float = 1.0) -> None:
    """A uwbloc-serial log: one D record per row of ``mm`` (n_sets x n_nodes, None = missing)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    out = bytearray(header(tag, nodes))
    for j, row in enumerate(mm):
        out += format_d_record(t0 + 0.1 * j, tag, j + 1, nodes,
                               [None if (v is None or not np.isfinite(v)) else int(round(v)) for v in row])
    path.write_bytes(bytes(out))


def cal_experiment(folder: Path, points: list[tuple[str, dict]], nodes: list[str], samples: dict, extra: str = "",
                   anchors: str = "", tags: str = '[[tags]]\nid = "T1"\n') -> Path:
    """points: [(file stem, raw options)], samples[(stem, node)] = metres array."""
    folder.mkdir(parents=True, exist_ok=True)
    anchors = anchors or "".join(f'[[anchors]]\nid = "{nd}"\nknown = false\n\n' for nd in nodes)
    raws = []
    for stem, opts in points:
        n = max(len(samples.get((stem, nd), [])) for nd in nodes)
        mm = np.full((n, len(nodes)), np.nan)
        for k, nd in enumerate(nodes):
            s = np.asarray(samples.get((stem, nd), []), float) * 1000.0
            mm[: s.size, k] = s
        write_log(folder / "raw" / f"{stem}.log", "T1", nodes, mm)
        o = "\n".join(f"{k} = {json.dumps(v)}" for k, v in opts.items())
        raws.append(f'[[raw]]\nfile = "raw/{stem}.log"\nformat = "uwbloc-serial"\n{o}\n')
    (folder / "experiment.toml").write_text(
        f'[experiment]\nname = "{folder.name}"\nkind = "calibration"\n\n{anchors}\n{tags}\n' + "\n".join(raws) + extra)
    return folder


def read(p: Path) -> dict:
    return pq.read_table(p).to_pydict()


# --- core ------------------------------------------------------------------------

def test_point_stats_trim_and_normal_sigma():
    rng = np.random.default_rng(0)
    x = rng.normal(5.0, 0.03, 4000)
    x[:40] += 3.0  # 1 % gross outliers: the 5 % cut removes them
    ps = cal.point_stats(x, 0.05)
    assert ps.n == 4000 and ps.n_used == 3600
    assert abs(ps.trimmed_mean - 5.0) < 0.003
    assert abs(ps.mean - 5.0) > 0.02  # the plain mean is pulled by the outliers
    assert ps.sigma_normal == pytest.approx(0.03, rel=0.08)
    assert ps.normality_p < 1e-6  # heavy right tail: D'Agostino-Pearson rejects
    clean = cal.point_stats(rng.normal(5.0, 0.03, 500), 0.05)
    assert clean.normality_p > 1e-3
    assert clean.mad == pytest.approx(0.03 * cal.trimmed_std_factor(0.05) * 0.83, rel=0.15)


def test_calibrate_recovers_model_and_linear_sigma():
    rng = np.random.default_rng(1)
    rows = []
    for nd, (a1, a2) in {"A": (1.05, -0.6), "B": (0.98, 0.2)}.items():
        for d in (3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 12.0):
            sig = 0.01 + 0.004 * d
            meas = (d - a2) / a1 + rng.normal(0, sig, 2000)
            rows += [("T1", nd, f"{d}m", d, m) for m in meas]
    tag, node, point, dt, dm = map(np.array, zip(*rows))
    r = cal.calibrate(tag, node, point, dt.astype(float), dm.astype(float))
    m = r.models
    for i, nd in enumerate(m["node"]):
        a1, a2 = {"A": (1.05, -0.6), "B": (0.98, 0.2)}[nd]
        assert m["a1"][i] == pytest.approx(a1, abs=0.002)
        assert m["a2_m"][i] == pytest.approx(a2, abs=0.01)
        assert m["a1_se"][i] < 0.002 and m["r2"][i] > 0.9999
        assert m["sigma_model"][i] == "linear" and m["sigma_b1"][i] > 0
        assert m["valid"][i]
    assert set(m["tag"]) == {"T1", "*"}
    assert list(r.points["d_true_m"][:7]) == [3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 12.0]
    assert np.all(np.abs(r.points["residual_m"]) < 0.01)


def test_bad_inputs_are_named_not_nan():
    # a single distance: a1, a2 cannot be determined
    r = cal.calibrate(np.array(["T"] * 50), np.array(["N"] * 50), np.array(["p"] * 50), np.full(50, 4.0),
                      4.1 + 0.01 * np.random.default_rng(2).standard_normal(50))
    assert not r.models["fit_valid"][0] and "single_distance" in r.models["fit_reason"][0]
    assert math.isnan(r.models["a1"][0]) and not r.models["valid"][0]
    assert any("single_distance" in w for w in r.warnings)
    # too few samples at one point: that point is not used, the others still fit
    tag = ["T"] * 23
    node = ["N"] * 23
    point = ["3"] * 10 + ["5"] * 10 + ["8"] * 3
    dt = [3.0] * 10 + [5.0] * 10 + [8.0] * 3
    dm = list(3.1 + 0.01 * np.arange(10)) + list(5.1 + 0.01 * np.arange(10)) + [8.1, 8.2, 8.3]
    r = cal.calibrate(*map(np.array, (tag, node, point, dt, dm)), min_samples=10)
    assert r.models["n_points"][0] == 2 and r.models["fit_valid"][0]
    assert any("too_few_samples" in w for w in r.warnings)
    # identical samples everywhere: the fit works, sigma cannot be determined
    dm = [3.2] * 10 + [5.2] * 10 + [8.2] * 3
    r = cal.calibrate(*map(np.array, (tag, node, point, dt, dm)), min_samples=3)
    assert r.models["fit_valid"][0] and not r.models["sigma_valid"][0]
    assert "zero_spread" in r.models["sigma_reason"][0] and not r.models["valid"][0]
    # a node missing at one distance: warned by name
    r = cal.calibrate(np.array(["T"] * 40), np.array(["N"] * 30 + ["M"] * 10), np.array(["a"] * 10 + ["b"] * 10 + ["c"] * 10 + ["a"] * 10),
                      np.array([3.0] * 10 + [5.0] * 10 + [8.0] * 10 + [3.0] * 10), np.linspace(3, 8, 40))
    assert any(w.startswith("T:M: no ranges at 2 calibration point(s)") for w in r.warnings)


def test_correct_both_directions_and_sigma_at():
    d = np.array([3.0, 10.0])
    assert np.allclose(cal.correct(d, 1.05, -0.6), [2.55, 9.9])
    # the same model stored the other way round (Eq. 5.1 as printed) gives the same correction
    assert np.allclose(cal.correct(d, 1 / 1.05, 0.6 / 1.05, "meas_from_true"), [2.55, 9.9])
    with pytest.raises(ValueError):
        cal.correct(d, 1.0, 0.0, "sideways")
    s = cal.sigma_at(np.array([2.0, 20.0, 20.0]), np.array(["linear", "linear", "constant"]), np.array([0.02] * 3),
                     np.array([-0.01] * 3), np.array([0.002] * 3), np.array([0.015] * 3))
    assert np.allclose(s, [0.015, 0.03, 0.02])


def test_trim_rejects_injected_outliers_only():
    rng = np.random.default_rng(3)
    n = 600
    t = np.arange(n) * 0.1
    d = 5.0 + 0.8 * t + rng.normal(0, 0.03, n)  # a tag moving away at 0.8 m/s
    spikes = rng.choice(np.arange(10, n - 10), 30, replace=False)
    d_bad = d.copy()
    d_bad[spikes] += rng.choice([-1, 1], 30) * rng.uniform(0.8, 6.0, 30)
    d_bad[5] = -0.4
    d_bad[7] = 900.0
    d_bad[9] = np.nan
    key = np.array(["T1|A"] * n)
    valid = np.ones(n, bool)
    r = trim(key, t, d_bad, valid, 300.0, TrimRules())
    assert r[5] == "trim_negative" and r[7] == "trim_above_max" and r[9] == "trim_missing"
    assert set(np.flatnonzero(r == "trim_median_jump")) == set(spikes.tolist())
    # clean motion: nothing rejected; rows already invalid are left alone
    assert all(x is None for x in trim(key, t, d, valid, 300.0, TrimRules()))
    v2 = valid.copy()
    v2[spikes[:5]] = False
    r2 = trim(key, t, d_bad, v2, 300.0)
    assert all(r2[i] is None for i in spikes[:5])
    # two series interleaved in time do not disturb each other
    key2 = np.where(np.arange(n) % 2 == 0, "T1|A", "T1|B")
    d2 = np.where(np.arange(n) % 2 == 0, d, 60.0 - d)
    assert all(x is None for x in trim(key2, t, d2, valid, 300.0))


def test_running_median_floor_protects_quantised_series():
    d = np.full(40, 2.00)
    d[::7] = 2.01  # a quiet, quantised series: MAD = 0, one-step changes are not outliers
    assert not running_median_outliers(d, 15, 5.0, 0.3).any()
    assert running_median_outliers(d, 15, 5.0, 0.0).sum() > 0


@pytest.mark.parametrize("block", [None, 5])
def test_centred_median_is_the_nan_padded_median(block, monkeypatch):
    """The running median takes np.median on full windows (a block of rows at a time) and
    nanmedian at the ends: the same floats as nanmedian over the NaN-padded windows, for odd and
    even windows and short series, in one block or in blocks of 5 windows."""
    from numpy.lib.stride_tricks import sliding_window_view

    from uwbloc.core import trim as trim_mod
    if block:
        monkeypatch.setattr(trim_mod, "_MEDIAN_ROWS", block)
    rng = np.random.default_rng(4)
    for n in (1, 2, 3, 7, 14, 15, 16, 17, 200):
        for w in (1, 2, 3, 5, 14, 15, 16):
            w = min(w, n)
            x = np.round(rng.normal(size=n), 2)        # ties too
            half = w // 2
            pad = np.concatenate([np.full(half, np.nan), x, np.full(w - 1 - half, np.nan)])
            want = np.nanmedian(sliding_window_view(pad, w), axis=1)
            assert np.array_equal(trim_mod._centred_median(x, w), want), (n, w)


# --- stages through the CLI --------------------------------------------------------

@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    from tests.conftest import run_cli

    base = tmp_path_factory.mktemp("sim")
    run_cli("simulate", base / "simcal", "--seed", "11", "--calibration")
    run_cli("simulate", base / "simloc", "--seed", "4", "--points", "80")
    with open(base / "simloc" / "experiment.toml", "a") as f:
        f.write('\n[apply]\ncalibration = "../simcal"\nmin_valid_m = 2.0\n')
    run_cli("run", base / "simcal", "--until", "calibrate")
    return base


def test_calibrate_simulated_recovers_table_5_3(simulated):
    exp = simulated / "simcal"
    sim = tomllib.loads((exp / "experiment.toml").read_text())["simulation"]
    c = read(exp / "artifacts" / "calibrate" / "calibration.parquet")
    pts = read(exp / "artifacts" / "calibrate" / "points.parquet")
    assert len(pts["node"]) == 25 and set(pts["d_true_m"]) == {3.0, 4.0, 5.0, 6.0, 8.0}
    assert all(0.0 <= p <= 1.0 for p in pts["normality_p"])
    for i, nd in enumerate(c["node"]):
        assert c["direction"][i] == "true_from_meas" and c["valid"][i]
        assert c["a1"][i] == pytest.approx(sim["a1"][nd], abs=0.003)
        assert c["a2_m"][i] == pytest.approx(sim["a2_m"][nd], abs=0.015)
        assert c["sigma_normal_m"][i] == pytest.approx(sim["sigma_m"][nd], rel=0.12)
        assert c["sigma_m"][i] < c["sigma_normal_m"][i]  # thesis MAD < normal std
    s = json.loads((exp / "artifacts" / "calibrate" / "summary.json").read_text())
    assert s["model"] == "d_true = a1 * d_meas + a2" and s["ranges_used"] == 12500


def test_apply_uses_the_calibration_and_marks_short_ranges(simulated, cli):
    loc = simulated / "simloc"
    cli("run", loc, "--until", "apply")
    a = read(loc / "artifacts" / "apply" / "ranges.parquet")
    c = read(simulated / "simcal" / "artifacts" / "calibrate" / "calibration.parquet")
    model = {nd: (a1, a2, s) for t, nd, a1, a2, s in zip(c["tag"], c["node"], c["a1"], c["a2_m"], c["sigma_m"]) if t == "*"}
    raw = np.array(a["distance_raw_m"], float)
    cor = np.array(a["distance_m"], float)
    ok = np.isfinite(raw)
    for i in np.flatnonzero(ok)[:200]:
        a1, a2, s = model[a["node"][i]]
        assert cor[i] == pytest.approx(a1 * raw[i] + a2, abs=1e-9)
        assert a["sigma_m"][i] == pytest.approx(abs(a1) * s, rel=1e-9)
    trim = read(loc / "artifacts" / "trim" / "ranges.parquet")
    assert len(a["node"]) == len(trim["node"])  # every row kept
    below = [r == "apply_below_min_valid" for r in a["reason"]]
    assert all(not v for v, b in zip(a["valid"], below) if b)
    assert all(cor[i] < 2.0 for i in np.flatnonzero(below))
    # makerules orders the calibration experiment first: apply lists its summary as an input
    from uwbloc.config import load_experiment
    from uwbloc.pipeline.apply import _inputs

    ins = _inputs(load_experiment(loc))
    assert (simulated / "simcal" / "artifacts" / "calibrate" / "summary.json").resolve() in ins


def test_apply_pass_through_without_calibration(tmp_path, cli):
    exp = tmp_path / "loc"
    cli("simulate", exp, "--seed", "5", "--points", "20")
    with open(exp / "experiment.toml", "a") as f:
        f.write("\n[apply]\nsigma_m = 0.07\nmin_valid_m = 0.0\n")
    cli("run", exp, "--until", "apply")
    a = read(exp / "artifacts" / "apply" / "ranges.parquet")
    raw = np.array(a["distance_raw_m"], float)
    assert np.array_equal(np.isnan(raw), np.isnan(np.array(a["distance_m"], float)))
    assert np.allclose(raw[np.isfinite(raw)], np.array(a["distance_m"], float)[np.isfinite(raw)])
    assert set(a["sigma_m"]) == {0.07}


def test_trim_stage_keeps_rows_with_reasons(tmp_path, cli):
    rng = np.random.default_rng(7)
    s = {("p4", "A"): 4.0 + rng.normal(0, 0.02, 100), ("p4", "B"): 4.0 + rng.normal(0, 0.02, 100)}
    s[("p4", "A")][[20, 50]] += [2.5, -1.5]
    s[("p4", "B")][70] = 250.0
    exp = cal_experiment(tmp_path / "c", [("p4", {"true_distance_m": 4.0})], ["A", "B"], s,
                         extra="\n[trim]\nmax_distance_m = { \"*\" = 100.0, \"B\" = 50.0 }\n")
    cli("run", exp, "--until", "trim")
    t = read(exp / "artifacts" / "trim" / "ranges.parquet")
    i = read(exp / "artifacts" / "ingest" / "ranges.parquet")
    assert len(t["node"]) == len(i["node"]) == 200
    bad = {(nd, ln): r for nd, ln, r in zip(t["node"], t["line"], t["reason"]) if r}
    assert sorted(bad.values()) == ["trim_above_max", "trim_median_jump", "trim_median_jump"]
    summ = json.loads((exp / "artifacts" / "trim" / "summary.json").read_text())
    assert summ["rejected"] == {"trim_above_max": 1, "trim_median_jump": 2} and summ["valid_out"] == 197
    p = run_cli_inprocess("trim", exp, "--set", "window=1", check=False)   # in this process: no second start
    assert p.returncode != 0 and "trim.window" in (p.stdout + p.stderr)


def test_calibrate_pose_3d_with_lever_arms(tmp_path, cli):
    rng = np.random.default_rng(8)
    anchors = {"A": (0.0, 0.0, 2.0), "B": (6.0, 0.0, 0.5), "C": (0.0, 7.0, 1.0)}
    lever = (0.3, -0.1, 0.2)
    poses = [(1.0, 1.0, 0.1, 0.0), (3.0, 2.0, 0.1, 0.5), (2.0, 5.0, 0.1, 1.2), (4.5, 4.0, 0.1, -2.0)]
    a1, a2 = 1.03, -0.25
    samples, pts, truth = {}, [], {}
    for k, (x, y, z, yaw) in enumerate(poses):
        c, s = math.cos(yaw), math.sin(yaw)
        p = np.array([x + c * lever[0] - s * lever[1], y + s * lever[0] + c * lever[1], z + lever[2]])
        for nd, a in anchors.items():
            dt = float(np.linalg.norm(np.array(a) - p))
            truth[(k, nd)] = dt
            samples[(f"pose{k}", nd)] = (dt - a2) / a1 + rng.normal(0, 0.02, 200)
        pts.append((f"pose{k}", {"pose": [x, y, z, yaw]}))
    anc = "".join(f'[[anchors]]\nid = "{nd}"\nx = {a[0]}\ny = {a[1]}\nz = {a[2]}\n\n' for nd, a in anchors.items())
    exp = cal_experiment(tmp_path / "pose", pts, list(anchors), samples, anchors=anc,
                         tags=f'[[tags]]\nid = "T1"\nlever_arm = {list(lever)}\n')
    cli("run", exp, "--until", "calibrate")
    st = read(exp / "artifacts" / "calibrate" / "points.parquet")
    for nd, pt, d in zip(st["node"], st["point"], st["d_true_m"]):
        assert d == pytest.approx(truth[(int(Path(pt).stem[4:]), nd)], abs=1e-9)
    c = read(exp / "artifacts" / "calibrate" / "calibration.parquet")
    star = [i for i, t in enumerate(c["tag"]) if t == "*"]
    for i in star:
        assert c["a1"][i] == pytest.approx(a1, abs=0.01) and c["a2_m"][i] == pytest.approx(a2, abs=0.04)


def test_calibrate_single_distance_writes_nulls_and_warns(tmp_path, cli):
    rng = np.random.default_rng(9)
    exp = cal_experiment(tmp_path / "one", [("p4", {"true_distance_m": 4.0})], ["A"],
                         {("p4", "A"): 4.1 + rng.normal(0, 0.02, 60)})
    cli("run", exp, "--until", "calibrate")
    c = pq.read_table(exp / "artifacts" / "calibrate" / "calibration.parquet")
    assert c.column("a1").null_count == c.num_rows  # null, never a NaN that looks like a value
    assert not any(c.column("fit_valid").to_pylist())
    assert c.column("sigma_valid").to_pylist() == [True, True]
    s = json.loads((exp / "artifacts" / "calibrate" / "summary.json").read_text())
    assert any("single_distance" in w for w in s["warnings"])
    bad = exp / "experiment.toml"
    bad.write_text(bad.read_text().replace("true_distance_m = 4.0", 'true_distance_m = "four"'))
    p = run_cli_inprocess("calibrate", exp, check=False)   # in this process: no second start
    assert p.returncode != 0 and "raw[0].true_distance_m" in (p.stdout + p.stderr)


def test_report_writes_tables_5_1_to_5_4_and_figures(simulated, cli):
    exp = simulated / "simcal"
    cli("report", exp, "--set", 'formats=["png", "pdf", "tex"]')  # PDF and LaTeX on request
    rep = exp / "artifacts" / "report"
    for t in ("calibration_trimmed_means", "calibration_mad", "calibration_linear_model", "calibration_sigma"):
        assert (rep / "tables" / f"{t}.md").stat().st_size > 100
        assert "\\begin{tabular}" in (rep / "tables" / f"{t}.tex").read_text()
    c = read(exp / "artifacts" / "calibrate" / "calibration.parquet")
    md = (rep / "tables" / "calibration_linear_model.md").read_text()
    for nd, a1 in zip(c["node"], c["a1"]):
        assert f"| {nd} | {a1:.4f} |" in md
    for f in ["range_histograms_per_node"] + [f"fit_{nd}" for nd in sorted(set(c["node"]))]:
        assert (rep / "figures" / f"{f}.png").read_bytes()[:4] == b"\x89PNG"
        assert (rep / "figures" / f"{f}.pdf").read_bytes()[:4] == b"%PDF"
    assert "Range calibration" in (rep / "index.md").read_text()


def test_a1_standard_error_is_never_below_what_the_samples_imply():
    """Five points on a line leave the residuals' standard error at ~0, which says nothing
    about the samples behind each mean: with each mean's standard error given, a1_se and
    a2_se are at least that error propagated through the line (and the residuals' value
    where it is larger)."""
    x = np.array([3.0, 4.0, 5.0, 6.0, 8.0])
    y = 1.05 * x - 0.7
    se = np.full(5, 1e-3)
    assert cal.fit_linear(x, y).a1_se < 1e-12                 # the residuals alone
    f = cal.fit_linear(x, y, se)
    sxx = float(np.sum((x - x.mean()) ** 2))
    assert f.a1_se == pytest.approx(1.05 * 1e-3 / math.sqrt(sxx))
    assert f.a2_se == pytest.approx(1.05 * 1e-3 * math.sqrt(1 / 5 + x.mean() ** 2 / sxx))
    noisy = y + np.array([0.02, -0.03, 0.01, 0.03, -0.02])    # residuals far above 1 mm: theirs
    assert cal.fit_linear(x, noisy, se).a1_se == pytest.approx(cal.fit_linear(x, noisy).a1_se)


def test_simulated_calibration_errors_are_within_their_standard_errors(cli, tmp_path):
    """`uwbloc simulate --calibration --seed 1500`: the fitted a1 of 0x1 is 7.7e-4 off the
    simulated Table 5.3 value, and the 5-point residuals had reported a1_se 6e-5 (13 standard
    errors); the samples' own error gives 3.5e-4. Every link is within 3 standard errors."""
    exp = tmp_path / "cal"
    cli("simulate", exp, "--calibration", "--seed", "1500")
    run_cli_inprocess("run", exp, "-q")
    sim = tomllib.loads((exp / "experiment.toml").read_text())["simulation"]
    links = json.loads((exp / "artifacts/calibrate/summary.json").read_text())["links"]
    for lk in (lk for lk in links if lk["tag"] == "*"):
        z = (lk["a1"] - sim["a1"][lk["node"]]) / lk["a1_se"]
        print(lk["node"], f"{lk['a1_se']:.2e}", round(z, 2))
        assert abs(z) < 3.0 and lk["a1_se"] > 1e-4
