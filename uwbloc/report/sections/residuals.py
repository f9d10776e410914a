"""Report section "range residuals": each anchor's ranges against the true distance.

From ``score/range_residuals.parquet`` (the score stage: measured, calibrated range minus
the distance from the true tag antenna to the surveyed anchor at the range's own time,
clock offset and lever arm applied) and the per-link figures in ``score/summary.json``:

- a table per link (tag, anchor): valid ranges scored, median (bias left after the
  calibration), robust sigma (1.4826 MAD), RMS and 95th percentile of |residual|;
- a figure: residual over time, one panel per anchor (tags in colour), with the ranges the
  trim stage rejected in grey;
- a figure: residual against the true distance, one panel per anchor (distance-dependent
  bias, NLOS tails).
"""

from __future__ import annotations

import json

import numpy as np

from uwbloc.report.base import ReportSection, read_columns, subplots

MAX_POINTS = 20_000  # per anchor and figure (evenly subsampled; the table uses every range)


def _applies(exp) -> bool:
    return (exp.kind == "localization" and exp.ground_truth is not None
            and (exp.stage_dir("score") / "range_residuals.parquet").exists())


def _sub(idx: np.ndarray) -> np.ndarray:
    return idx if len(idx) <= MAX_POINTS else idx[np.linspace(0, len(idx) - 1, MAX_POINTS).astype(int)]


def _render(rc) -> None:
    d = rc.exp.stage_dir("score")
    tab = read_columns(d / "range_residuals.parquet", ["node", "tag", "t", "valid", "residual_m", "true_distance_m"])
    summary = json.loads((d / "summary.json").read_text()).get("range_residuals", {})
    rows = []
    for link, s in summary.items():
        g, _, k = link.partition(":")
        rows.append([g, k, s.get("n"), s.get("median_m"), s.get("robust_sigma_m"), s.get("rms_m"), s.get("p95_abs_m")])
    if rows:
        rc.table("range_residuals", "Range residuals against the true distance per link (valid ranges): what the "
                 "estimators face after the calibration",
                 ["Tag", "Anchor", "n", "median (m)", "robust sigma (m)", "RMS (m)", "p95 of abs (m)"], rows,
                 [None, None, None, ".4f", ".4f", ".4f", ".4f"],
                 note="residual = distance_m - ||true tag antenna - anchor||; robust sigma = 1.4826 MAD; "
                      "artifacts/score/range_residuals.parquet has every range.")
    node, tag, t, valid = tab["node"], tab["tag"], tab["t"], tab["valid"]
    r, td = tab["residual_m"], tab["true_distance_m"]
    ok = np.isfinite(r)
    nodes = list(dict.fromkeys(node[ok].tolist()))
    if not nodes:
        return
    tags = list(dict.fromkeys(tag[ok].tolist()))
    t0 = float(np.min(t[ok]))
    lim = np.nanpercentile(np.abs(r[ok & valid]), 99.5) if np.any(ok & valid) else 1.0
    lim = float(max(min(lim * 1.3, 5.0), 0.05))
    import matplotlib   # lazy: matplotlib is heavy, only when a figure is drawn

    colors = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    # each anchor's and each tag's rows once (string columns: one comparison pass per value,
    # not one per panel and figure)
    at = {k: node == k for k in nodes}
    of = {g: tag == g for g in tags}
    for name, xs, xlabel, caption in (
            ("range_residuals_time", t - t0, "time since first scored range (s)",
             "Range residual against the true distance over time, per anchor (grey: rejected by trim)"),
            ("range_residuals_distance", td, "true distance (m)",
             "Range residual against the true distance, per anchor (grey: rejected by trim)")):
        fig, axs = subplots(len(nodes), 1, figsize=(10, 1.9 * len(nodes) + 0.8), sharex=True, squeeze=False)
        for i, k in enumerate(nodes):
            ax = axs[i, 0]
            bad = _sub(np.nonzero(ok & at[k] & ~valid)[0])
            if len(bad):
                ax.plot(xs[bad], np.clip(r[bad], -lim, lim), ".", ms=1.5, color="0.7")
            for j, g in enumerate(tags):
                m = _sub(np.nonzero(ok & valid & at[k] & of[g])[0])
                if len(m):
                    ax.plot(xs[m], r[m], ".", ms=1.5, color=colors[j % len(colors)], label=g if i == 0 else None)
            ax.axhline(0.0, color="k", lw=0.6)
            ax.set_ylim(-lim, lim)
            ax.set_ylabel(f"{k} (m)")
        axs[-1, 0].set_xlabel(xlabel)
        if len(tags) > 1:
            axs[0, 0].legend(loc="upper right", markerscale=6, ncol=len(tags), fontsize=8)
        fh = 1.9 * len(nodes) + 0.8  # fixed margins (tight_layout: one more draw of every panel)
        fig.subplots_adjust(left=0.09, right=0.99, bottom=0.5 / fh, top=1 - 0.15 / fh, hspace=0.12)
        rc.figure(name, fig, caption)


SECTION = ReportSection(name="residuals", title="Range residuals per anchor", render=_render,
                        applies=_applies, order=20)
