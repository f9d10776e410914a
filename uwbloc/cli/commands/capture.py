"""``uwbloc capture PORT EXPERIMENT`` and ``uwbloc emulate LINK`` (docs/live.md)."""

from __future__ import annotations

import json
import signal
from pathlib import Path
from typing import Annotated, Optional

import typer

from uwbloc.cli.app import app, console, out
from uwbloc.errors import UwblocError


@app.command(name="capture")
def capture(port: Annotated[str, typer.Argument(help="serial port, e.g. /dev/ttyUSB0 or /dev/serial/by-id/...")],
            experiment: Annotated[Path, typer.Argument(help="experiment folder (its experiment.toml gives anchors and tags)")],
            baud: Annotated[int, typer.Option("--baud", help="baud rate")] = 115200,
            rotate_mb: Annotated[float, typer.Option("--rotate-mb", help="start a new part after this many MiB")] = 64.0,
            rotate_s: Annotated[float, typer.Option("--rotate-s", help="start a new part after this many seconds")] = 3600.0,
            out_dir: Annotated[Optional[Path], typer.Option("--out", help="capture folder (default EXPERIMENT/raw/capture-<UTC>)")] = None,
            quiet: Annotated[bool, typer.Option("--quiet", "-q")] = False):
    """Record the base station's serial output into the experiment (stop with Ctrl-C or SIGTERM)."""
    from uwbloc.live.capture import Capture, raw_tables_toml  # lazy: --help imports uwbloc.cli and errors only

    if not (experiment / "experiment.toml").exists():
        raise UwblocError(f"{experiment}: no experiment.toml (create the experiment folder first: anchors, tags)")
    if rotate_mb <= 0 or rotate_s <= 0:
        raise UwblocError("--rotate-mb and --rotate-s must be > 0")

    def status(c):
        if not quiet:
            console.print(f"capture: {c.lines_in} lines, {c.bytes_in} bytes, {len(c.gaps)} gaps, part {len(c.parts)}",
                          highlight=False)

    cap = Capture(port, experiment, baud=baud, rotate_bytes=int(rotate_mb * (1 << 20)), rotate_s=rotate_s,
                  out_dir=out_dir, on_status=status)
    cap.install_signal_handlers()
    if not quiet:
        console.print(f"capturing {port} into {cap.dir} (Ctrl-C to stop)", highlight=False)
    s = cap.run()
    if not quiet:
        out.print(f"{s['lines_total']} lines in {len(s['parts'])} part(s): {s['lines_accepted']} accepted, "
                  f"{s['lines_rejected']} rejected, {s['lines_skipped']} skipped; {len(s['gaps'])} gap(s)",
                  highlight=False)
        out.print(f"summary: {cap.dir / 'summary.json'}\nadd to experiment.toml:" + raw_tables_toml(s), highlight=False,
                  markup=False)


@app.command(name="emulate")
def emulate(link: Annotated[Path, typer.Argument(help="path of the port to create (a symlink to the pty)")],
            preset: Annotated[str, typer.Option("--preset", help="protocol parameters: thesis-after, thesis-before")] = "thesis-after",
            sets: Annotated[int, typer.Option("--sets", help="measurement sets to emit (protocol source)")] = 1000,
            tags: Annotated[int, typer.Option("--tags", help="> 0: that many tags at --rate-hz instead of the protocol")] = 0,
            rate_hz: Annotated[float, typer.Option("--rate-hz", help="sets per second per tag (--tags)")] = 10.0,
            lines: Annotated[int, typer.Option("--lines", help="lines to emit with --tags")] = 10000,
            speed: Annotated[float, typer.Option("--speed", help="1 = real time, 10 = ten times faster, 0 = as fast as read")] = 1.0,
            unplugs: Annotated[int, typer.Option("--unplugs", help="simulated unplug/replug events, evenly spread")] = 0,
            gap_s: Annotated[float, typer.Option("--gap-s", help="seconds each unplug lasts")] = 0.3,
            seed: Annotated[int, typer.Option("--seed")] = 0,
            manifest: Annotated[Optional[Path], typer.Option("--manifest", help="write the emitted counts here (JSON)")] = None):
    """A base station on a pseudo-terminal: the chapter-4 protocol (or many tags), serial format."""
    from uwbloc.live import emulator as E  # lazy: --help imports uwbloc.cli and errors only

    if link.exists() and not link.is_symlink():
        raise UwblocError(f"{link}: exists and is not a symlink (the emulator will not overwrite it)")
    if tags > 0:
        src = E.multi_tag_lines(tags, rate_hz, n_lines=lines, seed=seed)
        total = lines
        info = {"source": "multi-tag", "tags": tags, "rate_hz": rate_hz, "seed": seed}
        nodes = ["0x1", "0x2", "0x3", "0x4", "0x5"]
    else:
        try:
            p = E.preset(preset)
        except KeyError as e:
            raise UwblocError(str(e)) from None
        src = E.protocol_lines(p, sets, seed=seed)
        total = sets
        info = E.protocol_info(p, sets, seed, preset)
        nodes = list(p.nodes)
    at = [round(total * (i + 1) / (unplugs + 1)) for i in range(unplugs)]
    emu = E.Emulator(link, speed=speed, unplug_at=at, gap_s=gap_s, manifest=manifest, nodes=nodes, info=info)
    signal.signal(signal.SIGTERM, lambda *_: emu.stop())
    signal.signal(signal.SIGINT, lambda *_: emu.stop())
    console.print(f"emulating a base station on {link} (waiting for a reader)", highlight=False)
    st = emu.run(src)
    out.print(json.dumps({k: st[k] for k in ("data_lines", "other_lines", "lines_generated")} |
                         {"connections": len(st["connections"]), "unplugs": len(st["unplugs"])}), highlight=False)
