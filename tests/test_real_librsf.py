"""libRSF labyrinth (issue 6): range2/point2 records through the whole chain via the CLI."""

from __future__ import annotations

import json
import tomllib

import pyarrow.parquet as pq
import pytest

from conftest import run_cli, run_cli_inprocess

# regression pin (the code's own earlier output + a margin): measured (docs/datasets.md) rts
# 0.177 m, ekf-separated 0.239 m, ekf-normal 0.262 m
BOUND_RTS_M = 0.20


@pytest.fixture(scope="module")
def librsf(datasets, tmp_path_factory):
    out = tmp_path_factory.mktemp("librsf") / "labyrinth"
    run_cli("import", "librsf", datasets / "librsf-labyrinth", out)
    run_cli_inprocess("run", out, "-q")   # the pipeline in this process (the same main() and stages)
    return out


def test_import_anchors_from_records(librsf, datasets):
    cfg = tomllib.loads((librsf / "experiment.toml").read_text())
    anchors = {a["id"]: (a["x"], a["y"]) for a in cfg["anchors"]}
    want = {}
    for ln in (datasets / "librsf-labyrinth" / "Indoor_UWB_Input.txt").read_text().splitlines():
        f = ln.split()
        if f and f[0] == "range2":
            want[f[6]] = (float(f[4]), float(f[5]))
    assert anchors == want and len(anchors) == 4
    assert 0.1 < cfg["timing"]["slot_s"] < 0.2


def test_every_record_accounted(librsf, datasets):
    lines = (datasets / "librsf-labyrinth" / "Indoor_UWB_Input.txt").read_text().splitlines()
    n_range = sum(1 for ln in lines if ln.startswith("range2"))
    n_odom = sum(1 for ln in lines if ln.startswith("odom2diff"))
    s = json.loads((librsf / "artifacts" / "ingest" / "summary.json").read_text())
    text = json.dumps(s)
    assert f'"record:odom2diff": {n_odom}' in text
    r = pq.read_table(librsf / "artifacts" / "ingest" / "ranges.parquet")
    assert r.num_rows == n_range == 233
    # round-robin records grouped into polling rounds of the 4 anchors
    sizes = r.group_by("set_index").aggregate([("node", "count")]).column("node_count").to_pylist()
    assert max(sizes) == 4 and sum(sizes) == 233


def test_full_chain_rmse(librsf):
    sc = json.loads((librsf / "artifacts" / "score" / "scores.json").read_text())
    assert {"ekf-normal/robot", "ekf-separated/robot", "ekf-robust/robot", "rts/robot"} <= set(sc)
    assert sc["rts/robot"]["rmse_m"] <= BOUND_RTS_M
    assert sc["rts/robot"]["rmse_m"] < sc["ekf-normal/robot"]["rmse_m"]
    assert (librsf / "artifacts" / "report" / "summary.json").exists()
