"""Reward trees: tokens, immutable trees in prefix order, node paths and hierarchical rewards.

A tree is its pre-order token sequence (the form the generator emits). Leaves are input
variables ``s_j`` (0-based index into the concatenation ``(obs, act)``), constants, or —
in a HI tree only — references ``x1 … xK`` to LO trees. A node is addressed by its
*path*: the tuple of child positions from the root, so ``()`` is the root and ``(1, 0)``
is the first child of the root's second child. Paths are stable under edits elsewhere in
the tree, which is what a UI needs to point at a node.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Union

import numpy as np

from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.operators import OPERATOR_NAMES, OPERATORS, PAPER_CONSTANTS


@dataclass(frozen=True, slots=True)
class Op:
    """An operator node; ``name`` is one of :data:`~iil_studio.symbolic.operators.OPERATOR_NAMES`."""

    name: str

    def __post_init__(self) -> None:
        if self.name not in OPERATORS:
            raise RewardError(f"unknown operator {self.name!r}; known operators: {', '.join(OPERATOR_NAMES)}")

    @property
    def arity(self) -> int:
        """Number of children."""
        return OPERATORS[self.name].arity


@dataclass(frozen=True, slots=True)
class Var:
    """Input variable ``s_index``: column ``index`` of the concatenation (obs, act)."""

    index: int

    def __post_init__(self) -> None:
        if not isinstance(self.index, (int, np.integer)) or self.index < 0:
            raise RewardError(f"input index must be a non-negative integer, got {self.index!r}")

    arity = 0


@dataclass(frozen=True, slots=True)
class Const:
    """A float constant leaf (the paper's {0.1, 0, 1, 0.5, 10} or any finite value typed in)."""

    value: float

    def __post_init__(self) -> None:
        if isinstance(self.value, bool) or not isinstance(self.value, (int, float, np.floating, np.integer)):
            raise RewardError(f"constant must be a number, got {self.value!r}")
        try:
            value = float(self.value)
        except OverflowError:  # an int beyond the float range; its repr may be refused too
            raise RewardError("constant must be finite, got an integer too large for a float") from None
        if not math.isfinite(value):
            raise RewardError(f"constant must be finite, got {self.value!r}")
        # -0.0 and 0.0 print alike; normalise so that equal text means equal trees.
        object.__setattr__(self, "value", value + 0.0)

    arity = 0


@dataclass(frozen=True, slots=True)
class Ref:
    """Reference ``x_k`` (1-based, as in the paper) to the k-th LO tree; HI trees only."""

    k: int

    def __post_init__(self) -> None:
        if not isinstance(self.k, (int, np.integer)) or self.k < 1:
            raise RewardError(f"LO-tree reference must be x1, x2, ...; got index {self.k!r}")

    arity = 0


Token = Union[Op, Var, Const, Ref]
Path = tuple[int, ...]


_INDEX_RE = re.compile(r"[0-9]+")


def format_path(path: Path) -> str:
    """``()`` → ``"root"``, ``(1, 0)`` → ``"root.1.0"``."""
    return ".".join(["root", *map(str, path)])


def parse_path(text: str) -> Path:
    """Inverse of :func:`format_path`."""
    parts = text.strip().split(".")
    # [0-9], not str.isdigit: that also accepts '²' and '①', which int() cannot read.
    if not parts or parts[0] != "root" or not all(_INDEX_RE.fullmatch(p) for p in parts[1:]):
        raise RewardError(f"malformed node path {text!r}; expected 'root' or 'root.0.1'")
    return tuple(int(p) for p in parts[1:])


def token_text(tok: Token) -> str:
    """Canonical text of one token (used by the prefix form and as cache keys)."""
    if isinstance(tok, Op):
        return tok.name
    if isinstance(tok, Var):
        return f"s{tok.index}"
    if isinstance(tok, Ref):
        return f"x{tok.k}"
    return repr(tok.value)


_VAR_RE = re.compile(r"s(\d+)\Z")
_REF_RE = re.compile(r"x(\d+)\Z")


def token_from_text(text: str) -> Token:
    """Inverse of :func:`token_text`."""
    if text in OPERATORS:
        return Op(text)
    if m := _VAR_RE.match(text):
        return Var(int(m.group(1)))
    if m := _REF_RE.match(text):
        return Ref(int(m.group(1)))
    try:
        value = float(text)
    except ValueError:
        raise RewardError(f"unknown token {text!r}") from None
    return Const(value)


#: Longest tree a reward may be (discovered trees have at most 40 tokens, a flattened
#: hierarchical reward a few hundred): far longer ones are damage or a runaway edit, and
#: the printers and the editor's node table grow with the square of the length.
MAX_TOKENS = 2000
#: Deepest nesting (the root is level 0). The printers here do not recurse; sympy does, and
#: its views (text.to_sympy, to_latex, simplified) refuse a tree too deep for it with a RewardError.
MAX_DEPTH = 200


@dataclass(frozen=True)
class Tree:
    """An immutable expression tree stored as its pre-order token sequence.

    :param tokens: pre-order tokens; must describe exactly one complete tree.
    """

    tokens: tuple[Token, ...]

    def __post_init__(self) -> None:
        toks = tuple(self.tokens)
        object.__setattr__(self, "tokens", toks)
        if not toks:
            raise RewardError("a tree needs at least one token")
        if len(toks) > MAX_TOKENS:
            raise RewardError(f"a tree of {len(toks)} tokens is longer than the {MAX_TOKENS} a reward may have")
        open_slots = 1
        pending: list[int] = []  # arguments still to come of each open operator, innermost last
        for i, tok in enumerate(toks):
            if not isinstance(tok, (Op, Var, Const, Ref)):
                raise RewardError(f"token {i} is not a reward-language token: {tok!r}")
            if open_slots == 0:
                raise RewardError(f"extra tokens after a complete tree, starting at token {i} ({token_text(tok)})")
            open_slots += tok.arity - 1
            if len(pending) > MAX_DEPTH:
                raise RewardError(f"the tree nests more than {MAX_DEPTH} levels deep (at token {i})")
            if pending:
                pending[-1] -= 1
            if tok.arity:
                pending.append(tok.arity)
            else:
                while pending and pending[-1] == 0:
                    pending.pop()
        if open_slots:
            raise RewardError(f"incomplete tree: {open_slots} argument(s) missing after the last token")

    # -- construction -----------------------------------------------------------------
    @classmethod
    def from_prefix(cls, text: str) -> Tree:
        """Build from the space-separated prefix form, e.g. ``"add s0 mul 0.5 s3"``."""
        parts = text.split()
        return cls(tuple(token_from_text(p) for p in parts))

    @classmethod
    def trusted(cls, tokens: tuple[Token, ...]) -> Tree:
        """A tree from tokens known to form one complete tree (generator output, the
        flattening of valid trees), skipping the check; hot paths build thousands."""
        tree = object.__new__(cls)
        object.__setattr__(tree, "tokens", tokens)
        return tree

    @cached_property
    def _prefix(self) -> str:
        return " ".join(token_text(t) for t in self.tokens)

    def prefix(self) -> str:
        """The space-separated prefix form; a stable key for caches and files."""
        return self._prefix

    def __len__(self) -> int:
        return len(self.tokens)

    def __str__(self) -> str:
        from iil_studio.symbolic.text import to_infix

        return to_infix(self)

    # -- structure --------------------------------------------------------------------
    @cached_property
    def _structure(self) -> tuple[tuple[int, ...], tuple[tuple[int, ...], ...], tuple[int, ...], tuple[int, ...]]:
        """(subtree end index, children indices, parent index, depth) for each token."""
        n = len(self.tokens)
        end = [0] * n
        children: list[list[int]] = [[] for _ in range(n)]
        parent = [-1] * n
        depth = [0] * n
        stack: list[int] = []  # nodes still waiting for children
        for i, tok in enumerate(self.tokens):
            if stack:
                p = stack[-1]
                parent[i] = p
                depth[i] = depth[p] + 1
                children[p].append(i)
                if len(children[p]) == self.tokens[p].arity:
                    stack.pop()
            if tok.arity:
                stack.append(i)
        for i in range(n - 1, -1, -1):
            end[i] = end[children[i][-1]] if children[i] else i + 1
        return tuple(end), tuple(map(tuple, children)), tuple(parent), tuple(depth)

    def children(self, index: int) -> tuple[int, ...]:
        """Token indices of the children of the node at token ``index``."""
        return self._structure[1][index]

    def parent(self, index: int) -> int:
        """Token index of the parent (``-1`` for the root)."""
        return self._structure[2][index]

    def depth(self, index: int) -> int:
        """Depth of the node at token ``index`` (the root has depth 0)."""
        return self._structure[3][index]

    def subtree_end(self, index: int) -> int:
        """One past the last token of the subtree rooted at token ``index``."""
        return self._structure[0][index]

    @cached_property
    def paths(self) -> tuple[Path, ...]:
        """The path of every node, in pre-order (aligned with :attr:`tokens`)."""
        out: list[Path] = [()] * len(self.tokens)
        for i in range(len(self.tokens)):
            for pos, c in enumerate(self.children(i)):
                out[c] = out[i] + (pos,)
        return tuple(out)

    @cached_property
    def _index_of_path(self) -> dict[Path, int]:
        return {p: i for i, p in enumerate(self.paths)}

    def index_of(self, path: Path) -> int:
        """Token index of the node at ``path``; :class:`RewardError` if there is none."""
        try:
            return self._index_of_path[tuple(path)]
        except KeyError:
            raise RewardError(f"no node at {format_path(tuple(path))} in a tree of {len(self)} tokens") from None

    def node(self, path: Path) -> Token:
        """The token at ``path``."""
        return self.tokens[self.index_of(path)]

    def subtree(self, path: Path) -> Tree:
        """The subtree rooted at ``path``."""
        i = self.index_of(path)
        return Tree(self.tokens[i : self.subtree_end(i)])

    def replace(self, path: Path, new: Tree) -> Tree:
        """A new tree with the subtree at ``path`` replaced by ``new``."""
        i = self.index_of(path)
        return Tree(self.tokens[:i] + new.tokens + self.tokens[self.subtree_end(i) :])

    @property
    def height(self) -> int:
        """Largest node depth."""
        return max(self._structure[3])

    def variables(self) -> frozenset[int]:
        """Indices of the input variables used."""
        return frozenset(t.index for t in self.tokens if isinstance(t, Var))

    def refs(self) -> frozenset[int]:
        """LO-tree references used (1-based)."""
        return frozenset(t.k for t in self.tokens if isinstance(t, Ref))

    def constants(self) -> list[tuple[Path, float]]:
        """``(path, value)`` of every constant leaf, in pre-order."""
        return [(p, t.value) for p, t in zip(self.paths, self.tokens) if isinstance(t, Const)]

    def operators(self) -> list[str]:
        """Operator names, in pre-order."""
        return [t.name for t in self.tokens if isinstance(t, Op)]

    def walk(self) -> Iterator[tuple[Path, Token]]:
        """``(path, token)`` for every node in pre-order."""
        return zip(self.paths, self.tokens)


# -- input names --------------------------------------------------------------------------

_NAME_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


@dataclass(frozen=True)
class InputSpace:
    """Names of the inputs ``s_0 … s_{q-1}`` of a reward (the columns of (obs, act)).

    :param names: one identifier per input, e.g. ``("torso_height", "torso_angle", ...)``.
        Names may not shadow operators or references ``x1 …``; ``s_j`` may only name input j.
    """

    names: tuple[str, ...]

    def __post_init__(self) -> None:
        names = tuple(self.names)
        object.__setattr__(self, "names", names)
        seen: set[str] = set()
        for j, name in enumerate(names):
            if not isinstance(name, str) or not _NAME_RE.match(name):
                raise RewardError(f"input name {name!r} (input {j}) is not an identifier")
            if name in OPERATORS or name in ("pi", "e", "inf", "nan"):
                raise RewardError(f"input name {name!r} (input {j}) clashes with a reserved word")
            if _REF_RE.match(name):
                raise RewardError(f"input name {name!r} (input {j}) looks like a LO-tree reference")
            if (m := _VAR_RE.match(name)) and int(m.group(1)) != j:
                raise RewardError(f"input name {name!r} may only name input {m.group(1)}, not input {j}")
            if name in seen:
                raise RewardError(f"input name {name!r} is used twice")
            seen.add(name)

    @classmethod
    def default(cls, n: int) -> InputSpace:
        """``s0 … s{n-1}``."""
        return cls(tuple(f"s{j}" for j in range(n)))

    @property
    def size(self) -> int:
        """Number of inputs."""
        return len(self.names)

    @cached_property
    def _index(self) -> dict[str, int]:
        return {n: j for j, n in enumerate(self.names)}

    def index(self, name: str) -> int | None:
        """Index of ``name`` (a given name or ``s_j``), or ``None``."""
        if name in self._index:
            return self._index[name]
        if (m := _VAR_RE.match(name)) and int(m.group(1)) < self.size:
            return int(m.group(1))
        return None

    def name(self, j: int) -> str:
        """Display name of input ``j``."""
        return self.names[j] if j < self.size else f"s{j}"


# -- rules and hierarchical rewards -------------------------------------------------------


@dataclass(frozen=True)
class TreeRules:
    """What a tree may contain; :meth:`check` raises a :class:`RewardError` naming the breach.

    :param max_length: most tokens allowed (``None``: no limit).
    :param allow_logic: whether logic operators may appear (HI and flat trees only).
    :param max_ref: largest LO reference allowed (0: none, i.e. LO and flat trees).
    :param allow_constants: whether constant leaves may appear.
    :param n_inputs: number of inputs, to reject ``s_j`` out of range (``None``: unchecked).
    :param label: how the tree is called in messages ("HI tree", "LO tree 2", ...).
    """

    max_length: int | None = None
    allow_logic: bool = True
    max_ref: int = 0
    allow_constants: bool = True
    n_inputs: int | None = None
    label: str = "tree"

    def check(self, tree: Tree) -> None:
        """Raise :class:`RewardError` if ``tree`` breaks a rule."""
        if self.max_length is not None and len(tree) > self.max_length:
            raise RewardError(f"{self.label} has {len(tree)} tokens; at most {self.max_length} are allowed")
        for path, tok in tree.walk():
            where = format_path(path)
            if isinstance(tok, Op) and not self.allow_logic and OPERATORS[tok.name].is_logic:
                raise RewardError(f"logic operator {tok.name!r} at {where} is not allowed in a {self.label}")
            if isinstance(tok, Ref) and tok.k > self.max_ref:
                allowed = f"x1..x{self.max_ref}" if self.max_ref else "no LO references"
                raise RewardError(f"reference x{tok.k} at {where} is not allowed in a {self.label} ({allowed})")
            if isinstance(tok, Const) and not self.allow_constants:
                raise RewardError(f"constant {tok.value!r} at {where} is not allowed in a {self.label}")
            if isinstance(tok, Var) and self.n_inputs is not None and tok.index >= self.n_inputs:
                raise RewardError(f"input s{tok.index} at {where} is out of range; there are {self.n_inputs} inputs")


#: The paper's maximum lengths and number of LO trees.
HI_MAX_LENGTH = 40
LO_MAX_LENGTH = 15
DEFAULT_K = 5


@dataclass(frozen=True)
class HierarchicalReward:
    """A HI tree whose leaves are inputs or references ``x1 … xK`` to LO trees.

    Logic operators appear only in the HI tree; LO trees hold arithmetic operators over
    inputs and constants. The generator follows the paper and emits no constants in HI
    trees; a person may type them (``greater_than(torso_height, 1.2)``), so the rules
    checked here allow them.

    :param hi: the HI tree.
    :param lo: the K LO trees; ``x_k`` refers to ``lo[k - 1]``.
    :param hi_max_length: token limit of the HI tree.
    :param lo_max_length: token limit of each LO tree.
    """

    hi: Tree
    lo: tuple[Tree, ...]
    hi_max_length: int = HI_MAX_LENGTH
    lo_max_length: int = LO_MAX_LENGTH
    n_inputs: int | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "lo", tuple(self.lo))
        self.hi_rules.check(self.hi)
        for k, lo in enumerate(self.lo, start=1):
            self.lo_rules(k).check(lo)

    @property
    def hi_rules(self) -> TreeRules:
        """Rules of the HI tree."""
        return TreeRules(self.hi_max_length, True, len(self.lo), True, self.n_inputs, "HI tree")

    def lo_rules(self, k: int) -> TreeRules:
        """Rules of LO tree ``k`` (1-based)."""
        return TreeRules(self.lo_max_length, False, 0, True, self.n_inputs, f"LO tree x{k}")

    def flatten(self) -> Tree:
        """One tree with every ``x_k`` replaced by its LO tree (how the reward is executed)."""
        return flatten_trees(self.hi, self.lo)

    def with_hi(self, hi: Tree) -> HierarchicalReward:
        """Same LO trees, new HI tree (validated)."""
        return HierarchicalReward(hi, self.lo, self.hi_max_length, self.lo_max_length, self.n_inputs)

    def with_lo(self, k: int, lo: Tree) -> HierarchicalReward:
        """LO tree ``k`` (1-based) replaced (validated)."""
        if not 1 <= k <= len(self.lo):
            raise RewardError(f"there is no LO tree x{k}; this reward has x1..x{len(self.lo)}")
        los = list(self.lo)
        los[k - 1] = lo
        return HierarchicalReward(self.hi, tuple(los), self.hi_max_length, self.lo_max_length, self.n_inputs)


def flatten_trees(hi: Tree, lo: Sequence[Tree]) -> Tree:
    """``hi`` with every ``x_k`` replaced by ``lo[k - 1]``, without checking the HI/LO
    rules (the search builds thousands of candidates that obey them by construction)."""
    out: list[Token] = []
    for tok in hi.tokens:
        out.extend(lo[tok.k - 1].tokens if isinstance(tok, Ref) else (tok,))
    return Tree.trusted(tuple(out))


Reward = Union[Tree, HierarchicalReward]


def as_tree(reward: Reward) -> Tree:
    """The executable single tree of a reward (flattened if hierarchical)."""
    return reward.flatten() if isinstance(reward, HierarchicalReward) else reward


def random_tree(
    rng: np.random.Generator,
    n_inputs: int,
    max_length: int = HI_MAX_LENGTH,
    operators: Sequence[str] = OPERATOR_NAMES,
    constants: Sequence[float] = PAPER_CONSTANTS,
    p_leaf: float = 0.3,
    n_refs: int = 0,
    min_length: int = 1,
) -> Tree:
    """Sample a random complete tree of at most ``max_length`` tokens.

    Tokens are drawn left to right; an operator is drawn with probability ``1 - p_leaf``
    while the tree could still be completed within ``max_length``. Used by tests and the
    benchmarks; the learned generator lives in :mod:`iil_studio.discovery`.
    """
    ops = [OPERATORS[o] for o in operators]
    if max_length < 1 or min_length > max_length:
        raise RewardError(f"cannot build a tree with min_length={min_length}, max_length={max_length}")
    tokens: list[Token] = []
    open_slots = 1
    while open_slots:
        # An operator of arity a takes this slot and opens a more: the tree then needs at
        # least len + 1 + (open - 1 + a) tokens, which must stay within max_length.
        room = max_length - len(tokens) - open_slots
        fits = [o for o in ops if o.arity <= room]
        want_op = len(tokens) + open_slots < min_length or rng.random() > p_leaf
        if fits and want_op:
            op = fits[rng.integers(len(fits))]
            tokens.append(Op(op.name))
            open_slots += op.arity - 1
            continue
        r = rng.integers(n_inputs + len(constants) + n_refs)
        if r < n_inputs:
            tokens.append(Var(int(r)))
        elif r < n_inputs + len(constants):
            tokens.append(Const(constants[r - n_inputs]))
        else:
            tokens.append(Ref(int(r - n_inputs - len(constants)) + 1))
        open_slots -= 1
    return Tree(tuple(tokens))
