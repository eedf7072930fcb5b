"""Genetic operators on elite trees, mixed into the generator's search.

The generator learns slowly from few iterations; its best trees are often one change away
from the answer (the right shape with a wrong leaf, or two good branches in two different
trees). DSO's uDSR meets this by evolving the generator's samples with genetic
programming and training the generator on the results; this is a small version of that:
every iteration, elites are mutated (point, subtree, hoist, wrap) and crossed over, the
offspring are evaluated with the batch, and the good ones join the hall of fame and the
generator's replay memory, so the generator is trained on them too.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from iil_studio.discovery.library import TokenLibrary
from iil_studio.symbolic.tree import Const, Op, Token, Tree


def _random_subtree(lib: TokenLibrary, rng: np.random.Generator, max_len: int) -> list[Token]:
    """A small random complete subtree over ``lib`` with at most ``max_len`` tokens and at
    least one non-constant leaf."""
    leaves = [t for t in lib.tokens if t.arity == 0]
    non_const = [t for t in leaves if not isinstance(t, Const)] or leaves
    ops = [t for t in lib.tokens if t.arity > 0]
    out: list[Token] = []
    open_slots = 1
    has_var = False
    while open_slots:
        room = max_len - len(out) - open_slots
        fits = [o for o in ops if o.arity <= room]
        if fits and rng.random() < 0.5:
            op = fits[rng.integers(len(fits))]
            out.append(op)
            open_slots += op.arity - 1
            continue
        last = open_slots == 1 and not has_var
        pool = non_const if last else leaves
        leaf = pool[rng.integers(len(pool))]
        has_var |= not isinstance(leaf, Const)
        out.append(leaf)
        open_slots -= 1
    return out


def _const_only_operator(tokens: Sequence[Token], tree: Tree) -> bool:
    for i, tok in enumerate(tokens):
        if isinstance(tok, Op) and all(isinstance(t, (Op, Const)) for t in tokens[i : tree.subtree_end(i)]):
            return True
    return isinstance(tokens[0], Const)


def mutate(tree: Tree, lib: TokenLibrary, rng: np.random.Generator, other: Tree | None = None) -> Tree | None:
    """One random change of ``tree`` (crossover with ``other`` when given), or ``None`` if
    the result breaks the library's rules (unknown token, too long, constant-only)."""
    toks = list(tree.tokens)
    i = int(rng.integers(len(toks)))
    end = tree.subtree_end(i)
    kind = "cross" if other is not None else ("point", "subtree", "hoist", "wrap")[rng.integers(4)]
    if kind == "point":
        tok = toks[i]
        same = [t for t in lib.tokens if t.arity == tok.arity and t != tok]
        if not same:
            return None
        toks[i] = same[rng.integers(len(same))]
    elif kind == "subtree":
        toks[i:end] = _random_subtree(lib, rng, 5)
    elif kind == "hoist":
        j = int(rng.integers(i, end))
        toks[i:end] = tree.tokens[j : tree.subtree_end(j)]
    elif kind == "wrap":
        ops = [t for t in lib.tokens if t.arity in (1, 2)]
        op = ops[rng.integers(len(ops))]
        branch = tree.tokens[i:end]
        extra = _random_subtree(lib, rng, 3) if op.arity == 2 else []
        toks[i:end] = [op, *branch, *extra] if rng.random() < 0.5 else [op, *extra, *branch]
    else:
        assert other is not None
        j = int(rng.integers(len(other)))
        toks[i:end] = other.tokens[j : other.subtree_end(j)]
    if len(toks) > lib.max_length or any(t not in lib.ids for t in toks):
        return None
    out = Tree.trusted(tuple(toks))
    if _const_only_operator(out.tokens, out):
        return None
    return out


def offspring(elites: Sequence[Tree], lib: TokenLibrary, rng: np.random.Generator, n: int) -> list[Tree]:
    """Up to ``n`` distinct offspring of ``elites`` (a third of them by crossover), none
    equal to an elite."""
    seen = {t.prefix() for t in elites}
    out: list[Tree] = []
    for _ in range(4 * n):
        if len(out) >= n:
            break
        a = elites[rng.integers(len(elites))]
        b = elites[rng.integers(len(elites))] if len(elites) > 1 and rng.random() < 1 / 3 else None
        child = mutate(a, lib, rng, b)
        if child is not None and (key := child.prefix()) not in seen:
            seen.add(key)
            out.append(child)
    return out
