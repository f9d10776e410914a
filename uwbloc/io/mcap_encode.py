"""The MCAP channels the stages write in bulk, encoded from columns (one module for every
stage: ingest, stamp, localize, score).

A stage writes one message per range, per set or per estimate: 745 000 messages for the
localize stage on the LIAS fast recording (3 tags x 9 estimators x 13 800 sets, a pose and
an innovation each), 800 000 for its score stage. Built as one dict per message and passed
through ``json.dumps``, the encoding alone was about 30 s of a 88 s localize run. The standard
library has no way to encode many messages of one shape from columns, and a faster JSON
library (orjson) would still need the dict per message and writes floats in another form
(``1e-5`` for Python's ``1e-05``), which would change every recording's bytes. So these
functions format the JSON text from numpy columns directly:

- the output is byte for byte what ``uwbloc.io.mcap_io.encode`` (compact ``json.dumps``,
  NaN and inf as ``null``) gives for the same message as a dict, key order included;
  tests/test_mcap_encode.py checks that over random values, non-finite ones and unicode ids;
- floats are ``repr`` (what ``json.dumps`` writes: the shortest text that reads back the same
  float64), ints ``str``, strings ``json.dumps`` (escaped, ASCII);
- each function returns one ``bytes`` per message, ready for ``Recording.write``.

The schemas are in :mod:`uwbloc.schemas.foxglove` (Foxglove's well-known ones) and
:mod:`uwbloc.schemas.channels` (uwbloc's own).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence

import numpy as np

_NULL = "null"
_POLARS_MIN = 170_000   # values from which nums() formats with polars (see nums)
_repr_count = 0         # values this process has formatted with repr


def jstr(s: str) -> str:
    """A string as JSON (escaped as json.dumps does)."""
    return json.dumps(s)


def nums(a) -> list[str]:
    """A float column as JSON texts (NaN and inf as null).

    Bulk columns are formatted by polars (Rust, about 4x faster than ``repr`` per value): its
    float-to-text is the shortest round-trip text, as ``repr``, in the same positional form for
    1e-4 <= |x| < 1e16 and zero; outside that range polars writes positional or ``e-6`` forms
    where Python writes ``e-06``, so those values keep ``repr``. Importing polars costs about
    0.15 s, what ``repr`` spends on about 170 000 values (``_POLARS_MIN``), so a process uses
    ``repr`` until it has formatted that many values (or is handed a column that long), then
    polars: a bulk writer pays at most twice the best choice's cost, a small one nothing."""
    global _repr_count
    a = np.asarray(a, dtype=float).ravel()
    if len(a) >= 256 and (_repr_count >= _POLARS_MIN or len(a) >= _POLARS_MIN or "polars" in sys.modules):
        return _num_series(a).to_list()
    _repr_count += len(a)
    out = list(map(repr, a.tolist()))
    for i in np.flatnonzero(~np.isfinite(a)).tolist():
        out[i] = _NULL
    return out


def _num_series(a: np.ndarray):
    """A float column as a polars Series of the JSON texts :func:`nums` gives: polars' text in
    the range where it is ``repr``'s, ``repr`` outside it, ``null`` for NaN and inf."""
    import polars as pl   # lazy: only for bulk columns (see nums)

    a = np.asarray(a, dtype=float).ravel()
    out = pl.Series(a).cast(pl.Utf8)
    with np.errstate(invalid="ignore"):
        m = np.abs(a)
        other = np.flatnonzero(~((m >= 1e-4) & (m < 1e16) | (a == 0.0)))
    if len(other):
        out = out.scatter(other, pl.Series([repr(v) if v - v == 0.0 else _NULL for v in a[other].tolist()],
                                           dtype=pl.Utf8))
    return out


def ns(t_s) -> np.ndarray:
    """Seconds -> MCAP nanoseconds, int64, negative times clamped to 0 (as mcap_io.to_ns)."""
    return np.maximum(0, np.round(np.asarray(t_s, float) * 1e9)).astype(np.int64)


def times(t_ns: np.ndarray) -> list[str]:
    """Foxglove ``time`` objects, ``{"sec":S,"nsec":N}``, from nanoseconds (>= 0)."""
    t_ns = np.asarray(t_ns, np.int64)
    return [f'{{"sec":{s},"nsec":{n}}}' for s, n in zip((t_ns // 1_000_000_000).tolist(),
                                                        (t_ns % 1_000_000_000).tolist())]


def poses(pos: np.ndarray, quat: np.ndarray | None = None) -> list[str]:
    """foxglove ``Pose`` objects from (n, 2 or 3) positions (z = 0.0 when 2D) and (n, 4)
    quaternions x, y, z, w (identity when None)."""
    pos = np.asarray(pos, float)
    n = len(pos)
    x, y = nums(pos[:, 0]), nums(pos[:, 1])
    z = nums(pos[:, 2]) if pos.shape[1] > 2 else ["0.0"] * n
    if quat is None:
        o = ',"orientation":{"x":0.0,"y":0.0,"z":0.0,"w":1.0}}'
        return [f'{{"position":{{"x":{a},"y":{b},"z":{c}}}{o}' for a, b, c in zip(x, y, z)]
    q = [nums(np.asarray(quat, float)[:, j]) for j in range(4)]
    return [f'{{"position":{{"x":{a},"y":{b},"z":{c}}},"orientation":{{"x":{d},"y":{e},"z":{f},"w":{g}}}}}'
            for a, b, c, d, e, f, g in zip(x, y, z, *q)]


def decimate(n: int, max_points: int) -> np.ndarray:
    """At most ``max_points`` indices of 0..n-1, evenly spaced, first and last included."""
    if n <= max_points:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_points).round().astype(int))


def pose_in_frame(ts: Sequence[str], pose_texts: Sequence[str], frame_id: str = "world") -> list[bytes]:
    """foxglove.PoseInFrame messages from time and Pose texts."""
    fid = jstr(frame_id)
    return [f'{{"timestamp":{t},"frame_id":{fid},"pose":{p}}}'.encode() for t, p in zip(ts, pose_texts)]


def poses_in_frame(ts: str, pose_texts: Sequence[str], frame_id: str = "world") -> bytes:
    """One foxglove.PosesInFrame message (a whole path) from a time text and Pose texts."""
    return f'{{"timestamp":{ts},"frame_id":{jstr(frame_id)},"poses":[{",".join(pose_texts)}]}}'.encode()


def innovations(ts: Sequence[str], algorithm: str, tag: str, set_index, nis, nis_dof, n_used, n_rejected,
                nodes: Sequence[str], innovation_m: np.ndarray, status: np.ndarray, status_names,
                sigma_pos_m) -> list[bytes]:
    """uwbloc.Innovation messages, one per estimate: ``innovation_m`` and ``status`` (integer
    codes, named by ``status_names[code]``) are (n, anchors), in the order of ``nodes``."""
    head = f'"algorithm":{jstr(algorithm)},"tag":{jstr(tag)}'
    node_list = ",".join(jstr(a) for a in nodes)
    inn = np.asarray(innovation_m, float)
    inn_texts = _joined_rows(nums(inn.ravel()), inn.shape[1] if inn.ndim == 2 else 0, len(inn))
    status = np.asarray(status)
    if len(status):   # one text per distinct row of status codes
        rows, which = np.unique(status.reshape(len(status), -1), axis=0, return_inverse=True)
        texts = [",".join(jstr(status_names[c]) for c in row) for row in rows.tolist()]
        st_texts = [texts[i] for i in which.ravel().tolist()]
    else:
        st_texts = []
    return [(f'{{"timestamp":{t},{head},"set_index":{k},"nis":{e},"nis_dof":{d},"n_used":{u},"n_rejected":{r},'
             f'"nodes":[{node_list}],"innovation_m":[{i}],"status":[{s}],"sigma_pos_m":{sp}}}').encode()
            for t, k, e, d, u, r, i, s, sp in zip(ts, np.asarray(set_index).tolist(), nums(nis),
                                                  np.asarray(nis_dof).tolist(), np.asarray(n_used).tolist(),
                                                  np.asarray(n_rejected).tolist(), inn_texts, st_texts,
                                                  nums(sigma_pos_m))]


def position_errors(ts: Sequence[str], algorithm: str, tag: str, error_m, ex, ey, ez, vel_error_mps) -> list[bytes]:
    """uwbloc.PositionError messages (score)."""
    head = f'"algorithm":{jstr(algorithm)},"tag":{jstr(tag)}'
    return [(f'{{"timestamp":{t},{head},"error_m":{e},"ex":{a},"ey":{b},"ez":{c},"vel_error_mps":{v}}}').encode()
            for t, e, a, b, c, v in zip(ts, nums(error_m), nums(ex), nums(ey), nums(ez), nums(vel_error_mps))]


def range_set(ts: str, set_index: int, tag_json: str, nodes_json: str, distances: Sequence[str],
              valid: Sequence[str], line: int) -> bytes:
    """One uwbloc.RangeSet message (ingest); ``tag_json`` and ``nodes_json`` (the comma-joined
    JSON strings) are encoded once per tag and node list by the caller, the distances (as
    :func:`nums` gives them) and the valid flags (``"true"`` / ``"false"``) once per column."""
    d = ",".join(distances)
    v = ",".join(valid)
    return (f'{{"timestamp":{ts},"set_index":{set_index},"tag":{tag_json},"nodes":[{nodes_json}],'
            f'"distance_m":[{d}],"valid":[{v}],"line":{line}}}').encode()


def range_msgs(t_ns: np.ndarray, set_index: np.ndarray, tag_node: Sequence[str], tag_node_code: np.ndarray,
               distance: np.ndarray, valid: np.ndarray, reason: Sequence[str], reason_code: np.ndarray) -> list[bytes]:
    """uwbloc.Range messages (stamp), one per range at ``t_ns`` (>= 0): range i's
    ``"tag":<json>,"node":<json>`` text is ``tag_node[tag_node_code[i]]`` and its reason as JSON
    (``null`` for none) ``reason[reason_code[i]]``, texts encoded once per distinct value by the
    caller (a code -1: the last text); ``valid`` booleans.

    Built column-wise by polars (``concat_str``, then one ``bytes`` per message out of its
    binary column): at a message per range the Python f-string per message was the stage's
    largest cost after the writer's own ``log`` call. The text is the f-string's, byte for
    byte (tests/test_mcap_encode.py)."""
    import polars as pl   # lazy: a stage's bulk encoder (stamp has polars loaded already)

    t = pl.Series("t", np.asarray(t_ns, np.int64))

    def texts(values: Sequence[str], code: np.ndarray):
        v = pl.Series(list(values), dtype=pl.Utf8)
        return v.gather(np.asarray(code, np.int64) % max(len(v), 1))

    df = pl.DataFrame([t, pl.Series("k", np.asarray(set_index, np.int64)), texts(tag_node, tag_node_code).alias("tn"),
                       _num_series(distance).alias("d"),
                       pl.Series("v", np.asarray(valid, bool)), texts(reason, reason_code).alias("r")])
    col = pl.col
    msg = df.select(pl.concat_str([
        pl.lit('{"timestamp":{"sec":'), (col("t") // 1_000_000_000).cast(pl.Utf8), pl.lit(',"nsec":'),
        (col("t") % 1_000_000_000).cast(pl.Utf8), pl.lit('},"set_index":'), col("k").cast(pl.Utf8), pl.lit(","),
        col("tn"), pl.lit(',"distance_m":'), col("d"), pl.lit(',"valid":'),
        pl.when(col("v")).then(pl.lit("true")).otherwise(pl.lit("false")), pl.lit(',"reason":'), col("r"),
        pl.lit("}")]).alias("m"))
    return msg.get_column("m").cast(pl.Binary).to_list()


def _joined_rows(flat: list[str], width: int, n: int) -> list[str]:
    """Row texts ``"a,b,c"`` of a row-major flat list of ``n`` rows of ``width`` texts."""
    if width == 0:
        return [""] * n
    it = iter(flat)
    return [",".join(row) for row in zip(*[it] * width)]
