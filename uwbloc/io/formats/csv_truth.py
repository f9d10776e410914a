"""Ground-truth format "csv": any delimited text file, with a column mapping and units.

Configured in ``[ground_truth]`` (all keys but ``columns`` optional)::

    [ground_truth]
    file = "mocap.csv"
    format = "csv"
    columns = { t = "time", x = "x", y = "y", z = "z" }   # header names, or 0-based indices
    # optional columns: qx qy qz qw (orientation, body -> world), yaw (heading about z,
    # used when no quaternion), vx vy vz (velocity)
    time_unit = "s"        # s | ms | us | ns
    length_unit = "m"      # m | cm | mm   (positions and velocities)
    angle_unit = "rad"     # rad | deg     (yaw)
    delimiter = ","        # one character; " " = any whitespace
    header = true          # default: true when any column is given by name
    z = 0.0                # constant height when there is no z column

Rows that cannot be parsed (wrong field count, non-numeric, empty mapped field) are
counted in ``Truth.extras["rejected"]`` with their line number and reason, never dropped
silently; non-increasing times likewise. Unknown keys are a config error.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from uwbloc.config import Section
from uwbloc.errors import ConfigError, UwblocError
from uwbloc.io.formats import Truth, truth_reader
from uwbloc.io.formats.tum import finish_truth

TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
LENGTH_UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3}
ANGLE_UNITS = {"rad": 1.0, "deg": math.pi / 180.0}
FIELDS = ("t", "x", "y", "z", "qx", "qy", "qz", "qw", "yaw", "vx", "vy", "vz")


def _options(gt, exp) -> tuple[Section, dict]:
    cfg = exp.config_path if exp is not None else Path(gt.file)
    s = Section(cfg, "ground_truth", gt.options)
    cols = s.sub("columns")
    mapping: dict[str, str | int] = {}
    for k in FIELDS:
        if cols.has(k):
            v = cols.raw(k)
            if isinstance(v, bool) or not isinstance(v, (str, int)) or (isinstance(v, int) and v < 0):
                raise ConfigError(cfg, f"ground_truth.columns.{k}", "a column name or a 0-based index", v)
            mapping[k] = v
    cols.check_unknown()
    for k in ("t", "x", "y"):
        if k not in mapping:
            raise ConfigError(cfg, f"ground_truth.columns.{k}", "a column (t, x and y are required)")
    quat_keys = [k for k in ("qx", "qy", "qz", "qw") if k in mapping]
    if quat_keys and len(quat_keys) != 4:
        raise ConfigError(cfg, "ground_truth.columns", "all four of qx, qy, qz, qw (or none)", quat_keys)
    vel_keys = [k for k in ("vx", "vy", "vz") if k in mapping]
    if vel_keys and not {"vx", "vy"} <= set(vel_keys):
        raise ConfigError(cfg, "ground_truth.columns", "vx and vy (and optionally vz) together", vel_keys)
    opts = {
        "columns": mapping,
        "time_scale": TIME_UNITS[s.str("time_unit", "s", choices=tuple(TIME_UNITS))],
        "length_scale": LENGTH_UNITS[s.str("length_unit", "m", choices=tuple(LENGTH_UNITS))],
        "angle_scale": ANGLE_UNITS[s.str("angle_unit", "rad", choices=tuple(ANGLE_UNITS))],
        "delimiter": s.str("delimiter", ","),
        "header": s.bool("header", any(isinstance(v, str) for v in mapping.values())),
        "z": s.float("z", 0.0),
    }
    if len(opts["delimiter"]) != 1:
        raise ConfigError(cfg, "ground_truth.delimiter", "a single character", opts["delimiter"])
    if not opts["header"] and any(isinstance(v, str) for v in mapping.values()):
        raise ConfigError(cfg, "ground_truth.columns", "0-based indices when header = false", mapping)
    return s, opts


@truth_reader("csv", keys=("columns", "time_unit", "length_unit", "angle_unit", "delimiter", "header", "z"))
def read_csv_truth(gt, exp=None) -> Truth:
    s, o = _options(gt, exp)
    s.check_unknown()
    path = Path(gt.file)
    if not path.exists():
        raise UwblocError(f"ground truth file {path} does not exist")
    m = o["columns"]
    delim = None if o["delimiter"] == " " else o["delimiter"]
    t: list[float] = []
    pos: list[list[float]] = []
    quat: list[list[float]] | None = [] if "qx" in m else None
    use_yaw = quat is None and "yaw" in m
    if use_yaw:
        quat = []
    vel: list[list[float]] | None = [] if "vx" in m else None
    lines: list[int] = []
    rejected: list[tuple[int, str]] = []
    skipped = {"header": 0, "blank": 0, "comment": 0}
    idx: dict[str, int] | None = None if o["header"] else {k: int(v) for k, v in m.items()}
    n = 0
    with open(path, "rb") as f:
        for n, raw in enumerate(f, start=1):
            line = raw.decode("utf-8", "replace").strip()
            if not line:
                skipped["blank"] += 1
                continue
            if line.startswith("#"):
                skipped["comment"] += 1
                continue
            parts = [p.strip() for p in line.split(delim)]
            if idx is None:  # the header line
                names = [p.strip('"') for p in parts]
                idx = {}
                for k, v in m.items():
                    if isinstance(v, int):
                        idx[k] = v
                    elif v in names:
                        idx[k] = names.index(v)
                    else:
                        raise UwblocError(f"{path}: ground-truth column {v!r} (columns.{k}) not in the header "
                                          f"{names}")
                skipped["header"] += 1
                continue
            need = max(idx.values()) + 1
            if len(parts) < need:
                rejected.append((n, f"expected at least {need} fields, got {len(parts)}"))
                continue
            try:
                vals = {k: float(parts[i]) for k, i in idx.items()}
            except ValueError:
                rejected.append((n, "non-numeric or empty mapped field"))
                continue
            if not all(math.isfinite(v) for v in vals.values()):
                rejected.append((n, "non-finite value"))
                continue
            L = o["length_scale"]
            q = None
            if quat is not None:
                if use_yaw:
                    a = vals["yaw"] * o["angle_scale"]
                    q = [0.0, 0.0, math.sin(a / 2), math.cos(a / 2)]
                else:
                    q = [vals["qx"], vals["qy"], vals["qz"], vals["qw"]]
                    if math.hypot(*q) < 1e-9:
                        rejected.append((n, "zero quaternion"))
                        continue
            t.append(vals["t"] * o["time_scale"])
            pos.append([vals["x"] * L, vals["y"] * L, vals["z"] * L if "z" in vals else o["z"]])
            if q is not None:
                quat.append(q)
            if vel is not None:
                vel.append([vals["vx"] * L, vals["vy"] * L, vals.get("vz", 0.0) * L])
            lines.append(n)
    return finish_truth(path, t, pos, quat, vel, lines, rejected, n, skipped)
