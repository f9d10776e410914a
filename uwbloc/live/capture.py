"""``uwbloc capture``: record a base station's serial port into an experiment folder.

What the thesis did by hand with a terminal program (4.3.1: HTerm), as a lab tool:

- opens the port with pyserial and **appends the bytes as they arrive** to
  ``EXPERIMENT/raw/capture-<UTC stamp>/part-NNNN.log`` (complete lines only; a line is held
  in memory until its line end);
- flushes and fsyncs at least once a second (``fsync_s``), so a power cut loses at most
  that much;
- **rotates** to a new part at ``rotate_bytes`` or ``rotate_s`` (at a line boundary). Every
  part begins with its own ``#uwbloc-serial v1 capture=... part=N`` header, so each part is a
  valid log on its own (the device's own header lines inside are accepted as such);
- **survives unplug and replug**: a read error or hang-up closes the port, the capture
  retries every ``reconnect_s`` and, once the port is back, writes the gap as a comment
  line ``#gap start=... end=... duration_s=... reason=...`` (a line the port cut in half is
  ended with a line end first, so it is quarantined by itself instead of corrupting the
  next one; ``partial_lines_at_disconnect`` counts them);
- on Ctrl-C or SIGTERM (or ``stop()``): writes what it holds, fsyncs, closes, and parses
  every part with **ingest's parser and quarantine** (``uwbloc.io.formats.uwbloc_serial.parse``
  with the experiment's anchors, tags and ``max_distance_m``): ``summary.json`` (lines
  total / accepted / rejected by reason / skipped per part, sets, gaps, bytes) and
  ``quarantine.parquet`` (every rejected line with its part, line number, raw bytes and
  reason), both written atomically. A summary with ``"status": "running"`` and the counts so
  far is rewritten every ``summary_s`` while capturing, so even a killed capture leaves a
  valid one.

The ``[[raw]]`` tables to add to ``experiment.toml`` are printed at the end (and listed in
the summary); the capture never edits the config.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import re
import signal
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import serial

from uwbloc.io.atomic import write_text
from uwbloc.io.formats.uwbloc_serial import parse
from uwbloc.io.parquet import to_table, write_table
from uwbloc.live.setup import load
from uwbloc.schemas.ranges import QUARANTINE

DEFAULT_BAUD = 115200
DEFAULT_ROTATE_BYTES = 64 << 20
DEFAULT_ROTATE_S = 3600.0

_SAFE = re.compile(rb"[^\x21-\x7e]")


def utc_stamp(t: float | None = None, compact: bool = False) -> str:
    d = _dt.datetime.fromtimestamp(time.time() if t is None else t, _dt.timezone.utc)
    if compact:
        return d.strftime("%Y%m%dT%H%M%SZ")
    return d.strftime("%Y-%m-%dT%H:%M:%S.") + f"{d.microsecond // 1000:03d}Z"


def _safe_value(s: str) -> str:
    """A header value: printable ASCII without spaces (docs/raw-log-format.md)."""
    return _SAFE.sub(b"_", s.encode("utf-8", "replace")).decode("ascii") or "-"


def _safe_comment(s: str) -> str:
    return "".join(c if 0x20 <= ord(c) <= 0x7E else "?" for c in s)[:200]


class PortReader:
    """A serial port that may go away: ``read()`` returns bytes, ``b""`` on timeout, or raises
    :class:`Disconnected`. pyserial does the port handling (termios, baud, flags)."""

    class Disconnected(Exception):
        pass

    def __init__(self, port: str, baud: int = DEFAULT_BAUD, timeout_s: float = 0.05):
        self.port, self.baud, self.timeout_s = port, int(baud), float(timeout_s)
        self.ser = None

    def open(self) -> bool:
        try:
            self.ser = serial.Serial(self.port, self.baud, timeout=self.timeout_s)
            return True
        except (serial.SerialException, OSError, ValueError):
            self.ser = None
            return False

    def read(self) -> bytes:
        if self.ser is None:
            raise PortReader.Disconnected("port not open")
        try:
            n = self.ser.in_waiting
            return self.ser.read(n if n > 0 else 1)
        except (serial.SerialException, OSError) as e:
            self.close()
            raise PortReader.Disconnected(str(e)) from None

    def close(self) -> None:
        if self.ser is not None:
            try:
                self.ser.close()
            except Exception:  # noqa: BLE001 - a vanished device may fail to close; it is gone either way
                pass
        self.ser = None


class Capture:
    """One capture session (see the module docstring). ``run()`` blocks until ``stop()`` or
    a signal; returns the final summary."""

    def __init__(self, port: str, experiment: str | Path, baud: int = DEFAULT_BAUD,
                 rotate_bytes: int = DEFAULT_ROTATE_BYTES, rotate_s: float = DEFAULT_ROTATE_S,
                 fsync_s: float = 1.0, summary_s: float = 5.0, reconnect_s: float = 0.1,
                 out_dir: str | Path | None = None, on_status=None):
        self.cfg = load(experiment)
        self.port = port
        self.reader = PortReader(port, baud)
        self.rotate_bytes = int(rotate_bytes)
        self.rotate_s = float(rotate_s)
        self.fsync_s = float(fsync_s)
        self.summary_s = float(summary_s)
        self.reconnect_s = float(reconnect_s)
        self.started = time.time()
        self.dir = Path(out_dir) if out_dir else self.cfg.root / "raw" / f"capture-{utc_stamp(self.started, True)}"
        self._stop = threading.Event()
        self.on_status = on_status
        self.parts: list[dict] = []
        self.gaps: list[dict] = []
        self.partial_at_disconnect = 0
        self.bytes_in = 0
        self.lines_in = 0          # complete lines received from the port (device lines)
        self.comment_lines = 0     # lines the capture wrote itself (headers, gaps)
        self.connections = 0
        self.waited_s: float | None = None   # seconds waited for the port before the first connection
        self._fh = None
        self._buf = b""

    # -------------------------------------------------------------- control
    def stop(self, *_):
        self._stop.set()

    def install_signal_handlers(self) -> None:
        signal.signal(signal.SIGTERM, self.stop)
        signal.signal(signal.SIGINT, self.stop)

    # -------------------------------------------------------------- files
    def _open_part(self) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        n = len(self.parts) + 1
        path = self.dir / f"part-{n:04d}.log"
        self._fh = open(path, "ab")
        self.parts.append({"file": path.name, "bytes": 0, "device_lines": 0, "opened": utc_stamp()})
        self._part_t0 = time.monotonic()
        self._write_own(f"#uwbloc-serial v1 capture=uwbloc part={n} port={_safe_value(self.port)} "
                        f"started={utc_stamp()}\n".encode("ascii"))

    def _write_own(self, b: bytes) -> None:
        self._fh.write(b)
        self.parts[-1]["bytes"] += len(b)
        self.comment_lines += b.count(b"\n")

    def _write_lines(self, b: bytes, n: int) -> None:
        if self._fh is None or (self.parts[-1]["bytes"] + len(b) > self.rotate_bytes and self.parts[-1]["device_lines"]) \
                or time.monotonic() - self._part_t0 >= self.rotate_s:
            self._close_part()
            self._open_part()
        self._fh.write(b)
        self.parts[-1]["bytes"] += len(b)
        self.parts[-1]["device_lines"] += n

    def _sync(self) -> None:
        if self._fh is not None:
            self._fh.flush()
            os.fsync(self._fh.fileno())

    def _close_part(self) -> None:
        if self._fh is not None:
            self._sync()
            self._fh.close()
            self.parts[-1]["closed"] = utc_stamp()
            self._fh = None

    # -------------------------------------------------------------- data
    def _feed(self, data: bytes) -> None:
        self.bytes_in += len(data)
        buf = self._buf + data
        cut = buf.rfind(b"\n")
        if cut < 0:
            self._buf = buf
            return
        complete, self._buf = buf[:cut + 1], buf[cut + 1:]
        n = complete.count(b"\n")
        self.lines_in += n
        # rotation happens at line boundaries: split a big read at the rotation size
        while len(complete) > self.rotate_bytes:
            k = complete.rfind(b"\n", 0, self.rotate_bytes) + 1 or complete.find(b"\n") + 1
            head, complete = complete[:k], complete[k:]
            self._write_lines(head, head.count(b"\n"))
        self._write_lines(complete, complete.count(b"\n"))

    def _disconnected(self, reason: str) -> dict:
        gap = {"start": time.time(), "reason": _safe_comment(reason), "partial_line": False}
        if self._buf:
            # a line cut by the disconnect: end it, so it is one (quarantined) line of its own
            self.partial_at_disconnect += 1
            gap["partial_line"] = True
            self.lines_in += 1
            self._write_lines(self._buf + b"\n", 1)
            self._buf = b""
        self._sync()
        return gap

    def _reconnected(self, gap: dict) -> None:
        gap["end"] = time.time()
        gap["duration_s"] = round(gap["end"] - gap["start"], 3)
        self.gaps.append(gap)
        line = (f"#gap start={utc_stamp(gap['start'])} end={utc_stamp(gap['end'])} "
                f"duration_s={gap['duration_s']:.3f} reason={gap['reason']}\n").encode("ascii")
        if self._fh is None:
            self._open_part()
        self._write_own(line)

    # -------------------------------------------------------------- main loop
    def run(self) -> dict:
        self._open_part()
        self._write_summary(status="running")
        gap: dict | None = None
        last_sync = last_summary = time.monotonic()
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if now - last_sync >= self.fsync_s:
                    self._sync()
                    last_sync = now
                if now - last_summary >= self.summary_s:
                    self._write_summary(status="running")
                    last_summary = now
                    if self.on_status:
                        self.on_status(self)
                if self.reader.ser is None:
                    if self.reader.open():
                        if not self.connections and self.waited_s is not None:
                            self.waited_s = round(time.time() - self.waited_s, 3)
                        self.connections += 1
                        if gap is not None:
                            self._reconnected(gap)
                            gap = None
                    else:
                        if gap is None and self.connections:
                            gap = {"start": time.time(), "reason": "port not available", "partial_line": False}
                        elif not self.connections and self.waited_s is None:
                            self.waited_s = time.time()   # not a gap: the port was never there yet
                        self._stop.wait(self.reconnect_s)
                        continue
                try:
                    data = self.reader.read()
                except PortReader.Disconnected as e:
                    gap = self._disconnected(str(e) or "disconnected")
                    continue
                if data:
                    self._feed(data)
        finally:
            self.reader.close()
            if self._buf:   # the last line without its line end: kept as is (the parser judges it)
                self.lines_in += 1
                self._write_lines(self._buf, 1)
                self._buf = b""
            if gap is not None:   # stopped while the port was away: the gap is still recorded
                gap["end"] = time.time()
                gap["duration_s"] = round(gap["end"] - gap["start"], 3)
                gap["open_at_stop"] = True
                self.gaps.append(gap)
                if self._fh is not None:
                    self._write_own((f"#gap start={utc_stamp(gap['start'])} end=stop "
                                     f"duration_s={gap['duration_s']:.3f} reason={gap['reason']}\n").encode("ascii"))
            self._close_part()
        return self.finish()

    # -------------------------------------------------------------- summary
    def _base_summary(self, status: str) -> dict:
        return {
            "status": status, "port": self.port, "experiment": str(self.cfg.root), "folder": str(self.dir),
            "started": utc_stamp(self.started), "updated": utc_stamp(),
            "bytes_received": self.bytes_in, "device_lines": self.lines_in, "capture_lines": self.comment_lines,
            "connections": self.connections, "gaps": list(self.gaps),
            "waited_for_port_s": self.waited_s if self.connections else None,
            "partial_lines_at_disconnect": self.partial_at_disconnect,
            "parts": [dict(p) for p in self.parts],
        }

    def _write_summary(self, status: str, extra: dict | None = None) -> None:
        s = self._base_summary(status)
        s.update(extra or {})
        self.dir.mkdir(parents=True, exist_ok=True)
        write_text(self.dir / "summary.json", json.dumps(s, indent=2, default=str) + "\n")

    def finish(self) -> dict:
        """Parse every part with ingest's parser; write quarantine.parquet and summary.json."""
        anchors = self.cfg.anchor_ids
        qrows = []
        totals: Counter = Counter()
        rej: Counter = Counter()
        skipped: Counter = Counter()
        for part in self.parts:
            path = self.dir / part["file"]
            parsed = parse(path, anchors, self.cfg.tags, self.cfg.max_distance_m)
            parsed.check_accounting()
            r = Counter(q[2] for q in parsed.quarantine)
            sets = int(np.unique(np.asarray(parsed.columns["set_index"])).size) if len(parsed.columns["set_index"]) else 0
            part.update({"lines_total": parsed.lines_total, "lines_accepted": parsed.lines_accepted,
                         "lines_rejected": len(parsed.quarantine), "rejected_by_reason": dict(sorted(r.items())),
                         "lines_skipped": sum(parsed.skipped.values()),
                         "lines_skipped_by_kind": dict(sorted(parsed.skipped.items())), "sets": sets})
            for line, raw, reason, detail in parsed.quarantine:
                qrows.append((part["file"], line, raw, reason, detail))
            totals.update({"lines_total": parsed.lines_total, "lines_accepted": parsed.lines_accepted,
                           "lines_rejected": len(parsed.quarantine), "lines_skipped": sum(parsed.skipped.values()),
                           "sets": sets})
            rej.update(r)
            skipped.update(parsed.skipped)
        qcols = {"source": [q[0] for q in qrows], "line": np.array([q[1] for q in qrows], np.int64),
                 "raw": [q[2] for q in qrows], "reason": [q[3] for q in qrows], "detail": [q[4] for q in qrows]}
        write_table(self.dir / "quarantine.parquet", to_table(qcols, QUARANTINE), QUARANTINE, "quarantine")
        rel = os.path.relpath(self.dir, self.cfg.root)
        extra = {k: int(totals.get(k, 0)) for k in ("lines_total", "lines_accepted", "lines_rejected",
                                                   "lines_skipped", "sets")}
        extra.update({"rejected_by_reason": dict(sorted(rej.items())),
                      "lines_skipped_by_kind": dict(sorted(skipped.items())),
                      "raw_tables": [{"file": f"{rel}/{p['file']}", "format": "uwbloc-serial"} for p in self.parts],
                      "files": ["summary.json", "quarantine.parquet"] + [p["file"] for p in self.parts]})
        self._write_summary(status="complete", extra=extra)
        return json.loads((self.dir / "summary.json").read_text())


def raw_tables_toml(summary: dict) -> str:
    return "".join(f'\n[[raw]]\nfile = "{t["file"]}"\nformat = "{t["format"]}"\n' for t in summary.get("raw_tables", []))
