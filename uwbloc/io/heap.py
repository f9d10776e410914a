"""Giving freed memory back to the system, so that a long run's peak RSS is one piece's or one
stage's, not what earlier pieces and stages left behind (issue 13: the peak stays flat).

Two allocators keep what they free: glibc's malloc (numpy's arrays, Python's large objects,
the set-up threads' arenas) and Arrow's pool (``mimalloc`` in the pinned pyarrow: Parquet
buffers, tables). Neither library returns free pages on its own at the points where a stage
knows that a big working set is gone, so this module asks them: ``malloc_trim(0)`` (glibc has
no Python binding; ``ctypes`` is the standard way to call it) and Arrow's
``MemoryPool.release_unused``. Where the C library has no ``malloc_trim`` (not glibc) the
first does nothing.
"""

from __future__ import annotations

import ctypes
import gc

_MALLOC_TRIM = None


def trim() -> None:
    """glibc's ``malloc_trim(0)``: free heap pages (all arenas) back to the system."""
    global _MALLOC_TRIM
    if _MALLOC_TRIM is None:
        try:
            _MALLOC_TRIM = ctypes.CDLL(None).malloc_trim
        except (OSError, AttributeError):   # not glibc
            _MALLOC_TRIM = False
    if _MALLOC_TRIM:
        _MALLOC_TRIM(0)


def release() -> None:
    """Between stages: collect cycles, then hand Arrow's and malloc's free pages back."""
    gc.collect()
    import pyarrow as pa  # lazy: this module is imported by code that may never touch Arrow
    pa.default_memory_pool().release_unused()
    trim()
