"""Validated options read from ``experiment.toml``, shared across layers.

A stage's options are read by the stage (``uwbloc.pipeline``) *and* by code below it: the
readers of ``uwbloc.io.formats`` take ``[ingest] max_distance_m`` and ``[twr]``, the report
sections convert TWR timestamps with ``[twr]`` and look up the calibration runs' true
distances. Living here, these parsers are imported by all of them without an upward import
(``tests/test_architecture.py``): this package imports ``uwbloc.config``, ``uwbloc.core``
and ``uwbloc.errors`` only, never ``pipeline``, ``report`` or ``cli``.

- :mod:`uwbloc.options.ingest`       ``[ingest]`` (and per-file ``[[raw]] max_distance_m``)
- :mod:`uwbloc.options.twr`          ``[twr]``: tick, wrap, antenna delays; timestamp -> distance
- :mod:`uwbloc.options.calibration`  ``[[raw]] true_distance_m`` / ``pose`` of calibration runs
"""
