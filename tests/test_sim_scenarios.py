"""Simulated scenarios of issue 11 (item 6): per-range timestamps with no sets, fast motion in a
small room (walls reflect the walk, top speed conditioned), 8 anchors at different heights, 3D
or 2D with a known tag height, heavy-tailed NLOS; the shipped folders data/sim-oneshot,
data/sim-3d8, data/sim-heavy-nlos; one end-to-end `uwbloc run` on sim-oneshot."""

from __future__ import annotations

import json
import shutil
import tomllib

import numpy as np
import pytest

from conftest import DATA, run_cli_inprocess
from uwbloc.core import simulate as sim
from uwbloc.io.sim_experiment import SimOptions, experiment_files, write_experiment

NEW_SHIPPED = ("sim-oneshot", "sim-3d8", "sim-heavy-nlos")

# the options of a small sim-oneshot-like experiment (fast, per-range, 8 anchors, 2D with heights)
ONESHOT = dict(seed=5, points=81, bias=False, accel_sigma_mps2=0.3, timing="per-range", anchors=8,
               tag_height_m=1.2, area_m=24.0, boundary="soft", max_speed_mps=2.2)
THREE_D = dict(seed=6, points=121, bias=False, anchors=8, dimension=3, area_m=30.0, boundary="soft",
               max_speed_mps=2.0)


def _truth(files: dict[str, bytes]) -> np.ndarray:
    return np.loadtxt(files["truth.csv"].decode().splitlines()[1:], delimiter=",", ndmin=2)


def _anchors(cfg: dict) -> np.ndarray:
    return np.array([[a["x"], a["y"], a["z"]] for a in cfg["anchors"]])


def _lines(files: dict[str, bytes]) -> list[str]:
    return [ln for ln in files["raw/T1.log"].decode().splitlines() if not ln.startswith("#")]


# --- the new options are deterministic ---------------------------------------------------------

@pytest.mark.parametrize("kw", [ONESHOT, THREE_D, dict(seed=7, points=61, anchors=6, tag_height_m=1.0, area_m=20.0,
                                                       boundary="reflect", nlos_rate=0.1, nlos_shape=1.5)])
def test_new_options_are_deterministic(kw):
    a = experiment_files("exp", SimOptions(**kw))
    assert a == experiment_files("exp", SimOptions(**kw))
    b = experiment_files("exp", SimOptions(**{**kw, "seed": kw["seed"] + 1}))
    assert a["raw/T1.log"] != b["raw/T1.log"] and a["truth.csv"] != b["truth.csv"]
    cfg = tomllib.loads(a["experiment.toml"].decode())
    # the recorded arguments reproduce the options (parsed back through the real CLI in
    # test_shipped_scenarios_regenerate)
    assert cfg["simulation"]["args"] == SimOptions(**kw).args()
    assert cfg["experiment"]["dimension"] == kw.get("dimension", 2)


# --- per-range timing: every range its own record at its own time ----------------------------

def test_per_range_times_and_true_distances_agree():
    opts = SimOptions(**ONESHOT)
    files = experiment_files("exp", opts)
    s = sim.simulate_localization(opts.params())
    p = s.params
    n_rounds, N = s.t_meas.shape
    assert N == 8
    # round-robin: range i (time order) to node i mod N, every range_interval_s
    flat = s.t_meas.ravel()
    assert np.allclose(np.diff(flat), p.range_interval_s)
    assert flat[0] == pytest.approx(p.t0_s) and flat[-1] <= p.t0_s + p.duration_s() + 1e-9
    lines = _lines(files)
    assert len(lines) == n_rounds * N
    for i, ln in enumerate(lines):
        body = ln.split("*")[0].split(",")
        assert body[0] == "D" and len(body) == 5, ln            # one node per record: no sets
        node, mm = body[4].split("=")
        r, k = divmod(i, N)
        assert float(body[1]) == pytest.approx(s.t_meas[r, k], abs=1e-9) and node == p.nodes[k]
        v = s.d_meas[r, k]
        assert mm == ("-" if not np.isfinite(v) else str(int(np.rint(v * 1000))))
    # the truth file has a row at every range time and the true distance is the distance there
    cfg = tomllib.loads(files["experiment.toml"].decode())
    A = _anchors(cfg)
    tr = _truth(files)
    assert np.allclose(tr[:, 0], flat, atol=1e-9)
    d_truth = np.linalg.norm(tr[:, None, 1:4] - A[None], axis=2)[np.arange(len(flat)), np.arange(len(flat)) % N]
    assert np.allclose(d_truth, s.d_true.ravel(), atol=2e-6)      # truth.csv has 6 decimals
    # obtained ranges are noisy true distances: sigma per anchor as in [simulation]
    res = (s.d_meas - s.d_true)[np.isfinite(s.d_meas)]
    assert abs(np.mean(res)) < 0.005 and 0.02 < np.std(res) < 0.035


def test_ingest_and_stamp_give_each_range_its_true_time(cli, tmp_path):
    import pyarrow.parquet as pq

    opts = SimOptions(**{**ONESHOT, "points": 41})
    write_experiment(tmp_path / "exp", opts)
    cli("run", tmp_path / "exp", "--until", "stamp", "--quiet")
    s = sim.simulate_localization(opts.params())
    st = pq.read_table(tmp_path / "exp" / "artifacts" / "stamp" / "ranges.parquet").to_pydict()
    n = s.t_meas.size
    assert len(st["node"]) == n and st["node"] == [s.params.nodes[i % 8] for i in range(n)]
    assert set(st["n_slots"]) == {1} and len(set(st["set_index"])) == n          # every range its own set
    assert np.allclose(st["t_node"], s.t_meas.ravel(), atol=1e-9)                 # its true measurement time
    assert np.allclose(st["t_package"], st["t_node"], atol=0)
    valid = np.array(st["valid"])
    assert np.array_equal(valid, np.isfinite(s.d_meas.ravel()))
    got = np.array(st["distance_m"], dtype=float)[valid]
    assert np.allclose(got, np.rint(s.d_meas.ravel()[valid] * 1000) / 1000, atol=1e-9)
    # --timing rounds: the same data grouped as one set per polling round; the slot rule with
    # slot = the range interval gives every range the same time and distance
    rounds = SimOptions(**{**ONESHOT, "points": 41, "timing": "rounds"})
    write_experiment(tmp_path / "rounds", rounds)
    cli("run", tmp_path / "rounds", "--until", "stamp", "--quiet")
    sr = pq.read_table(tmp_path / "rounds" / "artifacts" / "stamp" / "ranges.parquet").to_pydict()
    assert set(sr["n_slots"]) == {8} and len(set(sr["set_index"])) == n // 8
    assert sr["node"] == st["node"] and sr["valid"] == st["valid"]
    assert np.allclose(sr["t_node"], st["t_node"], atol=1e-9)
    assert np.array_equal(np.array(sr["distance_m"], float)[valid], np.array(st["distance_m"], float)[valid])
    assert (tmp_path / "rounds" / "truth.csv").read_bytes() == (tmp_path / "exp" / "truth.csv").read_bytes()


# --- geometry: heights, 3D, the room, the speed -----------------------------------------------

def test_eight_anchors_at_heights_and_the_3d_walk():
    opts = SimOptions(**THREE_D)
    files = experiment_files("exp", opts)
    cfg = tomllib.loads(files["experiment.toml"].decode())
    s = sim.simulate_localization(opts.params())
    A = _anchors(cfg)
    assert [a["id"] for a in cfg["anchors"]] == [f"0x{i}" for i in range(1, 9)]
    # around the walls: corners and wall midpoints of a 30 m square, 8 distinct heights in [0.5, 3]
    lo, hi = A[:, :2].min(axis=0), A[:, :2].max(axis=0)
    assert np.allclose(hi - lo, 30.0)
    on_wall = np.isclose(A[:, 0], lo[0]) | np.isclose(A[:, 0], hi[0]) | np.isclose(A[:, 1], lo[1]) | \
        np.isclose(A[:, 1], hi[1])
    assert on_wall.all()
    assert len(set(A[:, 2])) == 8 and A[:, 2].min() == 0.5 and A[:, 2].max() == 3.0
    # neighbours along the wall differ in height by at least 0.5 m
    assert np.abs(np.diff(np.r_[A[:, 2], A[0, 2]])).min() >= 0.5
    tr = _truth(files)
    z = tr[:, 3]
    lo_z, hi_z = cfg["simulation"]["z_band_m"]
    assert lo_z <= z.min() and z.max() <= hi_z and z.std() > 0.02               # the tag walks in z
    assert cfg["experiment"]["dimension"] == 3 and cfg["simulation"]["dimension"] == 3
    # 3D true distances at each range's slot time, on the exact grid of the walk
    xyz = sim.position3_at(s.walk, s.t_meas)
    assert np.allclose(s.d_true, np.linalg.norm(xyz - A[None], axis=2))
    assert np.isin(np.round(s.t_meas[s.t_meas > s.walk.t[0]], 9), np.round(s.walk.t_grid, 9)).all()
    # the truth rows (package times) are the walk's
    assert np.allclose(tr[:, 1:4], sim.position3_at(s.walk, s.t_package), atol=1e-6)
    # the walls: the horizontal walk stays min_anchor_distance_m inside the anchors' square
    m = s.params.min_anchor_distance_m
    assert (s.walk.pos_grid >= lo + m - 1e-9).all() and (s.walk.pos_grid <= hi - m + 1e-9).all()
    assert s.d_true.min() >= m
    speed = np.sqrt((s.walk.vel_grid ** 2).sum(axis=1) + s.walk.vz_grid ** 2)
    assert speed.max() <= 2.0


def test_2d_with_heights_records_the_tag_height():
    opts = SimOptions(**ONESHOT)
    files = experiment_files("exp", opts)
    cfg = tomllib.loads(files["experiment.toml"].decode())
    assert cfg["experiment"]["dimension"] == 2 and cfg["tags"] == [{"id": "T1", "height": 1.2}]
    assert cfg["simulation"]["tag_height_m"] == 1.2
    tr = _truth(files)
    assert np.all(tr[:, 3] == 1.2) and np.all(tr[:, 6] == 0.0)
    s = sim.simulate_localization(opts.params())
    A = _anchors(cfg)
    # the range is 3D although the tag moves in a plane: sqrt(dxy^2 + dz^2)
    xy = sim.position_at(s.walk, s.t_meas)
    d = np.sqrt(((xy - A[None, :, :2]) ** 2).sum(axis=2) + (A[None, :, 2] - 1.2) ** 2)
    assert np.allclose(s.d_true, d)
    assert cfg["localize"]["algorithms"] and "selfloc" not in cfg["localize"]["algorithms"]  # no sets


def test_reflected_walk_is_the_folded_free_walk():
    """Walls reflect: on the grid the walk is the free cwna walk folded into the room
    (positions mirrored, velocity signs flipped), so speeds are those of the free walk."""
    free, v = np.array([[0.0, 9.5], [1.0, 10.5], [2.0, 31.0], [3.0, -12.0]]), np.ones((4, 2))
    p, vel, folds = sim.reflect(free, v, [-10.0, -10.0], [10.0, 10.0])
    assert np.allclose(p, [[0, 9.5], [1, 9.5], [2, -9.0], [3, -8.0]])
    assert np.allclose(vel, [[1, 1], [1, -1], [1, 1], [1, -1]]) and folds[:, 1].tolist() == [0, 1, 2, -1]
    # fast motion in a small room: the speed condition finds a walk in few tries, and a walk
    # that cannot meet it fails with a message that says what to change
    s = sim.simulate_localization(SimOptions(**{**ONESHOT, "boundary": "reflect"}).params())
    assert s.walk.tries < 2000 and s.walk.reflections >= 1
    assert np.linalg.norm(s.walk.vel_grid, axis=1).max() <= 2.2
    with pytest.raises(ValueError, match="stayed inside a 24.0 m square.*--boundary soft / reflect"):
        sim.simulate_localization(sim.SimParams(seed=1, area_m=24.0, accel_sigma_mps2=0.3, n_points=241,
                                                max_tries=2048))
    with pytest.raises(ValueError, match="higher max speed"):
        sim.simulate_localization(sim.SimParams(seed=1, area_m=24.0, accel_sigma_mps2=3.0, boundary="reflect",
                                                max_speed_mps=1.5, max_tries=1024))


def test_soft_walls_turn_the_walk_smoothly():
    """Soft walls: outside the free box a spring k (box - p) turns the walk; the walk stays
    min_anchor_distance_m inside the anchors, its velocity has no jumps (reflect: a reversal)."""
    kw = {**ONESHOT, "points": 121}
    soft = sim.simulate_localization(SimOptions(**kw).params())
    refl = sim.simulate_localization(SimOptions(**{**kw, "boundary": "reflect"}).params())
    p = soft.params
    lo, hi = sim._room(p)
    m, band, k = p.min_anchor_distance_m, p.wall_band_m, sim.wall_spring(p)
    assert k == pytest.approx((2.2 / 3.0) ** 2)
    g = soft.walk.pos_grid
    assert (g >= lo + m).all() and (g <= hi - m).all() and soft.d_true.min() >= m
    assert soft.walk.reflections >= 1                                  # it did reach the band
    assert ((g < lo + m + band) | (g > hi - m - band)).any()
    # the acceleration per 50 ms step: white noise + the spring (<= k * band deep in the band)
    h = np.diff(soft.walk.t_grid)[:, None]
    a_soft = np.abs(np.diff(soft.walk.vel_grid, axis=0)) / h
    a_refl = np.abs(np.diff(refl.walk.vel_grid, axis=0)) / h
    q = p.accel_sigma_mps2 ** 2
    white = 5 * np.sqrt(q / h)                                         # 5 sigma of the noise alone
    assert (a_soft <= white + k * band).all() and soft.walk.max_wall_accel <= k * band
    assert (a_refl > white + 2 * 1.0 / 0.05).any()                     # a reversal of >= 1 m/s in one step
    # the recorded table says so
    cfg = tomllib.loads(experiment_files("exp", SimOptions(**kw))["experiment.toml"].decode())["simulation"]
    assert cfg["boundary"] == "soft" and cfg["wall_band_m"] == 3.0 and cfg["wall_turns"] == soft.walk.reflections
    assert cfg["wall_spring_per_s2"] == pytest.approx(k)


def test_bad_scenario_options_are_refused(cli, tmp_path):
    for kw, msg in [({"timing": "per-range", "range_interval_s": 0.0125}, "whole number of milliseconds"),
                    ({"dimension": 3, "tag_height_m": 1.0}, "tag_height_m is for 2D"),
                    ({"boundary": "reflect", "motion_model": "dwna"}, "use motion_model cwna"),
                    ({"boundary": "reflect", "area_m": 3.0}, "wider than twice"),
                    ({"boundary": "soft", "area_m": 9.0}, r"wider than 2 \* \(min_anchor_distance_m \+ wall_band_m\)"),
                    ({"max_speed_mps": 1.0}, "exceed the initial speed"),
                    ({"nodes": ("a", "b")}, "at least 3 anchors")]:
        with pytest.raises(ValueError, match=msg):
            sim.SimParams(**kw).validate()
    for i, (args, msg) in enumerate([(["--timing", "burst"], "expected sets, per-range or rounds"),
                                     (["--boundary", "bouncy"], "expected condition, soft or reflect"),
                                     (["--dimension", "3", "--tag-height", "1"], "tag_height_m is for 2D")]):
        # the first through a real process, the others in this process (the same main(), exit code, message)
        p = (cli if i == 0 else run_cli_inprocess)("simulate", tmp_path / "bad", "--seed", "1", *args, check=False)
        assert p.returncode != 0 and msg in p.stderr and "Traceback" not in p.stderr, p.stderr
        assert not (tmp_path / "bad" / "experiment.toml").exists()


def test_heavy_tailed_nlos_shape():
    base = dict(seed=3, n_points=801, missing=0.0, bias=False)
    s2 = sim.simulate_localization(sim.SimParams(**base, nlos_rate=0.1, nlos_scale_m=0.5, nlos_shape=2.0))
    s15 = sim.simulate_localization(sim.SimParams(**base, nlos_rate=0.1, nlos_scale_m=0.5, nlos_shape=1.5))
    assert np.array_equal(s2.nlos, s15.nlos)                   # same draws, only the tail differs
    e2 = (s2.d_meas - s2.d_true)[s2.nlos]
    e15 = (s15.d_meas - s15.d_true)[s15.nlos]
    assert (e15 > e2 - 0.2).all() and np.quantile(e15, 0.99) > 1.5 * np.quantile(e2, 0.99)
    assert abs(s15.nlos.mean() - 0.1) < 0.01


# --- the shipped scenario folders -------------------------------------------------------------

def _inputs(folder):
    return sorted(p.relative_to(folder) for p in folder.rglob("*")
                  if p.is_file() and "artifacts" not in p.relative_to(folder).parts)


@pytest.mark.parametrize("name", NEW_SHIPPED)
def test_shipped_scenarios_regenerate(cli, tmp_path, name):
    folder = DATA / name
    text = (folder / "experiment.toml").read_text()
    args = tomllib.loads(text)["simulation"]["args"]
    assert f"uwbloc simulate <folder>/{name} " + " ".join(args) in text
    out = tmp_path / name
    cli("simulate", out, *args)
    assert _inputs(out) == _inputs(folder)
    for rel in _inputs(folder):
        assert (out / rel).read_bytes() == (folder / rel).read_bytes(), f"{name}/{rel} differs"


def test_shipped_scenarios_are_what_the_docs_say():
    cfg = {n: tomllib.loads((DATA / n / "experiment.toml").read_text()) for n in NEW_SHIPPED}
    for c in cfg.values():
        assert len(c["anchors"]) == 8 and len({a["z"] for a in c["anchors"]}) == 8
        assert c["simulation"]["bias"] is False and "apply" not in c     # no calibration: sigma identified
    one = cfg["sim-oneshot"]["simulation"]
    assert one["timing"] == "per-range" and one["accel_sigma_mps2"] >= 0.3 and one["area_m"] <= 30
    assert cfg["sim-oneshot"]["tags"][0]["height"] > 0
    assert cfg["sim-3d8"]["experiment"]["dimension"] == 3 and cfg["sim-3d8"]["simulation"]["timing"] == "sets"
    nl = cfg["sim-heavy-nlos"]["simulation"]
    assert nl["nlos_rate"] == 0.1 and nl["nlos_shape"] < 2.0


# --- end to end: uwbloc run on sim-oneshot ----------------------------------------------------

def test_run_on_sim_oneshot_every_estimator_starts_at_once(cli, tmp_path):
    """Every estimator of sim-oneshot's [localize] list starts within 2 s of the first range
    (issue 11 item 4) and is scored; prints the RMSE (and RMSE / bound where scores.json has one)."""
    import pyarrow.parquet as pq

    exp = tmp_path / "sim-oneshot"
    shutil.copytree(DATA / "sim-oneshot", exp, ignore=shutil.ignore_patterns("artifacts"))
    cli("run", exp, "--quiet")
    cfg = tomllib.loads((exp / "experiment.toml").read_text())
    algs = cfg["localize"]["algorithms"]
    rng = pq.read_table(exp / "artifacts" / "apply" / "ranges.parquet", columns=["t_node", "valid"]).to_pydict()
    t_first = min(t for t, v in zip(rng["t_node"], rng["valid"]) if v)
    tr = pq.read_table(exp / "artifacts" / "localize" / "trajectory.parquet", columns=["algorithm", "t"]).to_pydict()
    starts = {}
    for a, t in zip(tr["algorithm"], tr["t"]):
        starts[a] = min(starts.get(a, np.inf), t)
    scores = json.loads((exp / "artifacts" / "score" / "scores.json").read_text())
    lines = []
    for a in algs:
        assert a in starts, f"{a}: no estimate"
        assert starts[a] - t_first <= 2.0, f"{a} starts {starts[a] - t_first:.2f} s after the first range"
        sc = scores[f"{a}/T1"]
        assert np.isfinite(sc["rmse_m"]) and sc["rmse_m"] < 0.5, (a, sc["rmse_m"])
        lines.append(f"{a}: start +{starts[a] - t_first:.2f} s, RMSE {sc['rmse_m']:.4f} m"
                     + (f", {sc['ratio']:.2f}x its {sc['pcrlb_kind']} bound {sc['pcrlb_rmse_m']:.4f} m"
                        if sc.get("ratio") else ", no bound"))
    print("\n".join(lines))
