"""Tables and MCAP channels of the ``score`` stage.

``errors``        one row per estimate (algorithm, tag, epoch): its association status with
                  the ground truth (ok / outside_truth / truth_gap), the error vector and
                  norm (m; z component 0 when scoring in 2D), velocity error norm (m/s),
                  and the estimate and truth positions it compares. Times on the UWB clock;
                  ``t_truth = t + clock offset``.
``truth_track``   the ground truth of each tag antenna (lever arm applied) at the truth's
                  own rate, with times mapped to the UWB clock: what figures draw.
``range_residuals`` every range to a surveyed anchor (``apply/ranges.parquet``) against the
                  true tag-antenna track: measured (calibrated) range minus the true
                  distance at the range's own time (clock offset and lever arm applied);
                  the per-anchor error the estimators face (bias, NLOS, multipath). Rows
                  by tag (sorted), each tag's in time order, then by node: computed one tag
                  at a time, so a building-day's ranges are never all in memory.
``anchor_errors`` for estimators that estimate anchor positions (self-localization):
                  each anchor's estimate, its surveyed position and the error (Table 7.1).

MCAP (``score.mcap``): ``/score/<algorithm>/<tag>/error`` (uwbloc.PositionError, numeric
fields to plot), ``/score/<algorithm>/<tag>/pose`` and ``/score/truth/<tag>/pose``
(foxglove.PoseInFrame).
"""

from __future__ import annotations

import pyarrow as pa

from uwbloc.schemas.foxglove import _TIME

_D = pa.dictionary(pa.int32(), pa.string())

ERRORS = pa.schema([
    pa.field("algorithm", _D, nullable=False),
    pa.field("tag", _D, nullable=False),
    pa.field("t", pa.float64(), nullable=False),         # estimate time, UWB clock (s)
    pa.field("t_truth", pa.float64(), nullable=False),   # t + clock offset (s)
    pa.field("status", _D, nullable=False),              # ok | outside_truth | truth_gap
    pa.field("error_m", pa.float64(), nullable=True),    # ||est - truth|| (2D or 3D), null unless ok
    pa.field("ex", pa.float64(), nullable=True),
    pa.field("ey", pa.float64(), nullable=True),
    pa.field("ez", pa.float64(), nullable=True),
    pa.field("vel_error_mps", pa.float64(), nullable=True),
    pa.field("x", pa.float64(), nullable=False),         # estimate
    pa.field("y", pa.float64(), nullable=False),
    pa.field("z", pa.float64(), nullable=True),
    pa.field("truth_x", pa.float64(), nullable=True),    # associated truth (tag antenna)
    pa.field("truth_y", pa.float64(), nullable=True),
    pa.field("truth_z", pa.float64(), nullable=True),
], metadata={b"description": b"per-epoch position/velocity errors against ground truth"})

TRUTH_TRACK = pa.schema([
    pa.field("tag", _D, nullable=False),
    pa.field("t", pa.float64(), nullable=False),         # UWB clock (t_truth - offset)
    pa.field("t_truth", pa.float64(), nullable=False),
    pa.field("x", pa.float64(), nullable=False),
    pa.field("y", pa.float64(), nullable=False),
    pa.field("z", pa.float64(), nullable=False),
    pa.field("vx", pa.float64(), nullable=True),
    pa.field("vy", pa.float64(), nullable=True),
    pa.field("vz", pa.float64(), nullable=True),
])

RANGE_RESIDUALS = pa.schema([
    pa.field("tag", _D, nullable=False),
    pa.field("node", _D, nullable=False),
    pa.field("t", pa.float64(), nullable=False),           # range time (t_node), UWB clock (s)
    pa.field("valid", pa.bool_(), nullable=False),         # the range's flag after trim/apply
    pa.field("distance_m", pa.float64(), nullable=False),  # measured, calibrated
    pa.field("distance_raw_m", pa.float64(), nullable=True),
    pa.field("status", _D, nullable=False),                # ok | outside_truth | truth_gap
    pa.field("true_distance_m", pa.float64(), nullable=True),  # ||tag antenna - anchor|| (3D when heights known)
    pa.field("residual_m", pa.float64(), nullable=True),   # distance_m - true_distance_m
], metadata={b"description": b"per-range error against the true distance"})

ANCHOR_ERRORS = pa.schema([
    pa.field("algorithm", pa.string(), nullable=False),
    pa.field("node", pa.string(), nullable=False),
    pa.field("x", pa.float64(), nullable=True),           # estimated
    pa.field("y", pa.float64(), nullable=True),
    pa.field("z", pa.float64(), nullable=True),
    pa.field("true_x", pa.float64(), nullable=True),      # surveyed (config)
    pa.field("true_y", pa.float64(), nullable=True),
    pa.field("true_z", pa.float64(), nullable=True),
    pa.field("error_m", pa.float64(), nullable=True),     # 2D or 3D per [score] dimension
])

POSITION_ERROR = {
    "title": "uwbloc.PositionError",
    "description": "Error of one estimate against the associated ground truth (m, m/s); null when unknown",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "algorithm": {"type": "string"},
        "tag": {"type": "string"},
        "error_m": {"type": ["number", "null"]},
        "ex": {"type": ["number", "null"]},
        "ey": {"type": ["number", "null"]},
        "ez": {"type": ["number", "null"]},
        "vel_error_mps": {"type": ["number", "null"]},
    },
    "required": ["timestamp", "algorithm", "tag", "error_m"],
}
