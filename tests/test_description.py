"""'Explain this reward': permutation importance, top-level branches, text, and input checks."""

from __future__ import annotations

import re
from types import SimpleNamespace

import numpy as np
import pytest

from iil_studio.symbolic.description import describe_reward
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.text import parse
from iil_studio.symbolic.tree import HierarchicalReward, InputSpace

PLANTED = parse("add(mul(10, greater_than(s0, 0.5)), s1)")
INPUTS = InputSpace(("torso_height", "torso_angle", "vel", "thigh_torque"))


@pytest.fixture(scope="module")
def X() -> np.ndarray:
    return np.random.default_rng(3).uniform(size=(4000, 5))


def test_planted_importance_ranks_used_inputs_and_zeroes_the_rest(X: np.ndarray) -> None:
    d = describe_reward(PLANTED, X)
    names = [n for n, _ in d.input_importance]
    shares = dict(d.input_importance)
    assert names[:2] == ["s0", "s1"]  # the step of 10 moves the reward far more than s1
    assert shares["s0"] > shares["s1"] > 0
    assert shares["s2"] == shares["s3"] == shares["s4"] == 0.0
    assert sum(shares.values()) == pytest.approx(1.0)
    assert len(d.input_importance) == 5


def test_planted_branches_and_text_mention_the_threshold(X: np.ndarray) -> None:
    d = describe_reward(PLANTED, X)
    assert d.structure == "a sum of 2 terms"
    step, lin = d.branches
    assert (step.role, step.target, step.path, step.sign) == ("term", "tree", "root.0", 1)
    assert step.formula == "10.0 * greater_than(s0, 0.5)"
    assert step.phrase == "adds 10 when s0 above 0.5"
    assert step.active == pytest.approx(np.mean(X[:, 0] > 0.5))
    assert step.contribution == pytest.approx(10 * np.mean(X[:, 0] > 0.5))
    assert step.inputs == ("s0",)
    assert lin.phrase == "rewards higher s1" and lin.inputs == ("s1",)
    assert lin.mean == pytest.approx(X[:, 1].mean())
    assert "s0 above 0.5" in d.text and "s1" in d.text
    assert d.reward_mean == pytest.approx(step.contribution + lin.contribution)
    md = d.markdown()
    assert "| `s0` |" in md and "`10.0 * greater_than(s0, 0.5) + s1`" in md


def test_comparisons_read_as_above_and_below() -> None:
    X = np.random.default_rng(0).normal(size=(500, 4))
    cases = {
        "greater_than(torso_height, 1.2)": "rewards torso_height above 1.2",
        "smaller_than(1.2, torso_height)": "rewards torso_height above 1.2",
        "smaller_than(vel, -0.5)": "rewards vel below -0.5",
        "-greater_than(torso_angle, 0.3)": "penalises torso_angle above 0.3",
        "is_positive(torso_angle + 0.1)": "rewards torso_angle above -0.1",
        "0.1 * n2(thigh_torque) * -1": "penalises larger magnitude of thigh_torque (weight 0.1)",
        "3 * vel * is_negative(torso_angle - 0.2)": "rewards higher vel (weight 3) when torso_angle below 0.2",
        "and(greater_than(vel, 0), smaller_than(torso_angle, 1))": "rewards vel above 0 and torso_angle below 1",
    }
    for text, phrase in cases.items():
        tree = parse(f"{text} + 0.5", INPUTS)
        d = describe_reward(tree, X, INPUTS)
        assert d.branches[0].phrase == phrase, text
        assert d.branches[1].phrase == "adds a constant 0.5"


def test_sub_terms_are_signed() -> None:
    X = np.random.default_rng(0).normal(size=(500, 4))
    tree = parse("vel - 0.1 * n2(thigh_torque) - torso_angle", INPUTS)
    d = describe_reward(tree, X, INPUTS)
    assert [b.sign for b in d.branches] == [1, -1, -1]
    assert [b.phrase for b in d.branches] == [
        "rewards higher vel",
        "penalises larger magnitude of thigh_torque (weight 0.1)",
        "penalises higher torso_angle",
    ]
    assert d.branches[2].contribution == pytest.approx(-X[:, 1].mean())


def test_if_then_else_branches() -> None:
    X = np.random.default_rng(1).normal(loc=1.0, size=(2000, 4))
    tree = parse("if_then_else(10 * vel, -torso_angle, greater_than(torso_height, 1.2))", INPUTS)
    d = describe_reward(tree, X, INPUTS)
    cond, then, other = d.branches
    true = X[:, 0] > 1.2
    assert [b.role for b in d.branches] == ["condition", "then", "else"]
    assert [b.path for b in d.branches] == ["root.2", "root.0", "root.1"]
    assert cond.phrase == "switches on torso_height above 1.2"
    assert cond.active == pytest.approx(true.mean()) and cond.contribution is None
    assert then.phrase == "when torso_height above 1.2: rewards higher vel (weight 10)"
    assert then.active == pytest.approx(true.mean())
    assert then.contribution == pytest.approx(np.mean(np.where(true, 10 * X[:, 2], 0.0)))
    assert other.phrase.startswith("otherwise: penalises higher torso_angle")
    assert then.contribution + other.contribution == pytest.approx(d.reward_mean)
    assert "true on" in d.text


def test_products_and_other_roots() -> None:
    X = np.random.default_rng(2).normal(size=(300, 4))
    d = describe_reward(parse("mul(vel, greater_than(torso_height, 0))", INPUTS), X, INPUTS)
    assert d.structure == "a product of 2 factors"
    assert [b.phrase for b in d.branches] == [
        "multiplies the reward by vel",
        "gates the reward: non-zero only when torso_height above 0",
    ]
    d = describe_reward(parse("max(vel, 0.5)", INPUTS), X, INPUTS)
    assert [b.role for b in d.branches] == ["argument", "argument"]
    d = describe_reward(parse("vel", INPUTS), X, INPUTS)
    assert d.branches[0].role == "whole" and d.branches[0].phrase == "rewards higher vel"
    # A constant reward: nothing has influence, and that is no error.
    d = describe_reward(parse("0.5", INPUTS), X, INPUTS)
    assert all(s == 0 for _, s in d.input_importance) and "No input" in d.text


def test_hierarchical_reward_lists_hi_structure_and_lo_trees() -> None:
    X = np.random.default_rng(4).normal(size=(1000, 4))
    hi = parse("x1 * greater_than(torso_height, 1.2) - x2", INPUTS, max_ref=3)
    lo = (parse("vel + 0.5", INPUTS), parse("n2(thigh_torque)", INPUTS), parse("torso_angle", INPUTS))
    d = describe_reward(HierarchicalReward(hi, lo), X, INPUTS)
    assert d.structure.startswith("hierarchical") and "a sum of 2 terms" in d.structure
    assert [(b.target, b.role) for b in d.branches] == [
        ("hi", "term"),
        ("hi", "term"),
        ("lo:1", "lo"),
        ("lo:2", "lo"),
        ("lo:3", "lo"),
    ]
    first = d.branches[0]
    assert first.formula == "x1 * greater_than(torso_height, 1.2)"
    assert first.inputs == ("torso_height", "vel")  # through x1 too
    assert d.branches[1].sign == -1 and d.branches[1].inputs == ("thigh_torque",)
    assert "not used" in d.branches[4].phrase
    assert d.branches[2].mean == pytest.approx(X[:, 2].mean() + 0.5)
    assert dict(d.input_importance)["torso_angle"] == 0.0  # only x3 reads it, and x3 is unused


def test_subsampling_and_seeds() -> None:
    X = np.random.default_rng(5).uniform(size=(25_000, 3))
    d = describe_reward(PLANTED, X, seed=1)
    assert (d.n_rows, d.n_rows_total) == (20_000, 25_000)
    assert "a random 20000 of 25000 rows" in d.text
    assert describe_reward(PLANTED, X, seed=1) == d
    assert describe_reward(PLANTED, X, seed=2).input_importance != d.input_importance
    small = describe_reward(PLANTED, X[:10], max_rows=5)
    assert small.n_rows == 5
    # One row: permutations change nothing, so no share is positive.
    assert all(s == 0 for _, s in describe_reward(PLANTED, X[:1]).input_importance)


def test_max_inputs_limits_the_names_in_the_text() -> None:
    X = np.random.default_rng(6).normal(size=(500, 4))
    tree = parse("torso_height + 2 * torso_angle + 3 * vel + 4 * thigh_torque", INPUTS)
    d = describe_reward(tree, X, INPUTS, max_inputs=2)
    summary = d.text.splitlines()[0]
    assert re.search(r"thigh_torque \(\d+%\), vel \(\d+%\) and 2 more\.", summary), summary
    assert "torso_height (" not in summary
    assert d.markdown().count("| `") == 2


def test_dataset_objects_are_accepted() -> None:
    X = np.random.default_rng(7).normal(size=(200, 4))
    data = SimpleNamespace(X=X, inputs=INPUTS)
    d = describe_reward(parse("vel", INPUTS), data)
    assert d.input_importance[0] == ("vel", 1.0)
    from iil_studio.discovery.dataset import CostDataset

    d = describe_reward(parse("vel", INPUTS), CostDataset(X, X[:, 2], INPUTS))
    assert d.branches[0].inputs == ("vel",)


def test_bad_data_is_refused_clearly() -> None:
    X = np.random.default_rng(8).normal(size=(100, 4))
    tree = parse("vel * thigh_torque", INPUTS)
    with pytest.raises(RewardError, match="2-D"):
        describe_reward(tree, X[:, 0])
    with pytest.raises(RewardError, match="reads input thigh_torque .column 3. but dataset_X has only 3"):
        describe_reward(tree, X[:, :3], InputSpace(("a", "b", "c", "thigh_torque")))
    with pytest.raises(RewardError, match="column 3"):
        describe_reward(tree, X[:, :3])
    bad = X.copy()
    bad[7, 2] = np.nan
    with pytest.raises(RewardError, match="NaN or inf.*row 7, column vel"):
        describe_reward(tree, bad, INPUTS)
    bad[7, 2] = np.inf
    with pytest.raises(RewardError, match="NaN or inf"):
        describe_reward(tree, bad, INPUTS)
    with pytest.raises(RewardError, match="no rows"):
        describe_reward(tree, X[:0])
    with pytest.raises(RewardError, match="4 input names for 5 columns"):
        describe_reward(tree, np.zeros((3, 5)), INPUTS)
    with pytest.raises(RewardError, match="real numbers"):
        describe_reward(tree, X.astype(complex))
    with pytest.raises(RewardError, match="Tree or a HierarchicalReward"):
        describe_reward("vel", X)  # type: ignore[arg-type]
