"""The fast evaluators against the naive reference, sharing, caching and sanitising."""

from __future__ import annotations

import re

import numpy as np
import pytest

from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.evaluate import (
    BatchEvaluator,
    StepEvaluator,
    compile_step,
    evaluate,
    evaluate_joint,
    evaluate_naive,
    node_values_naive,
    sanitise_inputs,
)
from iil_studio.symbolic.operators import OPERATOR_NAMES, OPERATORS
from iil_studio.symbolic.tree import HierarchicalReward, Tree, random_tree

Q = 6
ARITHMETIC = [n for n in OPERATOR_NAMES if not OPERATORS[n].is_logic]


def _trees(seed: int, n: int, max_length: int = 40, n_inputs: int = Q) -> list[Tree]:
    rng = np.random.default_rng(seed)
    return [random_tree(rng, n_inputs, max_length, min_length=int(rng.integers(1, max_length + 1))) for _ in range(n)]


@pytest.fixture(scope="module")
def X() -> np.ndarray:
    return np.random.default_rng(0).standard_normal((3000, Q)) * 2.0


@pytest.fixture(scope="module")
def trees() -> list[Tree]:
    return _trees(1, 200)


@pytest.fixture(scope="module")
def naive(trees: list[Tree], X: np.ndarray) -> np.ndarray:
    return np.stack([evaluate_naive(t, X) for t in trees])


def _close(got: np.ndarray, want: np.ndarray, rtol: float, atol: float) -> np.ndarray:
    return np.abs(got.astype(np.float64) - want) <= atol + rtol * np.abs(want)


def test_float64_batch_matches_naive(trees: list[Tree], X: np.ndarray, naive: np.ndarray) -> None:
    res = BatchEvaluator(X, np.float64).evaluate(trees)
    ok = _close(res.values, naive, rtol=1e-9, atol=1e-12)
    # libm and numpy may differ in the last bit of sin/exp/...; a tree such as
    # tan(mult_by_10(n2(... exp(...)))) amplifies that bit past any tolerance, by how much
    # depending on the CPU's math library. Such a value is not determined to 1e-9 by the
    # tree at all: the reference itself moves past the tolerance when the inputs move one
    # ulp. Compare only the determined values, of which a comparison flipped by a last-bit
    # difference may still spoil a few per million; and keep them the great majority.
    moved = np.stack([evaluate_naive(t, np.nextafter(X, np.inf)) for t in trees])
    determined = _close(moved, naive, rtol=1e-9, atol=1e-12)
    assert determined.mean() >= 0.99
    assert ok[determined].mean() >= 1 - 1e-5, f"worst tree {np.argmin((ok | ~determined).mean(axis=1))}, share {ok[determined].mean()}"
    assert np.all(np.isfinite(res.values))


def test_float32_batch_matches_naive_within_tolerance(trees: list[Tree], X: np.ndarray, naive: np.ndarray) -> None:
    res = BatchEvaluator(X, np.float32).evaluate(trees)
    assert res.values.dtype == np.float32
    ok = _close(res.values, naive, rtol=1e-3, atol=1e-3)
    # The disagreements are float32's own: a node beyond 3.4e38 (n2(exp(100)) is 3e69 in
    # float64) is sanitised to 0, and tan of a few thousand amplifies the argument's
    # rounding. On this data they cost about 1% of the values, concentrated in a few trees.
    assert ok.mean() >= 0.98, ok.mean()
    assert np.mean(ok.all(axis=1)) >= 0.9


def test_float32_arithmetic_only_trees_agree_closely(X: np.ndarray) -> None:
    rng = np.random.default_rng(5)
    ops = [n for n in ARITHMETIC if n not in ("tan", "div", "inv", "mult_by_10", "n2", "binom", "exp", "mul")]
    trees = [random_tree(rng, Q, 20, operators=ops, min_length=10) for _ in range(100)]
    want = np.stack([evaluate_naive(t, X) for t in trees])
    got = BatchEvaluator(X, np.float32).evaluate(trees).values
    assert _close(got, want, rtol=1e-4, atol=1e-5).mean() >= 0.999


def test_float32_elementary_functions_within_a_few_ulp() -> None:
    x = np.concatenate(
        [np.linspace(-30, 30, 20001), np.random.default_rng(2).uniform(-1e4, 1e4, 20000), [0.0, 1e-30, -1e-30]]
    ).astype(np.float32)
    X = x[:, None].astype(np.float64)
    ev = BatchEvaluator(X, np.float32)
    for name in ("sin", "cos", "tan", "exp", "tanh", "log", "sqrt"):
        tree = Tree.from_prefix(f"{name} s0")
        got = ev.evaluate([tree]).values[0].astype(np.float64)
        want = evaluate_naive(tree, X)
        ulp = np.spacing(np.abs(want).astype(np.float32)).astype(np.float64)
        err = np.abs(got - want) / np.maximum(ulp, np.finfo(np.float32).tiny)
        assert err.max() <= 4.0, (name, err.max(), x[np.argmax(err)])


def test_duplicates_in_a_batch_equal_individual_evaluation(trees: list[Tree], X: np.ndarray) -> None:
    batch = trees[:20] + trees[:20] + [trees[3]] * 5
    ev = BatchEvaluator(X, np.float32, cache_bytes=0)
    res = ev.evaluate(batch)
    alone = np.stack([BatchEvaluator(X, np.float32).evaluate([t]).values[0] for t in batch])
    np.testing.assert_array_equal(res.values, alone)
    distinct = ev.evaluate(trees[:20])
    # A repeated tree costs nothing more: the same nodes are computed.
    assert res.unique_nodes == distinct.unique_nodes
    assert res.node_evaluations == sum(len(t) for t in batch) * X.shape[0]


def test_shared_subtrees_are_computed_once(X: np.ndarray) -> None:
    a = Tree.from_prefix("add sin s0 exp s1")
    b = Tree.from_prefix("mul sin s0 exp s1")
    c = Tree.from_prefix("sub exp s1 sin s0")
    res = BatchEvaluator(X, np.float64).evaluate([a, b, c])
    assert res.unique_nodes == 5  # sin s0, exp s1, add, mul, sub
    for t, row in zip([a, b, c], res.values, strict=True):
        np.testing.assert_allclose(row, evaluate_naive(t, X), rtol=1e-13)


def test_constant_subtrees_are_folded(X: np.ndarray) -> None:
    tree = Tree.from_prefix("add s0 mul exp 0.5 sin 10.0")
    res = BatchEvaluator(X, np.float64).evaluate([tree, Tree.from_prefix("exp 1.0")])
    assert res.unique_nodes == 1  # only the add reads an input
    np.testing.assert_allclose(res.values[0], X[:, 0] + np.exp(0.5) * np.sin(10.0), rtol=1e-14)
    np.testing.assert_allclose(res.values[1], np.e, rtol=1e-15)


def test_cache_returns_the_same_values_and_stays_bounded(trees: list[Tree], X: np.ndarray) -> None:
    row_bytes = X.shape[0] * 4
    ev = BatchEvaluator(X, np.float32, cache_bytes=50 * row_bytes)
    first = ev.evaluate(trees[:30])
    second = ev.evaluate(trees[:30])
    assert first.cache_hits == 0 and second.cache_hits == 30
    np.testing.assert_array_equal(first.values, second.values)
    np.testing.assert_array_equal(first.nonfinite, second.nonfinite)
    ev.evaluate(trees[30:120])
    assert ev.cache_len <= 50
    again = ev.evaluate(trees[:30])
    again.values[:] = 123.0  # the caller owns its values; the cache keeps its own copy
    np.testing.assert_array_equal(ev.evaluate(trees[:30]).values, first.values)


def test_threads_and_chunks_do_not_change_values(trees: list[Tree]) -> None:
    X = np.random.default_rng(3).standard_normal((1001, Q))  # not a multiple of any chunk
    ref = BatchEvaluator(X, np.float32, threads=1, cache_bytes=0).evaluate(trees[:50]).values
    for threads, chunk in [(2, None), (2, 16), (3, 64), (1, 2048)]:
        got = BatchEvaluator(X, np.float32, threads=threads, chunk=chunk, cache_bytes=0).evaluate(trees[:50]).values
        np.testing.assert_array_equal(got, ref)


def test_small_and_empty_sample_sets(trees: list[Tree]) -> None:
    X1 = np.random.default_rng(4).standard_normal((1, Q))
    got = BatchEvaluator(X1, np.float64).evaluate(trees[:20]).values
    want = np.stack([evaluate_naive(t, X1) for t in trees[:20]])
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    empty = BatchEvaluator(np.zeros((0, Q)), np.float32).evaluate(trees[:5])
    assert empty.values.shape == (5, 0)


def test_node_values_are_in_pre_order(X: np.ndarray) -> None:
    tree = Tree.from_prefix("if_then_else add s0 1.0 neg s1 greater_than s2 0.0")
    # pre-order: 0 ite, 1 add, 2 s0, 3 1.0, 4 neg, 5 s1, 6 greater_than, 7 s2, 8 0.0
    s0, s1, s2 = X[:, 0], X[:, 1], X[:, 2]
    want = np.stack(
        [
            np.where(s2 > 0, s0 + 1.0, -s1),
            s0 + 1.0,
            s0,
            np.ones_like(s0),
            -s1,
            s1,
            (s2 > 0).astype(float),
            s2,
            np.zeros_like(s0),
        ]
    )
    for dtype, rtol in ((np.float64, 1e-15), (np.float32, 1e-6)):
        got = BatchEvaluator(X, dtype).node_values(tree)
        assert got.shape == (len(tree), X.shape[0])
        np.testing.assert_allclose(got, want, rtol=rtol, atol=1e-6)
    np.testing.assert_allclose(node_values_naive(tree, X), want, rtol=1e-15)
    sub = BatchEvaluator(X, np.float64).node_values(tree, [4, 0, 4])
    np.testing.assert_allclose(sub, want[[4, 0, 4]], rtol=1e-15)
    assert tree.paths[4] == (1,) and tree.paths[7] == (2, 0)


def test_node_values_match_naive_on_random_trees(trees: list[Tree], X: np.ndarray) -> None:
    ev = BatchEvaluator(X, np.float64)
    for t in trees[:40]:
        got = ev.node_values(t)
        want = node_values_naive(t, X)
        assert _close(got, want, 1e-9, 1e-12).mean() >= 1 - 1e-4


def test_hierarchical_flattening_equals_joint_evaluation(X: np.ndarray) -> None:
    rng = np.random.default_rng(7)
    for _ in range(20):
        lo = tuple(random_tree(rng, Q, 14, operators=ARITHMETIC, min_length=3) for _ in range(3))
        hi = random_tree(rng, Q, 39, n_refs=3, min_length=10)
        h = HierarchicalReward(hi, lo)
        joint = evaluate_joint(h, X)
        np.testing.assert_array_equal(joint, evaluate_naive(h.flatten(), X))
        np.testing.assert_array_equal(evaluate_naive(h, X), joint)
        np.testing.assert_allclose(evaluate(h, X), joint, rtol=1e-9, atol=1e-12)
        fast = BatchEvaluator(X, np.float64).evaluate([h, h.flatten()]).values
        np.testing.assert_array_equal(fast[0], fast[1])
    lo_values = [evaluate_naive(t, X) for t in h.lo]
    np.testing.assert_array_equal(evaluate_naive(h.hi, X, refs=lo_values), joint)


def test_joint_evaluation_checks_unused_lo_trees() -> None:
    # As documented: stricter than evaluate_naive of the flattened reward.
    h = HierarchicalReward(Tree.from_prefix("add x1 s0"), (Tree.from_prefix("n2 s1"), Tree.from_prefix("sin s5")))
    X = np.array([[1.0, 2.0], [3.0, 4.0]])
    np.testing.assert_array_equal(evaluate_naive(h, X), [5.0, 19.0])
    with pytest.raises(RewardError, match="reads input s5"):
        evaluate_joint(h, X)


def test_naive_refs_must_be_one_value_per_sample() -> None:
    X = np.arange(6.0).reshape(3, 2)
    hi = Tree.from_prefix("add x1 s0")
    lo = np.array([10.0, 20.0, 30.0])
    # Each of these once broadcast: wrong numbers, an (N, N) result or numpy's ValueError.
    for bad, shape in ((lo[:1], (1,)), (lo[:, None], (3, 1)), (lo[:2], (2,)), (np.float64(1.0), ())):
        problem = f"refs[0] (the values of x1) must have shape (3,), got {shape}"
        with pytest.raises(RewardError, match=re.escape(problem)):
            evaluate_naive(hi, X, refs=[bad])
    with pytest.raises(RewardError, match=re.escape("refs[1] (the values of x2) must be numeric")):
        evaluate_naive(Tree.from_prefix("x2"), X, refs=[lo, ["a", "b", "c"]])
    # Sanitised like inputs, also where the root itself is the reference.
    wild = np.array([np.nan, 1.0, np.inf])
    np.testing.assert_array_equal(evaluate_naive(Tree.from_prefix("x1"), X, refs=[wild]), [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(evaluate_naive(hi, X, refs=[list(lo)]), [10.0, 22.0, 34.0])


def test_non_finite_values_never_escape_and_are_counted() -> None:
    X = np.array([[1e30, 2.0], [np.nan, 1.0], [np.inf, -np.inf], [3.0, 4.0]])
    tree = Tree.from_prefix("add n2 n2 n2 n2 mult_by_10 s0 s1")
    naive = evaluate_naive(tree, X)
    assert np.all(np.isfinite(naive))
    np.testing.assert_allclose(naive, [2.0, 1.0, 0.0, 30.0**16 + 4.0])
    for dtype in (np.float64, np.float32):
        res = BatchEvaluator(X, dtype).evaluate([tree])
        assert np.all(np.isfinite(res.values))
        # Row 0 overflows (1e31**16, or 1e62 beyond float32) and is sanitised once; rows
        # 1-2 have non-finite inputs (three of them), sanitised at the leaves.
        np.testing.assert_allclose(res.values[0], [2.0, 1.0, 0.0, 30.0**16 + 4.0], rtol=1e-6)
        assert res.nonfinite[0] == 4
    step = StepEvaluator(tree)
    vals = [step(x) for x in X]
    assert np.all(np.isfinite(vals)) and vals[0] == 2.0
    assert step.nonfinite == 0
    step(X[1])
    assert step.nonfinite == 1
    np.testing.assert_array_equal(sanitise_inputs(X)[1:3], [[0.0, 1.0], [0.0, 0.0]])


def test_float32_overflow_of_inputs_and_constants_is_sanitised() -> None:
    X = np.array([[1e300, 1.0]])
    tree = Tree.from_prefix("add s0 mul 1e39 s1")
    res = BatchEvaluator(X, np.float32).evaluate([tree])
    assert res.values[0, 0] == 0.0
    assert res.nonfinite[0] == 2  # the input and the constant leaf
    assert BatchEvaluator(X, np.float64).evaluate([tree]).nonfinite[0] == 0


def test_float32_trigonometry_of_huge_arguments_stays_bounded() -> None:
    # Beyond |x| ~ 1e9 float32's sine is meaningless, but it must stay a sine: the reduction
    # once left 1e15 at x = 1e20, and sin/cos came out as -1e16, inf or NaN, uncounted.
    X = np.array([[1e9], [1e17], [-1e20], [1e30], [3e38], [40.0], [60.0], [100.0]])
    trees = [Tree.from_prefix(p) for p in ("sin s0", "cos s0", "tan s0", "sin exp s0", "cos exp s0")]
    res = BatchEvaluator(X, np.float32).evaluate(trees)
    assert np.isfinite(res.values).all()
    assert np.abs(res.values[[0, 1, 3, 4]]).max() <= 1.0
    assert res.nonfinite[[0, 1, 3, 4]].sum() == 0


def test_nonfinite_counts_match_between_repeats(trees: list[Tree]) -> None:
    X = np.random.default_rng(8).standard_normal((500, Q)) * 1e3
    X[::7, 2] = np.nan
    ev = BatchEvaluator(X, np.float64, cache_bytes=0)
    together = ev.evaluate(trees[:60] + trees[:10])
    for i, t in enumerate(trees[:60]):
        assert ev.evaluate([t]).nonfinite[0] == together.nonfinite[i]
    np.testing.assert_array_equal(together.nonfinite[60:], together.nonfinite[:10])
    assert together.nonfinite.sum() > 0


def test_step_evaluator_equals_batch(trees: list[Tree], X: np.ndarray) -> None:
    sub = X[:50]
    ev = BatchEvaluator(sub, np.float64)
    for t in trees[:60]:
        step = compile_step(t)
        got = np.array([step(x) for x in sub])
        assert _close(got, ev.evaluate([t]).values[0], 1e-9, 1e-12).all()
        nodes = step.node_values(sub[0])
        assert nodes.shape == (len(t),) and nodes[0] == got[0]
        np.testing.assert_array_equal(step.last_values, nodes)
        assert not step.last_values.flags.writeable
        assert _close(nodes, ev.node_values(t)[:, 0], 1e-9, 1e-12).all()


def test_step_accepts_float32_and_lists() -> None:
    step = StepEvaluator(Tree.from_prefix("add s0 mul s1 10.0"))
    assert step([1.0, 2.0]) == 21.0
    assert step(np.array([1.0, 2.0], dtype=np.float32)) == 21.0
    assert step(np.array([1.0, 2.0, 99.0])) == 21.0
    assert step(np.array([[1.0, 2.0]])) == 21.0  # one row


def test_step_refuses_a_batch() -> None:
    # Flattened, a batch gave row 0's reward, or for X.T a mix of rows.
    step = StepEvaluator(Tree.from_prefix("add s0 mul s1 2.0"))
    X = np.array([[0.0, 1.0], [2.0, 3.0], [4.0, 5.0]])
    for x in (X, X.T, [[0.0, 1.0], [2.0, 3.0]], X[None]):
        problem = f"a sample is one row (q,) or (1, q) of inputs, got shape {np.shape(x)}"
        with pytest.raises(RewardError, match=re.escape(problem)):
            step(x)
        with pytest.raises(RewardError, match="got shape"):
            step.node_values(x)


def test_errors_name_the_problem() -> None:
    X = np.zeros((4, 2))
    with pytest.raises(RewardError, match="s5"):
        BatchEvaluator(X).evaluate([Tree.from_prefix("add s0 s5")])
    with pytest.raises(RewardError, match="x1"):
        BatchEvaluator(X).evaluate([Tree.from_prefix("add s0 x1")])
    with pytest.raises(RewardError, match="x1"):
        StepEvaluator(Tree.from_prefix("neg x1"))
    with pytest.raises(RewardError, match="2-D"):
        evaluate_naive(Tree.from_prefix("s0"), np.zeros(3))
    with pytest.raises(RewardError, match="s5"):
        evaluate_naive(Tree.from_prefix("s5"), X)
    with pytest.raises(RewardError, match="s1"):
        StepEvaluator(Tree.from_prefix("s1"))(np.zeros(1))
    with pytest.raises(RewardError, match="dtype"):
        BatchEvaluator(X, np.float16)
    # Refused when built: they once failed inside evaluate() with numpy's or dict's errors.
    for kwargs, problem in (
        ({"chunk": -16}, "chunk must be an integer >= 1, got -16"),
        ({"chunk": 0}, "chunk must be an integer >= 1, got 0"),
        ({"chunk": 2.5}, "chunk must be an integer >= 1, got 2.5"),
        ({"cache_bytes": -1}, "cache_bytes must be an integer >= 0, got -1"),
        ({"cache_bytes": None}, "cache_bytes must be an integer >= 0, got None"),
    ):
        with pytest.raises(RewardError, match=re.escape(problem)):
            BatchEvaluator(X, **kwargs)
    with pytest.raises(RewardError, match="out of range"):
        BatchEvaluator(X).node_values(Tree.from_prefix("s0"), [1])


def test_leaf_trees_and_convenience(X: np.ndarray) -> None:
    res = BatchEvaluator(X, np.float64).evaluate([Tree.from_prefix("s2"), Tree.from_prefix("0.5")])
    np.testing.assert_array_equal(res.values[0], X[:, 2])
    np.testing.assert_array_equal(res.values[1], 0.5)
    assert res.unique_nodes == 0
    tree = Tree.from_prefix("sin mul s0 s1")
    np.testing.assert_allclose(evaluate(tree, X), np.sin(X[:, 0] * X[:, 1]), rtol=1e-15)
    assert evaluate(tree, X, np.float32).dtype == np.float32
