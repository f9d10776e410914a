"""Stage ``score``: every estimate against the ground truth (thesis 7.1.2, Tables 7.1/7.2).

Reads ``localize/trajectory.parquet`` (and ``anchors.parquet`` when an estimator estimated
anchor positions) and the ``[ground_truth]`` file; associates each estimate with the truth
(:mod:`uwbloc.core.association`: interpolation at the truth's own rate, gaps and the span
excluded and counted, lever arm through the body orientation, clock offset given or
estimated with its uncertainty) and computes the metrics (:mod:`uwbloc.core.metrics`).

Options (``[score]``)::

    dimension = 2            # 2 (x, y) or 3; default: [experiment] dimension
    max_gap_s = 0.05         # truth gap threshold; default 4 median truth periods
    windows = [[t0, t1], ...]  # UWB-clock windows scored separately (windows.json)
    algorithms = ["ekf-normal", ...]  # default: every algorithm in trajectory.parquet
    offset_search_s = 1.0    # clock offset search range +- (when clock_offset_s = "estimate")
    offset_from = [...]      # algorithms whose estimates the offset is fitted on (default: all
                             # but [[localize.external]] trajectories)
    offset_bootstrap = 200   # bootstrap replicates for the offset's uncertainty
    offset_block_s = 5.0     # bootstrap block length (s)
    offset_method = "trajectory"  # or "ranges": from range residuals against the true path
    offset_crosscheck = true # also compute the other method (when ranges exist) and compare
    offset_max_ranges = 20000  # ranges used by the range-residual method (evenly subsampled)

Outputs: ``scores.json`` (the contract: per ``"<algorithm>/<tag>"``: rmse_m, min_m, max_m,
median_m, p95_m, vel_rmse_mps, n, + pcrlb_kind, pcrlb_rmse_m and ratio for simulated experiments
(the bound of the estimator's own kind: filter or smoother, over the sets both cover), and
the exclusion counts), ``errors.parquet``, ``truth_track.parquet``, ``anchor_errors.parquet``
(self-localization), ``windows.json``, ``score.mcap``, ``tum/<algorithm>_<tag>_{est,ref}.tum``
(the associated pairs, for evo).
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa

from uwbloc.config import Experiment
from uwbloc.core import association as asc
from uwbloc.core import metrics
from uwbloc.core.association import OffsetEstimate, TruthSeries
from uwbloc.core.groups import factorize_coded, group_rows
from uwbloc.errors import ConfigError, StageInputError, UwblocError
from uwbloc.io import mcap_encode as menc
from uwbloc.io import parquet
from uwbloc.io.parquet import codes_in, dictionary_array, dictionary_codes
from uwbloc.io.formats import get_truth_reader
from uwbloc.io.formats._rangelog import Interner
from uwbloc.io.formats.tum import write_tum
from uwbloc.io.mcap_io import MessageBuffer
from uwbloc.io.safe_names import safe_name
from uwbloc.io.spill import Spill, StreamColumns
from uwbloc.pipeline.base import Output, Stage, StageContext, register
from uwbloc.schemas.score import ANCHOR_ERRORS, ERRORS, RANGE_RESIDUALS, TRUTH_TRACK

STAGE = "score"


def _section(exp: Experiment) -> dict:
    s = exp.section(STAGE)
    dim = s.int("dimension", exp.dimension)
    if dim not in (2, 3):
        raise ConfigError(exp.config_path, "score.dimension", "2 or 3", dim)
    gap = s.float("max_gap_s", None, min=0.0, min_exclusive=True)
    windows = []
    for i, w in enumerate(s.list("windows", [])):
        if (not isinstance(w, list) or len(w) != 2
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in w) or not w[0] < w[1]):
            raise ConfigError(exp.config_path, f"score.windows[{i}]", "[t0, t1] with t0 < t1 (UWB clock, s)", w)
        windows.append([float(w[0]), float(w[1])])
    algs = s.list("algorithms", None, item=str)
    p = {"dimension": dim, "max_gap_s": gap, "windows": windows, "algorithms": algs,
         "offset_search_s": s.float("offset_search_s", 1.0, min=0.0, min_exclusive=True),
         "offset_from": s.list("offset_from", None, item=str),
         "offset_bootstrap": s.int("offset_bootstrap", 200, min=2),
         "offset_block_s": s.float("offset_block_s", 5.0, min=0.0, min_exclusive=True),
         "offset_method": s.str("offset_method", "trajectory", choices=("trajectory", "ranges")),
         "offset_crosscheck": s.bool("offset_crosscheck", True),
         "offset_max_ranges": s.int("offset_max_ranges", 20000, min=10)}
    s.check_unknown()
    return p


def _params(exp: Experiment) -> dict:
    gt = exp.ground_truth
    p = _section(exp)
    p["ground_truth"] = {"format": gt.format, "clock_offset_s": gt.clock_offset, "options": gt.options}
    p["tags"] = {t.id: list(t.lever_arm) for t in exp.tags}
    p["anchors"] = {a.id: [a.x, a.y, a.z] for a in exp.anchors}
    if "simulation" in exp.data:
        p["simulation"] = exp.data["simulation"]
    return p


def _inputs(exp: Experiment) -> list[Path]:
    """The ground truth file, or every file a ``{tag}`` file name matches."""
    return exp.ground_truth.files() if exp.ground_truth else []


def load_truth(exp: Experiment, tag: str | None = None):
    """Read the experiment's ground truth (``tag``'s own file when there is one per tag) with
    its registered reader -> (Truth, TruthSeries)."""
    gt = exp.ground_truth if tag is None else exp.ground_truth.for_tag(tag)
    reader = get_truth_reader(gt.format, f"{exp.config_path}: ground_truth.format: ")
    truth = reader(gt, exp)
    try:
        series = TruthSeries(truth.t, truth.pos, truth.quat, truth.vel)
    except ValueError as e:
        raise UwblocError(f"{gt.file}: ground truth unusable: {e}") from None
    return truth, series


def _col(tab: pa.Table, name: str, n: int) -> np.ndarray:
    if name in tab.column_names:
        return np.asarray(tab.column(name).to_numpy(zero_copy_only=False), dtype=float)
    return np.full(n, np.nan)


def _str_col(tab: pa.Table, name: str) -> np.ndarray:
    return np.asarray(tab.column(name).cast(pa.string()).to_pylist(), dtype=object)


_TRACK_COLUMNS = ["algorithm", "tag", "t", "x", "y", "z", "vx", "vy", "vz"]   # what _tracks reads (the
# trajectory's covariances and NIS are not scored: a building-day's would be gigabytes)


class _Tracks:
    """trajectory.parquet as one track per (algorithm, tag), in a stable order (per algorithm,
    in order of first appearance, its tags in order of their first row), never whole in
    memory: the table is read in pieces and grouped by tag on disk
    (:class:`uwbloc.io.spill.Spill`); ``tracks``: each track's algorithm and tag; :meth:`load`
    reads one track's estimates (finite times, sorted stably by time)."""

    def __init__(self, ctx: StageContext, algorithms: list[str] | None, store):
        have = parquet.read_schema(ctx.input_path("localize", "trajectory.parquet")).names
        for c in ("algorithm", "tag", "t", "x", "y"):
            if c not in have:
                raise StageInputError(f"localize/trajectory.parquet has no column {c!r} (columns: {have})")
        pairs: dict[tuple[str, str], None] = {}   # (algorithm, tag) in order of first appearance

        def seen(pieces):
            for piece in pieces:
                alg_c, alg_v = dictionary_codes(piece, "algorithm")
                tag_c, tag_v = dictionary_codes(piece, "tag")
                for (a, g), _ in group_rows(alg_c, tag_c):
                    pairs.setdefault((alg_v[a], tag_v[g]))
                yield piece

        cols = [c for c in _TRACK_COLUMNS if c in have]
        self.spill = Spill.write(seen(ctx.iter_table("localize", "trajectory", rows=PIECE_ROWS, columns=cols)), "tag",
                                 store.scratch("tracks"))
        names = list(dict.fromkeys(a for a, _ in pairs))
        if algorithms is not None:
            missing = [a for a in algorithms if a not in names]
            if missing:
                raise StageInputError(f"[score] algorithms: {missing} not in localize/trajectory.parquet (has {names})")
            names = [a for a in names if a in algorithms]
        rank = {a: i for i, a in enumerate(names)}
        self.tracks = sorted(({"algorithm": a, "tag": g} for a, g in pairs if a in rank),
                             key=lambda tr: rank[tr["algorithm"]])   # stable: per algorithm, its tags in order

    def load(self, tr: dict) -> dict:
        """The track's estimates: {"algorithm", "tag", "t", "pos" (z = 0 where missing), "vel"}."""
        tab = self.spill.read(self.spill.ids[tr["tag"]])
        n = tab.num_rows
        alg_c, alg_v = dictionary_codes(tab, "algorithm")
        rows = np.flatnonzero(alg_c == int(np.flatnonzero(alg_v == tr["algorithm"])[0]))
        t = _col(tab, "t", n)
        pos = np.c_[_col(tab, "x", n), _col(tab, "y", n), _col(tab, "z", n)]
        pos[:, 2] = np.where(np.isfinite(pos[:, 2]), pos[:, 2], 0.0)
        vel = np.c_[_col(tab, "vx", n), _col(tab, "vy", n), _col(tab, "vz", n)]
        idx = rows[np.isfinite(t[rows])]
        idx = idx[np.argsort(t[idx], kind="stable")]
        return {"algorithm": tr["algorithm"], "tag": tr["tag"], "t": t[idx], "pos": pos[idx], "vel": vel[idx]}


def _clean(d: dict) -> dict:
    """NaN/inf -> None so scores.json stays strict JSON."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


class _Bounds:
    """Simulated experiments: localize/pcrlb.parquet grouped by tag on disk, each tag's bound
    read when a track of it is scored: ``get((kind, tag))`` -> (times rounded to the
    microsecond, sorted and distinct (a repeated time keeps its last row), their bound mse) or
    None. Arrays, not a Python float per set, and one tag at a time: a building-day has
    millions of sets."""

    def __init__(self, ctx: StageContext, store):
        self._last: tuple[str | None, dict] = (None, {})
        have = set(parquet.read_schema(ctx.input_path("localize", "pcrlb.parquet")).names)
        cols = ["form", "tag", "t", "bound_mse_m2"]
        if not set(cols) <= have:
            raise ValueError(f"localize/pcrlb.parquet has no columns {sorted(set(cols) - have)}")
        self.spill = Spill.write(ctx.iter_table("localize", "pcrlb", rows=PIECE_ROWS, columns=cols), "tag",
                                 store.scratch("pcrlb"))

    def get(self, key: tuple[str, str]):
        kind, tag = key
        if self._last[0] != tag:
            self._last = (tag, self._read(tag) if tag in self.spill.ids else {})
        return self._last[1].get(kind)

    def _read(self, tag: str) -> dict:
        tab = self.spill.read(self.spill.ids[tag])
        n = tab.num_rows
        t, b = np.round(_col(tab, "t", n), 6), _col(tab, "bound_mse_m2", n)
        form_c, form_v = dictionary_codes(tab, "form")
        out = {}
        for (fc,), rows in group_rows(form_c):
            rows = rows[np.isfinite(b[rows])]
            if not len(rows):
                continue
            order = rows[np.argsort(t[rows], kind="stable")]
            ts = t[order]
            last = np.r_[ts[1:] != ts[:-1], True]
            out[form_v[fc]] = (ts[last], b[order][last])
        return out

    def remove(self) -> None:
        self.spill.remove()


def _bound_tables(ctx: StageContext, exp: Experiment, store) -> tuple[dict | _Bounds, dict]:
    """Simulated experiments: the bound per (kind, tag) (:class:`_Bounds`) and the localize
    summary's estimates (each algorithm's bound kind); empty without a bound."""
    if "simulation" not in exp.data:
        return {}, {}
    try:
        loc = ctx.read_summary("localize")
        bounds = _Bounds(ctx, store)
    except (StageInputError, ValueError, OSError):
        return {}, {}
    return bounds, loc.get("estimates", {})


def _pcrlb(bounds: dict, estimates: dict, track: dict, err: np.ndarray) -> dict:
    """The bound of the estimator's own kind (``pcrlb_kind``: "filter" for the EKFs, the
    fixed-interval "smoother" bound for rts and the batch smoothers; their ``bound`` in the
    algorithm registry) over the sets the estimator and the bound share, and the estimator's
    RMSE over those same sets: ``ratio`` = that RMSE / the bound. {} without a bound."""
    kind = (estimates.get(f"{track['algorithm']}/{track['tag']}") or {}).get("bound")
    kind = {"filter-normal": "filter", "filter-separated": "filter", "smoother": "smoother"}.get(kind)
    tb = bounds.get((kind, track["tag"])) if kind else None
    if tb is None:
        return {}
    keys, vals = tb
    q = np.round(np.asarray(track["t"], float), 6)
    i = np.minimum(np.searchsorted(keys, q), len(keys) - 1)
    b = np.where(keys[i] == q, vals[i], np.nan)
    ok = np.isfinite(b) & np.isfinite(err)
    if not ok.any():
        return {}
    bound = float(np.sqrt(np.mean(b[ok])))
    rmse = float(np.sqrt(np.mean(err[ok] ** 2)))
    return {"pcrlb_kind": kind, "pcrlb_rmse_m": bound, "rmse_bound_sets_m": rmse, "n_bound": int(ok.sum()),
            "ratio": rmse / bound if bound > 0 else None}


class _Truth:
    """One ground-truth file: its series and the gap threshold used."""

    def __init__(self, series, gap: float):
        self.series, self.gap = series, gap


class _Truths:
    """{tag: its truth}, read when asked, one file in memory at a time. One ``[ground_truth]
    file`` serves every tag; a file name holding ``{tag}`` (``"truth/{tag}.csv"``) is one file
    per tag, with the tag's safe file name put in (an id from the data never becomes a path on
    its own). Tags without a file are left out. A file's reader's arrays are kept in the
    stage's scratch folder after its first read (the stage reads a tag's truth once per pass:
    scoring, the truth track, the range residuals), and its summary from that read."""

    def __init__(self, exp: Experiment, p: dict, tags: list[str], scratch: Path):
        self.exp, self.p, self.scratch = exp, p, scratch
        self.file_of: dict[str, Path] = {}
        shared = None
        for g in tags:
            if shared is not None:
                self.file_of[g] = shared
                continue
            f = exp.ground_truth.file_for(g)
            if not f.is_file():
                continue
            self.file_of[g] = f
            if not exp.ground_truth.per_tag:
                shared = f
        self._number = {f: i for i, f in enumerate(dict.fromkeys(self.file_of.values()))}   # names its scratch files
        self.summaries: dict[Path, dict] = {}
        self._kept: dict[Path, tuple[str, ...]] = {}   # file -> its arrays kept in the scratch folder
        self._last: tuple[Path | None, _Truth | None] = (None, None)

    def __contains__(self, g) -> bool:
        return g in self.file_of

    def __iter__(self):
        return iter(self.file_of)

    def file(self, g: str) -> Path:
        return self.file_of[g]

    def __getitem__(self, g: str) -> _Truth:
        f = self.file_of[g]
        if self._last[0] == f:
            return self._last[1]
        stem = self.scratch / str(self._number[f])
        first = f not in self._kept
        if first:
            truth, series = load_truth(self.exp, g)
            arrays = {k: getattr(truth, k) for k in ("t", "pos", "quat", "vel") if getattr(truth, k) is not None}
            self.scratch.mkdir(parents=True, exist_ok=True)
            for k, v in arrays.items():
                np.save(f"{stem}.{k}.npy", np.asarray(v), allow_pickle=False)
            self._kept[f] = tuple(arrays)
        else:
            arrays = {k: np.load(f"{stem}.{k}.npy", allow_pickle=False) for k in self._kept[f]}
            series = TruthSeries(arrays["t"], arrays["pos"], arrays.get("quat"), arrays.get("vel"))
        gap = self.p["max_gap_s"]
        t = _Truth(series, gap if gap is not None else asc.default_max_gap(series))
        if first:
            self.summaries[f] = _truth_summary(t, truth.extras)
        self._last = (f, t)
        return t

    def summary(self, g: str) -> dict:
        f = self.file_of[g]
        if f not in self.summaries:
            self[g]
        return self.summaries[f]


def _run(ctx: StageContext) -> dict:
    """apply/ranges + localize/trajectory + the truth -> clock offset -> per track metrics -> write."""
    exp, p = ctx.exp, ctx.params
    levers = {t.id: np.asarray(t.lever_arm, float) for t in exp.tags}
    store = ctx.partitions()   # scratch files of this run (one store: a second would clear a forced run's)
    source = _Tracks(ctx, p["algorithms"], store)
    tracks = source.tracks
    if not tracks:
        raise StageInputError(f"{exp.root}: localize/trajectory.parquet has no estimates to score")
    for g in dict.fromkeys(tr["tag"] for tr in tracks if tr["tag"] not in levers):
        ctx.warn(f"tag {g} is not in [[tags]]: scored with a zero lever arm")
    applied = _AppliedRanges.open(ctx, exp, store)  # apply/ranges.parquet, grouped by tag on disk
    truths = _Truths(exp, p, list(dict.fromkeys([tr["tag"] for tr in tracks] + ([] if applied is None else applied.tags))),
                     store.scratch("truth"))
    unscored = sorted({tr["tag"] for tr in tracks} - set(truths))
    if unscored:
        ctx.warn(f"no ground truth file for tag(s) {', '.join(unscored)}: not scored")
    tracks = [tr for tr in tracks if tr["tag"] in truths]
    if not tracks:
        raise StageInputError(f"{exp.root}: no ground truth for any estimated tag ({exp.ground_truth.file})")
    if any(np.any(v != 0) for v in levers.values()) and any(truths[g].series.quat is None for g in truths):
        ctx.warn("lever arms configured but the ground truth has no orientation: applied as world-frame offsets")
    offset, offset_info = _clock_offset(ctx, exp, p, tracks, source, truths, levers, applied)
    sc = _Scoring(ctx, p, offset, levers, store)
    with ctx.table_writer("errors", ERRORS) as sc.errors:   # each track's rows as they are scored
        for ti, tr in enumerate(ctx.progress(tracks, total=len(tracks), description="score")):
            sc.add(ti, source.load(tr), truths[tr["tag"]])
    if isinstance(sc.bounds, _Bounds):
        sc.bounds.remove()
    sc.truth_tracks(truths, list(dict.fromkeys(tr["tag"] for tr in tracks)), len(tracks))
    anchor_summary = _anchor_errors(ctx, exp, p["dimension"], ANCHOR_ERRORS)  # self-localization (Table 7.1)
    residual_summary = _range_residuals(ctx, applied, truths, levers, offset, RANGE_RESIDUALS)
    del tracks
    source.spill.remove()
    if applied is not None:
        applied.spill.remove()
    sc.write_recording()
    ctx.write_json("scores.json", sc.scores)
    if sc.windows:
        ctx.write_json("windows.json", sc.windows)
    return {
        "estimators": len(sc.scores), "dimension": p["dimension"], "max_gap_s": truths[next(iter(truths))].gap,
        "clock_offset": _clean(offset_info), "truth": truths.summary(next(iter(truths))),
        **({"truth_per_tag": {g: truths.summary(g) for g in truths}, "unscored_tags": unscored}
           if exp.ground_truth.per_tag else {}),
        "rmse_m": {k: v["rmse_m"] for k, v in sc.scores.items()},
        "anchors": anchor_summary, "range_residuals": residual_summary, "windows": len(p["windows"]),
        "window_rmse_m": {k: [w["rmse_m"] for w in v] for k, v in sc.windows.items()}, "tum": sc.tum_files,
    }


def _truth_summary(t: _Truth, extras: dict | None) -> dict:
    s = t.series
    rej = extras.get("rejected", []) if extras else []
    gaps = asc.find_gaps(s.t, t.gap)
    return {"samples": len(s.t), "period_s": s.period_s, "span_s": [float(s.t[0]), float(s.t[-1])],
            "gaps": len(gaps), "gap_list": [list(g) for g in gaps[:50]],
            "rejected_lines": len(rej), "rejected_first": [list(r) for r in rej[:10]],
            "has_orientation": s.quat is not None, "has_velocity": s.vel is not None}


def _clock_offset(ctx: StageContext, exp: Experiment, p: dict, tracks: list[dict], source: _Tracks,
                  truths: _Truths, levers: dict, applied: "_AppliedRanges | None") -> tuple[float, dict]:
    """The UWB-to-truth clock offset: given, or estimated from the trajectories (and from the
    range residuals as the cross-check or the method); -> (offset, its summary). Estimated, the
    source tracks are held together (the estimate pools them)."""
    off_cfg = exp.ground_truth.clock_offset
    if off_cfg != "estimate":
        return float(off_cfg), {"mode": "given", "offset_s": float(off_cfg), "std_s": None}
    external = set(ctx.read_summary("localize").get("external", []))
    src = [source.load(tr) for tr in tracks if (tr["algorithm"] in p["offset_from"] if p["offset_from"] is not None
                                                else tr["algorithm"] not in external)]
    if not src:
        raise ConfigError(exp.config_path, "score.offset_from", "algorithms present in trajectory.parquet",
                          p["offset_from"])
    est_t = _offset_from_tracks(exp, p, src, truths, levers)
    est_r = None
    if p["offset_method"] == "ranges" or p["offset_crosscheck"]:
        est_r = _offset_from_ranges(ctx, exp, applied, truths, levers, p, required=p["offset_method"] == "ranges")
    est = est_r if p["offset_method"] == "ranges" else est_t
    info = {"mode": "estimated", "offset_s": est.offset_s, "std_s": est.std_s, "std_curvature_s": est.std_curvature_s,
            "n": est.n, "at_search_bound": est.at_bound, "method": p["offset_method"],
            "search_s": p["offset_search_s"], "from_algorithms": sorted({tr["algorithm"] for tr in src}),
            "trajectory": {"offset_s": est_t.offset_s, "std_s": est_t.std_s,
                           "rmse_at_offset_m": math.sqrt(est_t.cost_m2), "n": est_t.n},
            "ranges": None if est_r is None else {"offset_s": est_r.offset_s, "std_s": est_r.std_s, "n": est_r.n,
                                                  "residual_rms_m": math.sqrt(est_r.cost_m2)}}
    if est_r is not None and abs(est_r.offset_s - est_t.offset_s) > 3 * math.hypot(est_r.std_s, est_t.std_s) + 0.002:
        ctx.warn(f"clock offset: trajectory error gives {est_t.offset_s:+.4f} s +- {est_t.std_s:.4f}, range "
                 f"residuals {est_r.offset_s:+.4f} s +- {est_r.std_s:.4f}: they disagree")
    if est.at_bound:
        ctx.warn(f"estimated clock offset {est.offset_s:.3f} s is at the edge of the search range "
                 f"+-{p['offset_search_s']} s: widen [score] offset_search_s")
    return est.offset_s, info


def _by_truth(truths: "_Truths", tags) -> list[list[str]]:
    """Tags grouped by the truth file they share, in first-seen order (one group: one file;
    its truth: ``truths[group[0]]``)."""
    groups: dict[Path, list[str]] = {}
    for g in dict.fromkeys(tags):
        if g in truths:
            groups.setdefault(truths.file(g), []).append(g)
    return list(groups.values())


def _pooled(ests: list):
    """One clock for every truth file: per-file offset estimates pooled by inverse variance
    (their bootstrap std); a single estimate is returned as it is."""
    if len(ests) == 1:
        return ests[0]
    w = np.array([1.0 / max(e.std_s, 1e-9) ** 2 for e in ests])
    wc = np.array([1.0 / max(e.std_curvature_s, 1e-9) ** 2 for e in ests])
    n = sum(e.n for e in ests)
    return OffsetEstimate(offset_s=float(np.sum(w * [e.offset_s for e in ests]) / w.sum()),
                          std_s=float(1 / np.sqrt(w.sum())), std_curvature_s=float(1 / np.sqrt(wc.sum())),
                          cost_m2=float(sum(e.cost_m2 * e.n for e in ests) / max(n, 1)), n=n,
                          grid_s=ests[0].grid_s, cost_grid_m2=ests[0].cost_grid_m2,
                          at_bound=any(e.at_bound for e in ests))


def _offset_from_tracks(exp: Experiment, p: dict, src: list[dict], truths: "_Truths", levers: dict):
    ests = []
    for tags in _by_truth(truths, [tr["tag"] for tr in src]):
        truth = truths[tags[0]]
        mine = [tr for tr in src if tr["tag"] in tags]
        try:
            ests.append(asc.estimate_offset(
                truth.series, [(tr["t"], tr["pos"], levers.get(tr["tag"], np.zeros(3))) for tr in mine],
                search_s=p["offset_search_s"], max_gap_s=truth.gap, dims=p["dimension"],
                n_boot=p["offset_bootstrap"], block_s=p["offset_block_s"]))
        except ValueError as e:
            spans = [(tr["t"][0], tr["t"][-1]) for tr in mine if len(tr["t"])]
            raise StageInputError(
                f"{exp.root}: cannot estimate the clock offset: {e} (estimates span "
                f"{min(a for a, _ in spans):.3f}..{max(b for _, b in spans):.3f} s, truth "
                f"{truth.series.t[0]:.3f}..{truth.series.t[-1]:.3f} s; widen [score] offset_search_s or give "
                f"[ground_truth] clock_offset_s)") from None
    return _pooled(ests)


class _Scoring:
    """Scores each (algorithm, tag) track against its truth and gathers what the stage writes:
    scores.json, windows.json, errors.parquet, truth_track.parquet, tum/ pairs, score.mcap."""

    def __init__(self, ctx: StageContext, p: dict, offset: float, levers: dict, store):
        self.ctx, self.p, self.offset, self.levers, self.dims = ctx, p, offset, levers, p["dimension"]
        self.bounds, self.loc_estimates = _bound_tables(ctx, ctx.exp, store)
        self.scores: dict[str, dict] = {}
        self.windows: dict[str, list] = {}
        self.errors = None   # errors.parquet's writer while the tracks are scored
        self.msgs = MessageBuffer()   # written in (time, group, topic) order
        self.scratch = store.scratch("streams")   # the messages' columns until score.mcap is written
        self.scratch.mkdir(parents=True, exist_ok=True)
        self.n_streams = 0
        self.tum_files: list[str] = []

    def add(self, ti: int, tr: dict, truth: _Truth) -> None:
        key = f"{tr['algorithm']}/{tr['tag']}"
        a = asc.associate(truth.series, tr["t"], offset_s=self.offset, max_gap_s=truth.gap,
                          lever=self.levers.get(tr["tag"], np.zeros(3)))
        ok = a.ok
        ev = metrics.error_vectors(tr["pos"], a.pos, self.dims)
        en = np.where(ok, metrics.norms(ev), np.nan)
        vn = np.where(ok, metrics.norms(metrics.error_vectors(tr["vel"], a.vel, self.dims)), np.nan)
        has_vel = bool(np.any(np.isfinite(vn)))
        s = metrics.summarize(en[ok], vn[ok] if has_vel else None)
        cnt = a.counts()
        s.update(n_total=len(a.t), n_outside_truth=cnt[asc.OUTSIDE], n_truth_gap=cnt[asc.GAP], dimension=self.dims)
        s.update(_pcrlb(self.bounds, self.loc_estimates, tr, np.where(ok, en, np.nan)))
        self.scores[key] = _clean(s)
        if self.p["windows"]:
            self.windows[key] = [_clean(dict(metrics.summarize(en[ok & m], vn[ok & m] if has_vel else None), t0=w0, t1=w1))
                                 for (w0, w1), m in zip(self.p["windows"], metrics.in_windows(a.t, self.p["windows"]))]
        self._errors(tr, a, ev, en, vn)
        self._tum(tr, a)
        self._messages(ti, tr, a, ev, en, vn)

    def _errors(self, tr: dict, a, ev: np.ndarray, en: np.ndarray, vn: np.ndarray) -> None:
        E, n, ok = {k: [] for k in ERRORS.names}, len(a.t), a.ok
        E["algorithm"] += [tr["algorithm"]] * n
        E["tag"] += [tr["tag"]] * n
        E["t"].append(a.t)
        E["t_truth"].append(a.t_truth)
        E["status"] += list(a.status)
        E["error_m"].append(en)
        for j, c in enumerate(("ex", "ey", "ez")):
            E[c].append(np.where(ok, ev[:, j], np.nan))
        E["vel_error_mps"].append(vn)
        for j, c in enumerate(("x", "y", "z")):
            E[c].append(tr["pos"][:, j])
            E[f"truth_{c}"].append(a.pos[:, j])
        self.errors.add(_masked(E, _ERROR_FLOATS))

    def _tum(self, tr: dict, a) -> None:
        """The associated pairs for evo (2D: z = 0 in both, so evo's 3D APE is the 2D error)."""
        ok = a.ok
        est_p, ref_p = tr["pos"][ok].copy(), a.pos[ok].copy()
        if self.dims == 2:
            est_p[:, 2] = 0.0
            ref_p[:, 2] = 0.0
        safe = safe_name(f"{tr['algorithm']}_{tr['tag']}")   # ids from the data never become paths
        write_tum(self.ctx.path(f"tum/{safe}_est.tum"), a.t[ok], est_p)
        write_tum(self.ctx.path(f"tum/{safe}_ref.tum"), a.t[ok], ref_p, a.quat[ok] if a.quat is not None else None)
        self.tum_files.append(safe)

    def _stream(self, encode, cols: dict) -> StreamColumns:
        """A stream's columns, kept in the scratch folder until score.mcap is written."""
        self.n_streams += 1
        return StreamColumns(encode, cols, self.scratch, str(self.n_streams))

    def _messages(self, ti: int, tr: dict, a, ev: np.ndarray, en: np.ndarray, vn: np.ndarray) -> None:
        topic = f"/score/{tr['algorithm']}/{tr['tag']}"
        idx = np.nonzero(a.ok)[0]
        t_ns = menc.ns(a.t[idx])
        alg, tag = tr["algorithm"], tr["tag"]

        def errs(c: dict) -> list[bytes]:   # encoded block by block while the MCAP is written
            return menc.position_errors(menc.times(c["t"]), alg, tag, c["e"], c["ex"], c["ey"], c["ez"], c["v"])

        ex, ey, ez = ev[idx].T[:3]
        # the times wait on disk with the other columns (StreamColumns.times): not held per message
        s = self._stream(errs, {"t": t_ns, "e": en[idx], "ex": ex, "ey": ey, "ez": ez, "v": vn[idx]})
        self.msgs.add(ti, f"{topic}/error", "uwbloc.PositionError", s.times(), s)
        s = self._stream(_encode_poses, {"t": t_ns, "pos": tr["pos"][idx]})
        self.msgs.add(ti, f"{topic}/pose", "foxglove.PoseInFrame", s.times(), s)

    def truth_tracks(self, truths: "_Truths", tags: list[str], channel: int) -> None:
        """truth_track.parquet: each tag's truth at the truth's own rate, on the UWB clock (written
        tag by tag)."""
        with self.ctx.table_writer("truth_track", TRUTH_TRACK) as w:
            for g in tags:
                self._truth_track(w, truths[g], g, channel)

    def _truth_track(self, w, truth: "_Truth", g: str, channel: int) -> None:
        T: dict[str, list] = {k: [] for k in TRUTH_TRACK.names}
        series = truth.series
        t_uwb = series.t - self.offset
        a = asc.associate(series, t_uwb, offset_s=self.offset, max_gap_s=truth.gap,
                          lever=self.levers.get(g, np.zeros(3)))
        m = a.ok
        T["tag"] += [g] * int(m.sum())
        T["t"].append(t_uwb[m])
        T["t_truth"].append(series.t[m])
        for j, c in enumerate(("x", "y", "z")):
            T[c].append(a.pos[m, j])
        for j, c in enumerate(("vx", "vy", "vz")):
            T[c].append(a.vel[m, j])
        idx = np.nonzero(m)[0]
        q = a.quat[idx] if a.quat is not None else None
        t_ns = menc.ns(t_uwb[idx])
        s = self._stream(_encode_poses, {"t": t_ns, "pos": a.pos[idx], **({} if q is None else {"q": q})})
        self.msgs.add(channel, f"/score/truth/{g}/pose", "foxglove.PoseInFrame", s.times(), s)
        w.add(_masked(T, ("vx", "vy", "vz")))

    def write_recording(self) -> None:
        with self.ctx.recording("score") as rec:
            self.msgs.write(rec)
        shutil.rmtree(self.scratch, ignore_errors=True)


_ERROR_FLOATS = ("error_m", "ex", "ey", "ez", "vel_error_mps", "z", "truth_x", "truth_y", "truth_z")  # NaN -> null


def _encode_poses(c: dict) -> list[bytes]:
    """foxglove.PoseInFrame messages of a block of a stream's columns (t, pos, optional q)."""
    return menc.pose_in_frame(menc.times(c["t"]), menc.poses(c["pos"], c.get("q")))


def _masked(cols: dict[str, list], float_cols: tuple[str, ...]) -> pa.Table:
    """Column lists (of arrays or of values) as a table; the float columns' NaNs become nulls."""
    return pa.table(parquet.columns(cols, float_cols))


class _AppliedRanges:
    """apply/ranges.parquet as the stage reads it, never whole in memory: grouped by tag on disk
    (:class:`uwbloc.io.spill.Spill`) for the range residuals, read in pieces for the clock
    offset's sample; ``anchors``: the surveyed anchors."""

    def __init__(self, ctx: StageContext, exp: Experiment, have: set[str], store):
        self.ctx = ctx
        self.tcol = "t_node" if "t_node" in have else "t_package"
        cols = [c for c in (self.tcol, "distance_m", "distance_raw_m", "valid", "tag", "node") if c in have]
        self.spill = Spill.write(ctx.iter_table("apply", "ranges", rows=PIECE_ROWS, columns=cols), "tag",
                                 store.scratch("spill"))
        self.tags = list(self.spill.values)   # in order of first appearance
        self.anchors = {a.id: a for a in exp.anchors if a.known and a.x is not None and a.y is not None}

    @classmethod
    def open(cls, ctx: StageContext, exp: Experiment, store) -> "_AppliedRanges | None":
        """None when the experiment has no apply stage output."""
        path = exp.stage_dir("apply") / "ranges.parquet"
        if not path.exists():
            return None
        return cls(ctx, exp, set(parquet.read_schema(ctx.input_path("apply", "ranges.parquet")).names), store)

    def sample(self, groups: list[list[str]], max_n: int) -> list[tuple | None]:
        """Per group of tags: its valid ranges to surveyed anchors with finite time and distance, at
        most ``max_n`` evenly spaced in the table's row order -> (t, d, tag, node) or None when
        fewer than 10. Two passes over the table's pieces: count, then pick."""
        group_of = {g: i for i, tags in enumerate(groups) for g in tags}
        cols = [self.tcol, "distance_m", "valid", "tag", "node"]

        def usable(piece: pa.Table):
            n = piece.num_rows
            t, d = _col(piece, self.tcol, n), _col(piece, "distance_m", n)
            node_c, node_v = dictionary_codes(piece, "node")
            tag_c, tag_v = dictionary_codes(piece, "tag")
            gi = np.array([group_of.get(v, -1) for v in tag_v], np.int64)[tag_c]
            ok = (np.asarray(piece.column("valid").to_numpy(zero_copy_only=False), bool) & np.isfinite(t)
                  & np.isfinite(d) & np.isin(node_v, list(self.anchors))[node_c] & (gi >= 0))
            return np.where(ok, gi, -1), t, d, tag_v[tag_c], node_v[node_c]

        counts = np.zeros(len(groups), np.int64)
        for piece in self.ctx.iter_table("apply", "ranges", rows=PIECE_ROWS, columns=cols):
            g = usable(piece)[0]
            counts += np.bincount(g[g >= 0], minlength=len(groups))
        picks = [np.linspace(0, c - 1, max_n).astype(int) if c > max_n else np.arange(c) for c in counts.tolist()]
        seen = np.zeros(len(groups), np.int64)
        got: list[list] = [[] for _ in groups]
        for piece in self.ctx.iter_table("apply", "ranges", rows=PIECE_ROWS, columns=cols):
            g, t, d, tag, node = usable(piece)
            for i in np.unique(g[g >= 0]).tolist():
                rows = np.flatnonzero(g == i)
                rank = seen[i] + np.arange(len(rows))
                sel = rows[np.isin(rank, picks[i])]
                seen[i] += len(rows)
                got[i].append((t[sel], d[sel], tag[sel], node[sel]))
        return [None if counts[i] < 10 else tuple(np.concatenate([x[k] for x in got[i]]) for k in range(4))
                for i in range(len(groups))]


PIECE_ROWS = 1 << 18   # rows per piece of apply's table


def _offset_from_ranges(ctx: StageContext, exp: Experiment, applied: _AppliedRanges | None, truths: "_Truths",
                        levers: dict, p: dict, required: bool):
    """Clock offset from the valid ranges of apply/ranges.parquet against the true path
    (anchors with known positions only; at most ``offset_max_ranges`` ranges, evenly spaced;
    with one truth file per tag, per file and pooled)."""
    if applied is None:
        if required:
            raise StageInputError(f"{exp.root}: [score] offset_method = \"ranges\" needs apply/ranges.parquet")
        return None
    anchors = applied.anchors
    groups = _by_truth(truths, applied.tags)
    ests = []
    for tags, smp in zip(groups, applied.sample(groups, p["offset_max_ranges"])):
        if smp is None:
            continue
        truth = truths[tags[0]]
        t, d, tag, node = smp
        dims_r = 3 if all(anchors[k].z is not None for k in set(node)) else 2
        A = np.array([anchors[k].position for k in node], float)
        A[:, 2] = np.nan_to_num(A[:, 2])
        lev = np.array([levers.get(g, np.zeros(3)) for g in tag], float)
        link = np.array([f"{g}:{k}" for g, k in zip(tag, node)], dtype=object)
        try:
            ests.append(asc.estimate_offset_from_ranges(
                truth.series, t, d, A, link, lev, search_s=p["offset_search_s"], max_gap_s=truth.gap,
                n_boot=p["offset_bootstrap"], block_s=p["offset_block_s"], dims=dims_r))
        except ValueError as e:
            if required:
                raise StageInputError(f"{exp.root}: clock offset from ranges: {e}") from None
            ctx.warn(f"clock offset from ranges not computed: {e}")
            return None
    if not ests:
        if required:
            raise StageInputError(f"{exp.root}: too few valid ranges to known anchors for the clock offset")
        return None
    return _pooled(ests)


def _range_residuals(ctx: StageContext, applied: _AppliedRanges | None, truths: "_Truths", levers: dict, offset: float,
                     schema) -> dict:
    """``range_residuals.parquet``: every range of apply/ranges.parquet to a surveyed anchor
    against the true distance at its own time, tag by tag (tags in sorted order, each tag's
    ranges in time order, then by node); returns per link (``tag:node``) the figures of the
    valid ranges (n, median, robust sigma = 1.4826 MAD, RMS, p95 of |residual|).
    The true distance is 3D when the anchor's height is known: the tag's height from the
    truth's z (lever arm included), or, in a 2D experiment, the tag's configured ``height``
    (what the estimators assume); planar otherwise. A 2D truth whose z is 0 throughout, with
    anchors above the floor and no tag height, is warned about (the z is likely missing)."""
    if applied is None:
        return {}
    exp = ctx.exp
    tag_h = {tg.id: tg.height for tg in exp.tags if tg.height is not None} if exp.dimension == 2 else {}
    anchors, sp = applied.anchors, applied.spill
    figures: dict[str, dict] = {}
    with ctx.table_writer("range_residuals", schema) as w:
        for g, i in sorted((v, i) for i, v in enumerate(sp.values) if v is not None and v in truths):
            t, d, raw, valid, node_c, node_v = _tag_ranges(sp, i, applied.tcol)
            keep = np.flatnonzero(np.isin(node_v, list(anchors))[node_c] & np.isfinite(t) & np.isfinite(d))
            if not len(keep):
                continue
            # node ids as order-preserving integer codes (factorize_coded): no Python string per range compared
            node_u, node_k = factorize_coded(node_c[keep], node_v)
            del node_c
            o = np.lexsort((node_k, t[keep]))
            keep, node_k = keep[o], node_k[o]
            A_u = np.array([anchors[k].position for k in node_u.tolist()], float).reshape(len(node_u), 3)
            truth, lever, height = truths[g], levers.get(g, np.zeros(3)), tag_h.get(g)
            # the tag's rows a slice at a time, in their order (row groups may end inside a tag): a
            # building-day tag's 5.8 M residual rows are not built and held as one table
            flat, res, ok = _FlatZ(), np.empty(len(keep)), np.empty(len(keep), bool)
            for lo in range(0, len(keep), RESIDUAL_ROWS):
                k, nk = keep[lo:lo + RESIDUAL_ROWS], node_k[lo:lo + RESIDUAL_ROWS]
                status, true_d, _ = _true_distances(truth, t[k], nk, A_u, offset, lever, height, flat)
                r = d[k] - true_d
                res[lo:lo + len(k)], ok[lo:lo + len(k)] = r, np.isfinite(r) & valid[k]
                w.add(_residual_piece(g, nk, node_u, t[k], valid[k], d[k], raw[k], status, true_d, r))
            if exp.dimension == 2 and height is None and flat.flagged():
                ctx.warn(f"range residuals of {g}: the truth's z is 0 throughout and the tag has no height, while "
                         "anchors have heights: the true distances take the tag at z = 0 (give [[tags]] height)")
            figures.update(_link_figures(node_k, ok, res, np.array([g], object), node_u))
        if not figures:
            e = np.zeros(0)
            w.add(_residual_piece("", np.zeros(0, np.int64), np.zeros(0, object), e, np.zeros(0, bool), e, e,
                                  np.zeros(0, np.int64), e, e))
    return figures


def _tag_ranges(sp: Spill, i: int, tcol: str) -> tuple:
    """Group i's ranges of apply's table as (t, distance, raw distance, valid, node code, node
    values with None last), filled a piece at a time (``Spill.batches``): a building-day tag's
    6.9 M rows are never one Arrow table beside their numpy copies."""
    m = sp.counts[i]
    t, d, raw, valid, node_c = np.empty(m), np.empty(m), np.empty(m), np.empty(m, bool), np.empty(m, np.int64)
    nodes = Interner()
    lo = 0
    for tab in sp.batches(i, [tcol, "distance_m", "distance_raw_m", "valid", "node"]):
        hi, n = lo + tab.num_rows, tab.num_rows
        t[lo:hi], d[lo:hi], raw[lo:hi] = _col(tab, tcol, n), _col(tab, "distance_m", n), _col(tab, "distance_raw_m", n)
        valid[lo:hi] = np.asarray(tab.column("valid").to_numpy(zero_copy_only=False), bool)
        node_c[lo:hi] = codes_in(*dictionary_codes(tab, "node"), nodes)
        lo = hi
    node_v = np.empty(len(nodes.values) + 1, dtype=object)
    node_v[:-1] = nodes.values
    return t, d, raw, valid, node_c, node_v


class _FlatZ:
    """Whether a tag's truth has z = 0 throughout while anchors have heights (its z is likely
    missing), gathered over the slices of its ranges."""

    def __init__(self):
        self.any_az = self.any_ok = False
        self.all_z0 = True

    def add(self, A: np.ndarray, pos: np.ndarray, ok: np.ndarray) -> None:
        self.any_az = self.any_az or bool(np.any(np.nan_to_num(A[:, 2]) != 0))
        self.any_ok = self.any_ok or bool(ok.any())
        self.all_z0 = self.all_z0 and bool(np.all(pos[ok, 2] == 0))

    def flagged(self) -> bool:
        return self.any_az and self.any_ok and self.all_z0


def _true_distances(truth, t: np.ndarray, node_k: np.ndarray, A_u: np.ndarray, offset: float, lever,
                    height: float | None, flat: _FlatZ | None = None) -> tuple[np.ndarray, np.ndarray, bool]:
    """Ranges of one tag (times ``t``, anchors ``A_u[node_k]``) against its truth -> (status
    codes, true distances (NaN unless associated), whether the truth's z is 0 throughout while
    anchors have heights; only without a tag ``height``, which replaces the truth's z). Each
    range's figures are its own, so a long tag is given a slice at a time
    (:func:`_range_residuals`, ``RESIDUAL_ROWS``: associate's per-range temporaries stay a
    slice's), with ``flat`` carrying the z check over its slices."""
    flat = _FlatZ() if flat is None else flat
    a = asc.associate(truth.series, t, offset_s=offset, max_gap_s=truth.gap, lever=lever)
    status = np.select([a.status == _STATUS[0], a.status == _STATUS[1]], [0, 1], 2).astype(np.int64, copy=False)
    A = A_u[node_k]
    pos = a.pos.copy()
    if height is not None:
        pos[:, 2] = height
    else:
        flat.add(A, pos, a.ok)
    diff = pos - np.nan_to_num(A)
    has_z = np.isfinite(A[:, 2]) & np.isfinite(pos[:, 2])
    diff[:, 2] = np.where(has_z, diff[:, 2], 0.0)
    true_d = np.where(a.ok, np.sqrt(np.sum(diff * diff, axis=1)), np.nan)
    return status, true_d, height is None and flat.flagged()


def _link_figures(link: np.ndarray, ok: np.ndarray, res: np.ndarray, tag_u, node_u) -> dict[str, dict]:
    """Per link (tag code * nodes + node code) the figures of its valid residuals, each link's
    in row order (one stable sort of the valid rows; the summary's keys are sorted anyway)."""
    out: dict[str, dict] = {}
    lv, rv = link[ok], res[ok]
    order = np.argsort(lv, kind="stable")
    lv, rv = lv[order], rv[order]
    links = np.unique(link)
    for L, lo, hi in zip(links.tolist(), np.searchsorted(lv, links, "left").tolist(),
                         np.searchsorted(lv, links, "right").tolist()):
        g, k = tag_u[L // len(node_u)], node_u[L % len(node_u)]
        r = rv[lo:hi]
        if not len(r):
            out[f"{g}:{k}"] = {"n": 0}
            continue
        med = float(np.median(r))
        out[f"{g}:{k}"] = {"n": int(len(r)), "median_m": med, "robust_sigma_m": float(1.4826 * np.median(np.abs(r - med))),
                           "rms_m": float(np.sqrt(np.mean(r * r))), "p95_abs_m": float(np.percentile(np.abs(r), 95))}
    return out


_STATUS = np.array(asc.STATUSES, dtype=object)   # ok, outside_truth, truth_gap
RESIDUAL_ROWS = 1 << 18   # ranges per slice of a tag in range_residuals (the values do not depend on it); a building-day
                          # tag (6.9 M ranges), score alone: 1.665 / 1.677 GB at 2^20, 1.584 / 1.581 GB at 2^18, the same time


def _residual_piece(tag: str, node_k, node_u, t, valid, d, raw, status, true_d, res) -> pa.Table:
    """One tag's rows of range_residuals.parquet (its node codes into ``node_u``)."""
    def masked(a):
        return pa.array(a, mask=~np.isfinite(a))

    return pa.table({"tag": dictionary_array(np.zeros(len(t), np.int64), np.array([tag], object)),
                     "node": dictionary_array(node_k, node_u), "t": t, "valid": valid, "distance_m": d,
                     "distance_raw_m": masked(raw), "status": dictionary_array(status, _STATUS),
                     "true_distance_m": masked(true_d), "residual_m": masked(res)})


def _anchor_errors(ctx: StageContext, exp: Experiment, dims: int, schema) -> dict:
    p = exp.stage_dir("localize") / "anchors.parquet"
    if not p.exists():
        return {}
    tab = ctx.read_table("localize", "anchors")
    cols = tab.column_names
    node_col = next((c for c in ("node", "anchor", "anchor_id", "id") if c in cols), None)
    if node_col is None or not {"x", "y"} <= set(cols):
        ctx.warn(f"localize/anchors.parquet: no node/x/y columns ({cols}); anchor errors not scored")
        return {}
    if "estimated" in cols:  # localize lists the configured anchors too: score only estimated ones
        tab = tab.filter(tab.column("estimated").fill_null(False))
    if tab.num_rows == 0:
        return {}
    n = tab.num_rows
    alg = _str_col(tab, "algorithm") if "algorithm" in cols else np.array(["?"] * n, dtype=object)
    node = _str_col(tab, node_col)
    est = np.c_[_col(tab, "x", n), _col(tab, "y", n), _col(tab, "z", n)]
    known = {a.id: a for a in exp.anchors}
    rows: dict[str, list] = {k: [] for k in schema.names}
    out: dict[str, dict] = {}
    for i in range(n):
        a = known.get(node[i])
        tru = np.array(a.position if a else (np.nan,) * 3, float)
        d = est[i] - tru
        if dims == 2 or not np.isfinite(d[2]):
            d[2] = 0.0
        err = float(np.sqrt(np.sum(d * d)))
        rows["algorithm"].append(alg[i])
        rows["node"].append(node[i])
        for j, c in enumerate("xyz"):
            rows[c].append(float(est[i, j]) if np.isfinite(est[i, j]) else None)
            rows[f"true_{c}"].append(float(tru[j]) if np.isfinite(tru[j]) else None)
        rows["error_m"].append(err if math.isfinite(err) else None)
        out.setdefault(alg[i], {})[node[i]] = err if math.isfinite(err) else None
    ctx.write_table("anchor_errors", pa.table(rows), schema)
    return out


def _table(summary: dict) -> list[tuple[str, object]]:
    rows: list[tuple[str, object]] = []
    off = summary.get("clock_offset", {})
    if off.get("mode") == "estimated":
        rows.append(("clock offset", f"{off.get('offset_s', 0):+.4f} s +- {off.get('std_s') or float('nan'):.4f} s"))
    else:
        rows.append(("clock offset", f"{off.get('offset_s', 0):+.4f} s (given)"))
    wins = summary.get("window_rmse_m", {})
    for k, v in summary.get("rmse_m", {}).items():
        w = " ".join(f"{x:.4f}" if x is not None else "-" for x in wins.get(k, []))
        rows.append((f"RMSE {k}", (f"{v:.4f} m" if v is not None else "-") + (f"  (windows: {w} m)" if w else "")))
    return rows


register(Stage(
    name=STAGE, run=_run, help="Score every estimator against the ground truth (RMSE etc.; evo-checkable TUM pairs).",
    kinds=("localization",), upstream=("localize",), inputs=_inputs, params=_params,
    applies=lambda exp: exp.ground_truth is not None, table=_table,
    outputs=(Output("scores.json", "per estimator and tag: RMSE, percentiles, bound ratio"),
             Output("errors.parquet", "per estimate: error against the associated truth"),
             Output("truth_track.parquet", "the truth at its own times"),
             Output("score.mcap", "truth and errors as a recording"),
             Output("range_residuals.parquet", "each range against the true distance", always=False),
             Output("anchor_errors.parquet", "estimated anchors against the configured ones", always=False),
             Output("windows.json", "the scored windows' figures", always=False),
             Output("tum/*.tum", "evo-checkable TUM pairs per estimator and tag", always=False)),
))
