"""Reward edits: each kind, the rules they enforce, immutability, history and diffs."""

from __future__ import annotations

import copy
import json
from datetime import UTC, datetime

import numpy as np
import pytest

from iil_studio.symbolic.edits import (
    Change,
    EditHistory,
    EditRecord,
    EditResult,
    Target,
    change_operator,
    compatible_operators,
    diff,
    format_diff,
    get_tree,
    prune,
    replace_subtree,
    replay,
    set_constant,
    targets,
    wrap,
)
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.text import to_infix
from iil_studio.symbolic.tree import Const, HierarchicalReward, InputSpace, Tree, random_tree

INPUTS = InputSpace(("height", "angle", "vel_x", "vel_y"))
# add(s0, mul(0.5, sin(s1))): root.0 = s0, root.1 = mul, root.1.0 = 0.5, root.1.1 = sin, root.1.1.0 = s1
FLAT = Tree.from_prefix("add s0 mul 0.5 sin s1")
HIER = HierarchicalReward(
    Tree.from_prefix("if_then_else x1 x2 greater_than s0 1.25"),
    (Tree.from_prefix("add s1 0.1"), Tree.from_prefix("mul s2 cos s3")),
    n_inputs=4,
)


def T(prefix: str) -> Tree:
    return Tree.from_prefix(prefix)


# -- targets ----------------------------------------------------------------------------


def test_target_text_round_trip():
    for text in ("tree", "hi", "lo:1", "lo:12"):
        assert str(Target.parse(text)) == text
    assert Target.coerce(" lo:2 ") == Target("lo", 2)
    assert targets(FLAT) == [Target("tree")]
    assert targets(HIER) == [Target("hi"), Target("lo", 1), Target("lo", 2)]


# '²' and '①' pass str.isdigit, but int() cannot read them.
@pytest.mark.parametrize("text", ["lo", "lo:", "lo:x", "lo:-1", "LO:1", "mid", "hi:1", "", "lo:\u00b2", "lo:\u2460"])
def test_malformed_target(text):
    with pytest.raises(RewardError, match="target"):
        Target.parse(text)


@pytest.mark.parametrize(
    ("reward", "target", "problem"),
    [
        (FLAT, "hi", "the reward is a single tree; address 'tree', not 'hi'"),
        (FLAT, "lo:1", "address 'tree'"),
        (HIER, "tree", "the reward is hierarchical; address 'hi' or 'lo:1'..'lo:2'"),
        (HIER, "lo:3", "the reward has 2 LO tree(s); there is no lo:3"),
        (HIER, "lo:0", "LO target needs k >= 1"),
    ],
)
def test_target_must_exist(reward, target, problem):
    with pytest.raises(RewardError, match=problem.replace("(", r"\(").replace(")", r"\)")):
        set_constant(reward, target, "root", 1.0)


def test_reward_must_be_a_reward():
    with pytest.raises(RewardError, match="a reward is a Tree or a HierarchicalReward, got str"):
        prune("add s0 s1", "tree", "root.0")


def test_get_tree():
    assert get_tree(HIER, "hi") == HIER.hi
    assert get_tree(HIER, Target("lo", 2)) == HIER.lo[1]
    assert get_tree(FLAT, "tree") == FLAT


# -- set_constant -----------------------------------------------------------------------


def test_set_constant_and_record():
    result = set_constant(FLAT, "tree", "root.1.0", 0.7, inputs=INPUTS, author="ana")
    assert result.reward == T("add s0 mul 0.7 sin s1")
    rec = result.record
    assert (rec.kind, rec.target, rec.path, rec.arguments, rec.author) == (
        "set_constant",
        "tree",
        "root.1.0",
        {"value": 0.7},
        "ana",
    )
    assert rec.before == "height + 0.5 * sin(angle)"
    assert rec.after == "height + 0.7 * sin(angle)"
    stamp = datetime.fromisoformat(rec.timestamp)
    assert stamp.utcoffset().total_seconds() == 0
    assert abs((datetime.now(UTC) - stamp).total_seconds()) < 60


def test_set_constant_tuple_path_int_value_and_lo_tree():
    assert set_constant(FLAT, "tree", (1, 0), 2).reward == T("add s0 mul 2.0 sin s1")
    result = set_constant(HIER, "lo:1", (1,), -3.5)
    assert result.reward.lo == (T("add s1 -3.5"), HIER.lo[1])
    assert result.reward.hi == HIER.hi and result.reward.n_inputs == 4
    assert set_constant(HIER, "hi", "root.2.1", 0.9).reward.hi == T("if_then_else x1 x2 greater_than s0 0.9")


@pytest.mark.parametrize(
    ("path", "value", "problem"),
    [
        ("root.1", 1.0, "cannot set constant at tree root.1: the node is operator 'mul', not a constant"),
        ("root.0", 1.0, "cannot set constant at tree root.0: the node is input height, not a constant"),
        ("root.1.0", float("nan"), "cannot set constant at tree root.1.0: the value must be finite, got nan"),
        ("root.1.0", float("inf"), "the value must be finite, got inf"),
        ("root.1.0", True, "the value must be a number, got bool"),
        ("root.1.0", "0.7", "the value must be a number, got str"),
        ("root.5", 1.0, "cannot set constant at tree root.5: no node at root.5"),
        ("root.1.0.0", 1.0, "no node at root.1.0.0"),
        ("1.0", 1.0, "malformed node path '1.0'"),
        ((1, -1), 1.0, "malformed node path"),
        ("root.\u00b2", 1.0, "malformed node path 'root.\u00b2'"),
        pytest.param(
            "root.1.0", 10**400, "the value must be finite, got an integer too large for a float", id="huge-int"
        ),
    ],
)
def test_set_constant_errors(path, value, problem):
    with pytest.raises(RewardError) as info:
        set_constant(FLAT, "tree", path, value, inputs=INPUTS)
    assert problem in str(info.value)


# -- change_operator --------------------------------------------------------------------


def test_change_operator():
    result = change_operator(FLAT, "tree", "root.1.1", "cos", author="bo")
    assert result.reward == T("add s0 mul 0.5 cos s1")
    assert result.record.arguments == {"operator": "cos"}
    assert change_operator(FLAT, "tree", "root", "max").reward == T("max s0 mul 0.5 sin s1")
    # Logic operators are fine in a HI tree and in a flat tree.
    assert change_operator(HIER, "hi", "root.2", "smaller_than").reward.hi == T(
        "if_then_else x1 x2 smaller_than s0 1.25"
    )
    assert change_operator(FLAT, "tree", "root", "greater_than").reward == T("greater_than s0 mul 0.5 sin s1")


@pytest.mark.parametrize(
    ("reward", "target", "path", "operator", "problem"),
    [
        (FLAT, "tree", "root", "sin", "cannot change operator at tree root: 'sin' takes 1 argument(s) but 'add' has 2"),
        (FLAT, "tree", "root.1.1", "add", "'add' takes 2 argument(s) but 'sin' has 1; same-arity choices: cos, tan"),
        (HIER, "hi", "root", "add", "'add' takes 2 argument(s) but 'if_then_else' has 3; same-arity choices: none"),
        (
            HIER,
            "lo:1",
            "root",
            "greater_than",
            "cannot change operator at lo:1 root: logic operator 'greater_than' at root is not allowed in a LO tree x1",
        ),
        (
            HIER,
            "lo:2",
            "root.1",
            "is_positive",
            "logic operator 'is_positive' at root.1 is not allowed in a LO tree x2",
        ),
        (FLAT, "tree", "root.0", "cos", "cannot change operator at tree root.0: the node is input s0, not an operator"),
        (FLAT, "tree", "root", "plus", "unknown operator 'plus'"),
        (FLAT, "tree", "root.7", "cos", "no node at root.7"),
    ],
)
def test_change_operator_errors(reward, target, path, operator, problem):
    with pytest.raises(RewardError) as info:
        change_operator(reward, target, path, operator)
    assert problem in str(info.value)


def test_compatible_operators():
    unary = compatible_operators(FLAT, "tree", "root.1.1")
    assert "sin" not in unary and {"cos", "tanh", "is_positive", "is_negative"} <= set(unary)
    lo_binary = compatible_operators(HIER, "lo:2", "root")
    assert lo_binary == ["add", "sub", "div", "min", "max", "dist"]
    hi_binary = compatible_operators(HIER, "hi", "root.2")
    assert {"smaller_than", "equal_to", "and", "or", "add"} <= set(hi_binary) and "greater_than" not in hi_binary
    assert compatible_operators(HIER, "hi", "root") == []
    for name in lo_binary:
        change_operator(HIER, "lo:2", "root", name)
    with pytest.raises(RewardError, match="no operators to offer at hi root.0: the node is reference x1"):
        compatible_operators(HIER, "hi", "root.0")


# -- replace_subtree --------------------------------------------------------------------


def test_replace_subtree():
    result = replace_subtree(FLAT, "tree", "root.1", "vel_x * 2 - angle", inputs=INPUTS)
    assert result.reward == T("add s0 sub mul s2 2.0 s1")
    assert result.record.arguments == {"expression": "vel_x * 2 - angle"}
    assert result.record.after == "height + (vel_x * 2.0 - angle)"
    assert replace_subtree(FLAT, "tree", "root", "s3").reward == T("s3")
    # The HI tree may reference its LO trees and use logic.
    hi = replace_subtree(HIER, "hi", "root.2", "x2 > height", inputs=INPUTS).reward.hi
    assert hi == T("if_then_else x1 x2 greater_than x2 s0")


@pytest.mark.parametrize(
    ("reward", "target", "path", "text", "problem"),
    [
        (HIER, "hi", "root.0", "x3", "cannot replace at hi root.0: LO reference x3 is out of range"),
        (HIER, "lo:1", "root.0", "x1 + 1", "LO reference x1 is only allowed in a HI tree"),
        (FLAT, "tree", "root", "x1", "LO reference x1 is only allowed in a HI tree"),
        (
            HIER,
            "lo:1",
            "root",
            "greater_than(height, 1)",
            "logic operator 'greater_than' at root is not allowed in a LO tree x1",
        ),
        (
            HIER,
            "lo:1",
            "root.1",
            "height > 1",
            "logic operator 'greater_than' at root.1 is not allowed in a LO tree x1",
        ),
        (
            HIER,
            "lo:1",
            "root.1",
            "s0 + s0 + s0 + s0 + s0 + s0 + s0 + s0",
            "LO tree x1 has 17 tokens; at most 15 are allowed",
        ),
        (HIER, "hi", "root.0", " + ".join(["x1"] * 20), "HI tree has 44 tokens; at most 40 are allowed"),
        (FLAT, "tree", "root.1", "s9", "input s9 is out of range"),
        (HIER, "lo:2", "root", "s7", "cannot replace at lo:2 root: input s7 is out of range"),
        (
            FLAT,
            "tree",
            "root.1",
            "sin(",
            "cannot replace at tree root.1: the expression ends where an operand is missing at position 4",
        ),
        (FLAT, "tree", "root.1", "add(s0)", "add takes 2 arguments, got 1"),
        (FLAT, "tree", "root.4.4", "s0", "no node at root.4.4"),
    ],
)
def test_replace_subtree_errors(reward, target, path, text, problem):
    with pytest.raises(RewardError) as info:
        replace_subtree(reward, target, path, text, inputs=INPUTS)
    assert problem in str(info.value)


def test_replace_at_lo_length_limit_is_allowed():
    # 3 - 1 + 13 = 15 tokens: exactly the limit.
    result = replace_subtree(HIER, "lo:1", "root.1", "s0 + s0 + s0 + s0 + s0 + s0 + s0")
    assert len(result.reward.lo[0]) == 15


def test_input_range_of_a_hierarchical_reward_applies_without_names():
    with pytest.raises(RewardError, match="cannot replace at lo:2 root: LO tree x2: input s7 at root is out of range"):
        replace_subtree(HIER, "lo:2", "root", "s7")


def test_parse_error_keeps_its_position():
    with pytest.raises(RewardError) as info:
        replace_subtree(FLAT, "tree", "root.1", "s0 + * s1")
    assert info.value.position == 5
    assert "root.1" in info.value.message


# -- prune ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("prefix", "path", "expected"),
    [
        ("add s0 mul 0.5 sin s1", "root.1", "s0"),
        ("add s0 mul 0.5 sin s1", "root.0", "mul 0.5 sin s1"),
        ("add s0 mul 0.5 sin s1", "root.1.0", "add s0 sin s1"),
        # sin cannot stand alone: it goes with its argument, and mul keeps 0.5.
        ("add s0 mul 0.5 sin s1", "root.1.1.0", "add s0 0.5"),
        ("add s0 neg sin s1", "root.1.0.0", "s0"),
        ("sub s0 s1", "root.0", "s1"),
        ("if_then_else s0 s1 s2", "root.0", "s1"),
        ("if_then_else s0 s1 s2", "root.1", "s0"),
        ("if_then_else s0 s1 s2", "root.2", "s0"),
        ("tanh add s0 s1", "root.0.1", "tanh s0"),
    ],
)
def test_prune(prefix, path, expected):
    assert prune(T(prefix), "tree", path).reward == T(expected)


def test_prune_hierarchical():
    result = prune(HIER, "hi", "root.2")
    assert result.reward.hi == T("x1") and result.reward.lo == HIER.lo
    assert result.record.kind == "prune" and result.record.arguments == {}
    assert prune(HIER, "lo:2", "root.1.0").reward.lo[1] == T("s2")


@pytest.mark.parametrize(
    ("prefix", "path", "problem"),
    [
        ("add s0 s1", "root", "cannot prune at tree root: the root cannot be pruned; replace it instead"),
        ("s0", (), "the root cannot be pruned"),
        ("sin cos s0", "root.0.0", "every operator above the branch has one argument, so pruning would leave no tree"),
        ("sin s0", "root.0", "every operator above the branch has one argument"),
        ("add s0 s1", "root.2", "cannot prune at tree root.2: no node at root.2"),
        ("add s0 s1", "root.0.0", "no node at root.0.0"),
    ],
)
def test_prune_errors(prefix, path, problem):
    with pytest.raises(RewardError) as info:
        prune(T(prefix), "tree", path)
    assert problem in str(info.value)


# -- wrap -------------------------------------------------------------------------------


def test_wrap():
    right = wrap(FLAT, "tree", "root.1", "add", "0.25 * vel_y", inputs=INPUTS)
    assert right.reward == T("add s0 add mul 0.5 sin s1 mul 0.25 s3")
    assert right.record.arguments == {"operator": "add", "expressions": ["0.25 * vel_y"], "position": 0}
    left = wrap(FLAT, "tree", "root.1", "sub", ["1"], position=1)
    assert left.reward == T("add s0 sub 1.0 mul 0.5 sin s1")
    assert wrap(FLAT, "tree", "root", "tanh").reward == T("tanh add s0 mul 0.5 sin s1")
    ite = wrap(FLAT, "tree", "root", "if_then_else", ["0", "s0 > 1"], position=0)
    assert ite.reward == T("if_then_else add s0 mul 0.5 sin s1 0.0 greater_than s0 1.0")
    hi = wrap(HIER, "hi", "root.0", "mul", "x2").reward
    assert hi.hi == T("if_then_else mul x1 x2 x2 greater_than s0 1.25")


@pytest.mark.parametrize(
    ("reward", "target", "path", "operator", "expressions", "position", "problem"),
    [
        (
            FLAT,
            "tree",
            "root",
            "add",
            (),
            0,
            "cannot wrap in 'add' at tree root: 'add' takes 2 argument(s): the branch and 1 expression(s), got 0",
        ),
        (FLAT, "tree", "root", "sin", "s0", 0, "'sin' takes 1 argument(s): the branch and 0 expression(s), got 1"),
        (FLAT, "tree", "root", "add", "s0", 2, "position must be 0..1 for 'add', got 2"),
        (FLAT, "tree", "root", "add", "s0", -1, "position must be 0..1"),
        (FLAT, "tree", "root", "frobnicate", (), 0, "unknown operator 'frobnicate'"),
        (
            HIER,
            "lo:1",
            "root",
            "is_positive",
            (),
            0,
            "logic operator 'is_positive' at root is not allowed in a LO tree x1",
        ),
        (HIER, "lo:1", "root.0", "add", "x1", 0, "LO reference x1 is only allowed in a HI tree"),
        (
            HIER,
            "lo:2",
            "root",
            "add",
            "s0 + s0 + s0 + s0 + s0 + s0",
            0,
            "LO tree x2 has 16 tokens; at most 15 are allowed",
        ),
        (HIER, "hi", "root", "add", " + ".join(["x1"] * 18), 0, "HI tree has 42 tokens; at most 40 are allowed"),
        (FLAT, "tree", "root", "add", "s0 +", 0, "at position 4"),
        (FLAT, "tree", "root", "if_then_else", ["1", "s0 >"], 0, "expression 2: the expression ends"),
        (FLAT, "tree", "root", "add", [3], 0, "an expression is text, got int"),
        (FLAT, "tree", "root.3", "add", "s0", 0, "no node at root.3"),
    ],
)
def test_wrap_errors(reward, target, path, operator, expressions, position, problem):
    with pytest.raises(RewardError) as info:
        wrap(reward, target, path, operator, expressions, position=position)
    assert problem in str(info.value)


def test_wrap_up_to_the_hi_length_limit():
    # 6 HI tokens + add + 17 references joined by 16 adds = 40 tokens: exactly the limit.
    assert len(wrap(HIER, "hi", "root", "add", " + ".join(["x1"] * 17)).reward.hi) == 40


# -- immutability -----------------------------------------------------------------------

EDITS = [
    lambda r: set_constant(r, "hi", "root.2.1", 0.3),
    lambda r: set_constant(r, "hi", "root.2", 0.3),
    lambda r: set_constant(r, "lo:1", "root.1", float("nan")),
    lambda r: change_operator(r, "lo:2", "root.1", "sin"),
    lambda r: change_operator(r, "lo:2", "root", "greater_than"),
    lambda r: replace_subtree(r, "lo:1", "root", "s0 * s3"),
    lambda r: replace_subtree(r, "lo:1", "root", "s0 > s3"),
    lambda r: replace_subtree(r, "hi", "root.1", "x9"),
    lambda r: prune(r, "hi", "root.0"),
    lambda r: prune(r, "hi", "root"),
    lambda r: wrap(r, "lo:2", "root", "add", "1"),
    lambda r: wrap(r, "lo:2", "root", "and", "1"),
    lambda r: wrap(r, "tree", "root", "add", "1"),
]


@pytest.mark.parametrize("edit", EDITS)
def test_edits_never_change_their_input(edit):
    original = copy.deepcopy(HIER)
    prefixes = (HIER.hi.prefix(), *(lo.prefix() for lo in HIER.lo))
    try:
        result = edit(HIER)
    except RewardError:
        result = None
    assert HIER == original
    assert (HIER.hi.prefix(), *(lo.prefix() for lo in HIER.lo)) == prefixes
    assert HIER.n_inputs == 4
    if result is not None:
        assert result.reward != HIER


def test_random_edits_keep_inputs_intact():
    rng = np.random.default_rng(3)
    for _ in range(50):
        tree = random_tree(rng, 4, max_length=25)
        snapshot = tree.prefix()
        paths = [p for p, _ in tree.walk()]
        path = paths[rng.integers(len(paths))]
        for edit, args in (
            (prune, ()),
            (wrap, ("mul", "0.5")),
            (replace_subtree, ("s0 - 1",)),
            (set_constant, (0.25,)),
        ):
            try:
                edit(tree, "tree", path, *args)
            except RewardError:
                pass
            assert tree.prefix() == snapshot


# -- records ----------------------------------------------------------------------------


def test_record_round_trip_and_validation():
    rec = wrap(FLAT, "tree", "root.1", "add", "1", author="cy").record
    data = json.loads(json.dumps(rec.to_dict()))
    assert EditRecord.from_dict(data) == rec
    for broken, problem in [
        ({**data, "kind": "explode"}, "unknown edit kind 'explode'"),
        ({**data, "arguments": {"operator": "add"}}, "wrap record arguments must be"),
        ({**data, "arguments": {**data["arguments"], "position": "0"}}, "argument 'position' has the wrong type"),
        ({k: v for k, v in data.items() if k != "author"}, "lacks field 'author'"),
        ({**data, "path": "1.0"}, "malformed node path"),
        ({**data, "target": "middle"}, "malformed target"),
        ({**data, "timestamp": "yesterday"}, "not ISO 8601"),
        ({**data, "before": 3}, "field 'before' must be str"),
        ([data], "an edit record is an object"),
        ({**data, "path": "root.\u2460"}, "malformed node path"),
    ]:
        with pytest.raises(RewardError, match=problem):
            EditRecord.from_dict(broken)


def test_set_constant_record_needs_a_finite_value():
    data = set_constant(FLAT, "tree", "root.1.0", 0.7).record.to_dict()
    # JSON reads integers of any length and NaN: neither can become a constant.
    for value in (10**400, float("nan"), float("inf")):
        with pytest.raises(RewardError, match="'value' must be a finite float"):
            EditRecord.from_dict({**data, "arguments": {"value": value}})
    with pytest.raises(RewardError, match="constant must be finite, got an integer too large"):
        Const(10**400)
    assert Const(10**300).value == 1e300


def test_replay_applies_the_same_edit_elsewhere():
    rec = set_constant(FLAT, "tree", "root.1.0", 0.7, author="ana").record
    other = T("sub s3 mul 0.5 s1")
    result = replay(other, rec, author="bo")
    assert result.reward == T("sub s3 mul 0.7 s1")
    assert result.record.author == "bo" and result.record.arguments == rec.arguments
    assert replay(other, rec).record.author == "ana"


# -- history ----------------------------------------------------------------------------


def _history() -> EditHistory:
    h = EditHistory(FLAT, INPUTS)
    h.apply(lambda r: set_constant(r, "tree", "root.1.0", 0.7), author="ana")
    h.apply(lambda r: change_operator(r, "tree", "root.1.1", "cos"), author="bo")
    h.apply(lambda r: wrap(r, "tree", "root", "tanh"))
    return h


V1 = T("add s0 mul 0.7 sin s1")
V2 = T("add s0 mul 0.7 cos s1")
V3 = T("tanh add s0 mul 0.7 cos s1")


def test_history_undo_redo():
    h = _history()
    assert h.versions == (FLAT, V1, V2, V3) and h.current == V3 and h.position == 3
    assert [r.author for r in h.records] == ["ana", "bo", ""]
    assert h.undo() == V2 and h.undo() == V1
    assert [r.kind for r in h.records] == ["set_constant"] and h.can_redo
    assert h.redo() == V2 and h.current == V2
    assert h.redo() == V3 and not h.can_redo
    with pytest.raises(RewardError, match="nothing to redo"):
        h.redo()
    for _ in range(3):
        h.undo()
    assert h.current == FLAT and not h.can_undo
    with pytest.raises(RewardError, match="nothing to undo"):
        h.undo()


def test_new_edit_clears_redo():
    h = _history()
    h.undo()
    h.undo()
    result = h.apply(lambda r: prune(r, "tree", "root.1"))
    assert isinstance(result, EditResult) and h.current == T("s0")
    assert h.versions == (FLAT, V1, T("s0")) and not h.can_redo
    assert [r.kind for r in h.records] == ["set_constant", "prune"]


def test_failed_edit_leaves_history_unchanged():
    h = _history()
    h.undo()
    before = (h.versions, h.records, h.position, h.can_redo)
    with pytest.raises(RewardError, match="root cannot be pruned"):
        h.apply(lambda r: prune(r, "tree", "root"))
    with pytest.raises(RewardError, match="must return an EditResult"):
        h.apply(lambda r: r)
    assert (h.versions, h.records, h.position, h.can_redo) == before
    assert h.redo() == V3


def test_history_applies_records():
    source = _history()
    h = EditHistory(T("add s2 mul 0.5 sin s3"), INPUTS)
    for rec in source.records[:2]:
        h.apply(rec)
    assert h.current == T("add s2 mul 0.7 cos s3")
    assert [r.author for r in h.records] == ["ana", "bo"]
    assert h.records[0].before == "vel_x + 0.5 * sin(vel_y)"


def test_history_serialisation_round_trip():
    h = _history()
    h.undo()
    data = json.loads(json.dumps(h.to_dict()))
    restored = EditHistory.from_dict(data)
    assert restored.versions == h.versions and restored.records == h.records
    assert restored.position == 2 and restored.inputs == INPUTS
    assert restored.redo() == V3
    assert restored.to_dict()["records"] == h.to_dict()["records"]


def test_hierarchical_history_keeps_input_range():
    h = EditHistory(HIER)
    h.apply(lambda r: replace_subtree(r, "lo:1", "root.0", "s3"))
    restored = EditHistory.from_dict(json.loads(json.dumps(h.to_dict())))
    assert restored.current.n_inputs == 4
    with pytest.raises(RewardError, match="input s4 at root.0 is out of range"):
        restored.apply(lambda r: replace_subtree(r, "lo:1", "root.0", "s4"))


def test_history_inputs_must_agree_with_the_reward():
    with pytest.raises(RewardError, match="the reward has 4 inputs but 2 input names are given"):
        EditHistory(HIER, InputSpace(("a", "b")))
    assert EditHistory(HIER, INPUTS).inputs == INPUTS


@pytest.mark.parametrize(
    ("mutate", "problem"),
    [
        (lambda d: d.update(format="x"), "not an edit history"),
        (lambda d: d.update(schema_version=9), "schema_version must be 1"),
        (lambda d: d["records"].pop(), "4 versions but 2 records"),
        (lambda d: d.update(position=4), "position 4 is not a version index 0..3"),
        (lambda d: d["versions"][1].update(tree="add s0 x1"), "edit history version 1: reference x1"),
        (lambda d: d["versions"][2].update(tree="add s0 s9"), "version 2: input s9"),
        (lambda d: d.update(inputs=[1]), "'inputs' must be a list of names"),
        (lambda d: d.update(n_inputs=10), "n_inputs 10 disagrees with its 4 input names"),
        # Without n_inputs, every version is still checked against the input names.
        (lambda d: (d.update(n_inputs=None), d["versions"][2].update(tree="add s7 0.5")), "version 2: input s7"),
        (lambda d: d["records"][0].update(kind="zap"), "unknown edit kind"),
    ],
)
def test_history_from_damaged_dict(mutate, problem):
    data = _history().to_dict()
    mutate(data)
    with pytest.raises(RewardError, match=problem):
        EditHistory.from_dict(data)


# -- diff -------------------------------------------------------------------------------


def test_diff_identical_is_empty():
    assert diff(FLAT, T("add s0 mul 0.5 sin s1")) == []
    assert diff(HIER, copy.deepcopy(HIER)) == []
    assert format_diff(FLAT, FLAT) == "no changes"


def test_diff_constant_and_operator():
    b = T("add s0 mul 0.7 cos s1")
    assert diff(FLAT, b) == [
        Change("tree", "root.1.0", "constant", "0.5", "0.7"),
        Change("tree", "root.1.1", "operator", "sin", "cos"),
    ]
    assert format_diff(FLAT, b) == "root.1.0: constant 0.5 → 0.7\nroot.1.1: operator sin → cos"


def test_diff_operator_change_recurses_into_children():
    assert (
        format_diff(FLAT, T("sub s0 mul 0.5 sin s2")) == "root: operator add → sub\nroot.1.1.0: replaced `s1` by `s2`"
    )


def test_diff_replaced_branches():
    b = T("add s0 mul 0.5 add cos s1 1.0")
    assert format_diff(FLAT, b) == "root.1.1: replaced `sin(s1)` by `cos(s1) + 1.0`"
    assert format_diff(FLAT, b, INPUTS) == "root.1.1: replaced `sin(angle)` by `cos(angle) + 1.0`"
    assert format_diff(FLAT, T("s0")) == "root: replaced `s0 + 0.5 * sin(s1)` by `s0`"
    assert format_diff(T("s0"), T("0.5")) == "root: replaced `s0` by `0.5`"


def test_diff_of_a_wrap_is_one_replacement():
    # Same arity, but aligning children by position would report both as changed.
    wrapped = wrap(HIER, "hi", "root.2", "and", "x1 > 0").reward
    assert format_diff(HIER, wrapped) == (
        "hi root.2: replaced `greater_than(s0, 1.25)` by `and(greater_than(s0, 1.25), greater_than(x1, 0.0))`"
    )
    assert format_diff(wrapped, HIER).startswith("hi root.2: replaced `and(")


def test_diff_hierarchical():
    b = HierarchicalReward(
        T("if_then_else x1 x2 smaller_than s0 1.5"),
        (HIER.lo[0], T("mul s2 sin s3")),
    )
    assert format_diff(HIER, b, INPUTS) == "\n".join(
        [
            "hi root.2: operator greater_than → smaller_than",
            "hi root.2.1: constant 1.25 → 1.5",
            "lo:2 root.1: operator cos → sin",
        ]
    )


def test_diff_lo_trees_added_removed_and_limits():
    more = HierarchicalReward(HIER.hi, (*HIER.lo, T("abs s0")), hi_max_length=30)
    assert diff(HIER, more) == [
        Change("hi", None, "limit", "40", "30"),
        Change("lo:3", None, "added", "", "abs(s0)"),
    ]
    assert format_diff(more, HIER) == "hi: max length 30 → 40\nlo:3: removed `abs(s0)`"


def test_diff_flat_against_hierarchical():
    changes = diff(FLAT, HIER)
    assert changes == [Change("reward", None, "replaced", to_infix(FLAT), to_infix(HIER.flatten()))]
    assert str(changes[0]).startswith("reward: replaced `s0 + 0.5 * sin(s1)` by `if_then_else(")


def test_diff_after_each_edit_names_the_edited_path():
    rng = np.random.default_rng(11)
    for _ in range(40):
        tree = random_tree(rng, 3, max_length=30)
        consts = tree.constants()
        if not consts:
            continue
        path, value = consts[rng.integers(len(consts))]
        new = set_constant(tree, "tree", path, value + 1.0).reward
        changes = diff(tree, new)
        assert len(changes) == 1 and changes[0].kind == "constant"
        assert changes[0].path == ("root" if not path else "root." + ".".join(map(str, path)))
        assert float(changes[0].after) == Const(value + 1.0).value
