"""Tests of the infix printer and parser and of the sympy views (iil_studio.symbolic.text)."""

from __future__ import annotations

import itertools
import math
import re
import sys
import time

import numpy as np
import pytest
import sympy
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.operators import OPERATOR_NAMES, OPERATORS, apply_reference
from iil_studio.symbolic.text import (
    equivalent,
    parse,
    simplified,
    simplified_infix,
    to_infix,
    to_latex,
    to_sympy,
)
from iil_studio.symbolic.tree import MAX_DEPTH, Const, InputSpace, Op, Ref, Tree, Var

NAMES = InputSpace(("torso_height", "torso_angle", "speed"))
P = Tree.from_prefix

# -- strategies ------------------------------------------------------------------------------

REALISTIC_NAMES = (
    "torso_height",
    "torso_angle",
    "thigh_speed",
    "foot_contact",
    "v",
    "E",
    "x",
    "s",
    "s_1",
    "xx1",
    "x1a",
)
SPECIAL_CONSTANTS = (
    0.0,
    0.1,
    0.5,
    1.0,
    10.0,
    -0.5,
    -1.0,
    1e-300,
    -1e-300,
    1e300,
    -1e300,
    5e-324,
    1.7976931348623157e308,
)
SPECIAL_CONSTANTS += (1e16, 123456.789, 1 / 3, 2.5e-05, -7.0)

constants = st.one_of(st.sampled_from(SPECIAL_CONSTANTS), st.floats(allow_nan=False, allow_infinity=False))


@st.composite
def input_spaces(draw: st.DrawFn) -> InputSpace:
    n = draw(st.integers(1, 6))
    identifiers = st.one_of(
        st.sampled_from(REALISTIC_NAMES), st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,7}", fullmatch=True)
    )
    names = draw(st.lists(identifiers, min_size=n, max_size=n, unique=True))
    names = [f"s{j}" if draw(st.booleans()) else name for j, name in enumerate(names)]
    try:
        return InputSpace(tuple(names))
    except RewardError:  # a drawn name clashed with a reserved word or another input
        return InputSpace.default(n)


def trees(n_inputs: int, n_refs: int, max_leaves: int = 12) -> st.SearchStrategy[Tree]:
    leaves = [st.builds(Var, st.integers(0, n_inputs - 1)), st.builds(Const, constants)]
    if n_refs:
        leaves.append(st.builds(Ref, st.integers(1, n_refs)))
    leaf = st.one_of(leaves).map(lambda tok: (tok,))

    def extend(children: st.SearchStrategy[tuple]) -> st.SearchStrategy[tuple]:
        def node(name: str) -> st.SearchStrategy[tuple]:
            args = st.tuples(*[children] * OPERATORS[name].arity)
            return args.map(lambda parts: (Op(name), *itertools.chain.from_iterable(parts)))

        return st.sampled_from(OPERATOR_NAMES).flatmap(node)

    return st.recursive(leaf, extend, max_leaves=max_leaves).map(Tree)


@st.composite
def named_trees(draw: st.DrawFn) -> tuple[Tree, InputSpace, int]:
    inputs = draw(input_spaces())
    k = draw(st.integers(0, 3))
    return draw(trees(inputs.size, k)), inputs, k


FAST = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# -- round trips ---------------------------------------------------------------------------


@FAST
@given(named_trees())
def test_infix_round_trip_with_input_names(case: tuple[Tree, InputSpace, int]) -> None:
    tree, inputs, k = case
    assert parse(to_infix(tree, inputs), inputs, max_ref=k) == tree


@FAST
@given(st.integers(0, 3).flatmap(lambda k: st.tuples(trees(8, k), st.just(k))))
def test_infix_round_trip_with_default_names(case: tuple[Tree, int]) -> None:
    tree, k = case
    text = to_infix(tree)
    assert parse(text, max_ref=k) == tree
    assert parse(text, InputSpace.default(8), max_ref=k) == tree
    assert str(tree) == text


@settings(max_examples=200, deadline=None)
@given(trees(8, 3))
def test_prefix_round_trip(tree: Tree) -> None:
    again = Tree.from_prefix(tree.prefix())
    assert again == tree
    assert parse(to_infix(again), max_ref=3) == tree


def _grouping_parentheses(text: str) -> list[tuple[int, int]]:
    pairs, stack = [], []
    for i, ch in enumerate(text):
        if ch == "(":
            stack.append(i)
        elif ch == ")":
            start = stack.pop()
            if start == 0 or not re.match(r"[A-Za-z0-9_]", text[start - 1]):
                pairs.append((start, i))
    return pairs


@settings(max_examples=200, deadline=None)
@given(trees(4, 0, max_leaves=8))
def test_printer_writes_no_redundant_parentheses(tree: Tree) -> None:
    text = to_infix(tree)
    for start, end in _grouping_parentheses(text):
        without = text[:start] + text[start + 1 : end] + text[end + 1 :]
        try:
            assert parse(without) != tree, f"parentheses at {start} in {text!r} are redundant"
        except RewardError:
            pass  # removing them made the text unreadable, so they were needed


# -- printing ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "prefix, text",
    [
        ("add s0 add s1 s2", "s0 + (s1 + s2)"),
        ("add add s0 s1 s2", "s0 + s1 + s2"),
        ("sub s0 sub s1 s2", "s0 - (s1 - s2)"),
        ("sub sub s0 s1 s2", "s0 - s1 - s2"),
        ("sub s0 add s1 s2", "s0 - (s1 + s2)"),
        ("add s0 sub s1 s2", "s0 + (s1 - s2)"),
        ("mul add s0 s1 s2", "(s0 + s1) * s2"),
        ("add mul s0 s1 s2", "s0 * s1 + s2"),
        ("add s0 mul s1 s2", "s0 + s1 * s2"),
        ("div s0 mul s1 s2", "s0 / (s1 * s2)"),
        ("mul s0 div s1 s2", "s0 * (s1 / s2)"),
        ("div div s0 s1 s2", "s0 / s1 / s2"),
        ("neg s0", "-s0"),
        ("neg add s0 s1", "-(s0 + s1)"),
        ("neg mul s0 s1", "-(s0 * s1)"),
        ("mul neg s0 s1", "-s0 * s1"),
        ("neg neg s0", "--s0"),
        ("neg 0.5", "neg(0.5)"),
        ("neg -0.5", "neg(-0.5)"),
        ("sub 0.5 -0.5", "0.5 - -0.5"),
        ("sub s0 neg s1", "s0 - -s1"),
        ("mul s0 -2.0", "s0 * -2.0"),
        ("add -0.5 s0", "-0.5 + s0"),
        ("mul 1e-300 1e+300", "1e-300 * 1e+300"),
        ("mul 0.1 s0", "0.1 * s0"),
        ("max s0 min s1 s2", "max(s0, min(s1, s2))"),
        ("sin add s0 s1", "sin(s0 + s1)"),
        ("abs neg s0", "abs(-s0)"),
        ("n2 sub s0 s1", "n2(s0 - s1)"),
        ("if_then_else s0 s1 greater_than s2 0.5", "if_then_else(s0, s1, greater_than(s2, 0.5))"),
        ("add x1 x2", "x1 + x2"),
    ],
)
def test_printing(prefix: str, text: str) -> None:
    assert to_infix(P(prefix)) == text
    assert parse(text, max_ref=2) == P(prefix)


def test_printing_uses_input_names() -> None:
    assert to_infix(P("greater_than s0 1.2"), NAMES) == "greater_than(torso_height, 1.2)"
    assert to_infix(P("mul s1 sub s2 s5"), NAMES) == "torso_angle * (speed - s5)"  # s5 is beyond the names


# -- parsing -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, prefix",
    [
        ("greater_than(torso_height, 1.2)", "greater_than s0 1.2"),
        ("if_then_else(torso_height, torso_angle, speed)", "if_then_else s0 s1 s2"),
        ("add(torso_height, speed)", "add s0 s2"),
        ("mul(0.5, s2)", "mul 0.5 s2"),
        ("torso_height+torso_angle*speed", "add s0 mul s1 s2"),
        ("(torso_height + torso_angle) * speed", "mul add s0 s1 s2"),
        ("s0 - s1 - s2", "sub sub s0 s1 s2"),
        ("s0 / s1 / s2", "div div s0 s1 s2"),
        ("-speed", "neg s2"),
        ("-0.5", "-0.5"),
        ("- 0.5", "-0.5"),
        ("-(0.5)", "neg 0.5"),
        ("(-0.5)", "-0.5"),
        ("--speed", "neg neg s2"),
        ("speed - -0.5", "sub s2 -0.5"),
        ("speed*-speed", "mul s2 neg s2"),
        ("1e-3", "0.001"),
        (".5", "0.5"),
        ("5.", "5.0"),
        ("2", "2.0"),
        ("1E+2", "100.0"),
        ("speed > 1", "greater_than s2 1.0"),
        ("speed < 1", "smaller_than s2 1.0"),
        ("speed == 1", "equal_to s2 1.0"),
        ("speed + 1 > torso_height * 2", "greater_than add s2 1.0 mul s0 2.0"),
        ("(speed > 1) < 2", "smaller_than greater_than s2 1.0 2.0"),
        ("max(speed > 1, s0)", "max greater_than s2 1.0 s0"),
        ("  speed\t+\n torso_height  ", "add s2 s0"),
        ("((speed))", "s2"),
        ("neg(-0.5)", "neg -0.5"),
        ("x2 * s1", "mul x2 s1"),
    ],
)
def test_parsing(text: str, prefix: str) -> None:
    assert parse(text, NAMES, max_ref=2) == P(prefix)


def test_parsing_named_constants_and_default_names() -> None:
    assert parse("pi") == Tree((Const(math.pi),))
    assert parse("e * s9") == Tree((Op("mul"), Const(math.e), Var(9)))


ERROR_CASES = [
    # (text, max_ref, position, a phrase of the message)
    ("", 0, 0, "empty expression"),
    ("   ", 0, 0, "empty expression"),
    ("speed +", 0, 7, "ends where an operand is missing"),
    ("-", 0, 1, "ends where an operand is missing"),
    ("(speed", 0, 6, "missing ')' to close the '(' at position 0"),
    ("speed + (1", 0, 10, "missing ')'"),
    ("speed)", 0, 5, "unbalanced ')'"),
    ("max(speed, 1", 0, 12, "missing ')' to close the call 'max('"),
    ("max(speed 1)", 0, 10, "unexpected number 1 inside the call 'max('"),
    ("max(speed, 1, 2)", 0, 14, "max takes 2 arguments, got 3"),
    ("sin(speed, 1)", 0, 11, "sin takes 1 argument, got 2"),
    ("max(speed)", 0, 9, "max takes 2 arguments, got 1"),
    ("max()", 0, 4, "max takes 2 arguments, got 0"),
    ("if_then_else(1, 2)", 0, 17, "if_then_else takes 3 arguments, got 2"),
    ("max(speed,)", 0, 10, "an operand is missing before ')'"),
    ("max(, speed)", 0, 4, "an operand is missing before ','"),
    ("()", 0, 1, "an operand is missing before ')'"),
    ("foo(1)", 0, 0, "unknown operator 'foo'"),
    ("1 + sinn(speed)", 0, 4, "did you mean 'sin'"),
    ("greater_thn(speed, 1)", 0, 0, "did you mean 'greater_than'"),
    ("pow(speed, 2)", 0, 0, "did you mean 'n2'"),
    ("torso_heigth + 1", 0, 0, "did you mean 'torso_height'"),
    ("2 * velocity", 0, 4, "unknown input name 'velocity'"),
    ("sin + 1", 0, 0, "operator 'sin' is used as a variable"),
    ("2 * max", 0, 4, "operator 'max' is used as a variable"),
    ("torso_height(1)", 0, 0, "'torso_height' is not an operator"),
    ("1.2.3", 0, 0, "malformed number '1.2.3'"),
    ("2speed", 0, 0, "write 2 * speed"),
    ("1e", 0, 0, "malformed number '1e'"),
    ("1e400", 0, 0, "too large"),
    ("-1e400 + speed", 0, 1, "too large"),
    ("inf", 0, 0, "non-finite constant 'inf'"),
    ("nan * speed", 0, 0, "non-finite constant 'nan'"),
    ("s7", 0, 0, "input s7 is out of range: there are 3 inputs"),
    ("x1 + 1", 0, 0, "only allowed in a HI tree with K"),
    ("speed * x3", 2, 8, "x3 is out of range: this HI tree has K=2"),
    ("x0", 2, 0, "start at x1"),
    ("speed speed", 0, 6, "after a complete expression"),
    ("1 2", 0, 2, "after a complete expression"),
    ("speed + * 2", 0, 8, "'*' cannot start an expression"),
    ("* speed", 0, 0, "'*' cannot start an expression"),
    ("speed $ 1", 0, 6, "unexpected character '$'"),
    ("speed ** 2", 0, 6, "power"),
    ("speed ^ 2", 0, 6, "power"),
    ("speed >= 1", 0, 6, "'>='"),
    ("speed = 1", 0, 6, "'=='"),
    ("speed && 1", 0, 6, "and(a, b)"),
    ("!speed", 0, 0, "'!'"),
    ("speed < 1 < 2", 0, 10, "do not chain"),
    ("speed, 1", 0, 5, "',' outside"),
    ("(" * 250 + "speed" + ")" * 250, 0, 201, "nested more than 200 levels"),
]


@pytest.mark.parametrize("text, max_ref, position, phrase", ERROR_CASES)
def test_malformed_text(text: str, max_ref: int, position: int, phrase: str) -> None:
    around = P("add s0 mul 0.5 neg s2")
    before = (around.tokens, around.prefix(), NAMES.names)
    with pytest.raises(RewardError) as info:
        parse(text, NAMES, max_ref=max_ref)
    error = info.value
    assert phrase in error.message
    assert error.position == position
    assert error.expected
    assert f"at position {position}" in str(error)
    # Parsing is pure: the tree next to the failing parse and the input space are untouched.
    assert (around.tokens, around.prefix(), NAMES.names) == before
    assert parse(to_infix(around, NAMES), NAMES) == around


@FAST
@given(st.lists(st.sampled_from([*"()+-*/,.<>=!^&| 0123456789eE_sx", "speed", "max", "sin", "é"])).map("".join))
def test_parse_fails_only_with_reward_error(text: str) -> None:
    try:
        tree = parse(text, NAMES, max_ref=2)
    except RewardError as error:
        assert error.position is not None and 0 <= error.position <= len(text)
        assert error.expected
    else:
        assert parse(to_infix(tree, NAMES), NAMES, max_ref=2) == tree


def test_malformed_text_without_input_names() -> None:
    with pytest.raises(RewardError, match="without input names") as info:
        parse("velocity + 1")
    assert info.value.position == 0


def test_parse_rejects_non_text() -> None:
    with pytest.raises(RewardError, match="must be text"):
        parse(3)  # type: ignore[arg-type]


def test_inputs_must_be_an_input_space() -> None:
    # A list of names half works through list.index; it is refused whatever the text.
    for call in (
        lambda: parse("a + c", ["a", "b"]),  # type: ignore[arg-type]
        lambda: parse("b", ["a", "b"]),  # type: ignore[arg-type]
        lambda: parse("s0", ("a", "b")),  # type: ignore[arg-type]
        lambda: to_infix(P("add s0 0.5"), ["a"]),  # type: ignore[arg-type]
        lambda: to_sympy(P("add s0 0.5"), ["a"]),  # type: ignore[arg-type]
    ):
        with pytest.raises(RewardError, match="inputs must be an InputSpace or None, got (list|tuple)"):
            call()


def test_max_ref_must_be_an_integer() -> None:
    with pytest.raises(RewardError, match="max_ref must be an integer .*got NoneType"):
        parse("x1", max_ref=None)  # type: ignore[arg-type]
    assert parse("x1", max_ref=np.int64(1)) == P("x1")


def test_parse_reads_exactly_200_nested_levels() -> None:
    for opening, closing, height in (("(", ")", 0), ("sin(", ")", 200), ("-", "", 200)):
        assert parse(opening * 200 + "s0" + closing * 200).height == height
        with pytest.raises(RewardError, match="nested more than 200 levels"):
            parse(opening * 201 + "s0" + closing * 201)
    deep = P("sin " * 100 + "s0")
    assert parse(to_infix(deep)) == deep


def _deep_in_stack(frames: int, call):
    # Runs ``call`` with ``frames`` more Python frames below it, as a caller deep in a
    # test runner or a GUI callback would.
    return call() if frames == 0 else _deep_in_stack(frames - 1, call)


@pytest.mark.parametrize("prefix", [
    "sin " * MAX_DEPTH + "s0",
    "neg " * MAX_DEPTH + "s0",
    "sub s0 " * MAX_DEPTH + "s1",  # s0 - (s0 - (...)): the most frames per level
    "greater_than s0 " * MAX_DEPTH + "s1",
    "mul s0 " * MAX_DEPTH + "-0.5",
    "neg mul s0 " * (MAX_DEPTH // 2) + "s1",
])
def test_every_tree_as_deep_as_allowed_prints_to_text_that_parses_back(prefix: str) -> None:
    # Trees may be MAX_DEPTH deep; their text must read back, even from a caller 300
    # frames deep, and the recursion limit must be as it was afterwards.
    tree = P(prefix)
    assert tree.height == MAX_DEPTH
    limit = sys.getrecursionlimit()
    assert _deep_in_stack(300, lambda: parse(to_infix(tree))) == tree
    assert sys.getrecursionlimit() == limit


# -- sympy views ---------------------------------------------------------------------------

s0, s1, s2 = sympy.symbols("s0 s1 s2", real=True)


def _leaf_tree(name: str) -> Tree:
    return Tree((Op(name), *[Var(j) for j in range(OPERATORS[name].arity)]))


@pytest.mark.parametrize("name", OPERATOR_NAMES)
def test_sympy_form_matches_reference_semantics(name: str) -> None:
    # A point where no protected threshold applies and no two inputs are equal.
    point = {s0: sympy.Rational(7, 10), s1: sympy.Rational(-13, 10), s2: sympy.Rational(21, 10)}
    expr = to_sympy(_leaf_tree(name))
    expected = apply_reference(name, *[np.array([float(v)]) for v in point.values()][: OPERATORS[name].arity])
    assert float(expr.xreplace(point)) == pytest.approx(float(expected[0]))
    assert to_latex(_leaf_tree(name))


def test_sympy_canonical_form_and_protection_of_plain_numbers() -> None:
    assert to_sympy(P("add s0 s0")) == 2 * s0
    assert to_sympy(P("mul 0.1 s0")) == s0 / 10
    assert to_sympy(P("div s0 0.0")) == 1
    assert to_sympy(P("div s0 sub s1 s1")) == 1
    assert to_sympy(P("inv 0.0005")) == 1
    assert to_sympy(P("log 0.0")) == 0
    assert to_sympy(P("log greater_than s0 1.0")) == 0  # log 1 = 0 and log 0 is protected
    assert to_sympy(P("exp 100.0")) == sympy.exp(80)
    x1 = sympy.Symbol("x1", real=True)
    assert to_sympy(P("if_then_else s0 x1 greater_than s1 0.0")) == sympy.Piecewise((s0, s1 > 0), (x1, True))


def test_sympy_form_keeps_undecidable_nodes_unevaluated() -> None:
    # sympy's Max raises on exp(1e-300) - 1 against 0: too close to order.
    expr = to_sympy(P("max sub exp 1e-300 1.0 0.0"))
    assert isinstance(expr, sympy.Max)
    assert to_latex(P("max sub exp 1e-300 1.0 0.0")) == "0"  # as floats, exp(1e-300) is 1


def test_sympy_form_of_explosive_trees_is_quick() -> None:
    start = time.perf_counter()
    to_sympy(Tree((Op("n2"),) * 35 + (Const(0.1),)))  # exactly: a rational with 2**35 digits
    simplified(Tree((Op("n2"),) * 35 + (Op("add"), Var(0), Var(1))))
    simplified(Tree((Op("n2"),) * 5 + (Op("add"),) * 9 + tuple(Var(j) for j in range(10))))
    assert time.perf_counter() - start < 5.0


def test_trees_too_deep_for_sympy_give_a_reward_error() -> None:
    # Within MAX_DEPTH, but sympy's recursion exhausts Python's stack (RecursionError before).
    deep = P("log " * 199 + "s0")
    for view in (to_sympy, to_latex, simplified, simplified_infix):
        with pytest.raises(RewardError, match="nested too deeply for sympy"):
            view(deep)
    with pytest.raises(RewardError, match="nested too deeply for sympy"):
        simplified_infix(P("log " * 100 + "s0"), timeout=0)  # sympy's printer fails here
    # Equal at every sample (log reads |a|), and no proof can be tried.
    assert equivalent(deep, P("log " * 199 + "neg s0"), timeout=0) is None


def test_show_describes_a_tree_too_deep_for_sympy() -> None:
    from iil_studio.symbolic.show import describe

    text = describe(P("log " * 199 + "s0"), NAMES)
    assert "latex:      (not attempted: the tree is nested too deeply for sympy (height 199))" in text
    assert "simplified: (not attempted: the tree is nested too deeply for sympy" in text
    assert "tokens 200, height 199" in text


@settings(max_examples=60, deadline=None)
@given(trees(3, 2))
def test_sympy_views_accept_every_tree(tree: Tree) -> None:
    assert isinstance(to_sympy(tree), sympy.Basic)
    assert isinstance(to_latex(tree, NAMES), str)


@pytest.mark.parametrize(
    "prefix, pieces",
    [
        ("greater_than s0 1.2", [r"\mathrm{torso\_height}", r"\left[", r"> 1.2", r"\right]"]),
        ("div s0 s2", [r"\frac{\mathrm{torso\_height}}{\mathrm{speed}}"]),
        ("sqrt s2", [r"\sqrt{\left|{\mathrm{speed}}\right|}"]),
        ("log s2", [r"\log{\left(\left|{\mathrm{speed}}\right| \right)}"]),
        ("if_then_else s0 s1 s2", [r"\begin{cases}", r"\mathrm{speed} > 0"]),
        ("and greater_than s0 1.0 is_positive s1", [r"\wedge", r"\mathrm{torso\_angle} > 0"]),
        ("mul 1e-300 x1", [r"10^{-300}", "x_{1}"]),
        ("min s5 0.5", ["\\min", "s_{5}", "0.5"]),
        ("n2 s1", [r"\mathrm{torso\_angle}^{2}"]),
    ],
)
def test_latex(prefix: str, pieces: list[str]) -> None:
    latex = to_latex(P(prefix), NAMES)
    for piece in pieces:
        assert piece in latex


def test_simplification() -> None:
    assert simplified(P("add s0 s0")) == 2 * s0
    assert simplified_infix(P("add s0 s0")) == "2*s0"
    assert simplified_infix(P("mul 0.5 s1"), NAMES) == "torso_angle/2"
    square = P("sub n2 add s0 s1 add n2 s0 add mul 2.0 mul s0 s1 n2 s1")  # (a+b)^2 - (a^2 + 2ab + b^2)
    assert simplified(square, timeout=0) == 0
    assert simplified(P("add n2 sin s0 n2 cos s0"), timeout=30) == 1
    assert simplified_infix(P("greater_than s0 1.0")) == "[s0 > 1]"
    assert simplified_infix(P("mul greater_than s0 1.0 s1")) == "Piecewise((s1, s0 > 1), (0, True))"


def test_equivalence() -> None:
    assert equivalent(P("mul s0 2.0"), P("add s0 s0")) is True
    assert equivalent(P("div s0 s0"), P("1.0")) is True
    assert equivalent(P("greater_than s0 s1"), P("smaller_than s1 s0")) is True
    assert equivalent(P("sub x1 neg x2"), P("add x2 x1")) is True
    assert equivalent(P("add n2 sin s0 n2 cos s0"), P("1.0"), timeout=30) is True
    assert equivalent(P("sin s0"), P("cos s0")) is False
    assert equivalent(P("s0"), P("s1")) is False
    # Equal in the unprotected mathematics, different where the divisor is 0 (s0 <= 0).
    assert equivalent(P("div s1 greater_than s0 0.0"), P("mul s1 inv greater_than s0 0.0")) is False
    # Equal at every sample, but the cheap pipeline alone proves nothing.
    assert equivalent(P("add n2 sin s0 n2 cos s0"), P("1.0"), timeout=0) is None
