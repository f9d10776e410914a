"""Helpers for the estimator tests: simulated experiments (uwbloc.core.simulate) as
estimator inputs, and the RMSE / bound figures over many seeds."""

from __future__ import annotations

import numpy as np

from uwbloc.core import simulate
from uwbloc.core.estimators import pcrlb
from uwbloc.core.estimators.api import EstimatorInput, get_algorithm


def sim_input(seed: int, **kw) -> tuple[EstimatorInput, simulate.LocalizationSim]:
    p = simulate.SimParams(seed=seed, bias=False, **kw)
    s = simulate.simulate_localization(p)
    nodes = list(p.nodes)
    A = np.array([(list(s.anchors[n]) + [0.0, 0.0])[:3] for n in nodes])   # (x, y) or (x, y, z)
    n = len(s.t_package)
    sig = np.tile([p.sigma_m[x] for x in nodes], (n, 1))
    tn = np.where(np.isfinite(s.d_meas), s.t_meas, np.nan)
    inp = EstimatorInput(tag="T1", t_set=s.t_package.copy(), t_node=tn, d=s.d_meas.copy(), sigma=sig, anchors=A,
                         anchor_known=np.ones(len(nodes), bool), anchor_ids=nodes, dimension=2,
                         slot_s=p.slot_s, set_index=np.arange(n))
    return inp, s


def seeds_figures(algs: dict[str, dict], n_seeds: int = 20, form: str = "normal", **simkw) -> dict[str, float]:
    """RMSE over all seeds and sets for each algorithm (name -> params), and 'bound' (the PCRLB
    RMSE of ``form`` over the same sets) and ``bound_clean`` (same walk, no NLOS)."""
    sse = {a: [] for a in algs}
    bnd = []
    for seed in range(n_seeds):
        inp, s = sim_input(seed, **simkw)
        acc = s.params.accel_sigma_mps2
        sim = simulate.describe(s.params)   # the simulation's own process model (cwna by default)
        truth_at = pcrlb.truth_interpolator(sim, s.walk.t, s.walk.pos, s.walk.vel)
        B = pcrlb.bound_for_input(inp, truth_at, sim, {"init_vel_sigma": 1.0}, form)
        tr = np.trace(B, axis1=1, axis2=2)
        bnd.append(tr[np.isfinite(tr)])
        for name, prm in algs.items():
            alg = prm.get("_alg", name)
            res = get_algorithm(alg)(inp, {"accel_sigma": acc, **{k: v for k, v in prm.items() if k != "_alg"}})
            e = res.pos[:, :2] - truth_at(res.t)
            # score only the sets the bound covers (from the filters' initial set on)
            sse[name].append(np.sum(e**2, axis=1)[np.isfinite(tr[res.set_row])])
    out = {a: float(np.sqrt(np.mean(np.concatenate(v)))) for a, v in sse.items()}
    out["bound"] = float(np.sqrt(np.mean(np.concatenate(bnd))))
    return out
