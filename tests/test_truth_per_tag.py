"""One ground-truth file per tag (issue 14): ``[ground_truth] file = "truth/{tag}.csv"``.

A multi-tag building-day (``uwbloc simulate-building`` writes ``truth/<tag>.csv`` per tag and
that form in its config) is run through the CLI with default settings: every tag is scored
against its own file, at the accuracy of its own noise; a tag whose file is missing is
warned about and listed, not dropped silently; a tag id from the data never becomes a path.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np

from conftest import run_cli_inprocess
from uwbloc.config import GroundTruth


def test_file_for_puts_the_safe_name_in():
    gt = GroundTruth(file=Path("/x/truth/{tag}.csv"), format="uwbloc-truth", clock_offset=0.0, options={})
    assert gt.per_tag
    assert gt.file_for("T001") == Path("/x/truth/T001.csv")
    hostile = gt.file_for("../../etc/passwd")
    assert hostile.parent == Path("/x/truth") and "/" not in hostile.name and ".." != hostile.stem
    assert gt.for_tag("T002").file == Path("/x/truth/T002.csv") and gt.for_tag("T002").format == "uwbloc-truth"
    one = GroundTruth(file=Path("/x/truth.csv"), format="uwbloc-truth", clock_offset=0.0, options={})
    assert not one.per_tag and one.file_for("anything") == Path("/x/truth.csv") and one.for_tag("a") is one


def test_every_tag_scored_against_its_own_truth(tmp_path, cli):
    exp = tmp_path / "day"
    cli("simulate-building", exp, "--seed", "4", "--tags", "3", "--hours", "0.03", "--anchors", "8", "--poll", "6",
        "-q")
    cfg = tomllib.loads((exp / "experiment.toml").read_text())
    assert cfg["ground_truth"]["file"] == "truth/{tag}.csv"
    assert "noise" not in cfg["localize"]                    # the default: identified from the data
    (exp / "truth" / "T002.csv").unlink()                    # one tag without its truth
    run_cli_inprocess("run", exp, "--until", "score", "-q")   # in this process (the simulation was a real one)
    summary = json.loads((exp / "artifacts" / "score" / "summary.json").read_text())
    res = summary.get("result", summary)
    assert sorted(res["rmse_m"]) == ["ekf-separated/T001", "ekf-separated/T003"]
    assert res["unscored_tags"] == ["T002"]
    assert any("T002" in w and "not scored" in w for w in summary["warnings"]), summary["warnings"]
    assert sorted(res["truth_per_tag"]) == ["T001", "T003"]
    # each tag against its own path: the errors are those of a 2.5-3 cm ranging noise, not the
    # metres between two tags' paths (the simulated tags walk independently over 60 m x 30 m)
    for k, v in res["rmse_m"].items():
        assert 0.005 < v < 0.08, (k, v)
    sim = cfg["simulation"]
    sig = np.array(list(sim["sigma_m"].values()))
    noise = json.loads((exp / "artifacts" / "localize" / "summary.json").read_text())
    noise = noise.get("result", noise)["noise"]
    for tag in ("T001", "T002", "T003"):                      # identified per tag, near the simulated sigmas
        got = np.array([a["sigma_m"] for a in noise[tag]["anchors"].values()])
        assert np.all(np.abs(got / sig - 1) < 0.2), (tag, got, sig)
        assert noise[tag]["converged"], tag
