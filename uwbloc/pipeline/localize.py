"""Stage ``localize`` (localization experiments): run the configured estimators per tag.

Reads ``apply/ranges.parquet`` (distances corrected, ``sigma_m`` per range, ``t_node`` per
range from the stamp stage); builds one :class:`~uwbloc.core.estimators.api.EstimatorInput`
per tag (sets ordered by time, one column per anchor of ``[[anchors]]``; ranges to nodes
that are not anchors stay in the accounting with status ``anchor_unknown``) and runs every
algorithm of ``[localize] algorithms`` (``uwbloc localize EXP --algorithm NAME ...`` or
``--set algorithms=[...]`` override it).

Outputs (``artifacts/localize/``): ``trajectory.parquet``, ``ranges_used.parquet``,
``anchors.parquet``, ``tuning.parquet`` (Q/R grid), ``pcrlb.parquet`` (simulated
experiments: the bound per set along the true path), ``localize.mcap``:
``/localize/<alg>/<tag>/pose`` (foxglove.PoseInFrame per estimate), ``/localize/<alg>/<tag>/path``
(foxglove.PosesInFrame, the whole track, once at its end), ``/localize/anchors``
(foxglove.SceneUpdate), ``/localize/<alg>/<tag>/innovation`` (uwbloc.Innovation).

``[localize]`` options (see docs/localization.md):

    algorithms   = ["ekf-normal", "ekf-separated", "ekf-robust", "rts", "batch", "batch-selfcal"]
    accel_sigma  = 0.5        # m/s^2 (default: [simulation] accel_sigma_mps2 when present)
    q_factor = 1.0, r_factor = 1.0, motion_model = "piecewise"
    gate_prob, loss, loss_c, irls_iters, gate_reset, reset_sigma, init_vel_sigma, init_window_s, init_lookahead_s
                              # override the filters' defaults (docs/localization.md)
    tune = "off"              # "off" | "rmse" | "loglik" | "nis": apply the best grid point
    tune_criterion            # criterion of the tuning table (default rmse with truth, else loglik)
    q_factors = [...], r_factors = [...]
    [localize.<algorithm>]    # per-algorithm overrides, e.g. [localize.rts] base = "ekf-normal"
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from uwbloc.config import Experiment
from uwbloc.errors import ConfigError, StageInputError
from uwbloc.io import parquet
from uwbloc.io.mcap_io import to_ns
from uwbloc.pipeline.base import Stage, StageContext, register

DEFAULT_ALGORITHMS = ["ekf-normal", "ekf-separated", "ekf-robust", "rts", "batch", "batch-selfcal"]
FILTERS = ("ekf-normal", "ekf-separated", "ekf-robust", "ekf-separated-robust", "rts")


def _params(exp: Experiment) -> dict:
    from uwbloc.core.estimators import api, tuning

    api.load_algorithms()
    s = exp.section("localize")
    algs = s.list("algorithms", list(DEFAULT_ALGORITHMS), item=str)
    for a in algs:
        if a not in api.ALGORITHMS:
            raise ConfigError(exp.config_path, "localize.algorithms",
                              "names of registered algorithms: " + ", ".join(sorted(api.ALGORITHMS)), a)
    sim = exp.data.get("simulation", {}) if isinstance(exp.data.get("simulation"), dict) else {}
    acc_default = float(sim.get("accel_sigma_mps2", 0.5)) if sim.get("accel_sigma_mps2", 0) else 0.5
    common: dict[str, Any] = {"accel_sigma": s.float("accel_sigma", acc_default, min=0.0, min_exclusive=True),
                              "q_factor": s.float("q_factor", 1.0, min=0.0, min_exclusive=True),
                              "r_factor": s.float("r_factor", 1.0, min=0.0, min_exclusive=True),
                              "motion_model": s.str("motion_model", "piecewise", choices=("piecewise", "continuous"))}
    for k, kind in (("gate_prob", "float"), ("loss", "str"), ("loss_c", "float"), ("irls_iters", "int"),
                    ("gate_reset", "int"), ("init_vel_sigma", "float"), ("init_window_s", "float"), ("init_lookahead_s", "float"),
                    ("reset_sigma", "float")):
        if s.has(k):
            if kind == "str":
                common[k] = s.str(k, choices=("none", "huber", "gm"))
            elif kind == "int":
                common[k] = s.int(k, min=0)
            else:
                common[k] = s.float(k, min=0.0)
    if "gate_prob" in common and not common["gate_prob"] < 1.0:
        raise ConfigError(exp.config_path, "localize.gate_prob", "a probability < 1", common["gate_prob"])
    has_truth = exp.ground_truth is not None and not isinstance(exp.ground_truth.clock_offset, str)
    tune = s.str("tune", "off", choices=("off",) + tuning.CRITERIA)
    crit = s.str("tune_criterion", "rmse" if has_truth else "loglik", choices=tuning.CRITERIA)
    if tune == "rmse" or crit == "rmse":
        if not has_truth:
            raise ConfigError(exp.config_path, "localize.tune", "a criterion that needs no ground truth "
                              "(loglik or nis): no [ground_truth] with a numeric clock_offset_s", "rmse")
    qf = s.list("q_factors", list(tuning.DEFAULT_Q_FACTORS), item=(int, float))
    rf = s.list("r_factors", list(tuning.DEFAULT_R_FACTORS), item=(int, float))
    per: dict[str, dict] = {}
    for a in algs:
        if s.has(a):
            sub = s.sub(a)
            per[a] = dict(sub.data)
    external = _external(exp, algs)
    # a table of a registered algorithm that this run does not use (e.g. --set algorithms=[...]
    # narrowed the list) is kept for later runs, not an error; a misspelt name still is
    s.check_unknown(allowed_extra=tuple(per) + tuple(a for a in api.ALGORITHMS if s.has(a)) + ("external",))
    return {"algorithms": algs, "filter": common, "per_algorithm": per, "tune": tune, "tune_criterion": crit,
            "q_factors": [float(v) for v in qf], "r_factors": [float(v) for v in rf],
            "external": [{k: (str(v) if isinstance(v, Path) else v) for k, v in e.items()} for e in external]}


def _external(exp: Experiment, algs: list[str]) -> list[dict]:
    """``[[localize.external]]``: trajectories estimated elsewhere (e.g. a dataset's published
    estimates), carried into trajectory.parquet under their ``name`` so the score stage scores
    them exactly like ours. Each entry: ``name``, ``file`` (relative to the experiment),
    ``format`` (any ground-truth format: ``csv`` with ``columns``/``time_unit``, ``tum``, ...;
    the same options), optional ``tag`` (default: the experiment's only tag). Times must be on
    the UWB clock."""
    raw = _external_entries(exp)
    if not isinstance(raw, list) or not all(isinstance(e, dict) for e in raw):
        raise ConfigError(exp.config_path, "localize.external", "an array of tables ([[localize.external]])", raw)
    out = []
    tags = [t.id for t in exp.tags]
    for i, e in enumerate(raw):
        key = f"localize.external[{i}]"
        for k in ("name", "file", "format"):
            if not isinstance(e.get(k), str) or not e[k]:
                raise ConfigError(exp.config_path, f"{key}.{k}", "a non-empty string", e.get(k))
        if e["name"] in algs or e["name"] in {o["name"] for o in out}:
            raise ConfigError(exp.config_path, f"{key}.name", "a name no algorithm or other entry uses", e["name"])
        tag = e.get("tag", tags[0] if len(tags) == 1 else None)
        if tag not in tags:
            raise ConfigError(exp.config_path, f"{key}.tag", "one of the experiment's tags: " + ", ".join(tags), tag)
        opts = {k: v for k, v in e.items() if k not in ("name", "file", "format", "tag")}
        out.append({"name": e["name"], "file": exp.resolve(e["file"]), "format": e["format"], "tag": tag,
                    "options": opts})
    return out


def _external_entries(exp: Experiment) -> Any:
    """``[[localize.external]]`` as written (unvalidated: :func:`_external` checks it)."""
    loc = exp.data.get("localize")
    return loc.get("external", []) if isinstance(loc, dict) else []


def _read_external(exp: Experiment, e: dict):
    """-> (t (UWB clock), pos (n, 3)) of one external trajectory, via the truth readers."""
    from uwbloc.config import GroundTruth
    from uwbloc.io.formats import get_truth_reader

    gt = GroundTruth(file=Path(e["file"]), format=e["format"], clock_offset=0.0, options=dict(e["options"]))
    if not gt.file.exists():
        raise StageInputError(f"{exp.config_path}: [[localize.external]] {e['name']}: {gt.file} does not exist")
    tr = get_truth_reader(e["format"], f"{exp.config_path}: [[localize.external]] {e['name']}: ")(gt, exp)
    return np.asarray(tr.t, float), np.asarray(tr.pos, float), len(tr.extras.get("rejected", []) if tr.extras else [])


def _json_scalar(v: Any) -> bool:
    return isinstance(v, (int, float, str, bool)) or v is None


def _inputs(exp: Experiment) -> list[Path]:
    out = []
    if exp.ground_truth is not None and exp.ground_truth.file.exists():
        out.append(exp.ground_truth.file)
    raw = _external_entries(exp)
    for e in raw if isinstance(raw, list) else []:  # lenient: a bad entry is _external's error
        if isinstance(e, dict) and isinstance(e.get("file"), str):
            out.append(exp.resolve(e["file"]))
    return out


# ------------------------------------------------------------------------------ inputs
def _col(tab: pa.Table, name: str) -> np.ndarray:
    return np.asarray(tab.column(name).to_numpy(zero_copy_only=False))


def _strs(tab: pa.Table, name: str) -> np.ndarray:
    return np.asarray(tab.column(name).cast(pa.string()).to_pylist(), dtype=object)


def range_times(tab: pa.Table, slot_s: float) -> np.ndarray:
    """Per-row range time: ``t_node`` (stamp stage) when present, else the thesis 6.2 rule
    ``t_package - (n_slots - slot + 1) * slot_s`` (the last node one slot before the package)."""
    if "t_node" in tab.column_names:
        return _col(tab, "t_node").astype(float)
    t = _col(tab, "t_package").astype(float)
    if "slot" in tab.column_names and "n_slots" in tab.column_names:
        slot = _col(tab, "slot").astype(float)
        ns = _col(tab, "n_slots").astype(float)
        return t - (ns - slot + 1.0) * slot_s
    return t.copy()


def build_inputs(exp: Experiment, tab: pa.Table) -> list[tuple[Any, np.ndarray, np.ndarray, np.ndarray]]:
    """-> per tag: (EstimatorInput, row indices of the tag's table rows, their set row k, node column j)."""
    from uwbloc.core.estimators.api import EstimatorInput

    for c in ("set_index", "t_package", "tag", "node", "distance_m", "valid", "sigma_m"):
        if c not in tab.column_names:
            raise StageInputError(f"apply/ranges.parquet has no column {c!r} (columns: {tab.column_names})")
    tags = _strs(tab, "tag")
    nodes = _strs(tab, "node")
    set_index = _col(tab, "set_index").astype(np.int64)
    source = _strs(tab, "source") if "source" in tab.column_names else np.zeros(len(tags), dtype=object)
    t_pkg = _col(tab, "t_package").astype(float)
    t_node = range_times(tab, exp.slot_s)
    d = np.asarray(tab.column("distance_m").to_numpy(zero_copy_only=False), dtype=float)
    valid = _col(tab, "valid").astype(bool)
    sig = np.asarray(tab.column("sigma_m").to_numpy(zero_copy_only=False), dtype=float)
    anchor_ids = exp.anchor_ids()
    extra = sorted(set(nodes.tolist()) - set(anchor_ids))
    ids = anchor_ids + extra
    col_of = {a: j for j, a in enumerate(ids)}
    A = np.full((len(ids), 3), np.nan)
    known = np.zeros(len(ids), bool)
    for j, a in enumerate(exp.anchors):
        A[j] = a.position
        known[j] = a.known
    tag_cfg = {t.id: t for t in exp.tags}
    out = []
    for tag in dict.fromkeys(tags.tolist()):
        rows = np.nonzero(tags == tag)[0]
        keys = np.array([f"{source[i]}\x00{set_index[i]}" for i in rows], dtype=object)
        uniq, first, inv = np.unique(keys, return_index=True, return_inverse=True)
        # order sets by package time, then by first appearance (stable)
        order = np.lexsort((rows[first], t_pkg[rows[first]]))
        rank = np.empty(len(uniq), np.int64)
        rank[order] = np.arange(len(uniq))
        k = rank[inv]
        j = np.array([col_of[nodes[i]] for i in rows], dtype=np.int64)
        n, N = len(uniq), len(ids)
        D = np.full((n, N), np.nan)
        T = np.full((n, N), np.nan)
        SG = np.full((n, N), np.nan)
        ok = valid[rows] & np.isfinite(d[rows])
        # a duplicated (set, node) keeps its first valid row; later duplicates are not used
        flat = k * N + j
        dup = np.zeros(len(rows), bool)
        seen: set[int] = set()
        for i in np.nonzero(ok)[0]:
            if flat[i] in seen:
                dup[i] = True
            seen.add(int(flat[i]))
        use = ok & ~dup
        D[k[use], j[use]] = d[rows][use]
        T[k[use], j[use]] = t_node[rows][use]
        SG[k[use], j[use]] = sig[rows][use]
        t_set = np.full(n, np.nan)
        t_set[k] = t_pkg[rows]
        set_idx = np.zeros(n, np.int64)
        set_idx[k] = set_index[rows]
        tc = tag_cfg.get(tag)
        inp = EstimatorInput(tag=str(tag), t_set=t_set, t_node=T, d=D, sigma=SG, anchors=A, anchor_known=known,
                             anchor_ids=ids, dimension=exp.dimension, tag_height=tc.height if tc else None,
                             slot_s=exp.slot_s, set_index=set_idx)
        out.append((inp, rows, k, j, dup))
    return out


def truth_positions(exp: Experiment, t: np.ndarray, dim: int) -> np.ndarray | None:
    """Ground-truth tag positions at UWB times t (NaN outside the truth's span), or None."""
    gt = exp.ground_truth
    if gt is None or isinstance(gt.clock_offset, str):
        return None
    from uwbloc.io.formats import get_truth_reader

    truth = get_truth_reader(gt.format, f"{exp.config_path}: ")(gt, exp)
    tt = np.asarray(truth.t, float)
    tq = np.asarray(t, float) + float(gt.clock_offset)
    out = np.full((len(t), dim), np.nan)
    inside = (tq >= tt[0]) & (tq <= tt[-1])
    for i in range(dim):
        out[inside, i] = np.interp(tq[inside], tt, np.asarray(truth.pos, float)[:, i])
    return out


# ------------------------------------------------------------------------------ run
def _run(ctx: StageContext) -> dict:
    from uwbloc.core.estimators import api, tuning
    from uwbloc.schemas.trajectory import ANCHORS, RANGES_USED, TRAJECTORY, TUNING

    exp, p = ctx.exp, ctx.params
    tab = ctx.read_table("apply", "ranges")
    per_tag = build_inputs(exp, tab)
    if not per_tag:
        raise StageInputError(f"{exp.root}: apply/ranges.parquet has no ranges to localize")
    reasons_in = _strs(tab, "reason") if "reason" in tab.column_names else np.full(tab.num_rows, None, dtype=object)
    valid_in = _col(tab, "valid").astype(bool)
    d_in = np.asarray(tab.column("distance_m").to_numpy(zero_copy_only=False), dtype=float)
    sig_in = np.asarray(tab.column("sigma_m").to_numpy(zero_copy_only=False), dtype=float)
    tnode_in = range_times(tab, exp.slot_s)
    if "t_node" not in tab.column_names:
        ctx.warn("apply/ranges.parquet has no t_node (no stamp stage upstream): range times taken as "
                 "t_package - (n_slots - slot + 1) * slot_s (thesis 6.2)")
    nodes_in = _strs(tab, "node")
    setidx_in = _col(tab, "set_index").astype(np.int64)

    traj: dict[str, list] = {f.name: [] for f in TRAJECTORY}
    used: dict[str, list] = {f.name: [] for f in RANGES_USED}
    tune_rows: dict[str, list] = {f.name: [] for f in TUNING}
    results: list[tuple[str, Any]] = []
    summary: dict[str, Any] = {"algorithms": p["algorithms"], "tags": [], "estimates": {}, "tuning": {}}
    anchor_est: dict[str, np.ndarray] = {}
    # multi-tag algorithms (attribute multi_tag, e.g. rigid-rts): one call with every tag's
    # input and the tags' lever arms; their per-tag results are picked up in the loop below
    joint: dict[tuple[str, str], Any] = {}
    for alg in p["algorithms"]:
        fn = api.get_algorithm(alg)
        if getattr(fn, "multi_tag", False):
            prm = dict(p["filter"])
            prm.update(p["per_algorithm"].get(alg, {}))
            prm["lever_arms"] = {t.id: list(t.lever_arm) for t in exp.tags}
            try:
                for r in fn([x[0] for x in per_tag], prm):
                    joint[(alg, r.tag)] = r
            except ValueError as e:
                raise ConfigError(exp.config_path, f"localize.{alg}", "valid parameters", str(e)) from None
    for inp, rows, k, j, dup in per_tag:
        summary["tags"].append(inp.tag)
        fparams = dict(p["filter"])
        # tuning grid (normal-form EKF with the configured common parameters)
        truth_set = truth_positions(exp, inp.t_set, inp.dimension) if p["tune_criterion"] == "rmse" else None
        tr = tuning.tune_grid(inp, fparams, p["q_factors"], p["r_factors"], p["tune_criterion"], truth_set)
        if tr is not None:
            for row in tr.rows():
                tune_rows["algorithm"].append("ekf-normal")
                tune_rows["tag"].append(inp.tag)
                tune_rows["criterion"].append(tr.criterion)
                for c in ("q_factor", "r_factor", "rmse_m", "loglik", "nis_per_dof", "best"):
                    v = row[c]
                    tune_rows[c].append(None if isinstance(v, float) and not np.isfinite(v) else v)
            b = tr.rows()[tr.best]
            summary["tuning"][inp.tag] = {"criterion": tr.criterion, "best_q_factor": b["q_factor"],
                                          "best_r_factor": b["r_factor"], "applied": p["tune"] != "off"}
            if p["tune"] != "off":
                tb = tr if tr.criterion == p["tune"] else tuning.tune_grid(
                    inp, fparams, p["q_factors"], p["r_factors"], p["tune"],
                    truth_positions(exp, inp.t_set, inp.dimension) if p["tune"] == "rmse" else None)
                bb = tb.rows()[tb.best]
                fparams["q_factor"] *= bb["q_factor"]
                fparams["r_factor"] *= bb["r_factor"]
                summary["tuning"][inp.tag].update(applied_q_factor=bb["q_factor"], applied_r_factor=bb["r_factor"],
                                                  applied_criterion=p["tune"])
        for alg in p["algorithms"]:
            fn = api.get_algorithm(alg)
            if alg in FILTERS:
                prm = dict(fparams)
            else:  # estimators that take some of the common parameters say which (e.g. batch)
                prm = {kk: fparams[kk] for kk in getattr(fn, "common_params", ()) if kk in fparams}
            prm.update(p["per_algorithm"].get(alg, {}))
            try:
                res = joint[(alg, inp.tag)] if (alg, inp.tag) in joint else fn(inp, prm)
            except ValueError as e:
                raise ConfigError(exp.config_path, f"localize.{alg}", "valid parameters", str(e)) from None
            res.validate(inp)
            results.append((alg, inp, res))
            m = len(res.t)
            summary["estimates"][f"{alg}/{inp.tag}"] = {"n": m, **{kk: v for kk, v in res.extras.items()
                                                                 if _json_scalar(v) or (isinstance(v, dict) and all(
                                                                     _json_scalar(vv) for vv in v.values()))}}
            if res.extras.get("converged") is False:
                ctx.warn(f"{alg}/{inp.tag}: the solver stopped after {res.extras.get('iterations')} iterations "
                         "without converging (raise max_iters; the estimate is the last iterate)")
            if m == 0:
                ctx.warn(f"{alg}/{inp.tag}: no estimate (the filter could not be initialised: fewer than "
                         f"{inp.dimension + 1} valid ranges in every set?)")
            traj["algorithm"] += [alg] * m
            traj["tag"] += [inp.tag] * m
            traj["set_index"] += inp.set_index[res.set_row].tolist()
            traj["t"] += res.t.tolist()
            for c, a in (("x", res.pos[:, 0]), ("y", res.pos[:, 1]), ("z", res.pos[:, 2]), ("vx", res.vel[:, 0]),
                         ("vy", res.vel[:, 1]), ("vz", res.vel[:, 2]), ("cov_xx", res.cov_pos[:, 0, 0]),
                         ("cov_xy", res.cov_pos[:, 0, 1]), ("cov_xz", res.cov_pos[:, 0, 2]),
                         ("cov_yy", res.cov_pos[:, 1, 1]), ("cov_yz", res.cov_pos[:, 1, 2]),
                         ("cov_zz", res.cov_pos[:, 2, 2]), ("cov_vxvx", res.cov_vel[:, 0, 0]),
                         ("cov_vyvy", res.cov_vel[:, 1, 1]), ("cov_vzvz", res.cov_vel[:, 2, 2]), ("nis", res.nis)):
                traj[c] += [None if not np.isfinite(v) else float(v) for v in a]
            traj["nis_dof"] += res.nis_dof.tolist()
            traj["n_used"] += res.n_used.tolist()
            traj["n_rejected"] += res.n_rejected.tolist()
            traj["smoothed"] += [bool(res.smoothed)] * m
            # per input row: status of (k, j); rows invalid upstream keep their reason
            st = res.status[k, j]
            reason_codes = res.reasons()[k, j]
            status_names = np.array([api.STATUS[int(s)] for s in st], dtype=object)
            bad = ~valid_in[rows] | ~np.isfinite(d_in[rows])
            status_names[bad] = "missing"
            rs = np.where(bad, np.where(reasons_in[rows] != None, reasons_in[rows], "missing_or_invalid"),  # noqa: E711
                          reason_codes)
            status_names[dup & ~bad] = "not_processed"
            rs[dup & ~bad] = "duplicate_range"
            used_flag = status_names == "used"
            used["algorithm"] += [alg] * len(rows)
            used["tag"] += [inp.tag] * len(rows)
            used["set_index"] += setidx_in[rows].tolist()
            used["node"] += nodes_in[rows].tolist()
            used["t_node"] += [float(v) if np.isfinite(v) else None for v in tnode_in[rows]]
            used["distance_m"] += [float(v) if np.isfinite(v) else None for v in d_in[rows]]
            used["sigma_m"] += [float(v) if np.isfinite(v) else None for v in sig_in[rows]]
            used["status"] += status_names.tolist()
            used["used"] += used_flag.tolist()
            used["reason"] += [None if r is None else str(r) for r in rs]
            inn = res.innovation[k, j]
            used["innovation_m"] += [float(v) if np.isfinite(v) and u else None for v, u in zip(inn, ~bad & ~dup)]
            w = res.weight[k, j] if res.weight is not None else np.full(len(rows), np.nan)
            used["weight"] += [float(v) if np.isfinite(v) else None for v in w]
            if res.anchors_est is not None:
                anchor_est[alg] = np.asarray(res.anchors_est, float)
    # external trajectories (published estimates): scored like ours, not tied to a set
    summary["external"] = []
    ext_tracks = []
    for e in p["external"]:
        t_e, pos_e, n_rej = _read_external(exp, e)
        m = len(t_e)
        ext_tracks.append((e["name"], e["tag"], t_e, pos_e))
        summary["external"].append(e["name"])
        summary["estimates"][f"{e['name']}/{e['tag']}"] = {"n": m, "external": True, "file": e["file"],
                                                           "rejected_lines": n_rej}
        traj["algorithm"] += [e["name"]] * m
        traj["tag"] += [e["tag"]] * m
        traj["set_index"] += [-1] * m
        traj["t"] += t_e.tolist()
        for jj, c in enumerate("xyz"):
            traj[c] += pos_e[:, jj].tolist()
        for c in ("vx", "vy", "vz", "cov_xx", "cov_xy", "cov_xz", "cov_yy", "cov_yz", "cov_zz", "cov_vxvx",
                  "cov_vyvy", "cov_vzvz", "nis"):
            traj[c] += [None] * m
        traj["nis_dof"] += [0] * m
        traj["n_used"] += [0] * m
        traj["n_rejected"] += [0] * m
        traj["smoothed"] += [False] * m
    ctx.write_table("trajectory", parquet.to_table(traj, TRAJECTORY), TRAJECTORY, "trajectory")
    ctx.write_table("ranges_used", parquet.to_table(used, RANGES_USED), RANGES_USED, "ranges_used")
    ctx.write_table("tuning", parquet.to_table(tune_rows, TUNING), TUNING, "tuning")
    # anchors: configured positions, plus each estimating algorithm's estimate
    ids = per_tag[0][0].anchor_ids
    A = per_tag[0][0].anchors
    known = per_tag[0][0].anchor_known
    an: dict[str, list] = {f.name: [] for f in ANCHORS}
    for alg, est in [("config", A)] + sorted(anchor_est.items()):
        for jj, aid in enumerate(ids):
            e = est[jj]
            err = float(np.linalg.norm((e - A[jj])[: exp.dimension])) if alg != "config" and known[jj] and np.all(
                np.isfinite(e[: exp.dimension])) and np.all(np.isfinite(A[jj, : exp.dimension])) else None
            an["algorithm"].append(alg)
            an["node"].append(aid)
            for c, v in zip("xyz", e):
                an[c].append(float(v) if np.isfinite(v) else None)
            an["known"].append(bool(known[jj]))
            an["estimated"].append(alg != "config")
            an["error_m"].append(err)
    ctx.write_table("anchors", parquet.to_table(an, ANCHORS), ANCHORS, "anchors")
    bound = _pcrlb_table(ctx, exp, per_tag, p, results)
    if bound:
        summary["pcrlb_rmse_m"] = bound
    _write_mcap(ctx, exp, results, ids, A, anchor_est, ext_tracks)
    counts = {}
    for s_, u in zip(used["status"], used["algorithm"]):
        counts.setdefault(u, {}).setdefault(s_, 0)
        counts[u][s_] += 1
    summary["range_status"] = counts
    return summary


def _pcrlb_table(ctx: StageContext, exp: Experiment, per_tag, p, results) -> dict:
    """Simulated experiments: PCRLB per set along the true path (normal and separated form)."""
    from uwbloc.core.estimators import pcrlb

    sim = exp.data.get("simulation")
    if not isinstance(sim, dict) or exp.ground_truth is None:
        return {}
    try:
        from uwbloc.io.formats import get_truth_reader

        gt = exp.ground_truth
        truth = get_truth_reader(gt.format, f"{exp.config_path}: ")(gt, exp)
        if truth.vel is None:
            raise ValueError("the truth has no velocities (needed for the exact DWNA path)")
        off = 0.0 if isinstance(gt.clock_offset, str) else float(gt.clock_offset)
        D = exp.dimension
        at = pcrlb.dwna_truth_interpolator(np.asarray(truth.t, float) - off, np.asarray(truth.pos, float)[:, :D],
                                           np.asarray(truth.vel, float)[:, :D])
        truth_at = at
    except Exception as e:  # noqa: BLE001 - reported, not fatal
        ctx.warn(f"PCRLB: cannot read the simulation's truth: {type(e).__name__}: {e}")
        return {}
    from uwbloc.schemas.trajectory import PCRLB

    cols: dict[str, list] = {f.name: [] for f in PCRLB}
    out = {}
    for inp, *_ in per_tag:
        for form in ("normal", "separated"):
            B = pcrlb.bound_for_input(inp, truth_at, sim, p["filter"], form)
            key = f"{form}/{inp.tag}"
            out[key] = pcrlb.rmse_bound(B)
            tr = np.trace(B, axis1=1, axis2=2)
            cols["form"] += [form] * inp.n_sets
            cols["tag"] += [inp.tag] * inp.n_sets
            cols["set_index"] += inp.set_index.tolist()
            cols["t"] += inp.t_set.tolist()
            cols["bound_mse_m2"] += [float(v) if np.isfinite(v) else None for v in tr]
    ctx.write_table("pcrlb", parquet.to_table(cols, PCRLB), PCRLB, "pcrlb")
    return out


def _write_mcap(ctx: StageContext, exp: Experiment, results, ids, A, anchor_est, ext_tracks=()) -> None:
    from uwbloc.schemas.foxglove import anchor_scene, pose, time_msg

    t_all = [r.t for _, _, r in results if len(r.t)]
    t0 = min(float(np.min(t)) for t in t_all) if t_all else 0.0
    names = sorted({a for a, _, _ in results} | {x[0] for x in ext_tracks})
    with ctx.recording("localize", {"algorithms": ",".join(names)}) as rec:
        tn0 = to_ns(t0)
        conf = [(aid, *map(float, np.nan_to_num(A[j]))) for j, aid in enumerate(ids) if np.all(np.isfinite(A[j, :2]))]
        rec.write("/localize/anchors", "foxglove.SceneUpdate", tn0, anchor_scene(tn0, conf))
        for alg, est in sorted(anchor_est.items()):
            pts = [(aid, *map(float, np.nan_to_num(est[j]))) for j, aid in enumerate(ids) if np.all(np.isfinite(est[j, :2]))]
            rec.write(f"/localize/{alg}/anchors", "foxglove.SceneUpdate", tn0,
                      anchor_scene(tn0, pts, rgba=(0.1, 0.4, 0.9, 1.0), prefix=f"{alg}/anchor"))
        for alg, inp, r in results:
            base = f"/localize/{alg}/{inp.tag}"
            poses = []
            for i in range(len(r.t)):
                tn = to_ns(float(r.t[i]))
                ps = pose(*r.pos[i])
                poses.append(ps)
                rec.write(f"{base}/pose", "foxglove.PoseInFrame", tn, {"timestamp": time_msg(tn), "frame_id": "world",
                                                                       "pose": ps})
                k = int(r.set_row[i])
                tr = float(np.nansum(np.diag(r.cov_pos[i])))
                rec.write(f"{base}/innovation", "uwbloc.Innovation", tn, {
                    "timestamp": time_msg(tn), "algorithm": alg, "tag": inp.tag,
                    "set_index": int(inp.set_index[k]), "nis": float(r.nis[i]), "nis_dof": int(r.nis_dof[i]),
                    "n_used": int(r.n_used[i]), "n_rejected": int(r.n_rejected[i]), "nodes": list(inp.anchor_ids),
                    "innovation_m": [float(v) for v in r.innovation[k]],
                    "status": [api_status(int(s)) for s in r.status[k]],
                    "sigma_pos_m": float(np.sqrt(tr)) if np.isfinite(tr) else None})
            if poses:
                tn = to_ns(float(r.t[-1]))
                rec.write(f"{base}/path", "foxglove.PosesInFrame", tn, {"timestamp": time_msg(tn), "frame_id": "world",
                                                                        "poses": poses})
        for name, tag, t_e, pos_e in ext_tracks:  # [[localize.external]]: poses and path, no innovations
            base = f"/localize/{name}/{tag}"
            poses = [pose(*map(float, q)) for q in pos_e]
            for tt, ps in zip(t_e, poses):
                tn = to_ns(float(tt))
                rec.write(f"{base}/pose", "foxglove.PoseInFrame", tn, {"timestamp": time_msg(tn), "frame_id": "world",
                                                                       "pose": ps})
            if poses:
                tn = to_ns(float(t_e[-1]))
                rec.write(f"{base}/path", "foxglove.PosesInFrame", tn, {"timestamp": time_msg(tn), "frame_id": "world",
                                                                        "poses": poses})


def api_status(code: int) -> str:
    from uwbloc.core.estimators.api import STATUS

    return STATUS[code]


def _table(s: dict) -> list[tuple[str, Any]]:
    rows: list[tuple[str, Any]] = [("algorithms", ", ".join(s.get("algorithms", [])))]
    for key, e in s.get("estimates", {}).items():
        rows.append((key, f"{e.get('n', 0)} estimates, {e.get('n_gated', 0)} gated, "
                          f"{e.get('n_downweighted', 0)} down-weighted, NIS/dof {e.get('mean_nis_per_dof')}"))
    for key, v in s.get("pcrlb_rmse_m", {}).items():
        rows.append((f"PCRLB {key}", f"{v:.4f} m"))
    for tag, t in s.get("tuning", {}).items():
        rows.append((f"tuning {tag}", f"best q={t['best_q_factor']} r={t['best_r_factor']} ({t['criterion']})"
                     + (" applied" if t.get("applied") else "")))
    return rows


STAGE = register(Stage(
    name="localize", run=_run, help="Run the localization estimators (EKF normal/separated/robust, RTS, ...) per tag",
    kinds=("localization",), upstream=("apply",), inputs=_inputs, params=_params, table=_table))
