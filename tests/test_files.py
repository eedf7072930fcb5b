"""Reward files: round trips, strict loading of damaged or foreign files, atomic saves."""

from __future__ import annotations

import json
import os
import stat

import numpy as np
import pytest

from iil_studio.symbolic import files
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.files import (
    FORMAT_TAG,
    SCHEMA_VERSION,
    RewardFile,
    load_reward,
    reward_from_dict,
    reward_to_dict,
    save_reward,
)
from iil_studio.symbolic.text import to_infix
from iil_studio.symbolic.tree import HierarchicalReward, InputSpace, Tree, random_tree

INPUTS = InputSpace(("torso_height", "torso_angle", "vel_x", "vel_y"))
FLAT = Tree.from_prefix("add s0 mul 0.5 sin s1")
HIER = HierarchicalReward(
    Tree.from_prefix("if_then_else x1 x2 greater_than s0 1.25"),
    (Tree.from_prefix("add s1 0.1"), Tree.from_prefix("mul s2 cos s3")),
    hi_max_length=30,
    lo_max_length=12,
)
META = {"version": 3, "author": "ana", "created_at": "2025-01-01T12:00:00+00:00", "notes": ["ünïcode ok"]}


def test_flat_round_trip(tmp_path):
    path = tmp_path / "walker.reward.json"
    save_reward(path, FLAT, INPUTS, META)
    loaded = load_reward(path)
    assert loaded == RewardFile(FLAT, INPUTS, META)
    data = json.loads(path.read_text("utf-8"))
    assert data["format"] == FORMAT_TAG and data["schema_version"] == SCHEMA_VERSION
    assert data["kind"] == "tree" and data["tree"] == "add s0 mul 0.5 sin s1"
    assert data["inputs"] == list(INPUTS.names)
    assert data["infix"] == to_infix(FLAT, INPUTS)
    assert path.read_bytes().endswith(b"\n")


def test_hierarchical_round_trip(tmp_path):
    path = tmp_path / "h.json"
    save_reward(path, HIER, INPUTS)
    loaded = load_reward(path)
    assert loaded.reward == HIER and loaded.inputs == INPUTS and loaded.metadata == {}
    # The input range travels with the loaded reward, so later edits keep enforcing it.
    assert loaded.reward.n_inputs == INPUTS.size
    data = json.loads(path.read_text("utf-8"))
    assert data["kind"] == "hierarchical"
    assert data["hi"] == "if_then_else x1 x2 greater_than s0 1.25"
    assert data["lo"] == ["add s1 0.1", "mul s2 cos s3"]
    assert data["limits"] == {"hi_max_length": 30, "lo_max_length": 12}
    assert data["infix"] == {"hi": to_infix(HIER.hi, INPUTS), "lo": [to_infix(lo, INPUTS) for lo in HIER.lo]}


def test_dict_round_trip_and_exact_constants():
    tree = Tree.from_prefix("add s0 0.30000000000000004")
    data = reward_to_dict(tree, InputSpace.default(1), {"k": 1})
    assert json.loads(json.dumps(data)) == data
    assert reward_from_dict(data).reward == tree


def test_random_trees_round_trip(tmp_path):
    rng = np.random.default_rng(7)
    inputs = InputSpace.default(6)
    for i in range(40):
        tree = random_tree(rng, 6, max_length=40, constants=(0.1, -2.5, 1e-12, 3.0e8))
        path = tmp_path / f"r{i}.json"
        save_reward(path, tree, inputs)
        assert load_reward(path).reward == tree


def test_byte_order_mark_is_accepted(tmp_path):
    path = tmp_path / "bom.json"
    save_reward(path, FLAT, INPUTS)
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    assert load_reward(path).reward == FLAT


def _valid(base: str = "tree") -> dict:
    return reward_to_dict(FLAT if base == "tree" else HIER, INPUTS, META)


def _edited(base: str = "tree", drop: tuple[str, ...] = (), **fields) -> bytes:
    data = _valid(base)
    for key in drop:
        del data[key]
    data.update(fields)
    return json.dumps(data).encode()


_GOOD = json.dumps(_valid()).encode()

DAMAGED = [
    ("empty", b"", "the file is empty"),
    ("whitespace", b" \n\t\n", "only whitespace"),
    ("not-utf8", b'{"format": "\xff\xfe"}', "not UTF-8 text: byte 0xff at offset 12"),
    ("latin1", '{"a": "caf\u00e9"}'.encode("latin-1"), "not UTF-8"),
    ("truncated", _GOOD[: len(_GOOD) // 2], "ends early (truncated?)"),
    ("truncated-at-end", _GOOD[:-1], "truncated"),
    ("bad-json", b'{"format": iil}', "not valid JSON: Expecting value at line 1 column 12"),
    ("bad-json-line", b'{\n  "format": "x",\n  "kind" "tree"\n}', "line 3 column"),
    ("trailing-garbage", _GOOD + b" }", "not valid JSON: Extra data"),
    ("array", b"[1, 2, 3]", "the top level is an array, expected an object"),
    ("string", b'"hello"', "the top level is a string"),
    ("plain-json", b'{"learning_rate": 0.001, "steps": 1000}', "it has no 'format' field"),
    ("other-tool", b'{"format": "gplearn/program", "program": "add(X0, X1)"}', "format is 'gplearn/program'"),
    (
        "history-file",
        b'{"format": "iil-studio/edit-history", "schema_version": 1}',
        "format is 'iil-studio/edit-history'",
    ),
    (
        "newer-schema",
        _edited(schema_version=SCHEMA_VERSION + 1),
        "schema_version 2 is newer than this iil-studio supports",
    ),
    ("schema-zero", _edited(schema_version=0), "schema_version must be at least 1"),
    ("schema-string", _edited(schema_version="1"), "field 'schema_version' must be an integer, got a string"),
    ("schema-bool", _edited(schema_version=True), "field 'schema_version' must be an integer, got a boolean"),
    ("schema-missing", _edited(drop=("schema_version",)), "missing field 'schema_version'"),
    ("kind-missing", _edited(drop=("kind",)), "missing field 'kind'"),
    ("kind-unknown", _edited(kind="forest"), "field 'kind' must be 'tree' or 'hierarchical', got 'forest'"),
    ("tree-missing", _edited(drop=("tree",)), "missing field 'tree'"),
    ("tree-number", _edited(tree=42), "field 'tree' must be a prefix string, got a number"),
    ("tree-empty", _edited(tree="  "), "field 'tree' is empty"),
    ("bad-token", _edited(tree="add s0 banana"), "field 'tree': unknown token 'banana'"),
    ("unknown-op-typo", _edited(tree="ad s0 s1"), "unknown token 'ad'"),
    ("incomplete-tree", _edited(tree="add s0"), "incomplete tree"),
    ("extra-tokens", _edited(tree="s0 s1"), "extra tokens after a complete tree"),
    ("nan-constant", _edited(tree="add s0 nan"), "constant must be finite"),
    ("overflow-constant", _edited(tree="add s0 1e999"), "constant must be finite"),
    ("ref-in-flat", _edited(tree="add x1 s0"), "reference x1 at root.0 is not allowed in a tree"),
    ("input-out-of-range", _edited(tree="add s0 s4"), "input s4 at root.1 is out of range; there are 4 inputs"),
    ("inputs-missing", _edited(drop=("inputs",)), "missing field 'inputs'"),
    ("inputs-object", _edited(inputs={"a": 0}), "field 'inputs' must be an array of input names, got an object"),
    ("inputs-number", _edited(inputs=["a", 1, "c", "d"]), "field 'inputs' must hold strings, got a number 1"),
    ("inputs-reserved", _edited(inputs=["add", "b", "c", "d"]), "field 'inputs': input name 'add'"),
    ("inputs-duplicate", _edited(inputs=["a", "a", "c", "d"]), "used twice"),
    ("inputs-too-few", _edited(inputs=["a"]), "out of range; there are 1 inputs"),
    ("metadata-list", _edited(metadata=[1, 2]), "field 'metadata' must be an object, got an array"),
    ("unknown-field", _edited(metdata={}), "unknown field 'metdata' in a 'tree' reward file"),
    ("hier-field-in-tree", _edited(hi="x1"), "unknown field 'hi' in a 'tree' reward file"),
    ("duplicate-key", _GOOD[:-1] + b', "tree": "s0"}', "duplicate key 'tree'"),
    ("nan-literal", b'{"format": NaN}', "NaN is not valid JSON"),
    # Past Python's 4300-digit limit for int(), which json.loads meets as a bare ValueError.
    (
        "huge-integer",
        _GOOD.replace(b'"schema_version": 1', b'"schema_version": 1' + b"0" * 5000),
        "a number of 5001 digits is too long for a reward file",
    ),
    ("hi-missing", _edited("hierarchical", drop=("hi",)), "missing field 'hi'"),
    ("lo-not-list", _edited("hierarchical", lo="add s0 s1"), "field 'lo' must be an array of prefix strings"),
    ("lo-item-number", _edited("hierarchical", lo=["s0", 3]), "field 'lo' item 1 (x2) must be a prefix string"),
    ("lo-item-bad-token", _edited("hierarchical", lo=["s0", "mul s1 ?"]), "field 'lo' item 1 (x2): unknown token '?'"),
    ("limits-missing", _edited("hierarchical", drop=("limits",)), "missing field 'limits'"),
    ("limits-zero", _edited("hierarchical", limits={"hi_max_length": 0, "lo_max_length": 15}), "positive integer"),
    (
        "limits-extra",
        _edited("hierarchical", limits={"hi_max_length": 40, "lo_max_length": 15, "k": 5}),
        "unknown entry 'k'",
    ),
    (
        "hi-ref-out-of-range",
        _edited("hierarchical", hi="add x1 x3"),
        "reference x3 at root.1 is not allowed in a HI tree (x1..x2)",
    ),
    (
        "lo-logic",
        _edited("hierarchical", lo=["s0", "greater_than s1 s2"]),
        "logic operator 'greater_than' at root is not allowed in a LO tree x2",
    ),
    ("lo-ref", _edited("hierarchical", lo=["x1", "s0"]), "reference x1 at root is not allowed in a LO tree x1"),
    (
        "lo-input-out-of-range",
        _edited("hierarchical", lo=["s0", "add s1 s7"]),
        "LO tree x2: input s7 at root.1 is out of range",
    ),
    (
        "hi-too-long",
        _edited("hierarchical", hi="add " * 15 + "s0 " * 16),
        "HI tree has 31 tokens; at most 30 are allowed",
    ),
    ("lo-too-long", _edited("hierarchical", lo=["add " * 6 + "s0 " * 7, "s0"]), "LO tree x1 has 13 tokens; at most 12"),
]


@pytest.mark.parametrize(("content", "problem"), [d[1:] for d in DAMAGED], ids=[d[0] for d in DAMAGED])
def test_damaged_or_foreign_file_is_rejected(tmp_path, content, problem):
    path = tmp_path / "bad.reward.json"
    path.write_bytes(content)
    with pytest.raises(RewardError) as info:
        load_reward(path)
    message = str(info.value)
    assert message.startswith(f"reward file {path}: ")
    assert problem in message


def test_valid_variants_of_the_damaged_list_load(tmp_path):
    # The damaged cases above are edits of these; they must load, or the cases prove nothing.
    for kind in ("tree", "hierarchical"):
        path = tmp_path / f"{kind}.json"
        path.write_bytes(_edited(kind))
        assert load_reward(path).metadata == META
    path.write_bytes(_edited(drop=("metadata", "infix")))
    assert load_reward(path).metadata == {}


def test_loaded_surrogate_metadata_is_refused_on_save(existing):
    # A "\ud800" escape is valid JSON and loads; saving it back is refused, the file kept.
    path, _ = existing
    data = json.loads(path.read_bytes())
    data["metadata"] = {"note": "\ud800"}
    path.write_text(json.dumps(data))
    before = path.read_bytes()
    loaded = load_reward(path)
    assert loaded.metadata == {"note": "\ud800"}
    with pytest.raises(RewardError, match="lone surrogate"):
        save_reward(path, loaded.reward, loaded.inputs, loaded.metadata)
    assert path.read_bytes() == before
    _only_file(path)


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(RewardError, match=r"reward file .*nope\.json: no such file"):
        load_reward(tmp_path / "nope.json")
    with pytest.raises(RewardError, match="is a folder, not a file"):
        load_reward(tmp_path)


def test_oversized_file_is_refused_unread(tmp_path, monkeypatch):
    monkeypatch.setattr(files, "MAX_FILE_BYTES", 100)
    path = tmp_path / "big.json"
    path.write_bytes(b" " * 101)
    with pytest.raises(RewardError, match="larger than 100 bytes"):
        load_reward(path)


# -- saving -----------------------------------------------------------------------------


@pytest.fixture
def existing(tmp_path):
    path = tmp_path / "keep.reward.json"
    save_reward(path, FLAT, INPUTS, {"version": 1})
    return path, path.read_bytes()


def _only_file(path) -> None:
    assert sorted(os.listdir(path.parent)) == [path.name], "a temporary file was left behind"


@pytest.mark.parametrize(
    ("reward", "inputs", "metadata", "problem"),
    [
        (Tree.from_prefix("add s0 s9"), INPUTS, None, "input s9 at root.1 is out of range"),
        (Tree.from_prefix("add s0 x1"), INPUTS, None, "reference x1"),
        (HIER, InputSpace(("a", "b")), None, "LO tree x2: input s2 at root.0 is out of range"),
        (FLAT, INPUTS, {"loss": float("nan")}, "metadata is not JSON-serialisable"),
        (FLAT, INPUTS, {"when": object()}, "metadata is not JSON-serialisable"),
        (FLAT, INPUTS, {1: "x"}, "metadata keys must be strings"),
        # A non-UTF-8 file name decoded with os.fsdecode: json.dumps passes it, UTF-8 cannot encode it.
        (FLAT, INPUTS, {"source": os.fsdecode(b"run\xff.csv")}, "lone surrogate '\\\\udcff'"),
        (FLAT, INPUTS, ["v1"], "metadata must be a mapping"),
        (FLAT, ("a", "b"), None, "inputs must be an InputSpace"),
        ("add s0 s1", INPUTS, None, "a reward is a Tree or a HierarchicalReward"),
    ],
    ids=[
        "input-range",
        "ref-in-flat",
        "hier-input-range",
        "nan-meta",
        "object-meta",
        "int-key",
        "surrogate-meta",
        "list-meta",
        "tuple-inputs",
        "str-reward",
    ],
)
def test_invalid_save_raises_before_touching_the_disk(existing, reward, inputs, metadata, problem):
    path, before = existing
    with pytest.raises(RewardError, match=problem):
        save_reward(path, reward, inputs, metadata)
    assert path.read_bytes() == before
    _only_file(path)


@pytest.mark.parametrize("failing", ["replace", "fsync", "chmod"])
def test_crash_while_writing_leaves_the_old_file(existing, monkeypatch, failing):
    path, before = existing

    def boom(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(files.os, failing, boom)
    with pytest.raises(RewardError, match=r"cannot be written \(No space left on device\)") as info:
        save_reward(path, HIER, INPUTS)
    assert isinstance(info.value.__cause__, OSError)
    monkeypatch.undo()
    assert path.read_bytes() == before
    _only_file(path)


def test_interrupt_while_writing_leaves_the_old_file(existing, monkeypatch):
    path, before = existing

    def interrupted(fd):
        raise KeyboardInterrupt

    monkeypatch.setattr(files.os, "fsync", interrupted)
    with pytest.raises(KeyboardInterrupt):
        save_reward(path, HIER, INPUTS)
    monkeypatch.undo()
    assert path.read_bytes() == before
    _only_file(path)


def test_save_replaces_and_keeps_permissions(existing):
    path, _ = existing
    os.chmod(path, 0o640)
    save_reward(path, HIER, INPUTS, {"version": 2})
    assert stat.S_IMODE(path.stat().st_mode) == 0o640
    assert load_reward(path).metadata == {"version": 2}
    _only_file(path)


def test_save_through_a_symlink_keeps_the_link(tmp_path):
    real = tmp_path / "real.json"
    link = tmp_path / "link.json"
    save_reward(real, FLAT, INPUTS)
    link.symlink_to(real)
    save_reward(link, HIER, INPUTS)
    assert link.is_symlink()
    assert load_reward(real).reward == HIER


def test_save_into_missing_folder(tmp_path):
    with pytest.raises(RewardError, match="cannot be written"):
        save_reward(tmp_path / "no" / "such" / "r.json", FLAT, INPUTS)
