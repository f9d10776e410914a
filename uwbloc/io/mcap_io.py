"""MCAP recordings: JSON-encoded messages with JSON Schemas, zstd chunks, summary + index.

Every stage writes its MCAP through :class:`Recording`, which

- takes schemas only from :mod:`uwbloc.schemas` (Foxglove well-known or uwbloc's own),
- writes to a temporary file and renames it on success (atomic, like every artifact),
- records uwbloc's version and schema version in an MCAP metadata record,
- pre-encodes with a compact ``json.dumps`` (no NaN: NaN and inf become null).

Time: ``log_time`` in integer nanoseconds. MCAP times are unsigned, so stage times in
seconds (which may be relative) are mapped with :func:`to_ns` (negative times clamp to 0).

The writer is the Foxglove SDK's (``foxglove.open_mcap``: the Rust ``mcap`` crate behind a thin
Python binding), reading stays with the ``mcap`` package. The stages write up to 800 000
messages per recording (LIAS fast: localize 745 000, score 797 000); the pure-Python
``mcap.writer.Writer`` spends about 5-8 us per message in Python (a Message dataclass, the
chunk builder's index, eight struct.pack calls), which was 10-15 s of each LIAS chain. The
SDK writer takes about 0.9 us per message from Python. It is run so that a file's bytes
depend only on what was written:

- one private ``foxglove.Context`` per recording, so no other sink (a live WebSocket server
  in the same process) sees its channels, and no other recording's channels reach this file;
- single-threaded zstd (``compression_threads=0``): multi-threaded zstd frames depend on the
  thread count, which differs between machines;
- channel and schema ids are numbered per file by the writer (1, 2, ... in registration
  order), sequence numbers per channel from 1, publish time = log time.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from uwbloc import __version__
from uwbloc.io.atomic import atomic_path
from uwbloc.schemas import SCHEMA_VERSION
from uwbloc.schemas.channels import CHANNEL_SCHEMAS
from uwbloc.schemas.foxglove import WELL_KNOWN


def to_ns(t_s: float) -> int:
    return max(0, int(round(t_s * 1e9)))


def _clean(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    return o


def encode(msg: dict[str, Any]) -> bytes:
    try:
        return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()
    except ValueError:  # NaN/inf somewhere: replace by null (slow path, rare)
        return json.dumps(_clean(msg), separators=(",", ":"), allow_nan=False).encode()


def schema_for(name: str) -> dict[str, Any]:
    if name in WELL_KNOWN:
        return WELL_KNOWN[name]
    if name in CHANNEL_SCHEMAS:
        return CHANNEL_SCHEMAS[name]
    raise KeyError(f"no schema named {name!r} in uwbloc.schemas")


class Recording:
    """Context manager writing one MCAP file atomically.

    >>> with Recording(path, stage="ingest") as rec:
    ...     rec.write("/ranges/T1", "uwbloc.RangeSet", t_ns, msg)
    ...     rec.write_many(t_ns_list, ("/ranges/T2", "uwbloc.RangeSet", encoded_msgs))
    """

    def __init__(self, path: str | Path, stage: str, metadata: dict[str, str] | None = None):
        self.path = Path(path)
        self.stage = stage
        self.metadata = {"uwbloc_version": __version__, "schema_version": SCHEMA_VERSION, "stage": stage}
        self.metadata.update({k: str(v) for k, v in (metadata or {}).items()})
        self._schemas: dict[str, Any] = {}
        self._channels: dict[str, Any] = {}
        self.count = 0

    def __enter__(self) -> "Recording":
        import foxglove   # lazy: the SDK's native module (0.03 s) is paid only by commands that record
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions  # lazy: the SDK, only for commands that record

        self._ctx = atomic_path(self.path)
        tmp = self._ctx.__enter__()
        self._context = foxglove.Context()
        opts = MCAPWriteOptions(compression=MCAPCompression.Zstd, compression_threads=0, profile="")
        self._w = foxglove.open_mcap(str(tmp), allow_overwrite=True, context=self._context, writer_options=opts)
        return self

    def channel(self, topic: str, schema_name: str):
        """The native channel's ``log(data, log_time_ns, None)`` for ``topic`` (created on first use)."""
        log = self._channels.get(topic)
        if log is not None:
            return log
        from foxglove import Channel, Schema  # lazy: the SDK, only for commands that record (__enter__ loaded it)

        if schema_name not in self._schemas:
            self._schemas[schema_name] = Schema(name=schema_name, encoding="jsonschema",
                                                data=json.dumps(schema_for(schema_name)).encode())
        ch = Channel(topic, schema=self._schemas[schema_name], message_encoding="json", context=self._context)
        log = self._channels[topic] = ch.base.log
        return log

    def write(self, topic: str, schema_name: str, log_time_ns: int, msg: dict[str, Any] | bytes) -> None:
        log = self._channels.get(topic) or self.channel(topic, schema_name)
        log(msg if isinstance(msg, bytes) else encode(msg), int(log_time_ns), None)
        self.count += 1

    def write_many(self, log_times_ns, *streams: tuple[str, str, Any]) -> None:
        """Pre-encoded messages in bulk: each stream is ``(topic, schema_name, msgs)`` with one
        ``bytes`` per entry of ``log_times_ns`` (ints); entry i of every stream is written at
        ``log_times_ns[i]``, stream by stream, before entry i + 1."""
        logs = [self.channel(topic, schema) for topic, schema, _ in streams]
        n = 0
        for t, *ms in zip(log_times_ns, *(m for _, _, m in streams), strict=True):
            for log, m in zip(logs, ms):
                log(m, t, None)
            n += len(ms)
        self.count += n

    def write_rows(self, schema_name: str, topics: Sequence[str], topic_of, log_times_ns, msgs) -> None:
        """Pre-encoded messages of one schema on many topics, in the given order: message i on
        ``topics[topic_of[i]]`` at ``log_times_ns[i]`` (ints). The same file as ``write`` called
        message by message (a channel is created when its first message comes); without its
        per-message lookups, which were a third of a stage's time at a message per range."""
        logs: list = [None] * len(topics)
        for k, t, m in zip(topic_of, log_times_ns, msgs, strict=True):
            log = logs[k]
            if log is None:
                log = logs[k] = self.channel(topics[k], schema_name)
            log(m, t, None)
        self.count += len(msgs)

    def __exit__(self, et, ev, tb) -> None:
        try:
            if et is None:
                self._w.write_metadata("uwbloc", self.metadata)
            self._w.close()
        finally:
            self._ctx.__exit__(et, ev, tb)


class MessageBuffer:
    """Pre-encoded messages of many channels, collected in bulk and written in (log time,
    group, topic) order, ties in the order they were added (a stable sort on columns: the
    same order as sorting (time, group, topic, ...) tuples, without a tuple per message).

    A stream's messages may be given as an encoder, ``encode(lo, hi) -> [bytes]`` for its
    entries ``lo:hi``: they are then encoded while the file is written, ``BLOCK`` at a time,
    so the buffer holds one block per stream instead of every message (a building-day's
    score holds millions). An encoder's stream should be in time order (then each block is
    encoded once); any order is written correctly."""

    BLOCK = 1024

    def __init__(self) -> None:
        self._topics: dict[str, int] = {}
        self._schemas: list[str] = []
        self._names: list[str] = []
        self._t: list[np.ndarray] = []
        self._g: list[int] = []     # per stream: its group
        self._k: list[int] = []     # per stream: its topic number
        self._enc: list = []   # per stream: a list of bytes, or an encoder
        self._n = 0

    def add(self, group: int, topic: str, schema_name: str, log_times_ns, msgs) -> None:
        k = self._topics.get(topic)
        if k is None:
            k = self._topics[topic] = len(self._names)
            self._names.append(topic)
            self._schemas.append(schema_name)
        t = log_times_ns if _on_disk(log_times_ns) else np.asarray(log_times_ns, np.int64)
        if not callable(msgs) and len(t) != len(msgs):
            raise ValueError(f"{topic}: {len(t)} times for {len(msgs)} messages")
        self._t.append(t)
        self._g.append(int(group))
        self._k.append(k)
        self._enc.append(msgs)
        self._n += len(t)

    def __len__(self) -> int:
        return self._n

    WINDOW = 1 << 16   # messages ordered at a time

    def write(self, rec: "Recording") -> None:
        """Every message in (log time, group, topic name) order, ties in the order added: the
        streams are merged a time window at a time (windows end between distinct times, so the
        order inside each is the whole order's), so the buffer never builds an order of every
        message (a building-day's score writes millions)."""
        if not self._n:
            return
        rank = np.empty(len(self._names), np.int64)
        rank[sorted(range(len(self._names)), key=self._names.__getitem__)] = np.arange(len(self._names))
        # each stream in time order (stable; a permutation only for a stream that is not; times
        # on disk are in order)
        perm = [None if _on_disk(t) or len(t) < 2 or bool(np.all(t[1:] >= t[:-1])) else np.argsort(t, kind="stable")
                for t in self._t]
        ts = [t if q is None else t[q] for t, q in zip(self._t, perm)]
        logs = [rec.channel(n, s) for n, s in zip(self._names, self._schemas)]
        sizes = [len(t) for t in ts]
        group_of, topic_of = np.asarray(self._g, np.int64), np.asarray(self._k, np.int64)
        cursors = [_TimeCursor(t) for t in ts]
        blocks: dict[int, tuple[int, list]] = {}
        # every stream holds one encoded block while the file is written: with many streams
        # (a building-day's score: 3 per tag) smaller blocks keep the sum near a window
        enc, block = self._enc, min(self.BLOCK, max(64, 2 * self.WINDOW // max(len(ts), 1)))
        for end in self._window_ends(ts):
            parts = []
            for si, c in enumerate(cursors):
                lo = c.pos
                tt = c.take(end)
                if len(tt):
                    parts.append((si, lo, lo + len(tt), tt))
            if not parts:
                continue
            t = np.concatenate([tt for *_, tt in parts])
            stream = np.concatenate([np.full(hi - lo, si, np.int64) for si, lo, hi, _ in parts])
            local = np.concatenate([np.arange(lo, hi) if perm[si] is None else perm[si][lo:hi] for si, lo, hi, _ in parts])
            g, k = group_of[stream], topic_of[stream]
            order = np.lexsort((rank[k], g, t))   # last key first; lexsort is stable
            for i, si, li, ki in zip(t[order].tolist(), stream[order].tolist(), local[order].tolist(),
                                     k[order].tolist()):
                e = enc[si]
                if not callable(e):
                    logs[ki](e[li], i, None)
                    continue
                lo, data = blocks.get(si, (-1, ()))
                if not 0 <= li - lo < len(data):
                    lo, data = li, e(li, min(li + block, sizes[si]))
                    blocks[si] = (lo, data)
                logs[ki](data[li - lo], i, None)
        rec.count += self._n

    def _window_ends(self, ts: list[np.ndarray]) -> list:
        """Times that cut the merged, sorted times into windows of about ``WINDOW`` messages
        (each end excluded from its window), then None (the rest)."""
        # each sampled time stands for ``stride`` messages of its stream, so a window's count is
        # off by at most ``stride`` per stream: WINDOW / 16 in all, however many streams (a
        # stride of WINDOW / 16 per stream made a building-day's 300 streams, each sampled 3
        # times, end in windows of a million messages)
        stride = max(1, self.WINDOW // (16 * max(len(ts), 1)))
        # with repeats: they count
        sample = np.sort(np.concatenate([t.sample(stride) if _on_disk(t) else t[::stride] for t in ts]))
        step = max(1, self.WINDOW // stride)
        return [*np.unique(sample[step::step]).tolist(), None]


def _on_disk(t) -> bool:
    """Log times given as a reader (``uwbloc.io.spill.DiskTimes``: ``read(lo, hi)``,
    ``sample(stride)``, in time order), not an array."""
    return hasattr(t, "read") and hasattr(t, "sample")


class _TimeCursor:
    """One stream's times (in order), taken window by window: :meth:`take` gives those before
    ``end`` (None: the rest) from where the last call stopped. Times on disk are read a block
    at a time, holding the current window's and one block."""

    def __init__(self, t):
        self.t, self.pos, self.disk = t, 0, _on_disk(t)
        self.buf, self.b0 = np.zeros(0, np.int64), 0   # on disk: the times b0 : b0 + len(buf)

    def take(self, end) -> np.ndarray:
        if not self.disk:
            hi = len(self.t) if end is None else int(np.searchsorted(self.t, end, "left"))
            out = self.t[self.pos:hi] if hi > self.pos else self.t[:0]
            self.pos += len(out)
            return out
        n = len(self.t)
        while True:
            avail = self.buf[self.pos - self.b0:]
            loaded = self.b0 + len(self.buf) >= n
            k = len(avail) if end is None else int(np.searchsorted(avail, end, "left"))
            if loaded or k < len(avail):
                break
            top = self.b0 + len(self.buf)
            self.buf, self.b0 = np.concatenate([avail, self.t.read(top, top + self.t.BLOCK)]), self.pos
        self.pos += k
        return avail[:k]


def read_messages(path: str | Path, topics: list[str] | None = None):
    """Yield (topic, schema_name, log_time_ns, decoded dict) with the Python reader."""
    from mcap.reader import make_reader  # lazy: mcap's reader (~0.02 s), only to read back; ingest imports to_ns

    with open(path, "rb") as f:
        r = make_reader(f)
        for schema, channel, message in r.iter_messages(topics=topics, log_time_order=False):
            yield channel.topic, schema.name if schema else "", message.log_time, json.loads(message.data)
