"""Resume inside a stage (issue 13): ``uwbloc localize`` on a 20-tag building-day is killed
with SIGKILL five times at random points and restarted; it resumes from its last complete
tag partition (``uwbloc.io.partitions``), never computes a completed partition again, and
ends with the bytes of an uninterrupted run, nothing left of the partitions.

A tag's partition is complete when its ``part.json`` exists (written last, atomically). "Not
computed again" is checked on the files: a recomputed partition renames new files into
place (new inodes), so every partition complete before a kill must keep the inode and bytes
of its ``part.json`` through every later run, and the final run must say it found them all.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from scale_helpers import artifact_bytes, frozen_package, kill_when, run

from uwbloc.io.building_experiment import BuildingOptions, write_building

KILLS = 5
TAGS = 20


def _parts(folder: Path) -> dict[str, tuple[int, bytes]]:
    return {p.parent.name: (p.stat().st_ino, p.read_bytes())
            for p in folder.glob("artifacts/localize/.parts/*/*/part.json")}


@pytest.mark.slow  # end to end: real processes killed with SIGKILL
def test_localize_killed_five_times_resumes_from_its_partitions(tmp_path):
    pkg = frozen_package(tmp_path)
    src = tmp_path / "bd"
    write_building(src, BuildingOptions(seed=21, tags=TAGS, hours=40 / 3600))
    run(pkg, "run", src, "--until", "apply", "-q", cwd=tmp_path)
    ref, work = tmp_path / "ref", tmp_path / "work"
    shutil.copytree(src, ref)
    shutil.copytree(src, work)
    run(pkg, "localize", ref, "-q", cwd=tmp_path)       # the uninterrupted run
    want = artifact_bytes(ref)
    assert not (ref / "artifacts/localize/.parts").exists()

    rng = np.random.default_rng(7)
    killed = 0
    for i in range(KILLS):
        before = _parts(work)
        assert TAGS - 2 - len(before) >= KILLS - i, len(before)      # each kill leaves work for the next
        target = len(before) + 1 + int(rng.integers(0, 2))
        killed += kill_when(pkg, ["localize", work, "-q"], tmp_path, lambda: len(_parts(work)) >= target,
                            float(rng.uniform(0.0, 0.1)), poll_s=0.01)
        after = _parts(work)
        assert {k: after.get(k) for k in before} == before           # complete partitions kept, not redone
    assert killed == KILLS
    assert not (work / "artifacts/localize/summary.json").exists()   # the stage never finished
    before = _parts(work)
    assert 0 < len(before) < TAGS
    p = run(pkg, "localize", work, cwd=tmp_path)
    m = re.search(r"localize resumes a killed run: (\d+) of (\d+) tags done", p.stderr)
    assert m and (int(m.group(1)), int(m.group(2))) == (len(before), TAGS), p.stderr
    assert not (work / "artifacts/localize/.parts").exists()
    assert not list(work.rglob("*.tmp-*"))
    got = artifact_bytes(work)
    assert sorted(got) == sorted(want)
    assert [k for k in want if got[k] != want[k]] == []


def test_a_forced_run_and_other_fingerprints_start_from_nothing(tmp_path):
    """Partitions of another fingerprint (inputs, parameters or code changed) are removed when
    the store opens, and so are all of them on a forced run."""
    from uwbloc.io.partitions import PartitionStore

    st = PartitionStore(tmp_path, "a" * 64)
    st.save_arrays("000000", {"x": np.arange(3)})
    st.commit("000000", {"tag": "T1", "v": np.float64(0.5)})
    again = PartitionStore(tmp_path, "a" * 64)
    assert again.done("000000") == {"tag": "T1", "v": 0.5}
    assert list(again.load_array("000000", "x")) == [0, 1, 2]
    other = PartitionStore(tmp_path, "b" * 64)
    assert other.done("000000") is None and not (tmp_path / ".parts" / ("a" * 16)).exists()
    other.commit("000001", {"tag": "T2"})
    forced = PartitionStore(tmp_path, "b" * 64, resume=False)
    assert forced.done("000001") is None
    with pytest.raises(ValueError):
        forced.folder("../x")


def test_a_unit_whose_files_a_crash_left_short_is_not_complete(tmp_path, monkeypatch):
    """Partition files are renamed into place without fsync (a killed process leaves them
    whole); part.json lists each with its size, so a unit with a file a power cut left short,
    empty or missing counts as not done and is computed again."""
    import os

    import pyarrow as pa

    from uwbloc.io.partitions import PartitionStore

    synced = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real(fd)))
    st = PartitionStore(tmp_path, "c" * 64)
    for key in ("000000", "000001", "000002", "000003"):
        st.save_arrays(key, {"x": np.arange(1000.0), "y": np.ones(3)})
        st.write_table(key, "rows", pa.table({"a": np.arange(50)}))
        st.commit(key, {"tag": key})
    assert synced == []                                            # no fsync for the scratch
    assert all(st.done(k) == {"tag": k} for k in ("000000", "000001", "000002", "000003"))
    d = st.folder("000001") / "x.npy"
    d.write_bytes(d.read_bytes()[:100])                            # short
    (st.folder("000002") / "rows.parquet").write_bytes(b"")       # empty
    (st.folder("000003") / "y.npy").unlink()                       # missing
    again = PartitionStore(tmp_path, "c" * 64)
    assert again.done("000000") == {"tag": "000000"}
    assert [again.done(k) for k in ("000001", "000002", "000003")] == [None, None, None]
    with pytest.raises(ValueError):
        again.commit("000004", {"_files": {}})
