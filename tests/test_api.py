"""docs/api.md: every ```python block runs, in order, in one interpreter (in a scratch folder),
and prints what the page says it does; plus direct checks of uwbloc.api."""

from __future__ import annotations

import re
import subprocess
import sys

from conftest import ROOT

DOC = ROOT / "docs" / "api.md"


def _blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)


def test_api_examples_run(tmp_path):
    blocks = _blocks()
    assert len(blocks) >= 6
    script = "\n".join(f"print('--- block {i}')\n{b}" for i, b in enumerate(blocks))
    p = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True,
                       env={"PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg", "PATH": "/usr/bin:/bin"})
    assert p.returncode == 0, p.stdout + p.stderr
    out = p.stdout.split("--- block ")
    got = {int(s.split("\n", 1)[0]): s.split("\n", 1)[1].strip().splitlines() for s in out[1:]}
    assert got[0] == ["sim-small ['ingest', 'stamp', 'trim', 'apply', 'localize', 'score', 'report']"]
    lines_total, valid = map(int, got[1][0].split())
    assert lines_total == 82 and 200 < valid < 80 * 4  # 80 sets + 2 header lines; Table 4.4 missing ranges
    assert got[1][1] == str(sorted(f"{a}/T1" for a in ("ekf-normal", "ekf-separated", "ekf-robust", "ekf-separated-robust",
                                                       "rts", "batch", "batch-selfcal", "selfloc")))
    assert got[1][2] == "True"
    assert got[2] == ["False ['ekf-normal/T1']", "True"]
    assert got[3][0] == "['ingest/quarantine', 'ingest/ranges', 'stamp/ranges']"
    assert got[3][1] == "True" and got[3][2] == "m | estimate time (UWB clock)" and got[3][3] == "True"
    assert got[4] == ["['t', 'x', 'y', 'z'] True True", "True"]
    assert got[5] == ["ros2.mcap True"]
    assert got[6] == ["StageInputError True"]
    assert (tmp_path / "sim-small" / "artifacts" / "export" / "ros2.mcap").exists()


def test_estimate_validates_shapes():
    import numpy as np
    import pytest

    import uwbloc.api as ub

    with pytest.raises(ValueError, match="anchors"):
        ub.estimate("ekf-normal", np.arange(3.0), np.ones((3, 4)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="t has shape"):
        ub.estimate("ekf-normal", np.arange(2.0), np.ones((3, 4)), np.zeros((4, 2)))
    from uwbloc.errors import UwblocError

    with pytest.raises(UwblocError, match="unknown localization algorithm"):
        ub.estimate("nope", np.arange(3.0), np.ones((3, 4)), np.zeros((4, 2)))
