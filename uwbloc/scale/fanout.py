"""``uwbloc run --engine local|dask``: the experiments of a run as tasks on a Dask cluster.

The unit of work is one step of the run's plan (:func:`uwbloc.pipeline.plan.plan_run`: one
experiment folder and the stages it needs): its stages run in order inside one task, through
the same :func:`uwbloc.pipeline.base.run_stage` as the serial run (fingerprints, skip when
fresh, atomic artifacts), so every artifact is the serial run's, byte for byte (artifacts
hold no times, host names or absolute paths), and a killed run resumes the same way: stages
whose summary matches are skipped. Experiments that read another experiment's artifacts (a
localization experiment's ``[apply] calibration``) depend on it: a stage's input files
inside another experiment folder of the run make that experiment a prerequisite, and Dask
starts the task when the prerequisite's is done. Independent experiments run in parallel,
one per worker thread.

Per tag: a step's localize stage hands its tags to the cluster as tasks of their own
(:func:`_on_workers`, through ``uwbloc.pipeline.base.map_units``): each computes one tag's
partition (``uwbloc.io.partitions``) in the shared stage folder, and the step's task
assembles the outputs from them, the serial run's bytes.

Why Dask distributed (and not Ray): the tasks are coarse Python functions over files on a
shared file system; Dask's futures with dependencies are exactly that, its ``LocalCluster``
starts in-process with loopback-only workers (no daemon, no object store to size), it is
pure Python wheels pinned like the rest, and a real cluster is a ``dask scheduler`` plus
``dask worker`` processes on the machines that see the data (docs/scale.md).

Results are yielded in the plan's order (dependencies first; stages in order), whatever order
the tasks finish in, so the printed output is the serial run's too.
"""

from __future__ import annotations

import os
import socket
import uuid
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path

from uwbloc.errors import UwblocError
from uwbloc.pipeline.base import REGISTRY, StageResult, code_hash, input_files, load_stages, run_stage, unit_map
from uwbloc.pipeline.plan import Step, load_for_run
from uwbloc.scale import BLAS_THREAD_VARIABLES

ENGINES = ("serial", "local", "dask")


def dependencies(steps: list[Step], overrides: dict | None = None) -> dict[Path, list[Path]]:
    """For each step (by resolved root), the other steps' roots whose files its stages read."""
    load_stages()
    roots = [Path(s.root).resolve() for s in steps]
    deps: dict[Path, list[Path]] = {}
    for step, root in zip(steps, roots):
        exp = load_for_run(step.root, overrides if step.named else None)
        found: list[Path] = []
        for name in step.stages:
            for f in input_files(REGISTRY[name], exp):
                fr = Path(os.path.abspath(f))
                for other in roots:
                    if other != root and other in fr.parents and other not in found:
                        found.append(other)
        deps[root] = found
    return deps


def run_step(folder: str, stages: list[str], named: bool, force: bool = False, overrides: dict | None = None,
             expected_code: str | None = None, *_after) -> dict:
    """The stages of one experiment, in order, as :func:`uwbloc.pipeline.plan.execute` runs them (a
    Dask task; ``_after``: the results of the steps it depends on, passed so that Dask runs it
    after them).

    Errors the user can act on come back as ``{"error": ...}`` (re-raised by the client as
    :class:`UwblocError`): they need not survive pickling."""
    host = socket.gethostname()
    for prev in _after:
        if isinstance(prev, dict) and "error" in prev:
            return {"folder": folder, "error": f"{folder}: not run, a prerequisite failed: {prev['error']}",
                    "host": host}
    try:
        root = Path(folder)
        if not (root / "experiment.toml").is_file():
            raise UwblocError(f"worker on {host}: {folder}/experiment.toml not found: experiment folders must be on "
                              f"storage every worker mounts at the same path (docs/scale.md)")
        if expected_code is not None and code_hash() != expected_code:
            raise UwblocError(f"worker on {host} runs other uwbloc source than the client (code hash "
                              f"{code_hash()[:12]} != {expected_code[:12]}): install the same uwbloc everywhere")
        load_stages()
        results = []
        with unit_map(_on_workers):
            for name in stages:
                exp = load_for_run(root, overrides if named else None)
                r = run_stage(exp, name, force=force and named, quiet=True)
                results.append(asdict(r))
        return {"folder": folder, "results": results, "host": host, "pid": os.getpid()}
    except UwblocError as e:
        return {"folder": folder, "error": str(e), "host": host}


def _on_workers(unit, jobs: Iterator) -> Iterator:
    """A stage's units (localize: one per tag) as tasks of the cluster this task runs on; the
    task leaves its worker thread while it waits (``worker_client``), so its own worker runs
    units too. Each unit writes its partition to the shared stage folder and returns its
    document; results come back in job order, so the outputs are the serial run's. Jobs are
    taken from ``jobs`` as tasks finish, ``IN_FLIGHT`` per worker thread submitted at a time,
    so this task holds a few tags' inputs, not every tag's."""
    from distributed import worker_client  # lazy: only inside a Dask task

    with worker_client() as client:
        # one small graph per job (a tag's input, a few MB), placed by the scheduler on the least
        # busy worker: scattered data would stay on this worker and pull its tasks here
        code = code_hash()
        room = max(2, IN_FLIGHT * sum(client.nthreads().values()))
        futures: deque = deque()
        try:
            for job in jobs:
                futures.append(client.submit(checked_unit, unit, code, job, pure=False))
                del job
                if len(futures) >= room:
                    yield futures.popleft().result()
            while futures:
                yield futures.popleft().result()
        finally:
            for f in futures:
                f.cancel()


IN_FLIGHT = 2   # unit tasks submitted per worker thread: one running, one queued behind it


def checked_unit(unit, expected_code: str, job):
    """``unit(job)`` on a worker that runs the step's uwbloc source (else a clear error: its
    partition would not be the serial run's)."""
    if code_hash() != expected_code:
        raise UwblocError(f"worker on {socket.gethostname()} runs other uwbloc source than the step's worker "
                          f"(code hash {code_hash()[:12]} != {expected_code[:12]}): install the same uwbloc everywhere")
    return unit(job)


def _result(d: dict) -> StageResult:
    return StageResult(stage=d["stage"], experiment=Path(d["experiment"]), skipped=d["skipped"],
                       summary=d["summary"], warnings=d["warnings"], elapsed_s=d["elapsed_s"])


def check_engine(engine: str, address: str | None) -> None:
    """Raise :class:`UwblocError` for an engine / address combination that cannot work."""
    if engine not in ENGINES or engine == "serial":
        raise UwblocError(f"--engine {engine!r}: expected one of {', '.join(ENGINES)}")
    if engine == "local" and address:
        raise UwblocError("--address is for --engine dask (a running scheduler); --engine local starts its own")
    if engine == "dask" and not address:
        raise UwblocError("--engine dask needs --address tcp://SCHEDULER:8786 (or use --engine local)")


# The local cluster's workers, tuned for uwbloc's tasks (one experiment's stages each, CPU-bound
# Python and numba code over seconds to minutes) rather than Dask's defaults for many small
# tasks on shared data. Measured on 8 single-tag recordings of 12 min (7200 sets each), 2-core
# machine, idle: serial 63.9 s; two independent serial processes of 4 recordings each 33.4 s
# (the machine's ceiling, 1.91x); the cluster with Dask's defaults 41.8 s (1.53x, one run),
# without the workers' statistical profiler (it samples every thread's stack every 10 ms)
# 39.0 s (one run), and also without Dask's MALLOC_TRIM_THRESHOLD_=65536 (glibc then hands
# freed memory back to the OS at once, so the numpy temporaries of every step are mapped and
# faulted in again: a serial run of 4 recordings took 36.9 s with it, 34.9 s without) 37.9
# and 38.1 s in bench_scale (1.68x; single CLI runs varied 39-44 s while other work ran). The
# thread limits (one BLAS/OpenMP thread per worker) stay.
LOCAL_WORKER_CONFIG = {
    "distributed.worker.profile.enabled": False,
    "distributed.worker.preload": ["uwbloc.scale.warm"],
    "distributed.nanny.pre-spawn-environ": {k: 1 for k in BLAS_THREAD_VARIABLES},
}


def client_for(engine: str, address: str | None = None, workers: int = 2):
    """A Dask client: a new loopback LocalCluster (``local``) or the scheduler at ``address`` (``dask``).
    Returns (client, cluster or None); close both."""
    check_engine(engine, address)
    from distributed import Client, LocalCluster  # lazy: dask/distributed (~0.6 s), only for --engine local/dask

    if engine == "local":
        import dask  # lazy: dask/distributed (~0.6 s), only for --engine local/dask

        with dask.config.set(LOCAL_WORKER_CONFIG):   # read by the nannies (environment) and passed to the workers
            cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True, host="127.0.0.1",
                                   dashboard_address=None, silence_logs=40)
        return Client(cluster), cluster
    try:
        return Client(address, timeout="30s"), None
    except OSError as e:
        raise UwblocError(f"cannot reach the Dask scheduler at {address}: {e}") from None


def execute_on(client, steps: list[Step], force: bool = False, quiet: bool = True,
               overrides: dict | None = None) -> Iterator[tuple[Step, str, StageResult]]:
    """:func:`uwbloc.pipeline.plan.execute` with one Dask task per step; results in step order."""
    deps = dependencies(steps, overrides)
    code = code_hash()
    run_id = uuid.uuid4().hex           # task keys unique per run (a shared scheduler serves many clients)
    futures: dict[Path, object] = {}
    for i, step in enumerate(steps):    # the plan puts dependencies first
        root = Path(step.root).resolve()
        after = [futures[d] for d in deps[root] if d in futures]
        futures[root] = client.submit(run_step, str(root), list(step.stages), bool(step.named), force,
                                      overrides, code, *after,
                                      key=f"uwbloc-run-{i}-{root.name}-{run_id}", pure=False)
    try:
        for step in steps:
            out = futures[Path(step.root).resolve()].result()
            if "error" in out:
                raise UwblocError(out["error"])
            for d in out["results"]:
                yield step, d["stage"], _result(d)
    finally:
        for f in futures.values():
            f.cancel()


def executor(engine: str, address: str | None = None, workers: int = 2):
    """A drop-in for :func:`uwbloc.pipeline.plan.execute` running on ``engine``, as a context
    manager: the client (and for ``local`` the cluster, its workers importing the pipeline as
    they start, :mod:`uwbloc.scale.warm`) is started in a background thread at once, so it
    comes up while the caller plans the run; both close when the ``with`` block ends."""
    return _Executor(engine, address, workers)


class _Executor:
    def __init__(self, engine: str, address: str | None, workers: int):
        check_engine(engine, address)
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="uwbloc-cluster-start")
        self._started = self._pool.submit(client_for, engine, address, workers)

    def __enter__(self):
        return self

    def __call__(self, steps, force=False, quiet=True, overrides=None):
        client, _ = self._started.result()
        yield from execute_on(client, steps, force=force, quiet=quiet, overrides=overrides)

    def __exit__(self, *exc) -> None:
        try:
            client, cluster = self._started.result()
        except Exception:   # it failed to start: that error was (or will be) raised by __call__
            return
        finally:
            self._pool.shutdown()
        client.close()
        if cluster is not None:
            cluster.close()
