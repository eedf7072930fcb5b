"""Text forms of reward trees: the infix printer and parser, and the sympy views.

**Infix text** (:func:`to_infix`, :func:`parse`). ``add``, ``sub``, ``mul`` and ``div``
print as ``+ - * /``; every other operator prints as a call, ``sin(x)``,
``greater_than(torso_height, 1.2)``, ``if_then_else(a, b, c)``. Inputs print by their
:class:`~iil_studio.symbolic.tree.InputSpace` name (``s_j`` without one), references as
``x_k``, constants as ``repr(float)``, the shortest text that reads back to the same float.
``*`` and ``/`` bind tighter than ``+`` and ``-``; all four are left-associative, and the
printer writes exactly the parentheses this needs: ``sub(a, sub(b, c))`` prints
``a - (b - c)``, ``sub(sub(a, b), c)`` prints ``a - b - c``.

**Minus signs.** A ``-`` written directly before a number literal is part of the literal:
``-0.5`` reads as the constant ``Const(-0.5)``, also after an operator (``a - -0.5`` is
``sub(a, Const(-0.5))``, ``a * -2`` is ``mul(a, Const(-2.0))``), and that is how negative
constants print. Every other unary minus is the operator ``neg``, binding tighter than
``*`` and ``/``: ``-x * y`` is ``mul(neg(x), y)`` and ``neg(add(x, y))`` prints
``-(x + y)``, ``neg(neg(x))`` prints ``--x``. ``neg`` of a constant prints in call form, ``neg(0.5)``, so that it never
reads back as a negative constant (``-(0.5)`` also reads as ``neg(0.5)``).

The parser also reads every operator in call form (``add(a, b)``, ``mul(0.5, s3)``),
``a > b`` / ``a < b`` / ``a == b`` for ``greater_than`` / ``smaller_than`` / ``equal_to``
(binding looser than ``+``; they do not chain), and the constants ``pi`` and ``e``. It is
our own tokenizer and precedence-climbing parser: text is never handed to ``eval``.

**Sympy views** (:func:`to_sympy`, :func:`to_latex`, :func:`simplified`,
:func:`equivalent`) show the *unprotected* mathematics of a tree; see :func:`to_sympy`.
They are built node by node, never from text. ``sympy.simplify`` runs in a helper process
that is killed at a deadline, since it has no time limit of its own. Sympy is imported on
first use only, so printing a tree stays cheap.
"""

from __future__ import annotations

import atexit
import contextlib
import difflib
import functools
import math
import operator
import os
import pickle
import queue
import re
import struct
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, BinaryIO, NamedTuple, TypeVar

import numpy as np

from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.operators import EXP_MAX, OPERATORS, PROTECT_EPS, Operator, apply_reference
from iil_studio.symbolic.tree import MAX_DEPTH, Const, InputSpace, Op, Ref, Token, Tree, Var

if TYPE_CHECKING:
    import sympy

_T = TypeVar("_T")


def _fold(tree: Tree, leaf: Callable[[Token], _T], node: Callable[[str, list[_T]], _T]) -> _T:
    # Bottom-up over the reversed prefix tokens with an explicit stack: no recursion, so a
    # tree of any depth can be printed or converted.
    stack: list[_T] = []
    for tok in reversed(tree.tokens):
        if isinstance(tok, Op):
            stack.append(node(tok.name, [stack.pop() for _ in range(tok.arity)]))
        else:
            stack.append(leaf(tok))
    return stack[0]


def _input_name(index: int, inputs: InputSpace | None) -> str:
    return inputs.name(index) if inputs is not None else f"s{index}"


def _check_inputs(inputs: object) -> None:
    # A list of names would half work: list.index raises where InputSpace.index gives None.
    if inputs is not None and not isinstance(inputs, InputSpace):
        raise RewardError(f"inputs must be an InputSpace or None, got {type(inputs).__name__}")


def _usage(op: Operator) -> str:
    return f"{op.name}({', '.join('abc'[: op.arity])})"


# -- printing ----------------------------------------------------------------------------

_ADDITIVE, _MULTIPLICATIVE, _UNARY, _ATOM = 1, 2, 3, 4
_COMPARISON = 0
_SYMBOL_PRECEDENCE = {"+": _ADDITIVE, "-": _ADDITIVE, "*": _MULTIPLICATIVE, "/": _MULTIPLICATIVE}
_SYMBOL_OPERATOR = {op.symbol: op.name for op in OPERATORS.values() if op.symbol}


class _Printed(NamedTuple):
    text: str
    precedence: int
    literal: bool = False


def _print_leaf(tok: Token, inputs: InputSpace | None) -> _Printed:
    if isinstance(tok, Var):
        return _Printed(_input_name(tok.index, inputs), _ATOM)
    if isinstance(tok, Ref):
        return _Printed(f"x{tok.k}", _ATOM)
    # A negative literal is an atom too: the parser folds a '-' before a number into it.
    return _Printed(repr(tok.value), _ATOM, literal=True)


def _print_node(name: str, args: list[_Printed]) -> _Printed:
    symbol = OPERATORS[name].symbol
    if symbol is not None:
        precedence = _SYMBOL_PRECEDENCE[symbol]
        left, right = args
        # Left-associative: only a right operand of equal precedence needs parentheses.
        lt = left.text if left.precedence >= precedence else f"({left.text})"
        rt = right.text if right.precedence > precedence else f"({right.text})"
        return _Printed(f"{lt} {symbol} {rt}", precedence)
    if name == "neg" and not args[0].literal:
        child = args[0]
        return _Printed("-" + (child.text if child.precedence >= _UNARY else f"({child.text})"), _UNARY)
    return _Printed(f"{name}({', '.join(a.text for a in args)})", _ATOM)


def to_infix(tree: Tree, inputs: InputSpace | None = None) -> str:
    """Print ``tree`` as readable infix text that :func:`parse` reads back to the same tree.

    :param tree: the tree to print.
    :param inputs: names for the inputs; without it input ``j`` prints as ``s{j}``, and so
        does an input beyond ``inputs.size``.
    :return: the text, e.g. ``"greater_than(torso_height, 1.2) * (x1 - -0.5)"``.
    :raises RewardError: if ``inputs`` is neither an InputSpace nor None.
    """
    _check_inputs(inputs)
    return _fold(tree, lambda tok: _print_leaf(tok, inputs), _print_node).text


# -- tokenizer ---------------------------------------------------------------------------

_NUMBER_RE = re.compile(r"(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_NUMBER_RUN_RE = re.compile(r"[A-Za-z0-9_.]+")  # what a malformed number runs on into
_IDENT_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_VAR_NAME_RE = re.compile(r"s([0-9]+)")
_REF_NAME_RE = re.compile(r"x([0-9]+)")
_NAMED_CONSTANTS = {"pi": math.pi, "e": math.e}
_NON_FINITE_NAMES = {"inf", "infinity", "nan"}
#: Deepest nesting :func:`parse` reads: each level of a printed tree adds at most one
#: (a call's arguments, a parenthesised operand or a sign), so every tree :class:`Tree`
#: accepts prints to text that parses back.
_MAX_NESTING = MAX_DEPTH
#: Python frames to allow the parser per nesting level: it uses at most four (measured on
#: ``s0 - (s0 - ...)``, the deepest shape), one more to spare.
_FRAMES_PER_LEVEL = 5

_PUNCTUATION = {"+": "op", "-": "op", "*": "op", "/": "op", "(": "(", ")": ")", ",": ","}
_COMPARISONS = {">": "greater_than", "<": "smaller_than", "==": "equal_to"}
_LOGIC_HINT = "use and(a, b), or(a, b) or if_then_else(a, b, c)"
# Checked longest first, before the single characters they start with.
_UNSUPPORTED = {
    "**": "'**' (power) is not in the reward language; use n2(a) for a squared",
    ">=": "'>=' is not in the reward language; use greater_than(a, b) ('a > b')",
    "<=": "'<=' is not in the reward language; use smaller_than(a, b) ('a < b')",
    "!=": "'!=' is not in the reward language; use sub(1, equal_to(a, b))",
    "&&": f"'&&' is not in the reward language; {_LOGIC_HINT}",
    "||": f"'||' is not in the reward language; {_LOGIC_HINT}",
    "^": "'^' (power) is not in the reward language; use n2(a) for a squared",
    "=": "'=' is not an operator; write '==' or equal_to(a, b) to compare",
    "&": f"'&' is not in the reward language; {_LOGIC_HINT}",
    "|": f"'|' is not in the reward language; {_LOGIC_HINT}; abs(a) for |a|",
    "!": f"'!' is not in the reward language; {_LOGIC_HINT}",
}
_OPERATOR_ALIASES = {
    "pow": "n2",
    "square": "n2",
    "sq": "n2",
    "ln": "log",
    "negate": "neg",
    "minimum": "min",
    "maximum": "max",
    "fabs": "abs",
    "reciprocal": "inv",
    "recip": "inv",
    "if": "if_then_else",
    "ite": "if_then_else",
    "where": "if_then_else",
    "gt": "greater_than",
    "lt": "smaller_than",
    "less_than": "smaller_than",
    "eq": "equal_to",
}


@dataclass(frozen=True, slots=True)
class _Tok:
    kind: str  # "num", "name", "op", "cmp", "(", ")", ",", "end"
    text: str
    pos: int
    value: float = 0.0


def _describe(tok: _Tok) -> str:
    if tok.kind == "end":
        return "the end of the expression"
    if tok.kind == "num":
        return f"number {tok.text}"
    if tok.kind == "name":
        return f"name {tok.text!r}"
    return f"'{tok.text}'"


def _bad_number(text: str, start: int, number_end: int) -> RewardError:
    number, rest = text[start:number_end], _NUMBER_RUN_RE.match(text, number_end).group()
    message = f"malformed number {number + rest!r}"
    if _IDENT_RE.fullmatch(rest) and rest[0] not in "eE":
        message += f"; write {number} * {rest} to multiply"
    return RewardError(message, position=start, expected="a number such as 2, 0.5, .5 or 1e-3")


def _tokenize(text: str) -> list[_Tok]:
    toks: list[_Tok] = []
    i, n = 0, len(text)
    while i < n:
        ch = text[i]
        if ch.isspace():
            i += 1
        elif m := _NUMBER_RE.match(text, i):
            if _NUMBER_RUN_RE.match(text, m.end()):
                raise _bad_number(text, i, m.end())
            toks.append(_Tok("num", m.group(), i, float(m.group())))
            i = m.end()
        elif m := _IDENT_RE.match(text, i):
            toks.append(_Tok("name", m.group(), i))
            i = m.end()
        elif text.startswith("==", i) or ch in "<>" and not text.startswith((">=", "<="), i):
            width = 2 if ch == "=" else 1
            toks.append(_Tok("cmp", text[i : i + width], i))
            i += width
        elif bad := next((s for s in _UNSUPPORTED if text.startswith(s, i)), None):
            raise RewardError(_UNSUPPORTED[bad], position=i, expected="an operator: + - * / > < ==")
        elif ch in _PUNCTUATION:
            toks.append(_Tok(_PUNCTUATION[ch], ch, i))
            i += 1
        else:
            raise RewardError(
                f"unexpected character {ch!r}", position=i, expected="a number, a name, an operator or a parenthesis"
            )
    toks.append(_Tok("end", "", n))
    return toks


# -- parser ------------------------------------------------------------------------------

_Node = tuple[Token, ...]


class _Parser:
    """Precedence climbing over :func:`_tokenize`'s tokens; a node is its pre-order tokens."""

    def __init__(self, text: str, inputs: InputSpace | None, max_ref: int) -> None:
        self.toks = _tokenize(text)
        self.i = 0
        self.inputs = inputs
        self.max_ref = max_ref
        # The whole expression is level 0: each parenthesis, call or sign it is nested in
        # adds one, so "(" * 200 + "s0" + ")" * 200 is 200 levels deep.
        self.depth = -1

    @property
    def tok(self) -> _Tok:
        return self.toks[self.i]

    def advance(self) -> _Tok:
        tok = self.toks[self.i]
        self.i += 1
        return tok

    def parse(self) -> _Node:
        if self.tok.kind == "end":
            raise RewardError("empty expression", position=0, expected="an expression")
        node = self.expression(_COMPARISON)
        tok = self.tok
        if tok.kind == "end":
            return node
        expected = "an operator or the end of the expression"
        if tok.kind == ")":
            raise RewardError("unbalanced ')': there is no '(' for it to close", position=tok.pos, expected=expected)
        if tok.kind == ",":
            raise RewardError("',' outside the arguments of a call", position=tok.pos, expected=expected)
        raise RewardError(
            f"unexpected {_describe(tok)} after a complete expression (an operator missing?)",
            position=tok.pos,
            expected=expected,
        )

    @staticmethod
    def _precedence(tok: _Tok) -> int | None:
        if tok.kind == "op":
            return _SYMBOL_PRECEDENCE[tok.text]
        return _COMPARISON if tok.kind == "cmp" else None

    def expression(self, min_precedence: int) -> _Node:
        left = self.unary()
        while (precedence := self._precedence(self.tok)) is not None and precedence >= min_precedence:
            op_tok = self.advance()
            # One level up for the right operand makes every binary operator left-associative.
            right = self.expression(precedence + 1)
            name = _COMPARISONS[op_tok.text] if op_tok.kind == "cmp" else _SYMBOL_OPERATOR[op_tok.text]
            left = (Op(name), *left, *right)
            if op_tok.kind == "cmp" and self.tok.kind == "cmp":
                raise RewardError(
                    "comparisons do not chain ('a < b < c'); combine them with and(a < b, b < c)",
                    position=self.tok.pos,
                    expected="an arithmetic operator or the end of the comparison",
                )
        return left

    def unary(self) -> _Node:
        # Every nesting (parentheses, call arguments, signs) passes through here, so this
        # bounds the parser's recursion well inside Python's limit.
        self.depth += 1
        try:
            if self.depth > _MAX_NESTING:
                raise RewardError(
                    f"expression nested more than {_MAX_NESTING} levels deep",
                    position=self.tok.pos,
                    expected="fewer nested parentheses, calls or signs",
                )
            tok = self.tok
            if tok.kind == "op" and tok.text == "-":
                self.advance()
                if self.tok.kind == "num":
                    return (self.constant(self.advance(), negative=True),)
                return (Op("neg"), *self.unary())
            return self.primary()
        finally:
            self.depth -= 1

    def primary(self) -> _Node:
        tok = self.advance()
        if tok.kind == "num":
            return (self.constant(tok, negative=False),)
        if tok.kind == "name":
            if self.tok.kind == "(":
                return self.call(tok)
            return (self.leaf(tok),)
        if tok.kind == "(":
            inner = self.expression(_COMPARISON)
            if self.tok.kind != ")":
                raise self.unclosed(tok, "'('", "')'")
            self.advance()
            return inner
        if tok.kind == "end":
            message = "the expression ends where an operand is missing"
        elif tok.kind in (")", ","):
            message = f"an operand is missing before '{tok.text}'"
        else:
            message = f"{_describe(tok)} cannot start an expression"
        raise RewardError(message, position=tok.pos, expected="an expression")

    def unclosed(self, open_tok: _Tok, what: str, expected: str) -> RewardError:
        tok = self.tok
        if tok.kind == "end":
            message = f"missing ')' to close the {what} at position {open_tok.pos}"
        else:
            message = f"unexpected {_describe(tok)} inside the {what} at position {open_tok.pos}"
        return RewardError(message, position=tok.pos, expected=expected)

    def call(self, name_tok: _Tok) -> _Node:
        op = self.operator(name_tok)
        open_tok = self.advance()
        args: list[_Node] = []
        starts: list[int] = []
        if self.tok.kind != ")":
            while True:
                starts.append(self.tok.pos)
                args.append(self.expression(_COMPARISON))
                if self.tok.kind == ")":
                    break
                if self.tok.kind != ",":
                    raise self.unclosed(open_tok, f"call '{op.name}('", "',' or ')'")
                self.advance()
        close = self.advance()
        if len(args) != op.arity:
            plural = "s" if op.arity != 1 else ""
            too_many = len(args) > op.arity
            raise RewardError(
                f"{op.name} takes {op.arity} argument{plural}, got {len(args)}: write {_usage(op)}",
                position=starts[op.arity] if too_many else close.pos,
                expected="')'" if too_many else "',' and another argument",
            )
        return (Op(op.name), *(t for arg in args for t in arg))

    def is_leaf_name(self, name: str) -> bool:
        return (
            (self.inputs is not None and self.inputs.index(name) is not None)
            or bool(_VAR_NAME_RE.fullmatch(name) or _REF_NAME_RE.fullmatch(name))
            or name in _NAMED_CONSTANTS
        )

    def operator(self, tok: _Tok) -> Operator:
        name = tok.text
        if name in OPERATORS:
            return OPERATORS[name]
        expected = "an operator name such as add, sin or greater_than"
        if self.is_leaf_name(name):
            raise RewardError(
                f"{name!r} is not an operator and cannot be called; write {name} * (...) to multiply",
                position=tok.pos,
                expected=expected,
            )
        close = [_OPERATOR_ALIASES[name]] if name in _OPERATOR_ALIASES else []
        close += difflib.get_close_matches(name, OPERATORS, n=3, cutoff=0.6)
        hint = f"; did you mean {' or '.join(map(repr, dict.fromkeys(close)))}?" if close else ""
        raise RewardError(f"unknown operator {name!r}{hint}", position=tok.pos, expected=expected)

    def leaf(self, tok: _Tok) -> Token:
        name = tok.text
        if name in OPERATORS:
            op = OPERATORS[name]
            raise RewardError(
                f"operator {name!r} is used as a variable; it needs its arguments: {_usage(op)}",
                position=tok.pos,
                expected="'(' after the operator name",
            )
        if self.inputs is not None and (j := self.inputs.index(name)) is not None:
            return Var(j)
        if m := _REF_NAME_RE.fullmatch(name):
            return self.reference(int(m.group(1)), tok)
        if m := _VAR_NAME_RE.fullmatch(name):
            if self.inputs is None:
                return Var(int(m.group(1)))
            size = self.inputs.size
            listed = f"s0..s{size - 1}" if size else "none"
            raise RewardError(
                f"input {name} is out of range: there are {size} inputs ({listed})",
                position=tok.pos,
                expected="an input name",
            )
        if name in _NAMED_CONSTANTS:
            return Const(_NAMED_CONSTANTS[name])
        if name.lower() in _NON_FINITE_NAMES:
            raise RewardError(
                f"non-finite constant {name!r}: constants must be finite numbers",
                position=tok.pos,
                expected="a finite number",
            )
        raise self.unknown_name(tok)

    def reference(self, k: int, tok: _Tok) -> Ref:
        if k == 0:
            raise RewardError("LO references start at x1, not x0", position=tok.pos, expected="x1 or higher")
        if k > self.max_ref:
            if self.max_ref == 0:
                message = f"LO reference {tok.text} is only allowed in a HI tree with K LO trees (x1..xK); none here"
                expected = "an input name or a number"
            else:
                message = (
                    f"LO reference {tok.text} is out of range: this HI tree has K={self.max_ref} "
                    f"LO trees (x1..x{self.max_ref})"
                )
                expected = f"x1..x{self.max_ref}"
            raise RewardError(message, position=tok.pos, expected=expected)
        return Ref(k)

    def unknown_name(self, tok: _Tok) -> RewardError:
        refs = [f"x{k}" for k in range(1, self.max_ref + 1)]
        if self.inputs is None:
            close = difflib.get_close_matches(tok.text, [*_NAMED_CONSTANTS, *refs], n=3, cutoff=0.6)
            message = f"unknown name {tok.text!r}: without input names, inputs are written s0, s1, ..."
        else:
            defaults = [f"s{j}" for j in range(self.inputs.size)]
            candidates = [*self.inputs.names, *defaults, *refs, *_NAMED_CONSTANTS]
            close = difflib.get_close_matches(tok.text, candidates, n=3, cutoff=0.6)
            message = f"unknown input name {tok.text!r}"
            if not close:
                message += f"; the inputs are {', '.join(self.inputs.names[:12])}"
                message += ", ..." if self.inputs.size > 12 else ""
        if close:
            message += f"; did you mean {' or '.join(map(repr, close))}?"
        return RewardError(message, position=tok.pos, expected="an input name, a number or an operator call")

    def constant(self, tok: _Tok, *, negative: bool) -> Const:
        if not math.isfinite(tok.value):
            raise RewardError(
                f"number {tok.text} is too large for a finite float64 constant",
                position=tok.pos,
                expected="a finite number",
            )
        return Const(-tok.value if negative else tok.value)


def parse(text: str, inputs: InputSpace | None = None, *, max_ref: int = 0) -> Tree:
    """Read a tree from infix or call-form text; the inverse of :func:`to_infix`.

    Accepts ``+ - * /``, unary minus, parentheses, ``a > b``, ``a < b``, ``a == b``, every
    operator in call form (``greater_than(torso_height, 1.2)``), numbers (``2``, ``0.5``,
    ``.5``, ``1e-3``), ``pi`` and ``e``, input names of ``inputs``, ``s_j`` and references
    ``x_k``. Whitespace is ignored, nesting (parentheses, calls, signs) may go 200 levels
    deep, as deep as a tree may be. The function is pure: nothing is changed.

    :param text: the expression.
    :param inputs: the input names; with it ``s_j`` must satisfy ``j < inputs.size``,
        without it any ``s_j`` is accepted and no other input name is.
    :param max_ref: largest LO reference ``x_k`` allowed (the K of a HI tree; 0: none).
    :return: the tree.
    :raises RewardError: for malformed text, with ``position`` (0-based character offset)
        and ``expected`` set; also if ``inputs`` is neither an InputSpace nor None, or
        ``max_ref`` is not an integer.
    """
    if not isinstance(text, str):
        raise RewardError(f"an expression must be text, got {type(text).__name__}", position=0, expected="a string")
    _check_inputs(inputs)
    try:
        k = operator.index(max_ref)
    except TypeError:
        raise RewardError(f"max_ref must be an integer (0: no LO references), got {type(max_ref).__name__}") from None
    try:
        return Tree(_Parser(text, inputs, max(k, 0)).parse())
    except RecursionError:
        pass  # deep text and a caller deep in the stack: parse again with room (pure, so safe)
    try:
        with _stack_room(_FRAMES_PER_LEVEL * (min(_nesting_bound(text), _MAX_NESTING) + 2)):
            return Tree(_Parser(text, inputs, max(k, 0)).parse())
    except RecursionError:
        # Only reachable if another thread lowered the limit while this one parsed.
        raise RewardError("expression nested too deeply", position=0, expected="a shallower expression") from None


def _nesting_bound(text: str) -> int:
    # Every nesting level opens with "(" or a sign.
    return text.count("(") + text.count("-")


@contextlib.contextmanager
def _stack_room(frames: int) -> Iterator[None]:
    """Run the body with at least ``frames`` Python frames below the recursion limit.

    The parser recurses a few frames per nesting level, so text 200 levels deep needs about
    800: near the default limit of 1000 when the caller (a test runner, a GUI callback) is
    itself some frames deep. Python 3.11+ runs Python-to-Python calls without growing the
    C stack, so raising the limit by that much is safe; it is put back afterwards unless
    another thread changed it meanwhile. :func:`parse` asks for it only after a first try
    ran out of stack, since counting the caller's frames costs a few microseconds.
    """
    depth, frame = 0, sys._getframe()
    while frame is not None:
        depth, frame = depth + 1, frame.f_back
    limit = sys.getrecursionlimit()
    if depth + frames <= limit:
        yield
        return
    raised = depth + frames
    sys.setrecursionlimit(raised)
    try:
        yield
    finally:
        if sys.getrecursionlimit() == raised:
            sys.setrecursionlimit(limit)


# -- sympy views ---------------------------------------------------------------------------

#: Seconds that :func:`simplified` and :func:`equivalent` allow ``sympy.simplify`` by default.
SIMPLIFY_TIMEOUT_S = 2.0
_MAX_EXPANDED_TERMS = 2000
_MAX_RATIONAL_BITS = 4096
_SCREEN_POINTS = 256
_SCREEN_TOLERANCE = 1e-6


def _iverson_evaluate(cls, condition):
    import sympy

    if condition is sympy.true:
        return sympy.S.One
    if condition is sympy.false:
        return sympy.S.Zero
    return None


@functools.cache
def _iverson() -> type:
    import sympy

    class Iverson(sympy.Function):
        """Iverson bracket ``[c]``: 1 where the condition ``c`` holds, else 0."""

        nargs = 1
        is_real = True

        # sympy.Function's automatic-evaluation hook (nothing to do with Python's eval).
        eval = classmethod(_iverson_evaluate)

        def _latex(self, printer, exp=None):
            text = rf"\left[{printer._print(self.args[0])}\right]"
            return f"{text}^{{{exp}}}" if exp is not None else text

        def _sympystr(self, printer):
            return f"[{printer._print(self.args[0])}]"

    return Iverson


def _protected(x: sympy.Expr) -> bool:
    # A protected threshold can be applied exactly when the argument is a plain number.
    return bool(x.is_Number and x.is_finite and abs(x) <= PROTECT_EPS)


@functools.cache
def _sympy_rules() -> dict[str, Callable[..., sympy.Expr]]:
    import sympy

    iverson = _iverson()
    one, zero = sympy.S.One, sympy.S.Zero

    def truth(x: sympy.Expr) -> sympy.Basic:
        # A logic operator's result is true exactly when its condition holds.
        return x.args[0] if isinstance(x, iverson) else sympy.Gt(x, zero)

    def branchwise(f: Callable[[sympy.Expr], sympy.Expr], x: sympy.Expr) -> sympy.Expr:
        # A protected operator applied directly to a logic value is applied to each branch,
        # so that the 0 branch gets the protected value instead of zoo (log([c]) is 0).
        # Deeper folding (1 / |[c] - 1|) costs too much time on large trees.
        if isinstance(x, iverson):
            x = sympy.Piecewise((one, x.args[0]), (zero, True))
        if isinstance(x, sympy.Piecewise):
            return sympy.Piecewise(*[(f(e), c) for e, c in x.args])
        return f(x)

    return {
        "add": lambda a, b: a + b,
        "sub": lambda a, b: a - b,
        "mul": lambda a, b: a * b,
        "div": lambda a, b: branchwise(lambda d: one if _protected(d) else a / d, b),
        "cos": sympy.cos,
        "sin": sympy.sin,
        "tan": sympy.tan,
        "exp": lambda a: sympy.exp(sympy.Integer(int(EXP_MAX)) if a.is_Number and a.is_finite and a > EXP_MAX else a),
        "log": lambda a: branchwise(lambda x: zero if _protected(x) else sympy.log(sympy.Abs(x)), a),
        "sqrt": lambda a: sympy.sqrt(sympy.Abs(a)),
        "n2": lambda a: a**2,
        "neg": lambda a: -a,
        "abs": sympy.Abs,
        "tanh": sympy.tanh,
        "inv": lambda a: branchwise(lambda x: one if _protected(x) else one / x, a),
        "min": sympy.Min,
        "max": sympy.Max,
        "dist": lambda a, b: sympy.Abs(a - b),
        "div_by_10": lambda a: a / 10,
        "mult_by_10": lambda a: 10 * a,
        "binom": lambda a: a * (a - 1) / 2,
        "is_negative": lambda a: iverson(sympy.Lt(a, zero)),
        "is_positive": lambda a: iverson(truth(a)),
        "greater_than": lambda a, b: iverson(sympy.Gt(a, b)),
        "smaller_than": lambda a, b: iverson(sympy.Lt(a, b)),
        "equal_to": lambda a, b: iverson(sympy.Eq(a, b)),
        "or": lambda a, b: iverson(sympy.Or(truth(a), truth(b))),
        "and": lambda a, b: iverson(sympy.And(truth(a), truth(b))),
        "if_then_else": lambda a, b, c: sympy.Piecewise((a, truth(c)), (b, True)),
    }


def _bounded(x: sympy.Expr) -> sympy.Expr:
    import sympy

    # Exact numbers double in size with every n2 or binom: n2 applied 35 times to 0.1 is
    # a rational with 2**35 digits. A number grown past the bound continues as a float.
    if x.is_Rational and max(x.p.bit_length(), x.q.bit_length()) > _MAX_RATIONAL_BITS:
        return sympy.Float(x, 30)
    return x


def _sympy_number(value: float, exact: bool) -> sympy.Expr:
    import sympy

    if exact:
        # The decimal the user sees (0.1 is 1/10), not the binary float's expansion.
        return sympy.Rational(repr(value))
    if value.is_integer() and abs(value) < 1e15:
        return sympy.Integer(int(value))
    # From the float, not its text: Float("1e+300") would carry 1000 bits of precision.
    return sympy.Float(value)


@contextlib.contextmanager
def _sympy_depth(tree: Tree) -> Iterator[None]:
    # Sympy builds, prints and simplifies by recursion, several frames per level: a tree
    # well within MAX_DEPTH (log nested 100 deep) can exhaust Python's stack inside it.
    try:
        yield
    except RecursionError:
        raise RewardError(f"the tree is nested too deeply for sympy (height {tree.height})") from None


def _sympy_leaf(tok: Token, inputs: InputSpace | None, exact: bool) -> sympy.Expr:
    import sympy

    if isinstance(tok, Var):
        return sympy.Symbol(_input_name(tok.index, inputs), real=True)
    if isinstance(tok, Ref):
        return sympy.Symbol(f"x{tok.k}", real=True)
    return _sympy_number(tok.value, exact)


def to_sympy(tree: Tree, inputs: InputSpace | None = None, *, exact: bool = True) -> sympy.Expr:
    """The mathematics of ``tree`` as a sympy expression, built node by node (no text is parsed).

    The sympy form shows the *unprotected* mathematics: the protected thresholds of
    ``div``, ``inv`` and ``log`` and the cap of ``exp`` are not represented (they are applied
    only where the argument is a plain number), ``sqrt(a)`` is ``sqrt(|a|)`` and ``log(a)``
    is ``log(|a|)``. Logic operators become Iverson brackets ``[a > b]`` (a sympy function
    that is 1 where its condition holds, else 0; ``equal_to`` becomes ``[a = b]``, its
    tolerance not represented), ``and``/``or`` test their arguments for truth (``> 0``), and
    ``if_then_else(a, b, c)`` is ``Piecewise((a, c > 0), (b, True))``. Inputs are real
    symbols named as in ``inputs`` (else ``s_j``), references are real symbols ``x_k``.

    :param tree: the tree.
    :param inputs: names for the input symbols.
    :param exact: constants as exact rationals of their decimal text (``0.1`` is ``1/10``),
        for algebra; ``False``: as floats, for display.
    :return: the expression; sympy's automatic canonicalisation has been applied, so
        ``add(s0, s0)`` is already ``2*s0``.
    :raises RewardError: if the tree is nested too deeply for sympy, or ``inputs`` is
        neither an InputSpace nor None.
    """
    import sympy

    _check_inputs(inputs)
    rules = _sympy_rules()

    def node(name: str, args: list[sympy.Expr]) -> sympy.Expr:
        args = [_bounded(a) for a in args]
        try:
            return rules[name](*args)
        except (TypeError, ValueError):
            # Min/Max raise where sympy cannot order two numbers too close to tell apart
            # (exp(1e-300) - 1 and 0), comparisons where a value is not real (zoo):
            # such a node stays unevaluated.
            with sympy.evaluate(False):
                return rules[name](*args)

    with _sympy_depth(tree):
        return _fold(tree, lambda tok: _sympy_leaf(tok, inputs, exact), node)


def _latex_name(name: str) -> str | None:
    # Single letters with digits (s0, x1) get sympy's subscripts; longer names stay upright.
    if re.fullmatch(r"[A-Za-z]\d*", name):
        return None
    return r"\mathrm{" + name.replace("_", r"\_") + "}"


def _latex(expr: sympy.Basic) -> str:
    import sympy

    names = {s: n for s in expr.free_symbols if (n := _latex_name(s.name)) is not None}
    return sympy.latex(expr, symbol_names=names)


def to_latex(tree: Tree, inputs: InputSpace | None = None) -> str:
    """LaTeX of the mathematics of ``tree`` (see :func:`to_sympy`), for display.

    Constants show as floats (``0.1``, ``1.0 \\cdot 10^{-300}``); input names of more than
    one letter show upright with escaped underscores (``\\mathrm{torso\\_height}``), ``s0``
    and ``x1`` as ``s_{0}`` and ``x_{1}``.

    :param tree: the tree.
    :param inputs: names for the inputs.
    :return: the LaTeX string (without surrounding ``$``).
    :raises RewardError: if the tree is nested too deeply for sympy.
    """
    with _sympy_depth(tree):
        return _latex(to_sympy(tree, inputs, exact=False))


def _to_piecewise(expr: sympy.Basic) -> sympy.Basic:
    import sympy

    # Piecewise is what sympy's simplification understands.
    return expr.replace(_iverson(), lambda c: sympy.Piecewise((1, c), (0, True)))


def _from_piecewise(expr: sympy.Basic) -> sympy.Basic:
    import sympy

    iverson = _iverson()

    def is_bracket(e: sympy.Basic) -> bool:
        return (
            isinstance(e, sympy.Piecewise)
            and len(e.args) == 2
            and e.args[0].expr == 1
            and e.args[1].expr == 0
            and e.args[1].cond is sympy.true
        )

    return expr.replace(is_bracket, lambda e: iverson(e.args[0].cond))


def _expansion_is_small(expr: sympy.Basic) -> bool:
    # Whether `expand` stays small: the number of terms of every subexpression once
    # multiplied out, each function call counted as one term. n2 chains reach a**(2**35)
    # in 40 tokens, and (a + ... + j)**32 has 3e8 terms.
    import sympy

    limit = _MAX_EXPANDED_TERMS
    memo: dict[sympy.Basic, int] = {}

    def terms(e: sympy.Basic) -> int:
        if e in memo:
            return memo[e]
        if isinstance(e, sympy.Add):
            n = sum(terms(a) for a in e.args)
        elif isinstance(e, sympy.Mul):
            n = math.prod(terms(a) for a in e.args)
        elif isinstance(e, sympy.Pow) and e.exp.is_Integer:
            k, t = abs(int(e.exp)), terms(e.base)
            n = 1 if t == 1 else limit + 1 if k > 64 else math.comb(min(t, limit + 1) + k - 1, k)
        else:
            n = 1
        memo[e] = n = min(n, limit + 1)
        return n

    return all(terms(e) <= limit for e in sympy.preorder_traversal(expr))


def _cheap_simplify(expr: sympy.Basic) -> sympy.Basic:
    import sympy

    try:
        # Logic stays in Iverson brackets here: expand treats them as atoms, whereas
        # folding them into Piecewise multiplies out every combination of conditions.
        expanded = sympy.expand(expr)
    except Exception:
        # sympy raises assorted errors on valid input (comparisons with zoo, "not
        # comparable", recursion); the unexpanded form is still right.
        return expr
    return expanded if sympy.count_ops(expanded) < sympy.count_ops(expr) else expr


def _full_simplify_job(prefixes: tuple[str, ...], names: tuple[str, ...] | None) -> sympy.Basic:
    # Runs in the helper process: sympy.simplify of the first tree (minus the second, if
    # given), in Piecewise form, which unlike the Iverson class can be pickled.
    import sympy

    inputs = InputSpace(names) if names is not None else None
    exprs = [to_sympy(Tree.from_prefix(p), inputs) for p in prefixes]
    expr = exprs[0] - exprs[1] if len(exprs) == 2 else exprs[0]
    return sympy.simplify(_to_piecewise(expr))


_WORKER_JOBS: dict[str, Callable[..., object]] = {"simplify": _full_simplify_job}
_WORKER_CODE = "from iil_studio.symbolic.text import _serve_worker; _serve_worker()"
_WORKER_START_TIMEOUT_S = 60.0


def _write_frame(stream: BinaryIO, payload: bytes) -> None:
    stream.write(struct.pack(">Q", len(payload)) + payload)
    stream.flush()


def _read_frame(stream: BinaryIO) -> bytes | None:
    header = stream.read(8)
    if len(header) < 8:
        return None
    size = struct.unpack(">Q", header)[0]
    payload = stream.read(size)
    return payload if len(payload) == size else None  # cut short: the process was killed


def _serve_worker() -> None:
    """The helper process's loop: read a pickled job from stdin, write its pickled result."""
    import sympy  # noqa: F401 - imported before the ready signal, so start-up is not charged to a job

    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # a stray print must not corrupt the protocol
    _write_frame(out, pickle.dumps((True, "ready")))
    while (frame := _read_frame(sys.stdin.buffer)) is not None:
        job, args = pickle.loads(frame)
        try:
            reply = pickle.dumps((True, _WORKER_JOBS[job](*args)))
        except Exception as exc:
            reply = pickle.dumps((False, repr(exc)))
        _write_frame(out, reply)


class _Worker:
    """A helper process for ``sympy.simplify``, which has no time limit of its own: a job
    past its deadline is abandoned by killing the process (a new one takes the next job)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._proc: subprocess.Popen[bytes] | None = None
        self._replies: queue.Queue[tuple[bool, object] | None] = queue.Queue()
        self._ready = False
        self._unavailable = False

    @staticmethod
    def _read(stream: BinaryIO, replies: queue.Queue[tuple[bool, object] | None]) -> None:
        with stream:  # closed here, not in stop(): closing a stream under a blocked read races
            while (frame := _read_frame(stream)) is not None:
                replies.put(pickle.loads(frame))
        replies.put(None)

    def _spawn(self) -> None:
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", _WORKER_CODE],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
                env=env,
            )
        except OSError:
            self._unavailable = True
            return
        self._ready = False
        self._replies = queue.Queue()
        threading.Thread(target=self._read, args=(self._proc.stdout, self._replies), daemon=True).start()

    def _wait_ready(self) -> bool:
        try:
            self._ready = self._replies.get(timeout=_WORKER_START_TIMEOUT_S) == (True, "ready")
        except queue.Empty:
            pass
        if not self._ready:
            # A helper that cannot start here will not start on the next try either.
            self._unavailable = True
            self.stop()
        return self._ready

    def stop(self) -> None:
        """End the helper process, if one runs."""
        if self._proc is not None:
            self._proc.kill()
            self._proc.wait()
            self._proc.stdin.close()
            self._proc = None

    def run(self, job: str, args: tuple[object, ...], timeout: float) -> object | None:
        """The job's result, or ``None`` when it failed, ran past ``timeout`` seconds, or no
        helper process can be started here."""
        with self._lock:
            if self._proc is not None and self._proc.poll() is not None:
                self.stop()
            if self._proc is None and not self._unavailable:
                self._spawn()
            if self._unavailable or not (self._ready or self._wait_ready()):
                return None
            try:
                _write_frame(self._proc.stdin, pickle.dumps((job, args)))
                reply = self._replies.get(timeout=timeout)
            except (OSError, queue.Empty):
                reply = None
            if reply is None:
                # Past its deadline, or dead: a fresh helper starts now, so that it is ready
                # for the next job.
                self.stop()
                self._spawn()
                return None
            ok, value = reply
            return value if ok else None


_WORKER = _Worker()
atexit.register(_WORKER.stop)


def _simplify(tree: Tree, inputs: InputSpace | None, timeout: float, minus: Tree | None = None) -> sympy.Basic:
    import sympy

    expr = to_sympy(tree, inputs) - (to_sympy(minus, inputs) if minus is not None else 0)
    if not _expansion_is_small(expr):
        return expr
    cheap = _cheap_simplify(expr)
    if timeout <= 0 or cheap.is_Number:
        return cheap
    prefixes = (tree.prefix(),) if minus is None else (tree.prefix(), minus.prefix())
    full = _WORKER.run("simplify", (prefixes, inputs.names if inputs is not None else None), timeout)
    if not isinstance(full, sympy.Basic):
        return cheap
    full = _from_piecewise(full)
    return full if sympy.count_ops(full) <= sympy.count_ops(cheap) else cheap


def simplified(tree: Tree, inputs: InputSpace | None = None, *, timeout: float = SIMPLIFY_TIMEOUT_S) -> sympy.Expr:
    """A simplified sympy expression equal to the mathematics of ``tree`` (see :func:`to_sympy`).

    First a cheap pipeline in this process: sympy's automatic canonicalisation, then
    ``expand`` where that shortens the expression. Then ``sympy.simplify``, which has no
    time limit of its own (seconds to minutes on some 12-token trees), in a helper process
    that is killed after ``timeout`` seconds; the shorter result wins. Nothing is expanded
    or simplified when multiplying out would produce more than 2000 terms (``n2`` chains
    reach ``a**(2**35)`` in 40 tokens). Constants are exact rationals (``mul(0.5, s0)``
    gives ``s0/2``).

    :param tree: the tree.
    :param inputs: names for the input symbols.
    :param timeout: seconds allowed for ``sympy.simplify`` (the helper's start-up is not
        counted); ``0``: the cheap pipeline only.
    :return: the expression, logic shown as Iverson brackets where the result allows.
    :raises RewardError: if the tree is nested too deeply for sympy.
    """
    with _sympy_depth(tree):
        return _simplify(tree, inputs, timeout)


def simplified_infix(tree: Tree, inputs: InputSpace | None = None, *, timeout: float = SIMPLIFY_TIMEOUT_S) -> str:
    """:func:`simplified` as sympy's text, e.g. ``"2*s0"`` for ``add(s0, s0)``.

    This is sympy's notation (``**``, ``Abs``, ``Piecewise``, ``[s0 > 1]`` for a logic
    result), for reading only: it is not the reward language and :func:`parse` does not
    read it.

    :param tree: the tree.
    :param inputs: names for the input symbols.
    :param timeout: seconds allowed for ``sympy.simplify``; ``0``: the cheap pipeline only.
    :return: the text.
    :raises RewardError: if the tree is nested too deeply for sympy.
    """
    with _sympy_depth(tree):
        return str(simplified(tree, inputs, timeout=timeout))


def _sample_values(tree: Tree, columns: dict[Token, np.ndarray]) -> np.ndarray:
    def leaf(tok: Token) -> np.ndarray:
        return np.full(_SCREEN_POINTS, tok.value) if isinstance(tok, Const) else columns[tok]

    return _fold(tree, leaf, lambda name, args: apply_reference(name, *args))


def _differ_at_samples(a: Tree, b: Tree) -> bool:
    # The operators' exact (protected) float64 semantics at random points: fast, never
    # fails, and what a reward really computes. Two differing points are required, so that
    # one point on a protected threshold or a rounding difference decides nothing.
    rng = np.random.default_rng(20240611)
    leaves = sorted({t for t in (*a.tokens, *b.tokens) if isinstance(t, (Var, Ref))}, key=repr)
    columns = {t: rng.uniform(-3.0, 3.0, _SCREEN_POINTS) for t in leaves}
    va, vb = _sample_values(a, columns), _sample_values(b, columns)
    differ = np.abs(va - vb) > _SCREEN_TOLERANCE * (1.0 + np.abs(va) + np.abs(vb))
    return int(differ.sum()) >= 2


def equivalent(a: Tree, b: Tree, *, timeout: float = SIMPLIFY_TIMEOUT_S) -> bool | None:
    """Whether two trees compute the same reward, decided by sampling and sympy.

    ``False`` when the trees differ, under the operators' exact (protected) semantics, at
    two or more of 256 fixed random points with inputs and references in ``[-3, 3]``.
    Otherwise ``True`` when sympy proves their mathematics (see :func:`to_sympy`) equal:
    the canonical forms cancel (``mul(s0, 2.0)`` and ``add(s0, s0)``), or the difference
    simplifies to 0 as in :func:`simplified`. The proof is of the unprotected forms, so
    ``mul(s0, inv(s0))`` counts as equivalent to ``1.0`` although the two differ where
    ``|s0| <= 0.001``, a region the sampling rarely meets.

    :param a: one tree.
    :param b: the other; inputs ``s_j`` and references ``x_k`` are compared by index.
    :param timeout: seconds allowed for ``sympy.simplify``; ``0``: the cheap pipeline only.
    :return: ``True`` (proven equal), ``False`` (shown different) or ``None`` (equal at
        every sample, but no proof found in time, or the trees too deep for sympy).
    """
    if a == b:
        return True
    if _differ_at_samples(a, b):
        return False
    try:
        difference = _simplify(a, None, timeout, minus=b)
    except (RewardError, RecursionError):
        return None  # too deep for sympy: no proof either way
    return True if difference == 0 else None
