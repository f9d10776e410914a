"""The simulated building-day (``uwbloc simulate-building``, issue 13): determinism, the
serial format as the writer and the reader know it, the motion and range model, rotation,
and a killed generation leaving no experiment."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from uwbloc.core import building_sim as bs
from uwbloc.io.building_experiment import BuildingOptions, format_block_lines, format_truth_rows, write_building
from uwbloc.io.formats import Truth
from uwbloc.io.formats.uwbloc_truth import format_truth_csv, read_truth_csv
from uwbloc.io.serial_writer import format_d_record


def _files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_same_arguments_same_bytes_and_the_seed_matters(tmp_path, cli):
    args = ["--tags", "3", "--hours", "0.04", "--rotate-minutes", "1", "-q"]
    cli("simulate-building", tmp_path / "a" / "day", "--seed", "5", *args)
    cli("simulate-building", tmp_path / "b" / "day", "--seed", "5", *args)
    cli("simulate-building", tmp_path / "c" / "day", "--seed", "6", *args)
    a, b, c = (_files(tmp_path / x / "day") for x in "abc")
    assert a == b
    assert a.keys() == c.keys() and a["raw/uwb-20260105T0000.log"] != c["raw/uwb-20260105T0000.log"]
    # rotated like a capture: one file per minute (2.4 min -> 3 files), each with its own header
    raws = sorted(k for k in a if k.startswith("raw/"))
    assert raws == ["raw/uwb-20260105T0000.log", "raw/uwb-20260105T0001.log", "raw/uwb-20260105T0002.log"]
    for k in raws:
        assert a[k].startswith(b"#uwbloc-serial v1\n#nodes=0x1,")
    cfg = tomllib.loads(a["experiment.toml"].decode())
    assert [r["file"] for r in cfg["raw"]] == raws
    assert cfg["simulation"]["sets"] == 3 * 10 * 144
    # the preamble's command regenerates the folder: its arguments are the ones given
    assert cfg["simulation"]["args"] == ["--seed", "5", "--tags", "3", "--hours", "0.04", "--rotate-minutes", "1"]


def test_lines_are_the_serial_writers_and_truth_the_truth_writers():
    p = bs.BuildingParams(seed=3, n_tags=4, duration_s=90, n_anchors=7, poll=5, missing=0.2, bias=True)
    tags, an = bs.tag_ids(4), bs.anchor_ids(7)
    n_blocks = 0
    for b in bs.blocks(p):
        n_blocks += 1
        ref = b"".join(format_d_record(f"{t // 1000}.{t % 1000:03d}", tags[g], s, [an[i] for i in pol],
                                       [None if m < 0 else int(m) for m in mm])
                       for t, g, s, pol, mm in zip(b.t_ms, b.tag, b.seq, b.polled, b.mm))
        assert format_block_lines(b, tags, an) == ref
        assert np.all(np.diff(b.t_ms) >= 0)                        # time order across tags
        for k in range(4):
            n = len(b.truth_t_ms[k])
            z = np.zeros((n, 1))
            want = format_truth_csv(Truth(t=b.truth_t_ms[k] / 1000.0, pos=np.hstack([b.truth_pos[k], z]),
                                          vel=np.hstack([b.truth_vel[k], z])))
            assert b"t,x,y,z,vx,vy,vz\n" + format_truth_rows(b.truth_t_ms[k], b.truth_pos[k], b.truth_vel[k]) == want
    assert n_blocks == 2                                           # 90 s = one full 60 s block + a half one


def test_ingest_accounts_for_every_line_and_reads_the_simulated_values(tmp_path, cli):
    day = tmp_path / "day"
    write_building(day, BuildingOptions(seed=11, tags=4, hours=0.03, anchors=9, poll=6, rotate_minutes=1))
    cfg = tomllib.loads((day / "experiment.toml").read_text())
    cli("ingest", day, "-q")
    s = json.loads((day / "artifacts" / "ingest" / "summary.json").read_text())
    n_files = len(cfg["raw"])
    assert s["lines_rejected"] == 0 and s["lines_skipped"] == 2 * n_files
    assert s["sets"] == cfg["simulation"]["sets"] == 4 * 10 * 108
    assert s["lines_total"] == sum(cfg["simulation"]["lines_per_file"]) == s["sets"] + 2 * n_files
    assert s["ranges"] == cfg["simulation"]["ranges"] == s["sets"] * 6
    assert s["ranges_valid"] == cfg["simulation"]["ranges_obtained"]
    assert s["tags"] == bs.tag_ids(4)
    # the distances read back are the generator's, in the same order
    r = pq.read_table(day / "artifacts" / "ingest" / "ranges.parquet").to_pydict()
    p = BuildingOptions(seed=11, tags=4, hours=0.03, anchors=9, poll=6, rotate_minutes=1).params()
    mm = np.concatenate([b.mm.ravel() for b in bs.blocks(p)])
    got = np.array(r["distance_m"], float)
    ok = mm >= 0
    assert np.array_equal(np.array(r["valid"]), ok)
    assert np.allclose(got[ok], mm[ok] / 1000.0, rtol=0, atol=1e-12)


def test_motion_stays_on_the_floor_with_the_ou_statistics():
    p = bs.BuildingParams(seed=2, n_tags=40, duration_s=600, tau_s=20.0, speed_sigma_mps=0.7)
    vel, pos = [], []
    for b in bs.blocks(p):
        vel.append(b.truth_vel)
        pos.append(b.truth_pos)
    v = np.concatenate(vel, axis=1)          # (tags, sets, 2)
    x = np.concatenate(pos, axis=1)
    assert (x[..., 0] >= 0).all() and (x[..., 0] <= 60).all() and (x[..., 1] >= 0).all() and (x[..., 1] <= 30).all()
    # stationary std 0.7 m/s; lag-tau autocorrelation exp(-1) (folding flips signs: use |v| per axis
    # for the std and the unfolded speed's autocorrelation through v(t) v(t+tau) of the same sign run)
    assert abs(v.std() - 0.7) < 0.07                    # stationary std per axis (folding only flips signs)
    # per-axis autocorrelation at 2 s: exp(-2 / tau) = 0.905; pairs within 4 m of a wall are left out
    # (a bounce in between flips the sign; reaching a wall 4 m away in 2 s takes > 2 m/s)
    lag = int(2.0 * p.rate_hz)
    size = np.array([60.0, 30.0])
    away = ((x > 4.0) & (x < size - 4.0))
    keep = away[:, :-lag] & away[:, lag:]
    v0, v1 = v[:, :-lag][keep], v[:, lag:][keep]
    rho = (v0 * v1).mean() / np.sqrt((v0 * v0).mean() * (v1 * v1).mean())
    assert abs(rho - np.exp(-2.0 / p.tau_s)) < 0.03, rho
    # the path is piecewise quadratic: positions follow the velocities (trapezoid), away from walls
    dx = np.diff(x, axis=1)
    pred = 0.5 * p.dt_ms / 1000 * (v[:, 1:] + v[:, :-1])
    inside = (np.abs(dx - pred) < 1e-3).mean()
    assert inside > 0.99


def test_ranges_are_truth_plus_table54_noise(tmp_path):
    """Measured minus the true distance at the package time (the last slot is 6 ms before it:
    < 5 mm of motion) has zero mean and each anchor's Table 5.4 deviation."""
    p = bs.BuildingParams(seed=4, n_tags=30, duration_s=300, n_anchors=10, poll=10, missing=0.0, slot_s=0.006)
    an = bs.anchor_grid(p)
    res = [[] for _ in range(p.n_anchors)]
    for b in bs.blocks(p):
        # truth at each line's package time
        idx = {(int(t), int(g)) for t, g in zip(b.t_ms, b.tag)}
        assert len(idx) == len(b.t_ms)
        T, m = b.truth_t_ms.shape
        flat_t = b.truth_t_ms.ravel()
        order = np.lexsort((np.repeat(np.arange(T), m), flat_t))
        posl = b.truth_pos.reshape(T * m, 2)[order]
        d_pkg = np.linalg.norm(posl[:, None, :] - an[b.polled], axis=2)
        last = b.polled[:, -1]
        err = b.mm[:, -1] / 1000.0 - d_pkg[:, -1]
        for a in range(p.n_anchors):
            res[a].append(err[last == a])
    sig = bs.anchor_sigmas(p)
    for a in range(p.n_anchors):
        e = np.concatenate(res[a])
        if len(e) < 500:
            continue
        assert abs(e.mean()) < 0.006, (a, e.mean())
        assert abs(e.std() / sig[a] - 1) < 0.25, (a, e.std(), sig[a])


def test_a_killed_generation_leaves_no_experiment(tmp_path):
    day = tmp_path / "day"
    opts = BuildingOptions(seed=1, tags=2, hours=0.05, rotate_minutes=1)
    write_building(day, opts)
    before = _files(day)

    class Killed(Exception):
        pass

    def die(i, n):
        if i == 2:
            raise Killed

    with pytest.raises(Killed):
        write_building(day, BuildingOptions(seed=2, tags=2, hours=0.05, rotate_minutes=1), progress=die)
    assert not (day / "experiment.toml").exists()            # not an experiment any more
    assert not [p for p in day.rglob(".*.tmp-*")]              # no half-written file left
    write_building(day, opts)                                  # and a re-run makes the first folder again
    assert _files(day) == before


def test_refuses_to_overwrite_a_real_experiment(tmp_path, cli):
    exp = tmp_path / "real"
    exp.mkdir()
    (exp / "experiment.toml").write_text('[experiment]\nname = "real"\nkind = "localization"\n')
    r = cli("simulate-building", exp, "--seed", "1", "--tags", "1", "--hours", "0.01", check=False)
    assert r.returncode == 2 and "refusing to overwrite" in r.stderr
    assert (exp / "experiment.toml").read_text().startswith("[experiment]")


def test_a_single_tag_day_runs_to_a_score(tmp_path, cli):
    day = tmp_path / "day1"
    cli("simulate-building", day, "--seed", "3", "--tags", "1", "--hours", "0.02", "-q")
    cli("run", day, "--until", "score", "-q")
    scores = json.loads((day / "artifacts" / "score" / "scores.json").read_text())
    key = next(k for k in scores if k.startswith("ekf-separated/"))
    rmse = scores[key]["rmse_m"] if isinstance(scores[key], dict) else None
    assert rmse is not None and 0.0 < rmse < 0.3
    truth = read_truth_csv(day / "truth" / "T001.csv")
    assert len(truth.t) == 720
