"""The local cluster's worker preload (Dask's ``distributed.worker.preload``): a worker imports
this module as it starts, and with it what a step's first stages would import (the stage
modules, pyarrow.compute, scipy.optimize and the modules holding the numba kernels), while the
client, which starts the cluster in the background (:func:`uwbloc.scale.fanout.executor`),
plans the run. Without it the first step on each worker paid these imports after the cluster
was up. Nothing is computed or written here: importing is all a preload does."""

from __future__ import annotations

import pyarrow.compute  # noqa: F401 - lazy in ingest
import scipy.optimize  # noqa: F401 - lazy in the noise identification (~0.2-0.4 s)
import scipy.special  # noqa: F401 - lazy in the filters' gate quantile

from uwbloc.core.estimators import kernels, noise, tuning  # noqa: F401 - lazy in localize (~0.2 s)
from uwbloc.io.formats import _serial_jit  # noqa: F401 - the serial log's compiled parser
from uwbloc.pipeline.base import load_stages


def dask_setup(worker=None) -> None:  # noqa: ARG001 - Dask calls it with the starting worker
    """Import the pipeline's stage modules (they register their stages)."""
    load_stages()
