"""Report section "Two-way ranging": bias and spread of SS-, DS- and SDS-TWR on the same
exchanges (experiments whose ingest wrote ``twr.parquet``).

Every exchange whose six timestamps are present is converted with all three methods
(``[twr]`` tick, wrap, antenna delays), whatever method the log named, and compared with
the true distance: from the calibration run's ``true_distance_m``/``pose``, or from the
ground truth interpolated at the exchange time ``t_package - (n_slots - slot + 1) * slot_s``
(the slot rule of ``uwbloc simulate-twr``; thesis 6.2) for localization runs. Exchanges
with SS-only timestamps (no final message) enter the SS row only. When the experiment was
simulated (``[twr_simulation]``), the closed-form bias of each method is printed beside the
measured one (``uwbloc.core.twr.closed_form_tof``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from uwbloc.config import Experiment
from uwbloc.core import twr as core
from uwbloc.io.formats import get_truth_reader
from uwbloc.options.calibration import match_sources, raw_truth_spec, true_distance
from uwbloc.options.twr import convert, twr_options
from uwbloc.report.base import ReportSection
from uwbloc.schemas.twr import TIMESTAMP_FIELDS

NAMES = {"ss": "SS-TWR (Eq. 2.3)", "ds": "DS-TWR asymmetric (Eq. 2.5 corrected)", "sds": "SDS-TWR (Eq. 2.6)"}


def _applies(exp: Experiment) -> bool:
    return (exp.stage_dir("ingest") / "twr.parquet").exists()


def _col(t, name):
    c = t.column(name).combine_chunks()
    if str(c.type).startswith("dictionary"):
        c = c.cast("string")
    return c


def _timestamps(t) -> list[np.ndarray]:
    out = []
    for f in TIMESTAMP_FIELDS:
        c = t.column(f).combine_chunks()
        v = c.fill_null(-1).to_numpy(zero_copy_only=False).astype(np.int64)
        out.append(v)
    return out


def true_distances(exp: Experiment, twr_table, ranges_table, warn=lambda m: None) -> tuple[np.ndarray, str]:
    """True distance per exchange (NaN when unknown) and a note saying where it came from."""
    n = twr_table.num_rows
    tags = _col(twr_table, "tag").to_pylist()
    nodes = _col(twr_table, "node").to_pylist()
    srcs = _col(twr_table, "source").to_pylist()
    out = np.full(n, np.nan)
    if exp.kind == "calibration":   # the same truth as the calibrate stage's antenna-delay fit
        specs = [raw_truth_spec(exp, i) for i in range(len(exp.raw))]
        idx = match_sources(exp, sorted(set(srcs)))
        cache: dict = {}
        for j, (s, tg, nd) in enumerate(zip(srcs, tags, nodes)):
            k = (idx[s], tg, nd)
            if k not in cache:
                cache[k] = true_distance(exp, specs[k[0]], tg, nd, warn)
            out[j] = cache[k]
        return out, "true distances from the calibration runs' true_distance_m / pose"
    if exp.ground_truth is None or ranges_table is None:
        return out, "no ground truth: bias not available"
    truth = get_truth_reader(exp.ground_truth.format)(exp.ground_truth, exp)
    off = exp.ground_truth.clock_offset
    note_off = ""
    if not isinstance(off, float):
        off, note_off = 0.0, " (clock_offset_s = \"estimate\": taken as 0 here)"
    # t_package and n_slots of each exchange from the ranges table, joined on (source, line)
    r_src = _col(ranges_table, "source").to_pylist()
    r_line = ranges_table.column("line").to_numpy()
    r_t = ranges_table.column("t_package").to_numpy()
    r_ns = ranges_table.column("n_slots").to_numpy()
    key = {(s, int(l)): (float(t), int(k)) for s, l, t, k in zip(r_src, r_line, r_t, r_ns)}
    lines = twr_table.column("line").to_numpy()
    slots = twr_table.column("slot").to_numpy()
    t_ex = np.full(n, np.nan)
    for j, (s, l, sl) in enumerate(zip(srcs, lines, slots)):
        v = key.get((s, int(l)))
        if v is not None:
            t_ex[j] = v[0] - (v[1] - int(sl) + 1) * exp.slot_s + off
    lever = {t.id: t.lever_arm for t in exp.tags}
    anchors = {a.id: a for a in exp.anchors if a.known}
    la = np.array([lever.get(tg, (0.0, 0.0, 0.0)) for tg in tags], dtype=float).reshape(-1, 3)
    apos = np.array([[anchors[nd].x, anchors[nd].y, anchors[nd].z or 0.0] if nd in anchors else [np.nan] * 3
                     for nd in nodes], dtype=float).reshape(-1, 3)
    out = core.truth_distances(t_ex, truth.t, truth.pos, truth.quat, la, apos)
    return out, ("true distances from the ground truth at t_package - (n_slots - slot + 1) * slot_s"
                 + note_off)


def method_rows(exp: Experiment, twr_table, d_true: np.ndarray, node_delays: dict[str, float] | None = None) -> list[dict]:
    """Per method: n, bias, std, RMSE, p95 |error| (m) on the exchanges it can use, and the
    closed-form bias for simulated experiments. ``node_delays`` replaces the configured
    per-node antenna delays (e.g. those the calibrate stage fitted)."""
    opts = twr_options(exp)
    if node_delays is not None:
        opts = dataclasses.replace(opts, antenna_delay_ticks={**opts.antenna_delay_ticks, **node_delays})
    ts = _timestamps(twr_table)
    n = twr_table.num_rows
    nodes = np.array(_col(twr_table, "node").to_pylist(), dtype=object).astype(str)
    tags = np.array(_col(twr_table, "tag").to_pylist(), dtype=object).astype(str)
    recorded = np.array(_col(twr_table, "method").to_pylist(), dtype=object)
    sim = exp.data.get("twr_simulation") if isinstance(exp.data.get("twr_simulation"), dict) else None
    rows = []
    for m in core.METHODS:
        _, tof, dist, reason = _convert(opts, m, nodes, tags, ts, n)
        ok = np.array([r is None for r in reason], bool) & np.isfinite(d_true)
        err = dist[ok] - d_true[ok]
        row = {"method": m, "name": NAMES[m], "recorded": int((recorded == m).sum()), "n": int(ok.sum()),
               "rejected": int(sum(r is not None for r in reason))}
        if err.size:
            row.update(bias_m=float(err.mean()), std_m=float(err.std(ddof=1)) if err.size > 1 else math.nan,
                       rmse_m=float(np.sqrt(np.mean(err ** 2))), p95_m=float(np.percentile(np.abs(err), 95)))
        else:
            row.update(bias_m=math.nan, std_m=math.nan, rmse_m=math.nan, p95_m=math.nan)
        if sim is not None and err.size:
            ea, eb = float(sim["ppm_anchor"]) * 1e-6, float(sim["ppm_tag"]) * 1e-6
            tau = d_true[ok] / core.C
            r1 = float(sim["reply1_s"]) / (1 + eb)
            r2 = float(sim["reply2_s"]) / (1 + ea)
            cf = core.closed_form_tof(m, tau, r1, r2, ea, eb)
            row["predicted_bias_m"] = float(np.mean(cf - tau) * core.C)
        else:
            row["predicted_bias_m"] = math.nan
        row["errors"] = err
        rows.append(row)
    return rows


def _convert(opts, method, nodes, tags, ts, n):
    return convert(opts, np.full(n, method, dtype=object), nodes, tags, *ts)


def _table(rc, name: str, caption: str, rows: list[dict], sim: dict | None) -> None:
    header = ["method", "recorded", "n", "bias (mm)", "std (mm)", "RMSE (mm)", "p95 abs. error (mm)"]
    if sim is not None:
        header.append("closed-form bias (mm)")
    out = []
    for r in rows:
        v = [r["name"], r["recorded"], r["n"], 1e3 * r["bias_m"], 1e3 * r["std_m"], 1e3 * r["rmse_m"],
             1e3 * r["p95_m"]]
        if sim is not None:
            v.append(1e3 * r["predicted_bias_m"])
        out.append(v)
    rc.table(name, caption, header, out, [None, "d", "d", ".2f", ".2f", ".2f", ".2f", ".2f"])


def _render(rc) -> None:
    ctx = rc.stage
    t = ctx.read_table("ingest", "twr")
    if t.num_rows == 0:
        rc.text("The log's T records produced no exchanges.")
        return
    rng_p = rc.exp.stage_dir("ingest") / "ranges.parquet"
    ranges = ctx.read_table("ingest", "ranges") if rng_p.exists() else None
    d_true, note = true_distances(rc.exp, t, ranges, ctx.warn)
    rows = method_rows(rc.exp, t, d_true)
    valid = np.asarray(t.column("valid").to_numpy(zero_copy_only=False), bool)
    reasons = [r for r in _col(t, "reason").to_pylist() if r is not None]
    counts = {r: reasons.count(r) for r in sorted(set(reasons))}
    rc.text(f"{t.num_rows} exchanges in the log ({int(valid.sum())} valid as recorded"
            + ("; rejected: " + ", ".join(f"{k} {v}" for k, v in counts.items()) if counts else "")
            + f"). Each is converted with every method it has timestamps for; {note}.")
    sim = rc.exp.data.get("twr_simulation")
    sim = sim if isinstance(sim, dict) else None
    cap = "Bias and spread of the TWR methods on the same exchanges (distance error vs truth)"
    if sim is not None:
        cap += (f"; simulated: tag {sim.get('ppm_tag')} ppm, anchors {sim.get('ppm_anchor')} ppm, "
                f"replies {1e6 * float(sim.get('reply1_s', 0)):g}/{1e6 * float(sim.get('reply2_s', 0)):g} us")
    _table(rc, "twr_methods", cap + "; antenna delays as in [twr]", rows, sim)
    fitted = rc.exp.stage_dir("calibrate") / "antenna_delays.parquet"
    if rc.exp.kind == "calibration" and fitted.exists():
        fit = ctx.read_table("calibrate", "antenna_delays").to_pylist()
        delays = {r["node"]: float(r["delay_ticks"]) for r in fit}
        rows = method_rows(rc.exp, t, d_true, delays)
        rc.table("twr_antenna_delays", "Antenna delays fitted by the calibrate stage (ticks)",
                 ["node", "delay (ticks)", "std. error (ticks)", "exchanges", "outliers", "RMS residual (mm)"]
                 + (["simulated (ticks)"] if sim is not None and isinstance(sim.get("antenna_delay_ticks"), dict) else []),
                 [[r["node"], r["delay_ticks"], r["std_err_ticks"], r["n"], r["n_outliers"],
                   None if r["rms_residual_m"] is None else 1e3 * r["rms_residual_m"]]
                  + ([sim["antenna_delay_ticks"].get(r["node"])] if sim is not None
                     and isinstance(sim.get("antenna_delay_ticks"), dict) else []) for r in fit],
                 [None, ".2f", ".2f", "d", "d", ".2f", ".2f"])
        _table(rc, "twr_methods_fitted", cap + "; with the fitted antenna delays (fitted on the recorded "
               "method, whose bias they absorb)", rows, sim)
    errs = [(r["name"], r["errors"]) for r in rows if r["errors"].size]
    if errs:
        import matplotlib.pyplot as plt   # lazy: pyplot is heavy, only when a figure is drawn

        fig, ax = plt.subplots(figsize=(6.5, 3.2))
        ax.boxplot([1e3 * e for _, e in errs], whis=(2.5, 97.5), showfliers=False)
        ax.set_xticks(range(1, len(errs) + 1), [n.split(" (")[0] for n, _ in errs])
        ax.set_ylabel("distance error (mm)")
        ax.axhline(0.0, color="0.6", lw=0.8)
        ax.grid(axis="y", alpha=0.3)
        fig.tight_layout()
        rc.figure("twr_methods", fig, "Distance error per TWR method on the same exchanges "
                                      "(box: quartiles, whiskers: 2.5-97.5 %)")


SECTION = ReportSection(name="twr", title="Two-way ranging from timestamps", render=_render,
                        applies=_applies, order=50)

__all__ = ["SECTION", "method_rows", "true_distances"]
