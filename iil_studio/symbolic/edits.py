"""The edits a person makes in the reward editor, their records, history and diffs.

Every edit takes a reward, a :class:`Target` (which tree of the reward), a node path and
the edit's arguments, and returns an :class:`EditResult`: a *new* validated reward and
an :class:`EditRecord`. Rewards are immutable, so the reward given is never changed; an
edit that breaks a rule raises :class:`~iil_studio.symbolic.errors.RewardError`
``"cannot <edit> at <target> <path>: <rule broken>"`` and yields nothing.

Targets are written ``"tree"`` (a flat reward), ``"hi"`` (the HI tree of a hierarchical
reward) and ``"lo:k"`` (LO tree ``x_k``, 1-based like the references). Paths are tuples
or their :func:`~iil_studio.symbolic.tree.format_path` text (``"root.1.0"``).

The edits:

* :func:`set_constant` — a constant leaf gets a new finite value.
* :func:`change_operator` — an operator becomes another of the same arity
  (:func:`compatible_operators` lists the choices; logic operators only in HI/flat trees).
* :func:`replace_subtree` — the branch at a path becomes a typed expression.
* :func:`prune` — the branch at a path is removed; see :func:`prune` for what takes its
  place.
* :func:`wrap` — the branch at a path becomes an argument of a new operator, e.g. a new
  term ``add(branch, 0.5 * s1)``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from typing import Any, Literal

from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.files import check_tree, decode_reward, encode_reward, flat_rules, validate_reward
from iil_studio.symbolic.operators import OPERATOR_NAMES, OPERATORS, get_operator
from iil_studio.symbolic.text import parse, to_infix
from iil_studio.symbolic.tree import (
    Const,
    HierarchicalReward,
    InputSpace,
    Op,
    Path,
    Ref,
    Reward,
    Token,
    Tree,
    TreeRules,
    Var,
    as_tree,
    format_path,
    parse_path,
)

# -- targets and paths ------------------------------------------------------------------


@dataclass(frozen=True)
class Target:
    """Which tree of a reward an edit addresses.

    :param tree: ``"tree"`` (the only tree of a flat reward), ``"hi"`` or ``"lo"``.
    :param k: for ``"lo"``, the 1-based LO tree (``x_k``); 0 otherwise.
    """

    tree: Literal["tree", "hi", "lo"]
    k: int = 0

    def __post_init__(self) -> None:
        if self.tree not in ("tree", "hi", "lo"):
            raise RewardError(f"unknown target {self.tree!r}; expected 'tree', 'hi' or 'lo:k'")
        if self.tree == "lo":
            if isinstance(self.k, bool) or not isinstance(self.k, int) or self.k < 1:
                raise RewardError(f"LO target needs k >= 1 (lo:1 is x1), got {self.k!r}")
        elif self.k != 0:
            raise RewardError(f"target {self.tree!r} takes no index, got k={self.k!r}")

    @classmethod
    def parse(cls, text: str) -> Target:
        """``"tree"``, ``"hi"`` or ``"lo:k"`` → :class:`Target`."""
        text = text.strip()
        if text in ("tree", "hi"):
            return cls(text)  # type: ignore[arg-type]
        head, sep, k = text.partition(":")
        if head == "lo" and sep and re.fullmatch(r"[0-9]+", k):
            return cls("lo", int(k))
        raise RewardError(f"malformed target {text!r}; expected 'tree', 'hi' or 'lo:k' such as 'lo:2'")

    @classmethod
    def coerce(cls, target: Target | str) -> Target:
        """A :class:`Target` as is, or a string parsed with :meth:`parse`."""
        if isinstance(target, Target):
            return target
        if isinstance(target, str):
            return cls.parse(target)
        raise RewardError(f"a target is a Target or a string such as 'hi', got {type(target).__name__}")

    def __str__(self) -> str:
        return f"lo:{self.k}" if self.tree == "lo" else self.tree


def targets(reward: Reward) -> list[Target]:
    """Every tree of ``reward``: ``[tree]`` or ``[hi, lo:1, ..., lo:K]``."""
    if isinstance(reward, HierarchicalReward):
        return [Target("hi"), *(Target("lo", k) for k in range(1, len(reward.lo) + 1))]
    return [Target("tree")]


def _check_target(reward: Reward, target: Target) -> None:
    if not isinstance(reward, (Tree, HierarchicalReward)):
        raise RewardError(f"a reward is a Tree or a HierarchicalReward, got {type(reward).__name__}")
    if isinstance(reward, HierarchicalReward):
        if target.tree == "tree":
            raise RewardError(f"the reward is hierarchical; address 'hi' or 'lo:1'..'lo:{len(reward.lo)}', not 'tree'")
        if target.tree == "lo" and target.k > len(reward.lo):
            raise RewardError(f"the reward has {len(reward.lo)} LO tree(s); there is no {target}")
    elif target.tree != "tree":
        raise RewardError(f"the reward is a single tree; address 'tree', not {str(target)!r}")


def get_tree(reward: Reward, target: Target | str) -> Tree:
    """The tree of ``reward`` that ``target`` addresses.

    :raises RewardError: if the reward has no such tree.
    """
    t = Target.coerce(target)
    _check_target(reward, t)
    if isinstance(reward, HierarchicalReward):
        return reward.hi if t.tree == "hi" else reward.lo[t.k - 1]
    return reward


def constant_at(reward: Reward, key: str) -> float | None:
    """The value of the constant at ``key`` (``"lo:3/root.0.0"``, a lock's key), or ``None``
    where the reward holds no constant there (no such tree or node, or another kind of node)."""
    target, _, path = str(key).partition("/")
    try:
        node = get_tree(reward, target).subtree(_as_path(path))
    except (RewardError, IndexError, KeyError, ValueError):
        return None
    if len(node) == 1 and isinstance(node.tokens[0], Const):
        return float(node.tokens[0].value)
    return None


def _n_inputs(reward: Reward, inputs: InputSpace | None) -> int | None:
    if isinstance(reward, HierarchicalReward) and reward.n_inputs is not None:
        return reward.n_inputs
    return inputs.size if inputs is not None else None


def tree_rules(reward: Reward, target: Target | str, inputs: InputSpace | None = None) -> TreeRules:
    """The rules the tree at ``target`` must keep (HI: logic and refs allowed; LO: neither;
    flat: logic but no refs), with the input range of ``inputs`` or the reward.

    :raises RewardError: if the reward has no such tree.
    """
    t = Target.coerce(target)
    _check_target(reward, t)
    n = _n_inputs(reward, inputs)
    if isinstance(reward, HierarchicalReward):
        rules = reward.hi_rules if t.tree == "hi" else reward.lo_rules(t.k)
        return replace(rules, n_inputs=n)
    return flat_rules(n)


def put_tree(reward: Reward, target: Target | str, tree: Tree, inputs: InputSpace | None = None) -> Reward:
    """A new reward with the tree at ``target`` replaced by ``tree``, validated.

    :raises RewardError: naming the tree, path and rule if ``tree`` breaks the target's rules.
    """
    t = Target.coerce(target)
    check_tree(tree_rules(reward, t, inputs), tree)
    if isinstance(reward, HierarchicalReward):
        return reward.with_hi(tree) if t.tree == "hi" else reward.with_lo(t.k, tree)
    return tree


def _as_path(path: Path | str) -> Path:
    if isinstance(path, str):
        return parse_path(path)
    try:
        p = tuple(path)
    except TypeError:
        raise RewardError(f"a node path is a tuple of child positions or text like 'root.1.0', got {path!r}") from None
    if not all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in p):
        raise RewardError(f"malformed node path {p!r}; child positions are non-negative integers")
    return p


def describe_token(tok: Token, inputs: InputSpace | None = None) -> str:
    """A token in words, for messages: ``"operator 'sin'"``, ``"input torso_height"``, ..."""
    if isinstance(tok, Op):
        return f"operator {tok.name!r}"
    if isinstance(tok, Var):
        return f"input {inputs.name(tok.index) if inputs else f's{tok.index}'}"
    if isinstance(tok, Ref):
        return f"reference x{tok.k}"
    return f"constant {tok.value!r}"


# -- records ----------------------------------------------------------------------------

EditKind = Literal["set_constant", "change_operator", "replace_subtree", "prune", "wrap"]

#: Arguments of each edit kind and their JSON types (what :meth:`EditRecord.from_dict` checks).
EDIT_ARGUMENTS: dict[str, dict[str, type | tuple[type, ...]]] = {
    "set_constant": {"value": (int, float)},
    "change_operator": {"operator": str},
    "replace_subtree": {"expression": str},
    "prune": {},
    "wrap": {"operator": str, "expressions": list, "position": int},
}


def utc_now() -> str:
    """The current UTC time as ISO 8601 text with milliseconds."""
    return datetime.now(UTC).isoformat(timespec="milliseconds")


@dataclass(frozen=True)
class EditRecord:
    """What an edit did, for the history panel, undo logs and provenance.

    :param kind: one of :data:`EDIT_ARGUMENTS`' keys.
    :param target: the tree edited, as :class:`Target` text (``"hi"``, ``"lo:2"``).
    :param path: the node path, as :func:`format_path` text.
    :param arguments: the edit's JSON-able arguments (enough to :func:`replay` it).
    :param before: infix text of the target tree before the edit.
    :param after: infix text of the target tree after the edit.
    :param author: who made the edit ("" when unknown).
    :param timestamp: when, as UTC ISO 8601 text.
    """

    kind: EditKind
    target: str
    path: str
    arguments: dict[str, Any] = field(default_factory=dict)
    before: str = ""
    after: str = ""
    author: str = ""
    timestamp: str = field(default_factory=utc_now)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict; :meth:`from_dict` restores the record."""
        args = {k: list(v) if isinstance(v, (list, tuple)) else v for k, v in self.arguments.items()}
        return {
            "kind": self.kind,
            "target": self.target,
            "path": self.path,
            "arguments": args,
            "before": self.before,
            "after": self.after,
            "author": self.author,
            "timestamp": self.timestamp,
        }

    @classmethod
    def from_dict(cls, data: Any) -> EditRecord:
        """Inverse of :meth:`to_dict`; checks every field.

        :raises RewardError: naming the field and the problem.
        """
        if not isinstance(data, dict):
            raise RewardError(f"an edit record is an object, got {type(data).__name__}")
        fields = ("kind", "target", "path", "arguments", "before", "after", "author", "timestamp")
        missing = [f for f in fields if f not in data]
        if missing:
            raise RewardError(f"edit record lacks field {missing[0]!r}")
        for name in fields:
            want = dict if name == "arguments" else str
            if not isinstance(data[name], want):
                raise RewardError(
                    f"edit record field {name!r} must be {want.__name__}, got {type(data[name]).__name__}"
                )
        kind = data["kind"]
        if kind not in EDIT_ARGUMENTS:
            raise RewardError(f"unknown edit kind {kind!r}; known: {', '.join(EDIT_ARGUMENTS)}")
        args = data["arguments"]
        spec = EDIT_ARGUMENTS[kind]
        if set(args) != set(spec):
            raise RewardError(f"{kind} record arguments must be {sorted(spec)}, got {sorted(args)}")
        for name, want in spec.items():
            if not isinstance(args[name], want) or isinstance(args[name], bool):
                raise RewardError(f"{kind} record argument {name!r} has the wrong type: {args[name]!r}")
        if kind == "set_constant" and not _finite(args["value"]):
            # JSON reads NaN, Infinity and integers of any length; none can be a constant.
            raise RewardError("set_constant record argument 'value' must be a finite float")
        Target.parse(data["target"])
        parse_path(data["path"])
        try:
            datetime.fromisoformat(data["timestamp"])
        except ValueError:
            raise RewardError(f"edit record timestamp {data['timestamp']!r} is not ISO 8601") from None
        return cls(
            kind,
            data["target"],
            data["path"],
            dict(args),
            data["before"],
            data["after"],
            data["author"],
            data["timestamp"],
        )


@dataclass(frozen=True)
class EditResult:
    """The outcome of an edit.

    :param reward: the new reward (the old one is unchanged).
    :param record: what was done.
    """

    reward: Reward
    record: EditRecord


def _edit(
    kind: EditKind,
    verb: str,
    reward: Reward,
    target: Target | str,
    path: Path | str,
    arguments: dict[str, Any],
    make: Callable[[Tree, Path, Target], Tree],
    inputs: InputSpace | None,
    author: str,
) -> EditResult:
    """Run ``make`` on the target tree and validate the result; every failure becomes one
    ``"cannot <verb> at <target> <path>: ..."`` error, keeping a parser's position."""
    where = f"{target} {path}" if isinstance(path, str) else f"{target} {path!r}"
    try:
        t = Target.coerce(target)
        p = _as_path(path)
        where = f"{t} {format_path(p)}"
        tree = get_tree(reward, t)
        tree.index_of(p)
        new_tree = make(tree, p, t)
        new_reward = put_tree(reward, t, new_tree, inputs)
    except RewardError as e:
        raise RewardError(f"cannot {verb} at {where}: {e.message}", position=e.position, expected=e.expected) from None
    record = EditRecord(
        kind, str(t), format_path(p), arguments, to_infix(tree, inputs), to_infix(new_tree, inputs), author
    )
    return EditResult(new_reward, record)


def _parse_expression(text: Any, reward: Reward, target: Target, inputs: InputSpace | None) -> Tree:
    if not isinstance(text, str):
        raise RewardError(f"an expression is text, got {type(text).__name__}")
    max_ref = len(reward.lo) if isinstance(reward, HierarchicalReward) and target.tree == "hi" else 0
    return parse(text, inputs, max_ref=max_ref)


# -- the edits --------------------------------------------------------------------------


def _finite(value: int | float) -> bool:
    try:
        return math.isfinite(value)
    except OverflowError:  # an int beyond the float range
        return False


def set_constant(
    reward: Reward,
    target: Target | str,
    path: Path | str,
    value: float,
    *,
    inputs: InputSpace | None = None,
    author: str = "",
) -> EditResult:
    """Give the constant leaf at ``path`` the value ``value``.

    :param value: a finite number.
    :param inputs: input names for the record's text and the input-range check.
    :param author: stored in the record.
    :raises RewardError: if the node is not a constant or ``value`` is not finite.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        bad = f"the value must be a number, got {type(value).__name__}"
    elif not _finite(value):
        shown = "an integer too large for a float" if isinstance(value, int) else repr(value)
        bad = f"the value must be finite, got {shown}"
    else:
        bad = ""

    def make(tree: Tree, p: Path, t: Target) -> Tree:
        tok = tree.node(p)
        if not isinstance(tok, Const):
            raise RewardError(f"the node is {describe_token(tok, inputs)}, not a constant")
        if bad:
            raise RewardError(bad)
        return tree.replace(p, Tree((Const(value),)))

    # float() only once the value is known to be a number; a bad one raises inside _edit.
    args = {"value": value if bad else float(value)}
    return _edit("set_constant", "set constant", reward, target, path, args, make, inputs, author)


def _operator_at(tree: Tree, p: Path, inputs: InputSpace | None) -> Op:
    tok = tree.node(p)
    if not isinstance(tok, Op):
        raise RewardError(f"the node is {describe_token(tok, inputs)}, not an operator")
    return tok


def compatible_operators(reward: Reward, target: Target | str, path: Path | str) -> list[str]:
    """The operators the operator at ``path`` may become: same arity, allowed in the target
    tree (no logic in LO trees), other than the current one; in the library's order.

    :raises RewardError: if there is no such node or it is not an operator.
    """
    t = Target.coerce(target)
    p = _as_path(path)
    try:
        current = _operator_at(get_tree(reward, t), p, None)
    except RewardError as e:
        raise RewardError(f"no operators to offer at {t} {format_path(p)}: {e.message}") from None
    allow_logic = tree_rules(reward, t).allow_logic
    return [
        name
        for name in OPERATOR_NAMES
        if name != current.name
        and OPERATORS[name].arity == current.arity
        and (allow_logic or not OPERATORS[name].is_logic)
    ]


def change_operator(
    reward: Reward,
    target: Target | str,
    path: Path | str,
    operator: str,
    *,
    inputs: InputSpace | None = None,
    author: str = "",
) -> EditResult:
    """Make the operator at ``path`` into ``operator``, keeping its arguments.

    :param operator: an operator of the same arity; a logic one only in HI or flat trees.
    :raises RewardError: if the node is no operator, the arity differs or the target tree
        forbids the operator.
    """

    def make(tree: Tree, p: Path, t: Target) -> Tree:
        current = _operator_at(tree, p, inputs)
        new = get_operator(operator)
        if new.arity != current.arity:
            raise RewardError(
                f"{operator!r} takes {new.arity} argument(s) but {current.name!r} has {current.arity}; "
                f"same-arity choices: {', '.join(compatible_operators(reward, t, p)) or 'none'}"
            )
        i = tree.index_of(p)
        return Tree(tree.tokens[:i] + (Op(operator),) + tree.tokens[i + 1 :])

    return _edit(
        "change_operator", "change operator", reward, target, path, {"operator": operator}, make, inputs, author
    )


def replace_subtree(
    reward: Reward,
    target: Target | str,
    path: Path | str,
    expression: str,
    *,
    inputs: InputSpace | None = None,
    author: str = "",
) -> EditResult:
    """Replace the branch at ``path`` by the typed ``expression``.

    The expression is parsed with :func:`~iil_studio.symbolic.text.parse` using ``inputs``;
    ``x1 … xK`` are allowed only in a HI tree (K = the number of LO trees).

    :raises RewardError: for a parse error (with its ``position`` in ``expression``) or a
        result that breaks the target's rules (logic in a LO tree, too many tokens, ...).
    """

    def make(tree: Tree, p: Path, t: Target) -> Tree:
        return tree.replace(p, _parse_expression(expression, reward, t, inputs))

    return _edit("replace_subtree", "replace", reward, target, path, {"expression": expression}, make, inputs, author)


def pruned(tree: Tree, path: Path) -> Tree:
    """``tree`` with the branch at ``path`` removed (the rule of :func:`prune`)."""
    if not path:
        raise RewardError("the root cannot be pruned; replace it instead")
    tree.index_of(path)
    branch = path
    # A unary operator without its argument is meaningless: it goes with the branch.
    while tree.node(branch[:-1]).arity == 1:
        if len(branch) == 1:
            raise RewardError("every operator above the branch has one argument, so pruning would leave no tree")
        branch = branch[:-1]
    parent, pos = branch[:-1], branch[-1]
    if tree.node(parent).arity == 2:
        keep = 1 - pos
    else:
        # if_then_else(a, b, c): dropping a value keeps the other value; dropping the
        # condition c keeps the "then" value a (as if c were always true).
        keep = 1 if pos == 0 else 0
    return tree.replace(parent, tree.subtree(parent + (keep,)))


def prune(
    reward: Reward,
    target: Target | str,
    path: Path | str,
    *,
    inputs: InputSpace | None = None,
    author: str = "",
) -> EditResult:
    """Remove the branch at ``path``; its parent operator gives way to what remains.

    * Parent with two arguments, ``op(a, b)``: pruning ``a`` leaves ``b`` and pruning ``b``
      leaves ``a`` (``add(s0, sin(s1))`` pruned at ``root.1`` is ``s0``).
    * Parent ``if_then_else(a, b, c)``: pruning ``a`` leaves ``b``, pruning ``b`` leaves
      ``a``, pruning the condition ``c`` leaves ``a`` (as if the condition always held).
    * Parent with one argument: a unary operator cannot stand without it, so the parent
      is pruned with the branch, climbing until an operator with two or three arguments
      is met (``add(s0, neg(sin(s1)))`` pruned at ``root.1.0.0`` is ``s0``).

    :raises RewardError: for the root, or a branch whose every ancestor is unary (nothing
        would remain); replace those instead.
    """
    return _edit("prune", "prune", reward, target, path, {}, lambda tree, p, t: pruned(tree, p), inputs, author)


def wrap(
    reward: Reward,
    target: Target | str,
    path: Path | str,
    operator: str,
    expressions: str | Sequence[str] = (),
    *,
    position: int = 0,
    inputs: InputSpace | None = None,
    author: str = "",
) -> EditResult:
    """Make the branch at ``path`` an argument of a new ``operator`` node.

    ``wrap(r, "tree", "root.1", "add", "0.5 * s2")`` turns branch ``b`` into
    ``add(b, 0.5 * s2)`` (a new term); ``position=1`` gives ``add(0.5 * s2, b)``;
    ``wrap(r, "tree", "root", "tanh")`` squashes the whole tree.

    :param operator: the new operator.
    :param expressions: the other ``arity - 1`` arguments, as text, in order.
    :param position: which argument of the new operator the branch becomes (0-based).
    :raises RewardError: for a wrong number of expressions, a position out of range, a
        parse error or a result that breaks the target's rules.
    """
    exprs = [expressions] if isinstance(expressions, str) else list(expressions)

    def make(tree: Tree, p: Path, t: Target) -> Tree:
        op = get_operator(operator)
        if len(exprs) != op.arity - 1:
            raise RewardError(
                f"{operator!r} takes {op.arity} argument(s): the branch and {op.arity - 1} expression(s), "
                f"got {len(exprs)} expression(s)"
            )
        if isinstance(position, bool) or not isinstance(position, int) or not 0 <= position < op.arity:
            raise RewardError(f"position must be 0..{op.arity - 1} for {operator!r}, got {position!r}")
        args = []
        for n, text in enumerate(exprs, start=1):
            try:
                args.append(_parse_expression(text, reward, t, inputs))
            except RewardError as e:
                if len(exprs) == 1:
                    raise
                # The position is within one of several texts: say which.
                raise RewardError(f"expression {n}: {e.message}", position=e.position, expected=e.expected) from None
        args.insert(position, tree.subtree(p))
        return tree.replace(p, Tree((Op(operator), *(tok for a in args for tok in a.tokens))))

    arguments = {"operator": operator, "expressions": exprs, "position": position}
    return _edit("wrap", f"wrap in {operator!r}", reward, target, path, arguments, make, inputs, author)


def replay(
    reward: Reward, record: EditRecord, *, inputs: InputSpace | None = None, author: str | None = None
) -> EditResult:
    """Apply the edit that ``record`` describes to ``reward`` (a new record, timestamped now).

    :param author: the new record's author (``None``: the original record's).
    """
    a = record.arguments
    common: dict[str, Any] = {"inputs": inputs, "author": record.author if author is None else author}
    where = (reward, record.target, record.path)
    if record.kind == "set_constant":
        return set_constant(*where, a["value"], **common)
    if record.kind == "change_operator":
        return change_operator(*where, a["operator"], **common)
    if record.kind == "replace_subtree":
        return replace_subtree(*where, a["expression"], **common)
    if record.kind == "prune":
        return prune(*where, **common)
    if record.kind == "wrap":
        return wrap(*where, a["operator"], a["expressions"], position=a["position"], **common)
    raise RewardError(f"unknown edit kind {record.kind!r}; known: {', '.join(EDIT_ARGUMENTS)}")


# -- history ----------------------------------------------------------------------------

#: The ``"format"`` tag of a serialised :class:`EditHistory`.
HISTORY_FORMAT = "iil-studio/edit-history"
HISTORY_SCHEMA_VERSION = 1


class EditHistory:
    """The versions of a reward under edit, with undo and redo.

    Version 0 is the starting reward; each applied edit adds a version and a record. Undo
    and redo move between versions; a new edit after an undo drops the undone versions.

    :param start: the starting reward (validated).
    :param inputs: input names, used to parse typed expressions, write record text and
        check the input range.
    :raises RewardError: if ``start`` is invalid, or is a hierarchical reward whose
        ``n_inputs`` disagrees with ``inputs``.
    """

    def __init__(self, start: Reward, inputs: InputSpace | None = None) -> None:
        n = _n_inputs(start, inputs)
        if inputs is not None and n != inputs.size:
            # to_dict would write both, and from_dict refuses them when they disagree.
            raise RewardError(f"the reward has {n} inputs but {inputs.size} input names are given")
        self._inputs = inputs
        self._versions: list[Reward] = [validate_reward(start, n)]
        self._records: list[EditRecord] = []
        self._position = 0

    @property
    def inputs(self) -> InputSpace | None:
        """The input names given at construction."""
        return self._inputs

    @property
    def current(self) -> Reward:
        """The reward at the current version."""
        return self._versions[self._position]

    @property
    def position(self) -> int:
        """Index of the current version (0 = start)."""
        return self._position

    @property
    def versions(self) -> tuple[Reward, ...]:
        """The versions from the start to the current one."""
        return tuple(self._versions[: self._position + 1])

    @property
    def records(self) -> tuple[EditRecord, ...]:
        """The records of the applied edits; ``records[i]`` turned version i into i + 1."""
        return tuple(self._records[: self._position])

    @property
    def can_undo(self) -> bool:
        """Whether there is an edit to undo."""
        return self._position > 0

    @property
    def can_redo(self) -> bool:
        """Whether there is an undone edit to redo."""
        return self._position < len(self._versions) - 1

    def apply(self, edit: Callable[[Reward], EditResult] | EditRecord, *, author: str | None = None) -> EditResult:
        """Apply an edit to :attr:`current` and make its result the current version.

        :param edit: a function of the current reward returning an :class:`EditResult`
            (``lambda r: prune(r, "hi", "root.1")``) or a record to :func:`replay`.
        :param author: overrides the record's author (``None``: keep it).
        :raises RewardError: from the edit; the history is then unchanged.
        """
        if isinstance(edit, EditRecord):
            result = replay(self.current, edit, inputs=self._inputs, author=author)
        else:
            result = edit(self.current)
            if not isinstance(result, EditResult):
                raise RewardError(f"an edit function must return an EditResult, got {type(result).__name__}")
            if author is not None:
                result = EditResult(result.reward, replace(result.record, author=author))
        del self._versions[self._position + 1 :]
        del self._records[self._position :]
        self._versions.append(result.reward)
        self._records.append(result.record)
        self._position += 1
        return result

    def undo(self) -> Reward:
        """Step back one version and return it.

        :raises RewardError: at the starting version.
        """
        if not self.can_undo:
            raise RewardError("nothing to undo: this is the starting version")
        self._position -= 1
        return self.current

    def redo(self) -> Reward:
        """Step forward to the version last undone and return it.

        :raises RewardError: if nothing was undone since the last edit.
        """
        if not self.can_redo:
            raise RewardError("nothing to redo")
        self._position += 1
        return self.current

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict of every version (undone ones included), record and the
        position; :meth:`from_dict` restores it."""
        return {
            "format": HISTORY_FORMAT,
            "schema_version": HISTORY_SCHEMA_VERSION,
            "inputs": list(self._inputs.names) if self._inputs is not None else None,
            "n_inputs": _n_inputs(self._versions[0], self._inputs),
            "versions": [encode_reward(v) for v in self._versions],
            "records": [r.to_dict() for r in self._records],
            "position": self._position,
        }

    @classmethod
    def from_dict(cls, data: Any) -> EditHistory:
        """Inverse of :meth:`to_dict`; every version is validated again.

        :raises RewardError: naming the problem.
        """
        if not isinstance(data, dict) or data.get("format") != HISTORY_FORMAT:
            raise RewardError(f"not an edit history: expected an object with format {HISTORY_FORMAT!r}")
        if data.get("schema_version") != HISTORY_SCHEMA_VERSION:
            raise RewardError(
                f"edit history schema_version must be {HISTORY_SCHEMA_VERSION}, got {data.get('schema_version')!r}"
            )
        names, n, versions, records, position = (
            data.get(k) for k in ("inputs", "n_inputs", "versions", "records", "position")
        )
        if not isinstance(versions, list) or not versions or not isinstance(records, list):
            raise RewardError("edit history needs a non-empty 'versions' list and a 'records' list")
        if len(records) != len(versions) - 1:
            raise RewardError(
                f"edit history has {len(versions)} versions but {len(records)} records; expected one fewer"
            )
        if isinstance(position, bool) or not isinstance(position, int) or not 0 <= position < len(versions):
            raise RewardError(f"edit history position {position!r} is not a version index 0..{len(versions) - 1}")
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 0):
            raise RewardError(f"edit history n_inputs must be a non-negative integer or null, got {n!r}")
        if names is not None and (not isinstance(names, list) or not all(isinstance(x, str) for x in names)):
            raise RewardError("edit history 'inputs' must be a list of names or null")
        inputs = InputSpace(tuple(names)) if names is not None else None
        if inputs is not None:
            if n is not None and n != inputs.size:
                raise RewardError(f"edit history n_inputs {n} disagrees with its {inputs.size} input names")
            # Every version is checked against the names, as the constructor checks the start.
            n = inputs.size
        decoded = []
        for i, v in enumerate(versions):
            if not isinstance(v, dict):
                raise RewardError(f"edit history version {i} is not an object")
            try:
                decoded.append(decode_reward(v, n))
            except RewardError as e:
                raise RewardError(f"edit history version {i}: {e.message}") from None
        history = cls(decoded[0], inputs)
        history._versions = decoded
        history._records = [EditRecord.from_dict(r) for r in records]
        history._position = position
        return history


# -- diff -------------------------------------------------------------------------------

ChangeKind = Literal["constant", "operator", "replaced", "added", "removed", "limit"]


@dataclass(frozen=True)
class Change:
    """One difference between two rewards.

    :param target: the tree (``"tree"``, ``"hi"``, ``"lo:2"``), ``"lo"`` for the LO
        length limit, or ``"reward"`` when a flat and a hierarchical reward are compared.
    :param path: the node path (:func:`format_path` text) or ``None`` for whole-tree changes.
    :param kind: ``"constant"`` and ``"operator"`` (value or name changed in place),
        ``"replaced"`` (a branch), ``"added"``/``"removed"`` (a LO tree), ``"limit"``.
    :param before: the old value, name or infix text ("" for ``"added"``).
    :param after: the new value, name or infix text ("" for ``"removed"``).
    """

    target: str
    path: str | None
    kind: ChangeKind
    before: str
    after: str

    def __str__(self) -> str:
        where = " ".join(x for x in (None if self.target == "tree" else self.target, self.path) if x)
        what = {
            "constant": f"constant {self.before} → {self.after}",
            "operator": f"operator {self.before} → {self.after}",
            "replaced": f"replaced `{self.before}` by `{self.after}`",
            "added": f"added `{self.after}`",
            "removed": f"removed `{self.before}`",
            "limit": f"max length {self.before} → {self.after}",
        }[self.kind]
        return f"{where}: {what}"


def _diff_trees(a: Tree, b: Tree, target: str, inputs: InputSpace | None) -> list[Change]:
    out: list[Change] = []
    # An explicit stack: flat trees have no length limit, so recursion could run out.
    stack: list[tuple[int, int]] = [(0, 0)]
    while stack:
        i, j = stack.pop()
        ta, tb = a.tokens[i], b.tokens[j]
        where = format_path(a.paths[i])
        if ta == tb and not isinstance(ta, Op):
            continue
        if isinstance(ta, Const) and isinstance(tb, Const):
            out.append(Change(target, where, "constant", repr(ta.value), repr(tb.value)))
        elif ta == tb or (
            isinstance(ta, Op) and isinstance(tb, Op) and ta.arity == tb.arity and not _wrapped(a, i, b, j)
        ):
            if ta != tb:
                out.append(Change(target, where, "operator", ta.name, tb.name))
            stack.extend(reversed(list(zip(a.children(i), b.children(j), strict=True))))
        else:
            out.append(Change(target, where, "replaced", to_infix(_sub(a, i), inputs), to_infix(_sub(b, j), inputs)))
    return out


def _sub(tree: Tree, i: int) -> Tree:
    return Tree(tree.tokens[i : tree.subtree_end(i)])


def _wrapped(a: Tree, i: int, b: Tree, j: int) -> bool:
    """Whether one branch is an argument of the other (a wrap or an unwrap): aligning
    their children by position would then report every child as changed."""
    sub_a, sub_b = _sub(a, i), _sub(b, j)
    return any(_sub(b, c) == sub_a for c in b.children(j)) or any(_sub(a, c) == sub_b for c in a.children(i))


def diff(a: Reward, b: Reward, inputs: InputSpace | None = None) -> list[Change]:
    """The differences from ``a`` to ``b``, aligned by node path, in pre-order.

    Equal tokens are passed (operators recursed into); two constants give a
    ``"constant"`` change; two operators of the same arity give an ``"operator"`` change
    and are recursed into, unless one branch is an argument of the other (a wrap, as in
    ``a`` → ``and(a, b)``, or its inverse); anything else replaces the branch. Hierarchical rewards are
    compared tree by tree (HI, then each LO tree); LO trees beyond the shorter list are
    ``"added"`` or ``"removed"``. Equal rewards give ``[]``.

    :param inputs: input names for the text of replaced branches.
    """
    a_hier, b_hier = isinstance(a, HierarchicalReward), isinstance(b, HierarchicalReward)
    if a_hier != b_hier:
        return [Change("reward", None, "replaced", to_infix(as_tree(a), inputs), to_infix(as_tree(b), inputs))]
    if not (isinstance(a, HierarchicalReward) and isinstance(b, HierarchicalReward)):
        return _diff_trees(a, b, "tree", inputs)
    out: list[Change] = []
    if a.hi_max_length != b.hi_max_length:
        out.append(Change("hi", None, "limit", str(a.hi_max_length), str(b.hi_max_length)))
    if a.lo_max_length != b.lo_max_length:
        out.append(Change("lo", None, "limit", str(a.lo_max_length), str(b.lo_max_length)))
    out += _diff_trees(a.hi, b.hi, "hi", inputs)
    for k in range(1, max(len(a.lo), len(b.lo)) + 1):
        label = f"lo:{k}"
        if k > len(b.lo):
            out.append(Change(label, None, "removed", to_infix(a.lo[k - 1], inputs), ""))
        elif k > len(a.lo):
            out.append(Change(label, None, "added", "", to_infix(b.lo[k - 1], inputs)))
        else:
            out += _diff_trees(a.lo[k - 1], b.lo[k - 1], label, inputs)
    return out


def format_diff(a: Reward, b: Reward, inputs: InputSpace | None = None) -> str:
    """:func:`diff` as text, one change a line (``"root.1: operator sin → cos"``, with a
    ``"hi "``/``"lo:2 "`` prefix for hierarchical rewards); ``"no changes"`` if equal."""
    changes = diff(a, b, inputs)
    return "\n".join(map(str, changes)) if changes else "no changes"
