"""Ground-truth CSV format ``uwbloc-truth`` (what ``uwbloc simulate`` writes).

A header line naming the columns, then one row per truth sample::

    t,x,y,z,vx,vy,vz[,qx,qy,qz,qw]
    1.000000,0.000000,0.000000,0.000000,1.000000,1.000000,0.000000

- ``t``: seconds in the ground-truth clock; strictly increasing.
- ``x, y, z``: position of the tracked body (m); ``vx, vy, vz``: its velocity (m/s),
  optional as a group; ``qx, qy, qz, qw``: orientation quaternion rotating body-frame
  vectors into the world frame, optional as a group.
- Lines starting with ``#`` and blank lines are comments. Any other malformed line is an
  error naming the file and line (ground truth is reference data: it is never repaired).

:func:`write_truth_csv` writes the format with fixed formatting (same input, same bytes).
"""

from __future__ import annotations

import io
import re
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from uwbloc.errors import UwblocError
from uwbloc.io.atomic import write_bytes
from uwbloc.io.formats import Truth, truth_reader

FORMAT = "uwbloc-truth"
POS = ("t", "x", "y", "z")
VEL = ("vx", "vy", "vz")
QUAT = ("qx", "qy", "qz", "qw")


def format_truth_csv(truth: Truth, decimals: int = 6) -> bytes:
    """The file's bytes for ``truth`` (velocity and quaternion columns when present)."""
    n = len(truth.t)
    cols = [np.asarray(truth.t, float).reshape(n, 1), np.asarray(truth.pos, float).reshape(n, 3)]
    names = list(POS)
    if truth.vel is not None:
        cols.append(np.asarray(truth.vel, float).reshape(n, 3))
        names += VEL
    if truth.quat is not None:
        cols.append(np.asarray(truth.quat, float).reshape(n, 4))
        names += QUAT
    a = np.hstack(cols)
    if not np.isfinite(a).all():
        raise ValueError("truth values must be finite")
    a = np.where(a == 0.0, 0.0, a)  # no "-0.000000"
    fmt = f"%.{decimals}f"
    lines = [",".join(names)]
    lines += [",".join(fmt % v for v in row) for row in a]
    text = "\n".join(lines) + "\n"
    return text.replace(f"-{0:.{decimals}f}", f"{0:.{decimals}f}").encode("ascii")


def write_truth_csv(path: str | Path, truth: Truth, decimals: int = 6) -> None:
    """Write ``truth`` atomically in the ``uwbloc-truth`` format."""
    write_bytes(path, format_truth_csv(truth, decimals))


def read_truth_csv(path: str | Path) -> Truth:
    """Read a ``uwbloc-truth`` file; raise :class:`UwblocError` naming file and line on bad input."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("ascii")
    except FileNotFoundError:
        raise UwblocError(f"{path}: ground-truth file not found") from None
    except UnicodeDecodeError as e:
        raise UwblocError(f"{path}: not ASCII text at byte {e.start}") from None
    fast = _parse_fast(text)
    if fast is not None:
        return _truth(path, *fast)
    header: list[str] | None = None
    rows: list[list[float]] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        fields = [f.strip() for f in line.split(",")]
        if header is None:
            header = fields
            problem = _header_problem(header)
            if problem:
                raise UwblocError(f"{path}:{lineno}: {problem}")
            continue
        if len(fields) != len(header):
            raise UwblocError(f"{path}:{lineno}: expected {len(header)} fields, got {len(fields)}")
        try:
            vals = [float(f) for f in fields]
        except ValueError:
            raise UwblocError(f"{path}:{lineno}: not a number in {line[:80]!r}") from None
        if not all(np.isfinite(vals)):
            raise UwblocError(f"{path}:{lineno}: non-finite value in {line[:80]!r}")
        rows.append(vals)
    if header is None or not rows:
        raise UwblocError(f"{path}: no ground-truth rows")
    return _truth(path, header, np.array(rows, dtype=float))


def _header_problem(header: list[str]) -> str | None:
    """What is wrong with a header line's column names, or None."""
    missing = [c for c in POS if c not in header]
    if missing:
        return f"header must name columns t,x,y,z; missing {','.join(missing)}"
    for group in (VEL, QUAT):
        have = [c for c in group if c in header]
        if have and len(have) != len(group):
            return f"columns {','.join(group)} must come together"
    if len(set(header)) != len(header):
        return "duplicated column name in header"
    return None


def _parse_fast(text: str) -> tuple[list[str], np.ndarray] | None:
    """(header, rows) of a well-formed file through numpy's C reader (``np.loadtxt``: the same
    correctly rounded floats as ``float()``), or None for anything else: the line-by-line
    parser then reads it and names the file and line of what is wrong. A day's truth is
    ~10^6 lines per tag, 0.6 s a tag line by line. The text goes to numpy a block of lines at
    a time: a day's 864 000 lines as one list of lines, one joined string and the reader's
    buffer took about 400 MB at once."""
    header: list[str] | None = None
    parts = []
    for block in _line_blocks(text):
        lines = block.splitlines()
        if header is None:
            for i, raw in enumerate(lines):
                line = raw.strip()
                if line and not line.startswith("#"):
                    break
            else:
                continue
            header = [f.strip() for f in line.split(",")]
            if _header_problem(header):
                return None
            lines = lines[i + 1:]
        body = "\n".join(lines)
        if _COMMENT_INSIDE.search(body):   # np.loadtxt would cut "1,2 # x" at the '#'; the rules refuse it
            return None
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")   # "input contained no data": a block of comments or blank lines
                a = np.loadtxt(io.StringIO(body), delimiter=",", comments="#", ndmin=2, dtype=float)
        except ValueError:
            return None
        if a.shape[0]:
            if a.shape[1] != len(header) or not np.isfinite(a).all():
                return None
            parts.append(a)
    if header is None or not parts:
        return None
    return header, parts[0] if len(parts) == 1 else np.concatenate(parts)


TEXT_BLOCK = 1 << 22   # characters per block of a truth file handed to np.loadtxt (about 50 000 lines)


def _line_blocks(text: str) -> Iterator[str]:
    """``text`` in blocks of about ``TEXT_BLOCK`` characters, each ending just after a ``\\n`` (or
    at the end): no line spans two blocks, so splitting each into lines gives the whole's lines."""
    chars = TEXT_BLOCK
    lo = 0
    while lo < len(text):
        nl = text.find("\n", lo + chars)
        hi = len(text) if nl < 0 else nl + 1
        yield text[lo:hi]
        lo = hi


_COMMENT_INSIDE = re.compile(r"^[ \t]*[^#\s][^\n]*#", re.M)


def _truth(path: Path, header: list[str], a: np.ndarray) -> Truth:
    col = {c: i for i, c in enumerate(header)}
    t = a[:, col["t"]]
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        raise UwblocError(f"{path}: time not strictly increasing at data row {int(bad[0]) + 2}")
    pos = a[:, [col[c] for c in ("x", "y", "z")]]
    vel = a[:, [col[c] for c in VEL]] if "vx" in col else None
    quat = a[:, [col[c] for c in QUAT]] if "qx" in col else None
    return Truth(t=t, pos=pos, quat=quat, vel=vel, extras={"format": FORMAT, "file": str(path)})


@truth_reader(FORMAT, keys=())
def read_uwbloc_truth(gt, exp=None) -> Truth:
    """Registered reader: ``[ground_truth] format = "uwbloc-truth"``."""
    return read_truth_csv(gt.file)
