"""Report section "Hardware statistics" (thesis 4.3) for any experiment with ingested ranges.

- Table 4.2: min and mean sampling interval (s) and the maximal sampling rate 1/mean, per
  stream (raw file x tag) and over all streams;
- Table 4.4: measurements obtained rate P(n), n = 0..N, and the total obtained rate
  sum(n P(n)) / N;
- Figure 4.8: normalised histogram of the sampling intervals;
- Figure 4.9: P(n) as a bar chart.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from uwbloc.core import hwstats
from uwbloc.report.base import ReportSection, subplots


def _applies(exp) -> bool:
    return (exp.stage_dir("ingest") / "ranges.parquet").exists()


def streams(ranges):
    """Per-set arrays from the ranges table: set index, t_package, stream label, n_slots, valid count."""
    si = ranges.column("set_index").to_numpy()
    if si.size == 0:
        return None
    first = np.r_[True, si[1:] != si[:-1]]
    t = ranges.column("t_package").to_numpy()[first]
    idx = pa.array(np.flatnonzero(first))   # one label per set: take the first rows in Arrow
    src = ranges.column("source").take(idx).to_pylist()
    tag = ranges.column("tag").take(idx).to_pylist()
    label = np.array([f"{a} [{b}]" for a, b in zip(src, tag)], dtype=object)
    nsl = ranges.column("n_slots").to_numpy()[first]
    valid = ranges.column("valid").to_numpy(zero_copy_only=False)
    # sets are contiguous row runs: count valid per run
    starts = np.flatnonzero(first)
    counts = np.add.reduceat(valid.astype(np.int64), starts)
    return {"t": t, "label": label, "n_slots": nsl, "valid": counts}


def _render(rc) -> None:
    ranges = rc.read_table("ingest", "ranges")
    s = streams(ranges)
    if s is None:
        rc.text("No measurement set was accepted at ingest: no hardware statistics.")
        return
    labels = list(dict.fromkeys(s["label"].tolist()))
    rows, all_iv = [], []
    for lb in labels:
        m = s["label"] == lb
        iv = np.diff(s["t"][m])
        all_iv.append(iv)
        st = hwstats.interval_stats(iv)
        rows.append([lb, int(m.sum()), st.min_s, st.mean_s, st.max_rate_hz])
    iv = np.concatenate(all_iv)
    st = hwstats.interval_stats(iv)
    if len(labels) > 1:
        rows.append(["all", int(len(s["t"])), st.min_s, st.mean_s, st.max_rate_hz])
    rc.table("sampling_intervals", "Sampling intervals between package times (cf. thesis Table 4.2)",
             ["stream", "sets", "min interval (s)", "mean interval (s)", "max sampling rate 1/mean (Hz)"],
             rows, [None, "d", ".4f", ".4f", ".4f"])

    N = int(s["n_slots"].max())
    full = s["n_slots"] == N
    p = hwstats.obtained_rate(s["valid"][full], N)
    total = hwstats.total_obtained_rate(p)
    note = None
    if not full.all():
        note = f"{int((~full).sum())} sets polled fewer than N = {N} nodes and are not counted."
    rc.table("ranges_obtained_rate", f"Measurements obtained rate P(n) of n valid distances in a set of N = {N} "
             "(cf. thesis Table 4.4); total = sum(n P(n)) / N",
             [f"n={n}" for n in range(N + 1)] + ["total"], [[*p.tolist(), total]], [".3f"] * (N + 2), note=note)

    if not rc.thesis_figures:
        rc.thesis_figures_note("Figures 4.8 and 4.9 (sampling intervals, obtained rate)")
        return
    if iv.size:
        edges, frac = hwstats.interval_histogram(iv, bin_s=_bin(iv))
        fig, ax = subplots(figsize=(6, 3.5))
        ax.bar(edges[:-1], frac, width=np.diff(edges), align="edge", color="#4C72B0", edgecolor="white",
               label=f"{iv.size} intervals")
        ax.axvline(st.mean_s, color="#C44E52", ls="--", label=f"mean {st.mean_s:.3f} s")
        ax.axvline(st.min_s, color="#55A868", ls=":", label=f"min {st.min_s:.3f} s")
        ax.set_xlabel("interval between package times (s)")
        ax.set_ylabel("fraction of intervals")
        ax.set_title(f"{rc.exp.name}: sampling intervals")
        ax.legend()
        ax.grid(alpha=0.3)
        fig.tight_layout()
        rc.figure("sampling_intervals_histogram", fig, "Normalised histogram of the sampling intervals (cf. thesis Fig. 4.8)")

    fig, ax = subplots(figsize=(6, 3.5))
    ax.bar(np.arange(N + 1), p, color="#4C72B0", label=f"{int(full.sum())} sets, total rate {total:.3f}")
    ax.set_xticks(np.arange(N + 1))
    ax.set_xlabel(f"number n of valid distances in a set (of N = {N})")
    ax.set_ylabel("P(n) (fraction of sets)")
    ax.set_ylim(0, 1)
    ax.set_title(f"{rc.exp.name}: measurements obtained rate")
    ax.legend(loc="upper left")
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    rc.figure("ranges_obtained_rate", fig, "Measurements obtained rate P(n) (cf. thesis Fig. 4.9)")


def _bin(iv: np.ndarray) -> float:
    """A readable bin width: about 30 bins over the range, rounded to 1/2/5 x 10^k."""
    span = max(float(np.percentile(iv, 99)) if iv.size > 10 else float(iv.max()), 1e-3)
    raw = span / 30
    k = 10 ** np.floor(np.log10(raw))
    for m in (1, 2, 5, 10):
        if raw <= m * k:
            return float(m * k)
    return float(raw)


SECTION = ReportSection(name="hardware", title="Hardware statistics (thesis 4.3)", render=_render,
                        applies=_applies, order=40)
