"""safe_name: ids from data never become paths; the runner refuses writes outside a stage folder."""

from __future__ import annotations

import os
import random
import re
from pathlib import Path

import pytest

from uwbloc.io.safe_names import UnsafePathError, check_inside, is_plain_name, safe_name

HOSTILE = ["../../../OUTSIDE/PWNED", "..", ".", "", "/", "/etc/passwd", "a/b", "a\\b", "a\x00b", "CON", "nul.txt",
           "-rf", ".hidden", "x" * 10_000, "line\nbreak", "é/ü", "\udcff\udcfe", "..\\..\\x", "t.", " T1", "T1 "]


def _is_safe_component(s: str) -> bool:
    return (s not in ("", ".", "..") and "/" not in s and "\\" not in s and "\x00" not in s
            and len(s) <= 64 and re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", s) is not None)


def test_plain_ids_kept():
    for s in ["T1", "0x1", "ekf-normal", "batch-selfcal", "tag_7", "a.b"]:
        assert is_plain_name(s)
        assert safe_name(s) == s


@pytest.mark.parametrize("ident", HOSTILE)
def test_hostile_ids_give_a_safe_component(ident, tmp_path):
    s = safe_name(ident)
    assert _is_safe_component(s), s
    assert s != ident
    assert safe_name(ident) == s  # deterministic
    # and it really stays inside a folder as a file name
    assert check_inside(tmp_path, s).resolve().parent == tmp_path.resolve()


def test_collision_free_on_near_ids():
    # ids a lossy slugger would merge: separators, case, the hashed shape itself
    ids = ["a/b", "a-b", "a\\b", "a b", "a--b", "A-B", "a_b", "../a-b", "a-b_" + "0" * 16]
    ids.append(safe_name("a/b"))          # an id equal to another id's safe name
    names = [safe_name(i) for i in ids]
    assert len(set(names)) == len(ids), dict(zip(ids, names))


def test_collision_free_random():
    rng = random.Random(17)
    alphabet = "aA0._-/\\ \x00é\n"
    ids = {"".join(rng.choice(alphabet) for _ in range(rng.randrange(0, 8))) for _ in range(20_000)}
    names = {safe_name(i) for i in ids}
    assert len(names) == len(ids)
    assert all(_is_safe_component(n) for n in names)


def test_safe_name_rejects_non_str():
    with pytest.raises(TypeError):
        safe_name(b"T1")  # type: ignore[arg-type]


def test_check_inside(tmp_path):
    root = tmp_path / "stage"
    root.mkdir()
    assert check_inside(root, "tables/x.md") == root / "tables/x.md"
    for bad in ["../x", "tables/../../x", "/etc/passwd", ".", "", "a\x00b"]:
        with pytest.raises(UnsafePathError):
            check_inside(root, bad)
    outside = tmp_path / "outside"
    outside.mkdir()
    os.symlink(outside, root / "link")
    with pytest.raises(UnsafePathError, match="outside the stage folder"):
        check_inside(root, "link/x.md")


def test_runner_refuses_a_write_outside_the_stage_folder(tmp_path):
    """A real StageContext on a real experiment folder: ctx.path refuses traversal."""
    from uwbloc.config import load_experiment
    from uwbloc.pipeline.base import Output, Stage, StageContext

    (tmp_path / "experiment.toml").write_text('[experiment]\nname = "x"\nkind = "calibration"\n'
                                          '[[raw]]\nfile = "a.log"\nformat = "uwbloc-serial"\ntrue_distance_m = 3.0\n')
    exp = load_experiment(tmp_path)
    ctx = StageContext(exp, Stage("report", run=lambda c: {}, outputs=(Output("tables/*"),)), {}, {"fingerprint": "0"}, quiet=True)
    ok = ctx.path(f"tables/{safe_name('../../../OUTSIDE/PWNED')}.md")
    assert ok.resolve().is_relative_to(exp.stage_dir("report").resolve())
    with pytest.raises(UnsafePathError):
        ctx.path("tables/../../../../OUTSIDE/PWNED.md")
    assert not (tmp_path.parent / "OUTSIDE").exists()
    assert not Path(tmp_path / "OUTSIDE").exists()
