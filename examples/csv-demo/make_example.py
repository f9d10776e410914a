"""Generate the worked long-format CSV example (examples/csv-demo/) from a simulation.

    .venv/bin/python examples/csv-demo/make_example.py

Uses uwbloc's thesis-7.1 simulator (uwbloc.core.simulate) for a short random walk in a
20 m square with 4 corner anchors, unbiased ranges, and writes the files the way another
lab's logger might: ranges in millimetres, times in milliseconds, one row per range,
columns in its own names (``stamp_ms,cycle,device,beacon,dist_mm``; ``cycle`` numbers
the polling rounds, i.e. the measurement sets), a few rows with an empty
range (missing) and one corrupted row (quarantined on ingest), an anchors file in
centimetres (``name,x_cm,y_cm``) and a ground-truth CSV (``time_s,pos_x,pos_y``).
``import.toml`` holds the column mapping (``uwbloc import csv examples/csv-demo OUT``).
Deterministic: same script, same bytes.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from uwbloc.core.simulate import SimParams, simulate_localization

HERE = Path(__file__).resolve().parent


def main() -> None:
    p = replace(SimParams(), seed=7, n_points=80, dt_s=0.5, area_m=20.0, x0=(8.0, 8.0, 0.6, 0.3),
                accel_sigma_mps2=0.1, missing=0.05, bias=False, nodes=("B1", "B2", "B3", "B4"),
                sigma_m={"B1": 0.05, "B2": 0.05, "B3": 0.05, "B4": 0.05})
    sim = simulate_localization(p)
    rows = ["stamp_ms,cycle,device,beacon,dist_mm"]
    for j in range(sim.d_meas.shape[0]):
        for k, node in enumerate(p.nodes):
            t_ms = int(round(sim.t_meas[j, k] * 1000.0))
            d = sim.d_meas[j, k]
            rows.append(f"{t_ms},{j},robot-1,{node},{'' if not np.isfinite(d) else int(round(d * 1000.0))}")
    rows.insert(len(rows) // 2, "corrupted,line,##,,")   # bad input: quarantined with its line number
    (HERE / "ranges.csv").write_text("\n".join(rows) + "\n")
    anchors = ["name,x_cm,y_cm"] + [f"{n},{a[0] * 100:.1f},{a[1] * 100:.1f}" for n, a in sim.anchors.items()]
    (HERE / "anchors.csv").write_text("\n".join(anchors) + "\n")
    t = np.arange(sim.walk.t[0], sim.walk.t[-1], 0.1)
    from uwbloc.core.simulate import position_at

    xy = position_at(sim.walk, t)
    truth = ["time_s,pos_x,pos_y"] + [f"{ti:.3f},{x:.4f},{y:.4f}" for ti, (x, y) in zip(t, xy)]
    (HERE / "truth.csv").write_text("\n".join(truth) + "\n")
    print(f"wrote {len(rows) - 1} range rows, {len(anchors) - 1} anchors, {len(truth) - 1} truth rows to {HERE}")


if __name__ == "__main__":
    main()
