"""``uwbloc localize EXP... [--algorithm NAME ...]``: the localize stage with an algorithm
selector (registered before the generic stage commands, which skip names already taken)."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from uwbloc.cli.app import (ExperimentsArg, ForceOpt, QuietOpt, SetOpt, app, expand_experiments, load_stage_modules,
                            parse_overrides, print_summary)


@app.command(name="localize")
def localize(experiments: ExperimentsArg, force: ForceOpt = False, set_: SetOpt = None, quiet: QuietOpt = False,
             algorithm: Annotated[Optional[list[str]], typer.Option(
                 "--algorithm", "-a", help="run this algorithm (repeatable; overrides [localize] algorithms): "
                                           "ekf-normal, ekf-separated, ekf-robust, ekf-separated-robust, rts, ...")] = None):
    """Run the localization estimators (EKF normal/separated/robust, RTS, ...) per tag."""
    from uwbloc.pipeline.base import run_stage  # lazy: pyarrow (the pipeline), not for --help

    load_stage_modules("localize")
    overrides = parse_overrides(set_)
    if algorithm:
        overrides["algorithms"] = list(dict.fromkeys(algorithm))
    for exp in expand_experiments(experiments):
        r = run_stage(exp, "localize", force=force, quiet=quiet, overrides=overrides)
        if not quiet:
            print_summary("localize", exp, r)
