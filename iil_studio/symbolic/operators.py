"""The operator library of the reward language: the 29 operators of the paper's appendix.

Every operator has an exact meaning, written here once as a float64 numpy function
(:attr:`Operator.reference`). The fast evaluator (:mod:`iil_studio.symbolic.evaluate`)
implements the same rules in a compiled kernel and is tested against these.

Semantics that the paper leaves open, decided here:

* **Truth.** A value is *true* when it is strictly positive (``x > 0``). Logic operators
  return exactly ``1.0`` or ``0.0``, so they compose with each other and with arithmetic.
* **and / or.** The appendix swaps their descriptions; here ``and(a, b)`` is
  ``1`` when both are true and ``or(a, b)`` is ``1`` when either is true.
* **binom(a)** is the binomial coefficient "a choose 2" extended to the reals,
  ``a * (a - 1) / 2`` (the number of pairs among ``a`` items).
* **if_then_else(a, b, c)** returns ``a`` where ``c`` is true and ``b`` elsewhere.
* **equal_to(a, b)** is ``1`` when ``|a - b| <= 1e-6 + 1e-5 * |b|`` (``numpy.isclose``
  with ``atol=1e-6``): exact float equality is almost never seen on continuous states.

Protected arithmetic (thresholds follow DSO's conventions, adapted where noted):

* ``div(a, b) = a / b`` where ``|b| > 0.001``, else ``1``.
* ``inv(a) = 1 / a`` where ``|a| > 0.001``, else ``1``.
* ``log(a) = log|a|`` where ``|a| > 0.001``, else ``0``.
* ``sqrt(a) = sqrt|a|``.
* ``exp(a) = exp(min(a, 80))``. DSO returns 0 above 100; we saturate instead so that
  ``exp`` stays monotone (a reward that grows with ``a`` never flips to 0), and stop
  at 80 so the value is finite in float32 (``e**80 ≈ 5.5e34 < 3.4e38``).

Values that still become non-finite (``n2`` or ``mul`` overflow, non-finite inputs) are
handled by the evaluator's sanitising rule (see :data:`SANITISE_VALUE`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

#: Divisors and log arguments with a magnitude at or below this are "protected".
PROTECT_EPS = 1e-3
#: ``exp`` saturates at ``exp(EXP_MAX)``.
EXP_MAX = 80.0
#: ``equal_to`` tolerances (``numpy.isclose`` semantics).
EQUAL_ATOL = 1e-6
EQUAL_RTOL = 1e-5
#: Every non-finite value (NaN, +inf, -inf) met during evaluation is replaced by this.
SANITISE_VALUE = 0.0

OperatorKind = Literal["arithmetic", "logic"]


def _truth(x: np.ndarray) -> np.ndarray:
    return x > 0.0


def _b(x: np.ndarray) -> np.ndarray:
    return x.astype(np.float64)


def _protected_div(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    safe = np.abs(b) > PROTECT_EPS
    return np.where(safe, a / np.where(safe, b, 1.0), 1.0)


def _protected_log(a: np.ndarray) -> np.ndarray:
    safe = np.abs(a) > PROTECT_EPS
    return np.where(safe, np.log(np.where(safe, np.abs(a), 1.0)), 0.0)


@dataclass(frozen=True)
class Operator:
    """One operator of the library.

    :param name: the token name, as written in trees and files.
    :param arity: number of arguments (1, 2 or 3).
    :param kind: ``"logic"`` operators return 0/1 and appear only in HI trees.
    :param reference: float64 numpy implementation; the definition of the operator.
    :param doc: one-line meaning, shown in the UI and the docs.
    :param symbol: infix symbol for the printer (``+``, ``-``, ``*``, ``/``) or ``None``.
    """

    name: str
    arity: int
    kind: OperatorKind
    reference: Callable[..., np.ndarray]
    doc: str
    symbol: str | None = None

    @property
    def is_logic(self) -> bool:
        """True for operators that return 0/1 (restricted to HI trees)."""
        return self.kind == "logic"


def _op(name, arity, kind, doc, symbol=None):
    def wrap(fn):
        return Operator(name, arity, kind, fn, doc, symbol)

    return wrap


_OPS: list[Operator] = [
    _op("add", 2, "arithmetic", "a + b", "+")(lambda a, b: a + b),
    _op("sub", 2, "arithmetic", "a - b", "-")(lambda a, b: a - b),
    _op("mul", 2, "arithmetic", "a * b", "*")(lambda a, b: a * b),
    _op("div", 2, "arithmetic", "a / b; 1 where |b| <= 0.001", "/")(_protected_div),
    _op("cos", 1, "arithmetic", "cosine of a")(np.cos),
    _op("sin", 1, "arithmetic", "sine of a")(np.sin),
    _op("tan", 1, "arithmetic", "tangent of a")(np.tan),
    _op("exp", 1, "arithmetic", "e**min(a, 80)")(lambda a: np.exp(np.minimum(a, EXP_MAX))),
    _op("log", 1, "arithmetic", "log|a|; 0 where |a| <= 0.001")(_protected_log),
    _op("sqrt", 1, "arithmetic", "sqrt|a|")(lambda a: np.sqrt(np.abs(a))),
    _op("n2", 1, "arithmetic", "a squared")(lambda a: a * a),
    _op("neg", 1, "arithmetic", "-a")(np.negative),
    _op("abs", 1, "arithmetic", "|a|")(np.abs),
    _op("tanh", 1, "arithmetic", "hyperbolic tangent of a")(np.tanh),
    _op("inv", 1, "arithmetic", "1 / a; 1 where |a| <= 0.001")(lambda a: _protected_div(np.ones_like(a), a)),
    _op("min", 2, "arithmetic", "smaller of a and b")(np.minimum),
    _op("max", 2, "arithmetic", "larger of a and b")(np.maximum),
    _op("dist", 2, "arithmetic", "|a - b|")(lambda a, b: np.abs(a - b)),
    _op("div_by_10", 1, "arithmetic", "a / 10")(lambda a: a / 10.0),
    _op("mult_by_10", 1, "arithmetic", "a * 10")(lambda a: a * 10.0),
    _op("binom", 1, "arithmetic", "a choose 2 = a (a - 1) / 2")(lambda a: a * (a - 1.0) / 2.0),
    _op("is_negative", 1, "logic", "1 if a < 0 else 0")(lambda a: _b(a < 0.0)),
    _op("is_positive", 1, "logic", "1 if a > 0 else 0")(lambda a: _b(a > 0.0)),
    _op("greater_than", 2, "logic", "1 if a > b else 0")(lambda a, b: _b(a > b)),
    _op("smaller_than", 2, "logic", "1 if a < b else 0")(lambda a, b: _b(a < b)),
    _op("equal_to", 2, "logic", "1 if a is close to b else 0")(
        lambda a, b: _b(np.abs(a - b) <= EQUAL_ATOL + EQUAL_RTOL * np.abs(b))
    ),
    _op("or", 2, "logic", "1 if a > 0 or b > 0 else 0")(lambda a, b: _b(_truth(a) | _truth(b))),
    _op("and", 2, "logic", "1 if a > 0 and b > 0 else 0")(lambda a, b: _b(_truth(a) & _truth(b))),
    _op("if_then_else", 3, "logic", "a where c > 0, b elsewhere")(lambda a, b, c: np.where(_truth(c), a, b)),
]

#: All operators by name, in the paper's order.
OPERATORS: dict[str, Operator] = {op.name: op for op in _OPS}
#: Operator names in the paper's order; the evaluator's op codes are indices into this.
OPERATOR_NAMES: tuple[str, ...] = tuple(OPERATORS)
#: The paper's constant leaves.
PAPER_CONSTANTS: tuple[float, ...] = (0.1, 0.0, 1.0, 0.5, 10.0)
#: Trivial inverse pairs f(g(x)) == x (or |x|) that the generator never emits.
INVERSE_PAIRS: frozenset[tuple[str, str]] = frozenset(
    {
        ("neg", "neg"),
        ("inv", "inv"),
        ("exp", "log"),
        ("log", "exp"),
        ("div_by_10", "mult_by_10"),
        ("mult_by_10", "div_by_10"),
        ("abs", "abs"),
    }
)


def get_operator(name: str) -> Operator:
    """Return the operator called ``name``; raise :class:`~iil_studio.symbolic.errors.RewardError`
    naming the known operators if there is none."""
    from iil_studio.symbolic.errors import RewardError

    try:
        return OPERATORS[name]
    except KeyError:
        raise RewardError(f"unknown operator {name!r}; known operators: {', '.join(OPERATOR_NAMES)}") from None


def apply_reference(name: str, *args: np.ndarray) -> np.ndarray:
    """Apply operator ``name`` to float64 arrays with its reference semantics, then
    sanitise non-finite values to :data:`SANITISE_VALUE` (the evaluator's rule)."""
    op = get_operator(name)
    if len(args) != op.arity:
        from iil_studio.symbolic.errors import RewardError

        raise RewardError(f"operator {name!r} takes {op.arity} argument(s), got {len(args)}")
    with np.errstate(all="ignore"):
        out = np.asarray(op.reference(*[np.asarray(a, dtype=np.float64) for a in args]), dtype=np.float64)
    return np.where(np.isfinite(out), out, SANITISE_VALUE)
