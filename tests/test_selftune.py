"""Self-tuning defaults (issue 11): the noise comes from the data, each estimator is held to
the Cramer-Rao bound of its own kind on the default path, robust variants never hurt,
initialisation from any stream, and the parameter record / loss module behind them.

Simulated data: uwbloc.core.simulate (continuous WNA walk, Table 5.4 noise, no bias). The
estimators are given the apply stage's fallback sigma (0.10 m, 3-4x the truth) and no
accel_sigma: what a new user without a calibration runs.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace

import numpy as np
import pytest

from conftest import run_cli_inprocess
from uwbloc.core import simulate
from uwbloc.core.estimators import api, kernels, losses, pcrlb
from uwbloc.core.estimators.api import EstimatorInput
from uwbloc.core.estimators.noise import identify_noise
from uwbloc.core.estimators.params import COMMON, DEFAULTS, OVERRIDES, FilterParams, variant

FALLBACK_SIGMA = 0.10


def _sim(seed: int, bias: bool = False, **kw):
    p = simulate.SimParams(seed=seed, bias=bias, **kw)
    s = simulate.simulate_localization(p)
    nodes = list(p.nodes)
    A = np.array([(list(s.anchors[n]) + [0.0, 0.0])[:3] for n in nodes])   # (x, y) or (x, y, z)
    n = len(s.t_package)
    tn = np.where(np.isfinite(s.d_meas), s.t_meas, np.nan)
    inp = EstimatorInput(tag="T1", t_set=s.t_package.copy(), t_node=tn, d=s.d_meas.copy(),
                         sigma=np.full((n, len(nodes)), FALLBACK_SIGMA), anchors=A,
                         anchor_known=np.ones(len(nodes), bool), anchor_ids=nodes, dimension=2, slot_s=p.slot_s,
                         set_index=np.arange(n))
    sim = simulate.describe(p)
    truth_at = pcrlb.truth_interpolator(sim, s.walk.t, s.walk.pos, s.walk.vel)
    return inp, s, sim, truth_at


def _default_path(inp, converge: bool = True):
    """What the localize stage does per tag with no settings: identify, then run."""
    ne = identify_noise(inp, {})
    assert ne is not None
    if converge:
        assert ne.converged
    return ne, ne.apply(inp)


def _pooled(rows):
    """sqrt(sum e^2 / sum bound) over the sets with a bound, pooled over seeds."""
    e = np.concatenate([r[0] for r in rows])
    b = np.concatenate([r[1] for r in rows])
    return float(np.sqrt(e.mean() / b.mean()))


# ----------------------------------------------------------------- parameters and losses
def test_every_algorithm_default_comes_from_the_parameter_record():
    api.load_algorithms()
    for name, over in OVERRIDES.items():
        assert variant(name, {}) == FilterParams(**{**{k: getattr(DEFAULTS, k) for k in over}, **over})
    from uwbloc.core.estimators import batch, rigid_body

    for k in COMMON:
        assert batch.BATCH_DEFAULTS[k] == getattr(DEFAULTS, k)
    assert rigid_body.DEFAULTS["accel_sigma"] == DEFAULTS.accel_sigma
    # a filter run with no parameters reports exactly the record's values
    inp, *_ = _sim(3, n_points=60)
    for name in OVERRIDES:
        res = api.get_algorithm(name)(inp, {})
        assert res.params == variant(name, {}).as_dict()
    with pytest.raises(ValueError, match="unknown filter parameter"):
        api.get_algorithm("ekf-normal")(inp, {"acel_sigma": 1.0})
    # the registry says what each estimator takes and which bound it is held to
    assert api.info("rts").bound == "smoother" and api.info("batch").bound == "smoother"
    assert api.info("ekf-separated").bound == "filter-separated" and api.info("selfloc").multi_tag


@pytest.mark.parametrize("loss", sorted(losses.CODES))
def test_numba_weights_equal_the_loss_module_and_psi_over_r(loss):
    r = np.linspace(-12, 12, 2401)
    c = losses.constant(loss)
    w_np = losses.weight(r, loss)
    w_nb = np.array([kernels.weight_nb(float(x), losses.code(loss), c) for x in r])
    np.testing.assert_allclose(w_nb, w_np, rtol=0, atol=1e-12)
    # w = rho'(r) / r, from the loss itself (central differences)
    h = 1e-5
    d = (losses.rho(r + h, loss) - losses.rho(r - h, loss)) / (2 * h)
    nz = np.abs(r) > 1e-3
    np.testing.assert_allclose(d[nz] / r[nz], w_np[nz], atol=2e-5)
    assert losses.rho(np.array([0.0]), loss)[0] == 0.0


# -------------------------------------------------------------------- identification
def test_noise_identified_from_the_data_within_10_percent():
    for seed in (11, 12, 13):
        inp, s, *_ = _sim(seed)
        ne, _ = _default_path(inp)
        true = np.array([s.params.sigma_m[a] for a in inp.anchor_ids])
        ratio = ne.sigma_m / true
        print(f"seed {seed}: sigma/true {np.round(ratio, 3)}, accel {ne.accel_sigma:.4f} "
              f"(simulated {s.params.accel_sigma_mps2}), {ne.iterations} iterations")
        assert np.all(np.abs(ratio - 1) < 0.10), ratio
        assert abs(ne.accel_sigma / s.params.accel_sigma_mps2 - 1) < 0.15
        # the reported uncertainty is a real standard error: identified - true within 5 of them
        assert np.all(np.abs(ne.sigma_m - true) < 5 * ne.sigma_se_m)
        assert 0 < ne.accel_se < 0.1 * ne.accel_sigma
        summ = ne.summary()
        json.dumps(summ)
        assert summ["identified"] == ["sigma", "accel"] and summ["method"].startswith("ML")
        assert not ne.capped.any() and not any(v["sigma_capped"] for v in summ["anchors"].values())


def test_an_anchors_sigma_is_held_within_the_ratio_bound_of_the_least_noisy():
    """noise._bounded: each anchor's sigma (its base sigma times its scale) at most
    SIGMA_RATIO_MAX times the least noisy anchor's; anchors without ranges neither bound nor
    get bounded; one anchor alone is left as it is."""
    from uwbloc.core.estimators.noise import SIGMA_RATIO_MAX, _bounded

    base = np.array([0.02, 0.04, 0.03, 0.05, np.nan])      # per-anchor sigmas of the input (a calibration)
    s = np.array([1.0, 0.6, 40.0, 3.0, 1.0])                # sigmas 0.02, 0.024, 1.2, 0.15
    n = np.array([500, 400, 450, 300, 0])
    got, held = _bounded(s, n, base)
    assert held.tolist() == [False, False, True, False, False]
    assert np.isclose(base[2] * got[2], SIGMA_RATIO_MAX * 0.02) and np.array_equal(got[[0, 1, 3, 4]], s[[0, 1, 3, 4]])
    n0 = n.copy()
    n0[0] = 0                                               # without ranges: the next least noisy bounds
    got, held = _bounded(s, n0, base)
    assert held.tolist() == [False, False, True, False, False] and np.isclose(base[2] * got[2], SIGMA_RATIO_MAX * 0.024)
    one = np.array([5, 0, 0, 0, 0])
    got, held = _bounded(s, one, base)
    assert not held.any() and np.array_equal(got, s)


def test_identification_keeps_a_calibration_shape_and_fixes_its_level():
    """A sigma model that grows with distance (a calibration's shape) at half the true level
    overall: the identified per-anchor scale brings it to the data's level."""
    inp, s, *_ = _sim(21)
    true = np.array([s.params.sigma_m[a] for a in inp.anchor_ids])
    d = np.nan_to_num(inp.d, nan=50.0)
    shape = 0.5 + d / np.nanmean(inp.d)                   # mean ~1.5, varying by range
    inp.sigma = 0.5 * true[None, :] * shape / 1.5
    ne = identify_noise(inp, {})
    eff = np.array([np.sqrt(np.nanmean((inp.sigma[:, j] * ne.scale[j]) ** 2)) for j in range(4)])
    print("scale", np.round(ne.scale, 3), "effective sigma / true", np.round(eff / true, 3))
    assert np.all(ne.scale > 1.5)                        # it was too small
    assert np.all(np.abs(eff / true - 1) < 0.2)


def test_identification_is_robust_to_nlos():
    inp, s, *_ = _sim(31, nlos_rate=0.1)
    ne, _ = _default_path(inp, converge=False)   # with NLOS the alternation may end at max_iters (reported)
    true = np.array([s.params.sigma_m[a] for a in inp.anchor_ids])
    print("NLOS 10 %: sigma/true", np.round(ne.sigma_m / true, 3), "outlier fraction", np.round(ne.outlier_fraction, 3),
          "converged", ne.converged)
    assert np.all(ne.sigma_m / true < 1.5)               # the plain EM estimate is several times the truth
    assert np.all(ne.outlier_fraction > 0.03)


# ------------------------------------------------------- the bound of each estimator's kind
def test_filter_bound_of_simultaneous_ranges_is_the_normal_form_bound():
    """Ranges taken at the set time (slot_s = 0): the causal bound at each set holds that set's
    ranges, so it equals the normal-form recursion (an independent implementation,
    pcrlb.bound_for_input) on the thesis' walk. It once recorded the bound before them (2x)."""
    inp, s, sim, truth_at = _sim(51, slot_s=0.0, motion_model="dwna")
    f = np.trace(pcrlb.kind_bounds(inp, truth_at, sim, {"init_vel_sigma": 1.0})["filter"], axis1=1, axis2=2)
    g = np.trace(pcrlb.bound_for_input(inp, truth_at, sim, {"init_vel_sigma": 1.0}, "normal"), axis1=1, axis2=2)
    ok = np.isfinite(f) & np.isfinite(g)
    assert ok.sum() > 900
    assert np.max(np.abs(f[ok] - g[ok]) / g[ok]) < 1e-9


def test_default_path_reaches_each_estimators_own_bound():
    """4 seeds pooled (the bench runs 10 through the CLI): filters against the causal PCRLB,
    smoothers against the fixed-interval bound, both along the simulation's true process."""
    algs = {"ekf-separated": "filter", "rts": "smoother", "batch": "smoother", "batch-selfcal": "smoother"}
    rows = {a: [] for a in algs}
    for seed in (41, 42, 43, 44):
        inp, s, sim, truth_at = _sim(seed)
        ne, inp2 = _default_path(inp)
        B = pcrlb.kind_bounds(inp2, truth_at, sim, {"init_vel_sigma": DEFAULTS.init_vel_sigma})
        for alg, kind in algs.items():
            prm = {"accel_sigma": ne.accel_sigma_continuous if alg.startswith("batch") else ne.accel_sigma}
            res = api.get_algorithm(alg)(inp2, prm)
            tr = np.trace(B[kind], axis1=1, axis2=2)[res.set_row]
            ok = np.isfinite(tr)
            e2 = np.sum((res.pos[:, :2] - truth_at(res.t)) ** 2, axis=1)
            rows[alg].append((e2[ok], tr[ok]))
    ratios = {a: _pooled(r) for a, r in rows.items()}
    print("RMSE / own bound:", {a: round(v, 3) for a, v in ratios.items()})
    assert 0.9 < ratios["ekf-separated"] <= 1.05
    assert 0.9 < ratios["rts"] <= 1.05
    assert 0.9 < ratios["batch"] <= 1.05
    assert ratios["batch-selfcal"] <= 1.10
    # the smoothing bound is the tighter one, as it must be
    inp, s, sim, truth_at = _sim(41)
    B = pcrlb.kind_bounds(inp, truth_at, sim, {"init_vel_sigma": 1.0})
    ok = np.isfinite(np.trace(B["filter"], axis1=1, axis2=2))
    assert np.all(np.trace(B["smoother"], axis1=1, axis2=2)[ok] <= np.trace(B["filter"], axis1=1, axis2=2)[ok] + 1e-15)


def test_robust_variants_never_hurt_and_help_under_nlos():
    pairs = (("ekf-robust", "ekf-normal", dict(slot_s=0.0)), ("ekf-separated-robust", "ekf-separated", {}))
    for robust, plain, kw in pairs:
        clean_r, clean_p, nlos_r, nlos_p, bound = [], [], [], [], []
        for seed in (51, 52, 53, 54):
            for nl, acc_r, acc_p in ((0.0, clean_r, clean_p), (0.1, nlos_r, nlos_p)):
                inp, s, sim, truth_at = _sim(seed, nlos_rate=nl, **kw)
                ne, inp2 = _default_path(inp, converge=nl == 0.0)
                if nl == 0.0:
                    B = pcrlb.kind_bounds(inp2, truth_at, sim, {"init_vel_sigma": 1.0})["filter"]
                    bound.append(np.trace(B, axis1=1, axis2=2))
                for alg, acc in ((robust, acc_r), (plain, acc_p)):
                    res = api.get_algorithm(alg)(inp2, {"accel_sigma": ne.accel_sigma})
                    acc.append(np.sum((res.pos[:, :2] - truth_at(res.t)) ** 2, axis=1))
        rm = lambda v: float(np.sqrt(np.mean(np.concatenate(v))))  # noqa: E731
        b = float(np.sqrt(np.nanmean(np.concatenate(bound))))
        print(f"{robust}: clean {rm(clean_r) / rm(clean_p):.3f}x {plain}; NLOS {rm(nlos_r) / b:.2f}x clean bound "
              f"({plain} {rm(nlos_p) / b:.1f}x)")
        assert rm(clean_r) <= 1.02 * rm(clean_p)
        # measured (4 seeds): ekf-robust (slots 0 ms) 1.017x clean, 1.27x the clean bound under
        # NLOS (ekf-normal 16.8x); ekf-separated-robust 1.001x clean, 1.43x under NLOS
        # (ekf-separated 16.6x). Before the set weights (robust_set) and the contaminated-Gaussian
        # accel likelihood, ekf-separated-robust was 7.45x: a lone range was judged alone, and
        # the NLOS excesses inflated the identified accel_sigma 4-5x
        assert rm(nlos_r) < 0.5 * rm(nlos_p)
        assert rm(nlos_r) <= 1.5 * b


# ----------------------------------------------------------------- initialisation
def _one_range_per_set(inp: EstimatorInput) -> EstimatorInput:
    """Every range its own set at its own time (individually stamped ranges)."""
    ks, js = np.nonzero(np.isfinite(inp.d))
    t = inp.t_node[ks, js]
    o = np.argsort(t, kind="stable")
    ks, js, t = ks[o], js[o], t[o]
    m, N = len(ks), inp.n_anchors
    d = np.full((m, N), np.nan)
    tn = np.full((m, N), np.nan)
    sg = np.full((m, N), np.nan)
    d[np.arange(m), js] = inp.d[ks, js]
    tn[np.arange(m), js] = t
    sg[np.arange(m), js] = inp.sigma[ks, js]
    return EstimatorInput(tag=inp.tag, t_set=t.copy(), t_node=tn, d=d, sigma=sg, anchors=inp.anchors,
                          anchor_known=inp.anchor_known, anchor_ids=inp.anchor_ids, dimension=inp.dimension,
                          slot_s=0.0, set_index=np.arange(m))


def test_every_estimator_starts_within_2_s_from_one_range_per_set_and_in_bounded_time():
    inp, s, sim, truth_at = _sim(61, n_points=300)
    one = _one_range_per_set(inp)
    assert np.all(np.isfinite(one.d).sum(axis=1) == 1)
    t0 = float(np.nanmin(one.t_node))
    ne, one2 = _default_path(one)
    times = {}
    for alg in ("ekf-normal", "ekf-separated", "ekf-robust", "ekf-separated-robust", "rts", "batch"):
        tic = time.perf_counter()
        res = api.get_algorithm(alg)(one2, {"accel_sigma": ne.accel_sigma})
        times[alg] = time.perf_counter() - tic
        assert len(res.t), alg
        assert res.t[0] - t0 <= 2.0, (alg, res.t[0] - t0)
        if alg.startswith("ekf") or alg == "rts":
            assert res.extras["init"].startswith("window") and res.extras["init_tries"] <= DEFAULTS.init_max_tries
        err = np.sqrt(np.mean(np.sum((res.pos[:, :2] - truth_at(res.t)) ** 2, axis=1)))
        assert err < 0.3, (alg, err)
    print("one range per set:", {a: round(v, 2) for a, v in times.items()})


def test_initialisation_gives_up_in_bounded_attempts():
    """A stream that never fixes a position (only 2 anchors) ends after init_max_tries, with
    no estimate, instead of retrying at every set."""
    inp, *_ = _sim(62, n_points=400)
    inp.d[:, 2:] = np.nan
    res = api.get_algorithm("ekf-separated")(inp, {"init_max_tries": 7})
    assert len(res.t) == 0 and res.extras == {"initialised": False}


# ----------------------------------------------------------------- the CLI default path
def test_cli_default_path_identifies_checks_and_scores_against_own_bound(cli, tmp_path):
    exp = tmp_path / "sim"
    cli("simulate", exp, "--seed", "71", "--no-bias", "--points", "500")
    cli("run", exp, "--until", "score")
    loc = json.loads((exp / "artifacts/localize/summary.json").read_text())
    nz = loc["noise"]["T1"]
    assert nz["identified"] == ["sigma", "accel"] and nz["converged"]
    simtab = __import__("tomllib").loads((exp / "experiment.toml").read_text())["simulation"]
    for a, v in nz["anchors"].items():
        assert abs(v["sigma_m"] / simtab["sigma_m"][a] - 1) < 0.15, (a, v)
    assert loc["estimates"]["ekf-separated/T1"]["nis_consistent"] is True
    sc = json.loads((exp / "artifacts/score/scores.json").read_text())
    assert sc["ekf-separated/T1"]["pcrlb_kind"] == "filter"
    assert sc["rts/T1"]["pcrlb_kind"] == "smoother" and sc["batch/T1"]["pcrlb_kind"] == "smoother"
    assert "pcrlb_kind" not in sc["selfloc/T1"]
    for k in ("ekf-separated/T1", "rts/T1", "batch/T1"):
        print(k, round(sc[k]["ratio"], 3))
        assert 0.85 < sc[k]["ratio"] < 1.15    # one seed of 500 sets: the bench pools 10
    assert loc["tuning"] == {}                 # tuning is off: the grid does not run
    # batch-selfcal's offset/scale prior came from the run (no calibration: the common parts too),
    # and the printed table says so
    pr = loc["estimates"]["batch-selfcal/T1"]["nuisance_prior"]
    both = "anchor_bias_sigma, anchor_bias_common_sigma, anchor_scale_sigma, anchor_scale_common_sigma"
    assert pr["identified"] == both and pr["rounds"] >= 1
    from uwbloc.pipeline.localize import _table
    rows = dict(_table(loc))
    assert f"{both} from the run" in rows["prior batch-selfcal/T1"]
    assert f"{1e3 * pr['anchor_bias_sigma']:.2f} mm" in rows["prior batch-selfcal/T1"]


def test_cli_warns_when_the_written_noise_is_off(cli, tmp_path):
    exp = tmp_path / "sim"
    cli("simulate", exp, "--seed", "72", "--no-bias", "--points", "300")
    cli("run", exp, "--until", "apply")
    # in this process (run_cli_inprocess: the same main() and stage; one process start saved)
    run_cli_inprocess("localize", exp, "--set", "r_factor=9", "-a", "ekf-separated")
    loc = json.loads((exp / "artifacts/localize/summary.json").read_text())
    assert "sigma" not in loc["noise"]["T1"]["identified"]     # r_factor written: R is the user's
    assert any("ekf-separated/T1: NIS per dof" in w and "over-stated" in w for w in loc.get("warnings", []))


def test_a_low_nis_after_the_colored_inflation_is_explained_not_blamed_on_the_user():
    """localize's NIS warning: after noise.py inflated R for correlated range errors (Hanyang:
    rho up to 0.87, NIS per dof 0.098) the cause named is that inflation and its anchors, not
    "a written sigma_m"; without an inflation (or without an identification) it is the
    over-stated written noise."""
    from types import SimpleNamespace

    import numpy as np

    from uwbloc.pipeline.localize import _low_nis_cause

    colored = SimpleNamespace(anchor_ids=["3", "5"], inflation=np.array([7.5, 1.0]), rho=np.array([0.87, 0.01]))
    msg = _low_nis_cause(colored)
    assert "correlated" in msg and "3 (rho 0.87)" in msg and "5 (rho" not in msg and "written" not in msg
    white = SimpleNamespace(anchor_ids=["3"], inflation=np.array([1.0]), rho=np.array([0.01]))
    for n in (white, None, SimpleNamespace(anchor_ids=["3"], inflation=None, rho=None)):
        assert "over-stated" in _low_nis_cause(n)


@pytest.mark.parametrize("seed", [202, 1004])
def test_an_uncalibrated_bias_does_not_run_an_anchors_sigma_away(cli, tmp_path, seed):
    """`uwbloc simulate` with its Table 5.3 bias (up to 5 % of the range) and no calibration,
    the self-calibration switched off (``[localize] self_calibrate = "off"``): the ranges
    disagree by metres in a 150 m square, which no filter removes. Without the ratio bound the
    identification ran two anchors' sigma up to ~18 m (100 iterations, no convergence), the
    filters rested on the other two, on one line, and ekf-normal took the mirror solution: 182 m
    RMSE. Bounded, every anchor is used: the error is the bias's, a few metres, and the run says
    which sigmas were held and why. Seed 1004: every filter started from a relaxed initial fit
    9.6 m off with a 0.14 m std and ended 230 m off; with the relaxed start's covariance scaled by
    its residuals (filtering._relaxed_cov), 3-4 m."""
    exp = tmp_path / "biased"
    cli("simulate", exp, "--seed", str(seed))
    cfg = exp / "experiment.toml"
    cfg.write_text(cfg.read_text().replace(
        'algorithms = ["ekf-normal", "ekf-separated", "ekf-robust", "ekf-separated-robust", "rts", "batch", '
        '"batch-selfcal", "selfloc"]', 'algorithms = ["ekf-normal", "ekf-separated", "ekf-robust", "batch-selfcal"]\n'
        'self_calibrate = "off"'))
    run_cli_inprocess("run", exp, "--until", "score", "-q")
    loc = json.loads((exp / "artifacts/localize/summary.json").read_text())
    assert loc["self_calibration"] == {}
    held = [a for a, v in loc["noise"]["T1"]["anchors"].items() if v["sigma_capped"]]
    assert held and any("was held at 10 times the least noisy" in w for w in loc["warnings"])
    sc = json.loads((exp / "artifacts/score/scores.json").read_text())
    for k in ("ekf-normal/T1", "ekf-separated/T1", "ekf-robust/T1"):
        print(k, round(sc[k]["rmse_m"], 3), held)
        assert sc[k]["rmse_m"] < 15.0, (k, sc[k]["rmse_m"])
    # batch-selfcal estimates the bias (at c0496d1 + this: 0.041 m for seed 202, 0.075 m for 1004)
    print("batch-selfcal/T1", round(sc["batch-selfcal/T1"]["rmse_m"], 3))
    assert sc["batch-selfcal/T1"]["rmse_m"] < 0.5


@pytest.mark.parametrize("anchors", [4, 6])
def test_uncalibrated_runs_self_calibrate_every_estimator(cli, tmp_path, anchors):
    """The defaults on an uncalibrated recording (`uwbloc simulate` with its Table 5.3 bias: per-
    anchor offsets up to 0.7 m and scales up to 7 %, no calibration): the stage self-calibrates
    each tag (batch-selfcal, its common offset and scale identified too since nothing upstream
    fixed them) and every estimator runs on the corrected ranges. Before, in the 150 m square,
    the filters, rts and batch ended 5-8 m off (100-400x their bounds); with 6 anchors batch-
    selfcal itself stalled in a wrong minimum 1.5 m off (the common scale, -2.4 % there, held
    by a 1e-3 prior). The self-calibration is batch-selfcal's own solve, reported once, and with
    ``self_calibrate = "off"`` the filters are bias-limited again."""
    runs = {}
    for mode in ("auto", "off"):
        exp = tmp_path / mode
        cli("simulate", exp, "--seed", str(4200 + anchors), "--anchors", str(anchors), "--points", "600")
        cfg = exp / "experiment.toml"
        txt = cfg.read_text()
        i = txt.index("algorithms = [")
        cfg.write_text(txt[:i] + 'algorithms = ["ekf-separated", "rts", "batch-selfcal"]\n'
                       f'self_calibrate = "{mode}"' + txt[txt.index("]", i) + 1:])
        run_cli_inprocess("run", exp, "--until", "score", "-q")
        runs[mode] = (json.loads((exp / "artifacts/localize/summary.json").read_text()),
                      json.loads((exp / "artifacts/score/scores.json").read_text()))
    loc, sc = runs["auto"]
    rec = loc["self_calibration"]["T1"]
    assert rec["method"] == "batch-selfcal" and rec["whole_tag"] and rec["sets"] == 600
    est = loc["estimates"]["batch-selfcal/T1"]
    assert rec["anchor_bias_m"] == est["anchor_bias_m"] and rec["anchor_scale"] == est["anchor_scale"]
    pr = est["nuisance_prior"]["identified"]
    assert "anchor_bias_common_sigma" in pr and "anchor_scale_common_sigma" in pr
    assert not any(v["sigma_capped"] for v in loc["noise"]["T1"]["anchors"].values())
    from uwbloc.pipeline.localize import _table
    assert "batch-selfcal on 600 sets (the whole tag)" in dict(_table(loc))["self-calibration T1"]
    for k in ("ekf-separated/T1", "rts/T1", "batch-selfcal/T1"):
        print(anchors, k, round(sc[k]["rmse_m"], 4), round(sc[k]["ratio"], 3), "off:",
              round(runs["off"][1][k]["rmse_m"], 4), round(runs["off"][1][k]["ratio"], 3))
        assert sc[k]["ratio"] < 3.0, k
    assert runs["off"][1]["ekf-separated/T1"]["ratio"] > 20.0


def test_the_common_offset_and_scale_are_identified_only_without_a_calibration():
    from types import SimpleNamespace

    from uwbloc.core.estimators.batch import HYPER, _free_hyper

    prob = SimpleNamespace(nb=4, ns=4)
    assert [HYPER[i] for i in _free_hyper(prob, {})] == ["anchor_bias_sigma", "anchor_scale_sigma"]
    assert [HYPER[i] for i in _free_hyper(prob, {"calibrated": True})] == ["anchor_bias_sigma", "anchor_scale_sigma"]
    assert [HYPER[i] for i in _free_hyper(prob, {"calibrated": False})] == list(HYPER)
    written = {"calibrated": False, "anchor_scale_common_sigma": 0.01}
    assert [HYPER[i] for i in _free_hyper(prob, written)] == list(HYPER[:3])
    assert _free_hyper(SimpleNamespace(nb=0, ns=4), {"calibrated": False}) == (2, 3)


def test_a_self_calibrated_range_stays_a_range():
    """A range the correction would take to zero or below (the tag at the anchor) is kept at
    SELFCAL_MIN_RANGE_M: the estimators and the bound see the ranges they saw uncorrected."""
    from uwbloc.pipeline.localize import SELFCAL_MIN_RANGE_M, self_corrected

    inp, *_ = _sim(5, n_points=50)
    inp.d[3, 1] = 0.2
    bias, scale = np.array([0.1, 0.5, -0.2, 0.0]), np.array([0.01, 0.0, -0.02, 0.0])
    out = self_corrected(inp, bias, scale)
    assert np.array_equal(out.valid(), inp.valid())
    assert out.d[3, 1] == SELFCAL_MIN_RANGE_M
    ok = inp.valid()
    ok[3, 1] = False
    want = (inp.d - bias) / (1 + scale)
    assert np.allclose(out.d[ok], want[ok])


def _selfcal_only(exp, extra: str = "") -> None:
    cfg = exp / "experiment.toml"
    txt = cfg.read_text()
    i = txt.index("algorithms = [")
    j = txt.index("]", i)
    cfg.write_text(txt[:i] + 'algorithms = ["batch-selfcal"]' + txt[j + 1:] + extra)


def test_batch_selfcal_identifies_the_noise_again_under_its_offsets_and_scales(cli, tmp_path):
    """A fresh 3-8 m calibration used in a 150 m square: its scale errors (a few 1e-4, 2-3
    standard errors on some anchors) leave several centimetres of range error at 100 m, which
    the stage's noise identification reads as noise (sigma several times the calibration's,
    correlated over time). batch-selfcal estimates those offsets and scales; identified again on
    the corrected ranges, the noise is the simulated one and the smoother gets near its bound.
    A noise the user writes for it ([localize.batch-selfcal] identify_sigma/identify_accel =
    false) is left alone."""
    cli("simulate", tmp_path / "cal", "--calibration", "--seed", "3001")
    runs = {}
    for name, extra in (("default", ""),
                        ("off", "\n[localize.batch-selfcal]\nidentify_sigma = false\nidentify_accel = false\n")):
        exp = tmp_path / name
        cli("simulate", exp, "--seed", "3101", "--calibration-ref", "../cal")
        _selfcal_only(exp, extra)
        run_cli_inprocess("run", exp, "--until", "score", "-q")
        loc = json.loads((exp / "artifacts/localize/summary.json").read_text())
        sc = json.loads((exp / "artifacts/score/scores.json").read_text())
        runs[name] = (loc, sc["batch-selfcal/T1"])
        print(name, round(sc["batch-selfcal/T1"]["rmse_m"], 4), round(sc["batch-selfcal/T1"]["ratio"], 3))
    loc, sc = runs["default"]
    est = loc["estimates"]["batch-selfcal/T1"]
    nr = est["noise_reidentified"]
    assert nr["identified"] == "sigma, accel" and nr["solves"] >= 1 and nr["last_change"] <= 0.05
    sim = __import__("tomllib").loads((tmp_path / "default/experiment.toml").read_text())["simulation"]
    for a, s in est["noise_sigma_m"].items():
        stage = loc["noise"]["T1"]["anchors"][a]["sigma_m"]
        print(a, round(stage, 4), "->", round(s, 4), "simulated", sim["sigma_m"][a])
        assert abs(s / sim["sigma_m"][a] - 1) < 0.25 < stage / sim["sigma_m"][a] - 1
    assert sc["ratio"] < 1.2 < runs["off"][1]["ratio"]
    assert "noise_reidentified" not in runs["off"][0]["estimates"]["batch-selfcal/T1"]


def test_without_offsets_the_noise_rounds_end_at_the_stages_noise():
    """No bias in the data: batch-selfcal starts from a common sigma level (pooled_sigma), the
    ranges corrected by its (near-zero) offsets give back the stage's per-anchor sigmas, and
    the estimate is the one it gives with the stage's noise and no rounds, to well within
    its own error."""
    from uwbloc.core.estimators.batch import corrected_ranges

    inp, s, sim, truth_at = _sim(73, n_points=300)
    ne, inp = _default_path(inp)
    prm = {"accel_sigma": ne.accel_sigma_continuous}
    on = api.get_algorithm("batch-selfcal")(inp, {**prm, "identify_sigma": True, "identify_accel": True})
    off = api.get_algorithm("batch-selfcal")(inp, prm)
    nr = on.extras["noise_reidentified"]
    assert nr["last_change"] <= 0.05 and nr["rounds"] <= 3 and "noise_reidentified" not in off.extras
    valid = inp.valid()
    for j, a in enumerate(inp.anchor_ids):
        stage = float(np.median(inp.sigma[valid[:, j], j]))
        print(a, round(stage, 4), round(on.extras["noise_sigma_m"][a], 4))
        assert abs(on.extras["noise_sigma_m"][a] / stage - 1) < 0.05
    dp = np.linalg.norm(on.pos[:, :2] - off.pos[:, :2], axis=1)
    err = np.linalg.norm(off.pos[:, :2] - truth_at(off.t), axis=1)
    print("largest move", round(float(dp.max()), 5), "m; rmse", round(float(np.sqrt(np.mean(err ** 2))), 4))
    assert float(np.sqrt(np.mean(dp ** 2))) < 0.1 * float(np.sqrt(np.mean(err ** 2)))
    # the correction inverts the model d = (1 + s) r + b
    b, sc = np.array([0.1, -0.2, 0.0, 0.3]), np.array([1e-3, 0.0, -2e-3, 5e-4])
    r = inp.d
    back = corrected_ranges(replace(inp, d=(1.0 + sc) * r + b), b, sc)
    assert np.allclose(back.d, r, equal_nan=True, rtol=0, atol=1e-12)


def test_a_relaxed_start_carries_the_scatter_its_residuals_show():
    """No calibration (the Table 5.3 bias: metres at 100 m) and the apply stage's fallback
    sigma (0.1 m): no initial fit passes its residual test, and the best one starts the filter
    (relaxed) metres off. Its position covariance is the fit's scaled by its residual per
    degree of freedom (the a-posteriori variance of unit weight), the velocity's is left.
    Before, seed 1004 started 9.6 m off with a 0.14 m std, and every filter ended 230 m off
    (the CLI test above)."""
    from uwbloc.core.estimators.filtering import _relaxed_cov, initial_state
    from uwbloc.core.estimators.ranging import vertical_offsets

    inp, s, sim, truth_at = _sim(1004, bias=True)
    ini = initial_state(inp, variant("ekf-separated-robust", {"robust_set": False}),
                        vertical_offsets(inp.anchors, 2, None))
    assert ini is not None and ini.relaxed
    err = ini.x0[:2] - truth_at(np.array([ini.t]))[0]
    print(np.round(err, 2), np.round(np.sqrt(np.diag(ini.P0[:2, :2])), 2))
    assert np.all(np.sqrt(np.diag(ini.P0[:2, :2])) > 0.25)    # unscaled: 0.14 and 0.07 m
    P = np.array([[0.04, 0.01, 0.002, 0.0], [0.01, 0.02, 0.0, 0.001], [0.002, 0.0, 1.0, 0.0], [0.0, 0.001, 0.0, 1.0]])
    Q = _relaxed_cov(P, 25.0, 2)
    assert np.allclose(Q[:2, :2], 25 * P[:2, :2]) and np.allclose(Q[2:, 2:], P[2:, 2:])
    assert np.allclose(Q[:2, 2:], 5 * P[:2, 2:]) and np.all(np.linalg.eigvalsh(Q) > 0)
    assert np.array_equal(_relaxed_cov(P, 0.3, 2), P)    # a residual below its sigmas: as fitted


# ----------------------------------------------------------------- manoeuvres and the set-time model
def _one_set(prior_offset, outliers=(), m=8):
    """``m`` of 8 anchors around a 30 m room, one set of ranges 30 ms apart from a tag at rest
    at (10, 12), the prior a converged filter's (5 mm, 1 cm/s) moved by ``prior_offset`` (m, x),
    the ranges of ``outliers`` 1.0 m long."""
    from uwbloc.core.estimators import kernels

    A = np.array([[0, 0], [15, 0], [30, 0], [30, 15], [30, 30], [15, 30], [0, 30], [0, 15]], float)[:m]
    truth = np.array([10.0, 12.0])
    rng = np.random.default_rng(3)
    m = len(A)
    t_ep = 0.03 * np.arange(1, m + 1)
    d = np.linalg.norm(A - truth, axis=1) + 0.025 * rng.normal(size=m)
    for j in outliers:
        d[j] += 1.0
    x = np.r_[truth + [prior_offset, 0.0], 0.0, 0.0]
    P = np.diag([0.005 ** 2, 0.005 ** 2, 0.01 ** 2, 0.01 ** 2])
    w = np.ones(m)
    lam = kernels.set_weights_nb(x, P, 0.0, t_ep, np.arange(m + 1, dtype=np.int64), 0, m, np.arange(m),
                                 d, np.full(m, 0.025 ** 2), np.c_[A, np.zeros(m)], np.zeros(m), 2, 0.07, 1,
                                 losses.code("hampel"), losses.constant("hampel", None), 5, w)
    return lam, w


def test_a_set_that_agrees_with_itself_overrules_a_wrong_prior_and_outliers_do_not():
    """kernels.set_weights_nb: a prior 0.3 m off (a turn the motion model did not predict: 60
    prior sigmas) with 8 consistent ranges -> the prior is widened (lam < 1) and most ranges
    keep their weight, where the tight prior alone rejects most; with the prior right and 2 of
    the 8 ranges 1 m long (NLOS) -> the prior stays (lam = 1) and just those two are
    down-weighted; and a set of no more ranges than the state has dimensions (4 in 2D) never
    overrules its prior."""
    lam, w = _one_set(0.3)
    assert lam < 0.1 and np.sum(w >= 0.5) > 4, (lam, w)
    lam, w = _one_set(0.0, outliers=(1, 4))
    assert lam == 1.0 and np.all(w[[1, 4]] < 0.5) and np.all(np.delete(w, [1, 4]) >= 0.5), (lam, w)
    lam, w = _one_set(0.3, m=4)
    assert lam == 1.0 and np.sum(w >= 0.5) < 2, (lam, w)


def test_the_normal_form_identifies_its_own_range_noise_level():
    """noise.set_time_r_factor: the normal form's misfit (a set's ranges taken at the set's
    time) is its own R; about 1 when the ranges of a set are simultaneous, several times that
    for a fast tag (about 2.5 m/s) whose ranges are 60 ms apart (at 30 ms, 3 m/s: 1.16, the
    misfit mostly left to the outlier part of the likelihood)."""
    from uwbloc.core.estimators.noise import set_time_r_factor

    rf = {}
    for name, kw in (("simultaneous", dict(slot_s=0.0)), ("fast", dict(accel_sigma_mps2=0.3, boundary="reflect", area_m=40.0, n_points=400, slot_s=0.06))):
        inp, *_ = _sim(81, **kw)
        ne, inp2 = _default_path(inp, converge=False)
        rf[name] = set_time_r_factor(inp2, variant("ekf-robust", {"accel_sigma": ne.accel_sigma}))
    print(rf)
    assert 1.0 <= rf["simultaneous"] < 1.3 and rf["fast"] > 3.0, rf


def test_cli_robust_variants_keep_up_with_the_plain_ones_at_walls(cli, tmp_path):
    """The default path through the CLI on a fast tag reflected at a room's walls (an
    instantaneous turn no constant-velocity model predicts), 6 anchors at heights: ekf-robust,
    run with the normal form's own R (set_time_r_factor), within 1.3x ekf-normal. Before it,
    ekf-robust diverged on such runs (seed 12020, 40 m room: 84.8 m RMSE against 0.66 m; this
    seed: 1.67 against 0.61 m). Not asserted, as it still fails here: ekf-separated-robust on
    this seed, 12.7 m against 0.59 m for ekf-separated (25.8 m before the re-acquisition's
    changes: kernels.set_start_nb, reacquire_nb)."""
    exp = tmp_path / "walls"
    cli("simulate", exp, "--seed", "12081", "--no-bias", "--anchors", "6", "--tag-height", "1.2", "--area", "40",
        "--boundary", "reflect", "--points", "400")
    cli("run", exp, "--until", "score", "--set",
        'localize.algorithms=["ekf-normal","ekf-robust","ekf-separated","ekf-separated-robust"]')
    sc = json.loads((exp / "artifacts/score/scores.json").read_text())
    loc = json.loads((exp / "artifacts/localize/summary.json").read_text())
    r = {k.split("/")[0]: v["rmse_m"] for k, v in sc.items() if isinstance(v, dict) and "rmse_m" in v}
    print(r, loc["noise"]["T1"]["set_time_r_factor"])
    assert loc["noise"]["T1"]["set_time_r_factor"] > 1.0
    assert r["ekf-robust"] <= 1.3 * r["ekf-normal"], r


def test_a_lost_filter_reacquires_at_the_sets_own_robust_fit_and_an_outlier_does_not_move_it():
    """kernels.reacquire_nb on one set of 8 ranges from (10, 12) in a 30 m room: a state 60 m
    off (beyond the 10 m widening) moves to within centimetres of the truth; a state 0.3 m off
    with one range 50 m long (a heavy NLOS excess, which drags a least-squares fit metres away)
    stays where it was, its prior only widened; and a set of 4 ranges never moves it."""
    from uwbloc.core.estimators import kernels

    A = np.array([[0, 0], [15, 0], [30, 0], [30, 15], [30, 30], [15, 30], [0, 30], [0, 15]], float)
    truth = np.array([10.0, 12.0])
    rng = np.random.default_rng(4)
    d0 = np.linalg.norm(A - truth, axis=1) + 0.025 * rng.normal(size=8)

    def run(start, d, m=8):
        x = np.r_[start, 0.0, 0.0]
        P = np.diag([0.05 ** 2, 0.05 ** 2, 0.1 ** 2, 0.1 ** 2])
        kernels.reacquire_nb(x, P, np.arange(m + 1, dtype=np.int64), 0, m, np.arange(m),
                             d[:m].copy(), np.full(m, 0.025 ** 2), np.c_[A, np.zeros(8)], np.zeros(8), 2, 100.0, 1.0,
                             losses.code("hampel"), losses.constant("hampel", None))
        return x, P

    x, P = run(truth + [60.0, -20.0], d0)
    assert np.linalg.norm(x[:2] - truth) < 0.05 and P[0, 0] > 100.0, x
    bad = d0.copy()
    bad[3] += 50.0
    x, P = run(truth + [0.3, 0.0], bad)
    assert np.allclose(x[:2], truth + [0.3, 0.0]) and P[0, 0] > 100.0, x
    x, _ = run(truth + [60.0, -20.0], d0, m=4)
    assert np.allclose(x[:2], truth + [60.0, -20.0])
