"""Neighbourhood search around the best short trees, mixed into the generator's search.

Reward-like trees are thresholds and conditions, and for them the training signal is flat
almost everywhere. ``smaller_than(abs(torso_angle), 0.1)`` is four tokens, but a tree one
token away from it scores little better than a constant, while long smooth trees that
approximate the step score R ≈ 0.95 and fill the generator's memory. Random mutation of
those elites rarely lands on the short answer. Two systematic steps do:

* **enumeration** — every valid tree of up to :data:`ENUMERATE_LENGTH` tokens is scored
  once at the start (about ``n_inputs²`` trees: 8 × 10^3 for Hopper, a fraction of a second;
  2 × 10^5 for Ant, whose start takes seconds);
* **expansion** — each iteration, the *complete* one-step neighbourhood of a few kept
  trees is scored: every point change, every wrap in a unary operator, every wrap in a
  binary operator with a leaf or a kept small tree as the other argument, every
  replacement of a subtree by a kept small tree and every hoist.

Trees are kept per length under three criteria: R itself; R after the best affine
rescaling, ``1 / (1 + sqrt(1 - ρ²))`` with ρ the correlation with the cost, which keeps trees
of the right shape and the wrong scale or offset (``abs(torso_angle)`` for the step above,
``forward_velocity`` for ``0.5 * forward_velocity``); and the same with rank correlation,
which keeps trees that order the samples as the cost does (``-n2(forward_velocity)`` for
``exp(-n2(forward_velocity))``). Such trees are one wrap away from the answer. This is the beam search of symbolic-regression practice (FFX, the brute-force
stage of AI Feynman) run beside the generator; the generator is trained on what it finds
through its replay memory, as with the genetic operators of
:mod:`iil_studio.discovery.mutation`.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from itertools import chain

import numpy as np
from numba import njit

from iil_studio.discovery.library import TokenLibrary
from iil_studio.discovery.training_signal import cost_scale
from iil_studio.symbolic.evaluate import BatchEvaluator
from iil_studio.symbolic.operators import INVERSE_PAIRS, SANITISE_VALUE
from iil_studio.symbolic.tree import Const, Op, Token, Tree, Var

#: Trees up to this many tokens are all scored at the start.
ENUMERATE_LENGTH = 3
#: Operators whose arguments commute: a wrap needs to put the new argument on one side only.
COMMUTATIVE = frozenset({"add", "mul", "min", "max", "dist", "and", "or", "equal_to"})
#: ``smaller_than(a, b)`` is ``greater_than(b, a)``: wrapping in one of them on both sides covers both.
MIRRORED = frozenset({"smaller_than"})
#: Trees scored per evaluator call (bounds the (trees, samples) value matrix).
CHUNK = 512
#: What trees are kept for: R; R after the best affine map ``a x + b`` (the right shape at
#: the wrong scale); R after the best monotone map (the right order: ``-n2(v)`` for
#: ``exp(-n2(v))``, one wrap away).
CRITERIA = ("r", "affine", "monotone")
#: Rows on which ranks are compared for the monotone criterion.
RANK_ROWS = 512
#: Rows on which residual partners are matched.
RESIDUAL_ROWS = 512
#: Residual partners tried per operator when a tree is expanded.
RESIDUAL_PARTNERS = 6


def valid(tokens: Sequence[Token], lib: TokenLibrary) -> bool:
    """Whether ``tokens`` (one complete tree) obey the generator's rules: known tokens,
    within the length limits, no operator over constants only, no trivial inverse pair."""
    if not lib.min_length <= len(tokens) <= lib.max_length:
        return False
    ids = lib.ids
    if any(t not in ids for t in tokens):
        return False
    # Scan right to left: "only constants below" is known for each subtree as it closes.
    stack: list[bool] = []
    for tok in reversed(tokens):
        if isinstance(tok, Op):
            args = [stack.pop() for _ in range(tok.arity)]
            if all(args):
                return False
            stack.append(False)
        else:
            stack.append(isinstance(tok, Const))
    if stack[0]:
        return False
    for a, b in zip(tokens, tokens[1:]):
        if isinstance(a, Op) and isinstance(b, Op) and a.arity == 1 and (a.name, b.name) in INVERSE_PAIRS:
            return False
    return True


def enumerate_trees(lib: TokenLibrary, max_length: int = ENUMERATE_LENGTH) -> list[Tree]:
    """Every valid tree of ``lib`` with at most ``max_length`` tokens."""
    out: list[Tree] = []

    def grow(prefix: list[Token], open_slots: int) -> None:
        if open_slots == 0:
            if valid(prefix, lib):
                out.append(Tree.trusted(tuple(prefix)))
            return
        for tok in lib.tokens:
            # Each open slot needs at least one more token.
            if len(prefix) + 1 + open_slots - 1 + tok.arity <= max_length:
                prefix.append(tok)
                grow(prefix, open_slots - 1 + tok.arity)
                prefix.pop()

    grow([], 1)
    return out


def condition_trees(lib: TokenLibrary) -> list[Tree]:
    """Conditions on one input against a constant, the vocabulary of reward trees, in the
    forms that need more than :data:`ENUMERATE_LENGTH` tokens: ``is_positive(x ± c)``,
    ``is_negative(x ± c)`` and ``greater_than`` / ``smaller_than`` of ``abs(x)`` or ``-x``
    and ``c`` (only those the library can spell)."""
    names = {t.name: t for t in lib.tokens if isinstance(t, Op)}
    inputs = [t for t in lib.tokens if isinstance(t, Var)]
    consts = [t for t in lib.tokens if isinstance(t, Const) and t.value != 0.0]
    out: list[tuple[Token, ...]] = []
    for x in inputs:
        for c in consts:
            for test in ("is_positive", "is_negative"):
                for shift in ("add", "sub"):
                    if test in names and shift in names:
                        out.append((names[test], names[shift], x, c))
            for cmp in ("greater_than", "smaller_than"):
                for u in ("abs", "neg"):
                    if cmp in names and u in names:
                        out.append((names[cmp], names[u], x, c))
    return [Tree.trusted(t) for t in out if valid(t, lib)]


def _standardise(v: np.ndarray) -> np.ndarray:
    """Rows of ``v`` with mean 0 and mean square 1 (constant rows: 0)."""
    v_c = v - v.mean(axis=1, keepdims=True)
    sd = np.sqrt(np.mean(v_c * v_c, axis=1, keepdims=True))
    return np.divide(v_c, sd, out=np.zeros_like(v_c), where=sd > 1e-12)


def _ranks(v: np.ndarray) -> np.ndarray:
    """The rank of each entry within its row (ties broken by position), float64: one sort
    and a scatter rather than argsort twice."""
    order = np.argsort(v, axis=1)
    ranks = np.empty(v.shape, dtype=np.float64)
    np.put_along_axis(ranks, order, np.broadcast_to(np.arange(v.shape[1], dtype=np.float64), v.shape), axis=1)
    return ranks


def _fit_of(rho: np.ndarray) -> np.ndarray:
    """R = 1 / (1 + NRMSE) of the best affine fit of a tree with correlation ``rho``."""
    rho = np.clip(np.nan_to_num(rho), -1.0, 1.0)
    return 1.0 / (1.0 + np.sqrt(1.0 - rho * rho))


def _wrap_variants(lib: TokenLibrary) -> list[tuple[Op, bool]]:
    """(binary operator, the new argument goes first) pairs that a wrap needs to try."""
    out = []
    for tok in lib.tokens:
        if isinstance(tok, Op) and tok.arity == 2 and tok.name not in MIRRORED:
            out.append((tok, False))
            if tok.name not in COMMUTATIVE:
                out.append((tok, True))
    return out


def neighbours(tree: Tree, lib: TokenLibrary, partners: Sequence[Tree]) -> Iterator[tuple[Token, ...]]:
    """Token sequences one step from ``tree`` (not checked for validity; see :func:`valid`).

    :param partners: small trees used as the other argument of a wrap and as replacements.
    """
    toks = tree.tokens
    leaves = [(t,) for t in lib.tokens if t.arity == 0]
    others = leaves + [p.tokens for p in partners]
    unary = [t for t in lib.tokens if isinstance(t, Op) and t.arity == 1]
    wraps = _wrap_variants(lib)
    ternary = [t for t in lib.tokens if isinstance(t, Op) and t.arity == 3]
    consts = [(t,) for t in lib.tokens if isinstance(t, Const)]
    for i, tok in enumerate(toks):
        end = tree.subtree_end(i)
        head, sub, tail = toks[:i], toks[i:end], toks[end:]
        for t in lib.tokens:  # point change
            if t.arity == tok.arity and t != tok:
                yield head + (t,) + toks[i + 1 :]
        for op in unary:
            yield head + (op,) + sub + tail
        for op, first in wraps:
            for other in others:
                yield head + (op,) + ((*other, *sub) if first else (*sub, *other)) + tail
        for op in ternary:
            # if_then_else(sub, b, cond): keep sub where a kept tree holds, else a constant.
            for b in consts:
                for cond in partners:
                    yield head + (op, *sub, *b, *cond.tokens) + tail
        for p in partners:
            yield head + p.tokens + tail
        for j in range(i + 1, end):  # hoist a proper subtree into this position
            yield head + toks[j : tree.subtree_end(j)] + tail


@lru_cache(maxsize=2)
def start_trees(lib: TokenLibrary, enumerate_length: int = ENUMERATE_LENGTH) -> tuple[Tree, ...]:
    """The trees a search scores first: :func:`enumerate_trees` and :func:`condition_trees`,
    shortest first (0: none).

    Kept for the library's next search: every refit of a training run starts a search on
    the same library, and on Ant listing these 2 × 10^5 trees took about 2 s of a 10 s
    refit, and their prefixes (computed once per tree) as long again."""
    if enumerate_length <= 0:
        return ()
    return tuple(sorted(enumerate_trees(lib, enumerate_length) + condition_trees(lib), key=len))


@lru_cache(maxsize=2)
def _start_hashes(lib: TokenLibrary, enumerate_length: int) -> frozenset[int]:
    # What a search's ``seen`` starts from: hashing 2 × 10^5 token tuples is 0.2 s.
    return frozenset(hash(t.tokens) for t in start_trees(lib, enumerate_length))


_MIX_1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX_2 = np.uint64(0x94D049BB133111EB)
_KEYS = (np.uint64(0x9E3779B97F4A7C15), np.uint64(0xD1B54A32D192ED03))


@njit(cache=True, inline="always")
def _mix(z):
    # The splitmix64 finaliser: every input bit moves every output bit.
    z = (z ^ (z >> np.uint64(30))) * _MIX_1
    z = (z ^ (z >> np.uint64(27))) * _MIX_2
    return z ^ (z >> np.uint64(31))


@njit(cache=True)
def _row_digests(bits):
    """(n, 2) 128-bit digests of the rows of ``bits``, (n, m) uint64: two sums of the mixed
    words, each word tagged with its column under its own key, so that the sums depend on
    the order of the words."""
    n, m = bits.shape
    out = np.empty((n, 2), dtype=np.uint64)
    k1, k2 = _KEYS
    for i in range(n):
        h1 = np.uint64(0)
        h2 = np.uint64(0)
        for j in range(m):
            w = bits[i, j]
            c = np.uint64(j + 1)
            h1 += _mix(w ^ (c * k1))
            h2 += _mix(w ^ (c * k2))
        out[i, 0] = h1
        out[i, 1] = h2
    return out


def _function_pool(trees: Sequence[Tree], X: np.ndarray) -> tuple[list[Tree], np.ndarray]:
    """One tree per function among ``trees`` (the first of those with equal values on the
    rows of ``X``, to 6 decimals), in their order, and their values, float32 (what the
    evaluator computes).

    Evaluated :data:`CHUNK` trees at a time and told apart by a 128-bit digest of each
    rounded row (a collision is about as likely as 10^-29 for Ant's pool), so that memory
    stays near the pool's own size: the short trees number ``~ n_inputs²`` (8 × 10^3 for
    Hopper's 14 inputs, 2 × 10^5 for Ant's 113), and one (trees, rows) float64 matrix of
    them, rounded and sorted by ``np.unique`` row by row, made Ant's start take 3.5 GB more
    and 37 s (``benchmarks/bench_neighbourhood.py``). The digest is compiled: BLAKE2 over
    each 4 kB row took 2 s of Ant's start."""
    evaluator = BatchEvaluator(X, cache_bytes=0)
    seen: set[bytes] = set()
    kept: list[Tree] = []
    blocks: list[np.ndarray] = []
    for s in range(0, len(trees), CHUNK):
        chunk = trees[s : s + CHUNK]
        v = evaluator.evaluate(list(chunk)).values
        v[~np.isfinite(v)] = SANITISE_VALUE
        rounded = v.astype(np.float64)
        np.round(rounded, 6, out=rounded)
        rounded += 0.0  # -0.0 into 0.0: equal values, other bits
        digests = _row_digests(rounded.view(np.uint64)).tobytes()
        take = []
        for i in range(len(chunk)):
            digest = digests[16 * i : 16 * i + 16]
            if digest not in seen:
                seen.add(digest)
                take.append(i)
        kept.extend(chunk[i] for i in take)
        blocks.append(v[take])
    values = np.concatenate(blocks) if blocks else np.zeros((0, len(X)), dtype=np.float32)
    return kept, values


#: Pool rows converted to float64 at a time by :func:`_pool_products` (1 MB at 512 rows, so
#: that the block stays in cache for both products).
POOL_BLOCK = 256


def _pool_products(pool: np.ndarray, w: np.ndarray, w_square: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray | None]:
    """``pool @ w`` and ``pool² @ w_square`` in float64, in one pass over the pool block by
    block, so that a float32 pool needs no float64 copy of itself."""
    dots = np.empty((len(pool), w.shape[1]))
    squares = None if w_square is None else np.empty((len(pool), w_square.shape[1]))
    for s in range(0, len(pool), POOL_BLOCK):
        b = pool[s : s + POOL_BLOCK].astype(np.float64)
        dots[s : s + len(b)] = b @ w
        if squares is not None:
            b *= b
            squares[s : s + len(b)] = b @ w_square
    return dots, squares


@dataclass
class _Kept:
    """The best few trees of one length under one criterion."""

    size: int
    items: dict[str, tuple[float, Tree]] = field(default_factory=dict)
    #: The worst kept score (-inf while empty).
    floor: float = -math.inf

    def beaten(self, score: float) -> bool:
        """``score`` cannot enter: the table is full and it is no better than the worst."""
        return len(self.items) >= self.size and score <= self.floor

    def offer(self, key: str, score: float, tree: Tree) -> None:
        if key in self.items or self.beaten(score):
            return
        if any(abs(score - s) < 1e-9 for s, _ in self.items.values()):
            # The same score at the same length is almost always the same function
            # (neg(x) and x under the shape criterion): keep the first, not both.
            return
        self.items[key] = (score, tree)
        if len(self.items) > self.size:
            worst = min(self.items, key=lambda k: self.items[k][0])
            del self.items[worst]
        # Kept up to date here: beaten() asks for it for every scored tree.
        self.floor = min(s for s, _ in self.items.values())


class NeighbourhoodSearch:
    """Kept trees per length and their neighbourhoods, scored on fixed fitting data.

    :param lib: the (flat) library the trees come from.
    :param X: the samples trees are scored on (a subsample of the fitting data: the scores
        only rank trees; what is offered to the search is rescored on all of it).
    :param cost: their cost.
    :param enumerate_length: every tree up to this many tokens is scored first (0: none).
    :param keep: trees kept per length and criterion.
    :param partners: kept small trees used as wrap arguments and replacements.
    :param partner_length: longest tree used as a partner.
    :param expand_length: longest tree whose neighbourhood is expanded (longer trees are
        the generator's and the genetic operators' business).
    """

    def __init__(self, lib: TokenLibrary, X: np.ndarray, cost: np.ndarray, enumerate_length: int = ENUMERATE_LENGTH,
                 keep: int = 6, partners: int = 12, partner_length: int = 4, expand_length: int = 14) -> None:
        self.lib = lib
        self.evaluator = BatchEvaluator(X)
        self.cost = np.asarray(cost, dtype=np.float64)
        self.keep = keep
        self.n_partners = partners
        self.partner_length = partner_length
        self.expand_length = expand_length
        #: Per criterion (:data:`CRITERIA`), the kept trees of each length.
        self.kept: list[dict[int, _Kept]] = [{} for _ in CRITERIA]
        self._rank_rows = min(len(self.cost), RANK_ROWS)
        self.expanded: set[str] = set()
        self.seen: set[int] = set()
        self.evaluations = 0
        # Shortest first: one-token and two-token answers are found in the first iteration.
        self._pending: list[Tree] = list(start_trees(lib, enumerate_length))
        self._first: list[Tree] = []
        self.seen.update(_start_hashes(lib, enumerate_length))
        # The enumerated trees' values on a few rows: the pool that residual partners
        # (see :meth:`_residual_partners`) are picked from, one tree per function
        # (is_positive(x), sqrt(is_positive(x)), ... are one), so that the partners picked
        # are different functions.
        self._rows = np.arange(0, len(self.cost), max(1, len(self.cost) // RESIDUAL_ROWS))[:RESIDUAL_ROWS]
        self._pool, self._pool_values = _function_pool(self._pending, X[self._rows])
        ones = np.ones((len(self._rows), 1))
        self._pool_norms = _pool_products(self._pool_values, ones, ones)[1][:, 0]

    def score(self, trees: Sequence[Tree]) -> np.ndarray:
        """(3, n) scores of each tree under :data:`CRITERIA`: R, R after the best affine
        rescaling, and the same for ranks (chunked, so memory stays bounded)."""
        out = np.empty((len(CRITERIA), len(trees)))
        c = self.cost
        scale = cost_scale(c)
        c_rank = _standardise(_ranks(c[None, : self._rank_rows]))[0]
        c_std = _standardise(c[None, :])[0]
        for s in range(0, len(trees), CHUNK):
            v = self.evaluator.evaluate(list(trees[s : s + CHUNK])).values.astype(np.float64)
            # float32 values that overflowed the float32 range are inf here; score them as 0.
            v[~np.isfinite(v)] = SANITISE_VALUE
            diff = v - c[None, :]
            out[0, s : s + len(v)] = 1.0 / (1.0 + np.sqrt(np.einsum("ij,ij->i", diff, diff) / c.size) / scale)
            out[1, s : s + len(v)] = _fit_of(_standardise(v) @ c_std / c.size)
            ranks = _ranks(v[:, : self._rank_rows])
            out[2, s : s + len(v)] = _fit_of(_standardise(ranks) @ c_rank / c_rank.size)
        self.evaluations += len(trees)
        return out

    def consider(self, trees: Sequence[Tree], scores: np.ndarray, first: bool = False, seen: bool = False) -> None:
        """Keep the best of ``trees`` per length under each criterion; with ``first``, their
        neighbourhoods are expanded before any other (the search's current best); with
        ``seen``, the trees are already marked as seen (hashing them again costs)."""
        for i, tree in enumerate(trees):
            n = len(tree)
            if n > self.expand_length:
                continue
            if not seen:
                self.seen.add(hash(tree.tokens))
            for table, score in zip(self.kept, scores[:, i].tolist()):
                kept = table.get(n)
                if kept is None:
                    kept = table[n] = _Kept(self.keep)
                elif kept.beaten(score):
                    continue  # most trees: skip building their key
                kept.offer(tree.prefix(), score, tree)
            if first and tree.prefix() not in self.expanded:
                self._first.append(tree)

    def _kept_at(self, n: int) -> dict[str, tuple[float, Tree]]:
        pool: dict[str, tuple[float, Tree]] = {}
        for table in self.kept:
            for key, (s, t) in table.get(n, _Kept(0)).items.items():
                if key not in pool or pool[key][0] < s:
                    pool[key] = (s, t)
        return pool

    def partners(self) -> list[Tree]:
        """The best kept small trees (all criteria), best first."""
        pool = {k: v for n in range(1, self.partner_length + 1) for k, v in self._kept_at(n).items()}
        best = sorted(pool.values(), key=lambda v: -v[0])[: self.n_partners]
        return [t for _, t in best]

    def _next_to_expand(self) -> Tree | None:
        """The next kept tree to expand: one marked ``first``, else the best unexpanded
        tree of the shortest length that has one."""
        while self._first:
            tree = self._first.pop(0)
            if tree.prefix() not in self.expanded:
                return tree
        for n in sorted(set().union(*self.kept)):
            items = [(s, t) for k, (s, t) in self._kept_at(n).items() if k not in self.expanded]
            if items:
                return max(items, key=lambda v: v[0])[1]
        return None

    def step(self, budget: int) -> tuple[list[Tree], np.ndarray]:
        """Score about ``budget`` new trees: the enumerated short trees first, then the
        whole neighbourhood of one kept tree after another (a neighbourhood larger than
        the budget carries over to the next call). Returns the new trees with their R
        (empty once every kept tree has been expanded)."""
        while len(self._pending) < budget:
            tree = self._next_to_expand()
            if tree is None:
                break
            self.expanded.add(tree.prefix())
            self._pending.extend(self._neighbourhood(tree))
        fresh, self._pending = self._pending[:budget], self._pending[budget:]
        if not fresh:
            return [], np.zeros(0)
        scores = self.score(fresh)
        self.consider(fresh, scores, seen=True)
        return fresh, scores[0]

    def _residual_partners(self, tree: Tree) -> Iterator[tuple[Token, ...]]:
        """``op(tree, g)`` for the pooled small trees g closest to what ``tree`` leaves
        unexplained: ``c - x`` for add, ``x - c`` for sub, ``c / x`` for mul.

        This is how sums and products of a term and a condition are found: for
        ``0.5 * forward_velocity + is_negative(torso_angle + 0.1)``, expanding
        ``0.5 * forward_velocity`` offers ``+ is_negative(torso_angle)``, one wrap from the answer.
        """
        if not len(self._pool):
            return
        x = self.evaluator.evaluate([tree]).values[0].astype(np.float64)[self._rows]
        c = self.cost[self._rows]
        ok = np.abs(x) > 1e-3
        targets = {"add": (c - x, None), "sub": (x - c, None), "mul": (np.where(ok, c / np.where(ok, x, 1.0), 0.0), ok)}
        ops = {t.name: t for t in self.lib.tokens if isinstance(t, Op) and t.name in targets}
        if not ops:
            return
        # |g - t|^2 = |g|^2 - 2 g.t + |t|^2, and |t|^2 is the same for every g: products with
        # the pool instead of a pool-sized difference array per target, all in one pass.
        masks = {name: mask.astype(np.float64) for name in ops if (mask := targets[name][1]) is not None}
        w = np.stack([targets[name][0] * masks.get(name, 1.0) for name in ops], axis=1)
        dots, masked = _pool_products(self._pool_values, w, np.stack(list(masks.values()), axis=1) if masks else None)
        # |g|^2 over the mask's rows for mul, over all of them otherwise.
        norms = {name: masked[:, k] for k, name in enumerate(masks)}
        for j, (name, op) in enumerate(ops.items()):
            err = norms.get(name, self._pool_norms) - 2.0 * dots[:, j]
            k = min(RESIDUAL_PARTNERS, err.size)
            best = np.argpartition(err, k - 1)[:k]
            for i in best[np.argsort(err[best])]:
                yield (op, *tree.tokens, *self._pool[i].tokens)

    def _neighbourhood(self, tree: Tree) -> list[Tree]:
        """The valid neighbours of ``tree`` not scored or queued before (marked as seen);
        residual partners first."""
        out = []
        for toks in chain(self._residual_partners(tree), neighbours(tree, self.lib, self.partners())):
            h = hash(toks)
            if h in self.seen:
                continue
            self.seen.add(h)
            if valid(toks, self.lib):
                out.append(Tree.trusted(toks))
        return out
