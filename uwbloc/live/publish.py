"""Where live messages go: a Foxglove WebSocket server (``foxglove-sdk``) and/or an MCAP file.

Both carry the same channels with the same JSON schemas as the offline recordings
(:mod:`uwbloc.schemas`: Foxglove well-known ``foxglove.PoseInFrame``, ``foxglove.SceneUpdate``,
``foxglove.Log`` and uwbloc's ``uwbloc.RangeSet``, ``uwbloc.Innovation``). A message is
encoded once and the same bytes go to every sink. The server listens on loopback only
(127.0.0.1) unless told otherwise; Foxglove connects to ``ws://127.0.0.1:PORT``.
The MCAP is written through :class:`uwbloc.io.mcap_io.Recording` (atomic: a temporary file
renamed on close, so an interrupted run leaves no half-written file).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from uwbloc.io.mcap_io import Recording, encode, schema_for


class Publisher:
    def __init__(self, ws_port: int | None = 8765, host: str = "127.0.0.1", mcap_path: str | Path | None = None,
                 name: str = "uwbloc live"):
        self.server = None
        self.ctx = None
        self._channels: dict[str, Any] = {}
        self._schemas: dict[str, Any] = {}
        self.count = 0
        if ws_port is not None:
            import foxglove  # lazy: the foxglove SDK, only when a WebSocket server is asked for

            self._fg = foxglove
            self.ctx = foxglove.Context()
            self.server = foxglove.start_server(name=name, host=host, port=int(ws_port), context=self.ctx)
        self.rec = None
        if mcap_path is not None:
            self.rec = Recording(mcap_path, stage="live")
            self.rec.__enter__()

    @property
    def port(self) -> int | None:
        return None if self.server is None else int(self.server.port)

    def _channel(self, topic: str, schema_name: str):
        ch = self._channels.get(topic)
        if ch is None:
            sch = self._schemas.get(schema_name)
            if sch is None:
                sch = self._schemas[schema_name] = self._fg.Schema(
                    name=schema_name, encoding="jsonschema", data=json.dumps(schema_for(schema_name)).encode())
            ch = self._channels[topic] = self._fg.Channel(topic, schema=sch, message_encoding="json", context=self.ctx)
        return ch

    def advertise(self, topic: str, schema_name: str) -> None:
        """Create a channel before its first message (clients can subscribe at once)."""
        if self.server is not None:
            self._channel(topic, schema_name)

    def publish(self, topic: str, schema_name: str, t_ns: int, msg: dict[str, Any] | bytes) -> None:
        data = msg if isinstance(msg, bytes) else encode(msg)
        if self.server is not None:
            self._channel(topic, schema_name).log(data, log_time=int(t_ns))
        if self.rec is not None:
            self.rec.write(topic, schema_name, int(t_ns), data)
        self.count += 1

    def close(self, ok: bool = True) -> None:
        if self.rec is not None:
            if ok:
                self.rec.__exit__(None, None, None)
            else:
                self.rec.__exit__(RuntimeError, RuntimeError("live run failed"), None)
            self.rec = None
        if self.server is not None:
            self.server.stop()
            self.server = None
