"""Simulator (thesis 7.1), serial-log writer and the uwbloc-truth format."""

from __future__ import annotations

import re
import tomllib

import numpy as np
import pytest

from uwbloc.core import simulate as sim
from uwbloc.errors import UwblocError
from uwbloc.io.formats import Truth, get_truth_reader
from uwbloc.io.formats.uwbloc_truth import format_truth_csv, read_truth_csv, write_truth_csv
from uwbloc.io.serial_writer import checksum, format_d_record, format_t_record, header
from uwbloc.io.sim_experiment import SimOptions, experiment_files

# --- serial writer ----------------------------------------------------------------------------

D_RE = re.compile(rb"^D,(\d+\.\d+),([A-Za-z0-9_.-]+),(\d+)((?:,[^,=*]+=(?:\d+|-))+)\*([0-9A-F]{2})\n$")


def _xor(b: bytes) -> int:
    x = 0
    for c in b:
        x ^= c
    return x


def test_d_record_grammar_and_checksum():
    rec = format_d_record(0.71, "T1", 2, ["0x1", "0x2", "0x5"], [1122, 4756, None])
    assert rec == b"D,0.710,T1,2,0x1=1122,0x2=4756,0x5=-*" + f"{_xor(b'D,0.710,T1,2,0x1=1122,0x2=4756,0x5=-'):02X}".encode() + b"\n"
    m = D_RE.match(rec)
    assert m and m.group(4) == b",0x1=1122,0x2=4756,0x5=-"
    body, cs = rec.rstrip(b"\n").split(b"*")
    assert int(cs, 16) == _xor(body)
    assert format_d_record(1.0, "T1", 1, ["1"], [5], checksum=False) == b"D,1.000,T1,1,1=5\n"
    with pytest.raises(ValueError):
        format_d_record(1.0, "T1", 1, ["1", "2"], [5])


def test_t_record_and_header():
    rec = format_t_record(2.5, "T1", 7, 2, 4, "0x2", "ss", [10, 20, 30, 40, None, -1])
    body = b"T,2.500,T1,7,2,4,0x2,ss,10,20,30,40,-,-"
    assert rec == body + b"*" + checksum(body).encode() + b"\n"
    assert format_t_record(2.5, "T1", 7, 2, 4, "0x2", "ds", None, checksum=False).endswith(b",ds,-,-,-,-,-,-\n")
    with pytest.raises(ValueError):
        format_t_record(2.5, "T1", 7, 2, 4, "0x2", "xx", None)
    assert header() == b"#uwbloc-serial v1\n"
    assert header("T1", ["0x1", "0x2"]) == b"#uwbloc-serial v1 tag=T1\n#nodes=0x1,0x2\n"


# --- truth format -----------------------------------------------------------------------------

def test_truth_round_trip_and_errors(tmp_path):
    t = Truth(t=np.array([1.0, 1.5, 2.0]), pos=np.array([[0, 0, 0], [0.1234567, -2, 0], [3, 4, 1.0]]),
              vel=np.array([[1, 1, 0], [1, 0.5, 0], [-1e-9, 2, 0]]),
              quat=np.array([[0, 0, 0, 1.0]] * 3))
    p = tmp_path / "truth.csv"
    write_truth_csv(p, t)
    text = p.read_text()
    assert text.splitlines()[0] == "t,x,y,z,vx,vy,vz,qx,qy,qz,qw"
    assert "-0.000000" not in text
    r = read_truth_csv(p)
    assert np.allclose(r.pos, np.round(t.pos, 6)) and np.allclose(r.vel, np.round(t.vel, 6))
    assert r.quat is not None and np.allclose(r.quat[:, 3], 1.0)

    class GT:  # the registered reader takes the config's GroundTruth
        file = p
    assert np.array_equal(get_truth_reader("uwbloc-truth")(GT, None).t, r.t)

    no_vel = tmp_path / "novel.csv"
    no_vel.write_text("# comment\nt,x,y,z\n0,1,2,3\n\n1,1,2,3\n")
    r2 = read_truth_csv(no_vel)
    assert r2.vel is None and r2.quat is None and r2.pos.shape == (2, 3)
    for body, msg in [("t,x,y\n0,1,2\n", "missing z"), ("t,x,y,z,vx\n0,1,2,3,4\n", "must come together"),
                      ("t,x,y,z\n0,1,2\n", ":2: expected 4 fields"), ("t,x,y,z\n0,1,a,3\n", ":2: not a number"),
                      ("t,x,y,z\n1,1,2,3\n1,1,2,3\n", "not strictly increasing"), ("t,x,y,z\n", "no ground-truth rows"),
                      ("t,x,y,z\n0,1,2,3 # a note\n", ":2: not a number"), ("t,x,y,z\n0,1,nan,3\n", ":2: non-finite"),
                      ("t,x,y,z\n0,1,2,3\n1,1,2,3,4\n", ":3: expected 4 fields")]:
        bad = tmp_path / "bad.csv"
        bad.write_text(body)
        with pytest.raises(UwblocError, match=msg):
            read_truth_csv(bad)


def test_truth_fast_reader_gives_the_line_parsers_floats(tmp_path, monkeypatch):
    """The C reader a well-formed file goes through gives bit for bit the floats the line-by-line
    parser (``float()``) gives: 6-decimal and 17-digit values, comments and blank lines, CRLF
    line ends, the text handed to numpy in one block or in blocks of a few lines."""
    from uwbloc.io.formats import uwbloc_truth

    rng = np.random.default_rng(5)
    a = np.cumsum(np.abs(rng.normal(size=(3000, 7))) * 10.0 ** rng.integers(-3, 5, size=(3000, 7)), axis=0)
    rows = [",".join(repr(float(v)) if i % 2 else f"{v:.6f}" for v in r) for i, r in enumerate(a)]
    p = tmp_path / "t.csv"
    p.write_text("# made here\nt,x,y,z,vx,vy,vz\n" + "\n".join(rows[:1500]) + "\n\n# half way\n" + "\n".join(rows[1500:]) + "\n")
    crlf = tmp_path / "crlf.csv"
    crlf.write_bytes(p.read_bytes().replace(b"\n", b"\r\n"))
    fast = read_truth_csv(p)
    monkeypatch.setattr(uwbloc_truth, "TEXT_BLOCK", 500)   # numpy's reader a few lines at a time
    blocks = [read_truth_csv(p), read_truth_csv(crlf)]
    assert len(list(uwbloc_truth._line_blocks(p.read_text()))) > 100
    assert all(uwbloc_truth._parse_fast(f.read_bytes().decode()) is not None for f in (p, crlf))   # not the line parser's
    monkeypatch.setattr(uwbloc_truth, "_parse_fast", lambda text: None)
    slow = read_truth_csv(p)
    for f in ("t", "pos", "vel"):
        for got in [fast] + blocks:
            assert getattr(got, f).tobytes() == getattr(slow, f).tobytes(), f
    assert fast.t.shape == (3000,)


# --- core simulator ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def loc():
    return sim.simulate_localization(sim.SimParams(seed=11))


@pytest.fixture(scope="module")
def loc_dwna():
    return sim.simulate_localization(sim.SimParams(seed=11, motion_model="dwna", accel_sigma_mps2=0.1))


def test_walk_follows_thesis_setup(loc, loc_dwna):
    for s in (loc, loc_dwna):
        w = s.walk
        assert w.pos.shape == (1000, 2) and np.allclose(np.diff(w.t), 0.5)
        assert np.allclose(w.pos[0], [0, 0]) and np.allclose(w.vel[0], [1, 1])
        c = np.array(list(s.anchors.values()))
        assert c.shape == (4, 3) and np.all(c[:, 2] == 0.0)      # thesis 7.1: planar corners
        side = c[:, :2].max(axis=0) - c[:, :2].min(axis=0)
        assert np.allclose(side, 150.0)
        assert (w.pos >= c[:, :2].min(axis=0)).all() and (w.pos <= c[:, :2].max(axis=0)).all()
        assert np.linalg.norm(w.pos[:, None] - c[None, :, :2], axis=2).min() >= 2.0
        assert s.d_true.min() >= 2.0
    # DWNA recursion holds exactly
    w, p = loc_dwna.walk, loc_dwna.params
    assert np.allclose(w.vel[1:], w.vel[:-1] + w.acc * 0.5)
    assert np.allclose(w.pos[1:], w.pos[:-1] + w.vel[:-1] * 0.5 + 0.125 * w.acc)
    assert abs(w.acc.std() - p.accel_sigma_mps2) < 0.01
    # CWNA: on its grid the velocity increments are N(0, q h) and the position follows
    # p_i+1 = p_i + h v_i + w_p with cov(w_p, w_v) = q h^2 / 2 (whitened: unit variance)
    w, p = loc.walk, loc.params
    h = np.diff(w.t_grid)[:, None]
    q = p.accel_sigma_mps2 ** 2
    dv = np.diff(w.vel_grid, axis=0)
    wp = np.diff(w.pos_grid, axis=0) - h * w.vel_grid[:-1]
    assert abs(np.std(dv / np.sqrt(q * h)) - 1.0) < 0.03
    e = wp - dv * h / 2.0                       # independent of dv, variance q h^3 / 12
    assert abs(np.std(e / np.sqrt(q * h ** 3 / 12.0)) - 1.0) < 0.03
    assert abs(np.corrcoef(e.ravel(), dv.ravel())[0, 1]) < 0.03


def test_ranges_are_taken_at_their_slot_times(loc, loc_dwna):
    for s in (loc, loc_dwna):
        p = s.params
        n = len(p.nodes)
        assert np.allclose(s.t_package[:, None] - s.t_meas, (n - np.arange(1, n + 1) + 1) * p.slot_s)
        c = np.array([s.anchors[k] for k in p.nodes])
        xyz = sim.position3_at(s.walk, s.t_meas)
        assert np.allclose(s.d_true, np.linalg.norm(xyz - c[None], axis=2))
        # the first node's range differs from the package-time distance by about speed * 120 ms
        d_pkg = np.linalg.norm(s.walk.pos[:, None] - c[None, :, :2], axis=2)
        assert np.abs(s.d_true[:, 0] - d_pkg[:, 0]).max() > 0.05
    # cwna: every range time (after the first package time) is a point of the exact grid
    tm = loc.t_meas[loc.t_meas > loc.walk.t[0]]
    assert np.isin(np.round(tm, 9), np.round(loc.walk.t_grid, 9)).all()
    # position_at is exact at the points and consistent with the velocity between them (dwna)
    w = loc_dwna.walk
    assert np.allclose(sim.position_at(w, w.t), w.pos)
    mid = w.t[:-1] + 0.25
    v_mid = w.vel[:-1] + 0.25 * w.acc
    h = 1e-4
    fd = (sim.position_at(w, mid + h) - sim.position_at(w, mid - h)) / (2 * h)
    assert np.allclose(fd, v_mid, atol=1e-6)


def test_noise_bias_and_missing_statistics(loc):
    p = loc.params
    ok = np.isfinite(loc.d_meas)
    # Table 4.4 'after': every range obtained with probability 0.842 (the thesis' total rate)
    assert abs(ok.mean() - 0.842) < 0.02
    assert loc.n_valid_hist.sum() == 1000 and loc.n_valid_hist[4] > 500
    resid = loc.d_meas - sim.biased(loc.d_true, p.nodes, p.calib)
    for i, node in enumerate(p.nodes):
        r = resid[ok[:, i], i]
        assert abs(r.mean()) < 4 * p.sigma_m[node] / np.sqrt(len(r))
        assert abs(r.std() / p.sigma_m[node] - 1) < 0.1
    assert not loc.nlos.any()
    # the bias is the inverse of Table 5.3's fit: a1 * d_meas + a2 recovers the truth
    a1, a2 = sim.TABLE_5_3["0x1"]
    assert np.allclose(a1 * sim.biased(np.array([[10.0]]), ("0x1",), sim.TABLE_5_3) + a2, 10.0)
    assert sim.TABLE_5_4_SIGMA_M["0x5"] == pytest.approx(0.0238264963, abs=1e-9)


def test_table_4_4_missing_model_distribution():
    rng = np.random.default_rng(3)
    ok = sim.missing_mask(rng, 200_000, 5, "table4.4")
    hist = np.bincount(ok.sum(axis=1), minlength=6) / 200_000
    assert np.allclose(hist, sim.TABLE_4_4_AFTER, atol=0.004)
    assert abs(ok.mean() - 0.842) < 0.003
    assert np.allclose(ok.mean(axis=0), 0.842, atol=0.005)   # no node favoured
    ok4 = sim.missing_mask(rng, 100_000, 4, 0.3)
    assert abs(ok4.mean() - 0.7) < 0.005
    # the closed-form distribution the report compares with
    assert np.allclose(sim.expected_valid_distribution(5), sim.TABLE_4_4_AFTER)
    for n_nodes in (3, 4, 8):
        ok = sim.missing_mask(rng, 100_000, n_nodes, "table4.4")
        emp = np.bincount(ok.sum(axis=1), minlength=n_nodes + 1) / 100_000
        exp = sim.expected_valid_distribution(n_nodes)
        assert exp.sum() == pytest.approx(1.0) and np.allclose(emp, exp, atol=0.005)
        assert np.dot(np.arange(n_nodes + 1), exp) / n_nodes == pytest.approx(0.842)
    assert np.allclose(sim.expected_valid_distribution(4, 0.3), np.bincount(ok4.sum(axis=1), minlength=5) / 1e5,
                       atol=0.005)


def test_nlos_outliers_are_positive_and_at_the_rate():
    base = sim.simulate_localization(sim.SimParams(seed=5, n_points=400, missing=0.0))
    s = sim.simulate_localization(sim.SimParams(seed=5, n_points=400, missing=0.0, nlos_rate=0.1, nlos_scale_m=2.0))
    # same seed, same walk and noise: the only difference is the NLOS excess
    assert np.array_equal(base.walk.pos, s.walk.pos)
    diff = s.d_meas - base.d_meas
    assert np.array_equal(diff > 0, s.nlos)
    assert np.all(diff[~s.nlos] == 0)
    assert abs(s.nlos.mean() - 0.1) < 0.02
    assert 1.0 < np.mean(diff[s.nlos]) < 4.0 and np.max(diff) > 6.0   # mean ~ scale, heavy tail


def test_calibration_mode_recovers_table_5_3():
    c = sim.simulate_calibration(sim.SimParams(seed=8))
    assert c.nodes == sim.THESIS_NODES and [r.true_distance_m for r in c.runs] == [3, 4, 5, 6, 8]
    assert all(r.d_meas.shape == (500, 5) and np.isfinite(r.d_meas).all() for r in c.runs)
    d_true = np.array([r.true_distance_m for r in c.runs])
    for i, node in enumerate(c.nodes):
        means = []
        for r in c.runs:  # thesis 5.2: 5 % trimmed on each side
            x = np.sort(r.d_meas[:, i])
            means.append(x[25:475].mean())
        a1, a2 = np.polyfit(means, d_true, 1)
        assert a1 == pytest.approx(sim.TABLE_5_3[node][0], abs=0.01)
        assert a2 == pytest.approx(sim.TABLE_5_3[node][1], abs=0.05)
        sd = np.std(c.runs[2].d_meas[:, i])
        assert abs(sd / sim.TABLE_5_4_SIGMA_M[node] - 1) < 0.15


def test_bad_parameters_are_refused():
    for kw in ({"nlos_rate": 1.5}, {"missing": "often"}, {"n_points": 1}, {"slot_s": 0.2}):
        with pytest.raises(ValueError):
            sim.simulate_localization(sim.SimParams(seed=1, **kw))
    with pytest.raises(ValueError, match="stayed inside"):
        sim.simulate_localization(sim.SimParams(seed=1, accel_sigma_mps2=3.0, max_tries=512))


# --- experiment folders (pure API and CLI) ----------------------------------------------------

def test_experiment_files_are_deterministic_and_consistent():
    opts = SimOptions(seed=3, points=200, calibration_ref="../cal")
    a = experiment_files("exp", opts)
    b = experiment_files("exp", opts)
    assert a == b and set(a) == {"experiment.toml", "raw/T1.log", "truth.csv"}
    assert experiment_files("exp", SimOptions(seed=4, points=200))["raw/T1.log"] != a["raw/T1.log"]
    cfg = tomllib.loads(a["experiment.toml"].decode())
    assert cfg["apply"]["calibration"] == "../cal" and cfg["simulation"]["seed"] == 3
    assert cfg["simulation"]["args"] == ["--seed", "3", "--points", "200", "--calibration-ref", "../cal"]
    lines = a["raw/T1.log"].decode().splitlines()
    assert lines[0] == "#uwbloc-serial v1 tag=T1" and len(lines) == 202
    for ln in lines[2:]:
        assert D_RE.match((ln + "\n").encode()), ln
    # the log's distances are the simulated ones, in mm, "-" where missing
    s = sim.simulate_localization(opts.params())
    first = dict(kv.split("=") for kv in lines[2].split("*")[0].split(",")[4:])
    for k, node in enumerate(s.params.nodes):
        v = s.d_meas[0, k]
        assert first[node] == ("-" if not np.isfinite(v) else str(int(np.rint(v * 1000))))
    n_dash = sum(ln.count("=-") for ln in lines[2:])
    assert n_dash == int((~np.isfinite(s.d_meas)).sum())
    truth = np.loadtxt(a["truth.csv"].decode().splitlines()[1:], delimiter=",")
    assert truth.shape == (200, 7) and np.allclose(truth[:, 1:3], s.walk.pos, atol=1e-6)
    assert np.allclose(truth[:, 0], s.t_package)


def test_cli_simulate_is_byte_identical(cli, tmp_path):
    args = ["--seed", "9", "--points", "300", "--nlos-rate", "0.05", "--nlos-scale", "0.5"]
    cli("simulate", tmp_path / "a" / "x", *args)
    cli("simulate", tmp_path / "b" / "x", *args)
    files = sorted(p.relative_to(tmp_path / "a" / "x") for p in (tmp_path / "a" / "x").rglob("*") if p.is_file())
    assert [str(f) for f in files] == ["experiment.toml", "raw/T1.log", "truth.csv"]
    for f in files:
        assert (tmp_path / "a" / "x" / f).read_bytes() == (tmp_path / "b" / "x" / f).read_bytes()
    p = cli("simulate", tmp_path / "bad", "--seed", "1", "--calibration", "--calibration-ref", "x", check=False)
    assert p.returncode == 2 and "calibration-ref" in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "bad" / "experiment.toml").exists()


def test_calibration_folder_without_bias():
    files = experiment_files("cal", SimOptions(seed=1, calibration=True, bias=False))
    assert sorted(files) == ["experiment.toml"] + [f"raw/cal-{d}m.log" for d in (3, 4, 5, 6, 8)]
    cfg = tomllib.loads(files["experiment.toml"].decode())
    assert cfg["experiment"]["kind"] == "calibration" and [r["true_distance_m"] for r in cfg["raw"]] == [3, 4, 5, 6, 8]
    assert cfg["simulation"]["bias"] is False and "a1" not in cfg["simulation"]
    assert [a["id"] for a in cfg["anchors"]] == list(sim.THESIS_NODES)
    lines = files["raw/cal-5m.log"].decode().splitlines()[2:]
    assert len(lines) == 500 and "=-" not in "".join(lines)
    mm = np.array([[int(kv.split("=")[1]) for kv in ln.split("*")[0].split(",")[4:]] for ln in lines])
    assert np.allclose(mm.mean(axis=0), 5000, atol=5)   # unbiased: mean ~ true distance (sigma/sqrt(500) ~ 1.3 mm)


def test_ingest_and_stamp_recover_the_simulated_ranges_and_times(cli, tmp_path):
    """The pipeline's reader and slot rule give back exactly what the simulator generated."""
    import pyarrow.parquet as pq

    from uwbloc.io.sim_experiment import write_experiment

    opts = SimOptions(seed=13, points=120, nlos_rate=0.1)
    write_experiment(tmp_path / "exp", opts)
    cli("run", tmp_path / "exp", "--until", "stamp", "--quiet")
    s = sim.simulate_localization(opts.params())
    st = pq.read_table(tmp_path / "exp" / "artifacts" / "stamp" / "ranges.parquet").to_pydict()
    n, k = s.d_meas.shape
    assert len(st["node"]) == n * k and st["node"][:k] == list(s.params.nodes)
    mm = np.array(sim.to_mm(s.d_meas), dtype=float)            # None -> nan
    got = np.array(st["distance_m"], dtype=float).reshape(n, k)
    valid = np.array(st["valid"]).reshape(n, k)
    assert np.array_equal(valid, np.isfinite(s.d_meas))
    assert np.allclose(got[valid], mm[valid] / 1000.0, atol=1e-9)
    assert np.allclose(np.array(st["t_package"]).reshape(n, k)[:, 0], s.t_package)
    assert np.allclose(np.array(st["t_node"]).reshape(n, k), s.t_meas, atol=1e-9)


def test_resimulating_a_folder_replaces_it_exactly(tmp_path):
    from uwbloc.io.sim_experiment import write_experiment

    out = tmp_path / "x"
    write_experiment(out, SimOptions(seed=1, points=50))
    (out / "notes.txt").write_text("mine")
    write_experiment(out, SimOptions(seed=1, calibration=True))
    names = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert names == ["experiment.toml", "notes.txt"] + [f"raw/cal-{d}m.log" for d in (3, 4, 5, 6, 8)]
    assert (out / "experiment.toml").read_bytes() == experiment_files("x", SimOptions(seed=1, calibration=True))[
        "experiment.toml"]
