"""A base-station emulator on a real pseudo-terminal (``os.openpty``).

It prints the uwbloc serial format (docs/raw-log-format.md) the way a base station on a
USB serial port would, from one of two line sources:

- :func:`protocol_lines`: the chapter-4 protocol (:mod:`uwbloc.live.protocol`): one tag
  polling the anchors in turn, RTC timeouts, failures -> missing distances, sampling
  intervals; distances are the true tag-anchor distances along a walk plus Gaussian noise;
- :func:`multi_tag_lines`: many tags at a fixed rate each (the latency benchmark:
  100 tags x 10 Hz), every node obtained except for independent losses.

The port: the pty's slave name changes with every (re)plug, so the emulator publishes a
stable path, a symlink (``link``) to the current slave, as udev does with
``/dev/serial/by-id/...``. Real speed (``speed=1``), faster (``speed=10``) or as fast as
the reader takes it (``speed=0``: the pty's flow control paces the emulator).

Behaviour that makes count equality checkable:

- it starts printing only once a reader has the port open (no ``POLLHUP`` on the master;
  a USB CDC device sees DTR, a pty has none) and ``settle_s`` later, because pyserial
  flushes the input queue when it opens a port;
- an **unplug** (``unplug_at``: after that many data lines) waits until the reader has
  taken every byte (the slave's input queue empty for ``drain_s``), removes the link,
  closes the pty (the reader gets EIO/hang-up), stays away ``gap_s`` and plugs a new pty in
  at the same path. Each connection starts with a header line.

The manifest (``manifest`` path, JSON, written atomically) has the counts emitted per
connection, the unplug times and the parameters, for the tests and the benchmark.
"""

from __future__ import annotations

import fcntl
import json
import os
import select
import struct
import termios
import time
import tty
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from uwbloc.io.atomic import write_text
from uwbloc.live.protocol import PRESETS, ProtocolParams, draw_sets, expected_obtained_rate

DEFAULT_ANCHORS = np.array([[0.0, 0.0, 2.0], [8.0, 0.0, 2.0], [8.0, 6.0, 2.0], [0.0, 6.0, 2.0], [4.0, 3.0, 2.5]])


# ----------------------------------------------------------------------------- lines
def format_lines(t: np.ndarray, tag, seq: np.ndarray, nodes: list[str], mm: np.ndarray) -> list[bytes]:
    """D records (``\\n``-terminated, with checksum) for a batch of sets: the same bytes as
    :func:`uwbloc.io.serial_writer.format_d_record` (the test suite checks), the checksums
    computed for the whole batch at once with numpy. ``tag``: one for all, or one per line."""
    strs = np.asarray(mm).astype(np.int64).astype(str).astype(object)
    strs[np.asarray(mm) < 0] = "-"
    tl, ql, rl = np.asarray(t, float).tolist(), np.asarray(seq).tolist(), strs.tolist()
    if isinstance(tag, str):
        tmpl = f"D,%.3f,{tag},%d," + ",".join(f"{n}=%s" for n in nodes)
        bodies = [(tmpl % (tt, int(q), *row)).encode("ascii") for tt, q, row in zip(tl, ql, rl)]
    else:   # one tag per line
        tmpl = "D,%.3f,%s,%d," + ",".join(f"{n}=%s" for n in nodes)
        bodies = [(tmpl % (tt, g, int(q), *row)).encode("ascii") for tt, g, q, row in zip(tl, tag, ql, rl)]
    if not bodies:
        return []
    lens = np.fromiter((len(b) for b in bodies), np.int64, len(bodies))
    buf = np.frombuffer(b"".join(bodies), np.uint8)
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]])
    cs = np.bitwise_xor.reduceat(buf, starts)
    return [b + b"*%02X\n" % int(c) for b, c in zip(bodies, cs)]


def walk(t: np.ndarray, area: tuple[float, float] = (8.0, 6.0), speed: float = 0.8, seed: int = 0) -> np.ndarray:
    """A smooth closed walk inside the anchors' rectangle (x, y at times t; z = 1.0)."""
    rng = np.random.default_rng(seed)
    ph = rng.uniform(0, 2 * np.pi, 4)
    w = speed / max(area) * 2.0
    x = area[0] / 2 + 0.35 * area[0] * np.sin(w * t + ph[0]) + 0.05 * area[0] * np.sin(3.1 * w * t + ph[1])
    y = area[1] / 2 + 0.35 * area[1] * np.sin(0.77 * w * t + ph[2]) + 0.05 * area[1] * np.cos(2.3 * w * t + ph[3])
    return np.stack([x, y, np.ones_like(t)], axis=1)


def protocol_lines(params: ProtocolParams, n_sets: int, tag: str = "T1", anchors: np.ndarray | None = None,
                   sigma_m: float = 0.05, seed: int = 0, chunk: int = 20000,
                   truth: list | None = None) -> Iterator[tuple[float, bytes]]:
    """(host time, line) of ``n_sets`` sets of the chapter-4 protocol, in time order.

    ``truth``: a list to append (t_node (S,N), true position (S,N,3)) chunks to (tests)."""
    A = DEFAULT_ANCHORS[: len(params.nodes)] if anchors is None else np.asarray(anchors, float)
    nodes = list(params.nodes)
    rng = np.random.default_rng(seed)
    t0, seq0 = 0.0, 1
    done = 0
    while done < n_sets:
        S = min(chunk, n_sets - done)
        dr = draw_sets(params, S, rng, t0=t0)
        tn = np.where(np.isfinite(dr.t_node), dr.t_node, dr.t_host[:, None])
        pos = walk(tn.ravel(), seed=seed).reshape(S, len(nodes), 3)
        d = np.sqrt(((pos - A[None, :, :]) ** 2).sum(axis=-1))
        mm = np.round((d + rng.normal(0.0, sigma_m, d.shape)) * 1000.0)
        mm = np.where(dr.obtained & (mm > 0), mm, -1).astype(np.int64)
        if truth is not None:
            truth.append((tn, pos, dr.t_host))
        seq = np.arange(seq0, seq0 + S)
        for th, line in zip(dr.t_host, format_lines(dr.t_host, tag, seq, nodes, mm)):
            yield float(th), line
        t0 = float(dr.t_host[-1])
        seq0 += S
        done += S


def multi_tag_lines(n_tags: int, rate_hz: float, duration_s: float | None = None, n_lines: int | None = None,
                    nodes: list[str] | None = None, anchors: np.ndarray | None = None, sigma_m: float = 0.05,
                    p_link: float = 0.98, seed: int = 0, chunk_s: float = 10.0) -> Iterator[tuple[float, bytes]]:
    """(host time, line): ``n_tags`` tags ``T1..Tn`` sending a set every ``1 / rate_hz`` s each
    (phases spread over the period), each node obtained with probability ``p_link``."""
    nodes = nodes or ["0x1", "0x2", "0x3", "0x4", "0x5"]
    A = DEFAULT_ANCHORS[: len(nodes)] if anchors is None else np.asarray(anchors, float)
    rng = np.random.default_rng(seed)
    period = 1.0 / rate_hz
    phase = (np.arange(n_tags) / n_tags) * period
    if n_lines is not None:
        duration_s = np.ceil(n_lines / n_tags) * period
    if duration_s is None:
        raise ValueError("give duration_s or n_lines")
    emitted = 0
    k0 = 0
    per_chunk = max(1, int(chunk_s / period))
    total_k = int(np.ceil(duration_s / period))
    while k0 < total_k and (n_lines is None or emitted < n_lines):
        ks = np.arange(k0, min(k0 + per_chunk, total_k))
        t = (ks[:, None] * period + phase[None, :]).ravel()       # (K * n_tags,)
        tag_i = np.tile(np.arange(n_tags), len(ks))
        order = np.argsort(t, kind="stable")
        t, tag_i = t[order], tag_i[order]
        pos = walk(t, seed=seed) + (tag_i[:, None] % 7) * 0.1 * np.array([1.0, -1.0, 0.0])
        d = np.sqrt(((pos[:, None, :] - A[None, :, :]) ** 2).sum(axis=-1))
        mm = np.round((d + rng.normal(0.0, sigma_m, d.shape)) * 1000.0)
        mm = np.where(rng.random(d.shape) < p_link, mm, -1).astype(np.int64)
        seq = np.repeat(ks, n_tags)[order] + 1
        names = [f"T{i + 1}" for i in tag_i.tolist()]
        for tt, line in zip(t.tolist(), format_lines(t, names, seq, nodes, mm)):
            if n_lines is not None and emitted >= n_lines:
                return
            emitted += 1
            yield tt, line
        k0 += per_chunk


# ----------------------------------------------------------------------------- the port
class PtyPort:
    """One pseudo-terminal at a time behind a stable symlink."""

    def __init__(self, link: str | Path):
        self.link = Path(link)
        self.master: int | None = None
        self.slave_name: str | None = None

    def plug(self) -> None:
        m, s = os.openpty()
        tty.setraw(s)          # no echo, no line editing, no CR/LF mapping: bytes as sent
        self.slave_name = os.ttyname(s)
        os.close(s)
        self.master = m
        tmp = self.link.with_name(f".{self.link.name}.tmp-{os.getpid()}")
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        os.symlink(self.slave_name, tmp)
        os.replace(tmp, self.link)

    def reader_present(self) -> bool:
        p = select.poll()
        p.register(self.master, select.POLLHUP)
        ev = p.poll(0)
        return not any(e & select.POLLHUP for _, e in ev)

    def wait_reader(self, stop=None, settle_s: float = 0.2) -> bool:
        while not self.reader_present():
            if stop is not None and stop():
                return False
            time.sleep(0.01)
        time.sleep(settle_s)
        return self.reader_present()

    def pending(self) -> int:
        """Bytes in the slave's input queue not yet read by the reader."""
        fd = os.open(self.slave_name, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            return struct.unpack("i", fcntl.ioctl(fd, termios.FIONREAD, b"\0\0\0\0"))[0]
        finally:
            os.close(fd)

    def drain(self, drain_s: float = 0.2, timeout_s: float = 60.0) -> bool:
        """Wait until the input queue has been empty for ``drain_s`` (the kernel moves bytes
        from the pty's buffer to the queue asynchronously, so one empty reading is not enough)."""
        t_end = time.monotonic() + timeout_s
        quiet_since = None
        while time.monotonic() < t_end:
            if self.pending() == 0 and self.reader_present():
                quiet_since = quiet_since or time.monotonic()
                if time.monotonic() - quiet_since >= drain_s:
                    return True
            else:
                quiet_since = None
            time.sleep(0.01)
        return False

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self.master, view)
            view = view[n:]

    def unplug(self) -> None:
        if self.link.is_symlink():
            self.link.unlink()
        if self.master is not None:
            os.close(self.master)
        self.master = None


class Emulator:
    """Prints ``lines`` on a pty behind ``link``; see the module docstring."""

    def __init__(self, link: str | Path, speed: float = 1.0, unplug_at: Iterable[int] = (), gap_s: float = 0.3,
                 settle_s: float = 0.2, drain_s: float = 0.2, manifest: str | Path | None = None,
                 nodes: list[str] | None = None, info: dict | None = None):
        self.port = PtyPort(link)
        self.speed = float(speed)
        self.unplug_at = sorted(set(int(x) for x in unplug_at))
        self.gap_s = gap_s
        self.settle_s = settle_s
        self.drain_s = drain_s
        self.manifest = Path(manifest) if manifest else None
        self.nodes = nodes
        self.info = dict(info or {})
        self.stopped = False
        self.stats: dict = {}

    def stop(self) -> None:
        self.stopped = True

    def _header(self, conn: int) -> bytes:
        h = f"#uwbloc-serial v1 source=uwbloc-emulator connection={conn}\n"
        if self.nodes:
            h += "#nodes=" + ",".join(self.nodes) + "\n"
        return h.encode("ascii")

    def run(self, lines: Iterable[tuple[float, bytes]]) -> dict:
        port = self.port
        conns: list[dict] = []
        unplugs: list[dict] = []
        data_lines = 0
        t0_wall = None
        t0_sim = None
        pending: list[bytes] = []
        nxt = list(self.unplug_at)

        def connect():
            port.plug()
            ok = port.wait_reader(lambda: self.stopped, self.settle_s)
            c = {"slave": port.slave_name, "data_lines": 0, "other_lines": 0, "t_open": time.time()}
            conns.append(c)
            if ok:
                hb = self._header(len(conns))
                port.write(hb)
                c["other_lines"] += hb.count(b"\n")
            return ok

        def flush():
            nonlocal pending
            if not pending:
                return
            while not port.reader_present() and not self.stopped:   # the reader went away: wait
                port.wait_reader(lambda: self.stopped, self.settle_s)
            port.write(b"".join(pending))
            conns[-1]["data_lines"] += len(pending)
            pending = []

        if not connect():
            return self._finish(conns, unplugs, data_lines)
        batch_at = time.monotonic()
        for t_sim, line in lines:
            if self.stopped:
                break
            if self.speed > 0:
                if t0_wall is None:
                    t0_wall, t0_sim = time.monotonic(), t_sim
                due = t0_wall + (t_sim - t0_sim) / self.speed
                now = time.monotonic()
                if due > now:
                    flush()
                    time.sleep(due - now)
            pending.append(line)
            data_lines += 1
            if len(pending) >= 256 or (self.speed > 0 and time.monotonic() - batch_at > 0.002):
                flush()
                batch_at = time.monotonic()
            if nxt and data_lines >= nxt[0]:
                nxt.pop(0)
                flush()
                drained = port.drain(self.drain_s)
                t_un = time.time()
                port.unplug()
                time.sleep(self.gap_s)
                unplugs.append({"after_data_lines": data_lines, "t_unplug": t_un, "drained": drained,
                                "gap_s": self.gap_s})
                if not connect():
                    break
                if t0_wall is not None:   # simulated time does not run while unplugged
                    t0_wall += time.time() - t_un
        flush()
        drained = port.drain(self.drain_s) if port.master is not None else True
        self.stats = self._finish(conns, unplugs, data_lines, drained)
        port.unplug()
        return self.stats

    def _finish(self, conns, unplugs, data_lines, drained=True) -> dict:
        st = {"data_lines": int(sum(c["data_lines"] for c in conns)), "lines_generated": data_lines,
              "other_lines": int(sum(c["other_lines"] for c in conns)), "connections": conns,
              "unplugs": unplugs, "drained_at_end": drained, "speed": self.speed, **self.info}
        if self.manifest is not None:
            write_text(self.manifest, json.dumps(st, indent=2, default=float) + "\n")
        return st


def protocol_info(params: ProtocolParams, n_sets: int, seed: int, preset: str | None) -> dict:
    info = {"source": "protocol", "preset": preset, "sets": n_sets, "seed": seed, "params": params.as_dict()}
    try:
        info["expected_obtained_rate"] = expected_obtained_rate(params).tolist()
    except ValueError:
        info["expected_obtained_rate"] = None
    return info


def preset(name: str) -> ProtocolParams:
    if name not in PRESETS:
        raise KeyError(f"unknown protocol preset {name!r}; known: {', '.join(sorted(PRESETS))}")
    return PRESETS[name]
