"""Report section "Simulation set-up" (thesis 7.1) for experiments made by ``uwbloc simulate``.

- the model parameters of the ``[simulation]`` table (motion, noise per node, bias, missing
  model, NLOS) as a table;
- the sets with n valid ranges that the simulator drew (``sets_with_n_valid``) against the
  distribution its missing model implies (Table 4.4 'after' thinned to the experiment's
  nodes, :func:`uwbloc.core.simulate.expected_valid_distribution`).
"""

from __future__ import annotations

import numpy as np

from uwbloc.core.simulate import expected_valid_distribution
from uwbloc.report.base import ReportSection


def _sim(exp) -> dict | None:
    s = exp.data.get("simulation")
    return s if isinstance(s, dict) and s.get("kind") in ("localization", "calibration") and "seed" in s else None


def _applies(exp) -> bool:
    return _sim(exp) is not None


def _render(rc) -> None:
    s = _sim(rc.exp)
    args = " ".join(str(a) for a in s.get("args", []))
    rc.text(f"Made by `uwbloc simulate <folder> {args}` (model: docs/simulation.md).")
    rows: list[list] = []
    if s.get("kind") != "calibration":
        rows += [["motion", f"DWNA random walk, {s.get('n_points')} points every {s.get('dt_s')} s, "
                            f"x0 = {s.get('x0')}, accel sigma {s.get('accel_sigma_mps2')} m/s^2 per axis"],
                 ["area", f"{s.get('area_m')} m square, anchors >= {s.get('min_anchor_distance_m')} m from the path "
                          f"(walk accepted after {s.get('walk_tries')} tries)"]]
    else:
        rows += [["runs", f"static at {', '.join(str(d) for d in s.get('distances_m', []))} m, "
                          f"{s.get('samples_per_node')} samples per node"]]
    rows.append(["slot", f"{s.get('slot_s')} s per node (thesis 6.2)"])
    sig = s.get("sigma_m", {})
    rows.append(["range noise sigma (Table 5.4)", ", ".join(f"{k} {1000 * float(v):.2f} mm" for k, v in sig.items())])
    if s.get("bias"):
        a1, a2 = s.get("a1", {}), s.get("a2_m", {})
        rows.append(["bias (Table 5.3), " + str(s.get("bias_model", "")),
                     ", ".join(f"{k} {a1[k]}/{1000 * a2[k]:.0f} mm" for k in a1 if k in a2)])
    else:
        rows.append(["bias", "none"])
    m = s.get("missing")
    rows.append(["missing ranges", "Table 4.4 'after' (per-set count)" if m == "table4.4"
                 else "none" if not m else f"each independently with p = {m}"])
    rows.append(["NLOS", f"rate {s.get('nlos_rate')}, excess {s.get('nlos_scale_m')} m x Lomax({s.get('nlos_shape')}),"
                         f" {s.get('nlos_ranges')} ranges" if s.get("nlos_rate") else "none"])
    rows.append(["seed", str(s.get("seed"))])
    rc.table("simulation", "Simulation parameters ([simulation] of experiment.toml)", ["parameter", "value"], rows)

    hist = s.get("sets_with_n_valid")
    if isinstance(hist, list) and hist and m is not None:
        h = np.asarray(hist, float)
        n_nodes = len(h) - 1
        exp_p = expected_valid_distribution(n_nodes, m if m == "table4.4" else float(m))
        got = h / h.sum()
        rc.table("simulation_missing", "Sets with n valid ranges: simulated vs the missing model",
                 ["n"] + [str(k) for k in range(n_nodes + 1)] + ["total rate"],
                 [["expected P(n)"] + list(exp_p) + [float(np.dot(np.arange(n_nodes + 1), exp_p) / n_nodes)],
                  ["simulated"] + list(got) + [float(np.dot(np.arange(n_nodes + 1), got) / n_nodes)]],
                 [None] + [".3f"] * (n_nodes + 2),
                 note="total rate = sum n P(n) / N (Eq. 4.11 normalised by the number of nodes).")


SECTION = ReportSection(name="simulation", title="Simulation set-up (thesis 7.1)", render=_render,
                        applies=_applies, order=45)
