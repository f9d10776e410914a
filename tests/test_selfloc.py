"""Self-localization (thesis 6.3): anchors and tag points solved together.

Checked against ground truth (exact data => exact recovery up to the transform) and
against theory (noisy data => anchor errors at the Cramér-Rao bound of the joint problem),
plus missing data, the mirror ambiguity, too few points (thesis Eq. 6.9), robust loss,
the estimator API, the CLI end to end on a simulated experiment, and the LIAS recording.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from uwbloc.core.estimators import api
from uwbloc.core.estimators.selfloc import Options, Problem, SelfLocError, crb_fixed, solve
from uwbloc.core.geometry import mirror_matrix


def scene(seed, n=5, m=120, dim=2, sigma=0.0, miss=0.0, heights=False, half=5.0):
    """Anchors uniform in a box, the tag on a random walk inside; ranges (m, n), NaN missing."""
    rng = np.random.default_rng(seed)
    A = rng.uniform(-half, half, size=(n, dim))
    P = np.cumsum(rng.normal(scale=0.3, size=(m, dim)), axis=0)
    P -= P.mean(0)
    az = pz = None
    dz = 0.0
    if heights:
        az = rng.uniform(1.0, 1.3, n)
        pz = np.full(m, 0.3)
        dz = az[None, :] - pz[:, None]
    D = np.sqrt(np.sum((P[:, None, :] - A[None]) ** 2, axis=2) + dz ** 2)
    if sigma:
        D = D + rng.normal(scale=sigma, size=D.shape)
    if miss:
        D[rng.random(D.shape) < miss] = np.nan
    prob = Problem.from_matrix(D, dim, sigma=sigma or None, anchor_z=az, point_z=pz)
    return A, P, prob


@pytest.mark.parametrize("dim,heights", [(2, False), (3, False), (2, True)])
def test_exact_data_exact_recovery_with_missing(dim, heights):
    n = 6 if dim == 3 else 5
    A, P, prob = scene(11, n=n, m=80 if dim == 3 else 150, dim=dim, miss=0.15, heights=heights)
    known = {i: A[i] for i in range(dim + 1)}
    sol = solve(prob, Options(n_starts=3), known=known)
    assert sol.frame == "global"
    assert np.max(np.abs(sol.anchors - A)) < 1e-6
    used = sol.point_used
    assert used.sum() >= 50 and (~used).sum() >= 1     # some points have too few ranges: left out, counted
    assert np.nanmax(np.abs(sol.points[used] - P[used])) < 1e-6
    assert np.all(np.isnan(sol.points[~used]))
    assert any("fewer than" in w for w in sol.warnings)
    assert sol.alignment.rms < 1e-6
    # cost history: recorded per phase, never increasing, ends at the final cost
    h = sol.cost_history["full"]
    assert len(h) >= 1 and np.all(np.diff(h) <= 1e-12) and h[-1] == pytest.approx(sol.cost, abs=1e-12)
    assert sol.cost < 1e-12


def test_local_frame_without_enough_known_anchors():
    A, P, prob = scene(5, m=80)
    sol = solve(prob, Options(), known={0: A[0], 1: A[1]})
    assert sol.frame == "local" and any("need 3" in w for w in sol.warnings)
    # the local solution is right up to a rigid motion / reflection: pairwise distances agree
    dl = np.linalg.norm(sol.anchors[:, None] - sol.anchors[None], axis=2)
    dt = np.linalg.norm(A[:, None] - A[None], axis=2)
    assert np.max(np.abs(dl - dt)) < 1e-6


def test_mirror_ambiguity_resolved_by_known_anchors():
    A, P, prob = scene(21, m=100)
    M = mirror_matrix(2)
    known = [0, 1, 2]
    s1 = solve(prob, Options(seed=3), known={i: A[i] for i in known})
    s2 = solve(prob, Options(seed=3), known={i: A[i] @ M.T for i in known})   # the world seen in a mirror
    # the same local solution is used both times: exactly one of the two needs the reflection
    assert s1.alignment.mirrored != s2.alignment.mirrored
    assert np.max(np.abs(s1.anchors - A)) < 1e-6
    assert np.max(np.abs(s2.anchors - A @ M.T)) < 1e-6
    for s in (s1, s2):
        assert s.alignment.rms < 1e-6 < 0.1 < s.alignment.rms_other   # the rejected reflection fits badly


def test_too_few_points_is_a_clear_error():
    A, P, prob = scene(2, n=5, m=3)
    with pytest.raises(SelfLocError, match=r"M\(n,m\) = 2n \+ 2m - k = 2\*5 \+ 2\*3 - 15 = 1 > 0"):
        solve(prob, Options(), known={i: A[i] for i in range(3)})
    # m = 4 (thesis: "m must hold m >= 4") is solvable
    A, P, prob = scene(2, n=5, m=4)
    sol = solve(prob, Options(), known={i: A[i] for i in range(3)})
    assert sol.cost < 1e-10
    # an anchor seen by too few points, and too few anchors
    D = np.full((10, 4), 3.0)
    D[:8, 3] = np.nan
    with pytest.raises(SelfLocError, match="anchor #3 has only 2 ranges"):
        solve(Problem.from_matrix(D + np.arange(10)[:, None] * 0.1), Options())
    with pytest.raises(SelfLocError, match="at least 3 anchors"):
        solve(Problem.from_matrix(np.full((10, 2), 3.0)), Options())
    with pytest.raises(SelfLocError, match="only loss 'linear'"):
        solve(prob, Options(method="lm", loss="huber"))


def test_noisy_anchor_errors_match_the_cramer_rao_bound():
    """Known anchors held fixed (``known="fix"``): the estimator is efficient, so the Monte Carlo
    mean squared error of the unknown anchors matches trace(CRB) (J^T J)^-1 at the truth."""
    sigma, n, m, trials = 0.05, 5, 60, 24
    A, P, _ = scene(7, n=n, m=m)
    X = np.concatenate([A, P])
    fixed = [0, 1, 2]
    rng = np.random.default_rng(99)
    D0 = np.sqrt(np.sum((P[:, None] - A[None]) ** 2, axis=2))
    se_fix, se_align = [], []
    for _ in range(trials):
        D = D0 + rng.normal(scale=sigma, size=D0.shape)
        prob = Problem.from_matrix(D, 2, sigma=sigma)
        s_fix = solve(prob, Options(known="fix", n_starts=2), known={i: A[i] for i in fixed})
        s_al = solve(prob, Options(known="align", n_starts=2), X_init=X, known={i: A[i] for i in fixed})
        se_fix.append(np.sum((s_fix.anchors[3:] - A[3:]) ** 2, axis=1))
        se_align.append(np.sum((s_al.anchors[3:] - A[3:]) ** 2, axis=1))
    crb = crb_fixed(Problem.from_matrix(D0, 2, sigma=sigma), X, fixed)
    bound = np.array([np.trace(crb[i]) for i in (3, 4)])
    mse_fix = np.mean(se_fix, axis=0)
    mse_align = np.mean(se_align, axis=0)
    ratio = mse_fix.sum() / bound.sum()
    # 24 trials x 2 anchors x 2 coordinates: the MSE ratio's sampling spread is ~ +-0.3
    assert 0.6 < ratio < 1.5, (mse_fix, bound)
    # the thesis' transform-only use of the known anchors cannot beat the bound
    assert mse_align.sum() / bound.sum() > 0.8


def test_robust_loss_resists_outliers():
    sigma = 0.03
    A, P, prob = scene(4, n=6, m=120, sigma=sigma)
    rng = np.random.default_rng(1)
    bad = rng.random(len(prob.d)) < 0.08
    prob.d[bad] += rng.uniform(1.0, 3.0, bad.sum())          # NLOS-like positive excess
    known = {i: A[i] for i in range(3)}
    plain = solve(prob, Options(n_starts=2), known=known)
    robust = solve(prob, Options(loss="soft_l1", f_scale=3.0, n_starts=2), known=known)
    e_plain = np.linalg.norm(plain.anchors - A, axis=1).max()
    e_robust = np.linalg.norm(robust.anchors - A, axis=1).max()
    assert robust.method == "trf"
    assert e_robust < 0.05 < e_plain and e_robust < e_plain / 3


def test_sparse_jacobian_large_problem():
    A, P, prob = scene(8, n=8, m=1500, sigma=0.05, miss=0.1)
    sol = solve(prob, Options(), known={i: A[i] for i in range(3)})
    assert sol.method == "trf"             # too large for MINPACK's dense LM: sparse trust region
    assert np.linalg.norm(sol.anchors - A, axis=1).max() < 0.02
    used = sol.point_used
    err = np.linalg.norm(sol.points[used] - P[used], axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 0.1


def _inputs(seed=3, m=150, sigma=0.04):
    """Two tags' EstimatorInputs over 5 anchors (2D with known heights)."""
    rng = np.random.default_rng(seed)
    A = np.column_stack([rng.uniform(-5, 5, (5, 2)), rng.uniform(1.0, 1.2, 5)])
    out, paths = [], []
    for ti, h in enumerate((0.3, 0.5)):
        P = np.cumsum(rng.normal(scale=0.3, size=(m, 2)), axis=0)
        P -= P.mean(0)
        D = np.sqrt(np.sum((P[:, None] - A[None, :, :2]) ** 2, axis=2) + (A[None, :, 2] - h) ** 2)
        D += rng.normal(scale=sigma, size=D.shape)
        D[rng.random(D.shape) < 0.1] = np.nan
        T = np.arange(m) * 0.5
        out.append(api.EstimatorInput(tag=f"T{ti}", t_set=T, t_node=np.repeat(T[:, None], 5, 1), d=D,
                                      sigma=np.full(D.shape, sigma), anchors=A.copy(),
                                      anchor_known=np.ones(5, bool), anchor_ids=[f"a{i}" for i in range(5)],
                                      dimension=2, tag_height=h))
        paths.append(P)
    return A, out, paths


def test_estimator_api_multi_tag():
    A, inps, paths = _inputs()
    fn = api.get_algorithm("selfloc")
    assert api.info("selfloc").multi_tag and api.info("selfloc").params == ()
    res = fn(inps, {"known_anchors": ["a0", "a1", "a3"]})
    assert [r.tag for r in res] == ["T0", "T1"]
    for r, inp, P in zip(res, inps, paths):
        r.validate(inp)
        assert np.allclose(r.anchors_est, res[0].anchors_est)          # shared anchors
        assert np.allclose(r.anchors_est[:, 2], A[:, 2])
        assert np.all(np.isfinite(r.pos[:, :2])) and np.allclose(r.pos[:, 2], inp.tag_height)
        err = np.linalg.norm(r.pos[:, :2] - P[r.set_row], axis=1)
        assert np.sqrt(np.mean(err ** 2)) < 0.1
        st = r.status
        assert np.all(st[np.isnan(inp.d)] == api.MISSING)
        assert np.all((st[np.isfinite(inp.d)] == api.USED) | (st[np.isfinite(inp.d)] == api.NOT_PROCESSED))
        kk, jj = np.nonzero(st == api.USED)
        Ae = r.anchors_est
        pred = np.sqrt(np.sum((r.pos[np.searchsorted(r.set_row, kk), :2] - Ae[jj, :2]) ** 2, axis=1)
                       + (Ae[jj, 2] - inp.tag_height) ** 2)
        assert np.allclose(r.innovation[kk, jj], inp.d[kk, jj] - pred, atol=1e-9)
        assert r.cost_history and np.all(np.isfinite(r.cost_history))
        assert np.all(np.linalg.eigvalsh(r.cov_pos[:, :2, :2]) > 0)
    ex = res[0].extras
    assert ex["selfloc_known_anchors"] == "a0,a1,a3"
    assert max(ex[f"anchor_err_a{i}_m"] for i in (2, 4)) == pytest.approx(ex["selfloc_unknown_anchor_err_max_m"])
    assert ex["selfloc_unknown_anchor_err_max_m"] < 0.05
    # a single input works too
    one = fn(inps[0], {"known_anchors": ["a0", "a1", "a3"]})
    one.validate(inps[0])
    with pytest.raises(ValueError, match="unknown parameter 'knwon'"):
        fn(inps, {"knwon": "fix"})
    with pytest.raises(ValueError, match="needs >= 3 anchors with known positions"):
        fn(inps, {"known_anchors": ["a0", "a1"]})
    with pytest.raises(ValueError, match="not an anchor"):
        fn(inps, {"known_anchors": ["a0", "a1", "zz"]})
    with pytest.raises(ValueError, match="robust"):
        fn(inps, {"robust": "l1"})


def test_cli_end_to_end_on_a_simulated_experiment(cli, tmp_path):
    exp = tmp_path / "sim-selfloc"
    # the thesis' dwna walk of seed 5 (the walk this test always used): calibration-free
    # self-localization of a 150 m square from 200 points does not converge on every walk
    # (3-4 seeds in 8 end tens of metres off, cwna or dwna alike: see the closing note of issue 11)
    cli("simulate", exp, "--seed", "5", "--points", "200", "--no-bias", "--motion-model", "dwna")
    cfg = exp / "experiment.toml"
    text = cfg.read_text()
    default = ('algorithms = ["ekf-normal", "ekf-separated", "ekf-robust", "ekf-separated-robust", "rts", "batch", '
               '"batch-selfcal", "selfloc"]')
    assert default in text  # simulated experiments run the thesis' estimators, selfloc included
    cfg.write_text(text.replace(default, 'algorithms = ["selfloc", "ekf-normal"]')
                   + '\n[localize.selfloc]\nknown_anchors = ["0x1", "0x2", "0x3"]\n')
    cli("run", exp, "--set", "report.thesis_figures=true", "--set", 'report.formats=["png", "pdf", "tex"]')
    loc = json.loads((exp / "artifacts/localize/summary.json").read_text())
    est = loc["estimates"]["selfloc/T1"]
    assert est["selfloc_known_anchors"] == "0x1,0x2,0x3"
    # the 4th anchor (150 m square, Table 5.4 noise ~0.1 m) is found within a few decimetres
    assert est["anchor_err_0x4_m"] < 0.5
    import pyarrow.parquet as pq
    an = pq.read_table(exp / "artifacts/localize/anchors.parquet").to_pydict()
    rows = [i for i, a in enumerate(an["algorithm"]) if a == "selfloc"]
    assert len(rows) == 4
    scores = json.loads((exp / "artifacts/score/scores.json").read_text())
    key = next(k for k in scores if k.startswith("selfloc/"))
    assert scores[key]["rmse_m"] < 1.0
    rep = exp / "artifacts/report"
    page = (rep / "index.md").read_text()
    assert "Self-localization" in page
    for f in ("figures/selfloc_cost.png", "figures/selfloc_cost.pdf", "tables/selfloc_anchor_errors.md",
              "tables/selfloc_anchor_errors.tex"):
        assert (rep / f).stat().st_size > 500, f
    # Figures 7.6 / 7.7 come from an artifact of the localize stage (the report does not re-solve);
    # until localize writes it, the page says what is missing
    if not (exp / "artifacts/localize/selfloc_subsets.parquet").exists():
        assert "selfloc_subsets.parquet" in page and not (rep / "figures/selfloc_growing_m.png").exists()
    else:
        assert (rep / "figures/selfloc_growing_m.png").stat().st_size > 500


# ------------------------------------------------------------------------------- LIAS


def load_lias_csv(path: Path) -> np.ndarray:
    """Minimal LIAS loader (layout: datasets README): time, then 24 ranges a0-t0, a0-t1,
    a0-t2, a1-t0, ...; empty or 0.00 = missing. Returns (rows, 8 anchors, 3 tags)."""
    rows = []
    for line in path.read_text().splitlines():
        f = line.split(",")[1:25]
        v = [float(x) if x.strip() else np.nan for x in f] + [np.nan] * (24 - len(f))
        rows.append(v)
    R = np.array(rows)
    R[~(R > 0)] = np.nan
    return R.reshape(len(R), 8, 3)


def lias_anchors(readme: Path) -> np.ndarray:
    A = []
    for line in readme.read_text().splitlines():
        if line.startswith("| Anchor "):
            A.append([float(c) for c in line.strip("|").split("|")[1:4]])
    return np.array(A[:8])


LIAS_LEVER = np.array([[-0.0689, -0.1423, 0.0011], [-0.0750, 0.1402, 0.0016], [0.2034, 0.1451, -0.0008]])
LIAS_POSES = [(-0.019, -1.9298, -1.2368), (0.0230, 1.7393, -1.2132), (1.375, 1.7362, 1.2086),
              (0.322, -1.8708, 1.1814), (0.233, -0.0475, -0.0122)]   # Static/README.md, 8.14, deg 0
LIAS_TROLLEY_Z = 0.9724                                              # median motion-capture z


def lias_static_calibration(base: Path, A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per (anchor, tag) d_true = a1 d_meas + a2 from the 5 static poses (median range per pose)."""
    meas = np.zeros((5, 8, 3))
    true = np.zeros((5, 8, 3))
    for p, (yaw, x, y) in enumerate(LIAS_POSES):
        R = load_lias_csv(base / "Static" / "8.14" / f"UWB_static_exp_8_14_pos{p + 1}_deg_0.csv")
        meas[p] = np.nanmedian(R, axis=0)
        c, s_ = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
        tags = np.array([x, y, LIAS_TROLLEY_Z]) + LIAS_LEVER @ np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]]).T
        true[p] = np.linalg.norm(A[:, None, :] - tags[None], axis=2)
    a1 = np.zeros((8, 3))
    a2 = np.zeros((8, 3))
    for i in range(8):
        for t in range(3):
            a1[i, t], a2[i, t] = np.polyfit(meas[:, i, t], true[:, i, t], 1)
    return a1, a2


def _lias_problem(R: np.ndarray, A: np.ndarray) -> Problem:
    tag_z = LIAS_TROLLEY_Z + LIAS_LEVER[:, 2]
    ai, pi, dd = [], [], []
    for t in range(3):
        k, j = np.nonzero(np.isfinite(R[:, :, t]))
        ai.append(j)
        pi.append(t * len(R) + k)
        dd.append(R[k, j, t])
    return Problem(8, 3 * len(R), np.concatenate(ai), np.concatenate(pi), np.concatenate(dd), 2,
                   np.full(sum(map(len, dd)), 0.02), A[:, 2], np.repeat(tag_z, len(R)))


def test_lias_three_known_anchors(datasets):
    """LIAS 'fast', all 3 tags, only anchors a0, a2, a4 given; ranges read with this file's own loader.
    Bounds from the measured figures with a small margin: calibrated (static poses) 0.086 m -> < 0.10 m
    (the issue's goal); raw ranges 0.314 m -> < 0.40 m (thesis Table 7.1: 0.14-0.40 m)."""
    base = datasets / "lias-planar"
    A = lias_anchors(base / "Dynamic" / "README.md")
    assert A.shape == (8, 3)
    R = load_lias_csv(base / "Dynamic" / "UWB_dynamic_exp_fast.csv")[::5]          # 1 of every 5 rows
    a1, a2 = lias_static_calibration(base, A)
    assert np.all((a1 > 0.9) & (a1 < 1.05))
    known = [0, 2, 4]
    unknown = [i for i in range(8) if i not in known]
    errs = {}
    for name, RR in (("raw", R), ("calibrated", R * a1[None] + a2[None])):
        sol = solve(_lias_problem(RR, A), Options(), known={i: A[i, :2] for i in known})
        errs[name] = np.linalg.norm(sol.anchors - A[:, :2], axis=1)[unknown].max()
        assert sol.alignment.rms < sol.alignment.rms_other
    assert errs["calibrated"] < 0.10, errs
    assert errs["raw"] < 0.40, errs
    assert errs["calibrated"] < errs["raw"] / 2
