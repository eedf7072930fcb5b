"""The autoregressive LSTM generator of reward trees (the paper's section 3.2, Fig. 2).

A :class:`GeneratorBank` holds K independent generators with the same library and runs
them as one batched computation (the K LO generators of Algorithm 1; K = 1 for a flat or
HI generator). Each generator emits a tree token by token in pre-order; the input at each
step is an embedding of the parent and the left sibling of the slot being filled, so the
network sees the tree's structure (as in DSO). Logits are squashed as in NAS,
``tanh_constant * tanh(logits / temperature)``, then the constraints of
:class:`ConstraintState` are applied as ``-inf`` masks. The masks are stored with the
sampled batch and applied again when log-probabilities are recomputed for the update, so
the gradient is taken under the same distribution that produced the samples.

Constraints (all hard):

* length: a token is allowed only if the tree can still be completed within
  ``max_length``; leaves are forbidden while the tree would end below ``min_length``;
* no constant-only subtrees: an operator's last argument may not be a constant when all
  its other arguments are constant-only, and the whole tree may not be a constant;
* no trivial inverse pairs: ``neg(neg(.))``, ``exp(log(.))``, ... (see
  :data:`~iil_studio.symbolic.operators.INVERSE_PAIRS`);
* HI/LO rules come from the library: logic operators and references only in HI libraries.

One soft prior (as DSO's soft length prior, one-sided): past position ``length_loc`` the
logits of operators are lowered by ``((t - length_loc) / length_scale)**2 / 2``, which
discourages bloated trees without forbidding any. It depends only on the position, so it
is recomputed, not stored, when log-probabilities are recomputed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from iil_studio.discovery.library import TokenLibrary
from iil_studio.symbolic.tree import Tree


class ConstraintState:
    """The partial trees of R rows being generated, and the masks their next token obeys.

    Rows are independent; all bookkeeping is vectorised over rows with numpy.
    """

    def __init__(self, lib: TokenLibrary, rows: int) -> None:
        self.lib = lib
        self.rows = rows
        self.none = lib.size  # id used for "no parent / no sibling"
        L = lib.max_length
        self.n = np.zeros(rows, dtype=np.int64)
        self.open = np.ones(rows, dtype=np.int64)
        self.sp = np.zeros(rows, dtype=np.int64)
        self.stack_tok = np.full((rows, L + 1), self.none, dtype=np.int64)
        self.stack_nchild = np.zeros((rows, L + 1), dtype=np.int64)
        self.stack_const_only = np.ones((rows, L + 1), dtype=bool)
        self.stack_last = np.full((rows, L + 1), self.none, dtype=np.int64)
        self._arity_ext = np.append(lib.arity, 0)

    @property
    def done(self) -> np.ndarray:
        """(R,) bool: the row's tree is complete."""
        return self.open == 0

    def inputs(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(parent id, left-sibling id) of the slot that rows ``r`` fill next."""
        top = np.maximum(self.sp[r] - 1, 0)
        has = self.sp[r] > 0
        parent = np.where(has, self.stack_tok[r, top], self.none)
        sibling = np.where(has, self.stack_last[r, top], self.none)
        return parent, sibling

    def mask(self, r: np.ndarray, parent: np.ndarray) -> np.ndarray:
        """(len(r), V) bool, True where a token is forbidden for the next position of
        rows ``r`` (whose parents are ``parent``, from :meth:`inputs`)."""
        lib = self.lib
        n, open_, sp = self.n[r], self.open[r], self.sp[r]
        room = lib.max_length - n - open_
        forbid = lib.arity[None, :] > room[:, None]
        # A leaf now would complete the tree (one open slot) before min_length.
        short = (open_ == 1) & (n + 1 < lib.min_length)
        forbid |= short[:, None] & (lib.arity == 0)[None, :]
        forbid |= lib.inverse_mask[parent]
        top = np.maximum(sp - 1, 0)
        last_slot = (sp > 0) & (self.stack_nchild[r, top] == self._arity_ext[parent] - 1)
        const_banned = (last_slot & self.stack_const_only[r, top]) | (sp == 0)
        forbid |= const_banned[:, None] & lib.is_const[None, :]
        forbid[open_ == 0] = False
        return forbid

    def step(self, r: np.ndarray, tokens: np.ndarray) -> None:
        """Append ``tokens`` to rows ``r`` (complete rows are left alone)."""
        live = self.open[r] > 0
        rows = r[live]
        tok = tokens[live]
        a = self.lib.arity[tok]
        self.n[rows] += 1
        self.open[rows] += a - 1
        push = a > 0
        pr, pt = rows[push], tok[push]
        sp = self.sp[pr]
        self.stack_tok[pr, sp] = pt
        self.stack_nchild[pr, sp] = 0
        self.stack_const_only[pr, sp] = True
        self.stack_last[pr, sp] = self.none
        self.sp[pr] += 1
        # A leaf completes a child; completing an operator's last child completes the
        # operator in turn, so bubble up until a node still waits for arguments.
        r = rows[~push]
        child_tok = tok[~push]
        child_const = self.lib.is_const[child_tok]
        while r.size:
            has = self.sp[r] > 0
            r, child_tok, child_const = r[has], child_tok[has], child_const[has]
            if not r.size:
                break
            top = self.sp[r] - 1
            self.stack_nchild[r, top] += 1
            self.stack_last[r, top] = child_tok
            self.stack_const_only[r, top] &= child_const
            full = self.stack_nchild[r, top] == self.lib.arity[self.stack_tok[r, top]]
            r, top = r[full], top[full]
            child_tok = self.stack_tok[r, top]
            child_const = self.stack_const_only[r, top]
            self.sp[r] -= 1


@dataclass
class TreeBatch:
    """Trees sampled (or teacher-forced) from a :class:`GeneratorBank`.

    Shapes use K generators, B trees each and L = the library's max length.

    :param ids: (K, B, L) token ids, padded with 0 after each tree's end.
    :param lengths: (K, B) number of tokens of each tree.
    :param parent: (K, B, L) parent id fed at each step.
    :param sibling: (K, B, L) left-sibling id fed at each step.
    :param masks: (K, B, L, V) forbidden tokens at each step.
    """

    ids: np.ndarray
    lengths: np.ndarray
    parent: np.ndarray
    sibling: np.ndarray
    masks: np.ndarray

    def trees(self, lib: TokenLibrary) -> list[list[Tree]]:
        """``trees[k][b]``: the tree spelled by each row."""
        return [lib.to_trees(self.ids[k], self.lengths[k]) for k in range(self.ids.shape[0])]

    def select(self, index: np.ndarray) -> TreeBatch:
        """Rows ``index`` (K, n) of each generator."""
        k = np.arange(self.ids.shape[0])[:, None]
        return TreeBatch(
            self.ids[k, index], self.lengths[k, index], self.parent[k, index], self.sibling[k, index],
            self.masks[k, index],
        )


class GeneratorBank(nn.Module):
    """K independent LSTM generators over one token library, run as one batched computation.

    :param lib: the token library.
    :param k: number of generators.
    :param hidden: LSTM hidden units (64 in the paper).
    :param embedding: size of the parent and sibling embeddings.
    :param tanh_constant: logits are squashed to ``[-tanh_constant, tanh_constant]`` (2.5).
    :param temperature: logits are divided by this before the squash (5.0).
    :param length_loc: position after which operators are softly discouraged (``None``: off).
    :param length_scale: width of that soft prior.
    :param generator: the random stream of the initial weights; ``None`` draws from torch's
        global one.
    """

    def __init__(
        self,
        lib: TokenLibrary,
        k: int = 1,
        hidden: int = 64,
        embedding: int = 16,
        tanh_constant: float = 2.5,
        temperature: float = 5.0,
        length_loc: float | None = 10.0,
        length_scale: float = 5.0,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.lib = lib
        self.k = k
        self.hidden = hidden
        self.tanh_constant = tanh_constant
        self.temperature = temperature
        t = np.arange(lib.max_length, dtype=np.float32)
        over = np.maximum(0.0, t - length_loc) / length_scale if length_loc is not None else np.zeros_like(t)
        prior = -0.5 * over[:, None] ** 2 * (lib.arity > 0)[None, :]
        self.register_buffer("length_prior", torch.from_numpy(prior.astype(np.float32)), persistent=False)
        V, H, E = lib.size, hidden, embedding
        s = 1.0 / math.sqrt(H)

        def uniform(*shape: int) -> nn.Parameter:
            return nn.Parameter(torch.empty(*shape).uniform_(-s, s, generator=generator))

        self.emb_parent = uniform(k, V + 1, E)
        self.emb_sibling = uniform(k, V + 1, E)
        self.w_ih = uniform(k, 2 * E, 4 * H)
        self.w_hh = uniform(k, H, 4 * H)
        self.b = uniform(k, 1, 4 * H)
        # A zero output layer starts every generator at the uniform distribution over
        # the allowed tokens, so early batches explore the whole library.
        self.w_out = nn.Parameter(torch.zeros(k, H, V))
        self.b_out = nn.Parameter(torch.zeros(k, 1, V))

    def _step(
        self, t: int, parent: torch.Tensor, sibling: torch.Tensor, h: torch.Tensor, c: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One LSTM step at position ``t`` for (K, n) parent/sibling ids; returns the
        squashed logits plus the length prior, (K, n, V)."""
        kk = torch.arange(self.k)[:, None]
        x = torch.cat([self.emb_parent[kk, parent], self.emb_sibling[kk, sibling]], dim=-1)
        gates = torch.baddbmm(self.b, x, self.w_ih) + torch.bmm(h, self.w_hh)
        i, f, g, o = gates.chunk(4, dim=-1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
        logits = torch.baddbmm(self.b_out, h, self.w_out)
        logits = self.tanh_constant * torch.tanh(logits / self.temperature) + self.length_prior[t]
        return logits, h, c

    @torch.no_grad()
    def sample(self, n: int, rng: np.random.Generator) -> TreeBatch:
        """Sample ``n`` trees from each of the K generators, drawing from ``rng``."""
        K, L, V = self.k, self.lib.max_length, self.lib.size
        state = ConstraintState(self.lib, K * n)
        ids = np.zeros((K * n, L), dtype=np.int64)
        parents = np.full((K * n, L), V, dtype=np.int64)
        siblings = np.full((K * n, L), V, dtype=np.int64)
        masks = np.zeros((K * n, L, V), dtype=bool)
        h = torch.zeros(K, n, self.hidden)
        c = torch.zeros(K, n, self.hidden)
        rows = np.arange(K * n).reshape(K, n)
        cols = np.arange(n)  # columns (tree slots) where some generator is still emitting
        for t in range(L):
            live = ~state.done.reshape(K, n)[:, cols].all(axis=0)
            if not live.any():
                break
            if not live.all():
                # Most trees end early; run the rest of the loop on the open columns only.
                cols = cols[live]
                keep = torch.from_numpy(np.flatnonzero(live))
                h, c = h[:, keep], c[:, keep]
            r = rows[:, cols].reshape(-1)
            parent, sibling = state.inputs(r)
            mask = state.mask(r, parent)
            parents[r, t], siblings[r, t], masks[r, t] = parent, sibling, mask
            m = len(cols)
            logits, h, c = self._step(
                t, torch.from_numpy(parent.reshape(K, m)), torch.from_numpy(sibling.reshape(K, m)), h, c
            )
            # Gumbel-max: argmax(logits + Gumbel noise) is a draw from softmax(logits);
            # in numpy it is several times cheaper than torch.multinomial on small batches.
            z = logits.reshape(K * m, V).numpy() - np.log(-np.log(rng.random((K * m, V))))
            z[mask] = -np.inf
            tok = z.argmax(axis=1)
            open_rows = state.open[r] > 0
            ids[r[open_rows], t] = tok[open_rows]
            state.step(r, tok)
        return TreeBatch(
            ids.reshape(K, n, L), state.n.reshape(K, n), parents.reshape(K, n, L),
            siblings.reshape(K, n, L), masks.reshape(K, n, L, V),
        )

    def log_prob(self, batch: TreeBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """Recompute (log p(tree), entropy summed over positions), each (K, n), with
        gradients, under the masks stored in ``batch``."""
        K, n, L = batch.ids.shape
        h = torch.zeros(K, n, self.hidden)
        c = torch.zeros(K, n, self.hidden)
        ids = torch.from_numpy(batch.ids)
        parent = torch.from_numpy(batch.parent)
        sibling = torch.from_numpy(batch.sibling)
        masks = torch.from_numpy(batch.masks)
        lengths = torch.from_numpy(batch.lengths)
        logp = torch.zeros(K, n)
        entropy = torch.zeros(K, n)
        for t in range(int(batch.lengths.max())):
            logits, h, c = self._step(t, parent[:, :, t], sibling[:, :, t], h, c)
            log_probs = torch.log_softmax(logits.masked_fill(masks[:, :, t], -math.inf), dim=-1)
            live = (t < lengths).float()
            picked = log_probs.gather(-1, ids[:, :, t : t + 1])[..., 0]
            logp = logp + live * picked
            p = log_probs.exp()
            ent = -(p * log_probs.masked_fill(masks[:, :, t], 0.0)).sum(-1)
            entropy = entropy + live * ent
        return logp, entropy

    def teacher_batch(self, trees: list[list[Tree]]) -> TreeBatch:
        """The :class:`TreeBatch` that would have produced ``trees[k][b]`` (same count per k),
        for fitting a generator to given trees (warm start). Raises
        :class:`~iil_studio.symbolic.errors.RewardError` if a tree breaks a constraint."""
        from iil_studio.symbolic.errors import RewardError

        K, n, L, V = len(trees), len(trees[0]), self.lib.max_length, self.lib.size
        enc = np.zeros((K * n, L), dtype=np.int64)
        lengths = np.zeros(K * n, dtype=np.int64)
        for r, tree in enumerate(t for row in trees for t in row):
            codes = self.lib.encode(tree)
            if len(codes) > L:
                raise RewardError(f"tree of {len(codes)} tokens exceeds this generator's limit of {L}")
            enc[r, : len(codes)] = codes
            lengths[r] = len(codes)
        state = ConstraintState(self.lib, K * n)
        parents = np.full((K * n, L), V, dtype=np.int64)
        siblings = np.full((K * n, L), V, dtype=np.int64)
        masks = np.zeros((K * n, L, V), dtype=bool)
        r = np.arange(K * n)
        for t in range(int(lengths.max())):
            parent, sibling = state.inputs(r)
            mask = state.mask(r, parent)
            live = ~state.done
            # A person's tree may use shapes the generator never emits (e.g. a
            # constant-only branch); relax the mask for that token only.
            mask[live, enc[live, t]] = False
            parents[:, t], siblings[:, t], masks[:, t] = parent, sibling, mask
            state.step(r, enc[:, t])
        return TreeBatch(
            enc.reshape(K, n, L), lengths.reshape(K, n), parents.reshape(K, n, L),
            siblings.reshape(K, n, L), masks.reshape(K, n, L, V),
        )
