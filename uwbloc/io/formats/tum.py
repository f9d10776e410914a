"""Ground-truth format "tum": TUM RGB-D trajectory files (``t x y z qx qy qz qw``).

One pose per line, whitespace separated, ``#`` starts a comment; time in seconds,
position in metres, orientation as a unit quaternion (x y z w) rotating body-frame
vectors into the world frame (the TUM convention, and :class:`Truth`'s).

Bad lines are not dropped silently: each is counted in ``Truth.extras["rejected"]`` as
(line number, reason); so are samples whose time does not increase. A file with fewer
than two good samples is an error. :func:`write_tum` writes the same format (used by
``uwbloc score`` to export associated pairs for evo).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from uwbloc.config import Section
from uwbloc.errors import UwblocError
from uwbloc.io import atomic
from uwbloc.io.formats import Truth, truth_reader


def finish_truth(path: Path, t: list[float], pos: list[list[float]], quat: list[list[float]] | None,
                 vel: list[list[float]] | None, lines: list[int], rejected: list[tuple[int, str]],
                 lines_total: int, skipped: dict[str, int]) -> Truth:
    """Common tail of the truth readers: order checks, counted rejections, Truth."""
    t_a = np.asarray(t, float)
    keep = np.ones(len(t_a), bool)
    last = -np.inf
    for i, ti in enumerate(t_a):  # keep the first of non-increasing times; count the others
        if not ti > last:
            keep[i] = False
            rejected.append((lines[i], "time_not_increasing"))
        else:
            last = ti
    if keep.sum() < 2:
        raise UwblocError(f"{path}: ground truth needs at least 2 valid samples with increasing time; "
                          f"found {int(keep.sum())} ({len(rejected)} lines rejected"
                          + (f", first: line {rejected[0][0]}: {rejected[0][1]}" if rejected else "") + ")")
    q = None
    if quat is not None:
        q = np.asarray(quat, float)[keep]
        nq = np.linalg.norm(q, axis=1, keepdims=True)
        q = q / nq
    v = np.asarray(vel, float)[keep] if vel is not None else None
    rejected.sort()
    return Truth(t=t_a[keep], pos=np.asarray(pos, float).reshape(-1, 3)[keep], quat=q, vel=v,
                 extras={"file": str(path), "lines_total": lines_total, "samples": int(keep.sum()),
                         "rejected": rejected, "skipped": skipped})


@truth_reader("tum", keys=())
def read_tum(gt, exp=None) -> Truth:
    path = Path(gt.file) if not isinstance(gt, (str, Path)) else Path(gt)
    if exp is not None and getattr(gt, "options", None):
        Section(exp.config_path, "ground_truth", gt.options).check_unknown()
    if not path.exists():
        raise UwblocError(f"ground truth file {path} does not exist")
    t: list[float] = []
    pos: list[list[float]] = []
    quat: list[list[float]] = []
    lines: list[int] = []
    rejected: list[tuple[int, str]] = []
    skipped = {"comment": 0, "blank": 0}
    n = 0
    with open(path, "rb") as f:
        for n, raw in enumerate(f, start=1):
            s = raw.decode("utf-8", "replace").strip()
            if not s:
                skipped["blank"] += 1
                continue
            if s.startswith("#"):
                skipped["comment"] += 1
                continue
            parts = s.replace(",", " ").split()
            if len(parts) != 8:
                rejected.append((n, f"expected 8 fields (t x y z qx qy qz qw), got {len(parts)}"))
                continue
            try:
                vals = [float(p) for p in parts]
            except ValueError:
                rejected.append((n, "non-numeric field"))
                continue
            if not all(np.isfinite(vals)):
                rejected.append((n, "non-finite value"))
                continue
            qn = float(np.linalg.norm(vals[4:8]))
            if qn < 1e-9:
                rejected.append((n, "zero quaternion"))
                continue
            t.append(vals[0])
            pos.append(vals[1:4])
            quat.append(vals[4:8])
            lines.append(n)
    return finish_truth(path, t, pos, quat, None, lines, rejected, n, skipped)


def format_tum(t: np.ndarray, pos: np.ndarray, quat: np.ndarray | None = None) -> str:
    """TUM text; numbers with 17 significant digits (round-trips float64 exactly). Without
    ``quat`` every row ends in the identity quaternion, written once as text ("0 0 0 1", what
    %.17g gives for 0.0 and 1.0)."""
    return "".join(_tum_blocks(t, pos, quat))


def _tum_blocks(t: np.ndarray, pos: np.ndarray, quat: np.ndarray | None, rows: int = 1 << 16) -> Iterator[str]:
    """:func:`format_tum`'s text a block of ``rows`` lines at a time: a building-day track's
    864 000 rows as Python lists and strings at once were about 300 MB."""
    t = np.asarray(t, float)
    pos = np.asarray(pos, float).reshape(-1, 3)
    if quat is None:
        cols, fmt = [t, pos], " ".join(["%.17g"] * 4) + " 0 0 0 1\n"
    else:
        cols, fmt = [t, pos, np.asarray(quat, float)], " ".join(["%.17g"] * 8) + "\n"
    yield "# timestamp tx ty tz qx qy qz qw\n"
    for lo in range(0, len(t), rows):
        yield "".join([fmt % tuple(r) for r in np.column_stack([c[lo:lo + rows] for c in cols]).tolist()])


def write_tum(path: str | Path, t: np.ndarray, pos: np.ndarray, quat: np.ndarray | None = None) -> None:
    """:func:`format_tum`'s text, written atomically a block at a time."""
    with atomic.atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8", newline="") as f:
        for text in _tum_blocks(t, pos, quat):
            f.write(text)
