"""The spine: experiment config validation, the stage runner (fingerprints, skip when
fresh, atomic outputs), make rules and the CLI's error contract."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import pyarrow as pa
import pytest

from uwbloc.config import load_experiment
from uwbloc.errors import ConfigError
from uwbloc.io import atomic
from uwbloc.pipeline import base

from conftest import run_cli

GOOD = """
[experiment]
name = "demo"
kind = "localization"

[[anchors]]
id = "0x1"
x = 0.0
y = 0.0
[[anchors]]
id = "0x2"
x = 10.0
y = 0.0
[[anchors]]
id = "0x3"
x = 0.0
y = 10.0
known = false

[[tags]]
id = "T1"
lever_arm = [0.1, 0.0, 0.2]

[[raw]]
file = "raw/serial.log"
format = "uwbloc-serial"

[ground_truth]
file = "truth.csv"
format = "uwbloc-truth"
clock_offset_s = "estimate"
"""


def write_exp(tmp: Path, text: str) -> Path:
    tmp.mkdir(parents=True, exist_ok=True)
    (tmp / "experiment.toml").write_text(textwrap.dedent(text))
    return tmp


def test_good_config_loads(tmp_path):
    exp = load_experiment(write_exp(tmp_path, GOOD))
    assert exp.name == "demo" and exp.kind == "localization" and exp.dimension == 2
    assert exp.anchor_ids() == ["0x1", "0x2", "0x3"]
    assert exp.anchors[2].known is False
    assert exp.tags[0].lever_arm == (0.1, 0.0, 0.2)
    assert exp.slot_s == pytest.approx(0.030)  # thesis 6.2 default
    assert exp.raw[0].file == tmp_path / "raw/serial.log"
    assert exp.ground_truth.clock_offset == "estimate"


@pytest.mark.parametrize("edit, key, expected", [
    (lambda s: s.replace('kind = "localization"', 'kind = "party"'), "experiment.kind", "one of"),
    (lambda s: s.replace('name = "demo"\n', ''), "experiment.name", "required"),
    (lambda s: s.replace('x = 10.0', 'x = "ten"'), "anchors[1].x", "a finite number"),
    (lambda s: s.replace('id = "0x2"', 'id = "0x1"'), "anchors[1].id", "unique"),
    (lambda s: s.replace('clock_offset_s = "estimate"', 'clock_offset_s = "soon"'), "ground_truth.clock_offset_s", "estimate"),
    (lambda s: s.replace('lever_arm = [0.1, 0.0, 0.2]', 'lever_arm = [0.1]'), "tags[0].lever_arm", "list of 2 or 3"),
    (lambda s: s.replace('format = "uwbloc-serial"', ''), "raw[0].format", "required"),
    (lambda s: s + "\n[timing]\nslot_ms = 30\n", "timing.slot_ms", "no such key"),
    (lambda s: s.replace('[experiment]', '[experiment'), "(syntax)", "valid TOML"),
])
def test_bad_config_names_file_key_and_expectation(tmp_path, edit, key, expected):
    write_exp(tmp_path, edit(GOOD))
    with pytest.raises(ConfigError) as ei:
        load_experiment(tmp_path)
    msg = str(ei.value)
    assert str(tmp_path / "experiment.toml") in msg
    assert f"'{key}'" in msg
    assert expected in msg


def test_cli_reports_config_error_in_one_line_without_traceback(tmp_path, cli_either):
    write_exp(tmp_path, GOOD.replace('kind = "localization"', 'kind = 3'))
    p = cli_either("run", tmp_path, check=False)
    assert p.returncode == 2
    assert "experiment.kind" in p.stderr and "Traceback" not in p.stderr
    p = cli_either("--debug", "run", tmp_path, check=False)
    assert p.returncode != 0 and "Traceback" in p.stderr


def _toy_stage(calls: list):
    schema = pa.schema([pa.field("v", pa.int64(), nullable=False)])

    def run(ctx):
        calls.append(1)
        n = ctx.params["n"]
        ctx.write_table("values", pa.table({"v": list(range(n))}), schema, "toy")
        return {"rows": n}

    return base.Stage(name="toy-test", run=run, params=lambda exp: {"n": exp.section("toy-test").int("n", 3)},
                      inputs=lambda exp: [exp.root / "input.txt"], outputs=(base.Output("values.parquet"),))


def test_runner_skips_fresh_and_reruns_on_change(tmp_path):
    calls: list = []
    base.register(_toy_stage(calls))
    try:
        exp = write_exp(tmp_path, GOOD)
        (exp / "input.txt").write_text("a")
        r1 = base.run_stage(exp, "toy-test")
        assert not r1.skipped and calls == [1] and r1.summary["rows"] == 3
        doc = json.loads((exp / "artifacts/toy-test/summary.json").read_text())
        assert "values.parquet" in doc["provenance"]["outputs"]
        r2 = base.run_stage(exp, "toy-test")
        assert r2.skipped and calls == [1]
        (exp / "input.txt").write_text("b")           # input content changed
        assert not base.run_stage(exp, "toy-test").skipped and len(calls) == 2
        out = exp / "artifacts/toy-test/values.parquet"
        out.write_bytes(out.read_bytes()[:-10])        # a damaged output is not fresh
        assert not base.run_stage(exp, "toy-test").skipped and len(calls) == 3
        r = base.run_stage(exp, "toy-test", overrides={"n": 5})  # parameter changed
        assert not r.skipped and r.summary["rows"] == 5
    finally:
        base.REGISTRY.pop("toy-test")


def test_runner_removes_outputs_a_rerun_no_longer_writes(tmp_path):
    """A file the previous run listed and this run does not write (here: one per value, and
    the values shrink) is deleted, with its emptied folder; a file the stage never listed
    (a user's note in the folder) is left alone."""
    def run(ctx):
        for i in range(ctx.params["n"]):
            ctx.write_text(f"per/{i}.txt", str(i))
        return {}

    base.register(base.Stage(name="toy-stale", run=run, params=lambda exp: {"n": exp.section("toy-stale").int("n", 3)},
                             outputs=(base.Output("per/*.txt", always=False),)))
    try:
        exp = write_exp(tmp_path, GOOD)
        base.run_stage(exp, "toy-stale")
        d = exp / "artifacts/toy-stale"
        (d / "note.txt").write_text("mine")
        assert sorted(p.name for p in (d / "per").iterdir()) == ["0.txt", "1.txt", "2.txt"]
        r = base.run_stage(exp, "toy-stale", overrides={"n": 1})
        assert sorted(p.name for p in (d / "per").iterdir()) == ["0.txt"]
        assert r.summary["stale_outputs_removed"] == ["per/1.txt", "per/2.txt"]
        assert (d / "note.txt").read_text() == "mine"
        base.run_stage(exp, "toy-stale", overrides={"n": 0})
        assert not (d / "per").exists() and (d / "note.txt").exists()
        assert base.run_stage(exp, "toy-stale", overrides={"n": 0}).skipped
    finally:
        base.REGISTRY.pop("toy-stale")


def test_atomic_write_leaves_old_file_when_writer_dies(tmp_path):
    p = tmp_path / "f.bin"
    atomic.write_bytes(p, b"old")
    with pytest.raises(RuntimeError):
        with atomic.atomic_path(p) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("killed")
    assert p.read_bytes() == b"old"
    assert [q.name for q in tmp_path.iterdir()] == ["f.bin"]


def test_makerules_lists_real_dependencies(tmp_path):
    calls: list = []
    base.register(_toy_stage(calls))
    try:
        from uwbloc.pipeline.runner import make_rules

        exp = write_exp(tmp_path / "e1", GOOD)
        (exp / "input.txt").write_text("a")
        text = make_rules([exp])
        target = [ln for ln in text.splitlines() if ln.split(":")[0].endswith("toy-test/summary.json")]
        assert target, text
        assert "input.txt" in target[0] and "experiment.toml" in target[0]
        # the package source is a prerequisite too (the fingerprint includes its hash), and
        # the Makefile defines the stamp from every file code_hash() reads
        assert target[0].rstrip().endswith("$(UWBLOC_STAMP) $(CODE_STAMP)")
        mk = (Path(__file__).resolve().parent.parent / "Makefile").read_text()
        assert "CODE_FILES := $(shell find uwbloc -name '*.py' -o -name '*.json'" in mk
        assert "$(CODE_STAMP): $(CODE_FILES)" in mk
    finally:
        base.REGISTRY.pop("toy-test")


# --- declared outputs (issue 16: a stage's outputs are declared and checked by the runner) ---

def test_a_stage_writing_an_undeclared_file_or_missing_a_declared_one_is_refused(tmp_path):
    """The runner refuses a file the stage does not declare (at ctx.path, before it is
    written) and a run that did not write an ``always`` output (after the stage, before the
    summary: the stage is not recorded as done and the next run redoes it)."""
    def undeclared(ctx):
        ctx.write_text("declared.txt", "a")
        ctx.write_text("other.txt", "b")
        return {}

    def missing(ctx):
        ctx.write_text("declared.txt", "a")
        return {}

    exp = write_exp(tmp_path, GOOD)
    for name, fn, want in (("toy-undeclared", undeclared, "other.txt"), ("toy-missing", missing, "needed.txt")):
        base.register(base.Stage(name=name, run=fn, outputs=(base.Output("declared.txt"), base.Output("needed.txt"))
                                 if name == "toy-missing" else (base.Output("declared.txt"),)))
        try:
            with pytest.raises(base.UndeclaredOutput, match=want):
                base.run_stage(exp, name)
            d = exp / "artifacts" / name
            assert not (d / "summary.json").exists() and not (d / "other.txt").exists()
        finally:
            base.REGISTRY.pop(name)


def test_every_stage_declares_its_outputs_and_readers_name_declared_files():
    """Every registered stage declares what it writes; every literal
    ``stage_dir("<stage>") / "<file>"`` and ``input_path("<stage>", "<file>")`` in the package
    names a file that stage declares (a typo in a reader is found here, not at run time); the
    README's stage table names every file a stage always writes."""
    import re

    base.load_stages()
    pkg = Path(base.__file__).resolve().parent.parent
    for st in base.stages_in_order():
        assert st.outputs, st.name
    pat = re.compile(r"""(?:stage_dir\(\s*["']([a-z]+)["']\s*\)\s*/\s*|input_path\(\s*["']([a-z]+)["']\s*,\s*)["']([^"'{}]+)["']""")
    seen = 0
    for f in sorted(pkg.rglob("*.py")):
        for m in pat.finditer(f.read_text()):
            stage, name = m.group(1) or m.group(2), m.group(3)
            seen += 1
            assert base.REGISTRY[stage].declares(name), f"{f.relative_to(pkg)}: {stage}/{name} is not declared"
    assert seen >= 20     # the pattern finds the readers (report sections, score, io exports)
    readme = (pkg.parent / "README.md").read_text()
    for st in base.stages_in_order():
        row = next(line for line in readme.splitlines() if line.startswith(f"| {st.name} |"))
        for o in st.outputs:
            if o.checked:
                assert f"`{o.name}`" in row, (st.name, o.name)
