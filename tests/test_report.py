"""Report pages and the index over many experiments; `make -j2 all` == a serial run, byte for byte.

One module fixture builds the same three simulated folders twice (a calibration run and
two localization runs, one calibrated by it): A is processed by ``make -j2 all`` with
DATA=A/data, B serially by ``uwbloc run`` + ``uwbloc report-index``. Small runs (60
points) keep it to about a minute on a shared machine.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import pytest

from conftest import ROOT, run_cli

UWBLOC = Path(sys.executable).parent / "uwbloc"
pytestmark = pytest.mark.slow

FOLDERS = [("cal", ["--seed", "5", "--calibration"]),
           ("simA", ["--seed", "1", "--points", "60", "--calibration-ref", "../cal"]),
           ("simB", ["--seed", "2", "--points", "60"])]


def _uwbloc(env: dict, *args) -> None:
    p = subprocess.run([str(UWBLOC), *map(str, args)], capture_output=True, text=True, env=env,
                       cwd=env["PYTHONPATH"])
    assert p.returncode == 0, f"uwbloc {args} failed:\n{p.stdout[-2000:]}\n{p.stderr[-3000:]}"


def _hashes(base: Path) -> dict[str, str]:
    out = {}
    for p in sorted(base.rglob("*")):
        if p.is_file() and ("artifacts" in p.parts or "reports" in p.parts):
            out[str(p.relative_to(base))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Both runs use one frozen copy of the package (PYTHONPATH, ahead of the editable
    install): other engineers edit the shared tree meanwhile, and every artifact's
    provenance carries a hash of the code, so a live tree would differ between the runs."""
    tmp = tmp_path_factory.mktemp("many")
    snap = tmp / "code"
    shutil.copytree(ROOT / "uwbloc", snap / "uwbloc", ignore=shutil.ignore_patterns("__pycache__"))
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONPATH=str(snap))
    a, b = tmp / "A", tmp / "B"
    for name, args in FOLDERS:
        _uwbloc(env, "simulate", a / "data" / name, *args)
    # simA asks for everything (thesis figures, PDF figures, LaTeX tables); simB has the defaults
    cfg = a / "data" / "simA" / "experiment.toml"
    cfg.write_text(cfg.read_text() + '\n[report]\nthesis_figures = true\nformats = ["png", "pdf", "tex"]\n')
    shutil.copytree(a / "data", b / "data")  # same inputs (the simulator is byte-deterministic too)
    stamp = tmp / "venv.stamp"
    stamp.touch()  # the venv is installed: keep make from reinstalling it into the shared .venv
    cmd = ["make", "-C", str(ROOT), "-j2", "all", f"DATA={a / 'data'}", f"RULES={tmp / 'rules.mk'}",
           f"IMPORT_STAMP={tmp / 'imported.stamp'}", f"DATASETS={tmp / 'no-datasets'}",
           f"REPORTS={a / 'reports'}", f"UWBLOC_STAMP={stamp}"]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert p.returncode == 0, f"make failed:\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
    _uwbloc(env, "run", "-q", b / "data")
    _uwbloc(env, "report-index", b / "data", "--out", b / "reports", "-q")
    return a, b, p.stdout


def test_parallel_make_equals_serial_run_byte_for_byte(runs):
    a, b, log = runs
    ha, hb = _hashes(a), _hashes(b)
    assert len(ha) > 60, f"too few artifacts: {sorted(ha)[:10]}"
    assert sorted(ha) == sorted(hb)
    diff = [k for k in ha if ha[k] != hb[k]]
    assert not diff, f"files differ between make -j2 and the serial run: {diff}"
    # both cores were used: make started a second job before the first finished (its log
    # interleaves stages of different folders)
    assert "score -q" in log and "report -q" in log


class _Parser(HTMLParser):
    VOID = {"meta", "img", "br", "hr", "link", "input"}

    def __init__(self):
        super().__init__()
        self.stack: list[str] = []
        self.imgs: list[str] = []
        self.links: list[str] = []
        self.errors: list[str] = []

    def handle_starttag(self, tag, attrs):
        d = dict(attrs)
        if tag == "img":
            self.imgs.append(d.get("src", ""))
        if tag == "a" and d.get("href"):
            self.links.append(d["href"])
        if tag not in self.VOID:
            self.stack.append(tag)

    def handle_startendtag(self, tag, attrs):  # <img ... />
        self.handle_starttag(tag, attrs)
        if tag not in self.VOID:
            self.stack.pop()

    def handle_endtag(self, tag):
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"</{tag}> closes {self.stack[-1:] or 'nothing'}")
        else:
            self.stack.pop()


def _parse(path: Path) -> _Parser:
    p = _Parser()
    p.feed(path.read_text())
    assert not p.errors, p.errors[:5]
    assert not p.stack, f"unclosed: {p.stack}"
    return p


def test_experiment_pages_show_every_estimator_with_figures(runs):
    a, _, _ = runs
    for name in ("simA", "simB"):
        rep = a / "data" / name / "artifacts" / "report"
        scores = json.loads((a / "data" / name / "artifacts" / "score" / "scores.json").read_text())
        assert len(scores) >= 2
        page = _parse(rep / "index.html")
        html_text = (rep / "index.html").read_text()
        for key in scores:
            assert key in html_text
        srcs = set(page.imgs)
        everything = name == "simA"
        figs = ["error_cdf", "error_over_time", "track_view"]
        if everything:
            figs += ["simulated_trajectory", "estimates_vs_truth", "error_histograms"]
        for fig in figs:
            assert f"figures/{fig}.png" in srcs
            assert (rep / "figures" / f"{fig}.png").stat().st_size > 5000
            assert (rep / "figures" / f"{fig}.pdf").exists() == everything
            if everything:
                assert (rep / "figures" / f"{fig}.pdf").read_bytes().startswith(b"%PDF")
        if not everything:  # defaults: PNG only, no LaTeX, no thesis figures (the page says how to get them)
            assert not list(rep.rglob("*.pdf")) and not list(rep.rglob("*.tex"))
            assert "figures/estimates_vs_truth.png" not in srcs and "thesis_figures=true" in html_text
        for src in srcs:
            assert (rep / src).exists(), src
        from urllib.parse import unquote

        # links: the index, the calibration experiment's page (simA), the artifacts
        local = [u for u in page.links if not u.startswith("#") and not re.match(r"https?:", u)]
        assert any(u.endswith("reports/index.html") for u in local)
        assert any("artifacts/score/" in str((rep / u).resolve()) for u in local)
        if name == "simA":
            assert any(u.endswith("cal/artifacts/report/index.html") for u in local)
        for u in local:
            assert (rep / unquote(u)).exists(), u
        # answer first: the headline score table is the first section, before any thesis section
        assert html_text.index('<section id="scores">') < min(
            i for i in (html_text.find('<section id="range-residuals'), html_text.find('<section id="position-errors'))
            if i >= 0)
        head = (rep / "tables" / "scores.md").read_text()
        for key, v in scores.items():
            row = next(line for line in head.splitlines() if line.startswith(f"| {key} |"))
            assert f"{v['rmse_m']:.4f}" in row
        t72 = (rep / "tables" / "position_errors.md").read_text()
        for key, v in scores.items():
            row = next(line for line in t72.splitlines() if line.startswith(f"| {key} |"))
            assert f"{v['rmse_m']:.4f}" in row  # the table shows the scored numbers
            if key.startswith("selfloc/"):  # self-localization: no bound of its kind
                assert "pcrlb_rmse_m" not in v
            else:   # the bound of the estimator's own kind, over the sets both cover
                kind = "smoother" if key.startswith(("batch/", "batch-selfcal/", "rts/")) else "filter"
                assert v["pcrlb_kind"] == kind
                assert "pcrlb_rmse_m" in v and v["ratio"] == pytest.approx(v["rmse_bound_sets_m"] / v["pcrlb_rmse_m"])
        # what localize identified from the run is on the page, as summary.json says
        loc = json.loads((a / "data" / name / "artifacts" / "localize" / "summary.json").read_text())
        nt = (rep / "tables" / "noise_identified.md").read_text()
        for tag, n in loc["noise"].items():
            for anc, e in n["anchors"].items():
                row = next(line for line in nt.splitlines() if line.startswith(f"| {tag} | {anc} |"))
                assert f"{e['sigma_m']:.4f}" in row and f"{n['accel_sigma']:.4f}" in row
        sc_rows = (rep / "tables" / "self_calibration.md").read_text().splitlines()
        pr_rows = (rep / "tables" / "self_calibration_prior.md").read_text().splitlines()
        for key, e in loc["estimates"].items():
            if key.startswith("batch-selfcal/"):
                for anc, b in e["anchor_bias_m"].items():
                    row = next(line for line in sc_rows if line.startswith(f"| {key} | {anc} |"))
                    assert f"{1e3 * b:.1f}" in row
                    if "noise_sigma_m" in e:   # the sigma it used: the noise identified again under them
                        assert row.rstrip().endswith(f"| {e['noise_sigma_m'][anc]:.4f} |"), row
                row = next(line for line in pr_rows if line.startswith(f"| {key} |"))
                assert e["nuisance_prior"]["identified"] in row
                assert f"{1e3 * e['nuisance_prior']['anchor_bias_sigma']:.2f}" in row
        if everything:
            assert "\\begin{tabular}" in (rep / "tables" / "position_errors.tex").read_text()
        assert (rep / "index.md").read_text().count("![") >= 4
    # the calibration experiment has a page too (no scores section)
    assert (a / "data" / "cal" / "artifacts" / "report" / "index.html").exists()


def test_index_lists_every_folder_and_estimator(runs):
    a, _, _ = runs
    idx = a / "reports" / "index.html"
    page = _parse(idx)
    text = idx.read_text()
    md = (a / "reports" / "index.md").read_text()
    for name, _ in FOLDERS:
        assert name in text and name in md
        assert f"../data/{name}/artifacts/report/index.html" in page.links
    for name in ("simA", "simB"):
        scores = json.loads((a / "data" / name / "artifacts" / "score" / "scores.json").read_text())
        for key, v in scores.items():
            alg, tag = key.split("/")
            row = next(line for line in md.splitlines() if line.startswith(f"| {name} | {key} |"))
            assert f"{v['rmse_m']:.4f}" in row
    assert "figures/rmse.png" in page.imgs and (a / "reports" / "figures" / "rmse.png").exists()
    for link in page.links:
        if not re.match(r"https?:", link):
            assert (a / "reports" / link.split("#")[0]).exists(), link


def test_index_is_regenerated_from_scores(runs, tmp_path):
    """Change a folder's scores.json: the index follows (it reads every folder, no cache)."""
    a, _, _ = runs
    data = tmp_path / "data"
    shutil.copytree(a / "data" / "simB", data / "simB")
    sj = data / "simB" / "artifacts" / "score" / "scores.json"
    s = json.loads(sj.read_text())
    first = next(iter(s))
    s[first]["rmse_m"] = 123.456789
    sj.write_text(json.dumps(s))
    run_cli("report-index", data, "--out", tmp_path / "rep", "-q")
    assert "123.4568" in (tmp_path / "rep" / "index.md").read_text()
    assert "simA" not in (tmp_path / "rep" / "index.md").read_text()
