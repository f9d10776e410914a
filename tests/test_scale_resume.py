"""Resume after SIGKILL (issue 13): a run of several recordings is killed with SIGKILL at
random points, five times, and restarted each time; the final artifacts are an uninterrupted
run's bytes, no temporary is left, and no unit completed before a kill is computed again.

A unit is one (experiment, stage): complete when its ``summary.json`` exists (the runner
writes it last, atomically, after every output). "Not computed again" is checked on the
files themselves: a recomputed stage writes its outputs and summary under new temporary
names and renames them, which gives them new inodes, so every completed unit's files must
keep their inode and bytes through all later runs (the runner only touches a fresh
summary's mtime).

The kill points are random (seeded) but always inside a run: the killer waits until a
random number of units, more than already complete, exist, then a random extra delay (< 0.1 s), then
kills the whole process group (the run and, with ``--engine local``, its Dask workers).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from scale_helpers import artifact_bytes, frozen_package, kill_when, make_recordings, run

KILLS = 5


def _units(folder: Path) -> dict[str, list[tuple[str, int, bytes]]]:
    """Completed units: {stage dir: [(file, inode, bytes)] for summary.json and the outputs it lists}."""
    import json

    out = {}
    for s in sorted(folder.glob("*/artifacts/*/summary.json")):
        d = s.parent
        names = ["summary.json"] + sorted(json.loads(s.read_text())["provenance"]["outputs"])
        out[d.relative_to(folder).as_posix()] = [(n, (d / n).stat().st_ino, (d / n).read_bytes()) for n in names]
    return out


def _unchanged(before: dict, folder: Path) -> list[str]:
    bad = []
    for unit, files in before.items():
        d = folder / unit
        for name, ino, data in files:
            p = d / name
            if not p.exists() or p.stat().st_ino != ino or p.read_bytes() != data:
                bad.append(f"{unit}/{name}")
    return bad


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The recordings and their uninterrupted (serial) run, made once for both engines (the same
    seeded recordings, the same frozen package: the same bytes; issue 16): (package, the
    recordings without artifacts, the reference folder, its artifacts' bytes)."""
    base = tmp_path_factory.mktemp("resume")
    pkg = frozen_package(base)
    src = base / "recordings"
    make_recordings(src, 5, minutes=0.3)
    ref = base / "ref"
    shutil.copytree(src, ref)
    run(pkg, "run", ref, "--until", "score", "-q", cwd=base)         # the uninterrupted (serial) run
    return pkg, src, ref, artifact_bytes(ref)


@pytest.mark.slow  # end to end: real processes and a real cluster
@pytest.mark.parametrize("engine", ["serial", "local"])
def test_sigkill_five_times_then_the_same_bytes(tmp_path, engine, reference):
    pkg, src, ref, want = reference
    work = tmp_path / "work"
    shutil.copytree(src, work)
    args = ["--until", "score", "-q"] + (["--engine", "local", "--workers", "2"] if engine == "local" else [])
    total = len(list(ref.glob("*/artifacts/*/summary.json")))
    assert total >= 6 * 5
    rng = np.random.default_rng(13 if engine == "serial" else 31)
    # five kill points, drawn one at a time: each is one or two units above what is already
    # complete, then a random delay, so a kill lands at a random point of the next unit or two.
    # Wider draws (up to total / 5 units ahead) failed in CI: with the units that finish during a
    # kill's delay, four kills used up 19 of 21 units and the fifth had nothing left to kill. Six
    # recordings (>= 30 units) leave room for five such kills even when each overshoots by several.
    killed = 0
    for i in range(KILLS):
        before = _units(work)
        room = (total - 2) - len(before)                     # unit counts still allowed as targets
        assert room >= KILLS - i, (len(before), total)       # each kill leaves work for the next
        target = len(before) + 1 + int(rng.integers(0, 2))
        killed += kill_when(pkg, ["run", work, *args], tmp_path,
                            lambda: len(list(work.glob("*/artifacts/*/summary.json"))) >= target,
                            float(rng.uniform(0.0, 0.1)))
        assert not _unchanged(before, work), _unchanged(before, work)
    assert killed == KILLS                                    # every kill landed inside a run
    before = _units(work)
    assert len(before) < total                                # work was left for the final run
    run(pkg, "run", work, *args, cwd=tmp_path)
    assert not _unchanged(before, work), _unchanged(before, work)
    assert not [p for p in work.rglob("*.tmp-*")]
    got = artifact_bytes(work)
    assert sorted(got) == sorted(want)
    assert [k for k in want if got[k] != want[k]] == []
