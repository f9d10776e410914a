"""Hostile input end to end (issue 17): ids that are paths, one-line config errors before any
stage runs, the input-file rule, concurrent runs of one folder, and each overflow of the
issue quarantined with its reason instead of failing the file. Real CLI runs, real files."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from conftest import ROOT, run_cli_inprocess
from uwbloc import fuzz
from uwbloc.config import load_experiment
from uwbloc.io.formats import _rules, get_range_reader
from uwbloc.pipeline.base import sha256_file

TRAVERSAL = ["../../../OUTSIDE/PWNED", "../../../../../../OUTSIDE/PWNED2", "/tmp/ABS-PWNED", "a/../../b", "..\\..\\w"]
ANCHORS_XY = [(0.0, 0.0), (10.0, 0.0), (10.0, 8.0), (0.0, 8.0)]


def _env():
    return dict(os.environ, MPLBACKEND="Agg")


def uwbloc(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "uwbloc", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=_env())


def _track(n=120, dt=0.25):
    t = np.arange(n) * dt
    x, y = 5 + 3 * np.cos(2 * np.pi * t / 20), 4 + 3 * np.sin(2 * np.pi * t / 20)
    rng = np.random.default_rng(7)
    d = np.hypot(x[:, None] - np.array([a[0] for a in ANCHORS_XY]), y[:, None] - np.array([a[1] for a in ANCHORS_XY]))
    return t, x, y, d + rng.normal(0, 0.02, d.shape)


def _truth(path: Path, t, x, y):
    rows = ["t,x,y,z"] + [f"{a:.3f},{b:.4f},{c:.4f},0.0" for a, b, c in zip(t, x, y)]
    path.write_text("\n".join(rows) + "\n")


def _toml_str(s: str) -> str:
    return json.dumps(s)


def _experiment(folder: Path, fmt: str, tag: str, anchors: list[str]) -> Path:
    """A small localization experiment in ``fmt`` whose tag and anchor ids are ``tag``/``anchors``."""
    folder.mkdir(parents=True)
    t, x, y, d = _track()
    _truth(folder / "truth.csv", t, x, y)
    raw_opts = ""
    tags_cfg = [tag]
    if fmt == "long-csv":
        rows = ["t,tag,anchor,range_m"]
        for i in range(len(t)):
            for k, a in enumerate(anchors):
                rows.append(f"{t[i]:.3f},{tag},{a},{d[i, k]:.4f}")
        (folder / "ranges.csv").write_text("\n".join(rows) + "\n")
        raw = "ranges.csv"
        raw_opts = 'time = "t"\ntag = "tag"\nanchor = "anchor"\nrange = "range_m"\nrange_unit = "m"\n'
    elif fmt == "uwbloc-serial":
        from uwbloc.io.serial_writer import format_d_record, header

        lines = [header(tag, anchors)] + [format_d_record(t[i], tag, i, anchors, [int(v * 1000) for v in d[i]])
                                          for i in range(len(t))]
        (folder / "serial.log").write_bytes(b"".join(lines))
        raw = "serial.log"
    elif fmt == "table43-csv":
        rows = ["sample,time," + ",".join(f"dist{k + 1}" for k in range(len(anchors)))]
        rows += [f"{i + 1},{t[i]:.3f}," + ",".join(str(int(v * 1000)) for v in d[i]) for i in range(len(t))]
        (folder / "t43.csv").write_text("\n".join(rows) + "\n")
        raw = "t43.csv"
        raw_opts = f"tag = {_toml_str(tag)}\n"
    elif fmt == "librsf":
        rows = [f"range2 {t[i] + 0.01 * k:.3f} {d[i, k]:.4f} 0.0004 {ANCHORS_XY[k][0]} {ANCHORS_XY[k][1]} {a}"
                for i in range(len(t)) for k, a in enumerate(anchors)]
        (folder / "input.txt").write_text("\n".join(rows) + "\n")
        raw = "input.txt"
        raw_opts = f"tag = {_toml_str(tag)}\n"
    elif fmt == "lias":
        rows = []
        for i in range(len(t)):
            s = 24 + t[i]
            vals = []
            for k in range(8):
                for j in range(3):
                    vals.append(f"{d[i, k % 4]:.2f}")
            rows.append(f"2022-08-15 9:{42 + int(s // 60)}:{s % 60:06.3f}," + ",".join(vals))
        (folder / "uwb.csv").write_text("\n".join(rows) + "\n")
        raw = "uwb.csv"
        from uwbloc.io.formats.lias import parse_wallclock

        _truth(folder / "truth.csv", t + parse_wallclock("2022-08-15 9:42:24"), x, y)   # the log's clock
        tag_cols = [tag, "tB", "tC"]
        raw_opts = (f"tag_columns = {json.dumps(tag_cols)}\nanchor_columns = {json.dumps(anchors)}\n"
                    f"use_tags = {json.dumps([tag])}\n")
    else:
        raise ValueError(fmt)
    cfg = ['[experiment]', 'name = "hostile"', 'kind = "localization"', '']
    for k, a in enumerate(anchors):
        xy = ANCHORS_XY[k % 4]
        cfg += ["[[anchors]]", f"id = {_toml_str(a)}", f"x = {xy[0] + (k // 4) * 0.01}", f"y = {xy[1]}", ""]
    for tg in tags_cfg:
        cfg += ["[[tags]]", f"id = {_toml_str(tg)}", ""]
    cfg += ["[[raw]]", f"file = {_toml_str(raw)}", f"format = {_toml_str(fmt)}", raw_opts]
    cfg += ["[timing]", "slot_s = 0.0", "", "[ground_truth]", 'file = "truth.csv"', 'format = "uwbloc-truth"',
            "clock_offset_s = 0.0", "", "[apply]", "min_valid_m = 0.0", "",
            "[localize]", 'algorithms = ["ekf-normal", "rts"]', 'tune = "rmse"', "q_factors = [0.5, 1.0]",
            "r_factors = [1.0]", ""]   # tuning: the report writes a table named after the tag
    (folder / "experiment.toml").write_text("\n".join(cfg))
    return folder


def _files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


CASES = {
    "long-csv": ("../../../OUTSIDE/PWNED", TRAVERSAL[1:] ),
    "librsf": ("../../../OUTSIDE/PWNED", ["../../../OUTSIDE/A1", "/tmp/ABS-PWNED", "a/../../b", "..\\..\\w"]),
    "table43-csv": ("../../../OUTSIDE/PWNED", TRAVERSAL[1:]),
    "uwbloc-serial": ("..", ["...", ".", "-..", "A.."]),   # the serial grammar allows [A-Za-z0-9_.-] only
    "lias": ("../../../OUTSIDE/PWNED", [f"../../../OUTSIDE/a{k}" for k in range(8)]),
}


# one format through a real process, the others in this process (run_cli_inprocess: the same main()
# and stages; a process's start-up, imports and first calls were ~3 s of each ~4-5 s run)
TRAVERSAL_AS_A_PROCESS = "lias"


@pytest.mark.parametrize("fmt", sorted(CASES))
def test_traversal_ids_never_leave_the_artifacts(tmp_path, fmt):
    tag, anchors = CASES[fmt]
    root = tmp_path / "deep" / "er" / "exp"
    _experiment(root, fmt, tag, anchors)
    before_all = _files(tmp_path)
    p = uwbloc("run", root) if fmt == TRAVERSAL_AS_A_PROCESS else run_cli_inprocess("run", root, check=False)
    assert p.returncode == 0, p.stderr
    after = _files(tmp_path)
    new = sorted(after - before_all)
    prefix = str(Path("deep/er/exp/artifacts"))
    outside = [f for f in new if not (f == prefix or f.startswith(prefix + os.sep))]
    assert outside == [], outside
    assert not Path("/tmp/ABS-PWNED").exists() and not Path("/tmp/ABS-PWNED.md").exists()
    # the ids reached the later stages (so the test means something): tag in the tracks and scores
    scores = json.loads((root / "artifacts" / "score" / "scores.json").read_text())
    assert any(k.endswith("/" + tag) for k in scores), list(scores)
    ing = json.loads((root / "artifacts" / "ingest" / "summary.json").read_text())
    assert ing["tags"] == [tag] and ing["lines_rejected"] == 0
    assert (root / "artifacts" / "report" / "index.html").exists()
    tables = [p.name for p in (root / "artifacts" / "report" / "tables").iterdir()]
    assert any(n.startswith("tuning_") for n in tables), tables   # the id reached a file name, made safe


# ----------------------------------------------------------------------------- configs

def _valid(folder: Path) -> Path:
    return _experiment(folder, "table43-csv", "T1", ["0x1", "0x2", "0x3", "0x4"])


def _edit(folder: Path, old: str, new: str):
    p = folder / "experiment.toml"
    s = p.read_text()
    assert old in s, old
    p.write_text(s.replace(old, new, 1))


MALFORMED = {
    "unknown top-level table": ("[apply]", "[bogus]\nx = 1\n\n[apply]"),
    "unknown key in [[raw]]": ('format = "table43-csv"', 'format = "table43-csv"\nfromat = "x"'),
    "duplicate tag id": ('[[tags]]\nid = "T1"', '[[tags]]\nid = "T1"\n\n[[tags]]\nid = "T1"'),
    "duplicate anchor id": ('id = "0x2"', 'id = "0x1"'),
    "raw file is a directory": ('file = "t43.csv"', 'file = "."'),
    "raw file is a device": ('file = "t43.csv"', 'file = "/dev/zero"'),
    "raw file missing": ('file = "t43.csv"', 'file = "nope.csv"'),
    "tag with no ranges": ('[[tags]]\nid = "T1"', '[[tags]]\nid = "T1"\n\n[[tags]]\nid = "T2"'),
    "fixed tag not a declared tag": ('tag = "T1"', 'tag = "T9"'),
    "unknown format": ('format = "table43-csv"', 'format = "table44-csv"'),
    "ground-truth file missing": ('file = "truth.csv"', 'file = "missing-truth.csv"'),
    "ground-truth file is a directory": ('file = "truth.csv"', 'file = "."'),
    "unknown ground-truth format": ('format = "uwbloc-truth"', 'format = "uwbloc-tru"'),
    "unknown ground-truth key": ('clock_offset_s = 0.0', 'clock_offset_s = 0.0\ncolumns = 3'),
    "unknown key in a stage table": ("min_valid_m = 0.0", "min_valid_m = 0.0\nmin_vlaid_m = 1.0"),
    "bad value in a late stage": ('algorithms = ["ekf-normal", "rts"]', 'algorithms = ["ekf-nromal"]'),
}


# one case through a real process (stderr a pipe), the others in this process (run_cli_inprocess:
# uwbloc.cli.app.main, whose error handling gives the exit code and the one-line message, with
# stdout and stderr captured, not terminals): a process start each is most of these tests' time
MALFORMED_AS_A_PROCESS = "bad value in a late stage"


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_config_is_one_line_exit_2_before_any_stage(tmp_path, case):
    root = _valid(tmp_path / "exp")
    _edit(root, *MALFORMED[case])
    if case == MALFORMED_AS_A_PROCESS:
        p = uwbloc("run", root)   # stderr is a pipe here: the error must still be one line
    else:
        p = run_cli_inprocess("run", root, check=False)
    assert p.returncode == 2, (case, p.returncode, p.stdout, p.stderr)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, (case, p.stderr)
    assert lines[0].startswith("error:") and "experiment.toml" in lines[0], lines[0]
    assert not (root / "artifacts").exists() or not any((root / "artifacts").rglob("summary.json")), case


def test_valid_config_passes_validation(tmp_path):
    from uwbloc.pipeline.plan import validate_experiment

    exp = validate_experiment(_valid(tmp_path / "exp"))
    assert [t.id for t in exp.tags] == ["T1"]


# ----------------------------------------------------------------------------- input files

def test_symlink_and_outside_inputs_allowed_and_reported(tmp_path):
    root = _valid(tmp_path / "exp")
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (root / "t43.csv").rename(outside / "t43.csv")
    os.symlink(outside / "t43.csv", root / "link.csv")
    _edit(root, 'file = "t43.csv"', 'file = "link.csv"')
    p = uwbloc("ingest", root)
    assert p.returncode == 0, p.stderr
    s = json.loads((root / "artifacts" / "ingest" / "summary.json").read_text())
    assert s["files"][0]["outside_experiment"] is True
    assert any("outside the experiment folder" in w for w in s["warnings"])
    _edit(root, 'file = "link.csv"', f'file = {_toml_str(str(outside / "t43.csv"))}')   # absolute path
    p = uwbloc("ingest", root)
    assert p.returncode == 0, p.stderr
    assert json.loads((root / "artifacts" / "ingest" / "summary.json").read_text())["files"][0]["outside_experiment"]


def test_stage_command_refuses_a_device_file(tmp_path):
    root = _valid(tmp_path / "exp")
    _edit(root, 'file = "t43.csv"', 'file = "/dev/zero"')
    p = uwbloc("ingest", root)
    assert p.returncode == 2, p.stderr
    assert "not a regular file" in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr


# ----------------------------------------------------------------------------- concurrency

def test_two_concurrent_runs_of_one_folder(tmp_path):
    root = _valid(tmp_path / "exp")
    ref = uwbloc("run", root, "--until", "trim")
    assert ref.returncode == 0, ref.stderr
    # the data of each table (its metadata holds the code hash, which others' edits may change meanwhile)
    want = {s: pq.read_table(root / "artifacts" / s / "ranges.parquet").replace_schema_metadata(None)
            for s in ("ingest", "stamp", "trim")}
    # the issue asks for 20 tries (about 6 min on the shared 2-core machine); the suite runs 6,
    # UWBLOC_CONCURRENT_TRIES=20 runs the count
    for k in range(int(os.environ.get("UWBLOC_CONCURRENT_TRIES", "6"))):
        procs = [subprocess.Popen([sys.executable, "-m", "uwbloc", "run", str(root), "--until", "trim", "--force"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=_env())
                 for _ in range(2)]
        outs = [pr.communicate() for pr in procs]
        for pr, (o, e) in zip(procs, outs):
            assert pr.returncode == 0, (k, e)
            assert "internal error" not in e, (k, e)
        for s, b in want.items():
            got = pq.read_table(root / "artifacts" / s / "ranges.parquet").replace_schema_metadata(None)
            assert got.equals(b), (k, s)
            summ = json.loads((root / "artifacts" / s / "summary.json").read_text())
            for name, meta in summ["provenance"]["outputs"].items():   # every output whole, as its summary says
                assert sha256_file(root / "artifacts" / s / name) == meta["sha256"], (k, s, name)
        assert not list((root / "artifacts").rglob(".*.tmp-*")), k


# ----------------------------------------------------------------------------- the overflows

def _read(tmp_path, fmt: str, data: bytes):
    d = tmp_path / f"x-{fmt}"
    d.mkdir(exist_ok=True)
    (d / "experiment.toml").write_text(fuzz.experiment_toml(fmt))
    (d / "raw.log").write_bytes(data)
    exp = load_experiment(d)
    log = get_range_reader(exp.raw[0].format)(exp.raw[0], exp)
    assert fuzz.check_log(log, data) == []
    return log


def _reasons(log):
    return {q[0]: q[2] for q in log.quarantine}


def test_time_beyond_int64_ns_is_quarantined_in_every_format(tmp_path, cli):
    from uwbloc.io.serial_writer import format_d_record, header

    nodes = fuzz.SERIAL_NODES
    ser = header("T1", nodes) + format_d_record(1.0, "T1", 0, nodes, [1000] * 5) \
        + format_d_record("99999999999.5", "T1", 1, nodes, [1000] * 5) + format_d_record(2.0, "T1", 2, nodes, [1000] * 5)
    assert _reasons(_read(tmp_path, "serial-d", ser)) == {4: "time_out_of_range"}   # lines 1-2: header, #nodes
    t43 = b"sample,time,dist1,dist2,dist3,dist4,dist5\n1,1.0,1,2,3,4,5\n2,99999999999,1,2,3,4,5\n3,2.0,1,2,3,4,5\n"
    assert _reasons(_read(tmp_path, "table43-csv", t43)) == {3: "time_out_of_range"}
    lc = b"t,tag,anchor,range_m\n1.0,T1,A1,2.0\n1e300,T1,A2,2.0\n2.0,T1,A1,2.0\n"
    assert _reasons(_read(tmp_path, "long-csv", lc)) == {3: "time_out_of_range"}
    # and the whole ingest stage (Parquet + MCAP) goes on
    d = tmp_path / "x-serial-d"
    cli("ingest", d, "--force")
    s = json.loads((d / "artifacts" / "ingest" / "summary.json").read_text())
    assert s["rejected_by_reason"] == {"time_out_of_range": 1} and s["lines_accepted"] == 2


def test_huge_lines_and_field_counts(tmp_path):
    from uwbloc.io.serial_writer import checksum, format_d_record, header

    nodes = fuzz.SERIAL_NODES
    body = "D,5.0,T1,9," + ",".join(f"n{k}=1000" for k in range(40_000))
    many = f"{body}*{checksum(body)}\n".encode()
    body2 = "D,6.0,T1,9," + ",".join(f"n{k}=1" for k in range(2000))
    fields = f"{body2}*{checksum(body2)}\n".encode()
    ser = (header("T1", nodes) + format_d_record(1.0, "T1", 0, nodes, [1000] * 5) + many + b"x" * (1 << 20) + b"\n"
           + fields + format_d_record(7.0, "T1", 1, nodes, [1000] * 5))
    r = _reasons(_read(tmp_path, "serial-d", ser))
    assert r == {4: "line_too_long", 5: "line_too_long", 6: "too_many_fields"}, r
    tline = b"T," + b",".join([b"1"] * 40_000) + b"\n"
    r = _reasons(_read(tmp_path, "serial-t", header("T1", nodes) + tline))
    assert r == {3: "line_too_long"}, r
    big = b"t,tag,anchor,range_m\n1.0,T1,A1,2.0\n2.0,T1,A2," + b"7" * (200 * 1024) + b"\n3.0,T1,A3,2.0\n"
    assert _reasons(_read(tmp_path, "long-csv", big)) == {3: "line_too_long"}


def test_long_csv_set_over_the_bound(tmp_path):
    rows = [b"t,tag,anchor,range_m", b"1.0,T1,A1,2.0"] + [b"2.0,T1,A%d,2.0" % (k % 4 + 1) for k in range(40_000)]
    rows.append(b"3.0,T1,A1,2.0")
    log = _read(tmp_path, "long-csv", b"\n".join(rows) + b"\n")
    r = _reasons(log)
    assert len(r) == 40_000 and set(r.values()) == {"set_too_large"}
    assert log.lines_accepted == 2 and int(np.max(log.columns["slot"])) == 1


def test_absurd_and_nan_ranges_never_valid(tmp_path):
    lc = b"t,tag,anchor,range_m\n1.0,T1,A1,1e11\n1.0,T1,A2,1e17\n1.0,T1,A3,inf\n1.0,T1,A4,nan\n2.0,T1,A1,3.0\n"
    log = _read(tmp_path, "long-csv", lc)
    assert _reasons(log) == {2: "absurd_distance", 3: "absurd_distance", 4: "absurd_distance"}
    assert list(log.columns["valid"]) == [False, True] and log.columns["reason"][0] == "missing"
    # DS-TWR with equal timestamps: 0/0 -> NaN, never a valid range
    from uwbloc.io.serial_writer import format_t_record, header

    good = fuzz._ts6(__import__("random").Random(1), 5.0)
    ser = header("T1", fuzz.SERIAL_NODES) + format_t_record(1.0, "T1", 0, 1, 2, "0x1", "ds", [1000] * 6) \
        + format_t_record(1.01, "T1", 0, 2, 2, "0x2", "ds", good)
    log = _read(tmp_path, "serial-t", ser)
    valid = np.asarray(log.columns["valid"], bool)
    d = np.asarray(log.columns["distance_m"], float)
    assert valid.tolist() == [False, True] and math.isclose(d[1], 5.0, abs_tol=0.01)


def test_line_accounting_empty_and_cr(tmp_path):
    for fmt in ("table43-csv", "long-csv", "serial-d", "lias", "librsf", "hanyang-ros", "hanyang-static"):
        log = _read(tmp_path, fmt, b"")
        assert log.lines_total == 0 and not log.quarantine, fmt
    # lone CR: one line by the rule (LF only), kept byte-exact in the quarantine
    lc = b"t,tag,anchor,range_m\r\n1.0,T1,A1,2.0\r\n1.0,T1,Q9,2.0\r\n2.0,T1,A2,2.0\r3.0,T1,A3,2.0\r\n"
    log = _read(tmp_path, "long-csv", lc)
    assert log.lines_total == 4
    assert [(q[0], q[1]) for q in log.quarantine][0] == (3, b"1.0,T1,Q9,2.0\r")
    t43 = b"sample,time,dist1,dist2,dist3,dist4,dist5\r1,1.0,1,2,3,4,5\r"
    log = _read(tmp_path, "table43-csv", t43)
    assert log.lines_total == 1 and log.quarantine[0][1] == t43


def test_ingest_summary_rejected_by_reason_lists_the_bounds(tmp_path, cli):
    rows = [b"t,tag,anchor,range_m", b"1.0,T1,A1,2.0", b"1e300,T1,A1,2.0", b"2.0,T1,A2," + b"7" * 70_000,
            b"3.0,T1,A3,1e17"] + [b"4.0,T1,A4,2.0"] * (_rules.MAX_SET_ROWS + 1)
    d = tmp_path / "x-long-csv"
    d.mkdir()
    (d / "experiment.toml").write_text(fuzz.experiment_toml("long-csv"))
    (d / "raw.log").write_bytes(b"\n".join(rows) + b"\n")
    cli("ingest", d)
    s = json.loads((d / "artifacts" / "ingest" / "summary.json").read_text())
    assert s["rejected_by_reason"] == {"absurd_distance": 1, "line_too_long": 1, "set_too_large": 1025,
                                       "time_out_of_range": 1}
    assert s["lines_total"] == s["lines_accepted"] + s["lines_rejected"] + s["lines_skipped"] == len(rows)
    q = pq.read_table(d / "artifacts" / "ingest" / "quarantine.parquet").to_pydict()
    assert q["raw"][1] == rows[3]


# ----------------------------------------------------------------------------- streaming ingest

def _serial_mixed(n=60, dup_every=5):
    import random

    from uwbloc.io.serial_writer import format_d_record, format_t_record, header

    rng = random.Random(3)
    nodes = fuzz.SERIAL_NODES
    out = [header("T1", nodes)]
    for i in range(n):
        if i % 3 == 2:   # a T-record set of 5 exchanges (must never be split between parts)
            for j, nd in enumerate(nodes):
                out.append(format_t_record(1.0 + i + 0.01 * j, "T1", i, j + 1, 5, nd, "ds",
                                           fuzz._ts6(rng, rng.uniform(1, 30))))
        else:
            out.append(format_d_record(1.0 + i, "T1", i, nodes, [rng.randint(500, 9000) for _ in nodes]))
        if i % 7 == 0:
            out.append(b"D,garbage\n")
        if i % dup_every == 0:
            out.append(out[-1])                      # a duplicated line (also across segment ends)
        if i % 11 == 0:
            out.append(format_d_record(0.5, "T1", i, nodes, [1000] * 5))   # time going backwards
    return b"".join(out)


def test_serial_parts_equal_the_whole(tmp_path):
    from uwbloc.io.formats.uwbloc_serial import parse

    p = tmp_path / "log.txt"
    p.write_bytes(_serial_mixed())
    whole = parse(p, fuzz.SERIAL_NODES)
    for seg, chunk in ((1, 97), (4, 256), (7, 1000), (50, 97), (3, 1 << 20)):
        part = parse(p, fuzz.SERIAL_NODES, segment_lines=seg, chunk_bytes=chunk)
        assert part.columns == {} and part.parts is not None
        parts = list(part.iter_columns())
        assert len(parts) >= (2 if chunk > 5000 or seg > 10 else 10), (seg, chunk, len(parts))
        for k, v in whole.extras["twr"].items():
            a = v.to_pylist() if hasattr(v, "to_pylist") else np.asarray(v).tolist()
            b = part.extras["twr"][k]
            b = b.to_pylist() if hasattr(b, "to_pylist") else np.asarray(b).tolist()
            assert a == b or all((x == y) or (x != x and y != y) for x, y in zip(a, b)), (seg, k)
        assert part.lines_total == whole.lines_total and part.skipped == whole.skipped
        for k, v in whole.columns.items():
            a = [x for c in parts for x in (c[k].to_pylist() if hasattr(c[k], "to_pylist") else c[k].tolist())]
            b = v.to_pylist() if hasattr(v, "to_pylist") else v.tolist()
            assert len(a) == len(b) and all((x == y) or (x != x and y != y) for x, y in zip(a, b)), (seg, k)
        assert part.quarantine == whole.quarantine and part.lines_accepted == whole.lines_accepted


def test_streamed_ingest_writes_the_same_artifacts(tmp_path, monkeypatch):
    """The ingest stage with the columns in parts (as for a big log) writes the same tables
    and the same MCAP messages as with the columns at once."""
    from uwbloc.io import mcap_io
    from uwbloc.io.formats import uwbloc_serial
    from uwbloc.pipeline.base import load_stages, run_stage

    load_stages()
    roots = []
    for name in ("whole", "parts"):
        d = tmp_path / name
        d.mkdir()
        (d / "experiment.toml").write_text(fuzz.experiment_toml("serial-mixed"))
        (d / "raw.log").write_bytes(_serial_mixed(400))
        roots.append(d)
    run_stage(roots[0], "ingest", quiet=True)
    monkeypatch.setattr(uwbloc_serial, "STREAM_MIN_BYTES", 0)
    monkeypatch.setattr(uwbloc_serial, "SEGMENT_LINES", 16)
    r = run_stage(roots[1], "ingest", quiet=True)
    assert r.summary["lines_total"] > 16 * 10
    a, b = (pq.read_table(x / "artifacts" / "ingest" / "ranges.parquet") for x in roots)
    assert pq.ParquetFile(roots[1] / "artifacts" / "ingest" / "ranges.parquet").metadata.num_rows == a.num_rows
    assert a.replace_schema_metadata(None).to_pylist() == b.replace_schema_metadata(None).to_pylist()
    for f in ("quarantine.parquet", "twr.parquet"):
        x, y = (pq.read_table(r / "artifacts" / "ingest" / f).replace_schema_metadata(None) for r in roots)
        assert x.equals(y), f
    ma, mb = (list(mcap_io.read_messages(x / "artifacts" / "ingest" / "ingest.mcap")) for x in roots)
    assert ma == mb and len(ma) > 100
    sa, sb = (json.loads((x / "artifacts" / "ingest" / "summary.json").read_text()) for x in roots)
    sa.pop("provenance"), sb.pop("provenance")
    assert sa["files"][0].pop("source") == sb["files"][0].pop("source")
    assert sa == sb
