"""Reader of the CSV shape of the thesis' Table 4.3, format ``table43-csv``.

```
sample,time,dist1,dist2,dist3,dist4,dist5
1,0,1151,4742,5775,7269,5923
2,0.710,1122,4756,5748,7331,NaN
```

- The first line is the header ``sample,time,dist1,...,distN`` (N >= 1, numbered
  1..N in order); without it every line is quarantined (``header_missing``).
- One row = one measurement set: ``sample`` (unsigned integer, kept as the set's
  sequence number), ``time`` (seconds, ``digits[.digits]``), then one distance per node
  in integer millimetres or ``NaN`` (missing; the node was polled, slot kept).
- ``dist<k>`` is the k-th ``[[anchors]]`` entry of the experiment (slot k of N).
- Spaces around fields are ignored; blank lines and lines starting with ``#`` are
  skipped (counted). Every other line is accepted or quarantined with the same reason
  codes as the serial log (docs/ingest.md).
- Option ``[[raw]] tag = "T1"`` (default: the first ``[[tags]]`` id).
"""

from __future__ import annotations

import re

import numpy as np

from uwbloc.io.formats import ParsedLog, range_reader
from uwbloc.io.formats import _rangelog as R
from uwbloc.io.formats import _rules
from uwbloc.io.formats.uwbloc_serial.grammar import Reject, parse_time, parse_uint
from uwbloc.options.ingest import DEFAULT_MAX_DISTANCE_M, ingest_options

_RE_HEAD = re.compile(r"sample,time((?:,dist\d+)+)")
_RE_NEG = re.compile(rb"-\s*\d+(?:\.\d*)?")


def parse(path, anchors: list[str], tag: str, tags: list[str] | None = None,
          max_distance_m: float = DEFAULT_MAX_DISTANCE_M) -> ParsedLog:
    data = open(path, "rb").read()
    lines = _rules.split_lines(data)          # the line rule (docs/ingest.md): LF only, CR kept
    has_last_eol = data.endswith(b"\n")
    quarantine: list[tuple[int, bytes, str, str | None]] = []
    skipped: dict[str, int] = {}
    tags_i, nodes_i = R.Interner(), R.Interner()
    tag_code = tags_i.code(tag)
    n_nodes = None
    header_bad = None
    recs = []
    offset = 0
    for i, raw in enumerate(lines, start=1):
        off = offset
        offset += len(raw) + 1
        content = raw[:-1] if raw.endswith(b"\r") else raw
        if i == 1:
            bound = _rules.line_bound_reason(content)
            h = "" if bound else content.decode("utf-8", "replace").replace(" ", "").lower()
            m = _RE_HEAD.fullmatch(h)
            ks = [int(k) for k in re.findall(r"dist(\d+)", m.group(1))] if m else []
            if not m or ks != list(range(1, len(ks) + 1)):
                header_bad = "the first line is not 'sample,time,dist1,...,distN'"
            else:
                n_nodes = len(ks)
                if n_nodes > len(anchors):
                    header_bad = f"{n_nodes} distance columns but only {len(anchors)} [[anchors]]"
            if header_bad is None:
                skipped["header"] = 1
                continue
        if header_bad is not None:
            quarantine.append((i, raw, R.HEADER_MISSING, header_bad))
            continue
        try:
            rec = _parse_row(content, n_nodes, has_eol=(i < len(lines) or has_last_eol))
        except Reject as r:
            quarantine.append((i, raw, r.reason, r.detail))
            continue
        if rec is None:
            kind = "blank" if not content.strip() else "comment"
            skipped[kind] = skipped.get(kind, 0) + 1
            continue
        recs.append((i, off, len(raw), rec))
    node_codes = [nodes_i.code(a) for a in anchors[: n_nodes or 0]]
    n = len(recs)
    b = R.LineBatch(
        line=np.array([r[0] for r in recs], np.int64), offset=np.array([r[1] for r in recs], np.int64),
        length=np.array([r[2] for r in recs], np.int32), kind=np.zeros(n, np.int8),
        t=np.array([r[3][1] for r in recs], np.float64), tag=np.full(n, tag_code, np.int32),
        seq=np.array([r[3][0] for r in recs], np.int64), nrows=np.full(n, n_nodes or 0, np.int16),
        node=np.tile(np.array(node_codes, np.int32), n),
        mm=np.array([v for r in recs for v in r[3][2]], np.int64))

    def read_line(off: int, length: int) -> bytes:
        return data[off:off + length]

    opts = R.CheckOptions(list(anchors), list(tags) if tags is not None else None, float(max_distance_m))
    code, _ = R.contextual_checks(b, opts, nodes_i.values, tags_i.values, read_line)
    accepted = code < 0
    starts = np.zeros(n + 1, np.int64)
    np.cumsum(b.nrows, out=starts[1:])
    tmax = np.maximum.accumulate(np.where(accepted, b.t, -np.inf)) if n else b.t
    for i in np.flatnonzero(~accepted):
        i = int(i)
        prev = float(tmax[i - 1]) if i > 0 and np.isfinite(tmax[i - 1]) else None
        quarantine.append((int(b.line[i]), read_line(int(b.offset[i]), int(b.length[i])),
                           R.CONTEXT_REASONS[int(code[i])],
                           R.context_detail(int(code[i]), b, i, opts, nodes_i.values, tags_i.values, starts, prev)))
    quarantine.sort(key=lambda q: q[0])
    cols = R.assemble(b, accepted, nodes_i.values, tags_i.values)
    return ParsedLog(columns=cols, quarantine=quarantine, lines_total=len(lines),
                     lines_accepted=int(accepted.sum()), skipped=dict(sorted(skipped.items())),
                     extras={"n_nodes": n_nodes})


def _parse_row(content: bytes, n_nodes: int, has_eol: bool):
    bound = _rules.line_bound_reason(content)
    if bound:
        raise Reject(*bound)
    try:
        content.decode("utf-8")
    except UnicodeDecodeError as e:
        raise Reject(R.INVALID_UTF8, f"byte {content[e.start]:#04x} at column {e.start + 1}") from None
    if not content.strip() or content.startswith(b"#"):
        return None
    bad = next((i for i, c in enumerate(content) if c < 0x20 or c > 0x7E), None)
    if bad is not None:
        raise Reject(R.GARBAGE, f"byte {content[bad]:#04x} at column {bad + 1}")
    f = [x.strip(b" ") for x in content.split(b",")]
    if len(f) != n_nodes + 2:
        if not has_eol and len(f) < n_nodes + 2:
            raise Reject(R.TRUNCATED, f"{len(f)} of {n_nodes + 2} fields and no line end at end of file")
        raise Reject(R.BAD_FIELD_COUNT, f"{len(f)} fields, the header has {n_nodes + 2}")
    if not has_eol and not f[-1]:
        raise Reject(R.TRUNCATED, "ends inside a field")
    sample = parse_uint(f[0], "sample")
    t = parse_time(f[1])
    mm, neg = [], None
    for k, v in enumerate(f[2:], start=1):
        if v.lower() == b"nan":
            mm.append(-1)
        elif _RE_NEG.fullmatch(v):
            neg = neg or f"dist{k} = {v.decode()} mm"
            mm.append(-1)
        else:
            mm.append(parse_uint(v, f"dist{k}", 9))
    if neg:
        raise Reject(R.NEGATIVE, neg)
    return (sample, t, mm)


@range_reader("table43-csv", keys=("tag",))
def read(raw, exp) -> ParsedLog:
    """``[[raw]] format = "table43-csv"``; options ``tag``, ``max_distance_m``."""
    o = ingest_options(exp, raw, extra=("tag",))
    tag = raw.section(exp.config_path).str("tag", exp.tags[0].id)
    return parse(raw.file, exp.anchor_ids(), tag, o["tags"], o["max_distance_m"])
