"""``uwbloc run --engine local``: many recordings on a real Dask LocalCluster (2 worker
processes on loopback) write the serial run's bytes; the dependency of a localization
experiment on its calibration experiment is found and honoured; clear errors."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

from conftest import run_cli_inprocess
from scale_helpers import artifact_bytes, frozen_package, make_recordings, run

from uwbloc.pipeline.plan import plan_run
from uwbloc.scale.fanout import dependencies


@pytest.mark.slow  # end to end: real processes and a real cluster
def test_local_cluster_writes_the_serial_bytes(tmp_path):
    pkg = frozen_package(tmp_path)
    a = tmp_path / "serial"
    make_recordings(a, 3, minutes=0.3)
    b = tmp_path / "cluster"
    shutil.copytree(a, b)
    run(pkg, "run", a, "--until", "score", "-q", cwd=tmp_path)
    r = run(pkg, "run", b, "--until", "score", "--engine", "local", "--workers", "2", cwd=tmp_path)
    want, got = artifact_bytes(a), artifact_bytes(b)
    assert len(want) > 4 * 6 * 3                    # 4 experiments x their stages x several files
    assert sorted(got) == sorted(want)
    diff = [k for k in want if want[k] != got[k]]
    assert not diff, diff[:10]
    # printed like the serial run: one table per experiment and stage, calibration first
    assert r.stdout.index("calibrate: ") < r.stdout.index("apply: ")


@pytest.mark.slow  # end to end: real processes and a real cluster
def test_self_calibrated_runs_write_the_serial_bytes_on_a_cluster(tmp_path):
    """Uncalibrated simulations with 5 and 6 anchors, every default estimator: the stage
    self-calibrates each tag with batch-selfcal, whose dense offset/scale algebra (OpenBLAS) gave
    other last bits with the machine's 2 BLAS threads than with the cluster workers' one, and so
    did every track of the run. The command now runs with one BLAS thread as the workers do
    (uwbloc.cli.app.one_blas_thread)."""
    pkg = frozen_package(tmp_path)
    a, b = tmp_path / "serial", tmp_path / "cluster"
    for i, anchors in enumerate((5, 6)):
        run(pkg, "simulate", a / f"e{anchors}", "--seed", str(13002 + i), "--points", "400", "--anchors", str(anchors),
            cwd=tmp_path)
    shutil.copytree(a, b)
    run(pkg, "run", a, "--until", "score", "-q", cwd=tmp_path)
    run(pkg, "run", b, "--until", "score", "-q", "--engine", "local", "--workers", "2", cwd=tmp_path)
    want, got = artifact_bytes(a), artifact_bytes(b)
    assert sorted(got) == sorted(want) and any("self_calibration" in k or k.endswith("localize/summary.json")
                                               for k in want)
    diff = [k for k in want if want[k] != got[k]]
    assert not diff, diff[:10]


def test_dependencies_follow_the_calibration_reference(tmp_path):
    folders = make_recordings(tmp_path / "d", 3, minutes=0.1)
    steps = plan_run(folders, until="score")
    assert Path(steps[0].root).name == "cal"                  # the plan puts the prerequisite first
    deps = dependencies(steps)
    cal = (tmp_path / "d" / "cal").resolve()
    assert deps[cal] == []
    assert deps[(tmp_path / "d" / "e0").resolve()] == [cal]
    assert deps[(tmp_path / "d" / "e1").resolve()] == []
    assert deps[(tmp_path / "d" / "e2").resolve()] == [cal]


def test_engine_errors_are_clear(tmp_path):
    pkg = frozen_package(tmp_path)
    folders = make_recordings(tmp_path / "x", 1, minutes=0.1, calibration=False)
    r = run(pkg, "run", folders[0], "--engine", "dask", cwd=tmp_path, check=False)
    assert r.returncode == 2 and "--engine dask needs --address" in r.stderr
    # the cluster starts while the run is planned; a plan that fails closes it and says why
    r = run(pkg, "run", tmp_path / "missing", "--engine", "local", cwd=tmp_path, check=False)
    assert r.returncode == 2 and "missing: no such folder" in r.stderr and "Traceback" not in r.stderr
    # the other two in this process (run_cli_inprocess: the same main(), exit code and message)
    r = run_cli_inprocess("run", folders[0], "--engine", "serial", "--address", "tcp://127.0.0.1:1", cwd=tmp_path,
                          check=False)
    assert r.returncode == 2 and "--address needs --engine dask" in r.stderr
    r = run_cli_inprocess("run", folders[0], "--engine", "spark", cwd=tmp_path, check=False)
    assert r.returncode == 2 and "expected one of serial, local, dask" in r.stderr


def test_a_task_says_what_is_wrong_on_its_worker(tmp_path):
    """The checks a worker makes before running a step (called here directly, as Dask would)."""
    from uwbloc.scale.fanout import run_step

    folders = make_recordings(tmp_path / "w", 1, minutes=0.1, calibration=False)
    out = run_step(str(tmp_path / "elsewhere"), ["ingest"], True)
    assert "must be on storage every worker mounts at the same path" in out["error"]
    out = run_step(str(folders[0]), ["ingest"], True, False, None, "0" * 64)
    assert "runs other uwbloc source than the client" in out["error"]
    out = run_step(str(folders[0]), ["ingest"], True, False, None, None, {"error": "cal: ingest failed"})
    assert "a prerequisite failed: cal: ingest failed" in out["error"]
    assert not (folders[0] / "artifacts" / "ingest").exists()      # none of these ran a stage
    out = run_step(str(folders[0]), ["ingest", "stamp"], True)
    assert [r["stage"] for r in out["results"]] == ["ingest", "stamp"] and not any(r["skipped"] for r in out["results"])


@pytest.mark.slow  # a real 2-worker LocalCluster
def test_a_folders_tags_run_as_tasks_of_their_own(tmp_path):
    """One 6-tag building-day on a real 2-worker LocalCluster: its localize stage hands each tag
    to the cluster as a task of its own (Dask's task stream shows one ``checked_unit`` task per tag, on
    both workers), and every artifact is the serial run's, byte for byte."""
    from distributed import get_task_stream

    from uwbloc.io.building_experiment import BuildingOptions, write_building
    from uwbloc.scale.fanout import client_for, execute_on

    a, b = tmp_path / "serial" / "bd", tmp_path / "cluster" / "bd"
    write_building(a, BuildingOptions(seed=4, tags=6, hours=30 / 3600))
    shutil.copytree(a, b)
    run_cli_inprocess("run", a, "--until", "localize", "-q")
    client, cluster = client_for("local", workers=2)   # the cluster `uwbloc run --engine local` starts
    with cluster, client, get_task_stream(client) as ts:
        # the workers' preload (uwbloc.scale.warm) imported the stages and the kernels as they started
        warm = client.run(lambda: [m in sys.modules for m in ("uwbloc.pipeline.localize", "uwbloc.core.estimators.kernels")])
        assert len(warm) == 2 and all(v == [True, True] for v in warm.values()), warm
        done = list(execute_on(client, plan_run([b], until="localize")))
    assert [s for _, s, _ in done] == ["ingest", "stamp", "trim", "apply", "localize"]
    units = [t for t in ts.data if str(t["key"]).startswith("checked_unit")]
    assert len({t["key"] for t in units}) == 6
    assert len({t["worker"] for t in units}) == 2
    want, got = artifact_bytes(a.parent), artifact_bytes(b.parent)
    assert len(want) > 15 and sorted(got) == sorted(want)
    assert [k for k in want if want[k] != got[k]] == []


def test_a_tag_task_refuses_other_source():
    """A tag's task on a worker whose uwbloc source differs from the step's says so (its
    partition would not be the serial run's); with the same source it runs the unit."""
    from uwbloc.errors import UwblocError
    from uwbloc.pipeline.base import code_hash
    from uwbloc.scale.fanout import checked_unit

    with pytest.raises(UwblocError, match="runs other uwbloc source"):
        checked_unit(len, "0" * 64, [1, 2])
    assert checked_unit(len, code_hash(), [1, 2]) == 2
