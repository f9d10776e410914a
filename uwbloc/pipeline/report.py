"""Stage ``report``: the experiment's page (HTML and Markdown, figures inline), tables and figures.

Each topic contributes a section (``uwbloc/report/sections/``); this stage renders those
that apply and assembles ``artifacts/report/index.md`` and ``artifacts/report/index.html``
(the same content: the HTML is the Markdown rendered with markdown-it-py, plus a table of
contents, a headline of the experiment's scores and a stylesheet; figures are ``<img>``
with relative paths, so the folder can be moved or served as is). Deterministic bytes.
"""

from __future__ import annotations

import html
import json
import os
import re

os.environ.setdefault("MPLBACKEND", "Agg")

from uwbloc.pipeline.base import STAGE_ORDER, Stage, StageContext, register

CSS = """
:root { --fg:#1d232a; --muted:#5b6670; --line:#d8dee4; --bg:#ffffff; --accent:#1f6feb; --soft:#f4f7fa; }
* { box-sizing: border-box; }
body { font: 15px/1.55 -apple-system, "Segoe UI", Roboto, Helvetica, Arial, sans-serif; color: var(--fg);
       background: var(--bg); margin: 0; }
header.top { background: #16202b; color: #fff; padding: 18px 32px; }
header.top h1 { margin: 0 0 4px 0; font-size: 24px; }
header.top .meta { color: #b8c4d0; font-size: 14px; }
header.top a { color: #9cc4ff; }
main { max-width: 1180px; margin: 0 auto; padding: 8px 32px 48px 32px; }
nav.toc { background: var(--soft); border: 1px solid var(--line); border-radius: 6px; padding: 8px 16px;
          margin: 16px 0; font-size: 14px; }
nav.toc a { margin-right: 14px; color: var(--accent); text-decoration: none; }
h2 { border-bottom: 2px solid var(--line); padding-bottom: 4px; margin-top: 36px; }
table { border-collapse: collapse; margin: 10px 0 6px 0; font-size: 14px; }
th, td { border: 1px solid var(--line); padding: 4px 10px; }
th { background: var(--soft); text-align: left; }
td { text-align: right; font-variant-numeric: tabular-nums; }
td:first-child { text-align: left; }
tr:nth-child(even) td { background: #fafbfc; }
img { max-width: 100%; height: auto; border: 1px solid var(--line); border-radius: 4px; background: #fff; }
p em { color: var(--muted); }
.cards { display: flex; flex-wrap: wrap; gap: 12px; margin: 16px 0; }
.card { border: 1px solid var(--line); border-radius: 8px; padding: 10px 14px; min-width: 170px; background: var(--soft); }
.card .k { font-size: 12px; color: var(--muted); }
.card .v { font-size: 22px; font-weight: 600; }
.card .s { font-size: 12px; color: var(--muted); }
code { background: var(--soft); padding: 1px 4px; border-radius: 3px; }
"""


MAX_CARDS = 8


def _md_to_html(md: str) -> str:
    from markdown_it import MarkdownIt

    return MarkdownIt("commonmark", {"html": False}).enable("table").render(md)


def _slug(s: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", s.lower()).strip("-") or "section"


def score_cards(exp) -> str:
    """Headline cards (one per estimator: RMSE, n) from score/scores.json, if present."""
    p = exp.stage_dir("score") / "scores.json"
    if not p.exists():
        return ""
    try:
        scores = json.loads(p.read_text())
    except ValueError:
        return ""
    cards = []
    best = min((v.get("rmse_m") for v in scores.values() if v.get("rmse_m") is not None), default=None)
    items = list(scores.items())
    more = ""
    if len(items) > MAX_CARDS:  # many estimators x tags: the best ones, the rest in Table 7.2
        items = sorted(items, key=lambda kv: (kv[1].get("rmse_m") is None, kv[1].get("rmse_m") or 0.0, kv[0]))
        more = (f'<div class="card"><div class="k">{len(scores) - MAX_CARDS} more</div>'
                f'<div class="v">…</div><div class="s">see Table 7.2 below</div></div>')
        items = items[:MAX_CARDS]
    for key, v in items:
        r = v.get("rmse_m")
        star = " ★" if r is not None and r == best and len(scores) > 1 else ""
        extra = f"n = {v.get('n', 0)}"
        if v.get("ratio") is not None:
            extra += f" · {v['ratio']:.2f}× PCRLB"
        cards.append(f'<div class="card"><div class="k">{html.escape(key)}{star}</div>'
                     f'<div class="v">{"–" if r is None else f"{r:.3f} m"}</div>'
                     f'<div class="s">RMSE · {html.escape(extra)}</div></div>')
    return '<div class="cards">' + "".join(cards) + more + "</div>\n" if cards else ""


def page_html(title: str, meta: str, sections: list[tuple[str, str]], cards: str = "") -> str:
    """A full HTML page: header, table of contents, cards, sections (title, markdown)."""
    toc = " ".join(f'<a href="#{_slug(t)}">{html.escape(t)}</a>' for t, _ in sections)
    body = []
    for t, md in sections:
        body.append(f'<section id="{_slug(t)}">\n<h2>{html.escape(t)}</h2>\n{_md_to_html(md)}</section>\n')
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n<title>{html.escape(title)}</title>\n"
            f"<style>{CSS}</style>\n</head>\n<body>\n<header class=\"top\"><h1>{html.escape(title)}</h1>"
            f"<div class=\"meta\">{meta}</div></header>\n<main>\n"
            + (f'<nav class="toc">{toc}</nav>\n' if sections else "") + cards + "".join(body)
            + "</main>\n</body>\n</html>\n")


def _run(ctx: StageContext) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    from uwbloc.report.base import ReportContext, load_sections

    exp = ctx.exp
    intro = (f"{exp.description}\n\n" if exp.description else "") + \
        f"Kind: {exp.kind}; {len(exp.anchors)} anchors; tags: {', '.join(t.id for t in exp.tags)}.\n"
    page = [f"# {exp.name}\n", intro]
    sections: list[tuple[str, str]] = []
    rendered = []
    for sec in load_sections():
        if not sec.applies(exp):
            continue
        rc = ReportContext(ctx, sec)
        sec.render(rc)
        if not rc.blocks:
            continue
        rendered.append(sec.name)
        md = []
        for b in rc.blocks:
            c = b.content
            if b.kind == "text":
                md.append(c["markdown"] + "\n")
            elif b.kind == "table":
                md.append(f"**{c['caption']}** ([md](tables/{c['name']}.md), [tex](tables/{c['name']}.tex))\n\n"
                          + c["markdown"] + (f"\n{c['note']}\n" if c.get("note") else ""))
            elif b.kind == "figure":
                md.append(f"![{c['caption']}]({c['png']})\n\n*{c['caption']}* ([pdf]({c['pdf']}))\n")
        body = "\n".join(md)
        page.append(f"\n## {sec.title}\n")
        page.append(body)
        sections.append((sec.title, body))
    ctx.write_text("index.md", "\n".join(page))
    meta = html.escape(intro.strip()).replace("\n\n", "<br>")
    ctx.write_text("index.html", page_html(exp.name, meta, sections, score_cards(exp)))
    return {"sections": rendered, "files": len(ctx.outputs)}


register(Stage(
    name="report", run=_run, help="Write the experiment's report: score table first, error CDF, error over time, tracks, then the thesis "
         "sections (PNG figures; --set formats='[\"png\",\"pdf\"]' adds PDF).",
    upstream=tuple(s for s in STAGE_ORDER if s != "report"),
))
