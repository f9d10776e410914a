"""Safe file-name components for identifiers that come from data or configs.

Tag, anchor and algorithm ids are read from logs and ``experiment.toml`` files; any of them
may hold ``../../OUTSIDE/PWNED``, a NUL, a newline, a Windows device name or 1 MB of text.
Whenever such an id becomes part of a file name, pass it through :func:`safe_name`:

>>> safe_name("T1")
'T1'
>>> safe_name("ekf-normal")
'ekf-normal'
>>> safe_name("../../../OUTSIDE/PWNED")          # doctest: +ELLIPSIS
'OUTSIDE-PWNED_...'

The rule (documented in docs/ingest.md, "Identifiers in file names"):

* A *plain* id is kept as it is: 1-64 characters of ``[A-Za-z0-9._-]``, starting with a
  letter or digit, not ending with ``.``, not a Windows device name (``CON``, ``NUL``,
  ``COM1``, ...) and not itself of the hashed form below.
* Any other id becomes ``<slug>_<h>``: ``slug`` is a readable ASCII rendering (runs of other
  characters become ``-``, at most 40 characters, ``id`` when nothing readable is left) and
  ``h`` is the first 16 hex digits of the SHA-256 of the id's UTF-8 bytes.

So the result is never empty, ``.`` or ``..``, never holds ``/``, ``\\`` or NUL, never starts
with ``.`` or ``-``, is at most 64 characters long, and is deterministic.
It is collision-free: plain ids map to themselves and never end in ``_<16 hex>`` (an id of that
shape is hashed too), and two hashed ids only meet if their 64-bit SHA-256 prefixes do.
(Ids differing only in letter case stay distinct names; on a case-insensitive file system
they would share a file.)

Written by hand because the well-known slug libraries (python-slugify, pathvalidate) are
lossy (``a/b`` and ``a-b`` give the same name) and so not collision-free.
"""

from __future__ import annotations

import hashlib
import re
import unicodedata
from pathlib import Path

from uwbloc.errors import UwblocError

__all__ = ["safe_name", "is_plain_name", "check_inside", "UnsafePathError"]

_PLAIN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
_HASHED_SHAPE = re.compile(r".*_[0-9a-f]{16}")
_UNSAFE_RUN = re.compile(r"[^A-Za-z0-9._-]+")
_WINDOWS_DEVICES = frozenset(
    ["CON", "PRN", "AUX", "NUL", "CONIN$", "CONOUT$"]
    + [f"COM{i}" for i in range(10)] + [f"LPT{i}" for i in range(10)])
SLUG_MAX = 40
HASH_HEX = 16


def is_plain_name(identifier: str) -> bool:
    """True when :func:`safe_name` keeps ``identifier`` unchanged."""
    if not isinstance(identifier, str) or not _PLAIN.fullmatch(identifier):
        return False
    if identifier.endswith("."):
        return False
    if identifier.split(".")[0].upper() in _WINDOWS_DEVICES:
        return False
    return not _HASHED_SHAPE.fullmatch(identifier)


def safe_name(identifier: str) -> str:
    """Map any identifier (tag, anchor, algorithm, ...) to a safe file-name component.

    Deterministic and collision-free (see the module docstring for the exact rule). Never
    returns ``''``, ``'.'``, ``'..'`` or a string holding a path separator. Accepts ids with
    lone surrogates (text decoded with ``surrogateescape``).
    """
    if not isinstance(identifier, str):
        raise TypeError(f"safe_name expects a str, got {type(identifier).__name__}")
    if is_plain_name(identifier):
        return identifier
    raw = identifier.encode("utf-8", "surrogatepass")
    digest = hashlib.sha256(raw).hexdigest()[:HASH_HEX]
    ascii_text = unicodedata.normalize("NFKD", identifier[:4 * SLUG_MAX]).encode("ascii", "ignore").decode()
    slug = _UNSAFE_RUN.sub("-", ascii_text).strip("._-")[:SLUG_MAX].strip("._-")
    return f"{slug or 'id'}_{digest}"


class UnsafePathError(UwblocError):
    """A stage tried to write a file that does not resolve inside its own folder."""


def check_inside(root: str | Path, path: str | Path) -> Path:
    """Return ``path`` (relative paths taken below ``root``) if it resolves inside ``root``.

    Symlinks are followed (an existing link inside ``root`` pointing elsewhere is refused),
    ``..`` components and absolute paths that leave ``root`` are refused, and so are ``root``
    itself and names holding NUL. Raises :class:`UnsafePathError` with both paths named.
    """
    root = Path(root)
    p = root / path
    if "\x00" in str(p):
        raise UnsafePathError(f"refusing to write {str(p)!r}: the name holds a NUL byte")
    real_root = root.resolve()
    real = p.resolve()
    if real == real_root or real_root not in real.parents:
        raise UnsafePathError(f"refusing to write {p}: it resolves to {real}, outside the stage folder {real_root} "
                              f"(a file name built from data must go through uwbloc.io.safe_names.safe_name)")
    return p
