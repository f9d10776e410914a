"""Importers: turn another lab's recording into a uwbloc experiment folder.

An importer writes ``experiment.toml`` (and nothing else of size: raw files are
referenced in place, never copied) for one recording. Each module here defines
``IMPORTER = Importer(...)``; ``uwbloc import KIND SRC OUT`` runs one, and
``uwbloc import-datasets DATASETS DATA`` runs every importer's ``shared`` list over
``../shared/datasets`` (that is what ``make all`` does when the datasets are present).
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from uwbloc.errors import UwblocError


@dataclass
class Importer:
    kind: str
    help: str
    # run(src, out, options) -> list of experiment folders written
    run: Callable[[Path, Path, dict[str, Any]], list[Path]]
    # shared(datasets_dir) -> [(src, out_name, options)] for the copies in ../shared/datasets
    shared: Callable[[Path], list[tuple[Path, str, dict[str, Any]]]] | None = None


def importers() -> dict[str, Importer]:
    out = {}
    for m in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        mod = importlib.import_module(f"uwbloc.importers.{m.name}")
        imp = getattr(mod, "IMPORTER", None)
        if imp is not None:
            out[imp.kind] = imp
    return out


def get_importer(kind: str) -> Importer:
    imps = importers()
    if kind not in imps:
        raise UwblocError(f"unknown source kind {kind!r}; known: {', '.join(sorted(imps)) or '(none)'}")
    return imps[kind]
