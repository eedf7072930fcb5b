"""The token library a generator samples from: operators, inputs, constants, LO references.

A library fixes the id of every token, its arity and its role, and turns id sequences into
:class:`~iil_studio.symbolic.tree.Tree` objects and back. The three libraries of the paper:

* flat: all operators, inputs and the paper's constants;
* HI: all operators (logic included), inputs and references ``x1 … xK`` — no constants;
* LO: arithmetic operators, inputs and constants.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.operators import INVERSE_PAIRS, OPERATOR_NAMES, OPERATORS, PAPER_CONSTANTS
from iil_studio.symbolic.tree import Const, Op, Ref, Token, Tree, Var


@dataclass(frozen=True)
class TokenLibrary:
    """The vocabulary of one generator.

    :param tokens: every token the generator may emit; its id is the position here.
    :param max_length: longest tree the generator may emit.
    :param min_length: shortest tree (1: any).
    """

    tokens: tuple[Token, ...]
    max_length: int
    min_length: int = 1

    def __post_init__(self) -> None:
        if len(set(self.tokens)) != len(self.tokens):
            raise RewardError("a token library may not list a token twice")
        if not any(t.arity == 0 for t in self.tokens):
            raise RewardError("a token library needs at least one leaf (input, constant or reference)")
        if self.max_length < 1 or self.min_length > self.max_length:
            raise RewardError(f"bad length limits: min {self.min_length}, max {self.max_length}")

    @classmethod
    def build(
        cls,
        n_inputs: int,
        operators: Sequence[str] = OPERATOR_NAMES,
        constants: Sequence[float] = PAPER_CONSTANTS,
        n_refs: int = 0,
        max_length: int = 40,
        min_length: int = 1,
        logic: bool = True,
    ) -> TokenLibrary:
        """A library of ``operators`` (logic ones dropped unless ``logic``), inputs
        ``s0 … s{n_inputs-1}``, ``constants`` and references ``x1 … x{n_refs}``."""
        for o in operators:
            if o not in OPERATORS:
                raise RewardError(f"unknown operator {o!r} in the library; known: {', '.join(OPERATOR_NAMES)}")
        ops = [Op(o) for o in operators if logic or not OPERATORS[o].is_logic]
        toks: list[Token] = [*ops, *(Var(j) for j in range(n_inputs))]
        toks += [Const(float(c)) for c in dict.fromkeys(float(c) for c in constants)]
        toks += [Ref(k) for k in range(1, n_refs + 1)]
        return cls(tuple(toks), max_length, min_length)

    @property
    def size(self) -> int:
        """Number of tokens (the generator's output size)."""
        return len(self.tokens)

    @cached_property
    def ids(self) -> dict[Token, int]:
        """Token → id."""
        return {t: i for i, t in enumerate(self.tokens)}

    @cached_property
    def arity(self) -> np.ndarray:
        """(V,) int arity of each token."""
        return np.array([t.arity for t in self.tokens], dtype=np.int64)

    @cached_property
    def is_const(self) -> np.ndarray:
        """(V,) bool: token is a constant."""
        return np.array([isinstance(t, Const) for t in self.tokens])

    @cached_property
    def inverse_mask(self) -> np.ndarray:
        """(V + 1, V) bool: row p marks the tokens that may not follow parent p (row V: no parent)."""
        m = np.zeros((self.size + 1, self.size), dtype=bool)
        for i, p in enumerate(self.tokens):
            for j, c in enumerate(self.tokens):
                if isinstance(p, Op) and isinstance(c, Op) and (p.name, c.name) in INVERSE_PAIRS:
                    m[i, j] = True
        return m

    def to_tree(self, ids: Sequence[int]) -> Tree:
        """The tree spelled by token ids (complete by construction when they come from a
        generator; checked otherwise)."""
        return Tree(tuple(self.tokens[i] for i in ids))

    def to_trees(self, ids: np.ndarray, lengths: np.ndarray) -> list[Tree]:
        """Trees of generator output rows ``ids[b, :lengths[b]]`` (complete by construction)."""
        toks = self.tokens
        return [Tree.trusted(tuple(toks[i] for i in row[:n])) for row, n in zip(ids.tolist(), lengths.tolist())]

    def encode(self, tree: Tree) -> list[int]:
        """Token ids of ``tree``; :class:`RewardError` if a token is not in this library."""
        try:
            return [self.ids[t] for t in tree.tokens]
        except KeyError as exc:
            raise RewardError(f"token {exc.args[0]!r} is not in this generator's library") from None

    def with_tokens(self, extra: Sequence[Token]) -> TokenLibrary:
        """This library plus ``extra`` tokens (e.g. a person's constants, for a warm start)."""
        new = [t for t in dict.fromkeys(extra) if t not in self.ids]
        return TokenLibrary(self.tokens + tuple(new), self.max_length, self.min_length)
