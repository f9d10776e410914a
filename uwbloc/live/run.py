"""``uwbloc live``: lines in (serial port or file), poses out (Foxglove WebSocket, MCAP).

Every line is accounted for, as in ingest: parsed by the exact path of the serial parser
(:func:`uwbloc.io.formats.uwbloc_serial.parse_line`, the grammar of docs/raw-log-format.md
with its reason codes), then checked against the experiment (unknown tag / node, absurd
distance, time going backwards, a repeat of the previous line) as ingest does; a rejected
line is counted by reason and published on ``/live/quarantine``. T records (raw TWR
timestamps) are counted and not localized live.

Per accepted D record (one measurement set): ``/live/ranges/<tag>`` (uwbloc.RangeSet), and
per online algorithm (:mod:`uwbloc.live.online`) ``/live/<alg>/<tag>/pose``
(foxglove.PoseInFrame) and ``/live/<alg>/<tag>/innovation`` (uwbloc.Innovation); the
anchors on ``/live/anchors`` (foxglove.SceneUpdate) at the start and every 2 s.

Noise identification: once a tag has ``identify_after_s`` of data, the offline path's
identification (``uwbloc.core.estimators.noise.identify_noise``, when the estimators have
it) runs in a child process on a copy of that tag's sets so far, and the filters switch to its
per-anchor range sigmas and acceleration sigma; without it the configured values stay
(``[apply] sigma_m``, the filters' ``accel_sigma``). The summary says which happened.

Latency: from the moment the chunk holding a line's end was read (``time.perf_counter``)
to the moment its last message was handed to the sinks; p50/p99/max in the summary.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

from uwbloc.io.formats import _rangelog as R
from uwbloc.io.formats.uwbloc_serial import Reject, parse_line
from uwbloc.io.mcap_io import to_ns
from uwbloc.live._identify import run_in_child
from uwbloc.live.capture import PortReader
from uwbloc.live.online import ALGORITHMS, OnlineFilter, SetBuffer
from uwbloc.live.setup import LiveConfig
from uwbloc.schemas.foxglove import anchor_scene, time_msg


def _num(v: float) -> str:
    """A JSON number (``null`` for NaN/inf, which JSON has not)."""
    return repr(float(v)) if math.isfinite(v) else "null"


class FileSource:
    """Chunks of a file; with ``follow``, keeps reading what is appended (like ``tail -f``)."""

    def __init__(self, path: str | Path, follow: bool = False, poll_s: float = 0.02, chunk: int = 1 << 16):
        self.path, self.follow, self.poll_s, self.chunk = Path(path), follow, poll_s, chunk
        self.fh = open(self.path, "rb")

    def read(self, stop: threading.Event) -> bytes | None:
        b = self.fh.read(self.chunk)
        if b:
            return b
        if not self.follow:
            return None
        stop.wait(self.poll_s)
        return b""

    def close(self) -> None:
        self.fh.close()


class SerialSource:
    """A serial port that reconnects (see :class:`uwbloc.live.capture.PortReader`)."""

    def __init__(self, port: str, baud: int = 115200, reconnect_s: float = 0.1):
        self.r = PortReader(port, baud, timeout_s=0.02)
        self.reconnect_s = reconnect_s
        self.gaps = 0
        self.cut = False

    def read(self, stop: threading.Event) -> bytes | None:
        if self.r.ser is None and not self.r.open():
            stop.wait(self.reconnect_s)
            return b""
        try:
            return self.r.read()
        except PortReader.Disconnected:
            self.gaps += 1
            self.cut = True   # the runner ends a line the disconnect cut (it is rejected by itself)
            return b""

    def close(self) -> None:
        self.r.close()


class LiveRunner:
    def __init__(self, cfg: LiveConfig, publisher, algorithms: tuple[str, ...] = ALGORITHMS,
                 params: dict | None = None, identify_after_s: float | None = 30.0, keep_latency: bool = True):
        self.R = R
        self.cfg = cfg
        self.pub = publisher
        self.algorithms = tuple(algorithms)
        self.params = dict(params or {})
        self.filters: dict[str, OnlineFilter] = {}
        self.buffers: dict[str, SetBuffer] = {}
        self.identify_after_s = identify_after_s
        self.sigma = np.full(len(cfg.anchor_ids), cfg.sigma_m)
        self.accel_sigma: float | None = None
        self.noise: dict = {"status": "pending" if identify_after_s else "off", "source": "configured",
                            "sigma_m": self.sigma.tolist()}
        self._noise_thread: threading.Thread | None = None
        self.anchor_set = set(cfg.anchor_ids)
        self.tag_set = set(cfg.tags) if cfg.tags is not None else None
        self.lines = 0
        self.accepted = 0
        self.rejected: Counter = Counter()
        self.skipped: Counter = Counter()
        self.t_records = 0
        self.disconnects = 0
        self.poses = 0
        self.latency: list[float] = []
        self.keep_latency = keep_latency
        self._last_t = -np.inf
        self._last_line = None
        self._buf = b""
        self._last_anchor_pub = -1e9
        self._quoted: dict[str, str] = {}
        self._nodelists: dict[tuple, str] = {}
        self._anchor_list = ",".join(json.dumps(a) for a in cfg.anchor_ids)
        self.warm_up()
        for tag in cfg.tags or []:   # the configured tags' channels exist before the first line
            self.pub.advertise(f"/live/ranges/{tag}", "uwbloc.RangeSet")
            for a in self.algorithms:
                self.pub.advertise(f"/live/{a}/{tag}/pose", "foxglove.PoseInFrame")
                self.pub.advertise(f"/live/{a}/{tag}/innovation", "uwbloc.Innovation")
        self.publish_anchors()

    def warm_up(self) -> None:
        """Load what the first set needs (scipy.stats, the numba kernels from their cache)
        before the first line is read: otherwise the first lines wait seconds."""
        A = self.cfg.anchors
        ok = np.all(np.isfinite(A[:, :2]), axis=1)
        if ok.sum() < self.cfg.dimension + 1:
            return
        c = np.nanmean(A[ok], axis=0)
        c[2] = 0.0 if not np.isfinite(c[2]) else c[2] - 1.0
        d = np.sqrt(np.nansum((np.nan_to_num(A) - c) ** 2, axis=1))
        mm = [int(v * 1000) if o else -1 for v, o in zip(d, ok)]
        f = OnlineFilter(A, self.cfg.anchor_ids, self.sigma, self.cfg.dimension, float(c[2]), self.cfg.slot_s,
                         self.algorithms, self.params, self.cfg.max_distance_m)
        for k in range(3):
            f.process("warm-up", 0.5 * k, self.cfg.anchor_ids, mm)

    # ------------------------------------------------------------------ messages
    def publish_anchors(self) -> None:
        A = self.cfg.anchors
        pts = [(a, *map(float, np.nan_to_num(A[j]))) for j, a in enumerate(self.cfg.anchor_ids)
               if np.all(np.isfinite(A[j, :2]))]
        t = to_ns(max(self._last_t, 0.0)) if np.isfinite(self._last_t) else 0
        self.pub.publish("/live/anchors", "foxglove.SceneUpdate", t, anchor_scene(t, pts))
        self._last_anchor_pub = time.monotonic()

    def _reject(self, lineno: int, raw: bytes, reason: str, detail: str | None) -> None:
        self.rejected[reason] += 1
        t = to_ns(self._last_t) if np.isfinite(self._last_t) else 0
        self.pub.publish("/live/quarantine", "foxglove.Log", t, {
            "timestamp": time_msg(t), "level": 3, "name": "live", "file": "live", "line": int(lineno),
            "message": f"{reason}: {detail or ''} | raw={raw[:200]!r}"})

    def _filter(self, tag: str) -> OnlineFilter:
        f = self.filters.get(tag)
        if f is None:
            f = self.filters[tag] = OnlineFilter(
                self.cfg.anchors, self.cfg.anchor_ids, self.sigma, self.cfg.dimension,
                self.cfg.tag_height.get(tag), self.cfg.slot_s, self.algorithms, self.params, self.cfg.max_distance_m)
            if self.accel_sigma is not None:
                f.set_noise(self.sigma, self.accel_sigma, self.noise["source"])
        return f

    # ------------------------------------------------------------------ lines
    def feed(self, data: bytes, t_arrival: float) -> None:
        buf = self._buf + data
        cut = buf.rfind(b"\n")
        if cut < 0:
            self._buf = buf
            return
        complete, self._buf = buf[:cut], buf[cut + 1:]
        for raw in complete.split(b"\n"):
            self.line(raw, t_arrival, True)

    def finish(self) -> None:
        if self._buf:
            self.line(self._buf, time.perf_counter(), False)
            self._buf = b""
        if self._noise_thread is not None:
            self._noise_thread.join()

    def line(self, raw: bytes, t_arrival: float, has_eol: bool) -> None:
        R = self.R
        self.lines += 1
        n = self.lines
        content = raw[:-1] if raw.endswith(b"\r") else raw
        try:
            rec = parse_line(content, has_eol)
        except Reject as r:
            self._reject(n, raw, r.reason, r.detail)
            return
        if rec[0] == "skip":
            self.skipped[rec[1]] += 1
            return
        if rec[0] == "T":
            self.t_records += 1
            self.skipped["t_record_not_localized_live"] += 1
            return
        _, t, tag, seq, nodes, mm = rec
        if self.tag_set is not None and tag not in self.tag_set:
            self._reject(n, raw, R.UNKNOWN_TAG, f"tag {tag} is not in [[tags]]")
            return
        bad = next((x for x in nodes if x not in self.anchor_set), None)
        if bad is not None:
            self._reject(n, raw, R.UNKNOWN_NODE, f"node {bad} is not in [[anchors]]")
            return
        big = next((v for v in mm if v >= 0 and v / 1000.0 > self.cfg.max_distance_m), None)
        if big is not None:
            self._reject(n, raw, R.ABSURD, f"{big} mm > max_distance_m {self.cfg.max_distance_m}")
            return
        if content == self._last_line:
            self._reject(n, raw, R.DUPLICATE_LINE, "same bytes as the previous line")
            return
        if t < self._last_t:
            self._reject(n, raw, R.TIME_BACKWARDS, f"time {t} < {self._last_t}")
            return
        self.accepted += 1
        self._last_t = t
        self._last_line = content
        self.process_set(tag, t, nodes, mm, seq, n)
        if self.keep_latency:
            self.latency.append(time.perf_counter() - t_arrival)
        if time.monotonic() - self._last_anchor_pub > 2.0:
            self.publish_anchors()

    def process_set(self, tag, t, nodes, mm, seq, lineno) -> None:
        tn = to_ns(t)
        # hand-built JSON (as ingest.mcap does): json.dumps per message would be most of the cost
        ts = f'{{"sec":{tn // 1_000_000_000},"nsec":{tn % 1_000_000_000}}}'
        q = self._quoted
        tq = q.get(tag) or q.setdefault(tag, json.dumps(tag))
        key = tuple(nodes)
        nl = self._nodelists.get(key)
        if nl is None:
            nl = self._nodelists[key] = ",".join(json.dumps(x) for x in key)
        dist = ",".join("null" if v < 0 else repr(v / 1000.0) for v in mm)
        valid = ",".join("false" if v < 0 else "true" for v in mm)
        self.pub.publish(f"/live/ranges/{tag}", "uwbloc.RangeSet", tn, (
            f'{{"timestamp":{ts},"set_index":{int(seq)},"tag":{tq},"nodes":[{nl}],"distance_m":[{dist}],'
            f'"valid":[{valid}],"line":{int(lineno)}}}').encode())
        f = self._filter(tag)
        for e in f.process(tag, t, nodes, mm):
            base = f"/live/{e.algorithm}/{tag}"
            x, y, z = (_num(v) for v in e.pos)
            self.pub.publish(f"{base}/pose", "foxglove.PoseInFrame", tn, (
                f'{{"timestamp":{ts},"frame_id":"world","pose":{{"position":{{"x":{x},"y":{y},"z":{z}}},'
                f'"orientation":{{"x":0.0,"y":0.0,"z":0.0,"w":1.0}}}}}}').encode())
            tr = float(e.cov_pos[0, 0] + e.cov_pos[1, 1] + e.cov_pos[2, 2])
            inn = ",".join("null" if v is None or v != v else repr(v) for v in e.innovation)
            stat = ",".join(f'"{s}"' for s in e.status)
            nodes_all = self._anchor_list
            self.pub.publish(f"{base}/innovation", "uwbloc.Innovation", tn, (
                f'{{"timestamp":{ts},"algorithm":"{e.algorithm}","tag":{tq},"set_index":{int(seq)},'
                f'"nis":{_num(e.nis)},"nis_dof":{e.nis_dof},"n_used":{e.n_used},"n_rejected":{e.n_rejected},'
                f'"nodes":[{nodes_all}],"innovation_m":[{inn}],"status":[{stat}],'
                f'"sigma_pos_m":{_num(math.sqrt(tr)) if tr >= 0 else "null"}}}').encode())
            self.poses += 1
        if self.identify_after_s:
            b = self.buffers.get(tag)
            if b is None:
                b = self.buffers[tag] = SetBuffer(self.cfg.anchor_ids)
            if self.noise["status"] == "pending" and self._noise_thread is None:
                b.add(t, nodes, mm, self.cfg.max_distance_m)
                if b.span_s >= self.identify_after_s:
                    snap = b.copy()   # the line loop goes on; the identification gets the data so far
                    self.noise["status"] = "running"
                    self._noise_thread = threading.Thread(target=self._identify, args=(tag, snap), daemon=True)
                    self._noise_thread.start()

    def _identify(self, tag: str, buf: SetBuffer) -> None:
        try:
            # in a separate process: the identification runs for seconds and would hold the
            # GIL against the line loop (latency)
            res = run_in_child(buf, tag, self.cfg.anchors, self.sigma, self.cfg.dimension,
                               self.cfg.tag_height.get(tag), self.cfg.slot_s, self.params)
        except Exception as e:  # noqa: BLE001 - the live run goes on with the configured values; reported
            self.noise.update({"status": "failed", "error": f"{type(e).__name__}: {e}"})
            return
        if res is None:
            self.noise.update({"status": "unavailable",
                               "detail": "uwbloc.core.estimators.noise.identify_noise not found: configured values kept"})
            return
        if isinstance(res, str):
            self.noise.update({"status": res, "detail": "the identification gave no estimate: configured values kept"})
            return
        sigma, accel = res
        self.sigma = np.where(np.isfinite(sigma) & (sigma > 0), sigma, self.sigma)
        self.accel_sigma = accel
        self.noise.update({"status": "applied", "source": "identified", "tag": tag, "sets": len(buf.t),
                           "span_s": buf.span_s, "sigma_m": self.sigma.tolist(), "accel_sigma": accel})
        for f in list(self.filters.values()):
            f.set_noise(self.sigma, accel, "identified")

    # ------------------------------------------------------------------ loop
    def run(self, source, stop: threading.Event, max_lines: int | None = None) -> dict:
        try:
            while not stop.is_set():
                data = source.read(stop)
                if data is None:
                    break
                if data:
                    self.feed(data, time.perf_counter())
                if getattr(source, "cut", False):
                    source.cut = False
                    self.disconnects += 1
                    if self._buf:
                        self.line(self._buf, time.perf_counter(), False)
                        self._buf = b""
                if max_lines is not None and self.lines >= max_lines:
                    break
        finally:
            self.finish()
            source.close()
        return self.summary()

    def summary(self) -> dict:
        lat = np.asarray(self.latency) * 1000.0
        q = (lambda p: float(np.percentile(lat, p))) if lat.size else (lambda p: None)
        return {
            "lines_total": self.lines, "lines_accepted": self.accepted,
            "lines_rejected": int(sum(self.rejected.values())), "rejected_by_reason": dict(sorted(self.rejected.items())),
            "lines_skipped": int(sum(self.skipped.values())), "lines_skipped_by_kind": dict(sorted(self.skipped.items())),
            "tags": sorted(self.filters), "algorithms": list(self.algorithms), "poses": self.poses,
            "disconnects": self.disconnects,
            "latency_ms": {"n": int(lat.size), "p50": q(50), "p99": q(99), "max": float(lat.max()) if lat.size else None},
            "noise_identification": dict(self.noise), "messages": self.pub.count,
            "pid": os.getpid(),
        }
