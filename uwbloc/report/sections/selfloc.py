"""Report section "Self-localization" (thesis 6.3, 7.2): localization experiments whose
``[localize] algorithms`` include ``selfloc``.

- Table 7.1: each anchor's estimated position and error against the configured position
  (``artifacts/localize/anchors.parquet``, rows of algorithm ``selfloc``), and which anchors
  were given as known (the transform into the global frame);
- the cost per iteration of the joint solve (initialisation subset, full problem);
- Figures 7.6 / 7.7 (the solution from the first m = 4, 5, 6, 8, 12, 20 sets, and from m
  sets taken 1 of every 20), drawn from ``artifacts/localize/selfloc_subsets.parquet`` when
  the localize stage writes it (columns: ``series`` "growing" | "subsampled", ``m``, ``kind``
  "anchor" | "point", ``id``, ``x``, ``y``, ``truth_x``, ``truth_y``, ``status``).

The report reads artifacts only: it does not re-run the solver (it did up to issue 12,
re-solving 12 small problems at every report run).
"""

from __future__ import annotations

import json

import numpy as np

from uwbloc.report.base import ReportSection, read_parquet

GROWING_M = (4, 5, 6, 8, 12, 20)
SUBSAMPLE_M = (4, 5, 6, 8, 12, 20)
SUBSAMPLE_EVERY = 20


def _applies(exp) -> bool:
    p = exp.stage_dir("localize") / "summary.json"
    if not p.exists():
        return False
    try:
        return "selfloc" in json.loads(p.read_text()).get("algorithms", [])
    except (OSError, ValueError):
        return False


def _render(rc) -> None:
    exp = rc.exp
    summ = rc.stage.read_summary("localize")
    ests = {k: v for k, v in summ.get("estimates", {}).items() if k.startswith("selfloc/")}
    if not ests:
        return
    first = next(iter(ests.values()))
    known = (first.get("selfloc_known_anchors") or "").split(",")
    an = read_parquet(rc.stage.input_path("localize", "anchors.parquet")).to_pydict()
    cfg = {an["node"][i]: (an["x"][i], an["y"][i]) for i, a in enumerate(an["algorithm"]) if a == "config"}
    rows = []
    for i, a in enumerate(an["algorithm"]):
        if a != "selfloc":
            continue
        node = an["node"][i]
        cx, cy = cfg.get(node, (None, None))
        rows.append([node, "yes" if node in known else "no", cx, cy, an["x"][i], an["y"][i], an["error_m"][i]])
    rc.text(f"Calibration-free self-localization (thesis 6.3): anchors and tag points solved together from "
            f"{first.get('selfloc_ranges')} ranges of {first.get('selfloc_points')} tag points "
            f"(method {first.get('selfloc_method')}, {first.get('selfloc_nfev')} evaluations), then moved into the global frame by the rigid "
            f"transform fitted to the known anchors {', '.join(known)} (RMS {first.get('selfloc_align_rms_m', float('nan')):.3f} m; "
            f"mirror image {first.get('selfloc_mirror_rms_m', float('nan')):.3f} m, "
            f"{'mirrored' if first.get('selfloc_mirrored') else 'not mirrored'}). Range residual RMS "
            f"{first.get('selfloc_residual_rms_m', float('nan')):.3f} m."
            + (f" Warnings: {first['selfloc_warnings']}." if first.get("selfloc_warnings") else ""))
    unk = [r[-1] for r in rows if r[1] == "no" and r[-1] is not None]
    rc.table("selfloc_anchor_errors", "Table 7.1: errors of the anchors' positions estimated by self-localization",
             ["anchor", "known (transform)", "x config (m)", "y config (m)", "x est. (m)", "y est. (m)", "error (m)"],
             rows, [None, None, ".3f", ".3f", ".3f", ".3f", ".4f"],
             note=(f"Anchors not given: max error {max(unk):.3f} m, RMS {float(np.sqrt(np.mean(np.square(unk)))):.3f} m. "
                   "Thesis Table 7.1 (5 nodes, all used for the transform): 0.18, 0.40, 0.14, 0.25, 0.35 m.")
             if unk else None)
    if not rc.thesis_figures:
        rc.thesis_figures_note("The cost per iteration and Figures 7.6 / 7.7")
        return
    _cost_figure(rc, first.get("selfloc_cost_history") or "")
    _figures(rc, known)


def _cost_figure(rc, hist: str) -> None:
    import matplotlib.pyplot as plt   # lazy: pyplot is heavy, only when a figure is drawn

    phases = []
    for part in hist.split(";"):
        if ":" in part:
            ph, vals = part.split(":", 1)
            v = [float(x) for x in vals.split(",") if x]
            if v:
                phases.append((ph, v))
    if not phases:
        return
    fig, ax = plt.subplots(figsize=(6, 3.2))
    for ph, v in phases:
        ax.semilogy(np.arange(len(v)), np.maximum(v, 1e-30), "o-", ms=3,
                    label={"subset": "initialisation subset (best start)", "full": "full problem",
                           "fixed": "known anchors held"}.get(ph, ph))
    ax.set_xlabel("accepted iteration")
    ax.set_ylabel("cost 0.5 sum rho(r^2)")
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    rc.figure("selfloc_cost", fig, "Self-localization: cost per iteration")
    rc.text("Cost per iteration: " + "; ".join(f"{ph}: {v[0]:.4g} -> {v[-1]:.4g} in {len(v) - 1} iterations"
                                               for ph, v in phases) + ".")


SUBSETS = "selfloc_subsets.parquet"


def _figures(rc, known_ids) -> None:
    """Figures 7.6 / 7.7 from the subset solutions the localize stage wrote, if it did."""
    import matplotlib.pyplot as plt   # lazy: pyplot is heavy, only when a figure is drawn

    d = rc.exp.stage_dir("localize")
    try:
        listed = set(json.loads((d / "summary.json").read_text())["provenance"]["outputs"])
    except (OSError, ValueError, KeyError):
        listed = set()
    if SUBSETS not in listed or not (d / SUBSETS).exists():
        rc.text(f"(Figures 7.6 and 7.7, the solution from m = {', '.join(map(str, GROWING_M))} tag points, need "
                f"`artifacts/localize/{SUBSETS}`, which this localize stage does not write.)")
        return
    tab = read_parquet(d / SUBSETS).to_pydict()
    series = np.array(tab["series"], dtype=object)
    ms = np.array(tab["m"], dtype=int)
    kind = np.array(tab["kind"], dtype=object)
    x = np.array([np.nan if v is None else v for v in tab["x"]], float)
    y = np.array([np.nan if v is None else v for v in tab["y"]], float)
    tx = np.array([np.nan if v is None else v for v in tab.get("truth_x", [None] * len(x))], float)
    ty = np.array([np.nan if v is None else v for v in tab.get("truth_y", [None] * len(x))], float)
    status = np.array(tab.get("status", ["ok"] * len(x)), dtype=object)
    A = [(a.x, a.y) for a in rc.exp.anchors if a.x is not None and a.y is not None]
    for name, key, title in (
            ("selfloc_growing_m", "growing", "Figure 7.6: self-localization from the first m tag points"),
            ("selfloc_subsampled", "subsampled",
             f"Figure 7.7: self-localization from m tag points, 1 of every {SUBSAMPLE_EVERY}")):
        mvals = sorted(set(ms[series == key].tolist()))
        if not mvals:
            continue
        ncol = min(3, len(mvals))
        nrow = -(-len(mvals) // ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(3.7 * ncol, 3.6 * nrow), squeeze=False)
        for ax, m in zip(axes.ravel(), mvals):
            sel = (series == key) & (ms == m)
            if A:
                ax.plot([a[0] for a in A], [a[1] for a in A], "rD", ms=7, label="anchors (config)")
            an = sel & (kind == "anchor")
            pt = sel & (kind == "point")
            ax.plot(x[an], y[an], "b^", ms=7, mfc="none", label="anchors (estimated)")
            ax.plot(x[pt], y[pt], "b+", ms=6, label="tag points (estimated)")
            if np.isfinite(tx[pt]).any():
                ax.plot(tx[pt], ty[pt], "r+", ms=6, label="tag points (truth)")
            st = next((str(v) for v in status[sel] if v and v != "ok"), "")
            ax.set_title(f"m = {m}" + (f": {st[:40]}" if st else ""), fontsize=9)
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(True, lw=0.3)
        for ax in axes.ravel()[len(mvals):]:
            ax.axis("off")
        axes.ravel()[0].legend(fontsize=7, loc="best")
        fig.suptitle(f"{title} ({rc.exp.name}; known anchors {', '.join(known_ids)})", fontsize=10)
        fig.tight_layout()
        rc.figure(name, fig, title)


SECTION = ReportSection(name="selfloc", title="Self-localization", render=_render, applies=_applies, order=60)
