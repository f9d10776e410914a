"""The uwbloc-serial reader's fast (vectorised) and exact (line-by-line) paths agree.

A log with every kind of good and bad line, shuffled with a fixed seed and parsed with
small chunks (so lines straddle chunk boundaries), must give identical columns,
quarantine and counts with ``fast=True`` and ``fast=False``; and the fast path must
really have parsed most lines.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from uwbloc.io.formats.uwbloc_serial import parse
from uwbloc.io.serial_writer import checksum, format_d_record, format_t_record, header

NODES = ["0x1", "0x2", "0x3", "0x4"]


def _rec(body: str) -> bytes:
    return f"{body}*{checksum(body)}\n".encode()


def _log(seed: int, n: int = 3000) -> bytes:
    rng = np.random.default_rng(seed)
    out = [header("T1", NODES)]
    t = 1000.0
    for i in range(n):
        t += float(rng.uniform(0.4, 0.9))
        mm = [None if rng.random() < 0.1 else int(rng.integers(0, 99_999)) for _ in NODES]
        r = rng.random()
        good = format_d_record(round(t, 3), "T1", i, NODES, mm)
        if r < 0.70:
            line = good
        elif r < 0.72:
            line = good.replace(b"*", b"*F")                             # 3 hex digits
        elif r < 0.74:
            line = good[:-4] + b"*00\n"                                   # bad checksum (mostly)
        elif r < 0.76:
            line = good + good                                            # duplicate
        elif r < 0.78:
            line = _rec(f"D,{t - 50:.3f},T1,{i},0x1=1,0x2=2")              # time backwards
        elif r < 0.80:
            line = _rec(f"D,{t:.3f},T1,{i},0x1=1,0x9=2")                   # unknown node
        elif r < 0.81:
            line = _rec(f"D,{t:.3f},T1,{i},0x1=-5,0x2=2")                  # negative
        elif r < 0.82:
            line = _rec(f"D,{t:.3f},T1,{i},0x1=900000,0x2=2")              # absurd
        elif r < 0.83:
            line = _rec(f"D,{t:.3f},T1,{i},0x1=1,0x1=2")                   # duplicate node
        elif r < 0.84:
            line = _rec(f"D,{t:.1f},T2,{i},0x2=1")                         # other tag, 1 node
        elif r < 0.85:
            line = _rec(f"D,{int(t)},T1,{i},0x1=1,0x2=-,0x3=3")             # integer time
        elif r < 0.86:
            line = _rec(f"D,{t:.9f},T1,{i},0x1=1,0x2=2")                   # long fraction
        elif r < 0.87:
            line = _rec(f"D,{t:.3f},T1,{i},a=5,b=6,c=7".replace("a=", "0x1=").replace("b=", "0x2=").replace("c=", "0x3="))
        elif r < 0.88:
            line = good.rstrip(b"\n") + b"\r\n"                          # CRLF
        elif r < 0.89:
            line = good.lower().replace(b"d,", b"D,", 1).replace(b"t1", b"T1")  # lower-case hex
        elif r < 0.90:
            line = b"\x00\x01\x02garbage\n"
        elif r < 0.91:
            line = b"D,1.0,T1,\xc3\xa9,0x1=5\n"                           # valid UTF-8, not ASCII
        elif r < 0.92:
            line = b"D,1.0,\xff,1,0x1=5\n"                                # invalid UTF-8
        elif r < 0.93:
            line = b"# a comment\n" if rng.random() < 0.5 else b"\n"
        elif r < 0.94:
            line = _rec(f"D,{t:.3f},T1,{i},0x1=1,0x2") + b""               # bad value
        elif r < 0.95:
            line = _rec(f"D,{t:.3f},T 1,{i},0x1=1")                        # space in tag
        elif r < 0.96:
            line = _rec(f"D,{t:.3f},T1,{i},0x1=12345678901")               # > 9 digits
        elif r < 0.97:
            line = format_t_record(round(t, 3), "T1", i, 1, 1, "0x2", "ds",
                                   [1000, 5000, 9000, 13000, 17000, 21000])
        elif r < 0.98:
            line = good.replace(b",", b";", 1)
        else:
            line = format_d_record(round(t, 3), "T1", i, NODES, mm, checksum=False)
        out.append(line)
    out.append(format_d_record(t + 1, "T1", n + 1, NODES, [1, 2, 3, 4])[:-6])   # truncated end
    return b"".join(out)


def _as_py(res):
    cols = {}
    for k, v in res.columns.items():
        if isinstance(v, (pa.Array, pa.ChunkedArray)):
            cols[k] = v.to_pylist()
        else:
            cols[k] = np.asarray(v).tolist()
    return cols


@pytest.mark.parametrize("seed,engine", [(1, "numba"), (2, "numba"), (1, "numpy"), (2, "numpy")])
def test_fast_and_exact_paths_identical(tmp_path, seed, engine):
    """Both fast engines (compiled numba kernel, vectorised numpy SWAR) against the exact path."""
    p = tmp_path / "log.txt"
    p.write_bytes(_log(seed))
    fast = parse(p, NODES, None, 500.0, fast=True, chunk_bytes=4096, engine=engine)
    exact = parse(p, NODES, None, 500.0, fast=False)
    fast.check_accounting()
    exact.check_accounting()
    assert fast.lines_total == exact.lines_total
    assert fast.lines_accepted == exact.lines_accepted
    assert fast.skipped == exact.skipped
    assert fast.quarantine == exact.quarantine
    fc, ec = _as_py(fast), _as_py(exact)
    assert fc.keys() == ec.keys()
    for k in fc:
        assert fc[k] == ec[k] if k != "distance_m" else np.array_equal(
            np.array(fc[k]), np.array(ec[k]), equal_nan=True), k
    # the fast path did the bulk of the work, the exact path the rest
    assert fast.extras["fast_path_lines"] > 0.6 * fast.lines_total
    assert exact.extras["fast_path_lines"] == 0
    reasons = {q[2] for q in fast.quarantine}
    assert {"bad_checksum", "duplicate_line", "time_backwards", "unknown_node", "negative_distance",
            "absurd_distance", "duplicate_node", "garbage_bytes", "invalid_utf8", "bad_value",
            "truncated_line"} <= reasons


def test_many_tags_and_nodes_stay_on_the_fast_path(tmp_path):
    """A building's ids: 300 tags and 90 nodes interleaved in every chunk (more than the first
    kernel's 64-entry id tables, which sent a third of a 100-tag log to the exact path), and
    past the kernel's MAX_KEYS (1024) tags in one chunk: every line the kernel can hold is
    on the fast path, and the columns are the exact path's."""
    from uwbloc.io.formats import _serial_jit

    rng = np.random.default_rng(5)
    nodes = [f"0x{k:x}" for k in range(1, 91)]
    for n_tags, n_lines, want_all in ((300, 6000, True), (_serial_jit.MAX_KEYS + 200, 3000, False)):
        tags = [f"T{k:04d}" for k in range(n_tags)]
        body = [header(None, nodes)]
        for i in range(n_lines):
            sel = sorted(rng.choice(len(nodes), 6, replace=False).tolist())
            mm = [None if rng.random() < 0.2 else int(rng.integers(0, 60_000)) for _ in sel]
            body.append(format_d_record(1000.0 + 0.001 * i, tags[i % n_tags], i, [nodes[k] for k in sel], mm))
        p = tmp_path / f"many{n_tags}.txt"
        p.write_bytes(b"".join(body))
        fast = parse(p, nodes, None, 500.0, fast=True, engine="numba", chunk_bytes=1 << 26)   # one chunk
        exact = parse(p, nodes, None, 500.0, fast=False)
        assert fast.lines_accepted == exact.lines_accepted == n_lines
        # a chunk's first MAX_KEYS tags are the kernel's; lines of the others go to the exact path
        want = sum(i % n_tags < _serial_jit.MAX_KEYS for i in range(n_lines))
        assert fast.extras["fast_path_lines"] == want
        assert (want == n_lines) == want_all
        fc, ec = _as_py(fast), _as_py(exact)
        for k in fc:
            assert fc[k] == ec[k] if k != "distance_m" else np.array_equal(
                np.array(fc[k]), np.array(ec[k]), equal_nan=True), k


def test_times_parse_like_float(tmp_path):
    """Fast-path times equal Python's float() of the text, digit for digit."""
    rng = np.random.default_rng(3)
    texts = [f"{x:.{d}f}" for x, d in zip(rng.uniform(0, 2e9, 2000), rng.integers(0, 6, 2000))]
    body = [header()] + [_rec(f"D,{t},T1,{i},0x1=1") for i, t in enumerate(sorted(texts, key=float))]
    p = tmp_path / "t.txt"
    p.write_bytes(b"".join(body))
    for engine in ("numba", "numpy"):
        res = parse(p, NODES, None, engine=engine)
        # numpy engine: integer times of more than 8 digits go to the exact path (its dot
        # search covers 8 bytes); the numba kernel takes them all
        assert res.extras["fast_path_lines"] >= (0.8 if engine == "numpy" else 1.0) * len(texts)
        assert res.lines_accepted == len(texts)
        assert res.columns["t_package"].tolist() == [float(t) for t in sorted(texts, key=float)]


def test_the_documented_example_parses(tmp_path):
    """docs/raw-log-format.md's example block: checksums right, every line accepted or skipped."""
    from pathlib import Path

    doc = (Path(__file__).resolve().parent.parent / "docs" / "raw-log-format.md").read_text()
    block = doc.split("## Example", 1)[1].split("```", 2)[1].strip("\n") + "\n"
    p = tmp_path / "example.log"
    p.write_text(block)
    res = parse(p, ["0x1", "0x2", "0x3", "0x4", "0x5"], None)
    assert res.quarantine == []
    assert res.lines_total == 7 and res.lines_accepted == 5 and res.skipped == {"comment": 1, "header": 1}
    si = np.asarray(res.columns["set_index"]).tolist()
    assert si == [0] * 5 + [1] * 5 + [2] * 5 + [3, 3]
    assert res.columns["method"].to_pylist()[-2:] == ["ds-twr", "ss-twr"]
    assert res.columns["valid"].tolist()[-2:] == [True, True]
    assert 0 < res.columns["distance_m"][-2] < 300 and 0 < res.columns["distance_m"][-1] < 300
