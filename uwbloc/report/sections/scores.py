"""Report section "position errors in detail" (the thesis' view, after the headline of
``headline.py``): Table 7.2 (+ median, p95, velocity RMSE, PCRLB ratio, exclusions), the
evaluation windows, Table 7.1 (anchor errors of self-localization), Figures 7.1 (simulated
trajectory and nodes), 7.2 (each estimator against the truth, equal aspect) and 7.3 (error
histograms with a normality check). Everything is read from ``artifacts/score/``; files are
named by what they show (``position_errors.md``, ``estimates_vs_truth.png``, ...).
"""

from __future__ import annotations

import json
import math

import numpy as np

from uwbloc.report.base import ReportSection, estimator_rank, read_columns, read_parquet, subplots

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
    d = rc.exp.stage_dir("score")
    if not (d / "scores.json").exists():
        return None
    scores = json.loads((d / "scores.json").read_text())
    summary = json.loads((d / "summary.json").read_text()) if (d / "summary.json").exists() else {}
    listed = set(summary.get("provenance", {}).get("outputs", {}))  # not files left by an older run

    def has(name: str) -> bool:
        return name in listed and (d / name).exists()

    err = read_columns(d / "errors.parquet") if has("errors.parquet") else None
    truth = read_columns(d / "truth_track.parquet") if has("truth_track.parquet") else None
    anchors = read_parquet(d / "anchor_errors.parquet").to_pylist() if has("anchor_errors.parquet") else []
    windows = json.loads((d / "windows.json").read_text()) if has("windows.json") else {}
    return scores, summary, err, truth, anchors, windows


def _arr(d: dict, k: str, m=None) -> np.ndarray:
    """A float column of read_columns' output (nulls are NaN), masked by ``m``."""
    a = np.asarray(d[k], float)
    return a if m is None else a[m]


def _render(rc) -> None:
    loaded = _load(rc)
    if loaded is None:
        rc.text("No scores yet (run `uwbloc score`).")
        return
    scores, summary, err, truth, anchors, windows = loaded

    keys = sorted(scores, key=estimator_rank)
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
    rc.table("position_errors", "Position errors of the estimators in detail (thesis Table 7.2; RMSE Eq. 7.3, velocity RMSE Eq. 7.4)",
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
        rc.table("anchor_position_errors", "Errors of the estimated anchor positions (m) (thesis Table 7.1)",
                 ["Estimator"] + [f"node {n}" for n in nodes],
                 [[g] + [by.get((g, n)) for n in nodes] for g in algs], [None] + [".4f"] * len(nodes))

    if err is None or truth is None:
        return
    draw = rc.thesis_figures
    if not draw:
        rc.thesis_figures_note("Figures 7.1-7.3 (trajectory, each estimator over the truth, error histograms)")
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
    if "simulation" in rc.exp.data and draw:
        fig, ax = subplots(figsize=(6.4, 5.6))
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
        fig.tight_layout()
        rc.figure("simulated_trajectory", fig, "Simulated trajectory (random walk, blue dots) and anchor nodes (red diamonds) (thesis Fig. 7.1)")

    # Figure 7.2: each estimator against the truth, equal aspect; the truth drawn over the
    # estimates (thin, dark) so that neither hides the other at a 150 m scale
    n = len(keys)
    ncol = min(3, n)
    nrow = math.ceil(n / ncol)
    fw, fh = 4.2 * ncol, 3.9 * nrow
    if draw:
        fig, axs = subplots(nrow, ncol, figsize=(fw, fh), squeeze=False)
        decimated = False
        for i, k in enumerate(keys):
            ax = axs[i // ncol][i % ncol]
            m = keyarr == k
            g = k.split("/", 1)[1] if "/" in k else k
            mt = ttag == g
            it = _decimate(int(mt.sum()))
            ie = _decimate(int(m.sum()))
            decimated |= len(ie) < int(m.sum())
            ax.plot(_arr(err, "x", m)[ie], _arr(err, "y", m)[ie], ".", ms=2.0, color=colors[k], alpha=0.7,
                    label="estimate", rasterized=len(ie) > 3000, zorder=2)
            ax.plot(_arr(truth, "x", mt)[it], _arr(truth, "y", mt)[it], "-", color="k", lw=0.6, label="truth", zorder=3)
            draw_anchors(ax)
            r = scores[k].get("rmse_m")
            ax.set_title(f"{k}: RMSE {r:.3f} m" if r is not None else k, fontsize=9)
            ax.set_aspect("equal", adjustable="datalim")
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
            if i == 0:
                ax.legend(loc="best", fontsize=7)
        for j in range(n, nrow * ncol):
            axs[j // ncol][j % ncol].axis("off")
        # fixed margins instead of tight_layout (a full extra draw of every panel)
        fig.subplots_adjust(left=0.6 / fw, right=1 - 0.15 / fw, bottom=0.35 / fh, top=1 - 0.35 / fh, wspace=0.25,
                            hspace=0.3)
        rc.figure("estimates_vs_truth", fig, "Estimates of each estimator (dots) against the ground truth (black line), "
                  "x and y in metres (thesis Fig. 7.2)" + (f"; series decimated to {MAX_POINTS} points" if decimated else ""))

    # Figure 7.3: error histograms (signed per-axis errors) with the normal density of the same
    # mean and std; the normality test's p-values are the score stage's (scores.json
    # "normality", when it writes them): the report does not compute statistics (and
    # scipy.stats alone costs seconds to import)
    comps = ["ex", "ey"] + (["ez"] if dims == 3 else [])
    fh = 3.1 * nrow
    fig, axs = subplots(nrow, ncol, figsize=(fw, fh), squeeze=False) if draw else (None, None)
    norm_rows = []
    have_p = False
    for i, k in enumerate(keys):
        ax = axs[i // ncol][i % ncol] if draw else None
        m = (keyarr == k) & ok
        given = scores[k].get("normality") if isinstance(scores[k].get("normality"), dict) else {}
        for c, col in zip(comps, ("#1f77b4", "#d62728", "#2ca02c")):
            x = _arr(err, c, m)
            x = x[np.isfinite(x)]
            if len(x) < 2:
                continue
            mu, sd = float(np.mean(x)), float(np.std(x, ddof=1))
            st = given.get(c) or given.get(c[1]) or {}
            p = st.get("p_value")
            have_p |= p is not None
            norm_rows.append([k, c[1], len(x), mu, sd, st.get("test") or "", p])
            if not draw:
                continue
            h, edges = np.histogram(x, bins=40, density=True)
            ax.stairs(h, edges, fill=True, alpha=0.4, color=col,
                      label=c[1] + (f" (p={p:.2g})" if p is not None else ""))
            if sd > 0:
                gx = np.linspace(x.min(), x.max(), 120)
                ax.plot(gx, np.exp(-0.5 * ((gx - mu) / sd) ** 2) / (sd * math.sqrt(2 * math.pi)), color=col, lw=1.0)
        if not draw:
            continue
        ax.set_title(k, fontsize=9)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    if draw:
        for j in range(n, nrow * ncol):
            axs[j // ncol][j % ncol].axis("off")
        fig.subplots_adjust(left=0.55 / fw, right=1 - 0.15 / fw, bottom=0.35 / fh, top=1 - 0.3 / fh, wspace=0.25,
                            hspace=0.35)
        rc.figure("error_histograms", fig, "Normalised histograms of the signed per-axis position errors (m; density in "
                  "1/m) with the normal density of the same mean and std (line)"
                  + ("; p = normality test p-value" if have_p else "") + " (thesis Fig. 7.3)")
    if norm_rows:
        rc.table("normality", "Mean and spread of the per-axis position errors", ["Estimator", "axis", "n", "mean (m)",
                 "std (m)", "test", "p-value"], norm_rows, [None, None, "d", ".4f", ".4f", None, ".3g"],
                 note=("p-value < 0.05: the errors are unlikely to be normal (outliers, bias, or correlation)."
                       if have_p else "No normality test p-values: the score stage does not write them "
                       "(scores.json \"normality\")."))


SECTION = ReportSection(name="scores", title="Position errors in detail (thesis 7.2)", render=_render, applies=_applies,
                        order=70)
