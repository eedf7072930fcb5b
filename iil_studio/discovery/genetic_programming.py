"""The PPO-GP baseline's tree source: a symbolic reward fitted by genetic programming.

The paper's PPO-GP baseline learns its symbolic reward by genetic programming; gplearn's
:class:`~gplearn.genetic.SymbolicRegressor` stands for it here. Its programs are built
from our own operators (:func:`gp_function_set`), so a fitted program converts to a
:class:`~iil_studio.symbolic.tree.Tree` (:func:`program_to_tree`) that our evaluator
computes to the same values gplearn predicts, and the baseline's tree can be shown,
edited and executed like any discovered one. :func:`fit_genetic_program` runs gplearn
under a wall-clock budget, like :func:`~iil_studio.discovery.search.discover`.

gplearn's own ``inv`` is ``0`` where ``|a| <= 0.001`` (ours is ``1``) and none of its
functions sanitises an overflow (ours replace every non-finite value by 0), which is why
the function set wraps our operators instead of using gplearn's built-in names.
"""

from __future__ import annotations

import numbers
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from iil_studio.discovery.dataset import CostDataset, DatasetError
from iil_studio.discovery.search import DiscoveryError
from iil_studio.discovery.training_signal import FitMetrics, cost_scale, fit_metrics, training_signal
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.operators import OPERATOR_NAMES, OPERATORS, SANITISE_VALUE, Operator
from iil_studio.symbolic.tree import Const, Op, Token, Tree, Var

__all__ = [
    "GeneticProgramResult",
    "fit_genetic_program",
    "gp_function_set",
    "program_to_tree",
]

#: Operators whose value is finite whenever their arguments are. Every node's arguments
#: are finite (the data set's inputs and the constants are, and every other node is
#: sanitised or in this set), so these skip the sanitising check, which runs on every
#: node of every program in every generation.
_CLOSED: frozenset[str] = frozenset(
    {
        "cos", "sin", "tan", "exp", "log", "sqrt", "neg", "abs", "tanh", "inv", "min", "max",
        "div_by_10", "is_negative", "is_positive", "greater_than", "smaller_than", "equal_to",
        "or", "and", "if_then_else",
    }
)

#: gplearn's built-in functions whose values equal our operators of the same name on
#: finite arguments (add/sub/mul/div differ from ours only where they overflow, which
#: our evaluator sanitises to 0). gplearn's ``inv`` is 0 near 0 where ours is 1.
_SAME_AS_BUILTIN: frozenset[str] = frozenset(
    {"add", "sub", "mul", "div", "sqrt", "log", "abs", "neg", "max", "min", "sin", "cos", "tan"}
)

StopReason = Literal["budget", "generations", "callback", "found"]


def _resolve_ops(ops: Sequence[str] | None) -> tuple[str, ...]:
    if ops is None:
        return OPERATOR_NAMES
    if isinstance(ops, str):
        # A lone string would otherwise be read as a sequence of one-letter names.
        ops = (ops,)
    names = tuple(dict.fromkeys(ops))
    unknown = [o for o in names if o not in OPERATORS]
    if unknown:
        raise DiscoveryError(f"unknown operator(s) {', '.join(map(repr, unknown))}; known: {', '.join(OPERATOR_NAMES)}")
    if not names:
        raise DiscoveryError("the operator library is empty")
    return names


def _gp_callable(op: Operator) -> Callable[..., np.ndarray]:
    fn = op.reference
    sanitise = op.name not in _CLOSED

    def finish(out: np.ndarray) -> np.ndarray:
        # A finite sum means every value is finite (a NaN or an infinity makes the sum
        # non-finite), and summing is several times cheaper than masking every value.
        if sanitise and not np.isfinite(out.sum()):
            return np.where(np.isfinite(out), out, SANITISE_VALUE)
        return out

    # gplearn checks the arity against the signature, so each arity names its arguments.
    if op.arity == 1:

        def f1(a):
            with np.errstate(all="ignore"):
                return finish(fn(a))

        return f1
    if op.arity == 2:

        def f2(a, b):
            with np.errstate(all="ignore"):
                return finish(fn(a, b))

        return f2

    def f3(a, b, c):
        with np.errstate(all="ignore"):
            return finish(fn(a, b, c))

    return f3


def gp_function_set(ops: Sequence[str] | None = None) -> list[Any]:
    """gplearn functions with exactly the semantics of our operators.

    Each function wraps the operator's reference implementation
    (:attr:`~iil_studio.symbolic.operators.Operator.reference`) and replaces non-finite
    values by :data:`~iil_studio.symbolic.operators.SANITISE_VALUE`, as the evaluator
    does, so a program made of them computes what :func:`program_to_tree` of it
    computes under :func:`~iil_studio.symbolic.evaluate.evaluate`. All 29 operators have
    arity 1 to 3 and are covered. The functions are not wrapped for pickling
    (``wrap=False``): fitting runs in one process.

    :param ops: operator names (default: all of
        :data:`~iil_studio.symbolic.operators.OPERATOR_NAMES`); repeats are dropped.
    :return: one gplearn ``_Function`` per operator, named as the operator, in order.
    :raises DiscoveryError: for an unknown operator name or an empty list.
    """
    from gplearn.functions import make_function

    return [
        make_function(function=_gp_callable(OPERATORS[name]), name=name, arity=OPERATORS[name].arity, wrap=False)
        for name in _resolve_ops(ops)
    ]


def _function_token(node: Any, position: int) -> Op:
    from gplearn.functions import _function_map

    name, arity = node.name, node.arity
    if _function_map.get(name) is node and name not in _SAME_AS_BUILTIN:
        raise RewardError(
            f"program node {position} is gplearn's built-in {name!r}, whose meaning differs from the operator "
            f"of that name; fit with gp_function_set()"
        )
    if name not in OPERATORS:
        raise RewardError(
            f"program node {position}: gplearn function {name!r} has no operator in the reward language; "
            f"known operators: {', '.join(OPERATOR_NAMES)}"
        )
    if arity != OPERATORS[name].arity:
        raise RewardError(
            f"program node {position}: gplearn function {name!r} takes {arity} argument(s), "
            f"the operator takes {OPERATORS[name].arity}"
        )
    return Op(name)


def program_to_tree(program: Any, n_inputs: int) -> Tree:
    """Convert a gplearn program into a reward tree.

    gplearn stores a program in pre-order, as our trees are: function objects (with
    ``.name`` and ``.arity``), int feature indices (input ``X{j}`` becomes ``s{j}``) and
    float constants.

    :param program: a gplearn ``_Program`` (e.g. ``SymbolicRegressor()._program``) or its
        ``.program`` list.
    :param n_inputs: number of inputs of the data the program was fitted on; a feature
        index beyond it is an error.
    :return: the tree, which evaluates to the values of ``program.execute(X)`` when the
        program was built from :func:`gp_function_set`.
    :raises RewardError: for a function that is no operator of ours (or gplearn's
        built-in ``inv``, which means something else), a feature out of range, or an
        incomplete program.
    """
    if isinstance(n_inputs, bool) or not isinstance(n_inputs, numbers.Integral) or n_inputs < 1:
        raise RewardError(f"n_inputs must be a positive integer, got {n_inputs!r}")
    nodes = getattr(program, "program", program)
    if nodes is None or isinstance(nodes, (str, bytes)) or not isinstance(nodes, Sequence):
        raise RewardError(f"expected a gplearn program or its list of nodes, got {type(program).__name__}")
    tokens: list[Token] = []
    for i, node in enumerate(nodes):
        if hasattr(node, "name") and hasattr(node, "arity"):
            tokens.append(_function_token(node, i))
        elif isinstance(node, bool):
            raise RewardError(f"program node {i} is a bool ({node!r}), neither a feature nor a constant")
        elif isinstance(node, numbers.Integral):
            if not 0 <= node < n_inputs:
                raise RewardError(f"program node {i} reads feature X{node}, but there are {n_inputs} inputs")
            tokens.append(Var(int(node)))
        elif isinstance(node, numbers.Real):
            tokens.append(Const(float(node)))
        else:
            raise RewardError(f"program node {i} is a {type(node).__name__} ({node!r}), not a gplearn node")
    return Tree(tuple(tokens))


@dataclass(frozen=True)
class GeneticProgramResult:
    """What :func:`fit_genetic_program` returns.

    :param tree: the best tree found (lowest RMSE on the fitted samples over all generations).
    :param metrics: fit figures of ``tree`` on the whole data set.
    :param generations: generations run.
    :param elapsed: seconds spent, setup included.
    :param seed: the seed of the run.
    :param stopped: why it stopped: ``"budget"``, ``"generations"`` (``max_generations``
        reached), ``"callback"`` or ``"found"`` (an exact fit, RMSE 0).
    :param program: the gplearn ``_Program`` that ``tree`` was converted from.
    """

    tree: Tree
    metrics: FitMetrics
    generations: int
    elapsed: float
    seed: int
    stopped: StopReason
    program: Any = field(repr=False, compare=False)


def _check_count(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise DiscoveryError(f"{name} must be a positive integer, got {value!r}")


def fit_genetic_program(
    dataset: CostDataset,
    budget_seconds: float,
    seed: int = 0,
    *,
    population_size: int = 1000,
    max_samples: int = 10_000,
    ops: Sequence[str] | None = None,
    max_generations: int | None = None,
    callback: Callable[[int, Tree, float], bool | None] | None = None,
) -> GeneticProgramResult:
    """Fit a reward tree to ``dataset.cost`` by genetic programming (gplearn).

    gplearn runs one generation at a time (``warm_start``) until ``budget_seconds`` of
    wall-clock time are spent, at least one generation. It fits with RMSE, parsimony
    coefficient 0.001, constants drawn from [-1, 1], on one core (``n_jobs=1``), and
    otherwise gplearn's defaults. gplearn keeps no elite, so a generation's best program
    can be worse than an earlier one; the best program of all generations is kept. A
    seeded run is reproducible for a given number of generations (``max_generations``
    or a callback fixes that number; a budget alone depends on the machine's speed):
    warm-started generations draw the same random numbers as one long fit.

    :param dataset: the (s, a, c) data.
    :param budget_seconds: wall-clock budget in seconds (> 0).
    :param seed: seed of gplearn and of the choice of fitted samples, in [0, 2**32).
    :param population_size: programs per generation.
    :param max_samples: at most this many samples, drawn at random, are fitted; the
        metrics are on the whole data set.
    :param ops: operator names to build programs from (default: all our operators).
    :param max_generations: stop after this many generations (default: no limit).
    :param callback: called after every generation as ``callback(generation, best_tree,
        r)``, with the generations run so far, the best tree so far and its training
        signal R = 1 / (1 + NRMSE) on the fitted samples; return False to stop.
    :return: the best tree, its metrics on the whole data set and the run's figures.
    :raises DatasetError: if ``dataset`` is not a :class:`CostDataset`.
    :raises DiscoveryError: for a bad budget, seed, size or operator list.
    """
    from gplearn.genetic import SymbolicRegressor

    if not isinstance(dataset, CostDataset):
        raise DatasetError(f"fit_genetic_program needs a CostDataset, got {type(dataset).__name__}")
    if isinstance(budget_seconds, bool) or not isinstance(budget_seconds, numbers.Real) or not budget_seconds > 0:
        raise DiscoveryError(f"budget_seconds must be a positive number, got {budget_seconds!r}")
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or not 0 <= seed < 2**32:
        raise DiscoveryError(f"seed must be an integer in [0, 2**32), got {seed!r}")
    _check_count("population_size", population_size)
    _check_count("max_samples", max_samples)
    if max_generations is not None:
        _check_count("max_generations", max_generations)
    if callback is not None and not callable(callback):
        raise DiscoveryError(f"callback must be callable, got {type(callback).__name__}")
    function_set = gp_function_set(ops)

    t0 = time.perf_counter()
    seed = int(seed)
    idx = np.random.default_rng(seed).permutation(dataset.n)[:max_samples]
    X, y = dataset.X[idx], dataset.cost[idx]
    scale = cost_scale(y)
    model = SymbolicRegressor(
        population_size=int(population_size),
        generations=1,
        function_set=function_set,
        const_range=(-1.0, 1.0),
        parsimony_coefficient=0.001,
        metric="rmse",
        random_state=seed,
        n_jobs=1,
        warm_start=True,
        # Keep only the last generation: the default keeps every ancestor of the
        # population, which grows without bound over a long budget.
        low_memory=True,
    )
    best: Any = None
    best_tree: Tree | None = None
    generation = 0
    stopped: StopReason
    while True:
        generation += 1
        model.set_params(generations=generation)
        model.fit(X, y)
        # With one new generation per fit, _program is that generation's best by raw RMSE.
        candidate = model._program
        if best is None or candidate.raw_fitness_ < best.raw_fitness_:
            best = candidate
            best_tree = program_to_tree(best, dataset.q)
        assert best_tree is not None
        if callback is not None:
            r = float(training_signal(best.raw_fitness_ / scale))
            if callback(generation, best_tree, r) is False:
                stopped = "callback"
                break
        if best.raw_fitness_ <= 0.0:
            stopped = "found"
            break
        if max_generations is not None and generation >= max_generations:
            stopped = "generations"
            break
        if time.perf_counter() - t0 >= budget_seconds:
            stopped = "budget"
            break

    from iil_studio.symbolic.evaluate import evaluate

    assert best_tree is not None
    metrics = fit_metrics(evaluate(best_tree, dataset.X), dataset.cost)
    return GeneticProgramResult(
        tree=best_tree,
        metrics=metrics,
        generations=generation,
        elapsed=time.perf_counter() - t0,
        seed=seed,
        stopped=stopped,
        program=best,
    )
