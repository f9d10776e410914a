"""Seeded fuzzing of every line-format reader (issue 17): zero crashes, zero accounting
mismatches, exact quarantine bytes, zero invalid accepted values. The long run (>= 10,000
logs) is ``make fuzz`` (bench/bench_fuzz.py); this one takes seconds."""

from __future__ import annotations

import numpy as np

from uwbloc import fuzz
from uwbloc.io.formats import ParsedLog
from uwbloc.io.formats import _rules


def test_fuzz_every_format(tmp_path):
    n = 3 * 9 * 11    # 297 logs: 33 per format
    t = fuzz.run(n, tmp_path, seed0=17_000, ingest_every=11)
    d = t.as_dict()
    assert t.logs == n and set(t.by_format) == set(fuzz.FORMATS)
    assert min(t.by_format.values()) == n // len(fuzz.FORMATS)
    assert t.ingest_runs >= 20   # every 11th log (not those refused whole) through the real ingest stage
    assert t.bad() == 0, d["failures"]
    assert (t.crashes, t.accounting_mismatches, t.quarantine_mismatches, t.invalid_accepted, t.ingest_failures) \
        == (0, 0, 0, 0, 0)
    # the hostile cases reached the bounds (not only easy rejections)
    for reason in ("line_too_long", "time_out_of_range", "time_backwards", "duplicate_line"):
        assert t.reasons[reason] > 0, (reason, d["reasons"])
    assert t.refused < n // 5   # refusals (clear whole-file errors) stay the exception


def test_fuzz_is_deterministic():
    assert fuzz.make_case(123) == fuzz.make_case(123)
    assert fuzz.make_case(123)[2] != fuzz.make_case(124)[2]


def _log(data: bytes, valid, dist, quarantine=(), t=None) -> ParsedLog:
    n = len(dist)
    cols = {"valid": np.asarray(valid, bool), "distance_m": np.asarray(dist, float),
            "t_package": np.asarray(t if t is not None else [1.0] * n, float), "line": np.arange(2, 2 + n),
            "slot": np.ones(n, np.int16), "n_slots": np.ones(n, np.int16)}
    total = _rules.count_lines(data)
    return ParsedLog(cols, list(quarantine), total, n, {"header": total - n - len(quarantine)})


def test_checker_catches_what_it_must():
    """The checks can fail: a NaN/absurd valid range, a wrong count, altered quarantine bytes."""
    data = b"h\nl1\nl2\r\nl3\n"
    assert fuzz.check_log(_log(data, [1, 1], [1.0, 2.0], [(4, b"l3", "x", None)]), data) == []
    assert fuzz.check_log(_log(data, [1, 1], [np.nan, 2.0], [(4, b"l3", "x", None)]), data)
    assert fuzz.check_log(_log(data, [1, 1], [1e11, 2.0], [(4, b"l3", "x", None)]), data)
    assert fuzz.check_log(_log(data, [1, 1], [-1.0, 2.0], [(4, b"l3", "x", None)]), data)
    assert fuzz.check_log(_log(data, [1, 1], [1.0, 2.0], [(4, b"l3", "x", None)], t=[1e10, 1.0]), data)
    assert not fuzz.check_log(_log(data, [0, 1], [np.nan, 2.0], [(4, b"l3", "x", None)]), data)
    # quarantine bytes must be exact (here the CR of a CRLF line dropped)
    assert fuzz.check_log(_log(data, [1], [1.0], [(3, b"l2", "x", None), (4, b"l3", "x", None)]), data)
    bad = _log(data, [1, 1], [1.0, 2.0], [(4, b"l3", "x", None)])
    bad.lines_total += 1
    assert any(p.startswith("accounting") for p in fuzz.check_log(bad, data))


def test_line_rule():
    assert _rules.count_lines(b"") == 0 and _rules.split_lines(b"") == []
    assert _rules.count_lines(b"\n") == 1 and _rules.split_lines(b"\n") == [b""]
    assert _rules.split_lines(b"a\r\nb\rc\nd") == [b"a\r", b"b\rc", b"d"]
    assert _rules.count_lines(b"a\r\nb\rc\nd") == 3
    for data in (b"x", b"x\n", b"\r\r\r", b"a\n\nb\n\n"):
        assert _rules.count_lines(data) == len(_rules.split_lines(data))
    assert _rules.content(b"a\r") == b"a" and _rules.content(b"a\r\r") == b"a\r"


def test_validity_rule():
    r = _rules.range_reasons([1.0, np.nan, np.inf, -np.inf, -0.5, 0.0, 500.0, 500.001, 1e17], 500.0).tolist()
    assert r == [None, "missing", "nonfinite_range", "nonfinite_range", "negative_distance", None, None,
                 "absurd_distance", "absurd_distance"]
    v = np.ones(3, bool)
    reasons = [None, None, "x"]
    assert _rules.enforce_valid_ranges(v, np.array([np.nan, 3.0, 1e11]), reasons, 500.0) == 2
    assert v.tolist() == [False, True, False] and reasons == ["nonfinite_range", None, "absurd_distance"]
