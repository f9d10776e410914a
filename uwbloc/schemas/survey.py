"""Anchor self-survey tables (``artifacts/survey/``, written by ``uwbloc survey``).

``survey_anchors``  one row per anchor: surveyed position, standard deviations, known flag
``survey_rows``     every anchor-to-anchor range: used in the final fit or not, residual
"""

from __future__ import annotations

import pyarrow as pa

SURVEY_ANCHORS = pa.schema([
    pa.field("node", pa.string(), nullable=False),
    pa.field("x", pa.float64(), nullable=False),
    pa.field("y", pa.float64(), nullable=False),
    pa.field("std_x_m", pa.float64(), nullable=False),
    pa.field("std_y_m", pa.float64(), nullable=False),
    pa.field("known", pa.bool_(), nullable=False),
    pa.field("rows_used", pa.int64(), nullable=False),
])
SURVEY_ROWS = pa.schema([
    pa.field("tag", pa.string(), nullable=False),
    pa.field("node", pa.string(), nullable=False),
    pa.field("line", pa.int64(), nullable=False),
    pa.field("distance_m", pa.float64(), nullable=True),
    pa.field("used", pa.bool_(), nullable=False),
    pa.field("residual_m", pa.float64(), nullable=True),
])
