"""``discover``: the search for a reward tree that fits the expert cost (section 3.2, Algorithm 1).

Flat search trains one generator. Hierarchical search follows Algorithm 1: a HI generator
and K LO generators alternate; the HI batch is evaluated with the best LO trees found so
far, then the K LO batches (one batched computation) are evaluated in the best HI tree,
each replacing its own ``x_k``. The best HI tree and the best LO trees are kept.

Read top to bottom: :class:`DiscoveryConfig` (every hyper-parameter, the paper's values
as defaults), then :class:`Discovery` (one iteration = sample, evaluate, update), then
:func:`discover` (the library entry point).
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from iil_studio.discovery.dataset import CostDataset, DatasetError
from iil_studio.discovery.generator import GeneratorBank, TreeBatch
from iil_studio.discovery.hall_of_fame import HallOfFame, reward_key
from iil_studio.discovery.library import TokenLibrary
from iil_studio.discovery.mutation import offspring
from iil_studio.discovery.neighbourhood import NeighbourhoodSearch
from iil_studio.discovery.policy_gradient import PolicyGradient, UpdateRule
from iil_studio.discovery.training_signal import FitMetrics, fit_metrics, nrmse_batch, training_signal
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.evaluate import BatchEvaluator
from iil_studio.symbolic.operators import OPERATOR_NAMES, OPERATORS, PAPER_CONSTANTS
from iil_studio.symbolic.tree import (
    HI_MAX_LENGTH,
    LO_MAX_LENGTH,
    Const,
    HierarchicalReward,
    Ref,
    Reward,
    Token,
    Tree,
    Var,
    as_tree,
    flatten_trees,
    token_from_text,
    token_text,
)

STATE_FORMAT = "iil-studio/discovery-state"
#: Samples the neighbourhood search ranks trees on.
NEIGHBOURHOOD_SAMPLES = 2048
STATE_VERSION = 1


class DiscoveryError(RewardError):
    """A discovery run that cannot start or resume (bad configuration or state file)."""


@dataclass
class DiscoveryConfig:
    """Hyper-parameters of a search; defaults are the paper's unless noted.

    :param mode: ``"hierarchical"`` (Algorithm 1) or ``"flat"`` (one generator).
    :param operators: the operator library to search.
    :param constants: constant leaves of flat and LO trees (and of HI trees if ``hi_constants``).
    :param hi_constants: let HI trees use the constants too. The paper's HI leaves are
        inputs and LO references only; but LO trees may not be constant-only, so without
        this a HI tree cannot state a threshold (``greater_than(torso_height, 1.0)``) or a
        constant branch of ``if_then_else``, which reward-like trees need. On by default;
        ``False`` gives the paper's strict HI library.
    :param max_length: longest flat or HI tree (40).
    :param lo_max_length: longest LO tree (15).
    :param n_lo: number of LO trees K (5).
    :param min_length: shortest tree the generators emit.
    :param batch_size: trees per generator per iteration m (256).
    :param hidden: LSTM hidden units (64).
    :param lr: Adam learning rate (1e-3).
    :param tanh_constant: logit squash (2.5; positive).
    :param temperature: logit temperature (5.0; positive).
    :param entropy_weight: entropy bonus (3e-4).
    :param update_rule: ``"risk_seeking"`` (default, chosen by measurement; see ``docs/measurements.md``)
        or ``"reinforce"`` (the paper's moving-average baseline).
    :param epsilon: risk-seeking quantile, in (0, 1].
    :param baseline_decay: REINFORCE baseline decay.
    :param budget_seconds: wall-clock budget.
    :param max_iterations: iteration budget (``None``: only the time budget).
    :param seed: seeds data subsampling, sampling and weight initialisation.
    :param max_samples: the search evaluates trees on at most this many samples.
    :param holdout: share of the data held out to report generalisation (0: none).
    :param hall_of_fame_size: distinct best rewards kept (at least 1).
    :param stop_r: stop once the best training signal reaches this.
    :param fit_constants: refine the float constants of the final best trees with scipy
        (off by default; see :mod:`iil_studio.discovery.constants`).
    :param warm_start_steps: supervised steps that fit the generators to a warm-start tree.
    :param replay_size: each generator's best trees so far that join every update (as
        DSO's priority-queue training; 0: off).
    :param mutations: offspring of elite trees (mutation and crossover, see
        :mod:`iil_studio.discovery.mutation`) evaluated beside each generator batch (0: off).
    :param length_loc: soft length prior: operators are discouraged past this position
        (``None``: off).
    :param neighbourhood: trees scored per iteration by the neighbourhood search around
        the best short trees (:mod:`iil_studio.discovery.neighbourhood`; 0: off, and no
        enumeration either).
    :param enumerate_length: every tree up to this many tokens is scored at the start.
    :param n_inputs: the generators' input leaves are ``s0 … s{n_inputs-1}`` only (``None``:
        every input of the data). Where the data's inputs are ``(s, a)``, the observation's
        length gives trees of the state alone, which pay nothing for the action itself. A
        warm-start tree may still read the other inputs (a person's edit): its leaves join
        the libraries, as its constants do.
    """

    mode: Literal["hierarchical", "flat"] = "hierarchical"
    operators: tuple[str, ...] = OPERATOR_NAMES
    constants: tuple[float, ...] = PAPER_CONSTANTS
    hi_constants: bool = True
    max_length: int = HI_MAX_LENGTH
    lo_max_length: int = LO_MAX_LENGTH
    n_lo: int = 5
    min_length: int = 1
    batch_size: int = 256
    hidden: int = 64
    lr: float = 1e-3
    tanh_constant: float = 2.5
    temperature: float = 5.0
    entropy_weight: float = 3e-4
    update_rule: UpdateRule = "risk_seeking"
    epsilon: float = 0.05
    baseline_decay: float = 0.9
    budget_seconds: float = 60.0
    max_iterations: int | None = None
    seed: int = 0
    max_samples: int = 10_000
    holdout: float = 0.2
    hall_of_fame_size: int = 20
    stop_r: float = 1.0 - 1e-6
    fit_constants: bool = False
    warm_start_steps: int = 200
    replay_size: int = 10
    mutations: int = 256
    length_loc: float | None = 10.0
    neighbourhood: int = 2000
    enumerate_length: int = 3
    n_inputs: int | None = None

    def __post_init__(self) -> None:
        self.operators = tuple(self.operators)
        self.constants = tuple(float(c) for c in self.constants)
        if self.mode not in ("hierarchical", "flat"):
            raise DiscoveryError(f"mode must be 'hierarchical' or 'flat', got {self.mode!r}")
        unknown = [o for o in self.operators if o not in OPERATORS]
        if unknown:
            raise DiscoveryError(f"unknown operator(s) {', '.join(unknown)}; known: {', '.join(OPERATOR_NAMES)}")
        if not self.operators:
            raise DiscoveryError("the operator library is empty")
        if self.mode == "hierarchical" and not any(not OPERATORS[o].is_logic for o in self.operators):
            raise DiscoveryError("hierarchical search needs at least one arithmetic operator for the LO trees")
        for name in ("max_length", "lo_max_length", "n_lo", "batch_size", "hidden", "max_samples",
                     "hall_of_fame_size"):
            if getattr(self, name) < 1:
                raise DiscoveryError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("temperature", "tanh_constant"):
            # 0 or NaN turns every logit into NaN: the generators would emit one tree forever.
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise DiscoveryError(f"{name} must be positive and finite, got {value}")
        if not 0 < self.epsilon <= 1:
            raise DiscoveryError(f"epsilon (the risk-seeking quantile) must lie in (0, 1], got {self.epsilon}")
        if self.neighbourhood < 0:
            raise DiscoveryError(f"neighbourhood must be 0 (off) or positive, got {self.neighbourhood}")
        if not 0 <= self.enumerate_length <= 4:
            # Length 5 would be ~10^7 trees on the full library.
            raise DiscoveryError(f"enumerate_length must be between 0 and 4, got {self.enumerate_length}")
        if self.budget_seconds <= 0:
            raise DiscoveryError(f"budget_seconds must be positive, got {self.budget_seconds}")
        if self.n_inputs is not None and (isinstance(self.n_inputs, bool) or not isinstance(self.n_inputs, int)
                                          or self.n_inputs < 1):
            raise DiscoveryError(f"n_inputs must be a positive integer or None, got {self.n_inputs!r}")

    def as_dict(self) -> dict:
        """JSON-able form."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> DiscoveryConfig:
        """Inverse of :meth:`as_dict` (unknown keys are an error)."""
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise DiscoveryError(f"unknown discovery setting(s): {', '.join(sorted(unknown))}")
        return cls(**d)


@dataclass(frozen=True)
class Progress:
    """What a callback receives after each iteration.

    :param iteration: iterations done.
    :param elapsed: seconds since the start (including resumed time).
    :param best_r: training signal of the best reward so far.
    :param best: the best reward so far.
    :param batch_best_r: best training signal in this iteration's batches.
    :param unique_share: share of distinct trees in this iteration's batches.
    """

    iteration: int
    elapsed: float
    best_r: float
    best: Reward
    batch_best_r: float
    unique_share: float


@dataclass
class DiscoveryResult:
    """What :func:`discover` returns.

    :param best: the best reward found.
    :param metrics: ``{"train": FitMetrics, "holdout": FitMetrics | None}`` of ``best``.
    :param history: one dict per iteration (iteration, elapsed, best_r, batch_best_r, ...).
    :param hall_of_fame: best distinct rewards as (reward, R), best first.
    :param front: the complexity–error front as (length, R, reward).
    :param iterations: iterations run in total.
    :param elapsed: seconds in total.
    :param stopped: why the search stopped ("budget", "iterations", "callback", "found").
    :param discovery: the :class:`Discovery` object, to save its state or run it further.
    """

    best: Reward
    metrics: dict[str, FitMetrics | None]
    history: list[dict]
    hall_of_fame: list[tuple[Reward, float]]
    front: list[tuple[int, float, Reward]]
    iterations: int
    elapsed: float
    stopped: str
    discovery: Discovery = field(repr=False)


def reward_from_key(key: str) -> Reward:
    """Inverse of :func:`~iil_studio.discovery.hall_of_fame.reward_key`."""
    if key.startswith("HI "):
        hi, *lo = key[3:].split(" | ")
        return HierarchicalReward(Tree.from_prefix(hi), tuple(Tree.from_prefix(t) for t in lo))
    return Tree.from_prefix(key)


def decompose(tree: Tree, k: int, lo_max_length: int = LO_MAX_LENGTH) -> HierarchicalReward:
    """Split a flat tree into a HI tree over up to ``k`` LO trees: the largest arithmetic
    subtrees (2 … ``lo_max_length`` tokens, at least one input, no logic) become LO trees.
    Used to warm-start a hierarchical search from a person's flat tree."""
    spans: list[tuple[int, int]] = []
    for i in range(len(tree)):
        end = tree.subtree_end(i)
        toks = tree.tokens[i:end]
        if not 2 <= end - i <= lo_max_length:
            continue
        if any(isinstance(t, Ref) or (hasattr(t, "name") and OPERATORS[t.name].is_logic) for t in toks):
            continue
        if not any(isinstance(t, Var) for t in toks):
            continue
        spans.append((i, end))
    # Keep maximal spans (not inside another), largest first.
    maximal = [s for s in spans if not any(o[0] <= s[0] and s[1] <= o[1] and o != s for o in spans)]
    chosen = sorted(sorted(maximal, key=lambda s: s[0] - s[1])[:k])
    out: list[Token] = []
    los: list[Tree] = []
    pos = 0
    for start, end in chosen:
        out.extend(tree.tokens[pos:start])
        los.append(Tree(tree.tokens[start:end]))
        out.append(Ref(len(los)))
        pos = end
    out.extend(tree.tokens[pos:])
    return HierarchicalReward(Tree(tuple(out)), tuple(los), max(HI_MAX_LENGTH, len(out)), lo_max_length)


class _Level:
    """One generator bank with its library, optimizer and the best trees each generator emitted."""

    def __init__(self, lib: TokenLibrary, k: int, cfg: DiscoveryConfig, generator: torch.Generator) -> None:
        self.lib = lib
        self.cfg = cfg
        self.bank = GeneratorBank(lib, k, cfg.hidden, tanh_constant=cfg.tanh_constant,
                                  temperature=cfg.temperature, length_loc=cfg.length_loc, generator=generator)
        self.pg = PolicyGradient(self.bank, cfg.update_rule, cfg.lr, cfg.entropy_weight, cfg.epsilon, cfg.baseline_decay)
        self.memory: list[dict[str, tuple[float, Tree]]] = [{} for _ in range(k)]

    def sample(self, n: int, rng: np.random.Generator) -> tuple[TreeBatch, list[list[Tree]]]:
        batch = self.bank.sample(n, rng)
        return batch, batch.trees(self.lib)

    def remember(self, k: int, trees: Sequence[Tree], r: np.ndarray) -> None:
        """Keep generator ``k``'s ``replay_size`` best distinct trees seen so far."""
        size = self.cfg.replay_size
        if size <= 0:
            return
        mem = self.memory[k]
        for i in np.argsort(-r)[:size]:
            key = trees[i].prefix()
            if key not in mem or mem[key][0] < r[i]:
                mem[key] = (float(r[i]), trees[i])
        if len(mem) > size:
            self.memory[k] = dict(sorted(mem.items(), key=lambda kv: -kv[1][0])[:size])

    def elites(self, k: int) -> list[Tree]:
        """Generator ``k``'s remembered trees, best first."""
        return [t for _, t in sorted(self.memory[k].values(), key=lambda v: -v[0])]

    def update(self, batch: TreeBatch, trees: list[list[Tree]], r: np.ndarray, first: np.ndarray) -> None:
        """Remember each generator's best trees, then take one policy-gradient step."""
        replay = replay_r = None
        if self.cfg.replay_size > 0:
            for k, row in enumerate(trees):
                self.remember(k, row, r[k])
            # Equal counts per generator: generators with fewer remembered trees repeat their best.
            m = max(len(mem) for mem in self.memory)
            rows = []
            for mem in self.memory:
                best = sorted(mem.values(), key=lambda v: -v[0])
                rows.append((best * m)[:m])
            replay = self.bank.teacher_batch([[t for _, t in row] for row in rows])
            replay_r = np.array([[v for v, _ in row] for row in rows])
        self.pg.step(batch, r, first, replay, replay_r)


def _first_occurrences(keys: Sequence[Sequence[str]]) -> np.ndarray:
    out = np.zeros((len(keys), len(keys[0])), dtype=bool)
    for k, row in enumerate(keys):
        seen: set[str] = set()
        for b, key in enumerate(row):
            if key not in seen:
                seen.add(key)
                out[k, b] = True
    return out


class Discovery:
    """A resumable search. Build it with a dataset and a config, then call :meth:`run`.

    :param dataset: the (s, a, c) data.
    :param config: hyper-parameters.
    :param warm_start: a reward to start from (a person's edited tree): the generators
        are first fitted to produce it, and it is the first best.
    """

    def __init__(
        self, dataset: CostDataset, config: DiscoveryConfig | None = None, warm_start: Reward | None = None
    ) -> None:
        self.cfg = cfg = config or DiscoveryConfig()
        self.dataset = dataset
        self.rng = np.random.default_rng(cfg.seed)
        # The search's own stream for the generators' initial weights: reseeding torch's
        # global one would reset the random stream the agent samples its actions from.
        self.torch_rng = torch.Generator().manual_seed(cfg.seed)
        self._set_data(dataset)
        self.hof = HallOfFame(cfg.hall_of_fame_size)
        self.history: list[dict] = []
        self.iteration = 0
        self.elapsed = 0.0
        q = dataset.q
        if warm_start is not None:
            bad = sorted(j for j in as_tree(warm_start).variables() if j >= q)
            if bad:
                raise DiscoveryError(f"warm-start tree uses input s{bad[0]}, but the data has {q} inputs")
        if cfg.n_inputs is not None and cfg.n_inputs > q:
            raise DiscoveryError(f"n_inputs is {cfg.n_inputs}, but the data has {q} inputs")
        q = self.n_leaves = q if cfg.n_inputs is None else cfg.n_inputs
        if cfg.mode == "flat":
            warm = as_tree(warm_start) if warm_start is not None else None
            lib = TokenLibrary.build(q, cfg.operators, cfg.constants, 0, cfg.max_length, cfg.min_length)
            if warm is not None:
                lib = lib.with_tokens([t for t in warm.tokens if isinstance(t, Const | Var)])
                if len(warm) > lib.max_length:
                    lib = TokenLibrary(lib.tokens, len(warm), lib.min_length)
            self.flat = _Level(lib, 1, cfg, self.torch_rng)
            if warm is not None:
                self._warm(self.flat, [warm])
                self.best: Reward = warm
            else:
                self.best = self.flat.sample(1, self.rng)[1][0][0]
        else:
            warm_h = None
            if warm_start is not None:
                warm_h = (
                    warm_start if isinstance(warm_start, HierarchicalReward)
                    else decompose(warm_start, cfg.n_lo, cfg.lo_max_length)
                )
            k = max(cfg.n_lo, len(warm_h.lo) if warm_h else 0)
            hi_consts = cfg.constants if cfg.hi_constants else ()
            hi_lib = TokenLibrary.build(q, cfg.operators, hi_consts, k, cfg.max_length, cfg.min_length)
            lo_ops = [o for o in cfg.operators if not OPERATORS[o].is_logic]
            lo_lib = TokenLibrary.build(q, lo_ops, cfg.constants, 0, cfg.lo_max_length, 1, logic=False)
            if warm_h is not None:
                hi_lib = hi_lib.with_tokens([t for t in warm_h.hi.tokens if isinstance(t, Const | Var)])
                lo_lib = lo_lib.with_tokens([t for lo in warm_h.lo for t in lo.tokens if isinstance(t, Const | Var)])
            self.hi = _Level(hi_lib, 1, cfg, self.torch_rng)
            self.lo = _Level(lo_lib, k, cfg, self.torch_rng)
            lo_best = [row[0] for row in self.lo.sample(1, self.rng)[1]]
            hi_best = self.hi.sample(1, self.rng)[1][0][0]
            if warm_h is not None:
                hi_best = warm_h.hi
                lo_best[: len(warm_h.lo)] = warm_h.lo
                self._warm(self.hi, [hi_best])
                self._warm(self.lo, lo_best)
            self.best = HierarchicalReward(hi_best, tuple(lo_best), max(cfg.max_length, len(hi_best)), cfg.lo_max_length)
        self.best_r = float(self._score([as_tree(self.best)])[0])
        self.hof.add(self.best, self.best_r, 0)

    def _set_data(self, dataset: CostDataset) -> None:
        cfg = self.cfg
        self.dataset = dataset
        if cfg.holdout > 0 and dataset.n >= 10:
            self.train, self.heldout = dataset.split(cfg.holdout, cfg.seed)
        else:
            self.train, self.heldout = dataset, None
        idx = self.rng.permutation(self.train.n)[: cfg.max_samples]
        self.fit_data = self.train.subset(np.sort(idx))
        self.evaluator = BatchEvaluator(self.fit_data.X)
        self.cost = self.fit_data.cost
        # Rebuilt (and the short trees enumerated again) on the next iteration.
        self.neighbourhood: NeighbourhoodSearch | None = None

    def _fits_libraries(self, reward: Reward) -> bool:
        if self.cfg.mode == "flat":
            return isinstance(reward, Tree) and all(t in self.flat.lib.ids for t in reward.tokens)
        if not isinstance(reward, HierarchicalReward) or len(reward.lo) > self.lo.bank.k:
            return False
        return (all(t in self.hi.lib.ids for t in reward.hi.tokens)
                and all(t in self.lo.lib.ids for lo in reward.lo for t in lo.tokens))

    def retarget(self, dataset: CostDataset, start: Reward | None = None) -> None:
        """Continue this search on new data: Algorithm 2's fine-tuning after the expert
        cost was refitted. The generators keep their weights; the hall of fame is rescored
        on the new data; the best starts as ``start`` (default: the current best), so a
        person's edit is where the search continues from, and the generators are first
        fitted to produce it if it is not the current best.

        :param dataset: the new (s, a, c) data, with the same inputs.
        :param start: the reward in force (e.g. an edited one).
        :raises DiscoveryError: if the inputs differ, or ``start`` uses tokens (a typed
            constant) or a shape the generators cannot emit; build a new
            :class:`Discovery` with ``warm_start=start`` then.
        """
        if dataset.q != self.dataset.q:
            raise DiscoveryError(f"the new data has {dataset.q} inputs, the search {self.dataset.q}")
        start = self.best if start is None else start
        if not self._fits_libraries(start):
            raise DiscoveryError("the start reward holds tokens or a shape outside the generators' libraries")
        prev = self.best
        edited = reward_key(start) != reward_key(prev)
        self._set_data(dataset)
        old = [e.reward for e in self.hof.entries()]
        candidates = [start] + [c for c in old if reward_key(c) != reward_key(start)]
        r = self._score([as_tree(c) for c in candidates])
        self.hof = HallOfFame(self.cfg.hall_of_fame_size)
        for c, v in zip(candidates, r):
            self.hof.add(c, float(v), self.iteration)
        self.best, self.best_r = start, float(r[0])
        for lvl in self._levels().values():
            # Remembered signals belong to the old data; replay restarts from the new best.
            lvl.memory = [{} for _ in range(lvl.bank.k)]
        if edited:
            if isinstance(start, HierarchicalReward):
                self._warm(self.hi, [start.hi])
                # A reward with fewer LO trees leaves the remaining generators on their old best.
                assert isinstance(prev, HierarchicalReward)
                self._warm(self.lo, list(start.lo) + list(prev.lo[len(start.lo):self.lo.bank.k]))
            else:
                self._warm(self.flat, [start])

    # -- pieces of an iteration ---------------------------------------------------------
    def _warm(self, level: _Level, trees: list[Tree]) -> None:
        batch = level.bank.teacher_batch([[t] for t in trees])
        level.pg.fit(batch, self.cfg.warm_start_steps)

    def _score(self, trees: Sequence[Tree]) -> np.ndarray:
        """Training signal R of each tree on the fitting data."""
        values = self.evaluator.evaluate(list(trees)).values
        return training_signal(nrmse_batch(values, self.cost))

    def _offer(self, make: Callable[[int], Reward] | Sequence[Reward], r: np.ndarray) -> None:
        """Offer candidates ``make(i)`` (built only for the few that can enter) with signals ``r``."""
        get = make if callable(make) else make.__getitem__
        for i in np.argsort(-r)[: self.cfg.hall_of_fame_size]:
            if len(self.hof) >= self.hof.size and r[i] <= self.hof.worst_r:
                break
            self.hof.add(get(int(i)), float(r[i]), self.iteration)
        i = int(np.argmax(r))
        if r[i] > self.best_r:
            self.best, self.best_r = get(i), float(r[i])

    def _flat_iteration(self) -> tuple[float, float]:
        batch, trees = self.flat.sample(self.cfg.batch_size, self.rng)
        row = trees[0]
        r = self._score(row)
        self._offer(row, r)
        first = _first_occurrences([[t.prefix() for t in row]])
        self.flat.update(batch, trees, r[None, :], first)
        if self.cfg.mutations > 0:
            elites = self.flat.elites(0)
            best = as_tree(self.best)
            kids = offspring([best, *elites] if best not in elites else elites, self.flat.lib, self.rng,
                             self.cfg.mutations)
            if kids:
                r_kids = self._score(kids)
                self._offer(kids, r_kids)
                self.flat.remember(0, kids, r_kids)
                r = np.concatenate([r, r_kids])
        return float(r.max()), float(first.mean())

    def _hierarchical_iteration(self) -> tuple[float, float]:
        cfg = self.cfg
        # HI stage: organise the best LO trees found so far.
        best = self.best
        assert isinstance(best, HierarchicalReward)
        hb, hi_trees = self.hi.sample(cfg.batch_size, self.rng)
        hi_row = hi_trees[0]
        r_hi = self._score([flatten_trees(h, best.lo) for h in hi_row])
        self._offer(lambda i: best.with_hi(hi_row[i]), r_hi)
        first_hi = _first_occurrences([[h.prefix() for h in hi_row]])
        self.hi.update(hb, hi_trees, r_hi[None, :], first_hi)
        # LO stage: the K batches in one computation, each tried in place of its x_k in
        # the best HI tree.
        best = self.best
        assert isinstance(best, HierarchicalReward)
        lb, lo_trees = self.lo.sample(cfg.batch_size, self.rng)
        K = len(lo_trees)
        flat = []
        for k in range(K):
            los = list(best.lo)
            for t in lo_trees[k]:
                los[k] = t
                flat.append(flatten_trees(best.hi, los))
        r_lo = self._score(flat).reshape(K, cfg.batch_size)
        base_r = self.best_r
        for k in range(K):
            self._offer(lambda i, k=k: best.with_lo(k + 1, lo_trees[k][i]), r_lo[k])
        # Each improvement was measured with the other LO trees unchanged; try them
        # together, and keep the combination only if it beats the best single change.
        winners = [k for k in range(K) if r_lo[k].max() > base_r]
        if len(winners) > 1:
            combo = best
            for k in winners:
                combo = combo.with_lo(k + 1, lo_trees[k][int(np.argmax(r_lo[k]))])
            self._offer([combo], self._score([combo.flatten()]))
        first_lo = _first_occurrences([[t.prefix() for t in row] for row in lo_trees])
        self.lo.update(lb, lo_trees, r_lo, first_lo)
        r_mut = self._mutate_hierarchical() if cfg.mutations > 0 else np.zeros(1)
        r_hi = np.concatenate([r_hi, r_mut])
        n_unique = first_hi.sum() + first_lo.sum()
        return float(max(r_hi.max(), r_lo.max())), float(n_unique / (first_hi.size + first_lo.size))

    def _mutate_hierarchical(self) -> np.ndarray:
        """Offspring of the best HI tree and of the LO trees it uses, each tried in the
        best reward; the good ones are remembered by the generator that owns the tree."""
        best = self.best
        assert isinstance(best, HierarchicalReward)
        n = self.cfg.mutations
        refs = sorted(best.hi.refs())
        hi_kids = offspring([best.hi, *self.hi.elites(0)], self.hi.lib, self.rng, n // 2 if refs else n)
        lo_kids = {
            k: offspring([best.lo[k - 1], *self.lo.elites(k - 1)], self.lo.lib, self.rng, (n // 2) // len(refs))
            for k in refs
        }
        flat = [flatten_trees(h, best.lo) for h in hi_kids]
        owners: list[tuple[int, Tree]] = [(0, h) for h in hi_kids]
        for k, kids in lo_kids.items():
            for t in kids:
                los = list(best.lo)
                los[k - 1] = t
                flat.append(flatten_trees(best.hi, los))
                owners.append((k, t))
        if not flat:
            return np.zeros(1)
        r = self._score(flat)
        self._offer(lambda i: best.with_hi(owners[i][1]) if owners[i][0] == 0 else best.with_lo(*owners[i]), r)
        nh = len(hi_kids)
        if nh:
            self.hi.remember(0, hi_kids, r[:nh])
        pos = nh
        for k, kids in lo_kids.items():
            self.lo.remember(k - 1, kids, r[pos : pos + len(kids)])
            pos += len(kids)
        return r

    def _neighbourhood_step(self) -> float:
        """Score the neighbourhoods of the best short trees (all short trees on the first
        call) and offer what they hold; returns the best R among them."""
        cfg = self.cfg
        ns = self.neighbourhood
        if ns is None:
            lib = (self.flat.lib if cfg.mode == "flat" else
                   TokenLibrary.build(self.n_leaves, cfg.operators, cfg.constants, 0, cfg.max_length, cfg.min_length))
            n = self.fit_data.n
            idx = np.sort(self.rng.permutation(n)[:NEIGHBOURHOOD_SAMPLES])
            ns = self.neighbourhood = NeighbourhoodSearch(lib, self.fit_data.X[idx], self.cost[idx],
                                                          cfg.enumerate_length)
        trees, r_sub = ns.step(cfg.neighbourhood)
        # The search's best joins the kept trees, and its neighbourhood is searched next.
        best = as_tree(self.best)
        if len(best) <= ns.expand_length and best.prefix() not in ns.expanded:
            ns.consider([best], ns.score([best]), first=True)
        if not trees:
            return -np.inf
        # Scores on the subsample rank; the few that may enter are rescored on all the data.
        top = np.argsort(-r_sub)[: self.cfg.hall_of_fame_size]
        trees = [trees[i] for i in top]
        r = self._score(trees)
        if cfg.mode == "flat":
            self._offer(trees, r)
            self.flat.remember(0, trees, r)
        else:
            self._offer_flat_as_hierarchical(trees, r)
        return float(r.max())

    def _offer_flat_as_hierarchical(self, trees: Sequence[Tree], r: np.ndarray) -> None:
        """Offer flat trees to a hierarchical search, split by :func:`decompose`; the LO
        generators a split does not use keep the current best's LO trees."""
        best = self.best
        assert isinstance(best, HierarchicalReward)
        k = self.lo.bank.k
        top = np.argsort(-r)[: self.cfg.hall_of_fame_size]
        cands, rs = [], []
        for i in top:
            if r[i] <= self.hof.worst_r and r[i] <= self.best_r:
                break
            h = decompose(trees[i], k, self.cfg.lo_max_length)
            try:
                h = HierarchicalReward(h.hi, tuple(h.lo) + best.lo[len(h.lo):], max(self.cfg.max_length, len(h.hi)),
                                       self.cfg.lo_max_length)
            except RewardError:
                continue
            if self._fits_libraries(h):
                cands.append(h)
                rs.append(r[i])
        if cands:
            self._offer(cands, np.array(rs))

    # -- the loop -----------------------------------------------------------------------
    def run(
        self,
        budget_seconds: float | None = None,
        max_iterations: int | None = None,
        callback: Callable[[Progress], bool | None] | None = None,
    ) -> str:
        """Run until a budget is spent, the fit is exact, or ``callback`` returns False.
        Returns why it stopped: "budget", "iterations", "found" or "callback"."""
        budget = self.cfg.budget_seconds if budget_seconds is None else budget_seconds
        max_it = self.cfg.max_iterations if max_iterations is None else max_iterations
        start_it = self.iteration
        t0 = time.perf_counter()
        base_elapsed = self.elapsed
        threads = torch.get_num_threads()
        # The generator's tensors are tiny: one thread avoids pool overhead and leaves
        # the second core to the evaluator's kernel.
        torch.set_num_threads(1)
        try:
            while True:
                if self.best_r >= self.cfg.stop_r:
                    return "found"
                if max_it is not None and self.iteration - start_it >= max_it:
                    return "iterations"
                if time.perf_counter() - t0 >= budget:
                    return "budget"
                if self.cfg.mode == "flat":
                    batch_best, unique = self._flat_iteration()
                else:
                    batch_best, unique = self._hierarchical_iteration()
                if self.cfg.neighbourhood > 0:
                    batch_best = max(batch_best, self._neighbourhood_step())
                self.iteration += 1
                self.elapsed = base_elapsed + time.perf_counter() - t0
                self.history.append(
                    {"iteration": self.iteration, "elapsed": self.elapsed, "best_r": self.best_r,
                     "batch_best_r": batch_best, "unique_share": unique}
                )
                if callback is not None:
                    progress = Progress(self.iteration, self.elapsed, self.best_r, self.best, batch_best, unique)
                    if callback(progress) is False:
                        return "callback"
        finally:
            torch.set_num_threads(threads)
            self.elapsed = base_elapsed + time.perf_counter() - t0

    def metrics(self, reward: Reward | None = None) -> dict[str, FitMetrics | None]:
        """Fit figures of ``reward`` (default: the best) on the training split and the held-out split."""
        from iil_studio.symbolic.evaluate import evaluate

        tree = as_tree(self.best if reward is None else reward)
        out: dict[str, FitMetrics | None] = {"train": fit_metrics(evaluate(tree, self.train.X), self.train.cost)}
        out["holdout"] = (
            fit_metrics(evaluate(tree, self.heldout.X), self.heldout.cost) if self.heldout is not None else None
        )
        return out

    def result(self, stopped: str) -> DiscoveryResult:
        """The current :class:`DiscoveryResult`."""
        return DiscoveryResult(
            best=self.best,
            metrics=self.metrics(),
            history=list(self.history),
            hall_of_fame=[(e.reward, e.r) for e in self.hof.entries()],
            front=[(e.length, e.r, e.reward) for e in self.hof.front()],
            iterations=self.iteration,
            elapsed=self.elapsed,
            stopped=stopped,
            discovery=self,
        )

    # -- stop and resume ----------------------------------------------------------------
    def _levels(self) -> dict[str, _Level]:
        return {"flat": self.flat} if self.cfg.mode == "flat" else {"hi": self.hi, "lo": self.lo}

    def save_state(self, path: str | Path) -> None:
        """Write everything needed to continue this search to ``path`` (a torch file).

        The neighbourhood search's kept trees are not saved: a resumed search enumerates
        the short trees again (under a second) and rebuilds them from its best."""
        state = {
            "format": STATE_FORMAT,
            "version": STATE_VERSION,
            "config": self.cfg.as_dict(),
            "data": _fingerprint(self.dataset),
            "iteration": self.iteration,
            "elapsed": self.elapsed,
            "best": reward_key(self.best),
            "best_r": self.best_r,
            "hall_of_fame": [(e.key, e.r, e.iteration) for e in self.hof.entries()],
            "history": self.history,
            "rng": self.rng.bit_generator.state,
            "torch_rng": self.torch_rng.get_state(),
            "levels": {
                name: {
                    "tokens": [token_text(t) for t in lvl.lib.tokens],
                    "max_length": lvl.lib.max_length,
                    # A warm start may give more LO generators than n_lo.
                    "generators": lvl.bank.k,
                    "bank": lvl.bank.state_dict(),
                    "pg": lvl.pg.state_dict(),
                    "memory": [[(key, r) for key, (r, _) in mem.items()] for mem in lvl.memory],
                }
                for name, lvl in self._levels().items()
            },
        }
        tmp = Path(str(path) + ".tmp")
        torch.save(state, tmp)
        tmp.replace(path)

    @classmethod
    def load_state(cls, path: str | Path, dataset: CostDataset, *, same_data: bool = False) -> Discovery:
        """Rebuild a search saved by :meth:`save_state` on ``dataset``.

        :param same_data: refuse a state saved on other data (``iil-studio discover
            --resume``); the training loop resumes its search on a dataset rebuilt from the
            policy buffer, which the next refit retargets anyway.
        """
        p = Path(path)
        if not p.is_file():
            raise DiscoveryError(f"{p}: no such state file")
        try:
            state = torch.load(p, weights_only=True)
        except Exception as exc:  # torch raises many types for a damaged file
            first = (str(exc).strip().splitlines() or [""])[0][:200]
            raise DiscoveryError(f"{p}: not a readable discovery state ({type(exc).__name__}: {first})") from None
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
            raise DiscoveryError(f"{p}: not an iil-studio discovery state")
        if state.get("version") != STATE_VERSION:
            raise DiscoveryError(f"{p}: state version {state.get('version')} is not supported (this is {STATE_VERSION})")
        saved_on = state.get("data")
        if same_data and saved_on is not None and saved_on != _fingerprint(dataset):
            raise DiscoveryError(
                f"{p}: this search was saved on other data ({saved_on.get('rows')} rows of {saved_on.get('inputs')} "
                f"inputs; this data has {dataset.X.shape[0]} of {dataset.q}, or the same size with other values); "
                "resume it on the data it searched, or start a new search")
        cfg = DiscoveryConfig.from_dict(state["config"])
        self = cls(dataset, cfg)
        for name, lvl in self._levels().items():
            saved = state["levels"][name]
            tokens = tuple(token_from_text(t) for t in saved["tokens"])
            # States written before "generators" was saved hold one replay memory per generator.
            k = saved.get("generators", len(saved["memory"]))
            if len(saved["memory"]) != k:
                raise DiscoveryError(f"{p}: the {name} level records {k} generators but holds the replay memory "
                                     f"of {len(saved['memory'])}; the state file is inconsistent")
            # The saved library may hold warm-start constants: rebuild the level on it.
            lvl = _Level(TokenLibrary(tokens, saved["max_length"], lvl.lib.min_length), k, cfg, self.torch_rng)
            setattr(self, name, lvl)
            try:
                lvl.bank.load_state_dict(saved["bank"])
            except RuntimeError as exc:  # torch's report of mismatched shapes, many lines long
                raise DiscoveryError(f"{p}: the {name} level's saved generator weights do not fit {k} generators "
                                     f"over {len(tokens)} tokens ({str(exc).splitlines()[-1].strip()[:200]})") from None
            lvl.pg.load_state_dict(saved["pg"])
            lvl.memory = [{key: (r, Tree.from_prefix(key)) for key, r in mem} for mem in saved["memory"]]
        self.iteration = state["iteration"]
        self.elapsed = state["elapsed"]
        self.best = reward_from_key(state["best"])
        self.best_r = state["best_r"]
        self.hof = HallOfFame(cfg.hall_of_fame_size)
        for key, r, it in state["hall_of_fame"]:
            self.hof.add(reward_from_key(key), r, it)
        self.history = list(state["history"])
        self.rng.bit_generator.state = state["rng"]
        self.torch_rng.set_state(state["torch_rng"])
        return self


def _fingerprint(dataset: CostDataset) -> dict[str, Any]:
    """What identifies the data a search ran on: its size and a hash of its values."""
    digest = hashlib.sha256(np.ascontiguousarray(dataset.X).tobytes())
    digest.update(np.ascontiguousarray(dataset.cost).tobytes())
    return {"rows": int(dataset.X.shape[0]), "inputs": int(dataset.q), "sha256": digest.hexdigest()}


def discover(
    dataset: CostDataset,
    config: DiscoveryConfig | None = None,
    callback: Callable[[Progress], bool | None] | None = None,
    *,
    warm_start: Reward | None = None,
    resume: str | Path | Discovery | None = None,
) -> DiscoveryResult:
    """Find the reward tree that best fits ``dataset.cost``.

    :param dataset: the (s, a, c) data.
    :param config: hyper-parameters (defaults: the paper's).
    :param callback: called with a :class:`Progress` after every iteration; return False to stop.
    :param warm_start: a reward to start from (a person's edited tree).
    :param resume: a state file written by :meth:`Discovery.save_state` (or a
        :class:`Discovery`) to continue; ``config`` then only sets the new budget.
    :return: the best reward, its metrics, the history and the hall of fame.
    """
    if not isinstance(dataset, CostDataset):
        raise DatasetError(f"discover needs a CostDataset, got {type(dataset).__name__}")
    if resume is not None:
        search = resume if isinstance(resume, Discovery) else Discovery.load_state(resume, dataset, same_data=True)
        if warm_start is not None:
            raise DiscoveryError("give either warm_start or resume, not both")
    else:
        search = Discovery(dataset, config, warm_start)
    budget = config.budget_seconds if config is not None else None
    max_it = config.max_iterations if config is not None else None
    stopped = search.run(budget, max_it, callback)
    if search.cfg.fit_constants:
        from iil_studio.discovery.constants import refine_best

        refine_best(search)
    return search.result(stopped)
