"""``uwbloc live PORT|FILE`` (docs/live.md)."""

from __future__ import annotations

import json
import signal
import threading
from pathlib import Path
from typing import Annotated, Optional

import typer

from uwbloc.cli.app import app, console, out, parse_overrides
from uwbloc.errors import UwblocError


def _find_experiment(src: Path) -> Path | None:
    for p in [src.parent, *src.parent.parents] if src.exists() else []:
        if (p / "experiment.toml").exists():
            return p
    return None


@app.command(name="live")
def live(source: Annotated[str, typer.Argument(help="serial port (e.g. /dev/ttyUSB0) or a log file")],
         experiment: Annotated[Optional[Path], typer.Option("--experiment", "-e", help="experiment folder (anchors, tags); default: the folder above FILE")] = None,
         follow: Annotated[bool, typer.Option("--follow", "-f", help="FILE: keep reading what is appended (like tail -f)")] = False,
         port: Annotated[int, typer.Option("--port", help="Foxglove WebSocket port on 127.0.0.1 (0 = any free port)")] = 8765,
         no_server: Annotated[bool, typer.Option("--no-server", help="no WebSocket server (e.g. only --mcap)")] = False,
         mcap: Annotated[Optional[Path], typer.Option("--mcap", help="also write the messages to this MCAP file")] = None,
         baud: Annotated[int, typer.Option("--baud")] = 115200,
         algorithms: Annotated[str, typer.Option("--algorithms", help="comma-separated: ekf-separated, ekf-separated-robust")] = "ekf-separated,ekf-separated-robust",
         identify_after_s: Annotated[float, typer.Option("--identify-after-s", help="run the noise identification once a tag has this much data (0 = never)")] = 30.0,
         set_: Annotated[Optional[list[str]], typer.Option("--set", help="filter parameter KEY=VALUE (e.g. accel_sigma=0.8)")] = None,
         summary: Annotated[Optional[Path], typer.Option("--summary", help="write the run's summary (JSON) here")] = None):
    """Localize online (per tag) and publish poses, anchors, ranges and innovations to Foxglove."""
    from uwbloc.live.online import ALGORITHMS  # lazy: numba, foxglove, mcap: not for --help
    from uwbloc.live.publish import Publisher  # lazy: numba, foxglove, mcap: not for --help
    from uwbloc.live.run import FileSource, LiveRunner, SerialSource  # lazy: numba, foxglove, mcap: not for --help
    from uwbloc.live.setup import load  # lazy: numba, foxglove, mcap: not for --help

    src_path = Path(source)
    is_file = src_path.is_file()
    exp = experiment or (_find_experiment(src_path) if is_file else None)
    if exp is None:
        raise UwblocError("give the experiment folder with --experiment (anchors and tags come from its experiment.toml)")
    algs = tuple(a.strip() for a in algorithms.split(",") if a.strip())
    bad = [a for a in algs if a not in ALGORITHMS]
    if bad or not algs:
        raise UwblocError(f"--algorithms {algorithms!r}: known {', '.join(ALGORITHMS)}")
    if follow and not is_file:
        raise UwblocError(f"--follow: {source} is not a file")
    cfg = load(exp)
    pub = Publisher(None if no_server else port, mcap_path=mcap)
    ok = False
    try:
        runner = LiveRunner(cfg, pub, algs, parse_overrides(set_), identify_after_s or None)
        src = FileSource(src_path, follow) if is_file else SerialSource(source, baud)
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        signal.signal(signal.SIGINT, lambda *_: stop.set())
        if pub.port is not None:
            console.print(f"Foxglove: open ws://127.0.0.1:{pub.port}", highlight=False)
        s = runner.run(src, stop)
        ok = True
    finally:
        pub.close(ok)
    if summary is not None:
        from uwbloc.io.atomic import write_text  # lazy: --help imports uwbloc.cli and errors only

        write_text(summary, json.dumps(s, indent=2) + "\n")
    out.print(json.dumps({k: s[k] for k in ("lines_total", "lines_accepted", "lines_rejected", "lines_skipped", "poses")}
                         | {"latency_ms": s["latency_ms"], "noise": s["noise_identification"]["status"]}),
              highlight=False, markup=False)
