"""uwbloc.core.groups.group_rows against the per-key equality filter it replaces."""

from __future__ import annotations

import numpy as np
import pytest

from uwbloc.core.groups import factorize, group_rows


def _naive(*keys):
    cols = [np.asarray(k) for k in keys]
    out = []
    for key in dict.fromkeys(zip(*(c.tolist() for c in cols))):
        m = np.ones(len(cols[0]), bool)
        for c, v in zip(cols, key):
            m &= c == v
        out.append((key, np.nonzero(m)[0]))
    return out


@pytest.mark.parametrize("seed", range(5))
def test_same_groups_same_order_as_filtering_each_key(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 400))
    tag = np.array([f"T{int(i):03d}" for i in rng.integers(0, 17, n)], dtype=object)
    node = np.array([f"A{int(i)}" for i in rng.integers(0, 9, n)], dtype=object)
    for keys in ((tag,), (tag, node), (node, tag)):
        got, want = group_rows(*keys), _naive(*keys)
        assert [k for k, _ in got] == [k for k, _ in want]
        assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(got, want))
        assert all(type(x) is str for k, _ in got for x in k)      # the keys are the columns' values
    assert sum(len(g) for _, g in group_rows(tag, node)) == n


def test_edges():
    assert group_rows(np.array([], dtype=object)) == []
    (k, rows), = group_rows(np.array(["a", "a"], dtype=object))
    assert k == ("a",) and rows.tolist() == [0, 1]
    ints = group_rows(np.array([3, 1, 3, 2]))
    assert [(k, r.tolist()) for k, r in ints] == [((3,), [0, 2]), ((1,), [1]), ((2,), [3])]
    assert all(type(k[0]) is int for k, _ in ints)
    with pytest.raises(ValueError, match="different lengths"):
        group_rows(np.array(["a"]), np.array(["a", "b"]))
    with pytest.raises(ValueError, match="at least one"):
        group_rows()


@pytest.mark.parametrize("seed", range(3))
def test_factorize_is_np_unique_with_inverse(seed):
    rng = np.random.default_rng(seed)
    col = np.array([f"{'AT'[int(i) % 2]}{int(i)}" for i in rng.integers(0, 40, 500)], dtype=object)
    for c in (col, col.astype(str), rng.integers(-5, 5, 300)):
        u, inv = factorize(c)
        wu, winv = np.unique(c, return_inverse=True)
        assert u.tolist() == wu.tolist() and np.array_equal(inv, winv.reshape(-1)) and inv.dtype == np.int64
    u, inv = factorize(np.array([], dtype=object))
    assert len(u) == 0 and len(inv) == 0


def test_first_seen_is_the_order_of_first_appearance():
    from uwbloc.core.groups import first_seen

    col = np.array([5, 2, 5, 9, 2, 0, 9])
    assert first_seen(col).tolist() == list(dict.fromkeys(col.tolist())) == [5, 2, 9, 0]
    assert first_seen(np.zeros(0, np.int64)).tolist() == []
