"""Report section "scores": thesis Table 7.2 (+ median, p95, velocity RMSE, PCRLB ratio),
Table 7.1 (anchor errors of self-localization), Figures 7.1 (simulated trajectory and
nodes), 7.2 (each estimator against the truth, equal aspect), 7.3 (error histograms with a
normality check) and the error over time. Everything is read from ``artifacts/score/``.
"""

from __future__ import annotations

import json
import math

import numpy as np

from uwbloc.report.base import ReportSection

PALETTE = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf", "#7f7f7f"]
# the thesis' own numbers (7.2.2, real hall experiment in Freiburg: not among the datasets here)
THESIS_7_2 = ("For reference, thesis Table 7.2 (its real hall experiment, 5 anchors): EKF normal form RMSE 0.2188 m "
              "(min 0.0073, max 0.4131), EKF separated form 0.2454 m (0.0090, 0.9167), calibration-free "
              "localization 0.2126 m (0.0041, 0.6312).")
MAX_POINTS = 20000  # per series in a figure (evenly decimated beyond; stated in the caption)


def _applies(exp) -> bool:
    return exp.kind == "localization" and exp.ground_truth is not None


def _decimate(n: int) -> np.ndarray:
    return np.arange(n) if n <= MAX_POINTS else np.linspace(0, n - 1, MAX_POINTS).astype(int)


def _load(rc):
    import pyarrow.parquet as pq

    d = rc.exp.stage_dir("score")
    if not (d / "scores.json").exists():
        return None
    scores = json.loads((d / "scores.json").read_text())
    summary = json.loads((d / "summary.json").read_text()) if (d / "summary.json").exists() else {}
    listed = set(summary.get("provenance", {}).get("outputs", {}))  # not files left by an older run

    def has(name: str) -> bool:
        return name in listed and (d / name).exists()

    err = pq.read_table(d / "errors.parquet").to_pydict() if has("errors.parquet") else None
    truth = pq.read_table(d / "truth_track.parquet").to_pydict() if has("truth_track.parquet") else None
    anchors = pq.read_table(d / "anchor_errors.parquet").to_pylist() if has("anchor_errors.parquet") else []
    windows = json.loads((d / "windows.json").read_text()) if has("windows.json") else {}
    return scores, summary, err, truth, anchors, windows


def _arr(d: dict, k: str, m=None) -> np.ndarray:
    a = np.array([np.nan if v is None else v for v in d[k]], dtype=float)
    return a if m is None else a[m]


def _render(rc) -> None:
    loaded = _load(rc)
    if loaded is None:
        rc.text("No scores yet (run `uwbloc score`).")
        return
    scores, summary, err, truth, anchors, windows = loaded
    import matplotlib.pyplot as plt

    order = ["ekf-normal", "ekf-separated", "ekf-robust", "rts", "batch", "batch-selfcal", "selfloc"]
    keys = sorted(scores, key=lambda k: (order.index(k.split("/")[0]) if k.split("/")[0] in order else len(order), k))
    colors = {k: PALETTE[i % len(PALETTE)] for i, k in enumerate(keys)}
    dims = summary.get("dimension", rc.exp.dimension)
    off = summary.get("clock_offset", {})
    tr = summary.get("truth", {})
    lines = [f"Scored in {dims}D against `{rc.exp.ground_truth.file.name}` ({tr.get('samples', '?')} truth samples, "
             f"period {tr.get('period_s', float('nan')) * 1000:.1f} ms; gaps longer than "
             f"{summary.get('max_gap_s', float('nan')) * 1000:.0f} ms: {tr.get('gaps', 0)}, estimates inside them excluded)."]
    if off.get("mode") == "estimated":
        lines.append(f"Clock offset (truth = UWB + offset) estimated from the trajectory error: "
                     f"**{off['offset_s']:+.4f} s ± {off.get('std_s') or float('nan'):.4f} s** (block bootstrap; "
                     f"cost curvature gives ± {off.get('std_curvature_s') or float('nan'):.4f} s)"
                     + (" — **at the edge of the search range**" if off.get("at_search_bound") else "") + ".")
    else:
        lines.append(f"Clock offset (truth = UWB + offset): {off.get('offset_s', 0.0):+.4f} s, given in the config.")
    if tr.get("rejected_lines"):
        lines.append(f"Ground-truth lines rejected while reading: {tr['rejected_lines']} (see score/summary.json).")
    rc.text(" ".join(lines))

    # Table 7.2
    has_bound = any("pcrlb_rmse_m" in v for v in scores.values())
    header = ["Estimator", "RMSE (m)", "Min (m)", "Max (m)", "Median (m)", "P95 (m)", "Vel. RMSE (m/s)", "n",
              "excluded"]
    fmts = [None, ".4f", ".4f", ".4f", ".4f", ".4f", ".4f", "d", "d"]
    if has_bound:
        header += ["PCRLB (m)", "RMSE / PCRLB"]
        fmts += [".4f", ".3f"]
    rows = []
    for k in keys:
        v = scores[k]
        row = [k, v.get("rmse_m"), v.get("min_m"), v.get("max_m"), v.get("median_m"), v.get("p95_m"),
               v.get("vel_rmse_mps"), v.get("n"), (v.get("n_outside_truth") or 0) + (v.get("n_truth_gap") or 0)]
        if has_bound:
            row += [v.get("pcrlb_rmse_m"), v.get("ratio")]
        rows.append(row)
    rc.table("table_7_2", "Table 7.2: position errors of the estimators (RMSE Eq. 7.3, velocity RMSE Eq. 7.4)",
             header, rows, fmts, note="excluded = estimates outside the truth's span or inside a truth gap. "
             + THESIS_7_2)

    if windows:
        wrows = []
        for k in keys:
            for w in windows.get(k, []):
                wrows.append([k, f"{w['t0']:.3f}–{w['t1']:.3f}", w.get("rmse_m"), w.get("min_m"), w.get("max_m"),
                              w.get("median_m"), w.get("p95_m"), w.get("vel_rmse_mps"), w.get("n")])
        rc.table("windows", "Position errors per evaluation window ([score] windows, UWB clock)",
                 ["Estimator", "window (s)", "RMSE (m)", "Min (m)", "Max (m)", "Median (m)", "P95 (m)",
                  "Vel. RMSE (m/s)", "n"], wrows, [None, None, ".4f", ".4f", ".4f", ".4f", ".4f", ".4f", "d"])

    if anchors:
        nodes = list(dict.fromkeys(a["node"] for a in anchors))
        algs = list(dict.fromkeys(a["algorithm"] for a in anchors))
        by = {(a["algorithm"], a["node"]): a["error_m"] for a in anchors}
        rc.table("table_7_1", "Table 7.1: errors of the estimated anchor positions (m)",
                 ["Estimator"] + [f"node {n}" for n in nodes],
                 [[g] + [by.get((g, n)) for n in nodes] for g in algs], [None] + [".4f"] * len(nodes))

    if err is None or truth is None:
        return
    alg = np.array(err["algorithm"], dtype=object)
    tag = np.array(err["tag"], dtype=object)
    keyarr = np.array([f"{a}/{g}" for a, g in zip(alg, tag)], dtype=object)
    ok = np.array(err["status"], dtype=object) == "ok"
    ttag = np.array(truth["tag"], dtype=object)
    anchors_xy = [(a.id, a.x, a.y) for a in rc.exp.anchors if a.x is not None and a.y is not None]

    def draw_anchors(ax):
        if anchors_xy:
            ax.plot([a[1] for a in anchors_xy], [a[2] for a in anchors_xy], "D", color="#c0392b", ms=7,
                    label="anchor nodes", zorder=5)
            for aid, x, y in anchors_xy:
                ax.annotate(aid, (x, y), textcoords="offset points", xytext=(5, 5), fontsize=8, color="#c0392b")

    # Figure 7.1: simulated trajectory and nodes
    if "simulation" in rc.exp.data:
        fig, ax = plt.subplots(figsize=(6.4, 5.6))
        for g in dict.fromkeys(ttag):
            m = ttag == g
            ax.plot(_arr(truth, "x", m), _arr(truth, "y", m), ".", ms=2.5, color="#1f77b4",
                    label=f"true trajectory ({g}, {int(m.sum())} points)")
        draw_anchors(ax)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        rc.figure("figure_7_1", fig, "Figure 7.1: simulated trajectory (random walk, blue dots) and anchor nodes (red diamonds)")

    # Figure 7.2: each estimator against the truth, equal aspect
    n = len(keys)
    ncol = min(3, n)
    nrow = math.ceil(n / ncol)
    fig, axs = plt.subplots(nrow, ncol, figsize=(4.6 * ncol, 4.3 * nrow), squeeze=False)
    decimated = False
    for i, k in enumerate(keys):
        ax = axs[i // ncol][i % ncol]
        m = keyarr == k
        g = k.split("/", 1)[1] if "/" in k else k
        mt = ttag == g
        it = _decimate(int(mt.sum()))
        ax.plot(_arr(truth, "x", mt)[it], _arr(truth, "y", mt)[it], "-", color="0.35", lw=1.0, label="truth")
        ie = _decimate(int(m.sum()))
        decimated |= len(ie) < int(m.sum())
        ax.plot(_arr(err, "x", m)[ie], _arr(err, "y", m)[ie], "+", ms=3.5, color=colors[k], alpha=0.8,
                label="estimate", rasterized=len(ie) > 3000)
        draw_anchors(ax)
        r = scores[k].get("rmse_m")
        ax.set_title(f"{k}: RMSE {r:.3f} m" if r is not None else k, fontsize=10)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.grid(alpha=0.3)
        if i == 0:
            ax.legend(loc="best", fontsize=7)
    for j in range(n, nrow * ncol):
        axs[j // ncol][j % ncol].axis("off")
    fig.tight_layout()
    rc.figure("figure_7_2", fig, "Figure 7.2: estimates of each estimator (+) against the ground truth (line)"
              + (f"; series decimated to {MAX_POINTS} points" if decimated else ""))

    # Figure 7.3: error histograms with a normality check (signed per-axis errors)
    from uwbloc.core.metrics import normality

    comps = ["ex", "ey"] + (["ez"] if dims == 3 else [])
    fig, axs = plt.subplots(nrow, ncol, figsize=(4.6 * ncol, 3.4 * nrow), squeeze=False)
    norm_rows = []
    for i, k in enumerate(keys):
        ax = axs[i // ncol][i % ncol]
        m = (keyarr == k) & ok
        for c, col in zip(comps, ("#1f77b4", "#d62728", "#2ca02c")):
            x = _arr(err, c, m)
            x = x[np.isfinite(x)]
            if len(x) < 2:
                continue
            st = normality(x)
            norm_rows.append([k, c[1], st["n"], st["mean"], st["std"], st["test"], st["p_value"]])
            ax.hist(x, bins=40, density=True, alpha=0.45, color=col, label=f"{c[1]} (p={st['p_value']:.2g})")
            if st["std"] and st["std"] > 0:
                g = np.linspace(x.min(), x.max(), 200)
                ax.plot(g, np.exp(-0.5 * ((g - st["mean"]) / st["std"]) ** 2) / (st["std"] * math.sqrt(2 * math.pi)),
                        color=col, lw=1.2)
        ax.set_title(k, fontsize=10)
        ax.set_xlabel("signed error (m)")
        ax.set_ylabel("density (1/m)")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    for j in range(n, nrow * ncol):
        axs[j // ncol][j % ncol].axis("off")
    fig.tight_layout()
    rc.figure("figure_7_3", fig, "Figure 7.3: normalised histograms of the per-axis position errors with the fitted "
              "normal density (line); p = normality test p-value")
    if norm_rows:
        rc.table("normality", "Normality check of the per-axis position errors", ["Estimator", "axis", "n", "mean (m)",
                 "std (m)", "test", "p-value"], norm_rows, [None, None, "d", ".4f", ".4f", None, ".3g"],
                 note="p-value < 0.05: the errors are unlikely to be normal (outliers, bias, or correlation).")

    # error over time
    fig, ax = plt.subplots(figsize=(9.0, 3.6))
    for k in keys:
        m = (keyarr == k) & ok
        t = _arr(err, "t", m)
        e = _arr(err, "error_m", m)
        ie = _decimate(len(t))
        ax.plot(t[ie], e[ie], "-", lw=0.8, color=colors[k], label=k, rasterized=len(ie) > 3000)
    ax.set_xlabel("time (s, UWB clock)")
    ax.set_ylabel("position error (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=min(4, len(keys)))
    fig.tight_layout()
    rc.figure("error_over_time", fig, "Position error of each estimator over time")


SECTION = ReportSection(name="scores", title="Scores against ground truth", render=_render, applies=_applies, order=70)
