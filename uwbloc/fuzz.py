"""Fuzzing the range-log readers: seeded hostile logs of every line format, and the checks.

Used by the in-suite fuzz test (``tests/test_fuzz.py``, a few hundred logs, seconds) and by
the fuzz benchmark (``bench/bench_fuzz.py``, ``make fuzz``: >= 10,000 logs). A *case* is a
valid log of one format (``serial-d``, ``serial-t``, ``serial-mixed``, ``table43-csv``,
``long-csv``, ``lias``, ``hanyang-static``, ``hanyang-ros``, ``librsf``) with one to three
mutations applied: truncation, byte flips, invalid UTF-8, NUL bytes, CR/CRLF line ends,
duplicated lines, time reversal, huge/tiny/NaN/negative numbers, int64-overflowing times,
a 1 MB line, a line of 40,000 fields, a set of 40,000 rows, an empty file, header faults,
path-traversal ids, equal TWR timestamps.

Each log is read by the registered reader of its format (through a real experiment folder)
and checked (:func:`check_log`):

- **crash**: any exception but a :class:`~uwbloc.errors.UwblocError` (a clear, one-line
  refusal, counted separately as ``refused``; only whole-file faults may do that);
- **accounting**: ``lines_total == accepted + rejected + skipped`` and ``lines_total`` equals
  the line count by the documented rule (:func:`uwbloc.io.formats._rules.count_lines`);
- **quarantine bytes**: every quarantined line's bytes equal that line's raw bytes;
- **invalid accepted values**: no valid range is NaN, infinite, negative or above
  ``max_distance_m``; no accepted time is non-finite or outside the int64-ns range.

Every ``ingest_every``-th case also runs the real ingest stage on the folder (Parquet,
MCAP, summary), which must not crash and must report the same accounting.
"""

from __future__ import annotations

import json
import math
import random
import re
import traceback
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from uwbloc.config import load_experiment
from uwbloc.errors import UwblocError
from uwbloc.io.formats import _rules, get_range_reader
from uwbloc.io.formats.uwbloc_serial import parse
from uwbloc.io.serial_writer import checksum, format_d_record, format_t_record, header
from uwbloc.options.ingest import ingest_options
from uwbloc.pipeline.base import load_stages, run_stage

FORMATS = ("serial-d", "serial-t", "serial-mixed", "table43-csv", "long-csv", "lias", "hanyang-static",
           "hanyang-ros", "librsf")
MAX_DISTANCE_M = 500.0
TRAVERSAL = "../../../OUTSIDE/PWNED"

SERIAL_NODES = ["0x1", "0x2", "0x3", "0x4", "0x5"]
CSV_ANCHORS = ["A1", "A2", "A3", "A4"]
LIAS_ANCHORS = [f"a{i}" for i in range(8)]
HANYANG_ANCHORS = ["3", "5", "9", "12"]
RSF_ANCHORS = ["1", "2", "3", "4"]

_ANCHOR_IDS = {"serial": SERIAL_NODES, "table43-csv": ["1", "2", "3", "4", "5"], "long-csv": CSV_ANCHORS,
               "lias": LIAS_ANCHORS, "hanyang-static": HANYANG_ANCHORS, "hanyang-ros": HANYANG_ANCHORS,
               "librsf": RSF_ANCHORS}


# ----------------------------------------------------------------------------- valid logs

def _serial_d(rng: random.Random, n: int, t0: float) -> list[bytes]:
    out = []
    for i in range(n):
        mm = [None if rng.random() < 0.05 else rng.randint(300, 40_000) for _ in SERIAL_NODES]
        out.append(format_d_record(t0 + 0.1 * i, "T1", i, SERIAL_NODES, mm))
    return out


_TICK = 1.0 / (128 * 499.2e6)   # DW1000 device time unit (s)


def _ts6(rng: random.Random, d_m: float) -> list[int]:
    tof = int(round(d_m / 299_792_458.0 / _TICK))
    off = rng.randint(0, 1 << 30)
    reply = rng.randint(15_000_000, 25_000_000)
    p_tx = rng.randint(1 << 20, 1 << 32)
    p_rx = p_tx + tof + off
    r_tx = p_rx + reply
    r_rx = r_tx - off + tof
    f_tx = r_rx + reply
    f_rx = f_tx + tof + off
    return [p_tx, p_rx, r_tx, r_rx, f_tx, f_rx]


def _serial_t(rng: random.Random, n: int, t0: float) -> list[bytes]:
    out = []
    k = len(SERIAL_NODES)
    for i in range(max(1, n // k)):
        for j, nd in enumerate(SERIAL_NODES):
            out.append(format_t_record(t0 + 0.1 * i + 0.01 * j, "T1", i, j + 1, k, nd, "ds",
                                       _ts6(rng, rng.uniform(0.5, 40.0))))
    return out


def base_log(fmt: str, rng: random.Random) -> bytes:
    """A valid log of ``fmt`` (5-40 data lines)."""
    n = rng.randint(5, 40)
    t0 = rng.choice([0.0, 12.5, 1_765_500_000.0])
    if fmt == "serial-d":
        return header("T1", SERIAL_NODES) + b"".join(_serial_d(rng, n, t0))
    if fmt == "serial-t":
        return header("T1", SERIAL_NODES) + b"".join(_serial_t(rng, n, t0))
    if fmt == "serial-mixed":
        d = _serial_d(rng, n // 2 + 1, t0)
        t = _serial_t(rng, n, t0 + 100.0)
        return header("T1", SERIAL_NODES) + b"".join(d + t)
    if fmt == "table43-csv":
        lines = [b"sample,time,dist1,dist2,dist3,dist4,dist5\n"]
        for i in range(n):
            v = ["NaN" if rng.random() < 0.05 else str(rng.randint(300, 9000)) for _ in range(5)]
            lines.append(f"{i + 1},{t0 + 0.71 * i:.3f},{','.join(v)}\n".encode())
        return b"".join(lines)
    if fmt == "long-csv":
        lines = [b"t,tag,anchor,range_m\n"]
        for i in range(n):
            for a in CSV_ANCHORS:
                lines.append(f"{t0 + 0.2 * i:.3f},T1,{a},{rng.uniform(0.3, 30.0):.3f}\n".encode())
        return b"".join(lines)
    if fmt == "lias":
        lines = []
        for i in range(n):
            s = 24 + 0.01 * i
            vals = ",".join(f"{rng.uniform(0.5, 9.0):.2f}" if rng.random() > 0.03 else "0" for _ in range(24))
            lines.append(f"2022-08-15 9:42:{s:06.3f},{vals}\n".encode())
        return b"".join(lines)
    if fmt == "hanyang-static":
        lines = [b"timestamp," + b",".join(f"c{k}".encode() for k in range(1, 21)) + b"\n"]
        for i in range(n):
            f = [f"{t0 + 0.1 * i:.3f}"] + [str(rng.randint(0, 9)) for _ in range(20)]
            f[4] = f"{rng.uniform(1.0, 60.0):.3f}"
            f[20] = rng.choice(HANYANG_ANCHORS)
            lines.append((",".join(f) + "\n").encode())
        return b"".join(lines)
    if fmt == "hanyang-ros":
        lines = [b"%time,field.header.seq,field.stamp,field.id,field.x,field.y,field.z,field.distanceFromTag\n"]
        for i in range(n):
            ts = int((t0 + 0.1 * i) * 1e9)
            lines.append(f"{ts + 5},{i},{ts},12,1.5,2.5,0.8,{rng.uniform(1.0, 60.0):.3f}\n".encode())
        return b"".join(lines)
    if fmt == "librsf":
        lines = [b"# libRSF range2 records\n"]
        for i in range(n):
            a = RSF_ANCHORS[i % len(RSF_ANCHORS)]
            lines.append(f"range2 {t0 + 0.05 * i:.4f} {rng.uniform(0.5, 20):.4f} 0.01 {int(a) * 2.0} 1.0 {a}\n".encode())
        return b"".join(lines)
    raise ValueError(fmt)


# ----------------------------------------------------------------------------- mutations

_NUMBERS = [b"1e400", b"-1e400", b"nan", b"NaN", b"inf", b"-inf", b"1e11", b"1e17", b"-5", b"-0", b"0",
            b"99999999999999999999", b"9223372036854775808", b"18446744073709551616", b"1e-300",
            b"0.000000001", b"123456789012345", b"99999999999", b"4e18", b"1" + b"0" * 30]
_NUM = None


def _lines(data: bytes) -> list[bytes]:
    return data.split(b"\n")


def _pick_line(rng, ls):
    return rng.randrange(len(ls)) if ls else 0


def m_truncate(rng, data, fmt):
    return data[:rng.randrange(len(data) + 1)] if data else data


def m_byte_flip(rng, data, fmt):
    b = bytearray(data)
    for _ in range(rng.randint(1, 5)):
        if b:
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
    return bytes(b)


def m_invalid_utf8(rng, data, fmt):
    i = rng.randrange(len(data) + 1)
    return data[:i] + rng.choice([b"\xff", b"\xc3\x28", b"\xe2\x82", b"\xed\xa0\x80", b"\x80\x80"]) + data[i:]


def m_nul(rng, data, fmt):
    i = rng.randrange(len(data) + 1)
    return data[:i] + b"\x00" * rng.randint(1, 8) + data[i:]


def m_crlf(rng, data, fmt):
    k = rng.randrange(4)
    if k == 0:
        return data.replace(b"\n", b"\r\n")
    if k == 1:
        return data.replace(b"\n", b"\r")           # old-Mac line ends: one line by the rule
    if k == 2:
        ls = _lines(data)
        i = _pick_line(rng, ls)
        ls[i] = ls[i] + b"\r"
        return b"\n".join(ls)
    i = rng.randrange(len(data) + 1)
    return data[:i] + b"\r" + data[i:]             # a lone CR inside a line


def m_no_final_eol(rng, data, fmt):
    return data.rstrip(b"\n")


def m_duplicate(rng, data, fmt):
    ls = _lines(data)
    i = _pick_line(rng, ls)
    ls.insert(i, ls[i])
    return b"\n".join(ls)


def m_time_reversal(rng, data, fmt):
    ls = _lines(data)
    if len(ls) > 3:
        i, j = sorted(rng.sample(range(1, len(ls) - 1), 2))
        ls[i], ls[j] = ls[j], ls[i]
    return b"\n".join(ls)


def m_number(rng, data, fmt):
    """Replace a random numeric token by an absurd one (huge, tiny, NaN, inf, negative)."""
    global _NUM
    if _NUM is None:
        _NUM = re.compile(rb"\d+(?:\.\d+)?")
    ms = list(_NUM.finditer(data))
    if not ms:
        return data
    for _ in range(rng.randint(1, 3)):
        m = rng.choice(ms)
        data = data[:m.start()] + rng.choice(_NUMBERS) + data[m.end():]
        ms = list(_NUM.finditer(data))
        if not ms:
            break
    return data


def m_big_time(rng, data, fmt):
    """A time that does not fit int64 nanoseconds (first number on a data line)."""
    ls = _lines(data)
    if len(ls) < 3:
        return data
    i = rng.randrange(1, len(ls) - 1)
    big = rng.choice([b"99999999999", b"9999999999.999", b"123456789012345", b"1e300", b"18446744073709551616"])
    ln = ls[i]
    if fmt == "lias":
        ls[i] = b"9999-12-31 23:59:59.999" + ln[ln.find(b","):] if b"," in ln else ln
    elif fmt == "librsf":
        p = ln.split(b" ")
        if len(p) > 1:
            p[1] = big
        ls[i] = b" ".join(p)
    else:
        p = ln.split(b",")
        k = {"table43-csv": 1, "long-csv": 0, "hanyang-static": 0, "hanyang-ros": 2}.get(fmt, 1)
        if len(p) > k:
            p[k] = big if fmt != "hanyang-ros" else b"9" * 30
        ls[i] = b",".join(p)
        if fmt.startswith("serial"):
            ls[i] = _rechecksum(ls[i])
    return b"\n".join(ls)


def _rechecksum(line: bytes) -> bytes:
    body = line.split(b"*")[0]
    return body + b"*" + checksum(body).encode()


def m_long_line(rng, data, fmt):
    """A 1 MB line (data-like: digits and commas, or one huge field)."""
    ls = _lines(data)
    i = _pick_line(rng, ls)
    k = rng.randrange(3)
    if k == 0:
        ln = b"D,1.0,T1,1," + b"0x1=1," * 180_000
    elif k == 1:
        ln = (ls[i] if ls else b"") + b"9" * (1 << 20)
    else:
        ln = b"x" * (1 << 20)
    ls.insert(i, ln)
    return b"\n".join(ls)


def m_many_fields(rng, data, fmt):
    """A data line of 40,000 fields (int16 overflow before the bound)."""
    ls = _lines(data)
    i = max(1, _pick_line(rng, ls))
    if fmt.startswith("serial"):
        body = b"D,5.0,T1,9," + b",".join(b"n%d=1000" % k for k in range(40_000))
        ln = _rechecksum(body)
    elif fmt == "serial-t":
        ln = b"T," + b",".join([b"1"] * 40_000)
    elif fmt == "librsf":
        ln = b"range2 " + b" ".join([b"1"] * 40_000)
    else:
        ln = b"1,2," + b",".join([b"1000"] * 40_000)
    ls.insert(i, ln)
    return b"\n".join(ls)


def m_big_set(rng, data, fmt):
    """long-CSV: one set over the rows-per-set bound (sometimes 40,000 rows: the old int16 slot
    overflow); other formats: many more data lines."""
    ls = _lines(data)
    if fmt == "long-csv":
        n = 40_000 if rng.random() < 0.2 else _rules.MAX_SET_ROWS + rng.randint(1, 64)
        rows = [b"7.000,T1,%s,1.5" % CSV_ANCHORS[k % 4].encode() for k in range(n)]
        return b"\n".join(ls[:2] + rows + ls[2:])
    return data + b"\n".join(ls[1:] * 3)


def m_empty(rng, data, fmt):
    return rng.choice([b"", b"\n", b"\r\n", b"\n\n\n", b" ", b"\r"])


def m_header(rng, data, fmt):
    ls = _lines(data)
    k = rng.randrange(4)
    if not ls:
        return data
    if k == 0:
        ls.pop(0)
    elif k == 1:
        ls[0] = ls[0][: rng.randrange(len(ls[0]) + 1)]
    elif k == 2:
        ls[0] = ls[0].replace(b"v1", b"v9").replace(b"dist2", b"dist7").replace(b"range_m", b"rng")
    else:
        ls.insert(0, b"\xef\xbb\xbf" + ls[0])       # a BOM and a doubled header
    return b"\n".join(ls)


def m_traversal(rng, data, fmt):
    """Path-traversal ids in every id position (tags, anchors)."""
    ids = [b"T1"] + [a.encode() for a in _ANCHOR_IDS.get(fmt.split("-")[0] if fmt.startswith("serial") else fmt, [])]
    out = data
    for idv in ids:
        if rng.random() < 0.5:
            bad = rng.choice([TRAVERSAL.encode(), b"..", b"/etc/passwd", b"..\\..\\x", b"a/../../b"])
            out = out.replace(b"," + idv + b",", b"," + bad + b",").replace(b"," + idv + b"=", b"," + bad + b"=")
    return out


def m_equal_timestamps(rng, data, fmt):
    """T records whose six timestamps are equal (DS-TWR: 0/0 = NaN)."""
    ls = _lines(data)
    for i, ln in enumerate(ls):
        if ln.startswith(b"T,") and rng.random() < 0.5:
            p = ln.split(b"*")[0].split(b",")
            if len(p) == 14:
                p[8:14] = [b"1000"] * 6
                ls[i] = _rechecksum(b",".join(p))
    return b"\n".join(ls)


MUTATIONS = {f.__name__[2:]: f for f in (m_truncate, m_byte_flip, m_invalid_utf8, m_nul, m_crlf, m_no_final_eol,
                                          m_duplicate, m_time_reversal, m_number, m_big_time, m_long_line,
                                          m_many_fields, m_big_set, m_empty, m_header, m_traversal,
                                          m_equal_timestamps)}
_EXPENSIVE = {"long_line", "many_fields", "big_set"}


def make_case(seed: int, fmt: str | None = None) -> tuple[str, list[str], bytes]:
    """Case ``seed``: (format, mutations applied, bytes). Deterministic."""
    rng = random.Random(seed)
    fmt = fmt or FORMATS[seed % len(FORMATS)]
    data = base_log(fmt, rng)
    names = list(MUTATIONS)
    applied = []
    for _ in range(rng.choice([1, 1, 2, 3])):
        m = rng.choice(names)
        if m in _EXPENSIVE and rng.random() < 0.7:   # keep the 1 MB cases a minority
            m = rng.choice([x for x in names if x not in _EXPENSIVE])
        data = MUTATIONS[m](rng, data, fmt)
        applied.append(m)
    return fmt, applied, data


# ----------------------------------------------------------------------------- running

def _toml_value(v) -> str:
    return json.dumps(v)


def experiment_toml(fmt: str, file: str = "raw.log") -> str:
    """An experiment.toml whose one [[raw]] is ``file`` in ``fmt``."""
    key = "serial" if fmt.startswith("serial") else fmt
    anchors = _ANCHOR_IDS[key]
    reader = "uwbloc-serial" if key == "serial" else fmt
    lines = ['[experiment]', 'name = "fuzz"', 'kind = "localization"', '']
    for k, a in enumerate(anchors):
        lines += ["[[anchors]]", f"id = {_toml_value(a)}", f"x = {float(k % 3) * 3.0}", f"y = {float(k // 3) * 3.0 + k * 0.1}", ""]
    tags = ["t0", "t1", "t2"] if fmt == "lias" else ["T1"]
    for t in tags:
        lines += ["[[tags]]", f"id = {_toml_value(t)}", ""]
    lines += ["[[raw]]", f"file = {_toml_value(file)}", f"format = {_toml_value(reader)}"]
    if fmt == "long-csv":
        lines += ['time = "t"', 'tag = "tag"', 'anchor = "anchor"', 'range = "range_m"', 'range_unit = "m"']
    lines += ["", "[ingest]", f"max_distance_m = {MAX_DISTANCE_M}", ""]
    return "\n".join(lines)


@dataclass
class Tally:
    logs: int = 0
    crashes: int = 0
    refused: int = 0
    accounting_mismatches: int = 0
    quarantine_mismatches: int = 0
    invalid_accepted: int = 0
    ingest_runs: int = 0
    ingest_failures: int = 0
    lines: int = 0
    by_format: Counter = field(default_factory=Counter)
    by_mutation: Counter = field(default_factory=Counter)
    reasons: Counter = field(default_factory=Counter)
    failures: list = field(default_factory=list)

    def bad(self) -> int:
        return (self.crashes + self.accounting_mismatches + self.quarantine_mismatches + self.invalid_accepted
                + self.ingest_failures)

    def as_dict(self) -> dict:
        return {"logs": self.logs, "lines": self.lines, "crashes": self.crashes, "refused": self.refused,
                "accounting_mismatches": self.accounting_mismatches,
                "quarantine_mismatches": self.quarantine_mismatches, "invalid_accepted": self.invalid_accepted,
                "ingest_runs": self.ingest_runs, "ingest_failures": self.ingest_failures,
                "by_format": dict(sorted(self.by_format.items())), "reasons": dict(sorted(self.reasons.items())),
                "failures": self.failures[:20]}


def check_log(log, data: bytes, max_distance_m: float = MAX_DISTANCE_M) -> list[str]:
    """Problems of one reader result against the rules (empty list = all good)."""
    probs = []
    total = _rules.count_lines(data)
    acc = log.lines_accepted + len(log.quarantine) + sum(log.skipped.values())
    if log.lines_total != total or acc != total:
        probs.append(f"accounting: rule says {total} lines, reader {log.lines_total}, accounted {acc}")
    raw = _rules.split_lines(data)
    seen = set()
    for (ln, b, reason, _detail) in log.quarantine:
        if not (1 <= ln <= len(raw)) or raw[ln - 1] != bytes(b):
            probs.append(f"quarantine: line {ln} ({reason}) bytes differ from the file's")
            break
        if ln in seen:
            probs.append(f"quarantine: line {ln} twice")
            break
        seen.add(ln)
    c = log.columns
    valid = np.asarray(c["valid"], dtype=bool)
    d = np.asarray(c["distance_m"], dtype=np.float64)
    if valid.size:
        ok = _rules.range_ok(d[valid], max_distance_m)
        if not ok.all():
            probs.append(f"invalid accepted range: {d[valid][~ok][:3].tolist()}")
        t = np.asarray(c["t_package"], dtype=np.float64)
        if not np.all(_rules.time_ok(t)):
            probs.append("accepted time out of range")
        lines = np.asarray(c["line"], dtype=np.int64)
        if lines.size and (lines.min() < 1 or lines.max() > total or np.isin(lines, list(seen)).any()):
            probs.append("a range's line number is outside the file or quarantined")
        slot = np.asarray(c["slot"])
        if slot.size and (slot.min() < 1 or np.any(slot > np.asarray(c["n_slots"]))):
            probs.append("slot outside 1..n_slots")
    return probs


def _check_stream(path: Path, exp, whole) -> list[str]:
    """The serial reader's streaming mode (big logs: segments of lines, state carried across)
    must give what the whole-file mode gives; tiny segments and chunks put boundaries
    everywhere."""
    try:
        o = ingest_options(exp, exp.raw[0])
        s = parse(path, exp.anchor_ids(), o["tags"], o["max_distance_m"], segment_lines=3, chunk_bytes=61)
        parts = list(s.iter_columns())
    except Exception as e:  # noqa: BLE001
        return [f"stream: {type(e).__name__}: {e}"[:200]]
    if (s.lines_total, s.lines_accepted, s.skipped) != (whole.lines_total, whole.lines_accepted, whole.skipped):
        return ["stream: counts differ from the whole-file read"]
    if [(q[0], bytes(q[1]), q[2]) for q in s.quarantine] != [(q[0], bytes(q[1]), q[2]) for q in whole.quarantine]:
        return ["stream: quarantine differs from the whole-file read"]
    for key in ("set_index", "line", "distance_m", "valid", "slot", "n_slots", "t_package"):
        a = np.concatenate([np.asarray(c[key]) for c in parts]) if parts else np.zeros(0)
        b = np.asarray(whole.columns[key])
        if a.shape != b.shape or not np.array_equal(a.astype(np.float64), b.astype(np.float64), equal_nan=True):
            return [f"stream: column {key} differs from the whole-file read"]
    return []


def _classify(probs: list[str], tally: Tally) -> None:
    for p in probs:
        if p.startswith(("accounting", "stream")):
            tally.accounting_mismatches += 1
        elif p.startswith("quarantine"):
            tally.quarantine_mismatches += 1
        else:
            tally.invalid_accepted += 1


def run(n_logs: int, folder: Path, seed0: int = 0, ingest_every: int = 0, formats=FORMATS) -> Tally:
    """Fuzz ``n_logs`` cases (seeds ``seed0..``) in ``folder`` (one experiment per format)."""
    tally = Tally()
    exps = {}
    for fmt in formats:
        d = Path(folder) / f"fuzz-{fmt}"
        d.mkdir(parents=True, exist_ok=True)
        (d / "experiment.toml").write_text(experiment_toml(fmt))
        exps[fmt] = load_experiment(d)
    for k in range(n_logs):
        seed = seed0 + k
        fmt = formats[seed % len(formats)]
        fmt, applied, data = make_case(seed, fmt)
        exp = exps[fmt]
        path = exp.root / "raw.log"
        path.write_bytes(data)
        tally.logs += 1
        tally.lines += _rules.count_lines(data)
        tally.by_format[fmt] += 1
        tally.by_mutation.update(applied)
        raw = exp.raw[0]
        try:
            log = get_range_reader(raw.format)(raw, exp)
        except UwblocError as e:
            tally.refused += 1
            if "\n" in str(e):
                tally.crashes += 1
                tally.failures.append({"seed": seed, "format": fmt, "mutations": applied, "error": "multi-line error"})
            continue
        except Exception as e:  # noqa: BLE001 - the point: every other exception is a crash
            tally.crashes += 1
            tally.failures.append({"seed": seed, "format": fmt, "mutations": applied,
                                   "error": f"{type(e).__name__}: {e}"[:300],
                                   "where": traceback.format_exc().splitlines()[-3][:200]})
            continue
        tally.reasons.update(q[2] for q in log.quarantine)
        probs = check_log(log, data)
        if raw.format == "uwbloc-serial" and k % 2 == 0:
            probs += _check_stream(path, exp, log)
        if probs:
            _classify(probs, tally)
            tally.failures.append({"seed": seed, "format": fmt, "mutations": applied, "problems": probs[:3]})
        if ingest_every and k % ingest_every == 0:
            tally.ingest_runs += 1
            err = _ingest(exp.root, log)
            if err:
                tally.ingest_failures += 1
                tally.failures.append({"seed": seed, "format": fmt, "mutations": applied, "ingest": err[:300]})
    return tally


def _ingest(root: Path, log) -> str | None:
    """Run the real ingest stage in-process; compare its summary with the reader's accounting."""
    load_stages()
    try:
        r = run_stage(root, "ingest", force=True, quiet=True)
    except UwblocError as e:
        return None if "\n" not in str(e) else f"multi-line error: {e}"
    except Exception as e:  # noqa: BLE001
        return f"{type(e).__name__}: {e}"
    s = r.summary
    if (s["lines_total"] != log.lines_total or s["lines_rejected"] != len(log.quarantine)
            or s["lines_accepted"] + s["lines_rejected"] + s["lines_skipped"] != s["lines_total"]):
        return "ingest summary accounting differs: " + json.dumps({k: s[k] for k in ("lines_total", "lines_accepted",
                                                                                      "lines_rejected", "lines_skipped")})

    t = pq.read_table(root / "artifacts" / "ingest" / "ranges.parquet")
    v = np.asarray(t.column("valid").to_numpy(zero_copy_only=False), bool)
    d = np.asarray(t.column("distance_m").to_numpy(zero_copy_only=False), np.float64)
    if v.any() and not _rules.range_ok(d[v], MAX_DISTANCE_M).all():
        return "ranges.parquet holds an invalid valid range"
    qt = pq.read_table(root / "artifacts" / "ingest" / "quarantine.parquet")
    if qt.num_rows != len(log.quarantine) or not all(
            bytes(a) == bytes(b[1]) for a, b in zip(qt.column("raw").to_pylist(), log.quarantine)):
        return "quarantine.parquet bytes differ from the reader's"
    if not math.isfinite(float(r.elapsed_s)):
        return "elapsed"
    return None
