"""Report building blocks: sections registered by topic, tables (Markdown + LaTeX),
figures (PNG + PDF, deterministic bytes).

A report section is a module in ``uwbloc/report/sections/`` defining ``SECTION``
(a :class:`ReportSection`). The report stage renders every section that applies to the
experiment, in ``order``, into ``artifacts/report/`` and assembles the page.
"""

from __future__ import annotations

import importlib
import io
import math
import pkgutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

import uwbloc.report.sections as _sections
from uwbloc.config import Experiment
from uwbloc.io import atomic


@dataclass
class ReportSection:
    name: str
    title: str
    render: Callable[["ReportContext"], None]
    applies: Callable[[Experiment], bool] = lambda exp: True
    order: int = 100


@dataclass
class Block:
    kind: str  # "text" | "table" | "figure"
    section: str
    content: dict[str, Any] = field(default_factory=dict)


def _fmt(v: Any, fmt: str | None) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    if fmt and isinstance(v, (int, float)):
        return format(v, fmt)
    return str(v)


def _tex_escape(s: str) -> str:
    for a, b in (("\\", r"\textbackslash{}"), ("&", r"\&"), ("%", r"\%"), ("$", r"\$"), ("#", r"\#"),
                 ("_", r"\_"), ("{", r"\{"), ("}", r"\}"), ("~", r"\textasciitilde{}"), ("^", r"\^{}")):
        s = s.replace(a, b)
    return s.replace("–", "--")


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]], fmts: Sequence[str | None] | None = None) -> str:
    fmts = list(fmts or [None] * len(header))
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(v, fmts[i] if i < len(fmts) else None) for i, v in enumerate(r)) + " |")
    return "\n".join(lines) + "\n"


def latex_table(header: Sequence[str], rows: Sequence[Sequence[Any]], caption: str, label: str,
                fmts: Sequence[str | None] | None = None) -> str:
    fmts = list(fmts or [None] * len(header))
    cols = "l" + "r" * (len(header) - 1)
    out = ["\\begin{table}[htbp]", "\\centering", f"\\caption{{{_tex_escape(caption)}}}", f"\\label{{{label}}}",
           f"\\begin{{tabular}}{{{cols}}}", "\\hline",
           " & ".join(_tex_escape(h) for h in header) + " \\\\", "\\hline"]
    for r in rows:
        out.append(" & ".join(_tex_escape(_fmt(v, fmts[i] if i < len(fmts) else None)) for i, v in enumerate(r)) + " \\\\")
    out += ["\\hline", "\\end{tabular}", "\\end{table}"]
    return "\n".join(out) + "\n"


# the order estimators are shown in (tables, legends, the index's columns): the thesis' filters,
# their robust variants, the smoothers, then the rest by name
ESTIMATOR_ORDER = ("ekf-normal", "ekf-separated", "ekf-robust", "ekf-separated-robust", "rts", "batch", "batch-selfcal",
                   "selfloc", "rigid-ekf", "rigid-rts")


def estimator_rank(key: str) -> tuple[int, str]:
    """Sort key for an estimator name or an ``algorithm/tag`` key: ESTIMATOR_ORDER, then by name."""
    a = key.split("/")[0]
    return (ESTIMATOR_ORDER.index(a) if a in ESTIMATOR_ORDER else len(ESTIMATOR_ORDER), key)


PNG_DPI = 100  # ~900 px for a 9-inch figure: sharp on the page (max 1180 px wide), 2x cheaper than 150


def figure_bytes(fig, fmt: str) -> bytes:
    """Render a matplotlib figure to bytes with no timestamps (same bytes every run)."""
    buf = io.BytesIO()
    md = {"png": {"Software": None}, "pdf": {"CreationDate": None, "ModDate": None, "Producer": None, "Creator": None},
          "svg": {"Date": None}}.get(fmt, {})
    # no bbox_inches="tight": it draws the figure twice; every section lays its figures out
    # itself (tight_layout or fixed margins)
    fig.savefig(buf, format=fmt, metadata=md, dpi=PNG_DPI if fmt == "png" else None)
    return buf.getvalue()


FORMATS = ("png", "pdf", "tex")  # [report] formats: PNG figures always; PDF figures, LaTeX tables on request


def subplots(nrows: int = 1, ncols: int = 1, *, figsize=None, **kw):
    """``pyplot.subplots`` without pyplot: a bare ``matplotlib.figure.Figure`` (saved through
    the Agg canvas by ``savefig``). Importing pyplot costs 0.3-0.6 s, a tenth of a report;
    these figures need no window manager and no global state."""
    from matplotlib.figure import Figure   # lazy: matplotlib is heavy, only when a figure is drawn

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols, **kw)


def read_parquet(path, columns: Sequence[str] | None = None):
    """A Parquet file as a pyarrow Table, through ``ParquetFile`` rather than
    ``pq.read_table``: the latter imports ``pyarrow.dataset`` (0.4-0.6 s), a quarter of a
    small report's time."""
    import pyarrow.parquet as pq   # lazy: ~0.08 s on top of pyarrow, only when a table is read

    with pq.ParquetFile(path) as f:
        return f.read(columns=list(columns) if columns is not None else None)


def read_columns(path, columns: Sequence[str] | None = None) -> dict[str, Any]:
    """A Parquet file as numpy columns (:func:`numpy_columns`)."""
    return numpy_columns(read_parquet(path, columns))


def numpy_columns(t) -> dict[str, Any]:
    """A pyarrow Table as numpy columns, converted in Arrow (no Python object per number):
    floats, and integers with nulls, as float64 with NaN for null; other integers as int64;
    booleans as bool (null = False); text and dictionary columns as object arrays (null = None)."""
    import pyarrow.compute as pc   # lazy: ~0.04 s, only when a table is converted (not for a fresh report)

    out: dict[str, Any] = {}
    for name in t.column_names:
        c = t[name]
        if pa.types.is_dictionary(c.type):
            c = c.cast(c.type.value_type)
        ty = c.type
        if pa.types.is_floating(ty) or (pa.types.is_integer(ty) and c.null_count):
            out[name] = np.asarray(pc.fill_null(c.cast(pa.float64()), float("nan")).to_numpy(zero_copy_only=False), float)
        elif pa.types.is_integer(ty):
            out[name] = np.asarray(c.to_numpy(zero_copy_only=False), np.int64)
        elif pa.types.is_boolean(ty):
            out[name] = np.asarray(pc.fill_null(c, False).to_numpy(zero_copy_only=False), bool)
        else:
            out[name] = np.asarray(c.to_numpy(zero_copy_only=False), dtype=object)
    return out


class ReportContext:
    """Handed to each section's ``render``; collects blocks and writes their files."""

    def __init__(self, stage_ctx, section: ReportSection):
        self.stage = stage_ctx
        self.exp: Experiment = stage_ctx.exp
        self.section = section
        self.blocks: list[Block] = []
        params = getattr(stage_ctx, "params", None) or {}
        self.formats: tuple[str, ...] = tuple(params.get("formats", ("png",)))
        # the thesis' own figures (4.8, 4.9, 7.1-7.5, ...) cost most of a report's time and
        # repeat what the headline figures show: drawn on request ([report] thesis_figures)
        self.thesis_figures: bool = bool(params.get("thesis_figures", False))

    def thesis_figures_note(self, which: str) -> None:
        """Say on the page which thesis figures were left out and how to get them."""
        # no path in the text: the page's bytes must not depend on how the folder was named
        self.text(f"*({which}: not drawn by default; `uwbloc report EXPERIMENT --force --set thesis_figures=true` "
                  "draws them, or `[report] thesis_figures = true` in experiment.toml.)*")

    def read_table(self, stage: str, name: str, columns: Sequence[str] | None = None):
        """``artifacts/<stage>/<name>.parquet`` (a clear error naming the stage when missing)."""
        return read_parquet(self.stage.input_path(stage, f"{name}.parquet"), columns)

    def text(self, markdown: str) -> None:
        self.blocks.append(Block("text", self.section.name, {"markdown": markdown}))

    def table(self, name: str, caption: str, header: Sequence[str], rows: Sequence[Sequence[Any]],
              fmts: Sequence[str | None] | None = None, note: str | None = None) -> None:
        """Write ``tables/<name>.md`` (and ``tables/<name>.tex`` when LaTeX is asked for) and add
        the table to the page."""
        md = markdown_table(header, rows, fmts)
        atomic.write_text(self.stage.path(f"tables/{name}.md"), f"{caption}\n\n{md}" + (f"\n{note}\n" if note else ""))
        tex = None
        if "tex" in self.formats:
            tex = f"tables/{name}.tex"
            atomic.write_text(self.stage.path(tex), latex_table(header, rows, caption, f"tab:{name}", fmts))
        self.blocks.append(Block("table", self.section.name, {"name": name, "caption": caption, "markdown": md,
                                                              "note": note, "header": list(header),
                                                              "rows": [list(r) for r in rows], "fmts": fmts,
                                                              "tex": tex}))

    def figure(self, name: str, fig, caption: str) -> None:
        """Write ``figures/<name>.png`` (and ``.pdf`` when asked for; deterministic bytes) and
        add it to the page. ``name`` says what the figure shows (``error_cdf``), not where
        the thesis has it; an id from the data in it goes through ``safe_name``."""
        out = {}
        for fmt in ("png", "pdf"):
            if fmt == "png" or fmt in self.formats:
                out[fmt] = f"figures/{name}.{fmt}"
                atomic.write_bytes(self.stage.path(out[fmt]), figure_bytes(fig, fmt))
        if getattr(fig.canvas, "manager", None) is not None:  # a pyplot figure: release it
            import matplotlib.pyplot as plt   # lazy: pyplot is heavy; only pyplot figures (pyplot loaded already) get here

            plt.close(fig)
        self.blocks.append(Block("figure", self.section.name, {"name": name, "caption": caption,
                                                               "png": out["png"], "pdf": out.get("pdf")}))


def load_sections() -> list[ReportSection]:
    secs = []
    for m in sorted(pkgutil.iter_modules(_sections.__path__), key=lambda m: m.name):
        mod = importlib.import_module(f"uwbloc.report.sections.{m.name}")
        if hasattr(mod, "SECTION"):
            secs.append(mod.SECTION)
    return sorted(secs, key=lambda s: (s.order, s.name))
