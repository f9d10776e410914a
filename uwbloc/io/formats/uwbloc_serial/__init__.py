"""Reader of the uwbloc serial log, format ``uwbloc-serial`` (docs/raw-log-format.md).

Two paths, one result:

- the **fast path** (:mod:`.fast`) works on whole chunks of the file with numpy: it finds
  line ends, separators and checksums for all lines at once and parses the D records of
  the common shape (``D,t,tag,seq,node=mm,...*HH``, printable ASCII, fields of bounded
  length);
- the **exact path** (:mod:`.grammar`, :func:`parse_line`) parses one line at a time with
  the full grammar and gives every rejected line its reason code. The fast path never
  rejects a line: whatever it cannot prove well-formed goes to the exact path.

Both feed a :class:`~uwbloc.io.formats._rangelog.LineBatch` (:mod:`.chunker`); the checks
that need the experiment or other lines (unknown tag/node, absurd distance, duplicated
line, time going backwards) run once on it (:mod:`uwbloc.io.formats._rangelog`, called by
:mod:`.reader`); T records become distances in :mod:`.twr`. ``parse(..., fast=False)``
runs the exact path on every line; the tests check that both give identical results.

The file is read in chunks (``chunk_bytes``), so memory is the output columns plus one
chunk's temporaries, not the whole file.

Numbers: a time ``123.456`` is read as ``123456 / 10**3`` in float64 (both exact, the
division correctly rounded: identical to ``float("123.456")``); distances are integer
millimetres, ``distance_m = mm / 1000``.

This module is the format's entry point: the registered reader :func:`read` and the public
names (:func:`parse`, :func:`parse_line`, :class:`Reject`, ``DEFAULT_MAX_DISTANCE_M``).
"""

from __future__ import annotations

from uwbloc.io.formats import ParsedLog, range_reader
from uwbloc.io.formats.uwbloc_serial.grammar import HEADER_PREFIX, VERSION, Reject, parse_line, xor
from uwbloc.io.formats.uwbloc_serial.reader import DEFAULT_CHUNK, JIT_MIN_BYTES, parse
from uwbloc.options.ingest import DEFAULT_MAX_DISTANCE_M, ingest_options
from uwbloc.options.twr import twr_options

__all__ = ["DEFAULT_CHUNK", "DEFAULT_MAX_DISTANCE_M", "HEADER_PREFIX", "JIT_MIN_BYTES", "SEGMENT_LINES",
           "STREAM_MIN_BYTES", "VERSION", "Reject", "parse", "parse_line", "read", "xor"]

# read() looks these up here when it is called (tests/test_hostile.py sets them)
STREAM_MIN_BYTES = 32 << 20   # read(): from this size on the columns come in parts (ingest memory)
SEGMENT_LINES = 1 << 16       # lines per part: ~0.1 GB of working set; 2^18 held 0.3 GB more at 10^6 sets


@range_reader("uwbloc-serial", keys=())
def read(raw, exp) -> ParsedLog:
    """``[[raw]] format = "uwbloc-serial"``; options: ``max_distance_m`` (else ``[ingest]``)."""
    o = ingest_options(exp, raw)

    def twr():
        return twr_options(exp)

    seg = SEGMENT_LINES if raw.file.stat().st_size >= STREAM_MIN_BYTES else None
    return parse(raw.file, exp.anchor_ids(), o["tags"], o["max_distance_m"], twr=twr, fast=o["fast"],
                 segment_lines=seg)
