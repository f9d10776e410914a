"""Self-localization on LIAS (issue 6): the importer option ``selfloc_known_anchors`` (bad
choices refused before anything is written, another choice and none). Needs
../shared/datasets (fixture ``datasets``).

The self-localization results on the imported runs (only a0, a2, a4 given, the other 5 anchors
within 0.10 m) are tested in tests/test_real_lias.py, on that file's chain (issue 16: one LIAS
import, calibration and apply for both instead of one each)."""

from __future__ import annotations

import tomllib

from conftest import run_cli, run_cli_inprocess


def test_importer_option_selfloc_known_anchors(datasets, tmp_path):
    src = datasets / "lias-planar"
    # a bad choice fails before anything is written (the first through a real process, the others
    # in this process: run_cli_inprocess, the same main(), exit code and message)
    for i, bad in enumerate(('["a0", "a2"]', '["a0", "a2", "a9"]', '["a0", "a0", "a2"]')):
        p = (run_cli if i == 0 else run_cli_inprocess)(
            "import", "lias", src, tmp_path / "bad", "--set", "part=fast", "--set", f"selfloc_known_anchors={bad}",
            check=False)
        assert p.returncode != 0 and "selfloc_known_anchors" in p.stderr + p.stdout, bad
        assert not (tmp_path / "bad").exists()
    run_cli("import", "lias", src, tmp_path / "other", "--set", "part=fast", "--set", "lever_arms=readme",
            "--set", 'selfloc_known_anchors=["a1", "a3", "a6"]')
    loc = tomllib.loads((tmp_path / "other" / "experiment.toml").read_text())["localize"]
    assert loc["selfloc"]["known_anchors"] == ["a1", "a3", "a6"]
    run_cli("import", "lias", src, tmp_path / "none", "--set", "part=fast", "--set", "lever_arms=readme",
            "--set", "selfloc_known_anchors=[]")
    loc = tomllib.loads((tmp_path / "none" / "experiment.toml").read_text())["localize"]
    assert "selfloc" not in loc["algorithms"] and "selfloc" not in loc
