"""Rows grouped by key columns, in O(n log n).

``[(key, np.nonzero(col == key)[0]) for key in dict.fromkeys(col.tolist())]`` compares the
whole column once per distinct key: with 100 tags x 8 anchors that is 800 passes over every
range of a building-day (score's range residuals took 83 of 85 s on 10^5 sets that way).
:func:`group_rows` gives the same groups, in the same order, from one stable sort. numpy has
no group-by of its own (polars and pandas have, but return their own frames and key types,
and the callers here hold numpy columns of Python strings); this is the usual unique-codes +
stable argsort + split.
"""

from __future__ import annotations

import numpy as np


def group_rows(*keys: np.ndarray) -> list[tuple[tuple, np.ndarray]]:
    """``[(key tuple, row indices)]`` for each distinct combination of ``keys`` (equal-length
    columns of comparable, sortable values, e.g. strings), in order of first appearance; the
    row indices of a group are increasing. Exactly what filtering each key by equality gives."""
    if not keys:
        raise ValueError("group_rows needs at least one key column")
    cols = [np.asarray(k) for k in keys]
    n = len(cols[0])
    if any(len(c) != n for c in cols):
        raise ValueError("group_rows: key columns of different lengths")
    if n == 0:
        return []
    combo = np.zeros(n, dtype=np.int64)
    for c in cols:
        uniq, inv = np.unique(c, return_inverse=True)
        combo = combo * len(uniq) + inv.reshape(-1)
    order = np.argsort(combo, kind="stable")
    groups = np.split(order, np.flatnonzero(np.diff(combo[order])) + 1)
    groups.sort(key=lambda g: g[0])           # first appearance (each group's first row is its smallest)
    return [(tuple(c[g[0]].item() if hasattr(c[g[0]], "item") else c[g[0]] for c in cols), g) for g in groups]
