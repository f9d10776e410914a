"""Fuzz benchmark (issue 17): >= 10,000 seeded hostile logs over every line format.

Every log goes through its format's registered reader; every 50th also through the real
ingest stage (Parquet, MCAP, summary). Targets: 0 crashes, 0 accounting mismatches (the
documented line rule), 0 quarantine byte mismatches, 0 invalid accepted ranges or times.
``make fuzz`` runs only this (``python -m bench.bench_fuzz``, exit 1 on any finding);
``make bench`` runs it with the others.

Seeds 0..N-1 (the in-suite test uses 17,000..): the failures listed in the result name the
seed, so ``uwbloc.fuzz.make_case(seed)`` rebuilds any failing log.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

N_LOGS = 10_000
INGEST_EVERY = 50


def run(n_logs: int = N_LOGS) -> list[dict]:
    from uwbloc import fuzz

    with tempfile.TemporaryDirectory() as d:
        c0, t0 = time.process_time(), time.perf_counter()
        t = fuzz.run(n_logs, Path(d), seed0=0, ingest_every=INGEST_EVERY)
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    doc = t.as_dict()
    common = {"unit": "logs", "logs": t.logs, "lines": t.lines, "ingest_runs": t.ingest_runs,
              "refused_whole_file": t.refused, "by_format": doc["by_format"], "cpu_seconds": cpu,
              "wall_seconds": wall}
    out = []
    for key, label in (("crashes", "crashes"), ("accounting_mismatches", "accounting mismatches"),
                       ("quarantine_mismatches", "quarantine byte mismatches"),
                       ("invalid_accepted", "invalid accepted values"), ("ingest_failures", "ingest stage failures")):
        e = {"name": f"fuzz {t.logs} logs: {label}", "value": doc[key], "target": "0",
             "met": bool(doc[key] == 0 and t.logs >= N_LOGS), **common}
        out.append(e)
    out[0]["reasons"] = doc["reasons"]
    out[0]["failures"] = doc["failures"]
    return out


def main() -> int:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else N_LOGS
    res = run(n)
    for e in res:
        print(f"{e['name']}: {e['value']}")
    print(json.dumps({k: v for k, v in res[0].items() if k not in ("name", "value", "target", "met", "unit")},
                     indent=1, default=str))
    return 0 if all(e["value"] == 0 for e in res) and res[0]["logs"] >= N_LOGS else 1


if __name__ == "__main__":
    sys.exit(main())
