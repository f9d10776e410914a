"""``uwbloc import csv``: experiment options (tag height, lever arm, score windows, anchor z)
and the mapping checked against the files at import (issue 14)."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from conftest import run_cli, run_cli_inprocess

ANCHORS = {"A1": (0.0, 0.0), "A2": (15.0, 0.0), "A3": (15.0, 10.0), "A4": (0.0, 10.0)}
ANCHOR_Z = 2.5
TAG_H = 0.8


def _path(t):
    return np.c_[7.5 + 5 * np.cos(0.15 * t), 5 + 3.5 * np.sin(0.25 * t)]


def write_recording(d: Path, seed: int = 3) -> None:
    """Ranges in mm, one row per range, stamped per range (ms); anchors in m without z;
    truth in m at 20 Hz without z (tag at TAG_H, anchors at ANCHOR_Z: 3D ranges)."""
    rng = np.random.default_rng(seed)
    d.mkdir(parents=True, exist_ok=True)
    rows = ["t_ms,round,tag,anchor,d_mm"]
    for k, t0 in enumerate(np.arange(2.0, 80.0, 0.25)):
        for j, (a, (x, y)) in enumerate(ANCHORS.items()):
            t = t0 + 0.01 * j
            p = _path(np.array([t]))[0]
            dist = np.sqrt((p[0] - x) ** 2 + (p[1] - y) ** 2 + (TAG_H - ANCHOR_Z) ** 2) + rng.normal(0, 0.04)
            rows.append(f"{t * 1000:.0f},{k},robot,{a},{dist * 1000:.0f}")
    (d / "ranges.csv").write_text("\n".join(rows) + "\n")
    (d / "anchors.csv").write_text("id,x,y\n" + "".join(f"{a},{x},{y}\n" for a, (x, y) in ANCHORS.items()))
    tt = np.arange(0.0, 85.0, 0.05)
    p = _path(tt)
    (d / "truth.csv").write_text("time,px,py\n" + "".join(f"{t:.3f},{x:.5f},{y:.5f}\n" for t, (x, y) in zip(tt, p)))


BASE = ["--set", "time=t_ms", "--set", "time_unit=ms", "--set", "tag=tag", "--set", "anchor=anchor",
        "--set", "range=d_mm", "--set", "range_unit=mm", "--set", "set_column=round", "--set", "anchors=anchors.csv",
        "--set", "truth=truth.csv", "--set", "truth_time=time", "--set", "truth_x=px", "--set", "truth_y=py"]


@pytest.fixture(scope="module")
def rec(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("csvopt") / "rec"
    write_recording(d)
    return d


@pytest.fixture(scope="module")
def imported(rec, tmp_path_factory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("csvopt-out") / "exp"
    p = run_cli("import", "csv", rec / "ranges.csv", out, *BASE, "--set", f"anchor_height={ANCHOR_Z}",
                "--set", f"tag_height={TAG_H}", "--set", "lever_arm=[0.0, 0.0, 0.0]",
                "--set", "windows=[[10.0, 40.0], [40.0, 70.0]]")
    cfg = out / "experiment.toml"
    cfg.write_text(cfg.read_text() + '\n[localize]\nalgorithms = ["ekf-normal", "rts"]\n')
    run_cli("run", out, "--until", "score", "-q")
    return out, p.stderr


def test_options_reach_the_config(imported):
    out, stderr = imported
    cfg = tomllib.loads((out / "experiment.toml").read_text())
    assert [a["z"] for a in cfg["anchors"]] == [ANCHOR_Z] * 4
    assert cfg["tags"] == [{"id": "robot", "lever_arm": [0.0, 0.0, 0.0], "height": TAG_H}]
    assert cfg["score"]["windows"] == [[10.0, 40.0], [40.0, 70.0]]
    assert cfg["ground_truth"]["z"] == TAG_H  # no truth z column: the tag height is the truth's z
    assert "warning" not in stderr


def test_residuals_use_the_tag_height_and_windows_are_scored(imported):
    out, _ = imported
    sc = json.loads((out / "artifacts" / "score" / "summary.json").read_text())
    res = sc["range_residuals"]
    assert len(res) == 4
    for link, r in res.items():
        # 3D true distance (truth z = 0.8 m, anchor z = 2.5 m): unbiased; with z = 0 the bias would
        # be ~ +0.1 m at 10 m (sqrt(d^2 + 1.7^2) - sqrt(d^2 + 2.5^2))
        assert abs(r["median_m"]) < 0.01, (link, r)
    win = json.loads((out / "artifacts" / "score" / "windows.json").read_text())
    assert [w["t0"] for w in win["rts/robot"]] == [10.0, 40.0]
    assert all(40 < w["n"] < 130 for w in win["rts/robot"])
    scores = json.loads((out / "artifacts" / "score" / "scores.json").read_text())
    assert scores["rts/robot"]["rmse_m"] < 0.06


def test_warning_when_no_height_is_known(rec, tmp_path):
    p = run_cli("import", "csv", rec / "ranges.csv", tmp_path / "e", *BASE, "--set", f"anchor_height={ANCHOR_Z}")
    err = " ".join(p.stderr.split())
    assert "warning" in err and "truth at z = 0" in err and "tag_height" in err
    assert "z" not in tomllib.loads((tmp_path / "e" / "experiment.toml").read_text())["ground_truth"]


def _fails(rec: Path, out: Path, *extra: str, process: bool = False) -> str:
    """The import with ``extra`` options fails before writing anything: its one-line message.
    In this process (run_cli_inprocess: the same main(), exit code and message) unless ``process``."""
    args = list(BASE)
    for kv in extra:  # replace a BASE option or add one
        k = kv.split("=", 1)[0]
        idx = [i for i in range(1, len(args), 2) if args[i].split("=", 1)[0] == k]
        if idx:
            args[idx[0]] = kv
        else:
            args += ["--set", kv]
    p = (run_cli if process else run_cli_inprocess)("import", "csv", rec / "ranges.csv", out, *args, check=False)
    assert p.returncode == 2, p.stdout + p.stderr
    assert not out.exists()  # nothing written
    return " ".join(p.stderr.split())


def test_mapping_checked_at_import(rec, tmp_path):
    # the first through a real process, the others in this process
    assert "'pz'" in _fails(rec, tmp_path / "a", "truth_z=pz", process=True) and "time" in _fails(rec, tmp_path / "a2", "truth_z=pz")
    assert "'dist'" in _fails(rec, tmp_path / "b", "range=dist") and "d_mm" in _fails(rec, tmp_path / "b2", "range=dist")
    e = _fails(rec, tmp_path / "c", "range_unit=m")
    assert "median range is" in e and "check range_unit" in e
    e = _fails(rec, tmp_path / "d", "truth_time_unit=ms")
    assert "does not overlap the ranges" in e
    for i, unit in enumerate(("cm", "mm")):  # anchors given in m, declared smaller: the truth is far off
        e = _fails(rec, tmp_path / f"f{i}", f"anchor_unit={unit}")
        assert "the truth lies a median" in e and f"anchor_unit ('{unit}')" in e
    e = _fails(rec, tmp_path / "h", "tag_heights={ other = 0.5 }")
    assert "tag 'other' is not in the log" in e
    e = _fails(rec, tmp_path / "i", "windows=[[5.0, 1.0]]")
    assert "t0 < t1" in e


def test_set_tolerance_groups_individually_stamped_rows(rec, tmp_path):
    """Without a set column, rows stamped 10 ms apart form one set per polling round with
    set_tolerance_s = 0.05; without it, every row is its own set (its time differs)."""
    import pyarrow.parquet as pq

    pairs = [BASE[k + 1] for k in range(0, len(BASE), 2) if BASE[k + 1] != "set_column=round"]
    args = [x for kv in pairs for x in ("--set", kv)]
    assert len(args) == len(BASE) - 2
    for tol, expect_max in (("0.05", 4), (None, 1)):
        out = tmp_path / f"e{tol}"
        cli = run_cli if tol else run_cli_inprocess   # the second import and ingest in this process
        cli("import", "csv", rec / "ranges.csv", out, *args, *(["--set", f"set_tolerance_s={tol}"] if tol else []))
        cli("ingest", out, "-q")
        r = pq.read_table(out / "artifacts" / "ingest" / "ranges.parquet")
        sizes = np.bincount(np.asarray(r.column("set_index").to_pylist()))
        n_rows = sum(1 for _ in (rec / "ranges.csv").open()) - 1
        assert r.num_rows == n_rows
        assert sizes.max() == expect_max
        if tol:
            assert len(sizes) == n_rows // 4  # one set per round of 4 anchors


def _path_b(t):
    return np.c_[7.5 - 4 * np.sin(0.2 * t), 5 + 3 * np.cos(0.1 * t)]


def test_per_tag_truth_imports_as_one_experiment_and_scores_every_tag(tmp_path):
    """A two-tag log with one truth file per tag (``truth=truth/{tag}.csv``): one experiment,
    each tag scored against its own path (against the other tag's path the error would be
    metres); a tag without its file is an error at import, naming the tag."""
    rng = np.random.default_rng(11)
    d = tmp_path / "rec"
    (d / "truth").mkdir(parents=True)
    paths = {"robot": _path, "cart": _path_b}
    rows = ["t_ms,round,tag,anchor,d_mm"]
    for k, t0 in enumerate(np.arange(2.0, 60.0, 0.25)):
        for tag, f in paths.items():
            for j, (a, (x, y)) in enumerate(ANCHORS.items()):
                p = f(np.array([t0]))[0]
                dist = np.hypot(p[0] - x, p[1] - y) + rng.normal(0, 0.03)
                rows.append(f"{t0 * 1000:.0f},{k},{tag},{a},{dist * 1000:.0f}")
    (d / "ranges.csv").write_text("\n".join(rows) + "\n")
    (d / "anchors.csv").write_text("id,x,y\n" + "".join(f"{a},{x},{y}\n" for a, (x, y) in ANCHORS.items()))
    tt = np.arange(0.0, 65.0, 0.05)
    for tag, f in paths.items():
        p = f(tt)
        (d / "truth" / f"{tag}.csv").write_text("time,px,py\n" + "".join(f"{t:.3f},{x:.5f},{y:.5f}\n"
                                                                          for t, (x, y) in zip(tt, p)))
    args = [("truth=truth/{tag}.csv" if a == "truth=truth.csv" else a) for a in BASE]
    out = tmp_path / "exp"
    run_cli("import", "csv", d / "ranges.csv", out, *args)
    cfg = tomllib.loads((out / "experiment.toml").read_text())
    assert cfg["ground_truth"]["file"].endswith("truth/{tag}.csv")
    (out / "experiment.toml").write_text((out / "experiment.toml").read_text()
                                         + '\n[localize]\nalgorithms = ["ekf-separated", "rts"]\n')
    run_cli("run", out, "--until", "score", "-q")
    res = json.loads((out / "artifacts" / "score" / "summary.json").read_text())
    assert sorted(res["rmse_m"]) == ["ekf-separated/cart", "ekf-separated/robot", "rts/cart", "rts/robot"]
    assert all(v < 0.1 for v in res["rmse_m"].values()), res["rmse_m"]
    assert sorted(res["truth_per_tag"]) == ["cart", "robot"] and res["unscored_tags"] == []
    (d / "truth" / "cart.csv").unlink()
    msg = _fails(d, tmp_path / "exp2", "truth=truth/{tag}.csv")
    assert "cart" in msg and "no file for tag" in msg


def test_score_takes_the_tag_height_when_the_truth_has_no_z(imported, tmp_path):
    """The score stage itself: a truth without z (the import's `z = 0.8` removed) and the tag's
    configured height: the residuals are still unbiased (3D with the tag height); with the
    height removed too, the score stage warns that the tag is taken at z = 0."""
    import shutil

    out, _ = imported
    exp = tmp_path / "exp"
    shutil.copytree(out, exp, ignore=shutil.ignore_patterns("score"))
    cfg = exp / "experiment.toml"
    text = cfg.read_text()
    assert f"z = {TAG_H}\n" in text and f"height = {TAG_H}\n" in text
    text = text.replace(f"z = {TAG_H}\n", "", 1)
    # the experiment refers to its files relative to its folder: point at the original ones
    text = text.replace('file = "../../', f'file = "{out.parent.parent.as_posix()}/')
    cfg.write_text(text)
    run_cli("score", exp, "-q", "--force")
    res = json.loads((exp / "artifacts" / "score" / "summary.json").read_text())
    for link, r in res["range_residuals"].items():
        assert abs(r["median_m"]) < 0.01, (link, r)
    assert not any("z = 0" in w for w in res.get("warnings", []))
    cfg.write_text(text.replace(f"height = {TAG_H}\n", "", 1))
    run_cli_inprocess("score", exp, "-q", "--force")   # the second score in this process
    res = json.loads((exp / "artifacts" / "score" / "summary.json").read_text())
    assert any("tag at z = 0" in w and "robot" in w for w in res.get("warnings", [])), res
    # the bias z = 0 gives: measured sqrt(d^2 + 1.7^2) against "true" sqrt(d^2 + 2.5^2)
    assert all(r["median_m"] < -0.05 for r in res["range_residuals"].values()), res["range_residuals"]
