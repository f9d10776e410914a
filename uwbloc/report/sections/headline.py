"""Report section "Scores" (first on the page): the answer.

Everything is read from ``artifacts/score/`` (``scores.json``, ``errors.parquet``); without
scores (no ground truth) the section shows the estimated tracks (``tracks``) instead:

- the headline table: one row per estimator (and tag) with RMSE, median, p95, max, n, the
  PCRLB and RMSE / PCRLB where the score stage has a bound (simulated runs), the best RMSE
  marked;
- ``error_cdf``: the empirical CDF of the position error, one line per estimator;
- ``error_over_time``: small multiples, one panel per estimator on shared axes;
- ``track_view``: the truth and the best estimator's estimates coloured by their error (so
  both stay visible at any scale), with a zoomed inset around the largest error where the
  truth and the estimates of the best and the worst estimator are drawn as lines.

The thesis' own tables and figures (Table 7.2 with every column, Figures 7.1-7.3) follow
later on the page (``scores.py``).
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from uwbloc.report.base import ReportSection, estimator_rank, numpy_columns, read_parquet, subplots

PALETTE = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf", "#7f7f7f"]
MAX_POINTS = 4000  # per series in the small multiples and the track view (evenly decimated; stated)
MAX_PANELS = 12  # small multiples beyond this: the best ones (the table has all)


def _applies(exp) -> bool:
    return exp.kind == "localization" and ((exp.stage_dir("score") / "scores.json").exists()
                                           or (exp.stage_dir("localize") / "trajectory.parquet").exists())


def ordered_keys(scores: dict) -> list[str]:
    return sorted((k_ for k_, v in scores.items() if isinstance(v, dict)), key=estimator_rank)


def colours(keys: list[str]) -> dict[str, str]:
    return {k: PALETTE[i % len(PALETTE)] for i, k in enumerate(keys)}


def _dec(idx: np.ndarray, n: int = MAX_POINTS) -> np.ndarray:
    return idx if len(idx) <= n else idx[np.linspace(0, len(idx) - 1, n).astype(int)]


def _is(err: dict, k: str) -> np.ndarray:
    """The rows of estimator key ``k`` ("algorithm/tag")."""
    return err["code"] == err["codes"].get(k, -1)


def load_errors(exp) -> dict | None:
    """errors.parquet as numpy columns (only when the score stage listed it), or None."""
    d = exp.stage_dir("score")
    try:
        listed = set(json.loads((d / "summary.json").read_text())["provenance"]["outputs"])
    except (OSError, ValueError, KeyError):
        return None
    if "errors.parquet" not in listed or not (d / "errors.parquet").exists():
        return None
    t = read_parquet(d / "errors.parquet")
    want = [c for c in ("algorithm", "tag", "t", "status", "error_m", "x", "y", "truth_x", "truth_y")
            if c in t.column_names]
    t = t.select(want)
    key = pc.binary_join_element_wise(pc.cast(t["algorithm"], "string"), pc.cast(t["tag"], "string"), "/")
    cols = numpy_columns(t.drop_columns(["algorithm", "tag"]))
    enc = pa.chunked_array(key).combine_chunks().dictionary_encode()   # integer codes: one mask per estimator is an int comparison
    codes = {v: i for i, v in enumerate(enc.dictionary.to_pylist())}
    out = {"code": np.asarray(enc.indices.fill_null(-1).to_numpy(zero_copy_only=False), np.int64), "codes": codes,
           "ok": cols.pop("status") == "ok"}
    out.update(cols)   # t, error_m, x, y, truth_x, truth_y: float64, NaN for null
    return out


def _render(rc) -> None:
    exp = rc.exp
    d = exp.stage_dir("score")
    if exp.ground_truth is None or not (d / "scores.json").exists():  # (a score/ left from an older config: ignored)
        _tracks_without_truth(rc)
        return
    try:
        scores = json.loads((d / "scores.json").read_text())
    except (OSError, ValueError):
        rc.text("The score stage's `scores.json` is unreadable: run `uwbloc score --force`.")
        return
    keys = ordered_keys(scores)
    if not keys:
        rc.text("No estimator was scored.")
        return
    rmse = {k: scores[k].get("rmse_m") for k in keys}
    finite = [v for v in rmse.values() if v is not None]
    best = min(finite) if finite else None
    has_bound = any(scores[k].get("pcrlb_rmse_m") is not None for k in keys)
    header = ["Estimator", "RMSE (m)", "median (m)", "p95 (m)", "max (m)", "n"]
    fmts = [None, ".4f", ".4f", ".4f", ".4f", "d"]
    if has_bound:
        header += ["PCRLB (m)", "RMSE / PCRLB"]
        fmts += [".4f", ".2f"]
    header.append("best")
    fmts.append(None)
    rows = []
    for k in keys:
        v = scores[k]
        row = [k, v.get("rmse_m"), v.get("median_m"), v.get("p95_m"), v.get("max_m"), v.get("n")]
        if has_bound:
            row += [v.get("pcrlb_rmse_m"), v.get("ratio")]
        row.append("★" if best is not None and v.get("rmse_m") == best and len(keys) > 1 else "")
        rows.append(row)
    note = ("2D/3D position error against the ground truth, estimates outside its span or in its gaps excluded "
            "(details, velocity RMSE and evaluation windows: Table 7.2 below).")
    if has_bound:
        note += (" PCRLB: the posterior Cramér-Rao bound along the true trajectory (RMSE / PCRLB = 1 is the best "
                 "any unbiased filter can do; batch solutions have no filter bound).")
    rc.table("scores", "Position error per estimator", header, rows, fmts, note=note)

    err = load_errors(exp)
    if err is None or "error_m" not in err:
        rc.text("(No per-epoch errors in `artifacts/score/errors.parquet`: figures skipped.)")
        return
    cols = colours(keys)
    _cdf(rc, err, keys, cols, rmse)
    _over_time(rc, err, keys, cols, rmse)
    if "truth_x" in err and "x" in err:
        _track(rc, err, keys, rmse)


def _cdf(rc, err, keys, cols, rmse) -> None:
    fig, ax = subplots(figsize=(8.0, 3.6))
    hi = 0.0
    for k in keys:
        e = err["error_m"][_is(err, k) & err["ok"]]
        e = np.sort(e[np.isfinite(e)])
        if not len(e):
            continue
        hi = max(hi, float(np.percentile(e, 99)))
        p = np.arange(1, len(e) + 1) / len(e)
        i = _dec(np.arange(len(e)), 2000)
        r = rmse.get(k)
        ax.step(e[i], p[i], where="post", lw=1.3, color=cols[k],
                label=f"{k} (RMSE {r:.3f} m)" if r is not None else k)
    ax.set_xlim(0.0, hi * 1.05 if hi > 0 else 1.0)
    ax.set_ylim(0.0, 1.0)
    ax.set_xlabel("position error (m)")
    ax.set_ylabel("fraction of estimates")
    ax.grid(alpha=0.3)
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8, frameon=False)
    fig.subplots_adjust(left=0.08, right=0.62, bottom=0.15, top=0.96)
    rc.figure("error_cdf", fig, "Error CDF: the fraction of estimates within a given position error, per estimator "
              "(x axis up to the 99th percentile of the worst)")


def _over_time(rc, err, keys, cols, rmse) -> None:
    shown = keys
    if len(keys) > MAX_PANELS:
        shown = sorted(keys, key=lambda k: (rmse.get(k) is None, rmse.get(k) or 0.0))[:MAX_PANELS]
        shown = [k for k in keys if k in shown]
    n = len(shown)
    allerr = err["error_m"][err["ok"] & np.isin(err["code"], [err["codes"].get(k, -1) for k in shown])]
    allerr = allerr[np.isfinite(allerr)]
    top = float(np.percentile(allerr, 99.5)) * 1.1 if len(allerr) else 1.0
    fig, axs = subplots(n, 1, figsize=(9.0, 0.55 + 0.95 * n), sharex=True, sharey=True, squeeze=False)
    clipped = False
    for ax, k in zip(axs[:, 0], shown):
        m = np.flatnonzero(_is(err, k) & err["ok"])
        i = _dec(m)
        e = err["error_m"][i]
        clipped |= bool(np.any(e > top))
        ax.plot(err["t"][i], np.minimum(e, top), "-", lw=0.7, color=cols[k])
        r = rmse.get(k)
        ax.text(0.005, 0.92, f"{k}" + (f"  RMSE {r:.3f} m" if r is not None else ""), transform=ax.transAxes,
                fontsize=8, va="top", ha="left", bbox=dict(boxstyle="square,pad=0.15", fc="white", ec="none", alpha=0.8))
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    axs[0, 0].set_ylim(0.0, top)
    axs[-1, 0].set_xlabel("time (s, UWB clock)", fontsize=8)
    fig.text(0.01, 0.5, "position error (m)", rotation=90, va="center", fontsize=8)
    fig.subplots_adjust(left=0.07, right=0.99, bottom=0.5 / (0.55 + 0.95 * n) + 0.02, top=0.99, hspace=0.08)
    more = f"; the {len(shown)} lowest-RMSE of {len(keys)} estimators" if len(shown) < len(keys) else ""
    rc.figure("error_over_time", fig, "Position error over time, one panel per estimator (same axes"
              + ("; errors above the 99.5th percentile drawn at the top" if clipped else "") + more + ")")


def _track(rc, err, keys, rmse) -> None:
    from mpl_toolkits.axes_grid1.inset_locator import mark_inset   # lazy: matplotlib is heavy, only when the track is drawn

    ranked = sorted((k for k in keys if rmse.get(k) is not None), key=lambda k: rmse[k])
    if not ranked:
        return
    best, worst = ranked[0], ranked[-1]
    tag = best.split("/", 1)[1] if "/" in best else ""
    mb = np.flatnonzero(_is(err, best) & err["ok"] & np.isfinite(err["truth_x"]))
    if not len(mb):
        return
    tx, ty = err["truth_x"][mb], err["truth_y"][mb]
    ex, ey, ee = err["x"][mb], err["y"][mb], err["error_m"][mb]
    fig, ax = subplots(figsize=(8.6, 6.2))
    i = _dec(np.arange(len(mb)))
    ax.plot(tx[i], ty[i], "-", color="0.15", lw=0.8, label=f"truth ({tag})", zorder=2)
    vmax = float(np.percentile(ee, 99)) if len(ee) else 1.0
    sc = ax.scatter(ex[i], ey[i], c=ee[i], s=5, cmap="viridis", vmin=0.0, vmax=vmax or 1.0, zorder=3,
                    linewidths=0, label=f"{best} estimates (colour = error)", rasterized=len(i) > 3000)
    anchors = [(a.id, a.x, a.y) for a in rc.exp.anchors if a.x is not None and a.y is not None]
    if anchors:
        ax.plot([a[1] for a in anchors], [a[2] for a in anchors], "D", color="#c0392b", ms=6, zorder=4,
                label="anchors")
        for aid, x, y in anchors:
            ax.annotate(aid, (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7, color="#c0392b")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    cb = fig.colorbar(sc, ax=ax, shrink=0.7, pad=0.02)
    cb.set_label(f"{best} position error (m)")
    ax.legend(loc="upper center", fontsize=7, framealpha=0.85)
    # zoomed inset: a window around the best estimator's largest error, a tenth of the track's extent
    j = int(np.nanargmax(ee))
    span = max(float(np.nanmax(tx) - np.nanmin(tx)), float(np.nanmax(ty) - np.nanmin(ty)), 1e-6)
    half = max(span * 0.05, 4.0 * float(np.nanmedian(ee)), float(ee[j]) * 1.5)
    cx, cy = tx[j], ty[j]
    ins = ax.inset_axes([0.62, 0.02, 0.36, 0.36])
    for k, style, c in (((worst, "-", "#d62728"),) if worst != best else ()) + ((best, "-", "#1f77b4"),):
        m = np.flatnonzero(_is(err, k) & err["ok"])
        w = m[(np.abs(err["x"][m] - cx) < half) & (np.abs(err["y"][m] - cy) < half)]
        if len(w):
            ins.plot(err["x"][w], err["y"][w], style, marker=".", ms=3, lw=0.6, color=c, label=k)
    k = (np.abs(tx - cx) < half) & (np.abs(ty - cy) < half)
    ins.plot(tx[k], ty[k], "-", color="0.15", lw=1.2, label="truth")
    ins.set_xlim(cx - half, cx + half)
    ins.set_ylim(cy - half, cy + half)
    ins.set_aspect("equal")
    ins.tick_params(labelsize=6)
    ins.locator_params(nbins=4)
    ins.set_title(f"zoom ({2 * half:.2f} m wide)", fontsize=7)
    ins.legend(fontsize=6, loc="upper left", framealpha=0.85)
    mark_inset(ax, ins, loc1=2, loc2=4, fc="none", ec="0.5", lw=0.6)
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.08, top=0.98)
    rc.figure("track_view", fig, f"Track: the truth (black line) and the estimates of {best}, the lowest RMSE, "
              f"coloured by their error; inset: {2 * half:.2f} m around its largest error, with {worst} "
              "(highest RMSE) for comparison" + ("" if len(i) == len(mb) else f"; {len(i)} of {len(mb)} points"))


def _tracks_without_truth(rc) -> None:
    """No scores (no ground truth, or not scored yet): the estimated tracks are the answer."""

    p = rc.exp.stage_dir("localize") / "trajectory.parquet"
    t = read_parquet(p, ["algorithm", "tag", "x", "y"])
    key = np.array([f"{a}/{g}" for a, g in zip(t["algorithm"].to_pylist(), t["tag"].to_pylist())], dtype=object)
    x = np.asarray(t["x"].to_numpy(zero_copy_only=False), float)
    y = np.asarray(t["y"].to_numpy(zero_copy_only=False), float)
    keys = ordered_keys({k: {} for k in dict.fromkeys(key.tolist())})
    rc.text("No scores: " + ("the experiment has no `[ground_truth]`." if rc.exp.ground_truth is None
                             else "run `uwbloc score` (or `uwbloc run`) to score against the ground truth.")
            + f" {len(keys)} estimated tracks below.")
    if not keys:
        return
    cols = colours(keys)
    fig, ax = subplots(figsize=(8.6, 6.2))
    for k in keys:
        i = _dec(np.flatnonzero(key == k))
        ax.plot(x[i], y[i], "-", lw=0.8, color=cols[k], label=k)
    anchors = [(a.id, a.x, a.y) for a in rc.exp.anchors if a.x is not None and a.y is not None]
    if anchors:
        ax.plot([a[1] for a in anchors], [a[2] for a in anchors], "D", color="#c0392b", ms=6, label="anchors")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper center", ncol=min(4, len(keys) + 1), framealpha=0.85)
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.08, top=0.98)
    rc.figure("tracks", fig, "Estimated tracks of every estimator (no ground truth to score against)")


SECTION = ReportSection(name="headline", title="Scores", render=_render, applies=_applies, order=1)
