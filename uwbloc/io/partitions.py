"""Partitions inside a stage: a stage killed half-way resumes from its last complete partition.

A stage that works in independent units (localize: one tag) keeps each unit's results in
``<stage dir>/.parts/<fingerprint[:16]>/<key>/`` while it runs: tables as Parquet, arrays
as ``.npy`` files, and ``part.json`` written **last** (every file atomically), so a unit
is complete exactly when its ``part.json`` exists. A later run with the same fingerprint
(same inputs, parameters and code) reads the complete units instead of computing them
again; a folder of any other fingerprint is removed when the store opens, and so is
everything when the run is forced. The stage then assembles its declared outputs from the
units, and the runner removes ``.parts`` once the stage's summary is written, so a finished
stage folder holds only what its summary lists.

These are intermediate files of one machine's run, not artifacts: written without
compression for speed, read back only by the same code (the fingerprint includes it), and
**without fsync**: a process killed at any moment leaves every renamed file whole (the kernel
holds what was written), and ``part.json`` lists each file of its unit with its size, so a
unit whose files a power cut or an OS crash left short (or missing) is not taken as complete
and is computed again. An fsync per file cost 4 ms on this machine's ext4: 5.9 s of a 35 s
localize run on the 100-tag 10^5-set slice (1507 of them, 15 files a tag).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from uwbloc.io.atomic import atomic_path

PARTS_DIR = ".parts"
MARK = "part.json"
_FILES = "_files"   # the key of part.json that lists the unit's files and sizes


class PartitionStore:
    """The units of one stage run (``resume=False``: start from none)."""

    def __init__(self, stage_dir: Path, fingerprint: str, resume: bool = True):
        self.root = Path(stage_dir) / PARTS_DIR
        self.dir = self.root / fingerprint[:16]
        if self.root.is_dir():
            for d in self.root.iterdir():
                if d != self.dir or not resume:
                    _remove(d)

    @classmethod
    def attach(cls, stage_dir: Path, name: str) -> "PartitionStore":
        """The store folder ``name`` of an open store (a worker computing some of its units):
        nothing is removed."""
        st = cls.__new__(cls)
        st.root = Path(stage_dir) / PARTS_DIR
        st.dir = st.root / name
        return st

    def folder(self, key: str) -> Path:
        if not key or "/" in key or key.startswith("."):
            raise ValueError(f"bad partition key {key!r}")
        return self.dir / key

    def scratch(self, name: str) -> Path:
        """A folder for the run's scratch files (``uwbloc.io.spill``), beside the units: removed
        with them, never taken for one (unit keys do not start with a dot)."""
        if not name or "/" in name:
            raise ValueError(f"bad scratch name {name!r}")
        return self.dir / f".{name}"

    def done(self, key: str) -> dict[str, Any] | None:
        """The unit's ``part.json`` document when it is complete (every file it lists there,
        at its size), else None."""
        d = self.folder(key)
        try:
            doc = json.loads((d / MARK).read_text())
            files = doc.pop(_FILES)
            if any((d / name).stat().st_size != size for name, size in files.items()):
                return None
        except (OSError, ValueError, KeyError, AttributeError, TypeError):
            return None
        return doc

    def commit(self, key: str, doc: dict[str, Any]) -> None:
        """Mark the unit complete (after every other file of it is written): ``part.json``
        with the unit's files and their sizes."""
        d = self.folder(key)
        files = {e.name: e.stat().st_size for e in os.scandir(d) if e.is_file() and not e.name.startswith(".")
                 and e.name != MARK} if d.is_dir() else {}
        if _FILES in doc:
            raise ValueError(f"a partition document may not use the key {_FILES!r}")
        with atomic_path(d / MARK, fsync=False) as tmp:
            tmp.write_text(json.dumps({**doc, _FILES: files}, sort_keys=True, default=_plain))

    def write_table(self, key: str, name: str, table: pa.Table) -> None:
        with atomic_path(self.folder(key) / f"{name}.parquet", fsync=False) as tmp:
            pq.write_table(table, tmp, compression="none")

    def read_table(self, key: str, name: str) -> pa.Table:
        with pq.ParquetFile(self.folder(key) / f"{name}.parquet") as f:
            return f.read()

    def save_arrays(self, key: str, arrays: dict[str, np.ndarray]) -> None:
        """Numeric arrays by name (``name.npy`` each; names as the caller makes them, no ``/``)."""
        for name, a in arrays.items():
            with atomic_path(self.folder(key) / f"{name}.npy", fsync=False) as tmp, open(tmp, "wb") as f:
                np.save(f, np.asarray(a), allow_pickle=False)

    def has_array(self, key: str, name: str) -> bool:
        return (self.folder(key) / f"{name}.npy").is_file()

    def load_array(self, key: str, name: str) -> np.ndarray:
        return np.load(self.folder(key) / f"{name}.npy", allow_pickle=False)


def _plain(o: Any) -> Any:
    """numpy scalars and arrays as the Python values the stage summary's JSON writes for them."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        p.unlink(missing_ok=True)


def remove_all(stage_dir: Path) -> None:
    """Remove a stage folder's partitions (the runner, once the stage's summary is written)."""
    p = Path(stage_dir) / PARTS_DIR
    if p.exists() or p.is_symlink():
        _remove(p)
