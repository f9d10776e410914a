"""Hanyang outdoor dataset: readers on the real files, import + calibrate + apply through the CLI."""

from __future__ import annotations

import json
import shutil
import tomllib
from collections import Counter

import numpy as np
import pyarrow.parquet as pq
import pytest

from uwbloc.io.formats.hanyang import evaluation_window, parse_ros, parse_static, read_rtk

H = "hanyang-outdoor"


def test_static_reader_quarantines_summary_and_corrupted_rows(datasets):
    base = datasets / H / "Static_measurements"
    counts = Counter()
    total = accepted = 0
    for f in sorted(base.glob("*/height_100.0cm/*m.csv")):
        log = parse_static(f)
        log.check_accounting()
        counts.update(r for _, _, r, _ in log.quarantine)
        total += log.lines_total
        accepted += log.lines_accepted
        d = log.columns["distance_m"]
        true = float(f.name[:-5])
        assert np.all(np.abs(d - true) < 1.0)  # every accepted range is near its file's distance
        assert set(log.columns["node"]) == {"12"}
        # NLOS 30 m lost its summary to a NUL tail; every other file carries 6 summary rows
        assert len(log.extras["summary_rows"]) == (0 if f.parent.parent.name == "NLOS" and true == 30 else 6)
    assert counts["hanyang_summary_row"] == 58 * 6  # 30 LOS + 29 NLOS files, all but one with 6
    assert counts["hanyang_bad_number"] == 3  # NLOS 46/48/54 m: "anchor_id: 12" in a data row
    assert counts["hanyang_nul_bytes"] == 1   # NLOS 30 m ends in NUL bytes
    assert accepted == 5276


def test_bad_static_lines_never_crash(tmp_path):
    f = tmp_path / "4m.csv"
    hdr = ("timestamp,Transmission #,Reception #,maxNoise,Distance,Channel,FirstPathAmp1,FirstPathAmp2,"
           "FirstPathAmp3,Max Growth CIR,Rx Preamble Count,Standard Noise,RSSI(dBm),RSSI_fp(dBm),rtd_init,"
           "rtd_resp,resp_rx_ts,poll_tx_ts,resp_tx_ts,poll_rx_ts,anchor_id")
    good = "1.5," + ",".join(["1"] * 3) + ",4.01," + ",".join(["1"] * 15) + ",12.0"
    f.write_bytes((hdr + "\n" + good + "\n\n" + "1.6,2,3\n" + good.replace("4.01", "x") + "\n"
                   + "Distance Mean,4.01\n" + "\x00" * 20).encode())
    log = parse_static(f)
    log.check_accounting()
    assert log.lines_accepted == 1 and log.columns["distance_m"][0] == 4.01
    assert [r for _, _, r, _ in log.quarantine] == ["hanyang_bad_field_count", "hanyang_bad_number",
                                                   "hanyang_summary_row", "hanyang_nul_bytes"]
    assert log.skipped == {"header": 1, "blank": 1}


def test_dynamic_reader_and_window(datasets):
    case = datasets / H / "Dynamic_measurements" / "LOS" / "Trajectory_A" / "Case_1"
    log = parse_ros(case / "A5.csv")
    log.check_accounting()
    assert log.lines_accepted == 2134 and not log.quarantine
    assert log.extras["anchor"] == {"id": "5", "position": [2.5775, -0.87, 1.97]}
    assert np.all(np.diff(log.columns["t_package"]) > 0)
    for cond, seconds in (("LOS", 140), ("NLOS", 169)):
        tr = read_rtk(datasets / H / "Dynamic_measurements" / cond / "Trajectory_A" / "Case_1" / "trajectory.csv")
        w = evaluation_window(tr.t, tr.pos[:, 0], tr.pos[:, 1])
        assert abs((w[1] - w[0]) - seconds) < 1.0  # the README's 140 s / 169 s
    assert tr.pos[0, 2] == pytest.approx(1.0, abs=0.05)  # tag at GNSS z + 1 m


@pytest.mark.datasets
def test_import_calibrate_and_apply_real_hanyang(datasets, tmp_path, cli):
    h = datasets / H
    cli("import", "hanyang", h / "Static_measurements" / "LOS", tmp_path / "real-hanyang-static-los")
    cli("import", "hanyang", h / "Static_measurements" / "NLOS", tmp_path / "real-hanyang-static-nlos")
    cli("import", "hanyang", h / "Dynamic_measurements" / "LOS" / "Trajectory_A" / "Case_1", tmp_path / "real-hanyang-los")
    cfg = tomllib.loads((tmp_path / "real-hanyang-los" / "experiment.toml").read_text())
    assert cfg["apply"]["calibration"] == "../real-hanyang-static-los"
    assert [a["id"] for a in cfg["anchors"]] == ["3", "5", "9", "12"]
    assert cfg["ground_truth"]["clock_offset_s"] == "estimate"
    (t0, t1), = cfg["score"]["windows"]
    assert 139 < t1 - t0 < 141
    assert "Static_measurements" in tomllib.loads((tmp_path / "real-hanyang-static-los" / "experiment.toml")
                                                  .read_text())["raw"][0]["file"]  # referenced in place
    cli("run", tmp_path / "real-hanyang-static-los", tmp_path / "real-hanyang-static-nlos", "--until", "calibrate")
    fits = {}
    for c in ("los", "nlos"):
        d = tmp_path / f"real-hanyang-static-{c}" / "artifacts"
        ing = json.loads((d / "ingest" / "summary.json").read_text())
        assert "hanyang_summary_row" in json.dumps(ing)
        m = pq.read_table(d / "calibrate" / "calibration.parquet").to_pylist()
        row = next(r for r in m if r["tag"] == "*" and r["node"] == "12")
        assert row["valid"] and row["r2"] > 0.9999
        fits[c] = row
        pts = pq.read_table(d / "calibrate" / "points.parquet").to_pydict()
        fits[c + "_bias"] = {dt: b for dt, b in zip(pts["d_true_m"], pts["bias_m"])}
    # regression pins: numbers seen on these files (docs/calibration.md), a1 ~ 0.995 both, a2 -0.03 m
    # LOS, -0.13 m NLOS
    assert fits["los"]["a1"] == pytest.approx(0.9948, abs=0.002)
    assert fits["nlos"]["a1"] == pytest.approx(0.9951, abs=0.002)
    assert fits["los"]["a2_m"] == pytest.approx(-0.030, abs=0.01)
    assert fits["nlos"]["a2_m"] == pytest.approx(-0.130, abs=0.01)
    assert 0.01 < fits["los"]["sigma_m"] < 0.03
    common = sorted(set(fits["los_bias"]) & set(fits["nlos_bias"]))
    extra = np.mean([fits["nlos_bias"][d] - fits["los_bias"][d] for d in common])
    assert 0.05 < extra < 0.15  # NLOS reads longer than LOS at the same distance (~+0.10 m)
    cli("run", tmp_path / "real-hanyang-los", "--until", "apply")
    a = pq.read_table(tmp_path / "real-hanyang-los" / "artifacts" / "apply" / "ranges.parquet").to_pydict()
    raw = np.array(a["distance_raw_m"])
    cor = np.array(a["distance_m"])
    r = fits["los"]
    assert np.allclose(cor, r["a1"] * raw + r["a2_m"])  # anchor 12's model, and fallback_node for 3, 5, 9
    s = json.loads((tmp_path / "real-hanyang-los" / "artifacts" / "trim" / "summary.json").read_text())
    assert 0 < s["rejected"].get("trim_median_jump", 0) < 100  # a few multipath spikes, not the motion
    # the whole chain on both dynamic runs. Regression bounds = what was measured (README
    # results, docs/localization.md) plus a small margin, all inside the goals
    # (<= 0.45 m on the authors' window, <= 0.55 m over the run) and far below the authors'
    # own figures on their window (LOS LS 1.04 m, NLOS ESKF 0.94 m). Regression pins, moved
    # in issue 11 when the noise became identified from each run instead of the 0.1 m sigma
    # floor chosen on these two runs: batch-selfcal measured LOS 0.369 (window) / 0.369
    # (run), NLOS 0.421 / 0.398 (before: 0.317 / 0.334 and 0.366 / 0.361).
    cli("import", "hanyang", h / "Dynamic_measurements" / "NLOS" / "Trajectory_A" / "Case_1", tmp_path / "real-hanyang-nlos")
    cli("run", tmp_path / "real-hanyang-los", tmp_path / "real-hanyang-nlos")
    published = {"los": 1.04, "nlos": 0.94}
    bounds = {"los": (0.39, 0.39), "nlos": (0.44, 0.42)}  # (authors' window, whole run)
    for c in ("los", "nlos"):
        sd = tmp_path / f"real-hanyang-{c}" / "artifacts"
        scores = json.loads((sd / "score" / "scores.json").read_text())
        windows = json.loads((sd / "score" / "windows.json").read_text())
        best = "batch-selfcal/T1"
        # the best, or within 1.5 cm of it: since the stage self-calibrates every estimator's ranges
        # (with batch-selfcal's estimate), rts and batch are on par (make all: LOS window rts 0.355,
        # batch-selfcal 0.365 m; NLOS 0.371 / 0.374 m)
        assert windows[best][0]["rmse_m"] <= min(w[0]["rmse_m"] for w in windows.values()) + 0.015
        assert windows[best][0]["rmse_m"] <= bounds[c][0] <= 0.45 < published[c], (c, windows[best])
        assert scores[best]["rmse_m"] <= bounds[c][1] <= 0.55, (c, scores[best])
        # the self-calibration stays physical: centimetre offsets, scale errors below 0.3 %
        est = json.loads((sd / "localize" / "summary.json").read_text())["estimates"][best]
        assert est["converged"]
        assert all(abs(b) < 0.10 for b in est["anchor_bias_m"].values()), est["anchor_bias_m"]
        assert all(abs(s_) < 0.003 for s_ in est["anchor_scale"].values()), est["anchor_scale"]
        # and the plain batch smoother (no self-calibration) is no worse than the RTS smoother
        assert scores["batch/T1"]["rmse_m"] <= scores["rts/T1"]["rmse_m"] + 0.02
        # the authors' own LS/ESKF estimates ride along ([[localize.external]]) and are scored
        # by the same scorer; the clock offset is fitted on our estimators only
        off = json.loads((sd / "score" / "summary.json").read_text())["clock_offset"]
        assert not any(a.startswith("authors-") for a in off["from_algorithms"])
        assert windows["authors-ls/T1"][0]["rmse_m"] > 2 * windows[best][0]["rmse_m"]
        # ... and are in the recording next to ours (Foxglove shows them together)
        from mcap.reader import make_reader

        traj = pq.read_table(sd / "localize" / "trajectory.parquet").to_pydict()
        with open(sd / "localize" / "localize.mcap", "rb") as f:
            summ = make_reader(f).get_summary()
        counts = {ch.topic: summ.statistics.channel_message_counts[ch.id] for ch in summ.channels.values()}
        for name in ("authors-ls", "authors-eskf"):
            assert counts[f"/localize/{name}/T1/pose"] == traj["algorithm"].count(name) > 1000
            assert counts[f"/localize/{name}/T1/path"] == 1
    # with the clock offset fixed at 0 our scorer reproduces the authors' RMSD_results.txt
    # (2D RMSE on their window) from their estimate files: the window, the truth reading and
    # the association are theirs
    rmsd = {"los": {"authors-ls": 1.0383547322536963, "authors-eskf": 1.1158143587482254},
            "nlos": {"authors-ls": 0.9775441358666646, "authors-eskf": 0.9375490229746856}}
    for c in ("los", "nlos"):
        src = tmp_path / f"real-hanyang-{c}"
        z = tmp_path / f"real-hanyang-{c}-offset0"
        shutil.copytree(src, z)
        cfg = (z / "experiment.toml").read_text()
        assert 'clock_offset_s = "estimate"' in cfg
        (z / "experiment.toml").write_text(cfg.replace('clock_offset_s = "estimate"', "clock_offset_s = 0.0"))
        cli("score", z)
        windows = json.loads((z / "artifacts" / "score" / "windows.json").read_text())
        for name, published_rmse in rmsd[c].items():
            assert windows[f"{name}/T1"][0]["rmse_m"] == pytest.approx(published_rmse, abs=0.003), (c, name)
        # ours under the authors' convention (offset 0): regression pins, moved in issue 11 with the
        # identified noise (measured LOS 0.4505, NLOS 0.4796; before 0.414 / 0.442 with the floor
        # chosen on these runs); still half the authors' own figures on their window
        assert windows["batch-selfcal/T1"][0]["rmse_m"] <= {"los": 0.46, "nlos": 0.49}[c]


def test_ros_reader_bad_lines(tmp_path):
    f = tmp_path / "A3.csv"
    hdr = "%time,field.stamp,field.id,field.x,field.y,field.z,field.distanceFromTag,field.rssi,field.rssi_fp"
    rows = ["100000000000,100000000000,3,2.5,0.8,1.9,7.3,-79,-80",
            "200000000000,200000000000,3,2.5,0.8,1.9,7.4,-79,-80",
            "300000000000,300000000000,3,2.5,0.8",
            "400000000000,400000000000,3,2.5,0.8,1.9,abc,-79,-80",
            "500000000000,500000000000,3,9.5,0.8,1.9,7.5,-79,-80"]
    f.write_text(hdr + "\n" + "\n".join(rows) + "\n")
    log = parse_ros(f)
    log.check_accounting()
    assert list(log.columns["distance_m"]) == [7.3, 7.4]
    assert list(log.columns["t_package"]) == [100.0, 200.0]
    assert [r for _, _, r, _ in log.quarantine] == ["hanyang_bad_field_count", "hanyang_bad_number",
                                                   "hanyang_anchor_moved"]
    assert [ln for ln, _, _, _ in log.quarantine] == [4, 5, 6]


def test_import_rejects_a_folder_without_hanyang_files(tmp_path, cli):
    p = cli("import", "hanyang", tmp_path, tmp_path / "out", check=False)
    assert p.returncode != 0 and "static files here" in " ".join((p.stdout + p.stderr).split())
    assert not (tmp_path / "out" / "experiment.toml").exists()
