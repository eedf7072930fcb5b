"""The PPO-GP tree source: gplearn functions mean our operators, programs convert to trees
that evaluate to gplearn's predictions, and budgeted fits are reproducible."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from gplearn.fitness import _fitness_map
from gplearn.functions import _function_map, sig1
from gplearn.genetic import SymbolicRegressor

from iil_studio.discovery import CostDataset
from iil_studio.discovery.dataset import DatasetError
from iil_studio.discovery.genetic_programming import (
    GeneticProgramResult,
    fit_genetic_program,
    gp_function_set,
    program_to_tree,
)
from iil_studio.discovery.search import DiscoveryError
from iil_studio.discovery.training_signal import fit_metrics
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.evaluate import BatchEvaluator, evaluate, evaluate_naive
from iil_studio.symbolic.operators import OPERATOR_NAMES, OPERATORS, apply_reference
from iil_studio.symbolic.tree import Const, InputSpace, Op, Tree, Var

# Values where the operators' protections switch (|x| vs 0.001, exp's cap at 80), signs,
# and magnitudes that overflow when added, multiplied or squared.
EDGE = np.array(
    [0.0, 1e-4, 1e-3, 1.0001e-3, 0.5, 1.0, 2.0, 10.0, 79.9, 80.0, 81.0, 1e3, 1e154, 1e200, 1e308]
)
EDGE = np.concatenate([EDGE, -EDGE[1:]])


def operator_inputs(seed: int = 0) -> np.ndarray:
    """(N, 3) samples: every pair of edge values, nearly equal pairs, then random rows."""
    rng = np.random.default_rng(seed)
    pairs = np.array(list(itertools.product(EDGE, EDGE)))
    close = rng.normal(size=200) * 3
    near = np.stack([close, close * (1 + rng.choice([0.0, 1e-7, 1e-5, -1e-3], 200))], axis=1)
    head = np.concatenate([pairs, near])
    head = np.column_stack([head, rng.choice(EDGE, len(head))])
    rand = rng.normal(size=(500, 3)) * rng.choice([1e-3, 1.0, 50.0], size=(500, 3))
    return np.concatenate([head, rand])


def planted(fn, n: int = 2000, q: int = 3, seed: int = 0) -> CostDataset:
    X = np.random.default_rng(seed).normal(size=(n, q))
    return CostDataset(X, fn(X), InputSpace.default(q))


def test_function_set_covers_every_operator_in_order():
    fs = gp_function_set()
    assert [f.name for f in fs] == list(OPERATOR_NAMES)
    assert all(f.arity == OPERATORS[f.name].arity for f in fs)
    assert [f.name for f in gp_function_set(["sin", "add", "sin"])] == ["sin", "add"]


def test_function_set_equals_our_operators_on_edge_cases():
    X = operator_inputs()
    cols = [X[:, 0], X[:, 1], X[:, 2]]
    fs = gp_function_set()
    trees = [Tree((Op(f.name), *(Var(j) for j in range(f.arity)))) for f in fs]
    fast = BatchEvaluator(X, np.float64, cache_bytes=0).evaluate(trees).values
    for f, ours in zip(fs, fast):
        with np.errstate(all="raise"):  # the wrappers must not leak numpy warnings
            got = f(*cols[: f.arity])
        assert np.isfinite(got).all(), f.name
        # Exactly the reference semantics (including sanitising overflow to 0) ...
        np.testing.assert_array_equal(got, apply_reference(f.name, *cols[: f.arity]), err_msg=f.name)
        # ... and what the compiled evaluator computes for the one-operator tree.
        np.testing.assert_allclose(got, ours, rtol=1e-12, atol=0, err_msg=f.name)


def test_protected_cases_follow_our_semantics_not_gplearns():
    fs = {f.name: f for f in gp_function_set()}
    a = np.array([0.0, 5e-4, -5e-4, 2e-3, -4.0, 1e200, 100.0])
    b = np.array([3.0, 3.0, 3.0, 3.0, 3.0, 1e200, 3.0])
    np.testing.assert_array_equal(fs["inv"](a)[:3], 1.0)  # gplearn's own inv gives 0 here
    assert _function_map["inv"](a)[0] == 0.0
    np.testing.assert_array_equal(fs["div"](b, a)[:3], 1.0)
    np.testing.assert_array_equal(fs["log"](a)[:3], 0.0)
    assert fs["log"](a)[4] == pytest.approx(np.log(4.0))
    assert fs["sqrt"](a)[4] == 2.0
    assert fs["mul"](a, b)[5] == 0.0  # overflow is sanitised, gplearn's mul gives inf
    assert fs["exp"](a)[6] == np.exp(80.0)


def _random_programs(n: int, n_features: int = 3):
    from gplearn._program import _Program

    fs = gp_function_set()
    arities: dict[int, list] = {}
    for f in fs:
        arities.setdefault(f.arity, []).append(f)
    for i in range(n):
        yield _Program(
            function_set=fs,
            arities=arities,
            init_depth=(2, 6),
            init_method="half and half",
            n_features=n_features,
            const_range=(-1.0, 1.0),
            metric=_fitness_map["rmse"],
            p_point_replace=0.05,
            parsimony_coefficient=0.001,
            random_state=np.random.RandomState(i),
        )


def test_random_programs_convert_to_trees_with_the_same_values():
    X = np.random.default_rng(1).normal(size=(300, 3)) * 3
    programs = list(_random_programs(200))
    trees = [program_to_tree(p, 3) for p in programs]
    used = {name for t in trees for name in t.operators()}
    assert len(used) >= 25  # the conversion is exercised on (nearly) every operator
    fast = BatchEvaluator(X, np.float64, cache_bytes=0).evaluate(trees).values
    close = []
    for p, t, v in zip(programs, trees, fast):
        assert len(t) == p.length_
        gp = p.execute(X)
        np.testing.assert_array_equal(gp, evaluate_naive(t, X), err_msg=t.prefix())
        close.append(np.isclose(gp, v, rtol=1e-9, atol=1e-9))
    # libm and numpy may differ in the last bit of sin, tan, ..., which a random tree can
    # amplify (the evaluator's documented tolerance); nearly all values agree.
    assert np.mean(close) > 0.999


def test_fit_recovers_a_planted_sum_and_the_tree_matches_predict():
    ds = planted(lambda X: X[:, 0] + X[:, 1])
    # Generations, not seconds, bound it: a time budget recovers less on a loaded machine.
    res = fit_genetic_program(ds, 120.0, seed=0, max_generations=5)
    assert isinstance(res, GeneticProgramResult)
    assert res.generations >= 1 and res.seed == 0
    assert res.metrics.r > 0.99 and res.metrics.n == ds.n
    np.testing.assert_allclose(evaluate(res.tree, ds.X), res.program.execute(ds.X), rtol=0, atol=1e-6)
    assert res.tree.variables() <= {0, 1, 2}


def test_tree_of_a_fitted_regressor_matches_its_predictions():
    ds = planted(lambda X: np.sin(X[:, 0]) * X[:, 2] + 0.3, n=1000)
    model = SymbolicRegressor(population_size=300, generations=3, function_set=gp_function_set(),
                              random_state=3, n_jobs=1, metric="rmse")
    model.fit(ds.X, ds.cost)
    tree = program_to_tree(model._program, ds.q)
    np.testing.assert_allclose(evaluate(tree, ds.X), model.predict(ds.X), rtol=0, atol=1e-6)


def test_seeded_runs_are_reproducible():
    ds = planted(lambda X: np.sin(X[:, 0]) * X[:, 2] + 0.3, n=500)
    kw = dict(population_size=200, max_generations=2)
    a = fit_genetic_program(ds, 60.0, seed=7, **kw)
    b = fit_genetic_program(ds, 60.0, seed=7, **kw)
    c = fit_genetic_program(ds, 60.0, seed=8, **kw)
    assert a.stopped == b.stopped == "generations" and a.generations == b.generations == 2
    assert a.tree == b.tree and a.metrics == b.metrics
    assert c.tree != a.tree


def test_callback_sees_every_generation_and_can_stop():
    ds = planted(lambda X: np.sin(X[:, 0]) * X[:, 2] + 0.3, n=500)
    seen = []

    def cb(generation, tree, r):
        seen.append((generation, tree, r))
        return generation < 2

    res = fit_genetic_program(ds, 60.0, seed=0, population_size=100, callback=cb)
    assert res.stopped == "callback" and res.generations == 2
    assert [g for g, _, _ in seen] == [1, 2]
    assert seen[-1][1] == res.tree and isinstance(res.tree, Tree)
    # All samples are fitted here, so R on the fitted samples is R on the data set.
    assert seen[-1][2] == pytest.approx(res.metrics.r, rel=1e-9)
    assert seen[0][2] <= seen[1][2]  # the best of all generations is kept


def test_tiny_budget_runs_one_generation():
    ds = planted(lambda X: np.sin(X[:, 0]) * X[:, 2] + 0.3, n=300)
    res = fit_genetic_program(ds, 1e-6, seed=0, population_size=50, max_samples=100)
    assert res.generations == 1 and res.stopped == "budget"
    # Only 100 samples are fitted; the metrics are on all 300.
    assert res.metrics == fit_metrics(evaluate(res.tree, ds.X), ds.cost) and res.metrics.n == 300


def test_bad_inputs_are_named():
    ds = planted(lambda X: X[:, 0], n=50)
    with pytest.raises(DatasetError, match="needs a CostDataset, got ndarray"):
        fit_genetic_program(ds.X, 1.0)
    for budget in (0, -1.0, float("nan"), "3", True):
        with pytest.raises(DiscoveryError, match="budget_seconds must be a positive number"):
            fit_genetic_program(ds, budget)
    with pytest.raises(DiscoveryError, match="seed"):
        fit_genetic_program(ds, 1.0, seed=-1)
    with pytest.raises(DiscoveryError, match="population_size"):
        fit_genetic_program(ds, 1.0, population_size=0)
    with pytest.raises(DiscoveryError, match="max_generations"):
        fit_genetic_program(ds, 1.0, max_generations=0)
    with pytest.raises(DiscoveryError, match="unknown operator.*'sig'"):
        fit_genetic_program(ds, 1.0, ops=["add", "sig"])
    with pytest.raises(DiscoveryError, match="empty"):
        gp_function_set([])


def test_program_to_tree_rejects_what_it_cannot_represent():
    fs = {f.name: f for f in gp_function_set()}
    assert program_to_tree([fs["add"], 0, 0.5], 2) == Tree((Op("add"), Var(0), Const(0.5)))
    assert program_to_tree([1], 2) == Tree((Var(1),))
    # Built-ins that mean the same as ours convert; gplearn's own inv (0 near 0) does not.
    assert program_to_tree([_function_map["div"], 0, 1], 2) == Tree.from_prefix("div s0 s1")
    with pytest.raises(RewardError, match="built-in 'inv'"):
        program_to_tree([_function_map["inv"], 0], 2)
    with pytest.raises(RewardError, match="gplearn function 'sig' has no operator"):
        program_to_tree([sig1, 0], 2)
    with pytest.raises(RewardError, match="reads feature X2, but there are 2 inputs"):
        program_to_tree([fs["add"], 0, 2], 2)
    with pytest.raises(RewardError, match="incomplete tree"):
        program_to_tree([fs["add"], 0], 2)
    with pytest.raises(RewardError, match="not a gplearn node"):
        program_to_tree([fs["add"], 0, "x"], 2)
    with pytest.raises(RewardError, match="n_inputs"):
        program_to_tree([0], 0)
