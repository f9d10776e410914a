"""``uwbloc report-index DATA``: one page over every experiment in DATA.

Regenerated from every folder's ``artifacts/score/scores.json`` (and the report pages
that exist): a comparison matrix (rows: experiment and tag, columns: estimators, cells:
position RMSE coloured from the row's best to its worst, linking to the experiment's
page), a chart of the same numbers, and the full table (RMSE, min, max, median, p95,
velocity RMSE, n, PCRLB ratio). Writes ``<out>/index.html``, ``<out>/index.md`` and
``<out>/figures/rmse.png`` atomically; the bytes depend only on the inputs. Experiment cards
clip descriptions at a word boundary.
"""

from __future__ import annotations

import html
import json
import math
import os
from pathlib import Path
from typing import Annotated

import typer

from uwbloc.cli.app import app, out
from uwbloc.errors import UwblocError

COLS = [("rmse_m", "RMSE (m)", ".4f"), ("min_m", "min (m)", ".4f"), ("max_m", "max (m)", ".4f"),
        ("median_m", "median (m)", ".4f"), ("p95_m", "p95 (m)", ".4f"), ("vel_rmse_mps", "vel. RMSE (m/s)", ".4f"),
        ("n", "n", "d"), ("ratio", "RMSE/PCRLB", ".3f")]




def _fmt(v, f: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return format(v, f)


def collect(data: Path) -> list[dict]:
    """One record per experiment folder: name, kind, description, scores, page, offset, error."""
    from uwbloc.config import find_experiments, load_experiment  # lazy: --help imports uwbloc.cli and errors only

    recs = []
    for folder in find_experiments(data):
        rec: dict = {"folder": folder, "name": folder.name, "kind": "?", "description": "", "scores": {},
                     "page": None, "offset": None, "error": None}
        try:
            exp = load_experiment(folder)
            rec.update(name=exp.name, kind=exp.kind, description=exp.description,
                       simulated="simulation" in exp.data, has_truth=exp.ground_truth is not None)
        except UwblocError as e:
            rec["error"] = f"config: {e}"
            recs.append(rec)
            continue
        sj = folder / "artifacts" / "score" / "scores.json"
        if sj.exists():
            try:
                rec["scores"] = json.loads(sj.read_text())
                summ = json.loads((folder / "artifacts" / "score" / "summary.json").read_text())
                rec["offset"] = summ.get("clock_offset")
            except (ValueError, OSError) as e:
                rec["error"] = f"scores unreadable: {e}"
        for page in ("index.html", "index.md"):
            p = folder / "artifacts" / "report" / page
            if p.exists():
                rec["page"] = p
                break
        recs.append(rec)
    return recs


def _rel(p: Path | None, base: Path) -> str | None:
    return None if p is None else os.path.relpath(p.resolve(), base.resolve()).replace(os.sep, "/")


def _color(v: float, lo: float, hi: float) -> str:
    """Green (row best) -> amber -> red (row worst), on a log scale."""
    if not (math.isfinite(v) and lo > 0 and hi > lo):
        return "#e8f5e9"
    u = (math.log(v) - math.log(lo)) / (math.log(hi) - math.log(lo))
    stops = [(0.0, (200, 235, 205)), (0.5, (255, 236, 179)), (1.0, (248, 196, 196))]
    for (u0, c0), (u1, c1) in zip(stops, stops[1:]):
        if u <= u1:
            w = (u - u0) / (u1 - u0)
            return "#%02x%02x%02x" % tuple(round(a + w * (b - a)) for a, b in zip(c0, c1))
    return "#%02x%02x%02x" % stops[-1][1]


def _matrix(recs: list[dict]) -> tuple[list[str], list[tuple[dict, str, dict[str, dict]]]]:
    algs: list[str] = []
    rows = []
    for r in recs:
        by_tag: dict[str, dict[str, dict]] = {}
        for key, v in r["scores"].items():
            a, _, g = key.partition("/")
            if a not in algs:
                algs.append(a)
            by_tag.setdefault(g, {})[a] = v
        for g in sorted(by_tag):
            rows.append((r, g, by_tag[g]))
    from uwbloc.report.base import estimator_rank  # lazy: not for --help (the report's column order)

    algs.sort(key=estimator_rank)
    return algs, rows


def _chart(rows, algs, out_dir: Path) -> bool:
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib  # lazy: matplotlib (~0.3 s), only for the chart

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: matplotlib (~0.7 s with pyplot), only for the chart
    import numpy as np  # lazy: numpy, not for --help

    from uwbloc.io import atomic  # lazy: --help imports uwbloc.cli and errors only
    from uwbloc.report.base import figure_bytes  # lazy: --help imports uwbloc.cli and errors only
    from uwbloc.report.sections.scores import PALETTE  # lazy: --help imports uwbloc.cli and errors only

    if not rows:
        return False
    labels = [f"{r['name']} / {g}" for r, g, _ in rows]
    vals = np.array([[by.get(a, {}).get("rmse_m") or np.nan for a in algs] for _, _, by in rows], float)
    if not np.isfinite(vals).any():
        return False
    # a dot plot: one line per experiment/tag, one marker per estimator (compact for many rows)
    fig, ax = plt.subplots(figsize=(8.5, 1.2 + 0.32 * len(rows)))
    y = np.arange(len(rows))
    markers = "osD^vP*Xh<>"
    for j, a in enumerate(algs):
        ax.plot(vals[:, j], y, linestyle="none", marker=markers[j % len(markers)], ms=7, alpha=0.85,
                color=PALETTE[j % len(PALETTE)], label=a)
    for yi in y:
        fin_row = vals[yi][np.isfinite(vals[yi])]
        if fin_row.size:
            ax.plot([fin_row.min(), fin_row.max()], [yi, yi], color="0.75", lw=1, zorder=0)
    ax.set_yticks(y, labels, fontsize=8)
    finite = vals[np.isfinite(vals) & (vals > 0)]
    if finite.size and finite.max() / finite.min() > 30:
        ax.set_xscale("log")
    ax.set_xlabel("position RMSE (m)")
    ax.grid(axis="x", alpha=0.3, which="both")
    ax.set_ylim(len(rows) - 0.5, -0.5)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.tight_layout()
    atomic.write_bytes(out_dir / "figures" / "rmse.png", figure_bytes(fig, "png"))
    plt.close(fig)
    return True


def clip_words(text: str, n: int) -> str:
    """``text`` cut to at most ``n`` characters at a word boundary, with an ellipsis when cut."""
    text = " ".join((text or "").split())
    if len(text) <= n:
        return text
    cut = text[:n - 1]
    sp = cut.rfind(" ")
    if sp >= n // 2:
        cut = cut[:sp]
    return cut.rstrip(" ,;:.-") + "…"


CSS_EXTRA = """
td.cell a { color: inherit; text-decoration: none; display: block; }
td.best { font-weight: 700; }
.exp { border: 1px solid var(--line); border-radius: 8px; padding: 10px 14px; background: var(--soft); width: 300px; }
img.thumb { width: 100%; max-height: 220px; object-fit: contain; margin-top: 8px; }
.exp .n { font-weight: 600; }
.exp .d { font-size: 12px; color: var(--muted); }
.bad { color: #b42318; }
"""


def build(data: Path, out_dir: Path) -> tuple[str, str]:
    """(html, markdown) of the index; also writes the chart into out_dir/figures."""
    recs = collect(data)
    algs, rows = _matrix(recs)
    has_chart = _chart(rows, algs, out_dir)
    n_exp = len(recs)
    n_scored = sum(1 for r in recs if r["scores"])
    # --- markdown
    md = [f"# uwbloc results over `{data.name or data}`\n",
          f"{n_exp} experiments, {n_scored} scored against ground truth, {len(algs)} estimators.\n"]
    if rows:
        md.append("## Position RMSE (m) per experiment and estimator\n")
        md.append("| experiment / tag | " + " | ".join(algs) + " |")
        md.append("|---|" + "---|" * len(algs))
        for r, g, by in rows:
            link = _rel(r["page"], out_dir)
            name = f"[{r['name']}]({link})" if link else r["name"]
            md.append(f"| {name} / {g} | " + " | ".join(_fmt(by.get(a, {}).get("rmse_m"), ".4f") for a in algs) + " |")
        md.append("")
        if has_chart:
            md.append("![RMSE per experiment and estimator](figures/rmse.png)\n")
        md.append("## All metrics\n")
        md.append("| experiment | estimator | " + " | ".join(c[1] for c in COLS) + " |")
        md.append("|---|---|" + "---|" * len(COLS))
        for r, g, by in rows:
            for a in algs:
                if a in by:
                    md.append(f"| {r['name']} | {a}/{g} | " + " | ".join(_fmt(by[a].get(k), f) for k, _, f in COLS) + " |")
        md.append("")
    md.append("## Experiments\n")
    md.append("| experiment | kind | scored | page | note |")
    md.append("|---|---|---|---|---|")
    for r in recs:
        link = _rel(r["page"], out_dir)
        note = r["error"] or (r["description"] or "")
        md.append(f"| {r['name']} | {r['kind']} | {len(r['scores'])} | " + (f"[page]({link})" if link else "–")
                  + f" | {note.replace('|', '/')} |")
    text_md = "\n".join(md) + "\n"

    # --- html
    from uwbloc.pipeline.report import CSS  # lazy: the pipeline, not for --help (one stylesheet for all pages)

    e = html.escape
    parts = [f"<p>{n_exp} experiments, {n_scored} scored against ground truth, {len(algs)} estimators. "
             "Cells: position RMSE (Eq. 7.3), coloured from the best estimator of the row (green) to its worst (red); "
             "click an experiment for its page.</p>"]
    if rows:
        parts.append("<h2 id=\"matrix\">Position RMSE per experiment and estimator</h2><table><tr><th>experiment / tag</th>"
                     + "".join(f"<th>{e(a)}</th>" for a in algs) + "</tr>")
        for r, g, by in rows:
            link = _rel(r["page"], out_dir)
            vals = [by.get(a, {}).get("rmse_m") for a in algs]
            fin = [v for v in vals if isinstance(v, (int, float)) and math.isfinite(v) and v > 0]
            lo, hi = (min(fin), max(fin)) if fin else (math.nan, math.nan)
            name = f'<a href="{e(link)}">{e(r["name"])}</a>' if link else e(r["name"])
            tag = "" if g in ("", None) else f" / {e(g)}"
            sim = " <span title=\"simulated\">(sim)</span>" if r.get("simulated") else ""
            cells = []
            for a, v in zip(algs, vals):
                if v is None:
                    cells.append("<td>–</td>")
                    continue
                ratio = by[a].get("ratio")
                tip = f"{a}/{g}: RMSE {v:.4f} m, max {_fmt(by[a].get('max_m'), '.3f')} m, n {by[a].get('n')}" + (
                    f", {ratio:.2f}x PCRLB" if isinstance(ratio, (int, float)) else "")
                best = " best" if fin and v == lo and len(fin) > 1 else ""
                inner = f"{v:.4f}" + (f" <small>({ratio:.2f}×)</small>" if isinstance(ratio, (int, float)) else "")
                inner = f'<a href="{e(link)}#scores">{inner}</a>' if link else inner
                cells.append(f'<td class="cell{best}" style="background:{_color(v, lo, hi)}" title="{e(tip)}">{inner}</td>')
            parts.append(f"<tr><td>{name}{tag}{sim}</td>" + "".join(cells) + "</tr>")
        parts.append("</table><p><em>(n×) = RMSE / PCRLB for simulated experiments.</em></p>")
        if has_chart:
            parts.append('<img src="figures/rmse.png" alt="RMSE per experiment and estimator">')
        parts.append("<h2 id=\"all\">All metrics</h2><table><tr><th>experiment</th><th>estimator</th>"
                     + "".join(f"<th>{e(c[1])}</th>" for c in COLS) + "</tr>")
        for r, g, by in rows:
            for a in algs:
                if a in by:
                    parts.append(f"<tr><td>{e(r['name'])}</td><td style=\"text-align:left\">{e(a)}/{e(g)}</td>"
                                 + "".join(f"<td>{_fmt(by[a].get(k), f)}</td>" for k, _, f in COLS) + "</tr>")
        parts.append("</table>")
    parts.append("<h2 id=\"experiments\">Experiments</h2><div class=\"cards\">")
    for r in recs:
        link = _rel(r["page"], out_dir)
        name = f'<a href="{e(link)}">{e(r["name"])}</a>' if link else e(r["name"])
        best = min(((v.get("rmse_m"), k) for k, v in r["scores"].items() if v.get("rmse_m") is not None), default=None)
        line = f"best: {e(best[1])} {best[0]:.3f} m" if best else ("no scores" if r["kind"] == "localization" else "")
        off = r.get("offset") or {}
        if off.get("mode") == "estimated" and off.get("offset_s") is not None:
            line += f" · clock offset {off['offset_s']:+.3f} s"
        err = f'<div class="d bad">{e(r["error"])}</div>' if r["error"] else ""
        thumb = ""
        if r["page"] is not None:  # the tracks figure as a thumbnail, if the page has one
            for fig in ("track_view.png", "estimates_vs_truth.png", "calibration_linear_model.png"):
                fp = r["page"].parent / "figures" / fig
                if fp.exists():
                    thumb = (f'<a href="{e(link)}"><img class="thumb" src="{e(_rel(fp, out_dir))}" '
                             f'alt="{e(r["name"])}: {fig[:-4]}"></a>')
                    break
        parts.append(f'<div class="exp"><div class="n">{name}</div><div class="d">{e(r["kind"])}'
                     f'{" · simulated" if r.get("simulated") else ""}</div><div class="d">{line}</div>'
                     f'<div class="d">{e(clip_words(r["description"], 160))}</div>{err}{thumb}</div>')
    parts.append("</div>")
    title = f"uwbloc results: {data.name or data}"
    text_html = ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
                 f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n<title>{e(title)}</title>\n"
                 f"<style>{CSS}{CSS_EXTRA}</style>\n</head>\n<body>\n<header class=\"top\"><h1>{e(title)}</h1>"
                 f"<div class=\"meta\">every estimator on every experiment, from each folder's scores.json</div></header>\n"
                 "<main>\n" + "\n".join(parts) + "\n</main>\n</body>\n</html>\n")
    return text_html, text_md


@app.command(name="report-index")
def report_index(data: Annotated[Path, typer.Argument(help="folder of experiment folders (data/)")],
                 out_dir: Annotated[Path, typer.Option("--out", "-o", help="where index.html/.md go")] = Path("reports"),
                 quiet: Annotated[bool, typer.Option("--quiet", "-q")] = False):
    """Write the index page over all experiments (every estimator on every experiment)."""
    from uwbloc.io import atomic  # lazy: --help imports uwbloc.cli and errors only

    if not data.is_dir():
        raise UwblocError(f"{data}: not a folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    text_html, text_md = build(data, out_dir)
    atomic.write_text(out_dir / "index.html", text_html)
    atomic.write_text(out_dir / "index.md", text_md)
    if not quiet:
        out.print(f"wrote {out_dir / 'index.html'}")
