"""uwbloc: UWB ranging logs to calibrated, scored indoor trajectories."""

import os as _os

__version__ = "0.1.0"

# numba's on-disk cache (the compiled filter and parser kernels) goes to a user cache
# directory, never into the installed package (a read-only install would fail or be
# littered). NUMBA_CACHE_DIR set by the user wins. Only an environment default is set
# here: numba itself is imported lazily by the modules that compile kernels.
if not _os.environ.get("NUMBA_CACHE_DIR"):
    _os.environ["NUMBA_CACHE_DIR"] = _os.path.join(
        _os.environ.get("XDG_CACHE_HOME") or _os.path.join(_os.path.expanduser("~"), ".cache"), "uwbloc", "numba")
