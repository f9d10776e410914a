"""uwbloc's Foxglove well-known schemas against the official JSON Schemas (npm @foxglove/schemas).

The package is installed into tests/.tmp/npm with the real npm client (the registry is
reachable here and in CI); node prints every schema it exports. Missing node/npm is a
failure with a clear message, not a skip: CI has both.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from uwbloc.schemas.foxglove import WELL_KNOWN, anchor_scene, pose, time_msg

ROOT = Path(__file__).resolve().parent.parent
NPM_DIR = ROOT / "tests" / ".tmp" / "npm"
PACKAGE = "@foxglove/schemas@2.1.0"


def _tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        pytest.fail(f"{name} not found on PATH: this test needs Node.js and npm to read the official Foxglove "
                    f"schemas (npm {PACKAGE}); install them (CI has them)")
    return path


@pytest.fixture(scope="module")
def official() -> dict[str, dict]:
    node, npm = _tool("node"), _tool("npm")
    pkg = NPM_DIR / "node_modules" / "@foxglove" / "schemas" / "package.json"
    if not pkg.exists() or json.loads(pkg.read_text())["version"] != PACKAGE.rsplit("@", 1)[1]:
        NPM_DIR.mkdir(parents=True, exist_ok=True)
        p = subprocess.run([npm, "install", "--prefix", str(NPM_DIR), "--no-audit", "--no-fund", "--no-save", PACKAGE],
                           capture_output=True, text=True)
        if p.returncode != 0:
            pytest.fail(f"npm install {PACKAGE} failed (exit {p.returncode}):\n{p.stderr[-2000:]}")
    script = ('const s = require("@foxglove/schemas/jsonschema"); const o = {};'
              'for (const k of Object.keys(s)) { if (s[k] && s[k].title) o[s[k].title] = s[k]; }'
              'process.stdout.write(JSON.stringify(o));')
    p = subprocess.run([node, "-e", script], capture_output=True, text=True, cwd=NPM_DIR)
    if p.returncode != 0:
        pytest.fail(f"node could not load {PACKAGE}:\n{p.stderr[-2000:]}")
    schemas = json.loads(p.stdout)
    assert len(schemas) > 30 and "foxglove.PoseInFrame" in schemas
    return schemas


def _diff(ours: dict, theirs: dict, path: str) -> list[str]:
    """Every way our schema ``ours`` differs from the official ``theirs`` (fields we define)."""
    out: list[str] = []
    for kw in ("title", "type"):
        if kw in ours and ours[kw] != theirs.get(kw):
            out.append(f"{path}: {kw} {ours[kw]!r} != official {theirs.get(kw)!r}")
    if "type" in theirs and "type" not in ours and "oneOf" not in ours:
        out.append(f"{path}: no type; official {theirs['type']!r}")
    if "oneOf" in ours or "oneOf" in theirs:
        a = [(c.get("title"), c.get("const")) for c in ours.get("oneOf", [])]
        b = [(c.get("title"), c.get("const")) for c in theirs.get("oneOf", [])]
        if a != b:
            out.append(f"{path}: enum {a} != official {b}")
    if ours.get("required", []) != theirs.get("required", []):
        out.append(f"{path}: required {ours.get('required')} != official {theirs.get('required')}")
    for kw in ("minimum", "maximum"):
        if ours.get(kw) != theirs.get(kw):
            out.append(f"{path}: {kw} {ours.get(kw)!r} != official {theirs.get(kw)!r}")
    if "properties" in ours:
        mine, official = set(ours["properties"]), set(theirs.get("properties", {}))
        if mine != official:
            out.append(f"{path}: fields only ours {sorted(mine - official)}, only official {sorted(official - mine)}")
        for k in sorted(mine & official):
            out += _diff(ours["properties"][k], theirs["properties"][k], f"{path}.{k}")
    if "items" in ours:
        out += _diff(ours["items"], theirs.get("items", {}), f"{path}[]")
    return out


def test_our_schemas_match_the_official_ones(official):
    assert set(WELL_KNOWN) <= set(official), sorted(set(WELL_KNOWN) - set(official))
    problems = []
    for name, schema in WELL_KNOWN.items():
        assert schema["title"] == name
        problems += _diff(schema, official[name], name)
    assert not problems, "\n".join(problems)


def test_the_comparison_catches_a_wrong_field(official):
    bad = json.loads(json.dumps(WELL_KNOWN["foxglove.PoseInFrame"]))
    bad["properties"]["pose"]["properties"]["position"]["properties"]["w"] = {"type": "number"}
    bad["properties"]["frame_id"]["type"] = "integer"
    d = _diff(bad, official["foxglove.PoseInFrame"], "p")
    assert any("only ours ['w']" in x for x in d) and any("frame_id: type" in x for x in d)


def _check_instance(msg, schema: dict, path: str = "") -> list[str]:
    """Minimal JSON Schema instance check (type, required, properties, items, oneOf const)."""
    errs: list[str] = []
    types = {"object": dict, "array": list, "string": str, "boolean": bool}
    t = schema.get("type")
    if t in types and not isinstance(msg, types[t]):
        return [f"{path}: not {t}"]
    if t in ("number", "integer") and (isinstance(msg, bool) or not isinstance(msg, (int, float))):
        return [f"{path}: not {t}"]
    if t == "integer" and msg != int(msg):
        return [f"{path}: not integer"]
    if "oneOf" in schema and msg not in [c.get("const") for c in schema["oneOf"]]:
        errs.append(f"{path}: {msg!r} not one of the enum values")
    if isinstance(msg, dict):
        errs += [f"{path}.{k}: missing" for k in schema.get("required", []) if k not in msg]
        for k, v in msg.items():
            if k in schema.get("properties", {}):
                errs += _check_instance(v, schema["properties"][k], f"{path}.{k}")
    if isinstance(msg, list) and "items" in schema:
        for i, v in enumerate(msg):
            errs += _check_instance(v, schema["items"], f"{path}[{i}]")
    return errs


def test_helper_messages_are_valid_against_the_official_schemas(official):
    scene = anchor_scene(1_500_000_000, [("0x1", 0.0, 1.0, 0.0), ("0x2", 5.0, 1.0, 0.3)])
    assert _check_instance(scene, official["foxglove.SceneUpdate"]) == []
    pif = {"timestamp": time_msg(2_000_000_001), "frame_id": "world", "pose": pose(1, 2, 3)}
    assert _check_instance(pif, official["foxglove.PoseInFrame"]) == []
    assert _check_instance({"timestamp": time_msg(5), "frame_id": "w"}, official["foxglove.PoseInFrame"]) == [".pose: missing"]
