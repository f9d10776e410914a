"""Peak memory of the whole ingest stage on a 300 MB serial log (issue 17).

The log is bench_ingest's generator (5-node D records with checksums, ~2 % missing, 0.1 %
bad lines) at ~3.9 M lines. A real ``uwbloc ingest`` runs as a subprocess of a fresh wrapper
process, which reports ``getrusage(RUSAGE_CHILDREN).ru_maxrss``: the peak RSS of the whole
stage (interpreter, libraries, reader, Parquet and MCAP writers), nothing else's. Target:
peak RSS <= 3x the file size. Also reported: wall time, lines/s and the artifacts' sizes.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

TARGET_BYTES = 300_000_000
BYTES_PER_LINE = 77.5      # of the generator's lines (checked after generating)

_WRAPPER = r"""
import json, resource, subprocess, sys, time
t0 = time.perf_counter()
p = subprocess.run([sys.executable, "-m", "uwbloc", "ingest", "-q", "--force", sys.argv[1]],
                   capture_output=True, text=True)
wall = time.perf_counter() - t0
ru = resource.getrusage(resource.RUSAGE_CHILDREN)
print(json.dumps({"rc": p.returncode, "stderr": p.stderr[-2000:], "maxrss_bytes": ru.ru_maxrss * 1024,
                  "wall_s": wall, "cpu_s": ru.ru_utime + ru.ru_stime}))
"""


def _experiment(root: Path, log: Path) -> None:
    from bench.bench_ingest import NODES

    cfg = ['[experiment]', 'name = "ingest-300mb"', 'kind = "localization"', '']
    for k, n in enumerate(NODES):
        cfg += ["[[anchors]]", f'id = "{n}"', f"x = {float(k)}", f"y = {float(k % 2)}", ""]
    cfg += ["[[tags]]", 'id = "T1"', "", "[[raw]]", f'file = "{log.name}"', 'format = "uwbloc-serial"', ""]
    (root / "experiment.toml").write_text("\n".join(cfg))


def measure(root: Path) -> dict:
    p = subprocess.run([sys.executable, "-c", _WRAPPER, str(root)], capture_output=True, text=True, check=True)
    return json.loads(p.stdout.strip().splitlines()[-1])


def run(target_bytes: int = TARGET_BYTES) -> list[dict]:
    from bench.bench_ingest import generate

    with tempfile.TemporaryDirectory() as d:
        root = Path(d) / "exp"
        root.mkdir()
        log = root / "serial.log"
        generate(log, int(target_bytes / BYTES_PER_LINE))
        size = log.stat().st_size
        _experiment(root, log)
        r = measure(root)
        if r["rc"] != 0:
            raise RuntimeError(f"uwbloc ingest failed: {r['stderr']}")
        s = json.loads((root / "artifacts" / "ingest" / "summary.json").read_text())
        sizes = {p.name: p.stat().st_size for p in (root / "artifacts" / "ingest").iterdir() if p.is_file()}
    ratio = r["maxrss_bytes"] / size
    return [{"name": f"ingest stage peak RSS / file size ({size / 1e6:.0f} MB serial log)", "value": ratio,
             "unit": "x file", "target": "<= 3", "met": bool(ratio <= 3.0), "maxrss_bytes": r["maxrss_bytes"],
             "file_bytes": size, "lines": s["lines_total"], "ranges": s["ranges"], "wall_seconds": r["wall_s"],
             "cpu_seconds": r["cpu_s"], "lines_per_cpu_s": s["lines_total"] / max(r["cpu_s"], 1e-9),
             "artifact_bytes": sizes}]


if __name__ == "__main__":
    tb = int(float(sys.argv[1])) if len(sys.argv) > 1 else TARGET_BYTES
    for e in run(tb):
        print(json.dumps(e, indent=1))
