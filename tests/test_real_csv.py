"""Generic long-format CSV import (issue 6 §1): the worked example through the real CLI,
mapping on the command line and in import.toml, bad input counted, clear errors."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from conftest import ROOT, run_cli, run_cli_inprocess

DEMO = ROOT / "examples" / "csv-demo"
FLAGS = ["--set", "time=stamp_ms", "--set", "time_unit=ms", "--set", "tag=device", "--set", "anchor=beacon",
         "--set", "range=dist_mm", "--set", 'range_unit="mm"', "--set", "set_column=cycle",
         "--set", "anchors=anchors.csv", "--set", "anchor_unit=cm",
         "--set", "truth=truth.csv", "--set", "truth_time=time_s", "--set", "truth_x=pos_x", "--set", "truth_y=pos_y"]
# no sigma_m: like import.toml, the range noise is left to the localize stage to identify


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("csv") / "demo"
    run_cli("import", "csv", DEMO / "ranges.csv", out, *FLAGS)
    run_cli_inprocess("run", out, "--until", "score", "-q")   # the pipeline in this process (same main())
    return out


def test_command_line_and_import_toml_agree(demo, tmp_path):
    other = tmp_path / "demo"
    run_cli("import", "csv", DEMO, other)
    a = tomllib.loads((demo / "experiment.toml").read_text())
    b = tomllib.loads((other / "experiment.toml").read_text())
    a.pop("experiment"), b.pop("experiment")
    for cfg in (a, b):
        for r in cfg["raw"]:
            r["file"] = Path(r["file"]).name
        cfg["ground_truth"]["file"] = Path(cfg["ground_truth"]["file"]).name
    assert a == b
    name, x_cm, y_cm = (DEMO / "anchors.csv").read_text().splitlines()[1].split(",")
    assert [(x["id"], x["x"], x["y"]) for x in a["anchors"]][0] == (name, float(x_cm) / 100, float(y_cm) / 100)  # cm -> m
    assert [t["id"] for t in a["tags"]] == ["robot-1"]   # the corrupted row's field is not a tag


def test_units_sets_and_every_line_accounted(demo):
    ing = json.loads((demo / "artifacts" / "ingest" / "summary.json").read_text())
    text = json.dumps(ing)
    assert "bad_time" in text
    q = pq.read_table(demo / "artifacts" / "ingest" / "quarantine.parquet").to_pylist()
    lines = (DEMO / "ranges.csv").read_bytes().splitlines()
    assert len(q) == 1 and q[0]["raw"] == lines[q[0]["line"] - 1] and q[0]["reason"] == "bad_time"
    r = pq.read_table(demo / "artifacts" / "ingest" / "ranges.parquet").to_pandas()
    assert len(r) == len(lines) - 2                       # header + corrupted row
    assert r.groupby("set_index").size().max() == 4       # one polling cycle = one set
    first = lines[1].decode().split(",")
    assert r.distance_m.iloc[0] == pytest.approx(int(first[4]) / 1000.0)   # mm -> m
    n_empty = sum(1 for b in lines[1:] if b.endswith(b",") and not b.startswith(b"corrupted"))
    assert int((r.reason.astype(str) == "missing").sum()) == n_empty > 0


def test_demo_accuracy(demo):
    sc = json.loads((demo / "artifacts" / "score" / "scores.json").read_text())
    # regression pins (the code's own earlier output + a margin): measured ekf-normal 0.0612,
    # rts 0.0515 m (5 cm range noise, 4 anchors, 20 m square)
    assert sc["ekf-normal/robot-1"]["rmse_m"] < 0.070
    assert sc["rts/robot-1"]["rmse_m"] < 0.060
    assert sc["rts/robot-1"]["rmse_m"] < sc["ekf-normal/robot-1"]["rmse_m"]


def test_clear_errors(tmp_path, cli_either):
    p = cli_either("import", "csv", DEMO / "ranges.csv", tmp_path / "x", "--set", "time=stamp", "--set", "tag=device",
                "--set", "anchor=beacon", "--set", "range=dist_mm", "--set", "anchors=anchors.csv", check=False)
    assert p.returncode == 2 and "'stamp'" in p.stderr and "stamp_ms" in p.stderr
    p = cli_either("import", "csv", DEMO / "ranges.csv", tmp_path / "y", "--set", "time=stamp_ms", check=False)
    assert p.returncode == 2 and "anchor" in p.stderr
    p = cli_either("import", "csv", DEMO, tmp_path / "z", "--set", "range_unit=furlong", check=False)
    assert p.returncode == 2 and "range_unit" in p.stderr


def test_example_is_reproducible(tmp_path):
    import shutil
    import subprocess
    import sys

    for f in ("make_example.py", "import.toml"):
        shutil.copy(DEMO / f, tmp_path / f)
    subprocess.run([sys.executable, str(tmp_path / "make_example.py")], check=True, capture_output=True, cwd=ROOT)
    for f in ("ranges.csv", "anchors.csv", "truth.csv"):
        assert (tmp_path / f).read_bytes() == (DEMO / f).read_bytes(), f
