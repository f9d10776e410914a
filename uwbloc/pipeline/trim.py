"""Stage ``trim``: outlier rejection per (tag, node) series, before calibration/localization.

Reads ``stamp/ranges.parquet`` when the stamp stage applies to the experiment, else
``ingest/ranges.parquet``; writes ``trim/ranges.parquet`` with the same columns, every row
kept, ``valid``/``reason`` updated (first reason wins). Rules: :mod:`uwbloc.core.trim`;
options ``[trim]``: docs/calibration.md. A series never spans two tags, so the stage works
one tag at a time (:func:`_run`): memory is one tag's rows and one piece of the input.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pyarrow as pa

from uwbloc.config import Experiment
from uwbloc.core.calibration import _factorize
from uwbloc.core.trim import REASONS, TrimRules, trim
from uwbloc.errors import ConfigError
from uwbloc.io import parquet
from uwbloc.io.spill import GroupArrays, Spill, Ungroup
from uwbloc.pipeline.base import Output, REGISTRY, Stage, StageContext, register


def _source_stage(exp: Experiment) -> str:
    st = REGISTRY.get("stamp")
    return "stamp" if st is not None and st.applies_to(exp) else "ingest"


def _params(exp: Experiment) -> dict:
    s = exp.section("trim")
    raw_max = s.raw("max_distance_m", 300.0)
    if isinstance(raw_max, dict):
        per_node = {}
        default = 300.0
        for k, v in raw_max.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v <= 0:
                raise ConfigError(exp.config_path, f"trim.max_distance_m.{k}", "a positive number of metres", v)
            if k == "*":
                default = float(v)
            else:
                per_node[str(k)] = float(v)
        max_d: float | dict = {"*": default, **per_node}
    else:
        max_d = s.float("max_distance_m", 300.0, min=0.0, min_exclusive=True)
    p = {
        "source_stage": _source_stage(exp),
        "min_distance_m": s.float("min_distance_m", 0.0),
        "max_distance_m": max_d,
        "median_test": s.bool("median_test", True),
        "window": s.int("window", 15, min=3),
        "k_mad": s.float("k_mad", 5.0, min=0.0, min_exclusive=True),
        "min_deviation_m": s.float("min_deviation_m", 0.3, min=0.0),
        "min_series": s.int("min_series", 5, min=1),
    }
    s.check_unknown()
    return p


def _run(ctx: StageContext) -> dict:
    """The input grouped by tag on disk (:mod:`uwbloc.io.spill`), each tag's series trimmed on
    their own (a series is one (tag, node)), then the input read again piece by piece with
    each row's verdict: memory holds one tag and one piece, however long the recording."""
    p = ctx.params
    src = p["source_stage"]
    schema = parquet.read_schema(ctx.input_path(src, "ranges.parquet")).remove_metadata()
    store = ctx.partitions()
    spill = Spill.write(ctx.iter_table(src, "ranges", rows=PIECE_ROWS, columns=[c for c in _READ if c in schema.names]),
                        "tag", store.scratch("spill"))
    verdicts = GroupArrays(spill.folder, "reason", np.int8)   # per tag, per row: -1 kept, else REASONS index
    rules = _rules(p)
    rejected: Counter = Counter()
    per_node: dict[str, Counter] = {}
    # what the rules read of a group (its tag is the group's; one time column)
    cols = ["node", "distance_m", "valid", "t_node" if "t_node" in schema.names else "t_package"]
    for i in ctx.progress(range(len(spill)), total=len(spill), description="trim per tag"):
        code, node_c, node_names = _trim_group(spill.read(i, cols), p["max_distance_m"], rules)
        verdicts.save(i, code)
        hit = code >= 0
        for (nc, r), k in Counter(zip(node_c[hit].tolist(), code[hit].tolist())).items():
            per_node.setdefault(node_names[nc], Counter())[REASONS[r]] += k
            rejected[REASONS[r]] += k
    back = Ungroup(len(spill), verdicts, np.int8)
    n = valid_in = valid_out = 0
    reasons = np.array(REASONS + (None,), dtype=object)
    with ctx.table_writer("ranges", schema, "stamped" if src == "stamp" else "ranges") as w:
        for table in ctx.iter_table(src, "ranges", rows=PIECE_ROWS):
            code = back.take(spill.group_ids(table))
            rejected_mask = code >= 0
            v_in = np.asarray(table.column("valid").to_numpy(zero_copy_only=False), dtype=bool)
            valid = v_in & ~rejected_mask
            w.add(_trimmed_table(table, valid, reasons[code], rejected_mask))
            n += table.num_rows
            valid_in += int(v_in.sum())
            valid_out += int(valid.sum())
    spill.remove()
    return {"source_stage": src, "rows": n, "valid_in": valid_in, "valid_out": valid_out,
            "rejected": dict(sorted(rejected.items())),
            "rejected_by_node": {k: dict(sorted(v.items())) for k, v in sorted(per_node.items())}}


PIECE_ROWS = 1 << 18   # rows per piece of the input, read twice: grouped by tag, then with the verdicts
_READ = ["tag", "node", "t_node", "t_package", "distance_m", "valid"]   # what the rules read


def _trim_group(tab: pa.Table, max_distance_m: float | dict, rules: TrimRules) -> tuple[np.ndarray, np.ndarray, list]:
    """One tag's rows (in input order) -> (per row -1 or its REASONS index, node codes, node names)."""
    n = tab.num_rows
    d = tab.column("distance_m").to_numpy(zero_copy_only=False).astype(float)
    valid_in = np.asarray(tab.column("valid").to_numpy(zero_copy_only=False), dtype=bool)
    node_c, node_names = _factorize(tab.column("node"))
    tcol = "t_node" if "t_node" in tab.column_names else "t_package"
    t = tab.column(tcol).to_numpy(zero_copy_only=False).astype(float)
    reason = trim(node_c, t, d, valid_in, _max_distances(max_distance_m, node_c, node_names), rules)
    code = np.full(n, -1, np.int8)
    for r, name in enumerate(REASONS):
        code[reason == name] = r
    return code, node_c, node_names


def _max_distances(md: float | dict, node_c: np.ndarray, node_names: list[str]) -> float | np.ndarray:
    """``[trim] max_distance_m``: one bound, or per range its node's (``"*"`` for the rest)."""
    if isinstance(md, dict):
        return np.array([md.get(x, md["*"]) for x in node_names], dtype=float)[node_c]
    return float(md)


def _rules(p: dict) -> TrimRules:
    return TrimRules(min_distance_m=p["min_distance_m"], max_distance_m=300.0, median_test=p["median_test"],
                     window=p["window"], k_mad=p["k_mad"], min_deviation_m=p["min_deviation_m"],
                     min_series=p["min_series"])


def _trimmed_table(table: pa.Table, valid: np.ndarray, new_reason: np.ndarray, rejected_mask: np.ndarray) -> pa.Table:
    """The input table with ``valid`` and ``reason`` updated (every row kept)."""
    import pyarrow.compute as pc  # lazy: 0.09 s of every command's start-up
    n = table.num_rows
    rtype = table.schema.field("reason").type
    reason = table.column("reason").combine_chunks().cast(pa.string())
    if rejected_mask.any():
        reason = pc.if_else(pa.array(rejected_mask), pa.array(new_reason, type=pa.string()), reason)
    table = table.set_column(table.schema.get_field_index("valid"), table.schema.field("valid"),
                             pa.array(valid, type=pa.bool_()))
    table = table.set_column(table.schema.get_field_index("reason"), table.schema.field("reason"),
                             reason.dictionary_encode().cast(rtype) if n else pa.array([], type=rtype))
    return table


register(Stage(
    name="trim", run=_run,
    help="Reject outliers (physical bounds, running-median test) per (tag, node); every row kept with its reason.",
    upstream=("ingest", "stamp"), params=_params,
    outputs=(Output("ranges.parquet", "every row, outliers marked invalid with a reason"),),
    table=lambda s: [("rows", s.get("rows")), ("valid in", s.get("valid_in")), ("valid out", s.get("valid_out")),
                     ("rejected", ", ".join(f"{k}={v}" for k, v in s.get("rejected", {}).items()) or "0")],
))
