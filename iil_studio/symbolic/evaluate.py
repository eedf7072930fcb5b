"""Evaluating reward trees on data: the naive reference, a batched compiled evaluator and a
per-step compiled evaluator.

Three evaluators, one meaning:

* :func:`evaluate_naive` is the definition. It walks the tree and makes one float64 numpy
  call per node through :func:`~iil_studio.symbolic.operators.apply_reference`.
* :class:`BatchEvaluator` is bound to one data set and evaluates many trees at once. The
  trees of a call are hash-consed into one DAG (a subtree that occurs twice, in one tree
  or in two, is computed once; subtrees made of constants only are folded), the DAG is run
  by one compiled kernel over chunks of samples on all cores, and whole-tree results are
  kept in a bounded cache across calls, keyed by :meth:`Tree.prefix`. It computes in
  float32 by default, with its own vectorisable ``exp``/``log``/``sin``/``cos``/``tan``/
  ``tanh`` (within 4 float32 ulp of the float64 functions on float32 arguments, see the
  tests); ``dtype=np.float64`` computes in float64 with libm.
* :class:`StepEvaluator` is one tree compiled for one sample at a time (an environment
  step), in float64.

Samples are an array ``X`` of shape (N, q): one row per sample, one column per input
``s_j`` (the concatenation of observation and action).

**Non-finite values.** Every input that is NaN or ±inf, and every node value that becomes
NaN or ±inf, is replaced by :data:`~iil_studio.symbolic.operators.SANITISE_VALUE` (0.0)
before anything else sees it, so no evaluator ever returns a non-finite value. The compiled
evaluators count the replacements: a tree's count is the number of (node, sample) values
that were replaced, leaves included, each occurrence of a shared subtree counted. In
float32, a value beyond the float32 range (about 3.4e38), including an input or a typed
constant, overflows and is replaced and counted too, where float64 would have kept it.

**Tolerance.** The float64 evaluators agree with :func:`evaluate_naive` to about 1e-12
relative: libm and numpy may differ in the last bit of ``sin``, ``exp``, ..., which a
tree can amplify, or which can flip a comparison between two nearly equal values (the
tests allow a few values in a million outside ``rtol=1e-9``; the benchmark found one
chaotic tree of 768 with values outside, 1e-6 of all values).
Float32 carries about 7 significant digits, and a tree can amplify that rounding without
bound: ``tan`` of a few thousand, a chain of ``mult_by_10``, a comparison or a protected
threshold (``|b| <= 0.001``) that flips, and a node beyond float32's range that float64
keeps (``n2(exp(100))``). On random trees of up to 40 tokens over Hopper-v5 states, the
benchmark (``benchmarks/bench_eval.py``) measured 99.98% of (tree, sample) values within
``|fast - naive| <= 1e-3 + 1e-3 |naive|`` and 99.4% within ``1e-6 + 1e-5 |naive|`` (on
trees of 30 to 40 tokens 99.6% and 98.9%), the rest concentrated in 3 to 4% of the trees;
the tests require 98% on another data set.

**Compilation.** The kernels are compiled by numba with ``cache=True``: the first use on a
machine compiles them (about 20 s for the float32 batch kernel, 6 s for float64, under a
second for the step kernel on this project's 2-core machine), later processes load them
from ``__pycache__`` in about half a second.

The evaluators are not thread-safe: use one per thread.
"""

from __future__ import annotations

import os
import time
from collections import OrderedDict
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit, types
from numba.extending import overload

from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.operators import (
    EQUAL_ATOL,
    EQUAL_RTOL,
    EXP_MAX,
    OPERATOR_NAMES,
    OPERATORS,
    PROTECT_EPS,
    SANITISE_VALUE,
    apply_reference,
)
from iil_studio.symbolic.tree import Const, HierarchicalReward, Op, Ref, Reward, Tree, Var, as_tree, token_from_text

__all__ = [
    "warm_up",
    "BatchEvaluator",
    "BatchResult",
    "StepEvaluator",
    "compile_step",
    "evaluate",
    "evaluate_joint",
    "evaluate_naive",
    "node_values_naive",
    "sanitise_inputs",
    "step_kernel",
]

# -- op codes -------------------------------------------------------------------------------
# An op code is the operator's index in OPERATOR_NAMES; the kernels spell them out as
# module constants because numba freezes globals into the compiled code.
_OP = {name: i for i, name in enumerate(OPERATOR_NAMES)}
OP_ADD, OP_SUB, OP_MUL, OP_DIV = _OP["add"], _OP["sub"], _OP["mul"], _OP["div"]
OP_COS, OP_SIN, OP_TAN, OP_EXP, OP_LOG = _OP["cos"], _OP["sin"], _OP["tan"], _OP["exp"], _OP["log"]
OP_SQRT, OP_N2, OP_NEG, OP_ABS, OP_TANH, OP_INV = (
    _OP["sqrt"],
    _OP["n2"],
    _OP["neg"],
    _OP["abs"],
    _OP["tanh"],
    _OP["inv"],
)
OP_MIN, OP_MAX, OP_DIST, OP_DIV10, OP_MUL10, OP_BINOM = (
    _OP["min"],
    _OP["max"],
    _OP["dist"],
    _OP["div_by_10"],
    _OP["mult_by_10"],
    _OP["binom"],
)
OP_ISNEG, OP_ISPOS, OP_GT, OP_LT, OP_EQ = (
    _OP["is_negative"],
    _OP["is_positive"],
    _OP["greater_than"],
    _OP["smaller_than"],
    _OP["equal_to"],
)
OP_OR, OP_AND, OP_ITE = _OP["or"], _OP["and"], _OP["if_then_else"]
# Leaf codes of the step program (beyond the operator codes).
_STEP_VAR = len(OPERATOR_NAMES)
_STEP_CONST = _STEP_VAR + 1

# Positions in the per-dtype parameter tuple. The kernels take their constants from a tuple
# of scalars of the working dtype: a float literal in numba code is float64 and would
# silently promote float32 arithmetic, and an array of constants would be reloaded in every
# iteration (the compiler cannot rule out that a store to the output changed it), which
# stops the loops from vectorising.
P_ZERO, P_ONE, P_TWO, P_TEN, P_EPS, P_ATOL, P_RTOL, P_BIG = range(8)


def _params(dtype: np.dtype) -> tuple:
    info = np.finfo(dtype)
    vals = [SANITISE_VALUE, 1.0, 2.0, 10.0, PROTECT_EPS, EQUAL_ATOL, EQUAL_RTOL, float(info.max)]
    out = [dtype.type(v) for v in vals]
    # 0.001 is not a float32; its nearest float32 lies above it, so "|b| > eps" would
    # protect b = float32(0.001), which is more than 0.001. The largest float32 below the
    # threshold makes the test exact for every float32 b.
    if float(out[P_EPS]) > PROTECT_EPS:
        out[P_EPS] = np.nextafter(out[P_EPS], dtype.type(0.0))
    return tuple(out)


# -- float32 elementary functions -------------------------------------------------------------
# libm's float32 functions are scalar calls (8-22 ns each here) that stop the compiler from
# vectorising a loop; these branch-free versions (Cephes polynomials, exponent bits built by
# hand) vectorise and stay within 3 ulp of the float64 functions.
_F = np.float32


@njit(inline="always", error_model="numpy")
def _pow2i32(k):
    # 2**k for an integer-valued float32 k in [-126, 127], written straight into the exponent.
    return np.int32((np.int32(k) + np.int32(127)) << np.int32(23)).view(np.float32)


@njit(inline="always", error_model="numpy")
def _exp32(x):
    # Clamped below at -87 so the result stays a positive normal number (is_positive(exp(a))
    # is always 1, as in float64); exp(-87) is far below every protected threshold.
    x = min(max(x, _F(-87.0)), _F(EXP_MAX))
    k = np.floor(x * _F(1.44269504088896341) + _F(0.5))
    r = x - k * _F(0.693359375) - k * _F(-2.12194440e-4)
    z = r * r
    y = _F(1.9875691500e-4)
    y = y * r + _F(1.3981999507e-3)
    y = y * r + _F(8.3334519073e-3)
    y = y * r + _F(4.1665795894e-2)
    y = y * r + _F(1.6666665459e-1)
    y = y * r + _F(5.0000001201e-1)
    return (y * z + r + _F(1.0)) * _pow2i32(k)


@njit(inline="always", error_model="numpy")
def _log32(x):
    # log(x) for a finite x > 0: x = m * 2**e with m in [sqrt(1/2), sqrt(2)).
    bits = np.float32(x).view(np.int32)
    e = _F((bits >> np.int32(23)) - np.int32(127))
    m = np.int32((bits & np.int32(0x7FFFFF)) | np.int32(0x3F800000)).view(np.float32)
    big = m > _F(1.41421356)
    m = m * _F(0.5) if big else m
    e = e + _F(1.0) if big else e
    f = m - _F(1.0)
    z = f * f
    y = _F(7.0376836292e-2)
    y = y * f - _F(1.1514610310e-1)
    y = y * f + _F(1.1676998740e-1)
    y = y * f - _F(1.2420140846e-1)
    y = y * f + _F(1.4249322787e-1)
    y = y * f - _F(1.6668057665e-1)
    y = y * f + _F(2.0000714765e-1)
    y = y * f - _F(2.4999993993e-1)
    y = (y * f + _F(3.3333331174e-1)) * f * z
    y = y + _F(-2.12194440e-4) * e - _F(0.5) * z
    return f + y + _F(0.693359375) * e


@njit(inline="always", error_model="numpy")
def _reduce_pio2(x):
    # x = j * pi/2 + r with |r| <= pi/4. The reduction runs in float64 (Cody-Waite, two
    # parts of pi/2) so r keeps float32 accuracy up to |x| ~ 1e9; beyond that a float32
    # argument is itself too coarse for its sine to mean anything, but j * pi/2 is no
    # longer exact and r can come out anywhere (1e15 at x = 1e20): the clamp keeps the
    # polynomials on their interval, so sin, cos and tan stay bounded and finite (no
    # effect below 1e9, and a min/max keeps the loop vectorised where a branch would not).
    xd = np.float64(x)
    j = np.floor(xd * 0.63661977236758134308 + 0.5)
    r = (xd - j * 1.57079632673412561417e00) - j * 6.07710050650619224932e-11
    r = np.float32(min(max(r, -0.78539816339744831), 0.78539816339744831))
    # The quadrant is a float32 (half the vector work of a float64; exact for |x| < 2.6e7)
    # and not an integer: converting a huge j to an integer is undefined.
    jf = np.float32(j)
    q = jf - _F(4.0) * np.floor(jf * _F(0.25))
    return r, q


@njit(inline="always", error_model="numpy")
def _sincos_poly32(r):
    z = r * r
    s = ((_F(-1.9515295891e-4) * z + _F(8.3321608736e-3)) * z - _F(1.6666654611e-1)) * z * r + r
    c = ((_F(2.443315711809948e-5) * z - _F(1.388731625493765e-3)) * z + _F(4.166664568298827e-2)) * z * z
    return s, c - _F(0.5) * z + _F(1.0)


@njit(inline="always", error_model="numpy")
def _sin32(x):
    r, q = _reduce_pio2(x)
    s, c = _sincos_poly32(r)
    v = c if (q == _F(1.0)) | (q == _F(3.0)) else s
    return -v if q >= _F(2.0) else v


@njit(inline="always", error_model="numpy")
def _cos32(x):
    r, q = _reduce_pio2(x)
    s, c = _sincos_poly32(r)
    v = s if (q == _F(1.0)) | (q == _F(3.0)) else c
    return -v if (q == _F(1.0)) | (q == _F(2.0)) else v


@njit(inline="always", error_model="numpy")
def _tan32(x):
    r, q = _reduce_pio2(x)
    s, c = _sincos_poly32(r)
    # -c/s is infinite only for r == 0 in an odd quadrant; the sanitiser catches it.
    return -c / s if (q == _F(1.0)) | (q == _F(3.0)) else s / c


@njit(inline="always", error_model="numpy")
def _tanh32(x):
    ax = abs(x)
    z = x * x
    small = _F(-5.70498872745e-3)
    small = small * z + _F(2.06390887954e-2)
    small = small * z - _F(5.37397155531e-2)
    small = small * z + _F(1.33314422036e-1)
    small = (small * z - _F(3.33332819422e-1)) * z * x + x
    big = _F(1.0) - _F(2.0) / (_exp32(min(ax + ax, _F(EXP_MAX))) + _F(1.0))
    big = big if x >= _F(0.0) else -big
    return small if ax < _F(0.625) else big


# -- the operators, once, for both kernels -----------------------------------------------------
# One scalar function per operator, all with the signature (a, b, c, P) -> value (not yet
# sanitised); ``P`` holds the constants in the working dtype. The batch kernel passes them
# as first-class functions into one loop each (so every loop is specialised and
# vectorised), the step kernel calls them by op code. Selects, not branches, so that a
# loop over samples has no control flow.
_jit = njit(cache=True, error_model="numpy")


@_jit
def _v_add(a, b, c, P):
    return a + b


@_jit
def _v_sub(a, b, c, P):
    return a - b


@_jit
def _v_mul(a, b, c, P):
    return a * b


@_jit
def _v_div(a, b, c, P):
    return a / b if abs(b) > P[P_EPS] else P[P_ONE]


def _by_dtype(name: str, f32, f64):
    """An operator function whose compiled form depends on the working dtype: ``f32``
    (the vectorisable functions above) for float32, ``f64`` (libm) for float64. Called
    from Python it is the reference."""

    def op(a, b, c, P):
        return OPERATORS[name].reference(*(a, b, c)[: OPERATORS[name].arity])

    overload(op)(lambda a, b, c, P: f32 if a == types.float32 else f64)
    return op


_v_cos = _by_dtype("cos", lambda a, b, c, P: _cos32(a), lambda a, b, c, P: np.cos(a))
_v_sin = _by_dtype("sin", lambda a, b, c, P: _sin32(a), lambda a, b, c, P: np.sin(a))
_v_tan = _by_dtype("tan", lambda a, b, c, P: _tan32(a), lambda a, b, c, P: np.tan(a))
_v_exp = _by_dtype("exp", lambda a, b, c, P: _exp32(a), lambda a, b, c, P: np.exp(min(a, EXP_MAX)))
_v_tanh = _by_dtype("tanh", lambda a, b, c, P: _tanh32(a), lambda a, b, c, P: np.tanh(a))
# The argument is clamped, not only the result selected: libm's log(0) is -inf.
_v_log = _by_dtype(
    "log",
    lambda a, b, c, P: _log32(max(abs(a), P[P_EPS])) if abs(a) > P[P_EPS] else P[P_ZERO],
    lambda a, b, c, P: np.log(max(abs(a), P[P_EPS])) if abs(a) > P[P_EPS] else P[P_ZERO],
)


@_jit
def _v_sqrt(a, b, c, P):
    return np.sqrt(abs(a))


@_jit
def _v_n2(a, b, c, P):
    return a * a


@_jit
def _v_neg(a, b, c, P):
    return -a


@_jit
def _v_abs(a, b, c, P):
    return abs(a)


@_jit
def _v_inv(a, b, c, P):
    return P[P_ONE] / a if abs(a) > P[P_EPS] else P[P_ONE]


@_jit
def _v_min(a, b, c, P):
    return a if a < b else b


@_jit
def _v_max(a, b, c, P):
    return a if a > b else b


@_jit
def _v_dist(a, b, c, P):
    return abs(a - b)


@_jit
def _v_div10(a, b, c, P):
    return a / P[P_TEN]


@_jit
def _v_mul10(a, b, c, P):
    return a * P[P_TEN]


@_jit
def _v_binom(a, b, c, P):
    return a * (a - P[P_ONE]) / P[P_TWO]


@_jit
def _v_isneg(a, b, c, P):
    return P[P_ONE] if a < P[P_ZERO] else P[P_ZERO]


@_jit
def _v_ispos(a, b, c, P):
    return P[P_ONE] if a > P[P_ZERO] else P[P_ZERO]


@_jit
def _v_gt(a, b, c, P):
    return P[P_ONE] if a > b else P[P_ZERO]


@_jit
def _v_lt(a, b, c, P):
    return P[P_ONE] if a < b else P[P_ZERO]


@_jit
def _v_eq(a, b, c, P):
    return P[P_ONE] if abs(a - b) <= P[P_ATOL] + P[P_RTOL] * abs(b) else P[P_ZERO]


@_jit
def _v_or(a, b, c, P):
    zero = P[P_ZERO]
    return P[P_ONE] if (a > zero) | (b > zero) else zero


@_jit
def _v_and(a, b, c, P):
    zero = P[P_ZERO]
    return P[P_ONE] if (a > zero) & (b > zero) else zero


@_jit
def _v_ite(a, b, c, P):
    return a if c > P[P_ZERO] else b


@_jit
def _op_value(op, a, b, c, P):
    """Value of operator ``op`` (a run-time code) on scalars, not yet sanitised."""
    if op == OP_ADD:
        return _v_add(a, b, c, P)
    if op == OP_SUB:
        return _v_sub(a, b, c, P)
    if op == OP_MUL:
        return _v_mul(a, b, c, P)
    if op == OP_DIV:
        return _v_div(a, b, c, P)
    if op == OP_COS:
        return _v_cos(a, b, c, P)
    if op == OP_SIN:
        return _v_sin(a, b, c, P)
    if op == OP_TAN:
        return _v_tan(a, b, c, P)
    if op == OP_EXP:
        return _v_exp(a, b, c, P)
    if op == OP_LOG:
        return _v_log(a, b, c, P)
    if op == OP_SQRT:
        return _v_sqrt(a, b, c, P)
    if op == OP_N2:
        return _v_n2(a, b, c, P)
    if op == OP_NEG:
        return _v_neg(a, b, c, P)
    if op == OP_ABS:
        return _v_abs(a, b, c, P)
    if op == OP_TANH:
        return _v_tanh(a, b, c, P)
    if op == OP_INV:
        return _v_inv(a, b, c, P)
    if op == OP_MIN:
        return _v_min(a, b, c, P)
    if op == OP_MAX:
        return _v_max(a, b, c, P)
    if op == OP_DIST:
        return _v_dist(a, b, c, P)
    if op == OP_DIV10:
        return _v_div10(a, b, c, P)
    if op == OP_MUL10:
        return _v_mul10(a, b, c, P)
    if op == OP_BINOM:
        return _v_binom(a, b, c, P)
    if op == OP_ISNEG:
        return _v_isneg(a, b, c, P)
    if op == OP_ISPOS:
        return _v_ispos(a, b, c, P)
    if op == OP_GT:
        return _v_gt(a, b, c, P)
    if op == OP_LT:
        return _v_lt(a, b, c, P)
    if op == OP_EQ:
        return _v_eq(a, b, c, P)
    if op == OP_OR:
        return _v_or(a, b, c, P)
    if op == OP_AND:
        return _v_and(a, b, c, P)
    return _v_ite(a, b, c, P)


# Inlined into _apply so that `f` is a known function at each call site: called out of
# line, the function would be passed as a pointer to a Python object, which numba cannot
# cache, and the loop body would not be specialised.
@njit(cache=True, error_model="numpy", inline="always")
def _loop(f, buf, od, oa, ob, oc, m, P):
    # One operator that keeps finite arguments finite, over one chunk of samples. The
    # offsets are unsigned: with signed ones numba adds a negative-index test to every
    # access, which stops the loop from vectorising; views instead of offsets would cost
    # a reference count per argument and call.
    for i in range(m):
        buf[od + i] = f(buf[oa + i], buf[ob + i], buf[oc + i], P)
    return 0


@njit(cache=True, error_model="numpy", inline="always")
def _loop_checked(f, buf, od, oa, ob, oc, m, P):
    # One operator that can overflow. Non-finite values are rare, so the loop only notes
    # whether there was one (an and-reduction, cheap in vector registers) and a second
    # pass sanitises and counts when there was.
    big = P[P_BIG]
    all_ok = True
    for i in range(m):
        v = f(buf[oa + i], buf[ob + i], buf[oc + i], P)
        buf[od + i] = v
        all_ok &= abs(v) <= big  # false for NaN and for ±inf
    bad = 0
    if not all_ok:
        for i in range(m):
            if not abs(buf[od + i]) <= big:
                buf[od + i] = P[P_ZERO]
                bad += 1
    return bad


@_jit
def _apply(op, buf, od, oa, ob, oc, m, P):
    # Registers are rows of ``buf`` at the unsigned offsets ``od`` (result), ``oa``, ``ob``,
    # ``oc`` (arguments), each ``m`` samples long.
    # Only the operators that can leave the finite range on finite arguments pay for the
    # sanitising test: exp saturates at e**80 (finite in float32), log, inv and div_by_10
    # shrink, and the logic operators return 0, 1 or an argument.
    if op == OP_ADD:
        return _loop_checked(_v_add, buf, od, oa, ob, oc, m, P)
    if op == OP_SUB:
        return _loop_checked(_v_sub, buf, od, oa, ob, oc, m, P)
    if op == OP_MUL:
        return _loop_checked(_v_mul, buf, od, oa, ob, oc, m, P)
    if op == OP_DIV:
        return _loop_checked(_v_div, buf, od, oa, ob, oc, m, P)
    if op == OP_COS:
        return _loop(_v_cos, buf, od, oa, ob, oc, m, P)
    if op == OP_SIN:
        return _loop(_v_sin, buf, od, oa, ob, oc, m, P)
    if op == OP_TAN:
        return _loop_checked(_v_tan, buf, od, oa, ob, oc, m, P)
    if op == OP_EXP:
        return _loop(_v_exp, buf, od, oa, ob, oc, m, P)
    if op == OP_LOG:
        return _loop(_v_log, buf, od, oa, ob, oc, m, P)
    if op == OP_SQRT:
        return _loop(_v_sqrt, buf, od, oa, ob, oc, m, P)
    if op == OP_N2:
        return _loop_checked(_v_n2, buf, od, oa, ob, oc, m, P)
    if op == OP_NEG:
        return _loop(_v_neg, buf, od, oa, ob, oc, m, P)
    if op == OP_ABS:
        return _loop(_v_abs, buf, od, oa, ob, oc, m, P)
    if op == OP_TANH:
        return _loop(_v_tanh, buf, od, oa, ob, oc, m, P)
    if op == OP_INV:
        return _loop(_v_inv, buf, od, oa, ob, oc, m, P)
    if op == OP_MIN:
        return _loop(_v_min, buf, od, oa, ob, oc, m, P)
    if op == OP_MAX:
        return _loop(_v_max, buf, od, oa, ob, oc, m, P)
    if op == OP_DIST:
        return _loop_checked(_v_dist, buf, od, oa, ob, oc, m, P)
    if op == OP_DIV10:
        return _loop(_v_div10, buf, od, oa, ob, oc, m, P)
    if op == OP_MUL10:
        return _loop_checked(_v_mul10, buf, od, oa, ob, oc, m, P)
    if op == OP_BINOM:
        return _loop_checked(_v_binom, buf, od, oa, ob, oc, m, P)
    if op == OP_ISNEG:
        return _loop(_v_isneg, buf, od, oa, ob, oc, m, P)
    if op == OP_ISPOS:
        return _loop(_v_ispos, buf, od, oa, ob, oc, m, P)
    if op == OP_GT:
        return _loop(_v_gt, buf, od, oa, ob, oc, m, P)
    if op == OP_LT:
        return _loop(_v_lt, buf, od, oa, ob, oc, m, P)
    if op == OP_EQ:
        return _loop(_v_eq, buf, od, oa, ob, oc, m, P)
    if op == OP_OR:
        return _loop(_v_or, buf, od, oa, ob, oc, m, P)
    if op == OP_AND:
        return _loop(_v_and, buf, od, oa, ob, oc, m, P)
    return _loop(_v_ite, buf, od, oa, ob, oc, m, P)


@njit(cache=True, error_model="numpy", nogil=True)
def _batch_kernel(t, n_threads, xs, in_cols, cvals, prog, out_rows, P, n_regs, chunk, out, counts):
    """Run a compiled DAG over the chunks ``t, t + n_threads, ...`` of the samples.

    Registers are rows of a scratch buffer of ``n_regs * chunk`` values: the inputs used
    (``in_cols``), then the constants, then the slots the allocator gave the nodes.
    ``prog[k] = (op, dst, a, b, c)`` in topological order; node ``k`` is written to
    ``out[out_rows[k]]`` when that is ``>= 0``. ``counts[t, k]`` gets the number of
    sanitised values of node ``k``. Threads are Python threads (the GIL is released):
    numba's OpenMP layer spin-waits, which costs a busy two-core machine half its speed.
    """
    n = xs.shape[1]
    n_chunks = (n + chunk - 1) // chunk
    n_in = in_cols.shape[0]
    n_const = cvals.shape[0]
    buf = np.empty(n_regs * chunk, dtype=xs.dtype)
    for ci in range(t, n_chunks, n_threads):
        s = ci * chunk
        m = min(chunk, n - s)
        for r in range(n_in):
            buf[r * chunk : r * chunk + m] = xs[in_cols[r], s : s + m]
        for r in range(n_const):
            o = (n_in + r) * chunk
            buf[o : o + m] = cvals[r]
        mu = np.uint64(m)
        for k in range(prog.shape[0]):
            od = np.uint64(prog[k, 1] * chunk)
            oa = np.uint64(prog[k, 2] * chunk)
            ob = np.uint64(prog[k, 3] * chunk)
            oc = np.uint64(prog[k, 4] * chunk)
            counts[t, k] += _apply(prog[k, 0], buf, od, oa, ob, oc, mu, P)
            row = out_rows[k]
            if row >= 0:
                out[row, s : s + m] = buf[od : od + mu]
    return 0


@njit(cache=True, error_model="numpy", nogil=True)
def step_kernel(prog, cv, x, vals, P):
    """Evaluate one pre-order program on one sample; ``vals[i]`` gets node ``i``'s value and
    ``vals[n]`` the number of values sanitised. Children come after their parent in
    pre-order, so a reverse sweep has every argument ready."""
    n = prog.shape[0]
    big = P[P_BIG]
    zero = P[P_ZERO]
    bad = 0
    for i in range(n - 1, -1, -1):
        op = prog[i, 0]
        if op == _STEP_VAR:
            v = x[prog[i, 1]]
        elif op == _STEP_CONST:
            v = cv[i]
        else:
            v = _op_value(op, vals[prog[i, 1]], vals[prog[i, 2]], vals[prog[i, 3]], P)
        if not abs(v) <= big:
            v = zero
            bad += 1
        vals[i] = v
    vals[n] = bad
    return vals[0]


# -- inputs and the naive evaluator ----------------------------------------------------------


def _as_samples(X: np.ndarray) -> np.ndarray:
    X = np.asarray(X)
    if X.ndim != 2:
        raise RewardError(f"samples must be a 2-D array (N, q) of N samples of q inputs, got shape {X.shape}")
    if not (np.issubdtype(X.dtype, np.floating) or np.issubdtype(X.dtype, np.integer) or X.dtype == bool):
        raise RewardError(f"samples must be numeric, got dtype {X.dtype}")
    return X


def sanitise_inputs(X: np.ndarray) -> np.ndarray:
    """Float64 copy of samples ``X`` (N, q) with every NaN and ±inf replaced by
    :data:`~iil_studio.symbolic.operators.SANITISE_VALUE` (the evaluators' input rule).

    :param X: samples, one row per sample, one column per input (obs then act).
    :return: the sanitised float64 array, same shape.
    """
    X = _as_samples(X).astype(np.float64)
    return np.where(np.isfinite(X), X, SANITISE_VALUE)


def _check_inputs(tree: Tree, n_inputs: int) -> None:
    used = tree.variables()
    if used and max(used) >= n_inputs:
        raise RewardError(f"the tree reads input s{max(used)} but the samples have {n_inputs} input(s)")


def _sanitised_refs(refs: Sequence[np.ndarray], n: int) -> list[np.ndarray]:
    # A ref of the wrong shape would broadcast against the (N,) node values: silently wrong
    # numbers for length 1, an (N, N) result for a column.
    out = []
    for k, ref in enumerate(refs, start=1):
        try:
            v = np.asarray(ref, dtype=np.float64)
        except (TypeError, ValueError):
            raise RewardError(f"refs[{k - 1}] (the values of x{k}) must be numeric") from None
        if v.shape != (n,):
            raise RewardError(f"refs[{k - 1}] (the values of x{k}) must have shape ({n},), got {v.shape}")
        out.append(np.where(np.isfinite(v), v, SANITISE_VALUE))
    return out


def _naive_sweep(tree: Tree, X: np.ndarray, refs: Sequence[np.ndarray] | None, keep: bool) -> list[np.ndarray]:
    # Post-order evaluation by a reverse pre-order sweep: the recursive definition with
    # the recursion unrolled, so a long tree cannot hit Python's recursion limit.
    n = X.shape[0]
    stack: list[np.ndarray] = []
    values: list[np.ndarray] = [None] * len(tree) if keep else []  # type: ignore[list-item]
    for i in range(len(tree) - 1, -1, -1):
        tok = tree.tokens[i]
        if isinstance(tok, Var):
            v = X[:, tok.index]
        elif isinstance(tok, Const):
            v = np.full(n, tok.value)
        elif isinstance(tok, Ref):
            if refs is None or tok.k > len(refs):
                raise RewardError(f"the tree refers to LO tree x{tok.k}; evaluate the HierarchicalReward instead")
            v = np.asarray(refs[tok.k - 1], dtype=np.float64)
        else:
            arity = OPERATORS[tok.name].arity
            args = [stack.pop() for _ in range(arity)]
            v = apply_reference(tok.name, *args)
        stack.append(v)
        if keep:
            values[i] = v
    return values if keep else stack


def evaluate_naive(tree: Reward, X: np.ndarray, refs: Sequence[np.ndarray] | None = None) -> np.ndarray:
    """Evaluate a tree on samples with the reference semantics: one float64 numpy call per
    node (:func:`~iil_studio.symbolic.operators.apply_reference`, which sanitises each
    node's non-finite values), inputs sanitised first (:func:`sanitise_inputs`).

    :param tree: the tree; a :class:`HierarchicalReward` is flattened.
    :param X: samples (N, q).
    :param refs: values (N,) of the LO trees ``x1 …`` when ``tree`` is a HI tree on its own;
        sanitised like the inputs.
    :return: the reward of every sample, float64 (N,).
    :raises RewardError: for malformed samples or refs, or a tree reading an input beyond
        ``X``'s columns.
    """
    t = as_tree(tree)
    Xs = sanitise_inputs(X)
    _check_inputs(t, Xs.shape[1])
    if refs is not None:
        refs = _sanitised_refs(refs, Xs.shape[0])
    return _naive_sweep(t, Xs, refs, keep=False)[0]


def node_values_naive(tree: Reward, X: np.ndarray) -> np.ndarray:
    """Every node's value under the reference semantics, in pre-order.

    :param tree: the tree; a :class:`HierarchicalReward` is flattened.
    :param X: samples (N, q).
    :return: float64 (len(tree), N), row ``i`` for ``tree.tokens[i]``.
    """
    t = as_tree(tree)
    Xs = sanitise_inputs(X)
    _check_inputs(t, Xs.shape[1])
    return np.stack(_naive_sweep(t, Xs, None, keep=True))


def evaluate_joint(reward: HierarchicalReward, X: np.ndarray) -> np.ndarray:
    """Evaluate a hierarchical reward the way the paper writes it: each LO tree once, then
    the HI tree with the LO values in place of ``x_k`` (reference semantics, float64).

    Equal to :func:`evaluate_naive` of ``reward.flatten()`` (both sanitise the same values),
    except that every LO tree is checked against ``X``, also one the HI tree never refers
    to: an unused LO tree that reads an input beyond ``X``'s columns raises here.

    :param reward: the hierarchical reward.
    :param X: samples (N, q).
    :return: float64 (N,).
    :raises RewardError: if any tree reads an input beyond ``X``'s columns.
    """
    Xs = sanitise_inputs(X)
    for t in (reward.hi, *reward.lo):
        _check_inputs(t, Xs.shape[1])
    lo_values = [_naive_sweep(lo, Xs, None, keep=False)[0] for lo in reward.lo]
    return _naive_sweep(reward.hi, Xs, lo_values, keep=False)[0]


# -- DAG compilation ------------------------------------------------------------------------

# Value encodings of the DAG: ``index * 4 + kind``, kind 0 a computed node, 1 an input
# column, 2 a constant of the constant table; -1 is "no argument".
_KIND_NODE, _KIND_INPUT, _KIND_CONST = 0, 1, 2
_N_OPS = len(OPERATOR_NAMES)
_ARITY = np.array([OPERATORS[name].arity for name in OPERATOR_NAMES], dtype=np.int64)


@njit(cache=True, error_model="numpy")
def _hash_cons(codes, starts, n_inputs, arity, cvals0, cbad0, is_f32, P64):
    """Hash-cons the trees of one call into a DAG.

    ``codes`` holds every tree's tokens in pre-order, tree ``b`` from ``starts[b]``: an op
    code (< ``_N_OPS``), ``_N_OPS + j`` for input ``j``, or ``_N_OPS + n_inputs + i`` for
    constant ``i`` of the table ``cvals0`` (values already rounded to the working dtype;
    ``cbad0`` marks constants that were not finite there). A reverse sweep with a stack
    meets every node after its children, so nodes are created in topological order. A node
    whose arguments are all constants is folded (in float64, then rounded) into a new
    constant. Returns the nodes (op, argument encodings), the extended constant table, the
    encoding of every token (aligned with ``codes``) and of every root.
    """
    n_tok = codes.shape[0]
    n_trees = starts.shape[0]
    cap = 16
    while cap < 2 * n_tok:
        cap *= 2
    keys = np.full((cap, 4), -2, np.int64)
    found_enc = np.empty(cap, np.int64)
    node_op = np.empty(n_tok, np.int64)
    node_args = np.empty((n_tok, 3), np.int64)
    n_nodes = 0
    n_c0 = cvals0.shape[0]
    cvals = np.empty(n_c0 + n_tok, np.float64)
    cbad = np.zeros(n_c0 + n_tok, np.bool_)
    cvals[:n_c0] = cvals0
    cbad[:n_c0] = cbad0
    n_c = n_c0
    tok_enc = np.empty(n_tok, np.int64)
    roots = np.empty(n_trees, np.int64)
    stack = np.empty(n_tok + 1, np.int64)
    f32_max = np.float64(np.finfo(np.float32).max)
    f64_max = np.finfo(np.float64).max
    for t in range(n_trees):
        lo = starts[t]
        hi = starts[t + 1] if t + 1 < n_trees else n_tok
        sp = 0
        for i in range(hi - 1, lo - 1, -1):
            code = codes[i]
            if code >= _N_OPS + n_inputs:
                enc = (code - _N_OPS - n_inputs) * 4 + _KIND_CONST
            elif code >= _N_OPS:
                enc = (code - _N_OPS) * 4 + _KIND_INPUT
            else:
                ar = arity[code]
                a = stack[sp - 1]
                b = stack[sp - 2] if ar >= 2 else -1
                c = stack[sp - 3] if ar == 3 else -1
                sp -= ar
                h = ((code * 0x9E3779B1 + a) * 0x85EBCA77 + b) * 0xC2B2AE3D + c
                h = (h ^ (h >> 29)) & (cap - 1)
                while keys[h, 0] != -2 and not (
                    keys[h, 0] == code and keys[h, 1] == a and keys[h, 2] == b and keys[h, 3] == c
                ):
                    h = (h + 1) & (cap - 1)
                if keys[h, 0] != -2:
                    enc = found_enc[h]
                else:
                    if (
                        (a & 3) == _KIND_CONST
                        and (ar < 2 or (b & 3) == _KIND_CONST)
                        and (ar < 3 or (c & 3) == _KIND_CONST)
                    ):
                        va = cvals[a >> 2]
                        vb = cvals[b >> 2] if ar >= 2 else 0.0
                        vc = cvals[c >> 2] if ar == 3 else 0.0
                        v = _op_value(code, va, vb, vc, P64)
                        if is_f32:
                            v = np.float64(np.float32(v))
                        ok = abs(v) <= (f32_max if is_f32 else f64_max)
                        cvals[n_c] = v if ok else 0.0
                        cbad[n_c] = not ok
                        enc = n_c * 4 + _KIND_CONST
                        n_c += 1
                    else:
                        node_op[n_nodes] = code
                        node_args[n_nodes, 0] = a
                        node_args[n_nodes, 1] = b
                        node_args[n_nodes, 2] = c
                        enc = n_nodes * 4 + _KIND_NODE
                        n_nodes += 1
                    keys[h, 0] = code
                    keys[h, 1] = a
                    keys[h, 2] = b
                    keys[h, 3] = c
                    found_enc[h] = enc
            stack[sp] = enc
            sp += 1
            tok_enc[i] = enc
        roots[t] = stack[0]
    return node_op[:n_nodes], node_args[:n_nodes], cvals[:n_c], cbad[:n_c], tok_enc, roots


@njit(cache=True)
def _lower(node_op, node_args, n_inputs, n_consts):
    """Give every value a register and write the kernel's program.

    Registers: the inputs the nodes read, then the constants they read, then node slots
    by linear-scan allocation in topological order. A node's slot is taken before its
    arguments' slots are released, so a node never writes over its own argument (an
    in-place loop would fail the vectoriser's alias checks); released slots are reused
    last-in first-out, which keeps them cache-hot. Returns ``prog`` (op, dst, a, b, c; a
    missing argument reads register 0, dead code in its loop), the input columns and the
    constant indices in register order, and the register count.
    """
    m = node_op.shape[0]
    in_reg = np.full(n_inputs, -1, np.int64)
    c_reg = np.full(n_consts, -1, np.int64)
    in_cols = np.empty(n_inputs, np.int64)
    c_index = np.empty(n_consts, np.int64)
    n_in = 0
    n_c = 0
    # First pass, over all arguments in order: last uses, and registers of inputs and
    # constants in order of first use.
    last = np.arange(m)
    flat = node_args.ravel()
    for p in range(flat.shape[0]):
        kind = flat[p] & 3
        idx = flat[p] >> 2
        if flat[p] < 0:
            continue
        if kind == _KIND_NODE:
            last[idx] = p // 3
        elif kind == _KIND_INPUT and in_reg[idx] < 0:
            in_reg[idx] = n_in
            in_cols[n_in] = idx
            n_in += 1
        elif kind == _KIND_CONST and c_reg[idx] < 0:
            c_reg[idx] = n_c
            c_index[n_c] = idx
            n_c += 1
    base = n_in + n_c
    slot = np.empty(m, np.int64)
    free = np.empty(m, np.int64)
    n_free = 0
    n_slots = 0
    prog = np.zeros((m, 5), np.int64)
    for k in range(m):
        if n_free > 0:
            n_free -= 1
            s = free[n_free]
        else:
            s = n_slots
            n_slots += 1
        slot[k] = s
        prog[k, 0] = node_op[k]
        prog[k, 1] = base + s
        for j in range(3):
            e = node_args[k, j]
            if e < 0:
                continue
            kind = e & 3
            idx = e >> 2
            if kind == _KIND_NODE:
                prog[k, 2 + j] = base + slot[idx]
                if last[idx] == k:
                    free[n_free] = slot[idx]
                    n_free += 1
                    last[idx] = -1  # the same argument twice (add(x, x)) is released once
            elif kind == _KIND_INPUT:
                prog[k, 2 + j] = in_reg[idx]
            else:
                prog[k, 2 + j] = n_in + c_reg[idx]
        if last[k] == k:  # used by nobody: an output only
            free[n_free] = s
            n_free += 1
    return prog, in_cols[:n_in], c_index[:n_c], max(base + n_slots, 1)


# -- the batch evaluator ---------------------------------------------------------------------

_POOL: ThreadPoolExecutor | None = None


def _cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _thread_pool() -> ThreadPoolExecutor:
    # One pool for the process: the threads only run nogil kernels, and starting threads
    # per call would cost more than a small batch takes.
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=max(_cpu_count() - 1, 1), thread_name_prefix="iil-eval")
    return _POOL


@dataclass
class _Program:
    """The trees of one call, hash-consed and lowered to the kernel's arrays."""

    prog: np.ndarray  # (M, 5): op, dst, a, b, c registers
    in_cols: np.ndarray  # input column of each input register
    cvals: np.ndarray  # value of each constant register, working dtype
    n_regs: int
    const_table: np.ndarray  # every constant (leaves and folded), float64
    const_bad: np.ndarray  # whether the constant was sanitised
    tok_enc: np.ndarray  # value encoding of every token, trees in pre-order one after another
    starts: np.ndarray  # first token of each tree
    roots: np.ndarray  # value encoding of each tree's root


@dataclass
class BatchResult:
    """What :meth:`BatchEvaluator.evaluate` returns.

    :param values: (B, N) reward of every tree on every sample, in the evaluator's dtype.
    :param nonfinite: (B,) number of (node, sample) values sanitised in each tree.
    :param node_evaluations: ``sum(len(tree)) * N`` over the batch: every node counted once
        per sample, whether computed, shared or taken from the cache.
    :param unique_nodes: operator nodes actually computed (after hash-consing and folding).
    :param cache_hits: trees taken whole from the cache.
    :param compile_seconds: time spent compiling the batch: encoding the trees, hash-consing
        them into a DAG and allocating registers (not the numba compilation, done once).
    :param kernel_seconds: time spent in the compiled kernel (all threads).
    :param total_seconds: the whole call, cache look-ups and copies included.
    """

    values: np.ndarray
    nonfinite: np.ndarray
    node_evaluations: int
    unique_nodes: int
    cache_hits: int
    compile_seconds: float
    kernel_seconds: float
    total_seconds: float


def _check_count(name: str, value: object, least: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
        raise RewardError(f"{name} must be an integer >= {least}, got {value!r}")


class BatchEvaluator:
    """Evaluates many trees on one fixed data set.

    The samples are sanitised, converted to ``dtype`` and stored input-major (one
    contiguous row per input) once. Each :meth:`evaluate` call hash-conses its trees into
    one DAG, so identical trees and subtrees are computed once, and runs it in one compiled
    kernel that splits the samples into chunks across all cores and keeps every
    intermediate value of a chunk in a small cache-resident scratch buffer. Whole-tree
    results are kept across calls in an LRU cache keyed by :meth:`Tree.prefix`.

    :param X: samples (N, q): one row per sample, the columns are the inputs (obs then act).
    :param dtype: working precision, ``np.float32`` (fast, see the module's note on
        tolerance) or ``np.float64`` (agrees with :func:`evaluate_naive` to about 1e-12).
    :param cache_bytes: memory the whole-tree cache may hold (0 disables it).
    :param threads: threads for the kernel (default: the CPUs this process may use).
    :param chunk: samples per chunk, at least 1 (default: chosen so the scratch fits in L2).
    :raises RewardError: for a bad dtype, ``cache_bytes`` or ``chunk``, or samples that are
        not a numeric 2-D array.
    """

    def __init__(
        self,
        X: np.ndarray,
        dtype: type | np.dtype = np.float32,
        *,
        cache_bytes: int = 256 * 2**20,
        threads: int | None = None,
        chunk: int | None = None,
    ) -> None:
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
            raise RewardError(f"dtype must be float32 or float64, got {self.dtype}")
        # Checked here: a negative value would only fail later, deep in the kernel or the cache.
        _check_count("cache_bytes", cache_bytes, 0)
        if chunk is not None:
            _check_count("chunk", chunk, 1)
        X = _as_samples(X)
        with np.errstate(all="ignore"):
            xs = np.ascontiguousarray(X.T, dtype=np.float64).astype(self.dtype)
        finite = np.isfinite(xs)
        #: (q,) non-finite inputs per column (float32 overflow included), counted per leaf.
        self.input_nonfinite = (~finite).sum(axis=1).astype(np.int64)
        self._xs = np.where(finite, xs, self.dtype.type(SANITISE_VALUE))
        self.n_samples = int(X.shape[0])
        self.n_inputs = int(X.shape[1])
        self._params = _params(self.dtype)
        self._params64 = _params(np.dtype(np.float64))
        self.threads = max(1, int(threads) if threads else _cpu_count())
        self._chunk = chunk
        row_bytes = max(self.n_samples * self.dtype.itemsize, 1)
        self._cache_capacity = int(cache_bytes // row_bytes)
        self._cache: OrderedDict[str, tuple[np.ndarray, int]] = OrderedDict()
        # Prefix word -> token code, and the constant table the codes point into.
        self._codes: dict[str, int] = {}
        self._const_values: list[float] = []
        self._const_bad: list[bool] = []
        self._const_code: dict[tuple[float, bool], int] = {}

    @property
    def inputs(self) -> np.ndarray:
        """The stored samples, sanitised, (q, N) in the working dtype (read-only view)."""
        v = self._xs.view()
        v.flags.writeable = False
        return v

    def clear_cache(self) -> None:
        """Forget every cached whole-tree result."""
        self._cache.clear()

    @property
    def cache_len(self) -> int:
        """Number of trees in the cache."""
        return len(self._cache)

    # -- compiling ---------------------------------------------------------------------

    def _code(self, word: str) -> int:
        tok = token_from_text(word)
        if isinstance(tok, Op):
            code = _OP[tok.name]
        elif isinstance(tok, Var):
            if tok.index >= self.n_inputs:
                raise RewardError(f"the tree reads input s{tok.index} but the samples have {self.n_inputs} input(s)")
            code = _N_OPS + tok.index
        elif isinstance(tok, Const):
            with np.errstate(over="ignore"):
                v = self.dtype.type(tok.value)  # a typed constant beyond float32's range overflows
            key = (float(v), False) if np.isfinite(v) else (SANITISE_VALUE, True)
            if key not in self._const_code:
                self._const_code[key] = len(self._const_values)
                self._const_values.append(key[0])
                self._const_bad.append(key[1])
            code = _N_OPS + self.n_inputs + self._const_code[key]
        else:
            raise RewardError(f"the tree refers to LO tree x{tok.k}; evaluate the HierarchicalReward instead")
        self._codes[word] = code
        return code

    def _compile(self, keys: Sequence[str]) -> _Program:
        get = self._codes.get
        codes: list[int] = []
        starts: list[int] = []
        for key in keys:
            words = key.split(" ")
            tree_codes = list(map(get, words))
            if None in tree_codes:
                tree_codes = [get(w) if w in self._codes else self._code(w) for w in words]
            starts.append(len(codes))
            codes.extend(tree_codes)
        node_op, node_args, table, bad, tok_enc, roots = _hash_cons(
            np.array(codes, dtype=np.int64),
            np.array(starts, dtype=np.int64),
            self.n_inputs,
            _ARITY,
            np.array(self._const_values, dtype=np.float64),
            np.array(self._const_bad, dtype=np.bool_),
            self.dtype == np.float32,
            self._params64,
        )
        prog, in_cols, c_index, n_regs = _lower(node_op, node_args, self.n_inputs, table.shape[0])
        return _Program(
            prog=prog,
            in_cols=in_cols,
            cvals=table[c_index].astype(self.dtype),
            n_regs=int(n_regs),
            const_table=table,
            const_bad=bad,
            tok_enc=tok_enc,
            starts=np.array(starts, dtype=np.int64),
            roots=roots,
        )

    # -- running -----------------------------------------------------------------------

    def _choose_chunk(self, n_regs: int) -> int:
        if self._chunk:
            return int(self._chunk)
        # Scratch of a thread within 512 KiB: resident in this machine's 1 MiB L2 with room
        # for the inputs and outputs streaming through. Then as many chunks as keep every
        # thread equally busy, in multiples of 16 samples (whole vectors).
        fit = max(512 * 1024 // (n_regs * self.dtype.itemsize), 16)
        cap = max(16, min(1024, 1 << (fit.bit_length() - 1)))
        per_thread = -(-self.n_samples // (cap * self.threads))
        chunk = -(-self.n_samples // (per_thread * self.threads))
        return int(max(16, -(-chunk // 16) * 16))

    def _run(self, p: _Program, targets: Iterable[tuple[int, int]], out: np.ndarray) -> tuple[np.ndarray, float]:
        """Fill ``out[row]`` with the value encoded ``enc`` for each ``(enc, row)``; return the
        sanitised count of every node and the kernel time."""
        m = p.prog.shape[0]
        out_rows = np.full(m, -1, dtype=np.int64)
        copies: list[tuple[int, int]] = []
        leaves: list[tuple[int, int]] = []
        for enc, row in targets:
            if enc & 3 == _KIND_NODE:
                k = enc >> 2
                if out_rows[k] < 0:
                    out_rows[k] = row
                else:
                    copies.append((row, int(out_rows[k])))
            else:
                leaves.append((enc, row))
        counts = np.zeros((1, m), dtype=np.int64)
        t0 = time.perf_counter()
        if m and self.n_samples:
            chunk = self._choose_chunk(p.n_regs)
            n_threads = max(1, min(self.threads, -(-self.n_samples // chunk)))
            counts = np.zeros((n_threads, m), dtype=np.int64)
            args = (self._xs, p.in_cols, p.cvals, p.prog, out_rows, self._params, p.n_regs, chunk, out, counts)
            if n_threads == 1:
                _batch_kernel(0, 1, *args)
            else:
                pool = _thread_pool()
                futures = [pool.submit(_batch_kernel, t, n_threads, *args) for t in range(1, n_threads)]
                _batch_kernel(0, n_threads, *args)
                for f in futures:
                    f.result()
        kernel_s = time.perf_counter() - t0
        for row, src in copies:
            out[row] = out[src]
        for enc, row in leaves:
            if enc & 3 == _KIND_INPUT:
                out[row] = self._xs[enc >> 2]
            else:
                out[row] = p.const_table[enc >> 2]
        return counts.sum(axis=0), kernel_s

    def _tree_counts(self, p: _Program, node_counts: np.ndarray) -> np.ndarray:
        kind = p.tok_enc & 3
        idx = p.tok_enc >> 2
        per_token = np.zeros(p.tok_enc.shape[0], dtype=np.int64)
        for k, source in (
            (_KIND_NODE, node_counts),
            (_KIND_INPUT, self.input_nonfinite),
            (_KIND_CONST, p.const_bad.astype(np.int64) * self.n_samples),
        ):
            sel = kind == k
            per_token[sel] = source[idx[sel]]
        return np.add.reduceat(per_token, p.starts)

    def evaluate(self, trees: Iterable[Reward]) -> BatchResult:
        """Evaluate a batch of trees (or hierarchical rewards, flattened) on all samples.

        :param trees: the trees; repeats are computed once.
        :return: a :class:`BatchResult` with values (B, N) and per-tree sanitised counts.
        """
        t0 = time.perf_counter()
        keys = [as_tree(t).prefix() for t in trees]
        n = self.n_samples
        values = np.empty((len(keys), n), dtype=self.dtype)
        nonfinite = np.zeros(len(keys), dtype=np.int64)
        cache = self._cache
        hits = 0
        pending: dict[str, list[int]] = {}
        n_tokens = 0
        for b, key in enumerate(keys):
            entry = cache.get(key)
            if entry is not None:
                cache.move_to_end(key)
                values[b] = entry[0]
                nonfinite[b] = entry[1]
                hits += 1
            else:
                pending.setdefault(key, []).append(b)
            n_tokens += key.count(" ") + 1
        kernel_s = 0.0
        compile_s = 0.0
        unique = 0
        if pending:
            t1 = time.perf_counter()
            p = self._compile(list(pending))
            compile_s = time.perf_counter() - t1
            unique = p.prog.shape[0]
            rows = list(pending.values())
            node_counts, kernel_s = self._run(p, zip(p.roots.tolist(), [r[0] for r in rows], strict=True), values)
            per_tree = self._tree_counts(p, node_counts).tolist()
            for key, tree_rows, count in zip(pending, rows, per_tree, strict=True):
                first = values[tree_rows[0]]
                for b in tree_rows[1:]:
                    values[b] = first
                nonfinite[tree_rows] = count
                if self._cache_capacity:
                    row = first.copy()
                    row.flags.writeable = False
                    cache[key] = (row, count)
            while len(cache) > self._cache_capacity:
                cache.popitem(last=False)
        return BatchResult(
            values=values,
            nonfinite=nonfinite,
            node_evaluations=n_tokens * n,
            unique_nodes=unique,
            cache_hits=hits,
            compile_seconds=compile_s,
            kernel_seconds=kernel_s,
            total_seconds=time.perf_counter() - t0,
        )

    def node_values(self, tree: Reward, indices: Sequence[int] | None = None) -> np.ndarray:
        """Every node's value (branch activations) in one pass, in pre-order.

        :param tree: the tree; a :class:`HierarchicalReward` is flattened, so the rows
            follow ``reward.flatten().tokens``.
        :param indices: token indices to return (default: all, in pre-order).
        :return: (len(indices), N) in the evaluator's dtype; row ``j`` is node
            ``indices[j]`` (``tree.tokens[indices[j]]``, at ``tree.paths[indices[j]]``).
        """
        t = as_tree(tree)
        p = self._compile([t.prefix()])
        wanted = range(len(t)) if indices is None else [int(i) for i in indices]
        if any(not 0 <= i < len(t) for i in wanted):
            raise RewardError(f"node index out of range for a tree of {len(t)} tokens")
        enc = p.tok_enc.tolist()
        out = np.empty((len(wanted), self.n_samples), dtype=self.dtype)
        self._run(p, [(enc[i], j) for j, i in enumerate(wanted)], out)
        return out


# -- the per-step evaluator ------------------------------------------------------------------


class StepEvaluator:
    """One tree compiled for one sample at a time (the per-environment-step path), float64.

    The tree is lowered to a small pre-order program once; each call runs a compiled sweep
    over it into a preallocated buffer: a few microseconds a call, most of it numba's
    argument dispatch. Same semantics as :func:`evaluate_naive`, including sanitising;
    the values agree with it to about 1e-12 relative (libm and numpy may differ in the last
    bit of sin, exp, ...). Not thread-safe: one evaluator per thread.

    :param reward: the tree; a :class:`HierarchicalReward` is flattened.
    """

    def __init__(self, reward: Reward) -> None:
        self.tree = as_tree(reward)
        if self.tree.refs():
            raise RewardError(f"the tree refers to LO tree x{min(self.tree.refs())}; evaluate the HierarchicalReward")
        n = len(self.tree)
        prog = np.zeros((n, 4), dtype=np.int64)
        cv = np.zeros(n, dtype=np.float64)
        for i, tok in enumerate(self.tree.tokens):
            if isinstance(tok, Var):
                prog[i, :2] = (_STEP_VAR, tok.index)
            elif isinstance(tok, Const):
                prog[i, 0] = _STEP_CONST
                cv[i] = tok.value
            else:
                kids = self.tree.children(i)
                # Missing arguments read a valid slot (their own): _op_value ignores them.
                prog[i] = (_OP[tok.name], *kids, *([i] * (3 - len(kids))))
        self._prog = prog
        self._cv = cv
        self._vals = np.zeros(n + 1, dtype=np.float64)
        self._last = self._vals[:-1]
        self._last.flags.writeable = False
        # An array, not the batch kernels' tuple: numba unboxes one array faster than a
        # tuple of eight floats, and this call runs every environment step.
        self._params = np.array(_params(np.dtype(np.float64)), dtype=np.float64)
        used = self.tree.variables()
        #: Fewest inputs a sample must have.
        self.n_inputs = max(used) + 1 if used else 0

    def _x(self, x: np.ndarray) -> np.ndarray:
        if type(x) is not np.ndarray or x.dtype != np.float64 or x.ndim != 1:
            x = np.ascontiguousarray(x, dtype=np.float64)
            # Flattening a batch would evaluate its first q numbers as one sample.
            if x.ndim > 2 or x.ndim == 2 and x.shape[0] != 1:
                raise RewardError(f"a sample is one row (q,) or (1, q) of inputs, got shape {x.shape}")
            x = x.reshape(-1)
        if x.shape[0] < self.n_inputs:
            raise RewardError(f"the tree reads input s{self.n_inputs - 1} but the sample has {x.shape[0]} input(s)")
        # NaN and ±inf inputs go through the kernel's sanitiser at the leaf.
        return x

    def __call__(self, x: np.ndarray) -> float:
        """The reward of one sample.

        :param x: the inputs (q,) of one sample (obs then act); a single row (1, q) is
            accepted too.
        :return: the reward (finite).
        :raises RewardError: if ``x`` has another shape, or too few inputs for the tree.
        """
        return step_kernel(self._prog, self._cv, self._x(x), self._vals, self._params)

    def node_values(self, x: np.ndarray, indices: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        """Every node's value for one sample, in pre-order.

        :param x: the inputs (q,) of one sample.
        :param indices: token indices to return (default: all, in pre-order).
        :return: float64 (len(indices),), entry ``j`` for ``tree.tokens[indices[j]]``; a new
            array.
        """
        step_kernel(self._prog, self._cv, self._x(x), self._vals, self._params)
        if indices is None:
            return self._vals[:-1].copy()
        idx = np.asarray(indices, dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= len(self.tree)):
            raise RewardError(f"node index out of range for a tree of {len(self.tree)} tokens")
        return self._vals[idx]

    @property
    def last_values(self) -> np.ndarray:
        """Every node's value (pre-order) from the last call: a read-only view that the next
        call overwrites, for callers that pick a few nodes per step without copying all."""
        return self._last

    @property
    def nonfinite(self) -> int:
        """Values sanitised during the last call."""
        return int(self._vals[-1])

    @property
    def kernel_args(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(program, constants, values, params)``: the arguments that
        :func:`step_kernel` takes beside the sample, for compiled callers that fuse the
        evaluation into their own per-step kernel (one dispatch instead of two)."""
        return self._prog, self._cv, self._vals, self._params


def compile_step(reward: Reward) -> StepEvaluator:
    """Compile ``reward`` for per-sample evaluation; see :class:`StepEvaluator`."""
    return StepEvaluator(reward)


def evaluate(reward: Reward, X: np.ndarray, dtype: type | np.dtype = np.float64) -> np.ndarray:
    """Reward of every sample: the convenience form of :class:`BatchEvaluator`.

    :param reward: a tree or a hierarchical reward (flattened).
    :param X: samples (N, q).
    :param dtype: working precision; float64 by default (agrees with
        :func:`evaluate_naive` to about 1e-12).
    :return: (N,) in ``dtype``.
    """
    return BatchEvaluator(X, dtype, cache_bytes=0).evaluate([reward]).values[0]


def warm_up(marker: str | os.PathLike[str] | None = None) -> float:
    """Compile (or load from numba's disk cache) the float32 batch kernel and the per-step
    kernel; returns the seconds it took. On a fresh install the batch kernel takes about
    20 s to compile once; ``iil-studio serve`` runs this in a separate process while
    training collects its first transitions, so the first search need not wait for it.

    :param marker: a file to create when done (other processes wait for it).
    """
    start = time.perf_counter()
    X = np.linspace(-1.0, 1.0, 64).reshape(32, 2)
    tree = Tree.from_prefix("add s0 mul s1 s0")
    BatchEvaluator(X).evaluate([tree])
    compile_step(tree)(X[0])
    if marker is not None:
        Path(marker).write_text(f"{time.perf_counter() - start:.2f}\n")
    return time.perf_counter() - start

