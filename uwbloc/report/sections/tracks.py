"""Report section "tracks": the localization filters in detail.

- Figures 7.4 / 7.5: the normal-form and separated-form EKF tracks over the ground truth,
  the whole run and a 20 s detail with 2-sigma position ellipses (thesis 7.2's figures);
- the Q-/R-factor tuning table (thesis 7.2: RMSE per Q and R factor; the log-likelihood
  when there is no ground truth), from ``localize/tuning.parquet``;
- the PCRLB ratio table for simulated experiments (RMSE / bound per estimator, from
  ``score/scores.json``, bound from ``localize/pcrlb.parquet``);
- the noise identified from the run (range sigma per anchor, acceleration sigma, their
  standard errors) and the self-calibration's offsets, scales and chosen prior;
- outlier handling and consistency per estimator (gated, down-weighted, re-acquisitions,
  NIS per degree of freedom), from ``localize/summary.json``.

The truth is read through ``uwbloc.io.formats.get_truth_reader`` (with the experiment's
numeric ``clock_offset_s``; when it is "estimate", the score stage's offset is used).
"""

from __future__ import annotations

import json

import numpy as np

from uwbloc.io.formats import get_truth_reader
from uwbloc.io.safe_names import safe_name
from uwbloc.report.base import ReportSection, read_columns, read_parquet

FIGS = (("ekf-normal", "ekf_normal_track_and_detail", "Figure 7.4: EKF in normal form (6.1) over the ground truth"),
        ("ekf-separated", "ekf_separated_track_and_detail", "Figure 7.5: EKF in separated form (6.2) over the ground truth"))
DETAIL_S = 20.0


def _applies(exp) -> bool:
    return exp.kind == "localization" and (exp.stage_dir("localize") / "trajectory.parquet").exists()


def _truth(exp):
    """(t in UWB time, pos (n, 3)) or None."""
    gt = exp.ground_truth
    if gt is None:
        return None
    off = gt.clock_offset
    if isinstance(off, str):
        s = exp.stage_dir("score") / "summary.json"
        try:
            off = float(json.loads(s.read_text())["clock_offset"]["offset_s"])
        except (OSError, ValueError, KeyError, TypeError):
            return None
    try:
        tr = get_truth_reader(gt.format)(gt, exp)
    except Exception:  # noqa: BLE001 - a figure without truth is still useful
        return None
    return np.asarray(tr.t, float) - float(off), np.asarray(tr.pos, float)


def _ellipse(ax, x, y, cxx, cxy, cyy, color):
    C = np.array([[cxx, cxy], [cxy, cyy]])
    if not np.all(np.isfinite(C)):
        return
    w, V = np.linalg.eigh(C)
    a = np.linspace(0, 2 * np.pi, 40)
    pts = V @ (2.0 * np.sqrt(np.maximum(w, 0))[:, None] * np.vstack([np.cos(a), np.sin(a)]))
    ax.plot(x + pts[0], y + pts[1], "-", color=color, lw=0.5, alpha=0.6)


def _figures(rc, traj: dict, truth) -> None:
    import matplotlib.pyplot as plt   # lazy: pyplot is heavy, only when a figure is drawn

    alg = np.array(traj["algorithm"], dtype=object)
    tag = np.array(traj["tag"], dtype=object)
    t = np.array(traj["t"], float)
    x = np.array(traj["x"], float)
    y = np.array(traj["y"], float)
    cov = {k: np.asarray(traj[k], float) for k in ("cov_xx", "cov_xy", "cov_yy")}
    for name, fig_name, caption in FIGS:
        tags = list(dict.fromkeys(tag[alg == name].tolist()))
        if not tags:
            continue
        fig, axs = plt.subplots(len(tags), 2, figsize=(10, 4.6 * len(tags)), squeeze=False)
        for r, g in enumerate(tags):
            m = np.nonzero((alg == name) & (tag == g))[0]
            ax, az = axs[r]
            if truth is not None:
                ax.plot(truth[1][:, 0], truth[1][:, 1], "-", color="0.35", lw=1.0, label="truth")
            ax.plot(x[m], y[m], "+", ms=3, color="#1f77b4", alpha=0.8, label=name, rasterized=len(m) > 3000)
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(f"{name} / {g}: {len(m)} estimates", fontsize=10)
            # detail: DETAIL_S seconds from the middle of the run, 2-sigma ellipses
            tm = t[m]
            t0 = tm[len(tm) // 2]
            d = m[(tm >= t0) & (tm <= t0 + DETAIL_S)]
            if truth is not None:
                k = (truth[0] >= t0 - 1) & (truth[0] <= t0 + DETAIL_S + 1)
                az.plot(truth[1][k, 0], truth[1][k, 1], "-", color="0.35", lw=1.0)
            az.plot(x[d], y[d], "+-", ms=4, lw=0.5, color="#1f77b4")
            for i in d:
                _ellipse(az, x[i], y[i], cov["cov_xx"][i], cov["cov_xy"][i], cov["cov_yy"][i], "#1f77b4")
            az.set_aspect("equal", adjustable="datalim")
            az.set_title(f"detail {t0:.1f}-{t0 + DETAIL_S:.1f} s, 2-sigma ellipses", fontsize=10)
            for a_ in (ax, az):
                a_.set_xlabel("x (m)")
                a_.set_ylabel("y (m)")
                a_.grid(alpha=0.3)
            ax.legend(loc="best", fontsize=7)
        fh = 4.6 * len(tags)  # fixed margins: tight_layout would draw every panel once more
        fig.subplots_adjust(left=0.08, right=0.98, bottom=0.5 / fh, top=1 - 0.35 / fh, wspace=0.25, hspace=0.3)
        rc.figure(fig_name, fig, caption + ("" if truth is not None else " (no ground truth available)"))


def _tuning_table(rc, tun: dict) -> None:
    if not tun["q_factor"]:
        return
    for g in dict.fromkeys(tun["tag"]):
        idx = [i for i, tg in enumerate(tun["tag"]) if tg == g]
        crit = tun["criterion"][idx[0]]
        key, label, fmt = (("rmse_m", "position RMSE (m)", ".4f") if crit == "rmse"
                           else ("loglik", "innovation log-likelihood", ".1f"))
        qs = sorted({tun["q_factor"][i] for i in idx})
        rs = sorted({tun["r_factor"][i] for i in idx})
        val = {(tun["q_factor"][i], tun["r_factor"][i]): (tun[key][i], tun["best"][i]) for i in idx}
        rows = []
        for q in qs:
            row = [f"{q:g}"]
            for r in rs:
                v, best = val.get((q, r), (None, False))
                row.append("–" if v is None else format(v, fmt) + (" *" if best else ""))
            rows.append(row)
        rc.table(f"tuning_{safe_name(g)}", f"Tuning ({g}): {label} of the normal-form EKF per Q factor (rows) and R factor "
                 f"(columns); * = best by the {crit} criterion", ["Q factor"] + [f"R x{r:g}" for r in rs], rows,
                 note="Q = q_factor * Q(accel_sigma), R = r_factor * diag(sigma^2); the whole grid runs in one "
                      "batched call (uwbloc.core.estimators.tuning).")


def _render(rc) -> None:
    exp = rc.exp
    d = exp.stage_dir("localize")
    summary = json.loads((d / "summary.json").read_text())
    if rc.thesis_figures:
        _figures(rc, read_columns(d / "trajectory.parquet", ["algorithm", "tag", "t", "x", "y", "cov_xx", "cov_xy",
                                                             "cov_yy"]), _truth(exp))
    else:
        rc.thesis_figures_note("Figures 7.4 and 7.5 (EKF tracks with a detail and 2-sigma ellipses)")
    if (d / "tuning.parquet").exists():
        _tuning_table(rc, read_parquet(d / "tuning.parquet").to_pydict())
    # PCRLB ratios (simulated experiments, after scoring)
    sp = exp.stage_dir("score") / "scores.json"
    if "simulation" in exp.data and sp.exists():
        scores = json.loads(sp.read_text())
        rows = [[k, v.get("rmse_m"), v.get("pcrlb_rmse_m"), v.get("ratio")] for k, v in scores.items()
                if isinstance(v, dict) and v.get("pcrlb_rmse_m") is not None]
        if rows:
            rc.table("pcrlb_ratio", "RMSE against the posterior Cramer-Rao bound along the true trajectory "
                     "(separated form and rts: the separated-form bound; others: the normal-form bound)",
                     ["Estimator", "RMSE (m)", "PCRLB (m)", "RMSE / bound"], rows, [None, ".4f", ".4f", ".3f"],
                     note="Bound: Tichavsky et al. recursion with the simulation's Q (accel_sigma_mps2), R "
                          "(sigma_m per node) and missing pattern; the tests check the EKF against it on 20 seeds.")
    _noise_tables(rc, summary)
    rows = []
    for key, e in summary.get("estimates", {}).items():
        rows.append([key, e.get("n"), e.get("n_ranges_used"), e.get("n_gated"), e.get("n_downweighted"),
                     e.get("gate_resets"), e.get("mean_nis_per_dof")])
    if rows:
        rc.table("filter_consistency", "Ranges used and rejected per estimator, re-acquisitions, and the mean NIS "
                 "per degree of freedom (1 when the noise model is right)",
                 ["Estimator", "estimates", "ranges used", "gated", "down-weighted", "re-acquisitions", "NIS/dof"],
                 rows, [None, None, None, None, None, None, ".3f"])


def _times(v, f: float):
    """``v`` in another unit (m -> mm: f = 1e3), or None when the summary has no value."""
    return None if v is None else f * v


def _noise_tables(rc, summary: dict) -> None:
    """What the localize stage identified from the run (no ground truth): each tag's range
    sigma per anchor and acceleration sigma with their standard errors (``summary["noise"]``),
    and each self-calibrating estimator's offsets and scales with the prior the evidence chose
    (``estimates[...]["anchor_bias_m"]``, ``["nuisance_prior"]``) with the range sigma it used
    (``["noise_sigma_m"]``: the noise identified again under those offsets and scales)."""
    noise = summary.get("noise") or {}
    rows, methods = [], set()
    for tag, n in noise.items():
        if not isinstance(n, dict):
            continue
        methods.add(str(n.get("method", "")))
        for a, e in (n.get("anchors") or {}).items():
            rows.append([tag, a, e.get("sigma_m"), e.get("sigma_se_m"), e.get("outlier_fraction"),
                         e.get("innovation_autocorrelation"), e.get("colored_inflation"), n.get("accel_sigma"),
                         n.get("accel_sigma_se")])
    if rows:
        rc.table("noise_identified", "Noise identified from the run (no ground truth): range sigma per anchor and "
                 "the tag's acceleration sigma, each with its standard error",
                 ["Tag", "Anchor", "sigma (m)", "se (m)", "outliers", "lag-1 autocorr.", "R inflation",
                  "accel sigma (m/s^2)", "se"], rows, [None, None, ".4f", ".4f", ".3f", ".2f", ".2f", ".4f", ".4f"],
                 note="Method: " + "; ".join(sorted(m for m in methods if m)) + ". Settings written in the "
                      "experiment file are used as written (docs/localization.md, noise identification).")
    rows, priors = [], []
    for key, e in summary.get("estimates", {}).items():
        bias, scale = e.get("anchor_bias_m"), e.get("anchor_scale")
        if not isinstance(bias, dict) and not isinstance(scale, dict):
            continue
        bias, scale = bias or {}, scale or {}
        bs, ss = e.get("anchor_bias_std_m") or {}, e.get("anchor_scale_std") or {}
        sig = e.get("noise_sigma_m") or {}
        for a in dict.fromkeys([*bias, *scale]):
            rows.append([key, a, _times(bias.get(a), 1e3), _times(bs.get(a), 1e3), _times(scale.get(a), 1e6),
                         _times(ss.get(a), 1e6), sig.get(a)])
        pr = e.get("nuisance_prior")
        if isinstance(pr, dict):
            priors.append([key, pr.get("method"), pr.get("rounds"), pr.get("identified"),
                           *(_times(pr.get(k), f) for k, f in (("anchor_bias_sigma", 1e3), ("anchor_bias_common_sigma", 1e3),
                                                               ("anchor_scale_sigma", 1e6),
                                                               ("anchor_scale_common_sigma", 1e6)))])
    if rows:
        rc.table("self_calibration", "Per-anchor range offset and scale estimated with the trajectory "
                 "(batch-selfcal; posterior mean and std given the prior below), and the range sigma it used: "
                 "the noise identified again on the ranges corrected by them (empty: the noise was written)",
                 ["Estimator", "Anchor", "offset (mm)", "std (mm)", "scale (ppm)", "std (ppm)", "range sigma (m)"],
                 rows, [None, None, ".1f", ".1f", ".0f", ".0f", ".4f"])
    if priors:
        rc.table("self_calibration_prior", "The offset/scale prior's stds: those not written in the experiment "
                 "file chosen from the run by the evidence (docs/batch.md)",
                 ["Estimator", "method", "rounds", "identified", "offset diff. (mm)", "offset common (mm)",
                  "scale diff. (ppm)", "scale common (ppm)"], priors, [None, None, None, None, ".2f", ".1f", ".1f", ".0f"])


SECTION = ReportSection(name="tracks", title="Localization filters: tracks, tuning, bound", render=_render,
                        applies=_applies, order=75)
