"""``uwbloc results-table``: the estimator x recording table and the README block."""

from __future__ import annotations

import json


def _write(d, name, scores, windows=None):
    p = d / name / "artifacts" / "score"
    p.mkdir(parents=True)
    (p / "scores.json").write_text(json.dumps(scores))
    if windows is not None:
        (p / "windows.json").write_text(json.dumps(windows))


def _s(rmse, med=0.01, p95=0.02, mx=0.05, n=10):
    return {"rmse_m": rmse, "median_m": med, "p95_m": p95, "max_m": mx, "n": n}


def test_table_and_readme_block(tmp_path, cli_either):
    data = tmp_path / "data"
    _write(data, "real-lias-fast", {"ekf-normal/t0": _s(0.05), "ekf-normal/t1": _s(0.04), "ekf-normal/t2": _s(0.06, mx=0.2),
                                    "rigid-rts/t0": _s(0.03), "rigid-rts/t1": _s(0.04), "rigid-rts/t2": _s(0.05)})
    _write(data, "real-hanyang-nlos", {"ekf-robust/tag": _s(0.5)},
           {"ekf-robust/tag": [{"rmse_m": 0.4, "n": 30, "max_m": 0.9, "median_m": 0.3, "p95_m": 0.8, "t0": 1, "t1": 2}]})
    _write(data, "sim-default", {"ekf-normal/T1": _s(9.0)})           # not a real recording: left out
    readme = tmp_path / "README.md"
    readme.write_text("# x\nbefore\n<!-- results:begin -->\nold table\n<!-- results:end -->\nafter\n")
    cli_either("results-table", data, "--readme", readme)
    text = readme.read_text()
    assert text.startswith("# x\nbefore\n<!-- results:begin -->\n") and text.endswith("<!-- results:end -->\nafter\n")
    assert "old table" not in text and "sim-default" not in text and "9.000" not in text
    rows = [ln for ln in text.splitlines() if ln.startswith("| real-")]
    fast = [r for r in rows if "real-lias-fast" in r and "whole run" in r]
    assert any("rigid-rts (mean of 3 tags) | 0.040 |" in r and "| * |" in r for r in fast)
    assert any("ekf-normal (mean of 3 tags) | 0.050 |" in r and "| 0.200 |" in r for r in fast)
    win = [r for r in rows if "real-hanyang-nlos" in r and "| window |" in r]
    assert len(win) == 1 and "0.400" in win[0] and "LS 0.98 / ESKF 0.94" in win[0]
    # published figures appear once per recording, on its window row
    assert sum("LS 0.98" in r for r in rows) == 1
    # idempotent: running again gives the same file
    cli_either("results-table", data, "--readme", readme)
    assert readme.read_text() == text


def test_missing_markers_is_an_error(tmp_path, cli_either):
    (tmp_path / "data").mkdir()
    readme = tmp_path / "README.md"
    readme.write_text("# no markers\n")
    p = cli_either("results-table", tmp_path / "data", "--readme", readme, check=False)
    assert p.returncode == 2 and "results:begin" in p.stderr
    assert readme.read_text() == "# no markers\n"
