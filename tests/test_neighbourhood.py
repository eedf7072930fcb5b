"""The neighbourhood search: validity rules, enumeration, one-step neighbours, and that it
finds a threshold tree the generator's training signal gives no slope towards."""

from __future__ import annotations

import numpy as np
import pytest

from iil_studio.discovery import CostDataset, DiscoveryConfig
from iil_studio.discovery.library import TokenLibrary
from iil_studio.discovery.neighbourhood import (
    CHUNK,
    NeighbourhoodSearch,
    _function_pool,
    _row_digests,
    condition_trees,
    enumerate_trees,
    neighbours,
    start_trees,
    valid,
)
from iil_studio.discovery.search import Discovery
from iil_studio.symbolic.evaluate import BatchEvaluator, evaluate_naive
from iil_studio.symbolic.text import parse
from iil_studio.symbolic.tree import Const, InputSpace, Op, Tree, Var


def _lib(ops=("add", "neg"), consts=(1.0,), q=1, max_length=40) -> TokenLibrary:
    return TokenLibrary.build(q, ops, consts, 0, max_length)


def test_valid_applies_the_generator_rules():
    lib = _lib(max_length=4)
    assert valid((Op("add"), Var(0), Const(1.0)), lib)
    assert not valid((Op("add"), Const(1.0), Const(1.0)), lib)  # an operator over constants only
    assert not valid((Const(1.0),), lib)  # a constant tree
    assert not valid((Op("neg"), Op("neg"), Var(0)), lib)  # a trivial inverse pair
    assert not valid((Op("mul"), Var(0), Var(0)), lib)  # not in the library
    assert not valid((Op("add"), Op("add"), Var(0), Var(0), Op("neg"), Var(0)), lib)  # too long


def test_enumeration_lists_every_valid_short_tree_once():
    trees = enumerate_trees(_lib(), 3)
    got = sorted(t.prefix() for t in trees)
    assert got == sorted(["s0", "neg s0", "add s0 s0", "add s0 1.0", "add 1.0 s0"])


def test_neighbours_hold_point_changes_wraps_and_hoists():
    lib = _lib(ops=("add", "mul", "abs", "smaller_than"), consts=(0.1,), q=2)
    tree = Tree((Op("smaller_than"), Var(0), Const(0.1)))
    partner = Tree((Op("abs"), Var(1)))
    got = {Tree(t).prefix() for t in neighbours(tree, lib, [partner]) if valid(t, lib)}
    assert "smaller_than abs s0 0.1" in got  # unary wrap of an argument
    assert "smaller_than s1 0.1" in got  # point change of a leaf
    assert "add smaller_than s0 0.1 s1" in got  # binary wrap with a leaf
    assert "mul smaller_than s0 0.1 abs s1" in got  # binary wrap with a partner
    assert "smaller_than abs s1 0.1" in got  # a subtree replaced by a partner
    assert "s0" in got  # hoist
    assert tree.prefix() not in got


def test_the_partner_pool_keeps_the_first_tree_of_each_function():
    # Against the whole-matrix reference it replaced (np.unique over every tree's rounded
    # values): the same trees in the same order, over several evaluation chunks, with a
    # column of zeros so that neg(s2) is -0.0 where s2 is 0.0, one function.
    lib = TokenLibrary.build(4)
    trees = sorted(enumerate_trees(lib) + condition_trees(lib), key=len)
    assert len(trees) > 3 * CHUNK
    X = np.random.default_rng(0).normal(size=(64, 4))
    X[:, 2] = 0.0
    values = BatchEvaluator(X, cache_bytes=0).evaluate(trees).values.astype(np.float64)
    values[~np.isfinite(values)] = 0.0
    _, first = np.unique(np.round(values, 6), axis=0, return_index=True)
    first.sort()
    pool, pool_values = _function_pool(trees, X)
    assert [t.prefix() for t in pool] == [trees[i].prefix() for i in first]
    assert pool_values.dtype == np.float32
    np.testing.assert_array_equal(pool_values, values[first])
    prefixes = {t.prefix() for t in pool}
    assert "s2" in prefixes and "neg s2" not in prefixes


def test_row_digests_tell_rows_apart_by_value_and_order():
    rows = np.random.default_rng(1).normal(size=(6, 512))
    rows[1] = rows[0]
    rows[2] = rows[0][::-1]  # the same words in another order
    rows[3] = rows[0]
    rows[3, 100] = np.nextafter(rows[3, 100], np.inf)  # one bit apart
    d = [bytes(r) for r in _row_digests(rows.view(np.uint64))]
    assert d[0] == d[1]
    assert len({d[0], d[2], d[3], d[4], d[5]}) == 5


def test_a_refit_on_the_same_library_starts_from_the_kept_trees():
    lib = TokenLibrary.build(3)
    rng = np.random.default_rng(0)
    X1, X2 = rng.normal(size=(256, 3)), rng.normal(size=(256, 3))
    first = NeighbourhoodSearch(lib, X1, X1[:, 0])
    again = NeighbourhoodSearch(TokenLibrary.build(3), X2, X2[:, 1])  # an equal library, other data
    assert start_trees(lib) is start_trees(TokenLibrary.build(3))
    expected = sorted(enumerate_trees(lib) + condition_trees(lib), key=len)
    assert [t.prefix() for t in start_trees(lib)] == [t.prefix() for t in expected]
    assert first.seen == again.seen == {hash(t.tokens) for t in expected}
    # The pool is the second search's own: built from its samples.
    fresh_pool, _ = _function_pool(expected, X2[again._rows])
    assert [t.prefix() for t in again._pool] == [t.prefix() for t in fresh_pool]
    # A search works through a queue of its own: the next one starts from every tree again.
    again.step(100)
    assert len(again._pending) < len(expected)
    assert [t.prefix() for t in NeighbourhoodSearch(lib, X1, X1[:, 2])._pending] == [t.prefix() for t in expected]


def _threshold_data(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(0.0, 0.5, (n, 3))
    tree = parse("smaller_than(abs(s0), 0.1) + 0.5 * s1")
    return X, evaluate_naive(tree, X), tree


def test_neighbourhood_search_finds_a_threshold():
    X, _, _ = _threshold_data()
    cost = evaluate_naive(parse("smaller_than(abs(s0), 0.1)"), X)
    ops = ("add", "sub", "mul", "abs", "neg", "sin", "exp", "n2", "smaller_than", "greater_than")
    lib = TokenLibrary.build(3, ops, (0.1, 0.5, 1.0), 0, 20)
    ns = NeighbourhoodSearch(lib, X, cost)
    best = 0.0
    for _ in range(60):
        _, r = ns.step(3000)
        best = max(best, float(r.max()) if len(r) else 0.0)
        if best > 1 - 1e-9:
            break
    assert best > 1 - 1e-6


@pytest.mark.parametrize("mode", ["flat", "hierarchical"])
def test_discovery_with_neighbourhood_recovers_the_sum(mode):
    X, cost, planted = _threshold_data()
    ds = CostDataset(X, cost, InputSpace.default(3))
    res = Discovery(ds, DiscoveryConfig(mode=mode, seed=0, max_iterations=80, budget_seconds=120))
    res.run()
    assert res.best_r > 1 - 1e-6
    np.testing.assert_allclose(evaluate_naive(res.best, X) if mode == "flat" else
                               evaluate_naive(res.best.flatten(), X), cost, atol=1e-6)


def test_without_neighbourhood_the_search_is_the_generator_alone():
    X, cost, _ = _threshold_data(500)
    search = Discovery(CostDataset(X, cost, InputSpace.default(3)), DiscoveryConfig(mode="flat", seed=0, neighbourhood=0, max_iterations=2))
    search.run()
    assert search.neighbourhood is None
