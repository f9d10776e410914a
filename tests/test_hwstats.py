"""Thesis 4.3 reproduced: Table 4.3 -> P(n) (Eqs. 4.3-4.9), Table 4.4 -> totals (Eqs. 4.10/4.11),
maximal sampling rates (Eqs. 4.1/4.2); and Table 4.3 through the real CLI (ingest .. report).

The thesis numbers are fixtures only (tests/fixtures/table43.csv holds the 15 printed rows
of Table 4.3; a leading '-' in the extracted text is strike-through residue, not a sign).
"""

from __future__ import annotations

import json
import shutil
from fractions import Fraction
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from uwbloc.core import hwstats
from uwbloc.io.formats.table43_csv import parse as parse_table43

FIXTURE = Path(__file__).parent / "fixtures" / "table43.csv"
ANCHORS = ["1", "2", "3", "4", "5"]

# Table 4.4 (thesis), n = 0..5
TABLE_4_4_BEFORE = [0.155, 0.155, 0.310, 0.075, 0.190, 0.115]
TABLE_4_4_AFTER = [0.025, 0.035, 0.025, 0.035, 0.380, 0.500]


def _table43_counts():
    res = parse_table43(FIXTURE, ANCHORS, "T1")
    assert res.lines_accepted == 15 and not res.quarantine
    c = res.columns
    return hwstats.valid_counts(np.asarray(c["set_index"]), np.asarray(c["valid"])), res


def test_table43_obtained_rate_from_the_data():
    counts, _ = _table43_counts()
    assert len(counts) == 15
    p = hwstats.obtained_rate(counts, 5)
    # computed from the printed rows: P(5), P(4), P(3), P(2), P(1), P(0)
    got = [Fraction(round(x * 15), 15) for x in p[::-1]]
    assert got == [Fraction(5, 15), Fraction(6, 15), Fraction(2, 15), Fraction(1, 15), Fraction(1, 15), 0]
    np.testing.assert_allclose(p[::-1], [5 / 15, 6 / 15, 2 / 15, 1 / 15, 1 / 15, 0], atol=1e-15)
    # The text (Eqs. 4.4/4.5) says P(5) = 6/15 and P(4) = 5/15: it lists sample 12 among the
    # complete sets, but sample 12's dist5 is NaN in the table. Record the discrepancy:
    text_p5, text_p4 = Fraction(6, 15), Fraction(5, 15)
    assert counts[11] == 4                      # sample 12 (index 11): 4 valid distances
    assert text_p5 - Fraction(1, 15) == Fraction(5, 15) and text_p4 + Fraction(1, 15) == Fraction(6, 15)
    # moving sample 12 to "complete" gives exactly the text's numbers
    c2 = counts.copy()
    c2[11] = 5
    p2 = hwstats.obtained_rate(c2, 5)
    np.testing.assert_allclose(p2[5], float(text_p5))
    np.testing.assert_allclose(p2[4], float(text_p4))


def test_table44_totals_need_the_division_by_n():
    before = hwstats.total_obtained_rate(TABLE_4_4_BEFORE)
    after = hwstats.total_obtained_rate(TABLE_4_4_AFTER)
    assert round(before, 3) == 0.467            # the text prints 0.463 (prose) and 0.465 (Eq. 4.10)
    assert round(after, 3) == 0.842             # Eq. 4.11
    # Eqs. 4.10/4.11 as printed (sum n P(n), without / N) would give 2.335 and 4.21
    np.testing.assert_allclose(np.dot(np.arange(6), TABLE_4_4_BEFORE), 2.335)
    np.testing.assert_allclose(np.dot(np.arange(6), TABLE_4_4_AFTER), 4.21)
    # the table's rows are distributions (sum to 1)
    np.testing.assert_allclose(sum(TABLE_4_4_BEFORE), 1.0)
    np.testing.assert_allclose(sum(TABLE_4_4_AFTER), 1.0)


def test_sampling_intervals_of_table43_and_eqs_4_1_4_2():
    _, res = _table43_counts()
    si = np.asarray(res.columns["set_index"])
    t = np.asarray(res.columns["t_package"])[np.r_[True, si[1:] != si[:-1]]]
    iv = hwstats.intervals(t)
    st = hwstats.interval_stats(iv)
    assert st.n_intervals == 14
    assert st.min_s == pytest.approx(3.282 - 2.691)
    assert st.mean_s == pytest.approx(9.305 / 14)
    assert st.max_rate_hz == pytest.approx(14 / 9.305)
    # Eqs. 4.1/4.2: f = 1 / mean interval
    assert round(hwstats.interval_stats(np.array([2.8276])).max_rate_hz, 4) == 0.3537
    assert round(hwstats.interval_stats(np.array([0.6753])).max_rate_hz, 4) == 1.4808
    edges, frac = hwstats.interval_histogram(iv, bin_s=0.05)
    assert frac.sum() == pytest.approx(1.0)
    assert np.all(np.diff(edges) == pytest.approx(0.05))


def test_intervals_never_span_streams():
    t = np.array([0.0, 1.0, 2.0, 100.0, 100.5])
    iv = hwstats.intervals(t, np.array(["a", "a", "a", "b", "b"]))
    np.testing.assert_allclose(iv, [1.0, 1.0, 0.5])


def test_obtained_rate_rejects_impossible_counts():
    with pytest.raises(ValueError):
        hwstats.obtained_rate(np.array([0, 6]), 5)


EXPERIMENT = """
[experiment]
name = "table43"
kind = "localization"
description = "The 15 printed rows of thesis Table 4.3"
{anchors}
[[raw]]
file = "table43.csv"
format = "table43-csv"
"""


def _exp(tmp_path: Path) -> Path:
    d = tmp_path / "table43"
    d.mkdir()
    shutil.copy(FIXTURE, d / "table43.csv")
    pos = [(0, 0), (5, 0), (0, 5), (5, 5), (2, 7)]
    anchors = "".join(f'[[anchors]]\nid = "{a}"\nx = {x}\ny = {y}\n' for a, (x, y) in zip(ANCHORS, pos))
    (d / "experiment.toml").write_text(EXPERIMENT.format(anchors=anchors))
    return d


def test_table43_through_the_cli(tmp_path, cli):
    d = _exp(tmp_path)
    # the thesis' figures, PDF and LaTeX are drawn on request (issue 12)
    cli("run", d, "-q", "--set", "report.thesis_figures=true", "--set", 'report.formats=["png", "pdf", "tex"]')
    s = json.loads((d / "artifacts/ingest/summary.json").read_text())
    assert (s["lines_total"], s["lines_accepted"], s["lines_rejected"], s["sets"]) == (16, 15, 0, 15)
    assert s["ranges"] == 75 and s["ranges_valid"] == 5 * 5 + 6 * 4 + 2 * 3 + 2 + 1
    r = pq.read_table(d / "artifacts/ingest/ranges.parquet")
    assert r.column("node").to_pylist()[:5] == ANCHORS
    assert r.column("distance_m").to_pylist()[:5] == [1.151, 4.742, 5.775, 7.269, 5.923]
    rep = d / "artifacts/report"
    md = (rep / "tables/ranges_obtained_rate.md").read_text()
    row = md.strip().splitlines()[-1]
    assert row == "| 0.000 | 0.067 | 0.067 | 0.133 | 0.400 | 0.333 | 0.773 |"
    tex = (rep / "tables/ranges_obtained_rate.tex").read_text()
    assert "0.400 & 0.333 & 0.773" in tex and "\\begin{tabular}" in tex
    md42 = (rep / "tables/sampling_intervals.md").read_text()
    assert "| table43.csv [T1] | 15 | 0.5910 | 0.6646 | 1.5046 |" in md42
    for f in ("sampling_intervals_histogram", "ranges_obtained_rate"):
        assert (rep / f"figures/{f}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert (rep / f"figures/{f}.pdf").read_bytes()[:5] == b"%PDF-"
    assert "Hardware statistics" in (rep / "index.md").read_text()
