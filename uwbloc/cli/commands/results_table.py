"""``uwbloc results-table DATA [--readme README.md]``: estimator x recording results.

Reads every ``DATA/real-*/artifacts/score/scores.json`` (and ``windows.json`` when the
recording is scored on an evaluation window too) and builds one Markdown table: per
recording and algorithm the 2D error statistics (RMSE, median, p95, max, in metres; with
several tags on one body, the mean over the tags of RMSE, median and p95 and the largest
max, as issue 6 defines the goal), the published figure beside it where the dataset's
authors give one. With ``--out FILE`` the table is written as its own Markdown file (``make
all``: ``reports/results.md``, untracked); with ``--readme`` the block between ``<!--
results:begin -->`` and ``<!-- results:end -->`` in that file is replaced (nothing else is
touched; ``make readme``); with neither the table is printed.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from uwbloc.cli.app import app, out
from uwbloc.errors import UwblocError

BEGIN = "<!-- results:begin -->"
END = "<!-- results:end -->"

# published 2D RMSE (m) by recording-name pattern -> {algorithm label: value}, with the source
PUBLISHED: list[tuple[str, dict[str, float], str]] = [
    (r"hanyang.*nlos", {"LS": 0.98, "ESKF": 0.94}, "authors' RMSD_results.txt, their window"),
    (r"hanyang.*los", {"LS": 1.04, "ESKF": 1.12}, "authors' RMSD_results.txt, their window"),
]


def published_for(name: str) -> tuple[dict[str, float], str] | None:
    for pat, vals, src in PUBLISHED:
        if re.search(pat, name, re.IGNORECASE):
            return vals, src
    return None


def _agg(per_tag: list[dict[str, Any]]) -> dict[str, float | None]:
    def mean(k: str) -> float | None:
        v = [d.get(k) for d in per_tag if isinstance(d.get(k), (int, float))]
        return sum(v) / len(v) if v else None

    mx = [d.get("max_m") for d in per_tag if isinstance(d.get("max_m"), (int, float))]
    return {"rmse_m": mean("rmse_m"), "median_m": mean("median_m"), "p95_m": mean("p95_m"),
            "max_m": max(mx) if mx else None, "n": sum(int(d.get("n") or 0) for d in per_tag),
            "tags": len(per_tag),
            "per_tag": {d["_tag"]: d.get("rmse_m") for d in per_tag}}


def collect(data: Path) -> list[dict[str, Any]]:
    """One row per (recording, scope, algorithm): scope "run" or "window"."""
    rows = []
    for exp in sorted(Path(data).glob("real-*")):
        sc = exp / "artifacts" / "score" / "scores.json"
        if not sc.exists():
            continue
        scores = json.loads(sc.read_text())
        win = exp / "artifacts" / "score" / "windows.json"
        windows = json.loads(win.read_text()) if win.exists() else {}
        for scope, src in (("whole run", scores), ("window", _window_scores(windows))):
            by_alg: dict[str, list[dict[str, Any]]] = {}
            for key, s in src.items():
                if not isinstance(s, dict) or "/" not in key:
                    continue
                alg, tag = key.split("/", 1)
                by_alg.setdefault(alg, []).append(dict(s, _tag=tag))
            for alg, lst in sorted(by_alg.items()):
                rows.append(dict(_agg(lst), recording=exp.name, scope=scope, algorithm=alg))
    return rows


def _window_scores(windows: dict[str, list]) -> dict[str, dict]:
    """Pool an estimator's windows into one figure (RMSE over all windowed errors)."""
    out_: dict[str, dict] = {}
    for key, ws in windows.items():
        ws = [w for w in ws if isinstance(w, dict) and isinstance(w.get("rmse_m"), (int, float)) and w.get("n")]
        if not ws:
            continue
        n = sum(int(w["n"]) for w in ws)
        rmse = math.sqrt(sum(w["rmse_m"] ** 2 * int(w["n"]) for w in ws) / n)
        out_[key] = {"rmse_m": rmse, "n": n, "max_m": max(w.get("max_m") or 0.0 for w in ws),
                     "median_m": ws[0].get("median_m") if len(ws) == 1 else None,
                     "p95_m": ws[0].get("p95_m") if len(ws) == 1 else None}
    return out_


def _f(v: Any) -> str:
    return f"{v:.3f}" if isinstance(v, (int, float)) and math.isfinite(v) else "-"


def markdown(rows: list[dict[str, Any]]) -> str:
    if not rows:
        return "_No scored real recordings yet: run `make all` with ../shared/datasets present._\n"
    lines = ["| recording | scored on | estimator | RMSE (m) | median (m) | p95 (m) | max (m) | n | best | published (2D RMSE, m) |",
             "|---|---|---|---:|---:|---:|---:|---:|:---:|---|"]
    best: dict[tuple[str, str], float] = {}
    for r in rows:
        k = (r["recording"], r["scope"])
        if isinstance(r["rmse_m"], (int, float)):
            best[k] = min(best.get(k, math.inf), r["rmse_m"])
    shown_pub: set[tuple[str, str]] = set()
    for r in rows:
        k = (r["recording"], r["scope"])
        pub = published_for(r["recording"])
        ptxt = ""
        if pub and k not in shown_pub and (r["scope"] == "window" or not any(
                x["recording"] == r["recording"] and x["scope"] == "window" for x in rows)):
            ptxt = " / ".join(f"{a} {v:.2f}" for a, v in pub[0].items()) + f" ({pub[1]})"
            shown_pub.add(k)
        est = r["algorithm"] + (f" (mean of {r['tags']} tags)" if r["tags"] > 1 else "")
        is_best = isinstance(r["rmse_m"], (int, float)) and r["rmse_m"] == best.get(k)
        lines.append(f"| {r['recording']} | {r['scope']} | {est} | {_f(r['rmse_m'])} | {_f(r['median_m'])} | "
                     f"{_f(r['p95_m'])} | {_f(r['max_m'])} | {r['n']} | {'*' if is_best else ''} | {ptxt} |")
    multi = [r for r in rows if r["tags"] > 1 and r["scope"] == "whole run"]
    if multi:
        lines += ["", "Per-tag RMSE (m) of the multi-tag recordings:", "",
                  "| recording | estimator | " + " | ".join(sorted(multi[0]["per_tag"])) + " |",
                  "|---|---|" + "---:|" * len(multi[0]["per_tag"])]
        for r in multi:
            lines.append(f"| {r['recording']} | {r['algorithm']} | "
                         + " | ".join(_f(r["per_tag"].get(t)) for t in sorted(multi[0]["per_tag"])) + " |")
    lines += ["", "Generated by `uwbloc results-table` from `data/real-*/artifacts/score/` (2D errors against "
              "the recordings' own ground truth; `*` = best estimator of that recording and scope)."]
    ext = sorted({r["algorithm"] for r in rows if r["algorithm"].startswith("authors-")})
    if ext:
        lines += ["", f"{', '.join(ext)}: the authors' own estimates from the dataset, brought in with "
                  "`[[localize.external]]` and scored by the same scorer, with the clock offset fitted on our "
                  "estimators; with the offset fixed at 0 (the authors' convention) the scorer reproduces the "
                  "published figures (tests/test_hanyang.py)."]
    return "\n".join(lines) + "\n"


def replace_block(text: str, table: str) -> str:
    if BEGIN not in text or END not in text or text.index(BEGIN) > text.index(END):
        raise UwblocError(f"no '{BEGIN}' ... '{END}' block in the file: add both markers where the table goes")
    a = text.index(BEGIN) + len(BEGIN)
    b = text.index(END)
    return text[:a] + "\n" + table + text[b:]


@app.command(name="results-table")
def results_table(data: Annotated[Path, typer.Argument(help="folder of experiment folders (data/)")],
                  readme: Annotated[Optional[Path], typer.Option("--readme", help="replace the results block in this file")] = None,
                  out_file: Annotated[Optional[Path], typer.Option(
                      "--out", help="write the table as its own Markdown file (what `make all` does: reports/results.md)")] = None):
    """Results table (estimator x recording) from data/real-*/artifacts/score; into a file or the README."""
    from uwbloc.io import atomic  # lazy: --help imports uwbloc.cli and errors only

    table = markdown(collect(data))
    if out_file is not None:
        out_file.parent.mkdir(parents=True, exist_ok=True)
        atomic.write_text(out_file, "# Results on the public recordings\n\n"
                          f"Generated by `uwbloc results-table {data.name or data} --out {out_file.name}` "
                          "(`make all`); `make readme` copies it into docs/results.md.\n\n" + table)
        out.print(f"wrote {out_file}")
    if readme is None:
        if out_file is None:
            typer.echo(table, nl=False)  # plain text: no console wrapping of the Markdown rows
        return
    new = replace_block(readme.read_text(encoding="utf-8"), table)
    atomic.write_text(readme, new)
    out.print(f"updated the results block in {readme}")
