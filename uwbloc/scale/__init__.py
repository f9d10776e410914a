"""Scaling out: many recordings on a Dask cluster (:mod:`.fanout`), hive-partitioned exports
(:mod:`.export`). See docs/scale.md."""
