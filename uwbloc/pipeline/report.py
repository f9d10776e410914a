"""Stage ``report``: the experiment's page (HTML and Markdown, figures inline), tables and figures.

Each topic contributes a section (``uwbloc/report/sections/``); this stage renders those
that apply and assembles ``artifacts/report/index.md`` and ``artifacts/report/index.html``
(the same content: the HTML is the Markdown rendered with markdown-it-py, plus links, a
table of contents and a stylesheet; figures are ``<img>`` with relative paths, so the folder
can be moved or served as is). Deterministic bytes.

The page answers first: the score table, the error CDF, error over time and the track
(section ``headline``), then the per-anchor range residuals, then the thesis' sections. The
header links the index over all experiments, the calibration experiment's page and the
artifacts (listed at the end, from each stage's summary). The stage reads artifacts only:
it never estimates.

Options (``[report]``): ``formats`` = ``["png"]`` (default) or with ``"pdf"`` (figures as
PDF too) and ``"tex"`` (tables as LaTeX too); ``thesis_figures`` = false (default) or true
(also draw the thesis' own figures: 4.8, 4.9, 7.1-7.7; the tables are always there);
``index`` = the index page, relative to the
experiment folder (default ``../../reports/index.html``: ``make all``'s ``reports/`` beside
``data/``).
"""

from __future__ import annotations

import html
import json
import os
import re
from urllib.parse import quote

os.environ.setdefault("MPLBACKEND", "Agg")

from uwbloc.errors import ConfigError
from uwbloc.pipeline.base import Output, STAGE_ORDER, SUMMARY, Stage, StageContext, register
from uwbloc.report.base import FORMATS, ReportContext, load_sections

DEFAULT_INDEX = "../../reports/index.html"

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
nav.links { margin-top: 6px; font-size: 14px; }
nav.links a { margin-right: 16px; }
section#scores h2 { margin-top: 14px; }
ul.artifacts { columns: 2; font-size: 13px; }
"""


def _md_to_html(md: str) -> str:
    from markdown_it import MarkdownIt  # lazy: markdown_it (~0.03 s), only when a page is written

    return MarkdownIt("commonmark", {"html": False}).enable("table").render(md)


def _slug(s: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", s.lower()).strip("-") or "section"


def page_html(title: str, meta: str, sections: list[tuple[str, str]], links: str = "", cards: str = "") -> str:
    """A full HTML page: header (title, meta, links), table of contents, sections (title, markdown)."""
    toc = " ".join(f'<a href="#{_slug(t)}">{html.escape(t)}</a>' for t, _ in sections)
    body = []
    for t, md in sections:
        body.append(f'<section id="{_slug(t)}">\n<h2>{html.escape(t)}</h2>\n{_md_to_html(md)}</section>\n')
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n<title>{html.escape(title)}</title>\n"
            f"<style>{CSS}</style>\n</head>\n<body>\n<header class=\"top\"><h1>{html.escape(title)}</h1>"
            f"<div class=\"meta\">{meta}</div>{links}</header>\n<main>\n"
            + (f'<nav class="toc">{toc}</nav>\n' if len(sections) > 1 else "") + cards + "".join(body)
            + "</main>\n</body>\n</html>\n")


def _params(exp) -> dict:
    s = exp.section("report")
    fm = s.list("formats", ["png"], item=str)
    bad = [f for f in fm if f not in FORMATS]
    if bad:
        raise ConfigError(exp.config_path, "report.formats", "a list of " + ", ".join(map(repr, FORMATS)), bad)
    formats = ["png"] + [f for f in FORMATS if f in fm and f != "png"]
    index = s.str("index", DEFAULT_INDEX)
    thesis = s.bool("thesis_figures", False)
    s.check_unknown()
    return {"formats": formats, "index": index, "thesis_figures": thesis}


def _rel_link(target, start) -> str:
    return os.path.relpath(os.path.abspath(target), os.path.abspath(start)).replace(os.sep, "/")


def _links(ctx: StageContext) -> tuple[str, str]:
    """(HTML nav, Markdown line): the index, the calibration experiment's page, the artifacts."""
    exp = ctx.exp
    out = ctx.out_dir
    items: list[tuple[str, str]] = [("All experiments (index)", _rel_link(exp.root / ctx.params.get("index", DEFAULT_INDEX), out))]
    cal = exp.data.get("apply", {}).get("calibration") if isinstance(exp.data.get("apply"), dict) else None
    if isinstance(cal, str):
        cdir = (exp.root / cal)
        items.append((f"Calibration: {os.path.basename(os.path.normpath(cal))}",
                      _rel_link(cdir / "artifacts" / "report" / "index.html", out)))
    items.append(("Artifacts", "#artifacts"))
    nav = '<nav class="links">' + "".join(f'<a href="{html.escape(quote(h, safe="/#:.-_~"))}">{html.escape(t)}</a>'
                                          for t, h in items) + "</nav>"
    md = " · ".join(f"[{t}]({quote(h, safe='/#:.-_~')})" for t, h in items)
    return nav, md


def _artifacts_md(ctx: StageContext) -> str:
    """Every file the other stages list in their summaries, linked (relative)."""
    exp = ctx.exp
    lines = []
    for st in STAGE_ORDER:
        if st == "report":
            continue
        sp = exp.stage_dir(st) / SUMMARY
        if not sp.exists():
            continue
        try:
            outs = sorted(json.loads(sp.read_text()).get("provenance", {}).get("outputs", {}))
        except (OSError, ValueError, AttributeError):
            outs = []
        files = [f"[{html.escape(SUMMARY)}]({quote(f'../{st}/{SUMMARY}')})"]
        for f in outs[:40]:
            files.append(f"[{_md_escape(f)}]({quote(f'../{st}/{f}')})")
        more = f" and {len(outs) - 40} more" if len(outs) > 40 else ""
        lines.append(f"- **{st}**: " + ", ".join(files) + more)
    return "\n".join(lines) + "\n" if lines else "No stage has written artifacts yet.\n"


def _md_escape(s: str) -> str:
    return re.sub(r"([\\`*_{}\[\]()<>#|!])", r"\\\1", s)


def _run(ctx: StageContext) -> dict:
    import matplotlib  # lazy: matplotlib (~0.3 s), only when the report is drawn

    matplotlib.use("Agg")
    exp = ctx.exp
    intro = (f"{exp.description}\n\n" if exp.description else "") + \
        f"Kind: {exp.kind}; {len(exp.anchors)} anchors; tags: {', '.join(t.id for t in exp.tags)}.\n"
    nav, md_links = _links(ctx)
    page = [f"# {exp.name}\n", intro, md_links + "\n"]
    sections: list[tuple[str, str]] = []
    rendered = []
    secs = [s for s in load_sections() if s.applies(exp)]
    for sec in ctx.progress(secs, total=len(secs), description=f"report {exp.name}"):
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
                fl = f"[md](tables/{c['name']}.md)" + (f", [tex]({c['tex']})" if c.get("tex") else "")
                md.append(f"**{c['caption']}** ({fl})\n\n" + c["markdown"] + (f"\n{c['note']}\n" if c.get("note") else ""))
            elif b.kind == "figure":
                md.append(f"![{c['caption']}]({c['png']})\n\n*{c['caption']}*"
                          + (f" ([pdf]({c['pdf']}))" if c.get("pdf") else "") + "\n")
        body = "\n".join(md)
        page.append(f"\n## {sec.title}\n")
        page.append(body)
        sections.append((sec.title, body))
    art = _artifacts_md(ctx)
    page.append("\n## Artifacts\n")
    page.append(art)
    sections.append(("Artifacts", art))
    ctx.write_text("index.md", "\n".join(page))
    meta = html.escape(intro.strip()).replace("\n\n", "<br>")
    ctx.write_text("index.html", page_html(exp.name, meta, sections, nav))
    return {"sections": rendered, "files": len(ctx.outputs), "formats": ctx.params["formats"]}


register(Stage(
    name="report", run=_run, help="Write the experiment's report: score table first, error CDF, error over time, tracks, then the thesis "
         "sections (PNG figures; --set formats='[\"png\",\"pdf\"]' adds PDF).",
    upstream=tuple(s for s in STAGE_ORDER if s != "report"), params=_params,
    outputs=(Output("index.html", "the page"), Output("index.md", "the page as Markdown"),
             Output("figures/*", "PNG (and PDF on request) figures, named by content", always=False),
             Output("tables/*", "Markdown (and LaTeX on request) tables", always=False)),
))
