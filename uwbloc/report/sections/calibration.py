"""Report section "Range calibration" (thesis chapter 5).

Calibration experiments (from ``artifacts/calibrate``):
- Table 5.1 trimmed means, Table 5.2 mean absolute deviations (mm; nodes x distances, or
  distances x nodes when there are more than 10 distances; one row per point when the
  links do not share distances, e.g. surveyed poses);
- Table 5.3 the linear model d_true = a1 * d_meas + a2 with standard errors and R^2;
- Table 5.4 per-node sigma (thesis: mean MAD), the normal-consistent sigma, the sigma model;
- Figure 5.2 histograms of d_meas per node at one distance (the one closest to 4 m, as in
  the thesis) with the best-fitting normal;
- one fit figure per node: trimmed mean vs true distance with the fitted line, residuals.

Localization experiments with an apply stage: a table of the corrections applied.
"""

from __future__ import annotations

import math

import numpy as np

from uwbloc.io.safe_names import safe_name
from uwbloc.report.base import ReportSection

FIG52_TARGET_M = 4.0


def _applies(exp) -> bool:
    return ((exp.stage_dir("calibrate") / "calibration.parquet").exists()
            or (exp.stage_dir("apply") / "summary.json").exists())


def _mm(v):
    return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else 1000.0 * v


def _link_label(tag: str, node: str, single_tag: bool) -> str:
    return node if single_tag else f"{tag}:{node}"


def _render(rc) -> None:
    if (rc.exp.stage_dir("calibrate") / "calibration.parquet").exists():
        _render_calibration(rc)
    elif (rc.exp.stage_dir("apply") / "summary.json").exists():
        _render_apply(rc)


def _render_apply(rc) -> None:
    s = rc.stage.read_summary("apply")
    cal = s.get("calibration") or "none (pass-through)"
    rc.text(f"Calibration applied: `{cal}`; {s.get('below_min_valid', 0)} ranges below min_valid_m marked invalid; "
            f"nodes without a model: {', '.join(s.get('uncalibrated_nodes') or []) or 'none'}.")
    rows = [[nd, v["n_valid"], _mm(v["mean_correction_m"]), _mm(v["sigma_m"])] for nd, v in s.get("per_node", {}).items()]
    if rows:
        rc.table("apply_corrections", "Range corrections applied per node (valid ranges)",
                 ["node", "valid ranges", "mean correction (mm)", "median sigma (mm)"], rows, [None, "d", ".1f", ".1f"])


def _render_calibration(rc) -> None:
    import matplotlib.pyplot as plt   # lazy: pyplot is heavy, only when the section is drawn

    cal = rc.read_table("calibrate", "calibration").to_pydict()
    pts = rc.read_table("calibrate", "points").to_pydict()
    summary = rc.stage.read_summary("calibrate")
    tags = sorted(set(pts["tag"]))
    single = len(tags) == 1
    links = sorted({(t, n) for t, n in zip(pts["tag"], pts["node"])}, key=lambda x: (x[0], _natural(x[1])))
    labels = [_link_label(t, n, single) for t, n in links]
    dists = sorted(set(pts["d_true_m"]))
    by = {(t, n, d): i for i, (t, n, d) in enumerate(zip(pts["tag"], pts["node"], pts["d_true_m"]))}
    shared = all(len([1 for (t, n, d) in by if (t, n) == lk]) == len(dists) for lk in links) and \
        len(by) == len(links) * len(dists)
    rc.text(f"Model: **{summary.get('model')}** (direction `{summary.get('direction')}`), fitted per link on the "
            f"trimmed means ({summary['provenance']['params']['trim_fraction'] * 100:g} % cut each side); "
            f"normality test: D'Agostino-Pearson K² on the untrimmed sample. "
            f"{summary.get('ranges_used')} ranges, {summary.get('points')} calibration points.")
    for name, col, title in (("calibration_trimmed_means", "trimmed_mean_m", "Table 5.1: trimmed mean of the measurements (mm)"),
                             ("calibration_mad", "mad_m", "Table 5.2: mean absolute deviation of the measurements (mm)")):
        if shared and len(dists) <= 10:
            header = ["node"] + [f"{d:g} m" for d in dists]
            rows = [[lb] + [_mm(pts[col][by[(t, n, d)]]) for d in dists] for lb, (t, n) in zip(labels, links)]
        elif shared:
            header = ["d_true (m)"] + [f"node {lb}" for lb in labels]
            rows = [[d] + [_mm(pts[col][by[(t, n, d)]]) for t, n in links] for d in dists]
        else:
            header = ["link", "point", "d_true (m)", "value (mm)", "n"]
            rows = [[_link_label(t, n, single), p, d, _mm(v), k] for t, n, p, d, v, k in
                    zip(pts["tag"], pts["node"], pts["point"], pts["d_true_m"], pts[col], pts["n"])]
        fm = [None] + ([".3f"] * (len(header) - 1) if shared else [None, ".3f", ".3f", "d"])
        if shared and len(dists) > 10:
            fm = [".1f"] + [".3f"] * len(labels)
        rc.table(name, title, header, rows, fm)
    rows3, rows4 = [], []
    for i in range(len(cal["node"])):
        t, n = cal["tag"][i], cal["node"][i]
        if single and t != "*":
            continue
        lb = n if single else f"{t}:{n}"
        rows3.append([lb, cal["a1"][i], cal["a1_se"][i], _mm(cal["a2_m"][i]), _mm(cal["a2_se_m"][i]), cal["r2"][i],
                      _mm(cal["rmse_m"][i]), cal["n_points"][i], cal["fit_reason"][i] or ("ok" if cal["fit_valid"][i] else "")])
        model = cal["sigma_model"][i]
        if model == "linear" and cal["sigma_b0_m"][i] is not None:
            model = f"linear: {1000 * cal['sigma_b0_m'][i]:.2f} mm + {1000 * cal['sigma_b1'][i]:.3f} mm/m · d"
        rows4.append([lb, _mm(cal["sigma_m"][i]), _mm(cal["sigma_normal_m"][i]), model,
                      cal["sigma_reason"][i] or ("ok" if cal["sigma_valid"][i] else "")])
    rc.table("calibration_linear_model", "Table 5.3: linear model d_true = a1 * d_meas + a2 per node",
             ["node", "a1", "se(a1)", "a2 (mm)", "se(a2) (mm)", "R²", "fit RMS (mm)", "points", "status"], rows3,
             [None, ".4f", ".4f", ".1f", ".1f", ".6f", ".1f", "d", None])
    rc.table("calibration_sigma", "Table 5.4: deviation of the measurements per node (sigma_i of R)",
             ["node", "sigma: mean MAD (mm)", "normal-consistent sigma (mm)", "sigma model", "status"], rows4,
             [None, ".3f", ".3f", None, None])
    _fig_5_2(rc, plt, pts, links, labels, dists)
    for (t, n), lb in zip(links, labels):
        _fit_figure(rc, plt, cal, pts, t, n, lb, single)


def _natural(s: str):
    try:
        return (0, int(s, 0), s)
    except ValueError:
        return (1, 0, s)


def _samples(rc):
    """Valid trimmed-input samples with their point label, read from the artifacts: the
    ``source`` of a range (ingest: the raw file relative to the experiment) is the ``point``
    label calibrate gives the raw file's calibration points."""
    t = rc.read_table("trim", "ranges")
    t = t.filter(t.column("valid"))
    return (np.array(t.column("tag").combine_chunks().cast("string").to_pylist(), dtype=object),
            np.array(t.column("node").combine_chunks().cast("string").to_pylist(), dtype=object),
            np.array(t.column("source").combine_chunks().cast("string").to_pylist(), dtype=object),
            t.column("distance_m").to_numpy(zero_copy_only=False).astype(float))


def _fig_5_2(rc, plt, pts, links, labels, dists) -> None:
    try:
        tag, node, point, d = _samples(rc)
    except Exception as e:  # the figure is optional; the tables above stand on their own
        rc.text(f"(Figure 5.2 not drawn: {e})")
        return
    target = min(dists, key=lambda x: abs(x - FIG52_TARGET_M))
    shared = all(any(a == t and b == n and c == target for a, b, c in zip(pts["tag"], pts["node"], pts["d_true_m"]))
                 for t, n in links)
    k = len(links)
    cols = min(k, 5)
    rows = math.ceil(k / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.6 * rows), squeeze=False)
    for ax in axes.flat[k:]:
        ax.axis("off")
    for ax, (t, n), lb in zip(axes.flat, links, labels):
        # the link's point at the common distance, or (surveyed poses) its point nearest to 4 m
        cand = [i for i, (a, b) in enumerate(zip(pts["tag"], pts["node"])) if a == t and b == n]
        i = min(cand, key=lambda i: abs(pts["d_true_m"][i] - (target if shared else FIG52_TARGET_M)))
        x = d[(tag == t) & (node == n) & (point == pts["point"][i])] * 1000.0
        mu, sd = float(np.mean(x)), float(np.std(x, ddof=1)) if x.size > 1 else 0.0
        u = np.unique(np.round(x, 6))
        step = float(np.min(np.diff(u))) if u.size > 1 else 1.0
        if u.size <= 60 and np.allclose(np.diff(u) / step, np.round(np.diff(u) / step), atol=1e-3):
            bins = np.arange(u[0] - step / 2, u[-1] + step, step)  # quantised ranges: one bin per step
        else:
            bins = min(40, max(5, x.size // 10))
        ax.hist(x, bins=bins, density=True, color="#4c72b0", alpha=0.75)
        if sd > 0:
            g = np.linspace(x.min(), x.max(), 200)
            ax.plot(g, np.exp(-0.5 * ((g - mu) / sd) ** 2) / (sd * math.sqrt(2 * math.pi)), color="red", lw=1.2)
        p = pts["normality_p"][i]
        ax.set_title(f"{lb}" + ("" if shared else f" at {pts['d_true_m'][i]:.2f} m")
                     + f": μ={mu:.1f} mm, σ={sd:.1f} mm" + (f"\nK² p={p:.2g}" if p is not None else ""), fontsize=8)
        ax.set_xlabel("d_meas (mm)", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    where = f"d_true = {target:g} m" if shared else f"the point nearest to {FIG52_TARGET_M:g} m"
    rc.figure("range_histograms_per_node", fig, f"Figure 5.2: histograms of d_meas per node at {where}, "
                                 "with the best-fitting normal (red)")


def _fit_figure(rc, plt, cal, pts, t, n, lb, single) -> None:
    sel = [i for i in range(len(pts["node"])) if pts["tag"][i] == t and pts["node"][i] == n]
    x = np.array([pts["trimmed_mean_m"][i] for i in sel], float)
    y = np.array([pts["d_true_m"][i] for i in sel], float)
    ok = np.array([bool(pts["valid"][i]) for i in sel])
    ci = next((i for i in range(len(cal["node"])) if cal["tag"][i] == t and cal["node"][i] == n), None)
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(5.5, 5.0), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    a0.plot(y, x, "o", ms=4, label="trimmed mean")
    if (~ok).any():
        a0.plot(y[~ok], x[~ok], "x", color="grey", label="not used")
    lim = np.array([min(y.min(), x.min()), max(y.max(), x.max())])
    a0.plot(lim, lim, ":", color="grey", lw=1, label="d_meas = d_true")
    title = f"node {lb}" if single else f"link {lb}"
    if ci is not None and cal["fit_valid"][ci]:
        A1, A2 = cal["a1"][ci], cal["a2_m"][ci]
        g = np.linspace(y.min(), y.max(), 50)
        a0.plot(g, (g - A2) / A1, "-", color="red", lw=1.2, label="fit")
        res = y - (A1 * x + A2)
        a1.axhline(0, color="grey", lw=0.8)
        a1.plot(y[ok], 1000 * res[ok], "o", ms=4)
        title += f": d_true = {A1:.4f}·d_meas {'+' if A2 >= 0 else '−'} {abs(A2) * 1000:.1f} mm, R²={cal['r2'][ci]:.5f}"
    else:
        title += ": no valid fit"
    a0.set_ylabel("d_meas, trimmed mean (m)")
    a0.set_title(title, fontsize=9)
    a0.legend(fontsize=7)
    a1.set_xlabel("d_true (m)")
    a1.set_ylabel("residual (mm)")
    fig.tight_layout()
    rc.figure(f"fit_{safe_name(lb)}", fig, f"Calibration fit, node {lb}: measured vs true distance, fitted line, residuals")


SECTION = ReportSection(name="calibration", title="Range calibration", render=_render, applies=_applies, order=30)
