"""Atomic file writes: write to a temporary file in the same folder, fsync, rename.

A process killed at any moment leaves either the old file or the new one, never half
of one. Temporary files are named ``.<name>.tmp-<pid>-<n>`` so a later run can clean
up leftovers (:func:`clean_temporaries`).
"""

from __future__ import annotations

import contextlib
import itertools
import os
from collections.abc import Iterator
from pathlib import Path

_counter = itertools.count()


def temp_path_for(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{next(_counter)}")


@contextlib.contextmanager
def atomic_path(path: str | Path, fsync: bool = True) -> Iterator[Path]:
    """Yield a temporary path; on success it is fsynced and renamed onto ``path``.

    ``fsync=False`` (a run's own scratch that it can tell is whole, ``uwbloc.io.partitions``):
    renamed without the fsync. A killed process still leaves the old file or the whole new one
    (the kernel holds what was written); only a power cut or an OS crash can leave a short one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path_for(path)
    try:
        yield tmp
        if fsync:
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: str | Path, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def clean_temporaries(folder: str | Path) -> int:
    """Remove temporaries left by a killed run below ``folder``; return how many."""
    n = 0
    folder = Path(folder)
    if not folder.exists():
        return 0
    for p in folder.rglob(".*.tmp-*"):
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
            n += 1
    return n
