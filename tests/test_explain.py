"""Explanation vectors: order, padding, slots, batch and per-step forms."""

from __future__ import annotations

import numpy as np
import pytest

from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.evaluate import BatchEvaluator, node_values_naive
from iil_studio.symbolic.explain import (
    StepExplainer,
    explain,
    explanation_indices,
    explanation_paths,
    explanation_size,
    explanation_slots,
)
from iil_studio.symbolic.tree import HierarchicalReward, Tree, random_tree

# Depths:  add(0) [ mul(1) [ s0(2), neg(2) [ s1(3) ] ], if_then_else(1) [ s2(2), sin(2) [ exp(3) [ s0(4) ] ], 0.5(2) ] ]
TREE = Tree.from_prefix("add mul s0 neg s1 if_then_else s2 sin exp s0 0.5")


def test_size_is_the_ternary_bound() -> None:
    assert [explanation_size(d) for d in range(5)] == [1, 4, 13, 40, 121]
    assert explanation_size() == 40
    with pytest.raises(RewardError):
        explanation_size(-1)


def test_slots_hold_the_shallow_nodes_in_pre_order() -> None:
    # Every node but s0 under exp (depth 4) is at depth <= 3.
    assert explanation_indices(TREE) == (0, 1, 2, 3, 4, 5, 6, 7, 8, 10)
    assert explanation_paths(TREE) == ((), (0,), (0, 0), (0, 1), (0, 1, 0), (1,), (1, 0), (1, 1), (1, 1, 0), (1, 2))
    assert explanation_indices(TREE, depth=1) == (0, 1, 5)
    slots = explanation_slots(TREE)
    assert len(slots) == 40 and slots[:10] == list(explanation_paths(TREE)) and slots[10:] == [None] * 30


def test_batch_explanation_values_and_padding() -> None:
    X = np.random.default_rng(0).standard_normal((500, 3))
    e = explain(TREE, X)
    assert e.shape == (500, 40) and e.dtype == np.float64
    s0, s1, s2 = X.T
    want = np.stack(
        [
            s0 * -s1 + np.where(0.5 > 0, s2, np.sin(np.exp(s0))),
            s0 * -s1,
            s0,
            -s1,
            s1,
            s2,
            s2,
            np.sin(np.exp(s0)),
            np.exp(s0),
            np.full_like(s0, 0.5),
        ],
        axis=1,
    )
    np.testing.assert_allclose(e[:, :10], want, rtol=1e-14)
    assert np.all(e[:, 10:] == 0.0)
    e32 = explain(TREE, BatchEvaluator(X, np.float32))
    assert e32.dtype == np.float32
    np.testing.assert_allclose(e32, e, rtol=1e-5, atol=1e-6)


def test_step_explanation_equals_batch() -> None:
    X = np.random.default_rng(1).standard_normal((20, 3))
    step = StepExplainer(TREE)
    assert step.size == 40 and step.paths == explanation_paths(TREE)
    batch = explain(TREE, X)
    for x, row in zip(X, batch, strict=True):
        np.testing.assert_allclose(step(x), row, rtol=1e-14)
        assert step.reward(x) == step(x)[0]


def test_step_explanation_refuses_a_batch() -> None:
    X = np.random.default_rng(1).standard_normal((20, 3))
    step = StepExplainer(TREE)
    np.testing.assert_array_equal(step(X[:1]), step(X[0]))
    with pytest.raises(RewardError, match=r"got shape \(20, 3\)"):
        step(X)  # once the vector of the first 3 numbers, row 0's
    with pytest.raises(RewardError, match=r"got shape \(3, 20\)"):
        step.reward(X.T)


def test_hierarchical_rewards_are_explained_on_the_flattened_tree() -> None:
    lo = (Tree.from_prefix("mul s0 s1"), Tree.from_prefix("sin s2"))
    h = HierarchicalReward(Tree.from_prefix("greater_than x1 x2"), lo)
    flat = h.flatten()  # greater_than mul s0 s1 sin s2
    assert explanation_paths(h) == explanation_paths(flat) == ((), (0,), (0, 0), (0, 1), (1,), (1, 0))
    X = np.random.default_rng(2).standard_normal((50, 3))
    e = explain(h, X)
    np.testing.assert_allclose(e[:, :6], node_values_naive(flat, X).T, rtol=1e-14)
    np.testing.assert_allclose(StepExplainer(h)(X[0]), e[0], rtol=1e-14)


def test_random_trees_fit_the_fixed_size() -> None:
    rng = np.random.default_rng(3)
    X = rng.standard_normal((30, 5))
    for _ in range(30):
        t = random_tree(rng, 5, 40, min_length=20)
        e = explain(t, X)
        idx = explanation_indices(t)
        assert e.shape == (30, 40) and len(idx) <= 40
        np.testing.assert_allclose(e[:, : len(idx)], node_values_naive(t, X)[list(idx)].T, rtol=1e-9, atol=1e-12)
