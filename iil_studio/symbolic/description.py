"""The "Explain this reward" view: what a reward tree rewards, in plain English, measured on data.

:func:`describe_reward` takes a reward and samples of its inputs (the rows of (obs, act),
e.g. a :class:`~iil_studio.discovery.dataset.CostDataset`'s ``X``) and returns a
:class:`RewardDescription`:

* **Input importance** by permutation: for each input the reward reads, that column is
  shuffled (seeded) and the mean squared change of the reward measured; the changes are
  normalised to shares that sum to 1. An input the reward does not read gets 0, and so
  does one whose shuffling changes nothing on this data. Shares compare inputs with each
  other; they are not a variance decomposition when inputs interact (a product counts
  each factor's effect in full).
* **Top-level branches**: the children of the root, read the way a person would. A sum
  (``add``/``sub`` chains) is split into its signed terms, a product (``mul`` chains)
  into its factors, ``if_then_else(a, b, c)`` into its condition ``c``, then-branch ``a``
  and else-branch ``b``; any other operator into its arguments. A hierarchical reward is
  split the same way at its HI tree (formulas keep the references ``x_k``), followed by
  one branch per LO tree. Every branch has its formula, a phrase ("rewards torso_height
  above 1.2", "adds 10 when s0 above 0.5", "penalises larger magnitude of thigh_torque
  (weight 0.1)"), its mean value, how often it is *active* and the inputs it reads.
* ``text``, a few sentences and bullets built from the above, and :meth:`RewardDescription.markdown`.

*Active* means non-zero, except for a condition (true: ``> 0``) and the branches of an
``if_then_else`` (chosen by the condition and non-zero there).

The reference evaluator (float64, :func:`~iil_studio.symbolic.evaluate.evaluate_naive`)
is used: no compilation, and at most ``max_rows`` rows (a seeded subsample) keep a
description within a fraction of a second.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.evaluate import evaluate_naive
from iil_studio.symbolic.operators import OPERATORS
from iil_studio.symbolic.text import to_infix
from iil_studio.symbolic.tree import (
    Const,
    HierarchicalReward,
    InputSpace,
    Op,
    Reward,
    Tree,
    as_tree,
    format_path,
)

__all__ = ["BranchDescription", "BranchRole", "RewardDescription", "describe_reward"]

BranchRole = Literal["term", "factor", "condition", "then", "else", "argument", "whole", "lo"]

#: Most rows a description evaluates; larger data sets are subsampled (seeded).
MAX_ROWS = 20_000
#: Most branches listed in :attr:`RewardDescription.text` (all are in ``branches``).
MAX_TEXT_BRANCHES = 8


@dataclass(frozen=True)
class BranchDescription:
    """One top-level branch of a reward and what it does on the data.

    :param target: the tree it is in, as an edit target: ``"tree"``, ``"hi"`` or ``"lo:k"``.
    :param path: its node path text (``"root.0"``), for the editor and the tree view.
    :param role: ``"term"`` of a sum, ``"factor"`` of a product, ``"condition"``/``"then"``/
        ``"else"`` of an if_then_else, ``"argument"`` of another operator, ``"whole"`` (the
        root is a leaf) or ``"lo"`` (a LO tree of a hierarchical reward).
    :param formula: its infix text (inputs by name, LO trees as ``x_k``).
    :param phrase: what it rewards, in words.
    :param mean: its mean value over the rows.
    :param active: share of rows where it is active (see the module docstring).
    :param contribution: mean amount it adds to the reward (terms: sign times mean; then and
        else: mean over all rows of its value where chosen, 0 elsewhere; a leaf root: the
        mean); ``None`` where it does not add (factors, conditions, arguments, LO trees).
    :param inputs: names of the inputs it reads (through its ``x_k`` too), in input order.
    :param sign: -1 for a term that is subtracted, else 1.
    """

    target: str
    path: str
    role: BranchRole
    formula: str
    phrase: str
    mean: float
    active: float
    contribution: float | None
    inputs: tuple[str, ...]
    sign: int = 1

    @property
    def sentence(self) -> str:
        """One line about the branch: formula, phrase, activity, mean, inputs."""
        act = "true" if self.role == "condition" else "active"
        parts = [f"{act} on {_percent(self.active)} of rows"]
        if self.contribution is not None:
            parts.append(f"mean contribution {_signed(self.contribution)}")
        else:
            parts.append(f"mean {_num(self.mean)}")
        reads = f"; reads {', '.join(self.inputs)}" if self.inputs else "; reads no input"
        lead = "minus " if self.sign < 0 else ""
        return f"{lead}{self.formula}: {self.phrase} ({', '.join(parts)}{reads})"


@dataclass(frozen=True)
class RewardDescription:
    """What a reward rewards, measured on data (see :func:`describe_reward`).

    :param formula: the executable reward's infix text (flattened if hierarchical).
    :param structure: the shape of the top level in words, e.g. ``"a sum of 2 terms"``.
    :param input_importance: ``(name, share)`` for every input column, largest first
        (ties in input order); the shares sum to 1, or are all 0 where no input changes
        the reward on the data.
    :param branches: the top-level branches (then the LO trees of a hierarchical reward).
    :param text: a short plain-English description.
    :param reward_mean: mean reward over the rows used.
    :param reward_std: its standard deviation.
    :param n_rows: rows used (after subsampling).
    :param n_rows_total: rows given.
    :param max_inputs: most inputs named in :attr:`text` and :meth:`markdown`.
    """

    formula: str
    structure: str
    input_importance: list[tuple[str, float]]
    branches: list[BranchDescription]
    text: str
    reward_mean: float
    reward_std: float
    n_rows: int
    n_rows_total: int
    max_inputs: int = 5

    def markdown(self) -> str:
        """The description as Markdown: formula, summary, an importance table and the branches.

        :return: Markdown text (for ``gui.add_markdown`` or a report).
        """
        lines = ["**Explain this reward**", "", f"`{self.formula}`", "", _summary(self), ""]
        top = [(n, s) for n, s in self.input_importance if s > 0][: self.max_inputs]
        if top:
            lines += ["| input | share of influence |", "|---|---|"]
            lines += [f"| `{n}` | {_percent(s)} |" for n, s in top]
            lines.append("")
        lines += [f"**Structure:** {self.structure}.", ""]
        for b in self.branches:
            act = "true" if b.role == "condition" else "active"
            stat = (
                f"mean contribution {_signed(b.contribution)}" if b.contribution is not None else f"mean {_num(b.mean)}"
            )
            reads = ", ".join(f"`{n}`" for n in b.inputs) or "no input"
            lead = "minus " if b.sign < 0 else ""
            lines.append(
                f"- *{b.role}* {lead}`{b.formula}` — {b.phrase}; {act} on {_percent(b.active)} of rows, "
                f"{stat}; reads {reads}."
            )
        return "\n".join(lines).rstrip() + "\n"


# -- number formatting -----------------------------------------------------------------------


def _num(v: float) -> str:
    text = f"{v:.4g}"
    if "e" in text:
        mant, exp = text.split("e")
        text = f"{mant}e{int(exp)}"
    return "0" if text == "-0" else text


def _signed(v: float) -> str:
    return _num(v) if v < 0 else "+" + _num(v)


def _percent(share: float) -> str:
    if 0 < share < 0.01:
        return "<1%"
    if 0.99 < share < 1:
        return ">99%"
    return f"{share * 100:.0f}%"


# -- input checks ----------------------------------------------------------------------------


def _samples(data: object, inputs: InputSpace | None, tree: Tree) -> tuple[np.ndarray, InputSpace]:
    """Validated float64 samples and the input names, or a :class:`RewardError` that says
    what is wrong with them."""
    if inputs is None and isinstance(getattr(data, "inputs", None), InputSpace):
        inputs = data.inputs  # type: ignore[attr-defined]
    X = getattr(data, "X", data) if not isinstance(data, np.ndarray) else data
    X = np.asarray(X)
    if X.ndim != 2:
        raise RewardError(f"dataset_X must be a 2-D array (N rows, q inputs), got shape {X.shape}")
    if X.dtype == bool or not np.issubdtype(X.dtype, np.number) or np.issubdtype(X.dtype, np.complexfloating):
        raise RewardError(f"dataset_X must hold real numbers, got dtype {X.dtype}")
    if X.shape[0] == 0:
        raise RewardError(f"dataset_X has no rows (shape {X.shape}); a description needs data")
    X = X.astype(np.float64, copy=False)
    names = inputs if inputs is not None else InputSpace.default(X.shape[1])
    used = tree.variables()
    if used and max(used) >= X.shape[1]:
        j = max(used)
        raise RewardError(
            f"the reward reads input {names.name(j)} (column {j}) but dataset_X has only {X.shape[1]} column(s)"
        )
    if inputs is not None and inputs.size != X.shape[1]:
        raise RewardError(f"{inputs.size} input names for {X.shape[1]} columns of dataset_X")
    bad = ~np.isfinite(X)
    if bad.any():
        r, c = (int(i) for i in np.argwhere(bad)[0])
        raise RewardError(
            f"dataset_X holds {int(bad.sum())} NaN or inf value(s) (first at row {r}, column {names.name(c)}); "
            f"drop or fill those rows first"
        )
    return X, names


# -- phrases ---------------------------------------------------------------------------------


class _Phraser:
    """Words for the nodes of one tree: conditions, terms and their objects."""

    def __init__(self, tree: Tree, inputs: InputSpace) -> None:
        self.t = tree
        self.inputs = inputs

    def fx(self, i: int) -> str:
        return to_infix(Tree.trusted(self.t.tokens[i : self.t.subtree_end(i)]), self.inputs)

    def _group(self, i: int) -> str:
        # Parenthesise a compound expression inside a phrase ("higher (a + b)").
        text = self.fx(i)
        return f"({text})" if " " in text else text

    def const(self, i: int) -> float | None:
        tok = self.t.tokens[i]
        return tok.value if isinstance(tok, Const) else None

    def is_logic(self, i: int) -> bool:
        tok = self.t.tokens[i]
        return isinstance(tok, Op) and OPERATORS[tok.name].is_logic and tok.name != "if_then_else"

    def _compare(self, a: int, b_value: float | None, b: int | None, above: bool) -> str:
        """``a > b`` (``above``) or ``a < b`` in words, moving a constant offset of ``a`` across:
        ``torso_angle + 0.1 > 0`` reads "torso_angle above -0.1"."""
        word = lambda up: "above" if up else "below"
        if b_value is not None:
            tok = self.t.tokens[a]
            if isinstance(tok, Op) and tok.name in ("add", "sub"):
                left, right = self.t.children(a)
                cl, cr = self.const(left), self.const(right)
                if cr is not None and cl is None:
                    shifted = b_value - cr if tok.name == "add" else b_value + cr
                    return f"{self._group(left)} {word(above)} {_num(shifted)}"
                if cl is not None and cr is None:
                    if tok.name == "add":
                        return f"{self._group(right)} {word(above)} {_num(b_value - cl)}"
                    # c - x > b  <=>  x < c - b
                    return f"{self._group(right)} {word(not above)} {_num(cl - b_value)}"
            return f"{self._group(a)} {word(above)} {_num(b_value)}"
        assert b is not None
        return f"{self._group(a)} {word(above)} {self._group(b)}"

    def condition(self, i: int) -> str:
        """What makes node ``i`` true, in words ("torso_height above 1.2")."""
        tok = self.t.tokens[i]
        if isinstance(tok, Op):
            kids = self.t.children(i)
            if tok.name in ("greater_than", "smaller_than"):
                a, b = kids
                above = tok.name == "greater_than"
                if self.const(a) is not None and self.const(b) is None:
                    a, b, above = b, a, not above  # "1.2 < h" reads "h above 1.2"
                return self._compare(a, self.const(b), b, above)
            if tok.name in ("is_positive", "is_negative"):
                return self._compare(kids[0], 0.0, None, tok.name == "is_positive")
            if tok.name == "equal_to":
                return f"{self._group(kids[0])} equal to {self._group(kids[1])}"
            if tok.name in ("and", "or"):
                parts = []
                for c in kids:
                    text = self.condition(c)
                    ctok = self.t.tokens[c]
                    if isinstance(ctok, Op) and ctok.name in ("and", "or") and ctok.name != tok.name:
                        text = f"({text})"
                    parts.append(text)
                return f" {tok.name} ".join(parts)
        # Any other value is true where it is positive.
        return f"{self._group(i)} above 0"

    def noun(self, i: int) -> str:
        """What a positive weight on node ``i`` rewards ("higher s1")."""
        tok = self.t.tokens[i]
        if isinstance(tok, Op):
            kids = self.t.children(i)
            if tok.name in ("n2", "abs"):
                return f"larger magnitude of {self._group(kids[0])}"
            if tok.name == "dist":
                return f"larger distance between {self._group(kids[0])} and {self._group(kids[1])}"
        return f"higher {self._group(i)}"

    def _factors(self, i: int) -> tuple[float, list[int]]:
        """Constant coefficient and the other factors of a product chain (``mul``, ``neg``,
        ``div_by_10``, ``mult_by_10``), factors in left-to-right order."""
        coef = 1.0
        out: list[int] = []
        stack = [i]
        while stack:
            j = stack.pop()
            tok = self.t.tokens[j]
            if isinstance(tok, Const):
                coef *= tok.value
            elif isinstance(tok, Op) and tok.name == "mul":
                a, b = self.t.children(j)
                stack += [b, a]
            elif isinstance(tok, Op) and tok.name in ("neg", "div_by_10", "mult_by_10"):
                coef *= {"neg": -1.0, "div_by_10": 0.1, "mult_by_10": 10.0}[tok.name]
                stack.append(self.t.children(j)[0])
            else:
                out.append(j)
        return coef, out

    def term(self, i: int, sign: int = 1) -> str:
        """What node ``i``, added with ``sign``, rewards."""
        coef, rest = self._factors(i)
        k = sign * coef
        if not rest:
            return f"adds a constant {_num(k)}" if k >= 0 else f"subtracts a constant {_num(-k)}"
        if k == 0:
            return "adds nothing (its weight is 0)"
        conds = [c for c in rest if self.is_logic(c)]
        others = [c for c in rest if c not in conds]
        when = " and ".join(self.condition(c) for c in conds)
        mag = abs(k)
        if not others:
            if mag == 1:
                return f"rewards {when}" if k > 0 else f"penalises {when}"
            return f"adds {_num(mag)} when {when}" if k > 0 else f"subtracts {_num(mag)} when {when}"
        obj = self.noun(others[0]) if len(others) == 1 else "higher " + " * ".join(self._group(c) for c in others)
        weight = "" if mag == 1 else f" (weight {_num(mag)})"
        text = f"{'rewards' if k > 0 else 'penalises'} {obj}{weight}"
        return f"{text} when {when}" if conds else text

    def factor(self, i: int) -> str:
        """What node ``i`` does as a factor of the reward."""
        c = self.const(i)
        if c is not None:
            return f"scales the reward by {_num(c)}"
        if self.is_logic(i):
            return f"gates the reward: non-zero only when {self.condition(i)}"
        return f"multiplies the reward by {self.fx(i)}"


# -- decomposition ---------------------------------------------------------------------------


def _top_level(tree: Tree) -> tuple[str, list[tuple[int, BranchRole, int]]]:
    """The structure in words and the top-level branches ``(token index, role, sign)``."""
    root = tree.tokens[0]
    if not isinstance(root, Op):
        return "a single leaf", [(0, "whole", 1)]
    if root.name in ("add", "sub", "mul"):
        chain = ("add", "sub") if root.name != "mul" else ("mul",)
        out: list[tuple[int, BranchRole, int]] = []
        role: BranchRole = "factor" if root.name == "mul" else "term"
        stack = [(0, 1)]
        while stack:
            i, s = stack.pop()
            tok = tree.tokens[i]
            if isinstance(tok, Op) and tok.name in chain:
                a, b = tree.children(i)
                # Pushed right first so that the left operand comes out first.
                stack += [(b, -s if tok.name == "sub" else s), (a, s)]
            else:
                out.append((i, role, s))
        what = "a product of {} factors" if root.name == "mul" else "a sum of {} terms"
        return what.format(len(out)), out
    kids = tree.children(0)
    if root.name == "if_then_else":
        a, b, c = kids
        return "a switch (if_then_else) on a condition", [(c, "condition", 1), (a, "then", 1), (b, "else", 1)]
    return f"{root.name} of {len(kids)} argument(s)", [(c, "argument", 1) for c in kids]


def _branches(
    tree: Tree,
    target: str,
    X: np.ndarray,
    inputs: InputSpace,
    refs: Sequence[np.ndarray] | None,
    ref_vars: Sequence[frozenset[int]],
) -> tuple[str, list[BranchDescription]]:
    ph = _Phraser(tree, inputs)
    structure, parts = _top_level(tree)
    sub_values = {i: evaluate_naive(Tree.trusted(tree.tokens[i : tree.subtree_end(i)]), X, refs) for i, _, _ in parts}
    cond_true: np.ndarray | None = None
    for i, role, _ in parts:
        if role == "condition":
            cond_true = sub_values[i] > 0
    out: list[BranchDescription] = []
    for i, role, sign in parts:
        v = sub_values[i]
        sub = Tree.trusted(tree.tokens[i : tree.subtree_end(i)])
        used = set(sub.variables())
        for k in sub.refs():
            used |= ref_vars[k - 1]
        names = tuple(inputs.name(j) for j in sorted(used))
        nonzero = v != 0
        contribution: float | None = None
        if role == "condition":
            active = float(np.mean(v > 0))
            phrase = f"switches on {ph.condition(i)}"
        elif role in ("then", "else"):
            assert cond_true is not None
            chosen = cond_true if role == "then" else ~cond_true
            active = float(np.mean(chosen & nonzero))
            contribution = float(np.mean(np.where(chosen, v, 0.0)))
            cond_idx = tree.children(0)[2]
            lead = f"when {ph.condition(cond_idx)}" if role == "then" else "otherwise"
            phrase = f"{lead}: {ph.term(i)}"
        elif role == "factor":
            active = float(np.mean(nonzero))
            phrase = ph.factor(i)
        elif role == "argument":
            active = float(np.mean(nonzero))
            pos = tree.children(0).index(i) + 1
            phrase = f"argument {pos} of {tree.tokens[0].name}: {ph.term(i)}"  # type: ignore[union-attr]
        else:
            active = float(np.mean(nonzero))
            contribution = sign * float(np.mean(v))
            phrase = ph.term(i, sign)
        out.append(
            BranchDescription(
                target=target,
                path=format_path(tree.paths[i]),
                role=role,
                formula=ph.fx(i),
                phrase=phrase,
                mean=float(np.mean(v)),
                active=active,
                contribution=contribution,
                inputs=names,
                sign=sign,
            )
        )
    return structure, out


def _importance(
    tree: Tree, X: np.ndarray, base: np.ndarray, rng: np.random.Generator, inputs: InputSpace
) -> list[tuple[str, float]]:
    """Permutation importance of every column, as shares; unread columns get 0."""
    q = X.shape[1]
    raw = np.zeros(q)
    work = X.copy()
    for j in sorted(tree.variables()):
        work[:, j] = X[rng.permutation(X.shape[0]), j]
        raw[j] = float(np.mean((evaluate_naive(tree, work) - base) ** 2))
        work[:, j] = X[:, j]
    total = float(raw.sum())
    shares = raw / total if total > 0 and np.isfinite(total) else np.zeros(q)
    order = sorted(range(q), key=lambda j: (-shares[j], j))
    return [(inputs.name(j), float(shares[j])) for j in order]


def _summary(d: RewardDescription) -> str:
    rows = f"a random {d.n_rows} of {d.n_rows_total} rows" if d.n_rows < d.n_rows_total else f"{d.n_rows} rows"
    head = f"Over {rows}, the reward averages {_num(d.reward_mean)} (std {_num(d.reward_std)})."
    top = [(n, s) for n, s in d.input_importance if s > 0]
    if top and d.max_inputs > 0:
        named = ", ".join(f"{n} ({_percent(s)})" for n, s in top[: d.max_inputs])
        more = f" and {len(top) - d.max_inputs} more" if len(top) > d.max_inputs else ""
        infl = f"It depends most on {named}{more}."
    elif top:
        infl = f"It depends on {len(top)} input(s)."
    else:
        infl = "No input changes it on this data."
    idle = [n for n, s in d.input_importance if s == 0]
    if idle and top:
        listed = ", ".join(idle[:5]) + (f" and {len(idle) - 5} more" if len(idle) > 5 else "")
        infl += f" The other {len(idle)} input(s) have no influence ({listed})."
    return f"{head} {infl}"


def _text(d: RewardDescription) -> str:
    lines = [_summary(d), f"It is {d.structure}:"]
    for b in d.branches[:MAX_TEXT_BRANCHES]:
        lines.append(f"- {b.sentence}.")
    if len(d.branches) > MAX_TEXT_BRANCHES:
        lines.append(f"- ... and {len(d.branches) - MAX_TEXT_BRANCHES} more branch(es).")
    return "\n".join(lines)


def describe_reward(
    reward: Reward,
    dataset_X: np.ndarray | object,
    inputs: InputSpace | None = None,
    *,
    max_inputs: int = 5,
    seed: int = 0,
    max_rows: int = MAX_ROWS,
) -> RewardDescription:
    """Explain ``reward`` on data: input importance, top-level branches and a short text.

    :param reward: a :class:`Tree` or a :class:`HierarchicalReward`.
    :param dataset_X: samples (N, q), one column per input (obs then act), NaN-free; or an
        object with ``.X`` (and ``.inputs``), such as a ``CostDataset``.
    :param inputs: names of the q columns (default: the data set's, else ``s0 …``).
    :param max_inputs: most inputs named in the text.
    :param seed: seeds the subsample and the permutations, so a description is repeatable.
    :param max_rows: rows beyond this are subsampled (seeded) to this many.
    :return: the :class:`RewardDescription`.
    :raises RewardError: if the data is not 2-D, holds NaN or inf, has fewer columns than
        the reward reads, or disagrees with ``inputs``.
    """
    if not isinstance(reward, (Tree, HierarchicalReward)):
        raise RewardError(f"a reward is a Tree or a HierarchicalReward, got {type(reward).__name__}")
    if max_inputs < 0 or max_rows < 1:
        raise RewardError(f"max_inputs must be >= 0 and max_rows >= 1, got {max_inputs} and {max_rows}")
    flat = as_tree(reward)
    X, names = _samples(dataset_X, inputs, flat)
    n_total = X.shape[0]
    rng = np.random.default_rng(seed)
    if n_total > max_rows:
        X = X[np.sort(rng.choice(n_total, size=max_rows, replace=False))]
    base = evaluate_naive(flat, X)
    importance = _importance(flat, X, base, rng, names)

    if isinstance(reward, HierarchicalReward):
        lo_values = [evaluate_naive(lo, X) for lo in reward.lo]
        lo_vars = [lo.variables() for lo in reward.lo]
        hi_structure, branches = _branches(reward.hi, "hi", X, names, lo_values, lo_vars)
        for k, (lo, v) in enumerate(zip(reward.lo, lo_values), start=1):
            ph = _Phraser(lo, names)
            used = k in reward.hi.refs()
            branches.append(
                BranchDescription(
                    target=f"lo:{k}",
                    path="root",
                    role="lo",
                    formula=to_infix(lo, names),
                    phrase=f"defines x{k}, which on its own {ph.term(0)}"
                    + ("" if used else " (not used by the HI tree)"),
                    mean=float(np.mean(v)),
                    active=float(np.mean(v != 0)),
                    contribution=None,
                    inputs=tuple(names.name(j) for j in sorted(lo.variables())),
                )
            )
        structure = f"hierarchical: a HI tree over {len(reward.lo)} LO tree(s) x1..x{len(reward.lo)}; the HI tree is {hi_structure}"
    else:
        structure, branches = _branches(reward, "tree", X, names, None, [])

    desc = RewardDescription(
        formula=to_infix(flat, names),
        structure=structure,
        input_importance=importance,
        branches=branches,
        text="",
        reward_mean=float(np.mean(base)),
        reward_std=float(np.std(base)),
        n_rows=int(X.shape[0]),
        n_rows_total=int(n_total),
        max_inputs=max_inputs,
    )
    return replace(desc, text=_text(desc))
