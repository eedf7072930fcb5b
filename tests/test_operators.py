"""Every operator against an independent numpy expression, on edge cases, in every
evaluator: the reference (operators.apply_reference and the naive evaluator), the batch
kernel in float64 and float32, and the per-step kernel."""

from __future__ import annotations

import math

import numpy as np
import pytest

from iil_studio.symbolic.evaluate import BatchEvaluator, StepEvaluator, evaluate_naive
from iil_studio.symbolic.operators import OPERATOR_NAMES, OPERATORS, SANITISE_VALUE, apply_reference
from iil_studio.symbolic.tree import Op, Tree, Var

E = math.e
# Values that probe the protected thresholds (|x| <= 0.001), zero of both signs, the
# truth rule (x > 0) and large magnitudes.
EDGE = np.array(
    [
        0.0,
        -0.0,
        0.001,
        -0.001,
        0.0011,
        -0.0011,
        0.0009,
        -0.0009,
        1.0,
        -1.0,
        0.5,
        2.5,
        -4.0,
        E,
        -E,
        3.0,
        -7.25,
        100.0,
        -100.0,
        1e10,
        -1e10,
    ]
)


def _expected(name: str, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Independent statement of each operator, written from the documented rules (not by
    calling operators.py), sanitised like the evaluators."""
    with np.errstate(all="ignore"):
        one = np.ones_like(a)
        safe_b = np.abs(b) > 1e-3
        safe_a = np.abs(a) > 1e-3
        out = {
            "add": a + b,
            "sub": a - b,
            "mul": a * b,
            "div": np.where(safe_b, a / np.where(safe_b, b, 1.0), one),
            "cos": np.cos(a),
            "sin": np.sin(a),
            "tan": np.tan(a),
            "exp": np.where(a > 80.0, math.exp(80.0), np.exp(np.clip(a, None, 80.0))),
            "log": np.where(safe_a, np.log(np.where(safe_a, np.abs(a), 1.0)), 0.0),
            "sqrt": np.sqrt(np.abs(a)),
            "n2": a**2,
            "neg": -a,
            "abs": np.abs(a),
            "tanh": np.tanh(a),
            "inv": np.where(safe_a, 1.0 / np.where(safe_a, a, 1.0), one),
            "min": np.where(a <= b, a, b),
            "max": np.where(a >= b, a, b),
            "dist": np.abs(a - b),
            "div_by_10": a / 10.0,
            "mult_by_10": a * 10.0,
            "binom": (a * a - a) / 2.0,
            "is_negative": (a < 0).astype(float),
            "is_positive": (a > 0).astype(float),
            "greater_than": (a > b).astype(float),
            "smaller_than": (a < b).astype(float),
            "equal_to": (np.abs(a - b) <= 1e-6 + 1e-5 * np.abs(b)).astype(float),
            "or": np.logical_or(a > 0, b > 0).astype(float),
            "and": np.logical_and(a > 0, b > 0).astype(float),
            "if_then_else": np.where(c > 0, a, b),
        }[name]
    return np.where(np.isfinite(out), out, SANITISE_VALUE)


def _grid(arity: int) -> np.ndarray:
    """All combinations of the edge values over ``arity`` arguments, as samples (N, 3)."""
    cols = np.meshgrid(*([EDGE] * arity), indexing="ij")
    X = np.zeros((cols[0].size, 3))
    for j, col in enumerate(cols):
        X[:, j] = col.ravel()
    return X


def _op_tree(name: str) -> Tree:
    return Tree((Op(name), *[Var(j) for j in range(OPERATORS[name].arity)]))


def test_there_are_29_operators() -> None:
    assert len(OPERATOR_NAMES) == 29


@pytest.mark.parametrize("name", OPERATOR_NAMES)
def test_reference_matches_independent_expression(name: str) -> None:
    X = _grid(OPERATORS[name].arity)
    args = [X[:, j] for j in range(OPERATORS[name].arity)]
    got = apply_reference(name, *args)
    want = _expected(name, X[:, 0], X[:, 1], X[:, 2])
    np.testing.assert_allclose(got, want, rtol=1e-15, atol=0)


@pytest.fixture(scope="module")
def engines() -> dict:
    """Evaluators of single-operator trees on the edge grid, each returning float64."""

    def naive(tree: Tree, X: np.ndarray) -> np.ndarray:
        return evaluate_naive(tree, X)

    def batch(dtype):
        def run(tree: Tree, X: np.ndarray) -> np.ndarray:
            return BatchEvaluator(X, dtype, cache_bytes=0).evaluate([tree]).values[0].astype(np.float64)

        return run

    def step(tree: Tree, X: np.ndarray) -> np.ndarray:
        s = StepEvaluator(tree)
        return np.array([s(x) for x in X])

    return {"naive": naive, "batch64": batch(np.float64), "step": step, "batch32": batch(np.float32)}


@pytest.mark.parametrize("engine", ["naive", "batch64", "step", "batch32"])
@pytest.mark.parametrize("name", OPERATOR_NAMES)
def test_every_engine_matches_on_edge_cases(engines: dict, engine: str, name: str) -> None:
    X = _grid(OPERATORS[name].arity)
    if engine == "batch32":
        # The float32 kernel sees float32 inputs; compare with the rule on those inputs.
        X = X.astype(np.float32).astype(np.float64)
    got = engines[engine](_op_tree(name), X)
    want = _expected(name, X[:, 0], X[:, 1], X[:, 2])
    assert np.all(np.isfinite(got))
    if engine == "batch32":
        # tan and mul of 1e10 magnitudes: float32 keeps ~7 digits; sin/cos of 1e10 carry
        # the error of the argument's own rounding, which is already out of float32.
        keep = np.abs(X).max(axis=1) < 1e9 if name in ("sin", "cos", "tan") else np.ones(len(X), bool)
        np.testing.assert_allclose(got[keep], want[keep], rtol=3e-6, atol=1e-30)
    else:
        np.testing.assert_allclose(got, want, rtol=1e-14, atol=0)


def _run_all(tree: Tree, X: np.ndarray) -> list[np.ndarray]:
    return [
        evaluate_naive(tree, X),
        BatchEvaluator(X, np.float64).evaluate([tree]).values[0],
        np.array([StepEvaluator(tree)(x) for x in X]),
        BatchEvaluator(X, np.float32).evaluate([tree]).values[0].astype(np.float64),
    ]


def _one(prefix: str, *row: float) -> list[float]:
    X = np.array([row], dtype=np.float64)
    return [float(v[0]) for v in _run_all(Tree.from_prefix(prefix), X)]


@pytest.mark.parametrize(
    ("prefix", "row", "want"),
    [
        ("div s0 s1", (1.0, 0.0), 1.0),
        ("div s0 s1", (3.0, 0.001), 1.0),
        ("div s0 s1", (3.0, -0.001), 1.0),
        ("div s0 s1", (1.1, 0.0011), 1000.0),
        ("div s0 s1", (1.1, -0.0011), -1000.0),
        ("inv s0", (0.0,), 1.0),
        ("inv s0", (-0.0005,), 1.0),
        ("inv s0", (0.004,), 250.0),
        ("log s0", (0.0,), 0.0),
        ("log s0", (-E,), 1.0),
        ("log s0", (0.001,), 0.0),
        ("sqrt s0", (-4.0,), 2.0),
        ("exp s0", (100.0,), math.exp(80.0)),
        ("exp s0", (80.0,), math.exp(80.0)),
        ("binom s0", (4.0,), 6.0),
        ("binom s0", (0.5,), -0.125),
        ("if_then_else s0 s1 s2", (5.0, 7.0, 1.0), 5.0),
        ("if_then_else s0 s1 s2", (5.0, 7.0, 0.0), 7.0),
        ("if_then_else s0 s1 s2", (5.0, 7.0, -1.0), 7.0),
        ("equal_to s0 s1", (1.0, 1.0 + 5e-6), 1.0),
        ("equal_to s0 s1", (1.0, 1.0 + 5e-5), 0.0),
        ("equal_to s0 s1", (0.0, 9e-7), 1.0),
        ("equal_to s0 s1", (0.0, 2e-6), 0.0),
        ("and s0 s1", (0.5, 2.0), 1.0),
        ("and s0 s1", (0.5, 0.0), 0.0),
        ("or s0 s1", (0.0, -1.0), 0.0),
        ("or s0 s1", (0.0, 3.0), 1.0),
        ("is_positive s0", (0.0,), 0.0),
        ("is_negative s0", (-0.0,), 0.0),
    ],
)
def test_protected_and_logic_edge_cases(prefix: str, row: tuple[float, ...], want: float) -> None:
    *float64_engines, float32 = _one(prefix, *row)
    for got in float64_engines:
        assert got == pytest.approx(want, rel=1e-12)
    # The float32 kernel sees the float32 nearest to each input (float32(0.001) is a
    # little above 0.001, so it is no longer protected): the rule is applied to that.
    tree = Tree.from_prefix(prefix)
    name = tree.tokens[0].name
    x32 = np.array(row, dtype=np.float32).astype(np.float64)
    args = [x32[j : j + 1] for j in range(3)] if len(row) == 3 else [x32[0:1], x32[-1:], x32[-1:]]
    assert float32 == pytest.approx(float(_expected(name, *args)[0]), rel=1e-6)


@pytest.mark.parametrize("name", [n for n in OPERATOR_NAMES if OPERATORS[n].is_logic])
def test_logic_operators_return_exactly_zero_or_one(name: str) -> None:
    if name == "if_then_else":
        X = _grid(3)
        X[:, :2] = (X[:, :2] > 0).astype(float)  # 0/1 arms give 0/1
    else:
        X = _grid(OPERATORS[name].arity)
    for got in _run_all(_op_tree(name), X):
        assert set(np.unique(got)) <= {0.0, 1.0}


def test_n2_overflow_is_sanitised_to_zero() -> None:
    X = np.array([[1e200], [3.0]])
    tree = Tree.from_prefix("n2 s0")
    for got in _run_all(tree, X):
        assert got[0] == 0.0 and got[1] == pytest.approx(9.0)
    res = BatchEvaluator(X, np.float64).evaluate([tree])
    assert res.nonfinite[0] == 1
