"""``uwbloc survey EXP...``: the anchors' self-survey from anchor-to-anchor ranges (docs/anchor-survey.md)."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from uwbloc.cli.app import ExperimentsArg, QuietOpt, app, expand_experiments, out


@app.command(name="survey")
def survey(experiments: ExperimentsArg,
           known: Annotated[Optional[list[str]], typer.Option(
               "--known", help="anchor id whose configured position is kept (repeatable; default: every anchor "
                               "with known = true and a position)")] = None,
           sigma: Annotated[Optional[float], typer.Option(
               "--sigma", min=0.0, help="range standard deviation (m); default: estimated from the residuals")] = None,
           quiet: QuietOpt = False):
    """Anchor positions from the anchors' ranges to each other (after ingest)."""
    from uwbloc.io.survey import run_survey  # lazy: pyarrow, not for --help

    for exp in expand_experiments(experiments):
        s = run_survey(exp, known, sigma)
        if not quiet:
            out.print(f"survey {exp}: frame {s['frame']}, {s['rows_used']} rows used, {s['rows_rejected']} rejected, "
                      f"{s['rows_invalid']} unusable, sigma {s['sigma_m']:.4f} m")
            for a, p in s["positions"].items():
                out.print(f"  {a}: x = {p[0]:.3f}  y = {p[1]:.3f}  (+- {s['std_m'][a]:.3f} m)")
