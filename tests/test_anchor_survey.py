"""Anchor self-survey (issue 14): anchor positions from anchor-to-anchor ranges against the
Cramer-Rao bound on simulations, with 0, 1 and 2 known anchors, clean and with 5 % garbage rows."""

from __future__ import annotations

import numpy as np
import pytest

from uwbloc.core import anchor_survey as asv

IDS = ["A", "B", "C", "D", "E", "F"]
TRUE = np.array([[0.0, 0.0], [18.0, 1.0], [17.0, 14.0], [1.0, 13.0], [9.0, -1.0], [8.0, 15.0]])
SIGMA = 0.05
RUNS = 100


def simulate_rows(rng, per_pair: int = 10, garbage: float = 0.0, heights=None):
    """Every anchor pair ranged ``per_pair`` times (Gaussian noise SIGMA); a fraction
    ``garbage`` of the rows replaced by uniform junk in [0.5, 30] m."""
    pairs = [(a, b) for a in range(len(IDS)) for b in range(a + 1, len(IDS))]
    i = np.repeat([p[0] for p in pairs], per_pair)
    j = np.repeat([p[1] for p in pairs], per_pair)
    diff = TRUE[i] - TRUE[j]
    dz2 = 0.0 if heights is None else (np.asarray(heights)[i] - np.asarray(heights)[j]) ** 2
    d = np.sqrt(np.sum(diff * diff, axis=1) + dz2) + rng.normal(0, SIGMA, len(i))
    g = rng.random(len(i)) < garbage
    d[g] = rng.uniform(0.5, 30.0, int(g.sum()))
    return i, j, d, g


CASES = [  # (known anchors, garbage fraction, allowed ratio to the bound)
    ([], 0.0, 1.5), (["C"], 0.0, 1.5), (["C", "E"], 0.0, 1.5),
    ([], 0.05, 2.0), (["C"], 0.05, 2.0), (["C", "E"], 0.05, 2.0),
]


@pytest.mark.parametrize("known_ids,garbage,limit", CASES, ids=[f"{len(k)}known-{g}" for k, g, _ in CASES])
def test_anchor_errors_at_the_bound(known_ids, garbage, limit):
    known = {k: tuple(TRUE[IDS.index(k)]) for k in known_ids}
    ref = asv.to_convention_frame(TRUE, IDS, known)  # the truth in the survey's frame
    for k in known_ids:
        assert np.allclose(ref[IDS.index(k)], TRUE[IDS.index(k)])
    i, j, _, _ = simulate_rows(np.random.default_rng(0))
    bound = np.sqrt(np.trace(asv.crb(IDS, ref, i, j, SIGMA, known), axis1=1, axis2=2))
    free = bound > 0
    assert free.sum() == len(IDS) - max(len(known_ids), 1)  # the origin (0 known) is fixed too
    err2 = np.zeros(len(IDS))
    rejected = caught = 0
    for m in range(RUNS):
        i, j, d, g = simulate_rows(np.random.default_rng(1000 + m), garbage=garbage)
        r = asv.survey(IDS, i, j, d, sigma=None, known=known)  # sigma estimated from the residuals
        err2 += np.sum((r.positions - ref) ** 2, axis=1)
        assert r.extras["rows_used"] + r.extras["rows_rejected"] + r.extras["rows_invalid"] == len(d)
        rejected += r.extras["rows_rejected"]
        caught += int(np.sum(~r.used & g))
        for k in known_ids:
            assert tuple(r.positions[IDS.index(k)]) == known[k]
    rmse = np.sqrt(err2 / RUNS)
    ratio = rmse[free] / bound[free]
    assert np.all(ratio < limit), (known_ids, garbage, ratio)
    assert np.all(ratio > 0.7), ratio  # and not suspiciously below the bound
    if garbage:
        # the junk rows far from the truth are the rejected ones (a junk value can land near the truth)
        assert caught >= 0.8 * rejected > 0


def test_frame_convention_zero_known():
    i, j, d, _ = simulate_rows(np.random.default_rng(5))
    r = asv.survey(IDS, i, j, d, sigma=SIGMA)
    assert r.frame == "origin-axis-side"
    assert tuple(r.positions[0]) == (0.0, 0.0) and r.positions[1, 1] == 0.0 and r.positions[1, 0] > 0
    assert r.positions[2, 1] > 0
    # distances are frame-free: they match the truth's
    D = np.linalg.norm(r.positions[:, None] - r.positions[None], axis=2)
    Dt = np.linalg.norm(TRUE[:, None] - TRUE[None], axis=2)
    assert np.max(np.abs(D - Dt)) < 0.05


def test_heights_and_bad_rows():
    h = np.array([2.5, 2.4, 2.6, 0.3, 2.5, 2.55])
    i, j, d, _ = simulate_rows(np.random.default_rng(7), heights=h)
    d[:3] = [np.nan, -1.0, 0.0]  # unusable rows are counted, not used
    r = asv.survey(IDS, i, j, d, sigma=SIGMA, known={"A": (0.0, 0.0), "B": (18.0, 1.0), "C": (17.0, 14.0)},
                   heights=h)
    assert r.extras["rows_invalid"] == 3 and not r.used[:3].any()
    assert np.max(np.linalg.norm(r.positions - TRUE, axis=1)) < 0.05
    with pytest.raises(ValueError, match="do not connect"):
        asv.survey(IDS, [0, 1], [1, 2], [5.0, 5.0])
    with pytest.raises(ValueError, match="not among the anchors"):
        asv.survey(IDS, i, j, d, known={"Z": (0.0, 0.0)})


def test_survey_command_on_a_mixed_log(tmp_path):
    """A long-format log with a tag's ranges and, mixed in, the anchors' ranges to each other
    (5 % garbage): ``uwbloc survey`` with 2 known anchors recovers the others."""
    import json

    import pyarrow.parquet as pq

    from conftest import run_cli, run_cli_inprocess

    rng = np.random.default_rng(3)
    lines = ["t,tag,anchor,d"]
    t = 0.0
    for k in range(40):  # a tag at the centre, ranged every 0.5 s
        t += 0.5
        for a, p in zip(IDS, TRUE):
            lines.append(f"{t:.3f},robot,{a},{np.linalg.norm(p - [9.0, 7.0]) + rng.normal(0, SIGMA):.4f}")
    i, j, d, g = simulate_rows(rng, per_pair=8, garbage=0.05)
    for n, (a, b, v) in enumerate(zip(i, j, d)):
        lines.append(f"{30 + 0.01 * n:.3f},{IDS[a]},{IDS[b]},{v:.4f}")
    (tmp_path / "log.csv").write_text("\n".join(lines) + "\n")
    # anchors file: A, B known; the others with rough guesses (known = false after import edit)
    (tmp_path / "anchors.csv").write_text("id,x,y\n" + "".join(f"{a},{p[0]},{p[1]}\n" for a, p in zip(IDS, TRUE)))
    exp = tmp_path / "exp"
    run_cli("import", "csv", tmp_path / "log.csv", exp, "--set", "time=t", "--set", "tag=tag", "--set", "anchor=anchor",
            "--set", "range=d", "--set", "anchors=anchors.csv")
    run_cli_inprocess("ingest", exp, "-q")   # in this process; the import and the survey are real processes
    p = run_cli("survey", exp, "--known", "A", "--known", "B")
    assert "frame two-known-side" in " ".join(p.stdout.split())
    s = json.loads((exp / "artifacts" / "survey" / "summary.json").read_text())
    assert s["rows"] == len(d) and s["rows_used"] + s["rows_rejected"] + s["rows_invalid"] == len(d)
    assert s["rows_rejected"] >= int(0.8 * g.sum())
    for a, pt in zip(IDS, TRUE):
        assert np.hypot(*(np.array(s["positions"][a]) - pt)) < 5 * max(s["std_m"][a], 0.01), a
    tab = pq.read_table(exp / "artifacts" / "survey" / "anchors.parquet")
    assert tab.schema.field("x").metadata[b"unit"] == b"m"
    rows = pq.read_table(exp / "artifacts" / "survey" / "rows.parquet")
    assert rows.num_rows == len(d) and sum(rows.column("used").to_pylist()) == s["rows_used"]
    assert "[[anchors]]" in s["toml"]
    p = run_cli_inprocess("survey", exp, "--known", "Z", check=False)   # in this process
    assert p.returncode == 2 and "known anchor 'Z'" in p.stderr
    # the same log through the chain: the anchors' rows are not localized as tags, and said so
    run_cli_inprocess("run", exp, "--until", "localize", "-q")   # in this process
    loc = json.loads((exp / "artifacts" / "localize" / "summary.json").read_text())
    assert loc["tags"] == ["robot"] and loc["anchor_to_anchor_ranges"] == len(d)
    assert any("anchor-to-anchor" in w and "uwbloc survey" in w for w in loc["warnings"]), loc["warnings"]
