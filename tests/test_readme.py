"""The README's complete experiment.toml example is a valid experiment, and its
documented stage options are accepted by the stages that own them."""

from __future__ import annotations

import re

from uwbloc.config import load_experiment
from uwbloc.pipeline.base import REGISTRY, load_stages

from conftest import ROOT


def test_readme_example_config_is_valid(tmp_path):
    text = (ROOT / "README.md").read_text()
    block = re.search(r"```toml\n(.*?)```", text, re.S).group(1)
    (tmp_path / "experiment.toml").write_text(block)
    exp = load_experiment(tmp_path)
    assert exp.kind == "localization" and len(exp.anchors) == 4 and exp.anchors[3].known is False
    assert exp.ground_truth.clock_offset == "estimate" and exp.tags[0].lever_arm == (0.0, 0.0, -0.30)
    load_stages()
    params = REGISTRY["localize"].params(exp)
    assert params["algorithms"] == ["ekf-normal", "ekf-separated", "ekf-robust", "ekf-separated-robust", "rts", "batch",
                                    "batch-selfcal", "selfloc"]
    assert REGISTRY["score"].params(exp)["windows"] == [[10.0, 120.0]]
