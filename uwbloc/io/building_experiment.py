"""Write a simulated building-day (``uwbloc simulate-building``): raw logs, truth, config.

The arrays come block by block from :func:`uwbloc.core.building_sim.blocks`; each block is
formatted with pyarrow's vectorised string kernels (a Python f-string per line would cost
minutes for the 86.4 M lines of a 100-tag day) and appended, so memory stays one block.
The lines are exactly what :func:`uwbloc.io.serial_writer.format_d_record` writes (``D``
records with NMEA checksums, host times with 3 decimals; the tests compare the two); the
truth files are the ``uwbloc-truth`` format (6 decimals).

Files (docs/scale.md):

- ``raw/uwb-YYYYMMDDTHHMM.log``: the capture rotated every ``rotate_minutes`` (a new file,
  with its own header, as a terminal logger started per period writes them); every tag
  interleaved in time order, as one base station prints them.
- ``truth/<tag>.csv``: per tag ``t,x,y,z,vx,vy,vz`` at its package times.
- ``experiment.toml`` (written last: a folder whose generation was killed has none, so it
  is not an experiment): anchors, tags, one ``[[raw]]`` per file, ``[timing]``,
  ``[localize] algorithms = ["ekf-separated"]`` (and ``self_calibrate = "off"`` unless
  ``--bias``: the ranges are bias-free by construction), ``[ground_truth]`` (``truth/{tag}.csv``
  with several tags: the score stage reads each tag's file), and ``[simulation]`` with every
  parameter, the counts and the arguments that regenerate the folder byte for byte.

Every file is written under a temporary name and renamed when complete (raw files as
their period ends, truth files at the end); a re-run first removes the temporaries a killed
run left and, at the end, files of an earlier simulation this one does not write.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from uwbloc.core import building_sim as bs
from uwbloc.errors import UwblocError
from uwbloc.io import atomic, toml_writer
from uwbloc.io.serial_writer import header

SIM_KIND = "building-day"
_HEX = [f"{i:02X}" for i in range(256)]


@dataclass(frozen=True)
class BuildingOptions:
    """What the ``uwbloc simulate-building`` command line sets."""

    seed: int
    tags: int = 100
    rate_hz: float = 10.0
    hours: float = 24.0
    anchors: int = 12
    poll: int = 8
    width_m: float = 60.0
    depth_m: float = 30.0
    rotate_minutes: int = 60
    bias: bool = False
    missing_rate: float | None = None
    start: str = "2026-01-05T00:00:00Z"

    def t0_s(self) -> float:
        try:
            t = _dt.datetime.fromisoformat(self.start.replace("Z", "+00:00"))
        except ValueError:
            raise ValueError(f"--start {self.start!r}: expected an ISO time such as 2026-01-05T00:00:00Z") from None
        if t.tzinfo is None:
            t = t.replace(tzinfo=_dt.timezone.utc)
        return t.timestamp()

    def params(self) -> bs.BuildingParams:
        if self.rotate_minutes < 1:
            raise ValueError("rotate_minutes must be >= 1")
        return bs.BuildingParams(seed=int(self.seed), n_tags=int(self.tags), rate_hz=float(self.rate_hz),
                                 duration_s=float(self.hours) * 3600.0, n_anchors=int(self.anchors),
                                 width_m=float(self.width_m), depth_m=float(self.depth_m), poll=int(self.poll),
                                 bias=bool(self.bias),
                                 missing="table4.4" if self.missing_rate is None else float(self.missing_rate),
                                 t0_s=self.t0_s())

    def args(self) -> list[str]:
        d = BuildingOptions(seed=0)
        a = ["--seed", str(int(self.seed))]
        for flag, name in (("--tags", "tags"), ("--rate", "rate_hz"), ("--hours", "hours"), ("--anchors", "anchors"),
                           ("--poll", "poll"), ("--width", "width_m"), ("--depth", "depth_m"),
                           ("--rotate-minutes", "rotate_minutes"), ("--start", "start")):
            v = getattr(self, name)
            if v != getattr(d, name):
                a += [flag, v if isinstance(v, str) else (repr(float(v)) if isinstance(v, float) else str(v))]
        if self.bias:
            a.append("--bias")
        if self.missing_rate is not None:
            a += ["--missing-rate", repr(float(self.missing_rate))]
        return a


# --- formatting (vectorised) ----------------------------------------------------------------

def _concat(arr) -> bytes:
    """The bytes of a pyarrow string array's values, back to back (each ends with its own LF)."""
    n = len(arr)
    if n == 0:
        return b""
    offs = np.frombuffer(arr.buffers()[1], np.int32)[arr.offset: arr.offset + n + 1]
    return arr.buffers()[2].to_pybytes()[int(offs[0]): int(offs[-1])]


def _values(arr) -> tuple[np.ndarray, np.ndarray]:
    n = len(arr)
    offs = np.frombuffer(arr.buffers()[1], np.int32)[arr.offset: arr.offset + n + 1].astype(np.int64)
    data = np.frombuffer(arr.buffers()[2], np.uint8)
    return offs, data


def _fixed(v: np.ndarray, decimals: int):
    """Floats as fixed-point text with ``decimals`` digits (no "-0.000000"), a pyarrow array."""
    scale = 10 ** decimals
    iv = np.rint(np.asarray(v, float) * scale).astype(np.int64)
    neg = iv < 0
    a = np.abs(iv)
    ip = pc.cast(pa.array(a // scale), pa.string())
    fp = pc.utf8_lpad(pc.cast(pa.array(a % scale), pa.string()), width=decimals, padding="0")
    sign = pc.if_else(pa.array(neg), pa.scalar("-"), pa.scalar(""))
    return pc.binary_join_element_wise(sign, ip, pa.scalar("."), fp, "")


def _time_ms(t_ms: np.ndarray, decimals: int):
    t_ms = np.asarray(t_ms, np.int64)
    sec = pc.cast(pa.array(t_ms // 1000), pa.string())
    frac = pc.utf8_lpad(pc.cast(pa.array((t_ms % 1000) * 10 ** (decimals - 3)), pa.string()), width=decimals,
                        padding="0")
    return pc.binary_join_element_wise(sec, pa.scalar("."), frac, "")


def format_block_lines(block: bs.Block, tags: list[str], anchors: list[str]) -> bytes:
    """The block's ``D`` records (with checksums), one per line, in the block's order."""
    n = len(block.t_ms)
    if n == 0:
        return b""
    tag_names = pa.array(tags, pa.string())
    node_names = pa.array([f"{a}=" for a in anchors], pa.string())
    cols = [pa.scalar("D"), _time_ms(block.t_ms, 3), pc.take(tag_names, pa.array(block.tag)),
            pc.cast(pa.array(block.seq), pa.string())]
    for k in range(block.polled.shape[1]):
        mm = block.mm[:, k]
        val = pc.if_else(pa.array(mm < 0), pa.scalar("-"), pc.cast(pa.array(np.maximum(mm, 0)), pa.string()))
        cols.append(pc.binary_join_element_wise(pc.take(node_names, pa.array(block.polled[:, k].astype(np.int32))),
                                                val, ""))
    body = pc.binary_join_element_wise(*cols, ",")
    offs, data = _values(body)
    seg = data[offs[0]: offs[-1]]
    cs = np.bitwise_xor.reduceat(seg, (offs[:-1] - offs[0]))
    cs_str = pc.take(pa.array(_HEX, pa.string()), pa.array(cs.astype(np.int32)))
    return _concat(pc.binary_join_element_wise(body, pa.scalar("*"), cs_str, pa.scalar("\n"), ""))


def _truth_lines(t_ms: np.ndarray, pos: np.ndarray, vel: np.ndarray):
    zero = pa.scalar("0.000000")
    rows = pc.binary_join_element_wise(_time_ms(t_ms, 6), _fixed(pos[:, 0], 6), _fixed(pos[:, 1], 6), zero,
                                       _fixed(vel[:, 0], 6), _fixed(vel[:, 1], 6), zero, ",")
    return pc.binary_join_element_wise(rows, pa.scalar("\n"), "")


def format_truth_rows(t_ms: np.ndarray, pos: np.ndarray, vel: np.ndarray) -> bytes:
    """``t,x,y,z,vx,vy,vz`` rows (uwbloc-truth, 6 decimals, z = vz = 0) for one tag."""
    if len(t_ms) == 0:
        return b""
    return _concat(_truth_lines(t_ms, pos, vel))


def truth_rows_per_tag(block: bs.Block) -> list[bytes]:
    """:func:`format_truth_rows` of every tag of a block, formatted in one pass."""
    T, m = block.truth_t_ms.shape
    if m == 0:
        return [b""] * T
    lines = _truth_lines(block.truth_t_ms.ravel(), block.truth_pos.reshape(-1, 2), block.truth_vel.reshape(-1, 2))
    offs, _ = _values(lines)
    data = lines.buffers()[2].to_pybytes()
    return [data[int(offs[k * m]): int(offs[(k + 1) * m])] for k in range(T)]


TRUTH_HEADER = b"t,x,y,z,vx,vy,vz\n"


# --- the folder ------------------------------------------------------------------------------

def raw_name(t0_s: float, part_start_s: float) -> str:
    t = _dt.datetime.fromtimestamp(t0_s + part_start_s, _dt.timezone.utc)
    return f"raw/uwb-{t:%Y%m%dT%H%M}.log"


def _fsync_replace(tmp: Path, final: Path) -> None:
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, final)


def _check_target(out: Path) -> None:
    cfg = out / "experiment.toml"
    if cfg.exists():
        text = cfg.read_text(encoding="utf-8", errors="replace")
        if f'kind = "{SIM_KIND}"' not in text:
            raise UwblocError(f"{out}: holds an experiment.toml that is not a simulated building-day; "
                              "refusing to overwrite it (choose another folder)")
        cfg.unlink()   # from here on the folder is not an experiment until the new config is written


def write_building(out_dir: str | Path, opts: BuildingOptions,
                   progress: Callable[[int, int], None] | None = None) -> dict:
    """Simulate the day and write the folder ``out_dir``; return the counts written."""
    out = Path(out_dir)
    p = opts.params()
    p.validate()
    _check_target(out)
    for sub in ("raw", "truth"):
        (out / sub).mkdir(parents=True, exist_ok=True)
        atomic.clean_temporaries(out / sub)
    tags, anchors = bs.tag_ids(p.n_tags), bs.anchor_ids(p.n_anchors)
    blocks_per_file = max(1, int(round(opts.rotate_minutes * 60.0 / bs.BLOCK_S)))
    truth_tmp = {t: atomic.temp_path_for(out / "truth" / f"{t}.csv") for t in tags}
    for path in truth_tmp.values():
        path.write_bytes(TRUTH_HEADER)
    files: list[dict] = []
    cur = None          # (name, tmp path, file object, lines)
    sets = ranges = obtained = 0
    hist = np.zeros(p.n_polled + 1, np.int64)
    file_header = header(None, anchors)
    try:
        for blk in bs.blocks(p):
            if blk.index % blocks_per_file == 0:
                if cur is not None:
                    _close_part(cur, out, files)
                name = raw_name(p.t0_s, blk.index * bs.BLOCK_S)
                tmp = atomic.temp_path_for(out / name)
                f = open(tmp, "wb")
                f.write(file_header)
                cur = [name, tmp, f, 2]
            cur[2].write(format_block_lines(blk, tags, anchors))
            cur[3] += len(blk.t_ms)
            for t, rows in zip(tags, truth_rows_per_tag(blk)):
                with open(truth_tmp[t], "ab") as tf:
                    tf.write(rows)
            ok = blk.mm >= 0
            sets += len(blk.t_ms)
            ranges += blk.mm.size
            obtained += int(ok.sum())
            hist += np.bincount(ok.sum(axis=1), minlength=p.n_polled + 1)
            if progress:
                progress(blk.index + 1, p.n_blocks)
        if cur is not None:
            _close_part(cur, out, files)
            cur = None
        for t in tags:
            _fsync_replace(truth_tmp[t], out / "truth" / f"{t}.csv")
    except BaseException:
        if cur is not None:
            cur[2].close()
        for path in [*(truth_tmp.values()), *([cur[1]] if cur is not None else [])]:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
        raise
    written = {f["file"] for f in files} | {f"truth/{t}.csv" for t in tags}
    for old in [*sorted((out / "raw").glob("*.log")), *sorted((out / "truth").glob("*.csv"))]:
        if old.relative_to(out).as_posix() not in written:
            old.unlink()
    counts = {"files": files, "sets": sets, "ranges": ranges, "ranges_obtained": obtained,
              "sets_with_n_valid": [int(v) for v in hist]}
    atomic.write_bytes(out / "experiment.toml", _config(out.resolve().name, opts, p, tags, anchors, counts))
    return counts


def _close_part(cur: list, out: Path, files: list[dict]) -> None:
    name, tmp, f, lines = cur
    f.close()
    _fsync_replace(tmp, out / name)
    files.append({"file": name, "lines": int(lines)})


def _config(name: str, opts: BuildingOptions, p: bs.BuildingParams, tags: list[str], anchors: list[str],
            counts: dict) -> bytes:
    cmd = " ".join(["uwbloc simulate-building", f"<folder>/{name}"] + opts.args())
    pre = ("# Simulated building-day, made by `uwbloc simulate-building`; see docs/scale.md.\n"
           f"# Regenerate (byte-identical) with:  {cmd}\n"
           "# Do not edit by hand: the [simulation] table describes how the files were made.\n")
    desc = (f"simulated building-day: {p.n_tags} tags at {p.rate_hz:g} Hz for {p.duration_s / 3600.0:g} h, "
            f"{p.n_anchors} anchors on a {p.width_m:g} m x {p.depth_m:g} m floor, {p.n_polled} polled per set; "
            f"{counts['sets']} sets in {len(counts['files'])} files; seed {p.seed}")
    parts = [pre, toml_writer.table("experiment", {"name": name, "kind": "localization", "description": desc,
                                                   "dimension": 2})]
    for aid, (x, y) in zip(anchors, bs.anchor_grid(p)):
        parts.append(toml_writer.table("anchors", {"id": aid, "x": float(x), "y": float(y), "z": 0.0}, array=True))
    for t in tags:
        parts.append(toml_writer.table("tags", {"id": t}, array=True))
    for f in counts["files"]:
        parts.append(toml_writer.table("raw", {"file": f["file"], "format": "uwbloc-serial"}, array=True))
    parts.append(toml_writer.table("timing", {"slot_s": p.slot_s}))
    # one truth file per tag: the score stage puts each tag's (safe) name into {tag}
    parts.append(toml_writer.table("ground_truth", {"file": f"truth/{tags[0]}.csv" if len(tags) == 1 else
                                                    "truth/{tag}.csv", "format": "uwbloc-truth",
                                                    "clock_offset_s": 0.0}))
    # the noise is identified per tag from the ranges (the stage's default, noise = "auto"). Without
    # --bias the ranges have no offsets or scale errors by construction, so the per-tag self-calibration
    # (a batch-selfcal solve of each tag's first 200 000 ranges, seconds to minutes a tag) is switched off; with
    # --bias the stage's default (auto) applies, as for a real building
    loc: dict = {"algorithms": ["ekf-separated"]}
    if not opts.bias:
        loc["self_calibrate"] = "off"
    parts.append(toml_writer.table("localize", loc))
    simtab = bs.describe(p)
    simtab.update({"kind": SIM_KIND, "truth": "truth/{tag}.csv", "rotate_minutes": int(opts.rotate_minutes),
                   "sets": int(counts["sets"]), "ranges": int(counts["ranges"]),
                   "ranges_obtained": int(counts["ranges_obtained"]),
                   "sets_with_n_valid": counts["sets_with_n_valid"],
                   "lines_per_file": [int(f["lines"]) for f in counts["files"]], "args": opts.args()})
    parts.append(toml_writer.table("simulation", simtab))
    return "\n".join(parts).encode("ascii")
