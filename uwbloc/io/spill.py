"""A long table grouped by one key column on disk, in one streaming pass (an external group-by).

A stage that works one tag at a time on a table of every tag (trim's series, localize's
estimator input) would otherwise hold the whole table: 10^7 ranges of a building-day. A
:class:`Spill` reads the table in pieces and writes each group's rows to a file of its own;
the stage then reads one group at a time, and :class:`Ungroup` puts per-group results back
in the table's row order, piece by piece. Memory: a piece, one group and the writer's
buffers, however long the recording.

The files are Arrow IPC (lz4), one per group, written here with pyarrow's IPC writer rather
than its dataset writer (``pyarrow.dataset.write_dataset``, partitioned): fed a stream of
pieces for 10^6 sets of 100 tags that writer stopped, idle, without an error (pyarrow 26;
the partitioned writer's open hang reports: apache/arrow#35156, #45516), and a stage must
not hang. Group ids are numbered in order of first appearance (a group's file name is its
number, so no id from the data becomes a path); each row keeps its number in the input
(``_row``). Dictionary columns are written as plain strings: each piece has its own
dictionary, which Arrow's IPC file format cannot replace mid-file.

These are scratch files of one run (inside the stage folder's partition store, removed with
it): not artifacts, read back only by the same code.
"""

from __future__ import annotations

import itertools
import shutil
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa

from uwbloc.core.groups import first_seen
from uwbloc.io.parquet import combine_by_column, dictionary_codes

ROW = "_row"       # each row's number in the input table


def _plain(field: pa.Field) -> pa.Field:
    return field.with_type(field.type.value_type) if pa.types.is_dictionary(field.type) else field


class Spill:
    """The groups of a table by ``key``: ``values[i]`` is group i's key value (``None`` for rows
    without one), ``counts[i]`` its number of rows; :meth:`read` gives its rows."""

    def __init__(self, folder: Path, key: str, ids: dict, counts: list[int], schema: pa.Schema):
        self.folder, self.key, self.ids, self.counts, self.schema = Path(folder), key, ids, counts, schema
        self.distinct: dict[str, set] = {}

    @property
    def values(self) -> list:
        """Each group's key value, by group id (ids are numbered in order of first appearance)."""
        return list(self.ids)

    MAX_OPEN = 256   # group files open at once; a group past that starts a new segment file

    @classmethod
    def write(cls, pieces: Iterable[pa.Table], key: str, folder: str | Path, distinct: tuple[str, ...] = ()) -> "Spill":
        """Group ``pieces`` (a table's consecutive pieces, at least one, all of one schema) by
        the string column ``key`` into ``folder`` (replaced); ``distinct``: string columns whose
        values (nulls aside) are gathered on the way, as ``spill.distinct[column]``."""
        folder = Path(folder)
        if folder.exists():
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        it = iter(pieces)
        first = next(it)
        plain = pa.schema([_plain(f) for f in first.schema.remove_metadata()])
        spill = cls(folder, key, {}, [], plain.append(pa.field(ROW, pa.int64())))
        spill.distinct = {c: set() for c in distinct}
        files = _GroupFiles(folder, spill.schema, cls.MAX_OPEN)
        row = 0
        try:
            for piece in itertools.chain([first], it):
                n = piece.num_rows
                g = spill._assign(piece)
                for c, seen in spill.distinct.items():
                    codes, values = dictionary_codes(piece, c)
                    seen.update(values[np.unique(codes[codes >= 0])].tolist())
                t = piece.cast(plain).append_column(ROW, pa.array(np.arange(row, row + n, dtype=np.int64)))
                row += n
                order = np.argsort(g, kind="stable")
                gs = g[order]
                t = t.take(pa.array(order))
                starts = np.flatnonzero(np.r_[True, gs[1:] != gs[:-1]]) if n else np.zeros(0, np.int64)
                for s_, e in zip(starts.tolist(), np.r_[starts[1:], n].tolist()):
                    files.write(int(gs[s_]), t.slice(s_, e - s_))
        finally:
            files.close()
        return spill

    def _assign(self, piece: pa.Table) -> np.ndarray:
        """Each row's group id, new key values numbered as they first appear."""
        codes, values = dictionary_codes(piece, self.key)
        lut = np.full(len(values), -1, np.int64)
        for c in first_seen(np.where(codes < 0, len(values) - 1, codes)):
            v = values[c]
            if v not in self.ids:
                self.ids[v] = len(self.ids)
                self.counts.append(0)
            lut[c] = self.ids[v]
        g = lut[np.where(codes < 0, len(values) - 1, codes)]
        for i, c in enumerate(np.bincount(g, minlength=len(self.ids)).tolist()):
            self.counts[i] += c
        return g

    def group_ids(self, piece: pa.Table) -> np.ndarray:
        """Each row's group id for a piece of the same table (read again, in the same order)."""
        codes, values = dictionary_codes(piece, self.key)
        lut = np.array([self.ids.get(v, -1) for v in values], np.int64)
        g = lut[np.where(codes < 0, len(values) - 1, codes)]
        if len(g) and g.min() < 0:
            raise ValueError(f"{self.folder}: a {self.key} value the spill has not seen")
        return g

    def __len__(self) -> int:
        return len(self.ids)

    def read(self, i: int, columns: list[str] | None = None) -> pa.Table:
        """Group i's rows in input order, with ``_row``; only ``columns`` (and ``_row``) when given."""
        names = self._names(columns)
        tabs = [reader.read_all() for reader in self._segments(i, names)]
        t = pa.concat_tables(tabs) if tabs else self.schema.empty_table().select(names)
        del tabs
        row = t.column(ROW).to_numpy()
        if len(row) > 1 and np.any(np.diff(row) < 0):   # written in input order, segment by segment: a check
            t = t.take(pa.array(np.argsort(row, kind="stable")))
        self._check_count(i, t.num_rows)
        return combine_by_column(t)

    def batches(self, i: int, columns: list[str] | None = None) -> Iterator[pa.Table]:
        """Group i's rows in input order as the pieces they were written in (one input piece's
        rows each), only ``columns`` (and ``_row``) when given: a long group read without
        holding it (:meth:`read` gives it whole)."""
        last, n = -1, 0
        for reader in self._segments(i, self._names(columns)):
            for b in range(reader.num_record_batches):
                t = pa.Table.from_batches([reader.get_batch(b)])
                row = t.column(ROW).to_numpy()
                if len(row) and (row[0] <= last or (len(row) > 1 and np.any(np.diff(row) <= 0))):
                    raise ValueError(f"{self.folder}: group {i}'s rows on disk are not in input order")
                last = int(row[-1]) if len(row) else last
                n += t.num_rows
                yield t
        self._check_count(i, n)

    def _names(self, columns: list[str] | None) -> list[str]:
        """The schema's columns among ``columns`` (all when None), with ``_row``, in file order."""
        return self.schema.names if columns is None else [c for c in self.schema.names if c in columns or c == ROW]

    def _segments(self, i: int, names: list[str]) -> Iterator[pa.ipc.RecordBatchFileReader]:
        """Group i's segment files in order, each open while the caller reads it; only the
        columns ``names`` are decompressed (a long tag's group is most of a GB)."""
        options = pa.ipc.IpcReadOptions(included_fields=[self.schema.names.index(c) for c in names])
        for f in sorted(self.folder.glob(f"{i}.*.arrow"), key=lambda p: int(p.name.split(".")[1])):
            with pa.OSFile(str(f)) as src:
                yield pa.ipc.open_file(src, options=options)

    def _check_count(self, i: int, n: int) -> None:
        if n != self.counts[i]:
            raise ValueError(f"{self.folder}: group {i} has {n} rows on disk, {self.counts[i]} written")

    def remove(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)


class _GroupFiles:
    """One Arrow IPC file per group (``<i>.<segment>.arrow``, lz4), at most ``max_open`` open:
    the least recently written is closed when another must open, and its group continues
    in a new segment."""

    def __init__(self, folder: Path, schema: pa.Schema, max_open: int):
        self.folder, self.schema, self.max_open = folder, schema, max_open
        self.open: dict[int, tuple] = {}          # insertion order = least recently written first
        self.segments: dict[int, int] = {}
        self.options = pa.ipc.IpcWriteOptions(compression="lz4")

    def write(self, i: int, t: pa.Table) -> None:
        w = self.open.pop(i, None)
        if w is None:
            if len(self.open) >= self.max_open:
                self._close(next(iter(self.open)))
            seg = self.segments.get(i, -1) + 1
            self.segments[i] = seg
            sink = pa.OSFile(str(self.folder / f"{i}.{seg}.arrow"), "wb")
            w = (sink, pa.ipc.new_file(sink, self.schema, options=self.options))
        self.open[i] = w
        w[1].write_table(t)

    def _close(self, i: int) -> None:
        sink, writer = self.open.pop(i)
        writer.close()
        sink.close()

    def close(self) -> None:
        for i in list(self.open):
            self._close(i)


class Ungroup:
    """Per-group results back in the input's row order, one piece at a time: ``source(i)``
    gives group i's array (in group row order: :meth:`Spill.read`'s), and :meth:`take`
    hands out each group's next entries as the input's pieces come again."""

    def __init__(self, n_groups: int, source, dtype):
        self.source, self.dtype = source, dtype
        self.cursor = np.zeros(n_groups, np.int64)

    def take(self, g: np.ndarray) -> np.ndarray:
        """The results of the next piece's rows, whose group ids are ``g``."""
        out = np.empty(len(g), self.dtype)
        if not len(g):
            return out
        order = np.argsort(g, kind="stable")
        gs = g[order]
        starts = np.flatnonzero(np.r_[True, gs[1:] != gs[:-1]])
        ends = np.r_[starts[1:], len(gs)]
        for s, e in zip(starts.tolist(), ends.tolist()):
            i = int(gs[s])
            c = int(self.cursor[i])
            out[order[s:e]] = self.source(i, c, c + e - s)
            self.cursor[i] = c + e - s
        return out


class GroupArrays:
    """One raw array file per group (``<folder>/<i>.<name>``), read back in slices without
    holding or mapping the whole array: :class:`Ungroup`'s source."""

    def __init__(self, folder: str | Path, name: str, dtype):
        self.folder, self.name, self.dtype = Path(folder), name, np.dtype(dtype)

    def save(self, i: int | str, a: np.ndarray) -> None:
        np.ascontiguousarray(a, self.dtype).tofile(self.folder / f"{i}.{self.name}")

    def append(self, i: int | str, a: np.ndarray) -> None:
        """``a`` after what group i's file holds (a new file for its first piece)."""
        with open(self.folder / f"{i}.{self.name}", "ab") as f:
            np.ascontiguousarray(a, self.dtype).tofile(f)

    def __call__(self, i: int | str, lo: int, hi: int) -> np.ndarray:
        a = np.fromfile(self.folder / f"{i}.{self.name}", self.dtype, count=hi - lo, offset=lo * self.dtype.itemsize)
        if len(a) != hi - lo:
            raise ValueError(f"{self.folder}/{i}.{self.name}: {len(a)} entries from {lo}, {hi - lo} asked")
        return a


class DiskTimes:
    """A stream's log times (int64 ns, in time order) in a raw file of :class:`GroupArrays`, for
    :class:`uwbloc.io.mcap_io.MessageBuffer`: read a block at a time as the merge goes, so a
    building-day's score (3 streams a tag, 86.4 M estimates: 2 GB of times) holds none of them
    whole. ``sample(stride)``: every stride-th time; ``read(lo, hi)``: times lo:hi."""

    BLOCK = 1 << 16   # times per read

    def __init__(self, raw: GroupArrays, key: str, n: int):
        self.raw, self.key, self.n = raw, key, int(n)

    def __len__(self) -> int:
        return self.n

    def read(self, lo: int, hi: int) -> np.ndarray:
        return self.raw(self.key, lo, min(hi, self.n))

    def sample(self, stride: int) -> np.ndarray:
        step = max(self.BLOCK // stride, 1) * stride   # blocks that start on the stride
        return np.concatenate([self.read(lo, lo + step)[::stride] for lo in range(0, self.n, step)] or
                              [np.zeros(0, np.int64)])


class StreamColumns:
    """A message stream's columns (numpy arrays of equal length) for
    :class:`uwbloc.io.mcap_io.MessageBuffer`, encoded a block of entries at a time while it
    writes the file: ``encode(cols) -> [bytes]`` gets each column's entries ``lo:hi``. With a
    ``folder`` the columns wait there in raw files (:class:`GroupArrays`, read back slice by
    slice, never mapped), so a buffer of millions of messages holds only their times; without
    one, in memory."""

    def __init__(self, encode, cols: dict[str, np.ndarray], folder: str | Path | None = None, name: str = ""):
        self.encode, self.name = encode, name
        self.cols: dict[str, np.ndarray | tuple[GroupArrays, tuple]] = {}
        self._sorted: dict[str, tuple[bool, int]] = {}   # 1-D integer columns: (in order, length)
        for c, a in cols.items():
            if folder is None:
                self.cols[c] = a
                continue
            raw = GroupArrays(folder, c, a.dtype)
            raw.save(name, a)   # row-major: a row is prod(shape[1:]) entries
            self.cols[c] = (raw, a.shape[1:])
            if a.ndim == 1 and a.dtype.kind == "i":
                self._sorted[c] = (len(a) < 2 or bool(np.all(a[1:] >= a[:-1])), len(a))

    def times(self, name: str = "t"):
        """Column ``name`` as a stream's log times for :class:`uwbloc.io.mcap_io.MessageBuffer`:
        its raw file (:class:`DiskTimes`, read a block at a time while the file is written) when
        the column waits on disk and is in time order, else the array."""
        a = self.cols[name]
        if not isinstance(a, tuple):
            return a
        if name not in self._sorted:
            raise ValueError(f"column {name!r} is not a 1-D integer column (log times)")
        in_order, n = self._sorted[name]
        return DiskTimes(a[0], self.name, n) if in_order else a[0](self.name, 0, n)

    def __call__(self, lo: int, hi: int) -> list[bytes]:
        out = {}
        for c, a in self.cols.items():
            if isinstance(a, tuple):
                raw, tail = a
                width = int(np.prod(tail))
                out[c] = raw(self.name, lo * width, hi * width).reshape((hi - lo, *tail))
            else:
                out[c] = a[lo:hi]
        return self.encode(out)


class ArrayShelf:
    """Tuples of arrays by integer key in ``.npy`` files of a scratch folder, each file read
    back and deleted by :meth:`pop`: a sequential pass's per-chunk results held on disk for a
    pass in the other direction (the smoothing bound's backward pass over the forward one's
    chunks, ``uwbloc.core.estimators.pcrlb.BoundChunks``). Used as a context manager: the
    folder is removed on the way out, whatever happened."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.sizes: dict[int, int] = {}

    def __enter__(self) -> "ArrayShelf":
        shutil.rmtree(self.folder, ignore_errors=True)
        self.folder.mkdir(parents=True)
        return self

    def __exit__(self, *exc) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)

    def __setitem__(self, key: int, arrays: tuple) -> None:
        for i, a in enumerate(arrays):
            np.save(self.folder / f"{int(key)}.{i}.npy", np.asarray(a), allow_pickle=False)
        self.sizes[int(key)] = len(arrays)

    def __contains__(self, key) -> bool:
        return int(key) in self.sizes

    def __len__(self) -> int:
        return len(self.sizes)

    def pop(self, key: int) -> tuple:
        out = []
        for i in range(self.sizes.pop(int(key))):
            f = self.folder / f"{int(key)}.{i}.npy"
            out.append(np.load(f, allow_pickle=False))
            f.unlink()
        return tuple(out)
