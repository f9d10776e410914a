"""The score stage's per-anchor range residuals (score/range_residuals.parquet) and their
report section, on a simulated experiment whose noise is known: no bias (``--no-bias``),
no calibration, Table 5.4 noise per node, so the residual of every range against the true
distance is the simulator's own N(0, sigma_node) draw."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pyarrow.parquet as pq

from conftest import run_cli_inprocess


def test_residuals_are_the_simulated_noise(cli, tmp_path):
    exp = tmp_path / "sim"
    cli("simulate", exp, "--seed", "11", "--points", "300", "--no-bias")
    cli("run", exp, "-q")
    cfg = tomllib.loads((exp / "experiment.toml").read_text())
    sigma = cfg["simulation"]["sigma_m"]
    tab = pq.read_table(exp / "artifacts" / "score" / "range_residuals.parquet").to_pydict()
    applied = pq.read_table(exp / "artifacts" / "apply" / "ranges.parquet")
    # every range to a surveyed anchor is accounted for, scored or with the reason it is not
    assert len(tab["t"]) == int(np.isfinite(applied.column("distance_m").to_numpy(zero_copy_only=False)).sum())
    assert set(tab["status"]) <= {"ok", "outside_truth", "truth_gap"}
    summary = json.loads((exp / "artifacts" / "score" / "summary.json").read_text())["range_residuals"]
    assert set(summary) == {f"T1:{k}" for k in sigma}
    r = np.array([np.nan if v is None else v for v in tab["residual_m"]])
    node = np.array(tab["node"], dtype=object)
    valid = np.array(tab["valid"])
    for k, s in sigma.items():
        m = (node == k) & valid & np.isfinite(r)
        n = int(m.sum())
        st = summary[f"T1:{k}"]
        assert st["n"] == n > 200
        # unbiased and with the simulated spread (sample sd of n normals: +-3 sd/sqrt(2n))
        assert abs(st["median_m"]) < 4 * s / np.sqrt(n), (k, st)
        assert abs(np.std(r[m]) / s - 1) < 3 / np.sqrt(2 * n) + 0.02, (k, np.std(r[m]), s)
        assert abs(st["robust_sigma_m"] / s - 1) < 0.12, (k, st)
    page = (exp / "artifacts" / "report" / "index.md").read_text()
    assert "## Range residuals per anchor" in page
    for f in ("range_residuals_time", "range_residuals_distance"):
        assert (exp / "artifacts" / "report" / "figures" / f"{f}.png").stat().st_size > 10_000


def test_residuals_see_an_injected_bias(cli, tmp_path):
    """With the Table 5.3 bias and no calibration the residuals carry it: d_meas = (d - a2)/a1,
    so the residual median per node is (d - a2)/a1 - d at the node's typical distance."""
    exp = tmp_path / "sim"
    cli("simulate", exp, "--seed", "12", "--points", "200")
    run_cli_inprocess("run", exp, "-q")   # in this process (the first test runs the pipeline as a process)
    cfg = tomllib.loads((exp / "experiment.toml").read_text())["simulation"]
    tab = pq.read_table(exp / "artifacts" / "score" / "range_residuals.parquet").to_pydict()
    r = np.array([np.nan if v is None else v for v in tab["residual_m"]])
    td = np.array([np.nan if v is None else v for v in tab["true_distance_m"]])
    node = np.array(tab["node"], dtype=object)
    for k in cfg["a1"]:
        m = (node == k) & np.isfinite(r)
        expect = (td[m] - cfg["a2_m"][k]) / cfg["a1"][k] - td[m]
        assert abs(np.median(r[m] - expect)) < 3 * cfg["sigma_m"][k] / np.sqrt(m.sum()) + 0.005, k


def test_residuals_of_a_tag_in_slices_are_the_same_bytes(tmp_path, monkeypatch):
    """A long tag's ranges go through the truth association a slice at a time
    (score.RESIDUAL_ROWS): slices of 37 ranges write the same range_residuals.parquet and
    summary figures as one slice per tag."""
    from uwbloc.pipeline import score
    from uwbloc.pipeline.base import load_stages, run_stage

    exp = tmp_path / "sim"
    run_cli_inprocess("simulate", exp, "--seed", "13", "--points", "150")
    run_cli_inprocess("run", exp, "--until", "score", "-q")
    out = exp / "artifacts" / "score"
    want = (out / "range_residuals.parquet").read_bytes()
    figures = json.loads((out / "summary.json").read_text())["range_residuals"]
    n = pq.read_metadata(out / "range_residuals.parquet").num_rows
    assert n > 3 * 37
    load_stages()
    monkeypatch.setattr(score, "RESIDUAL_ROWS", 37)
    run_stage(exp, "score", force=True, quiet=True)
    assert (out / "range_residuals.parquet").read_bytes() == want
    assert json.loads((out / "summary.json").read_text())["range_residuals"] == figures


def test_true_distances_slice_by_slice_and_the_flat_truth_check():
    """score._true_distances: a tag's ranges given slice by slice (as _range_residuals does,
    the z check carried in one _FlatZ) give the same status and true distances as all at once;
    a truth whose z is 0 throughout with anchors above the floor is flagged, unless the tag's
    height replaces the truth's z (then the distance uses that height)."""
    from types import SimpleNamespace

    from uwbloc.core.association import TruthSeries
    from uwbloc.pipeline import score

    tt = np.linspace(0.0, 10.0, 101)
    truth = SimpleNamespace(series=TruthSeries(t=tt, pos=np.c_[tt, 0.5 * tt, np.zeros_like(tt)]), gap=1.0)
    rng = np.random.default_rng(3)
    t = np.sort(rng.uniform(-1.0, 11.0, 200))                        # some outside the truth's span
    A_u = np.array([[0.0, 0.0, 2.0], [5.0, 5.0, 2.5], [9.0, 0.0, np.nan]])
    node_k = rng.integers(0, 3, len(t))
    whole = score._true_distances(truth, t, node_k, A_u, 0.0, np.zeros(3), None)
    assert whole[2] and set(whole[0].tolist()) == {0, 1}           # flagged; ok and outside_truth
    flat = score._FlatZ()
    parts = [score._true_distances(truth, t[lo:lo + 7], node_k[lo:lo + 7], A_u, 0.0, np.zeros(3), None, flat)
             for lo in range(0, len(t), 7)]
    sliced = (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]), parts[-1][2])
    assert np.array_equal(sliced[0], whole[0]) and np.array_equal(sliced[1], whole[1], equal_nan=True) and sliced[2]
    ok = whole[0] == 0
    i = np.flatnonzero(ok & (node_k == 0))[0]
    assert np.isclose(whole[1][i], np.sqrt(t[i] ** 2 + (0.5 * t[i]) ** 2 + 2.0 ** 2), rtol=1e-12)
    high = score._true_distances(truth, t, node_k, A_u, 0.0, np.zeros(3), 2.0)
    assert not high[2] and np.isclose(high[1][i], np.sqrt(t[i] ** 2 + (0.5 * t[i]) ** 2), rtol=1e-12)
