"""The stage commands' names and one-line help, known without importing the pipeline.

``uwbloc --help`` (and every command's start-up) must not pay for pyarrow, the stage
modules and what they import: the stage commands are generated from this table, and the
pipeline is imported only when a stage actually runs. ``tests/test_cli_loop.py`` checks that
this table equals the stage registry (``uwbloc.pipeline.base.REGISTRY``: names, order and
help), so a stage added to the pipeline without a line here fails the tests.
"""

from __future__ import annotations

# (name, help) in the runner's order (uwbloc.pipeline.base.stages_in_order)
STAGE_COMMANDS: tuple[tuple[str, str], ...] = (
    ("ingest", "Read every raw log of the experiment: ranges, quarantine (every rejected line with its reason), MCAP."),
    ("stamp", "Per-node measurement times: t_node = t_package - (N-k+1)*slot (thesis 6.2)."),
    ("trim", "Reject outliers (physical bounds, running-median test) per (tag, node); every row kept with its reason."),
    ("calibrate", "Fit per-link range models d_true = a1 d_meas + a2 and noise sigmas from static runs at known distances."),
    ("apply", "Correct ranges with a calibration (or pass through), add per-range sigma, mark ranges below min_valid_m."),
    ("localize", "Run the localization estimators (EKF normal/separated/robust, RTS, ...) per tag"),
    ("score", "Score every estimator against the ground truth (RMSE etc.; evo-checkable TUM pairs)."),
    ("report", "Write the experiment's report: score table first, error CDF, error over time, tracks, then the thesis "
               "sections (PNG figures; --set formats='[\"png\",\"pdf\"]' adds PDF)."),
)

STAGE_NAMES: tuple[str, ...] = tuple(n for n, _ in STAGE_COMMANDS)
