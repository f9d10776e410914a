"""Rows grouped by key columns, in O(n log n).

``[(key, np.nonzero(col == key)[0]) for key in dict.fromkeys(col.tolist())]`` compares the
whole column once per distinct key: with 100 tags x 8 anchors that is 800 passes over every
range of a building-day (score's range residuals took 83 of 85 s on 10^5 sets that way).
:func:`group_rows` gives the same groups, in the same order, from one stable sort. numpy has
no group-by of its own (polars and pandas have, but return their own frames and key types,
and the callers here hold numpy columns of Python strings); this is the usual unique-codes +
stable argsort + split, with the unique codes from :func:`factorize` (hashing, not sorting,
the strings: numpy sorts an object column by Python comparisons, 32 s for the 10^7 tag and
anchor ids of a 10^6-set building-day).
"""

from __future__ import annotations

import numpy as np


def factorize(col: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(col, return_inverse=True)``: (the sorted distinct values, each row's index
    into them), so the codes order as the values do. An object column (Python strings) is
    coded by hashing, in one pass, and only its distinct values are sorted."""
    col = np.asarray(col)
    if col.dtype != object:
        uniq, inv = np.unique(col, return_inverse=True)
        return uniq, inv.reshape(-1).astype(np.int64, copy=False)
    seen: dict = {}
    first = np.fromiter((seen.setdefault(v, len(seen)) for v in col.tolist()), np.int64, len(col))
    keys = list(seen)
    order = sorted(range(len(keys)), key=keys.__getitem__)
    rank = np.empty(len(keys), np.int64)
    rank[order] = np.arange(len(keys))
    uniq = np.empty(len(keys), dtype=object)
    uniq[:] = [keys[i] for i in order]
    return uniq, rank[first]


def first_seen(codes: np.ndarray) -> np.ndarray:
    """The distinct values of an integer column in order of first appearance."""
    uniq, first = np.unique(np.asarray(codes), return_index=True)
    return uniq[np.argsort(first, kind="stable")]


def factorize_coded(codes: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`factorize` of ``values[codes]`` (``values`` distinct: a dictionary column's codes
    and values), sorting only the values the codes use."""
    codes = np.asarray(codes, np.int64)
    used = np.flatnonzero(np.bincount(codes, minlength=len(values)))
    order = sorted(range(len(used)), key=lambda i: values[used[i]])
    uniq = np.empty(len(used), dtype=object)
    uniq[:] = [values[used[i]] for i in order]
    rank = np.zeros(len(values), np.int64)
    rank[used[order]] = np.arange(len(used))
    return uniq, rank[codes]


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
        uniq, inv = factorize(c)
        combo = combo * len(uniq) + inv
    order = np.argsort(combo, kind="stable")
    groups = np.split(order, np.flatnonzero(np.diff(combo[order])) + 1)
    groups.sort(key=lambda g: g[0])           # first appearance (each group's first row is its smallest)
    return [(tuple(c[g[0]].item() if hasattr(c[g[0]], "item") else c[g[0]] for c in cols), g) for g in groups]
