"""Scaling out: many recordings on a Dask cluster (:mod:`.fanout`), hive-partitioned exports
(:mod:`.export`). See docs/scale.md."""

# One BLAS thread for every process that computes artifacts: the local cluster's workers
# (fanout.LOCAL_WORKER_CONFIG) and the uwbloc command itself (uwbloc.cli.app.one_blas_thread),
# so that a run writes the same bytes serially and on a cluster (docs/scale.md). Here, in a
# module that imports nothing, so that the command can read it before numpy loads.
BLAS_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
