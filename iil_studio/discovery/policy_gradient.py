"""Policy-gradient updates of a generator bank (the paper's eqs. 5–8, and DSR's risk-seeking variant).

* ``"reinforce"`` — the paper: every tree of the batch, advantage R(x) − b̄ with b̄ a
  moving average of previous batches' mean training signal (eq. 8).
* ``"risk_seeking"`` — DSR: only the trees at or above the (1 − ε) quantile of the batch,
  advantage R(x) − R_ε with R_ε that quantile. It optimises the best case rather than the
  mean, which is what a search for the single best tree wants.

Both add ``entropy_weight`` × the entropy of the sampled trees (summed over positions).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from iil_studio.discovery.generator import GeneratorBank, TreeBatch

UpdateRule = Literal["risk_seeking", "reinforce"]


@dataclass
class UpdateStats:
    """What one update did: loss, mean entropy and the baseline per generator."""

    loss: float
    entropy: float
    baseline: list[float]


class PolicyGradient:
    """Adam on a :class:`GeneratorBank` with one of the two update rules.

    :param bank: the generators to train.
    :param rule: ``"risk_seeking"`` or ``"reinforce"``.
    :param lr: Adam learning rate (1e-3).
    :param entropy_weight: weight of the entropy bonus (3e-4).
    :param epsilon: risk-seeking quantile (keep the top ε of each batch).
    :param baseline_decay: decay of REINFORCE's moving-average baseline.
    """

    def __init__(
        self,
        bank: GeneratorBank,
        rule: UpdateRule = "risk_seeking",
        lr: float = 1e-3,
        entropy_weight: float = 3e-4,
        epsilon: float = 0.05,
        baseline_decay: float = 0.9,
    ) -> None:
        if rule not in ("risk_seeking", "reinforce"):
            raise ValueError(f"unknown update rule {rule!r}; use 'risk_seeking' or 'reinforce'")
        self.bank = bank
        self.rule = rule
        self.entropy_weight = entropy_weight
        self.epsilon = epsilon
        self.baseline_decay = baseline_decay
        self.baseline: np.ndarray | None = None  # REINFORCE's b̄, one per generator
        self.optimizer = torch.optim.Adam(bank.parameters(), lr=lr)

    def select(self, rewards: np.ndarray, first: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Rows to train on, (K, n), and their baseline (K,).

        ``first`` (K, B) marks the first occurrence of each distinct tree; the risk-seeking
        elite is drawn from distinct trees so that one repeated tree cannot fill it. A
        generator whose batch holds fewer distinct trees than ⌈εB⌉ keeps them all, with
        R_ε the lowest R among them; its row is padded with -1 up to the longest elite.
        """
        K, B = rewards.shape
        if self.rule == "reinforce":
            means = rewards.mean(axis=1)
            if self.baseline is None:
                self.baseline = means.copy()
            base = self.baseline.copy()
            self.baseline = self.baseline_decay * self.baseline + (1 - self.baseline_decay) * means
            return np.tile(np.arange(B), (K, 1)), base
        keep = max(1, math.ceil(self.epsilon * B))
        distinct = np.ones_like(rewards, dtype=bool) if first is None else np.asarray(first, dtype=bool)
        sizes = np.minimum(keep, distinct.sum(axis=1))
        if not sizes.all():
            raise ValueError("first marks no tree of some generator's batch; each batch has a first tree")
        # Distinct trees before repeats, then best first; stable, so ties keep batch order.
        order = np.lexsort((-rewards, ~distinct), axis=1)[:, : sizes.max()]
        quantile = rewards[np.arange(K), order[np.arange(K), sizes - 1]]
        order[np.arange(order.shape[1])[None, :] >= sizes[:, None]] = -1
        return order, quantile

    def step(
        self,
        batch: TreeBatch,
        rewards: np.ndarray,
        first: np.ndarray | None = None,
        replay: TreeBatch | None = None,
        replay_rewards: np.ndarray | None = None,
    ) -> UpdateStats:
        """One update from ``batch`` and its training signals ``rewards`` (K, B).

        ``replay`` (K, M) holds each generator's best trees so far with their signals
        ``replay_rewards``; they join the trained rows with the same baseline (as DSO's
        priority-queue training), so a good tree found once keeps pulling the generator.
        """
        rows, base = self.select(rewards, first)
        real = rows >= 0
        rows = np.where(real, rows, 0)
        parts = [(batch.select(rows), np.take_along_axis(rewards, rows, axis=1), real)]
        if replay is not None and replay_rewards is not None:
            parts.append((replay, replay_rewards, np.ones(replay_rewards.shape, dtype=bool)))
        total = torch.zeros(())
        count = 0
        entropies = []
        for sub, r, mask in parts:
            # Padding rows stand in for trees a short elite lacks: no push, no count, no entropy.
            adv = torch.from_numpy(np.where(mask, r - base[:, None], 0.0).astype(np.float32))
            logp, entropy = self.bank.log_prob(sub)
            total = total + (adv * logp).sum()
            count += int(mask.sum())
            entropies.append(entropy[torch.from_numpy(mask)])
        entropy = torch.cat(entropies)
        loss = -total / count - self.entropy_weight * entropy.mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return UpdateStats(float(loss.detach()), float(entropy.detach().mean()), [float(b) for b in base])

    def fit(self, batch: TreeBatch, steps: int = 200, target_logp: float = -1.0) -> float:
        """Supervised warm start: maximise log p of the trees in ``batch`` for up to
        ``steps`` Adam steps or until their mean log p reaches ``target_logp``; returns the
        final mean log p."""
        logp_mean = -math.inf
        for _ in range(steps):
            logp, _ = self.bank.log_prob(batch)
            logp_mean = float(logp.detach().mean())
            if logp_mean >= target_logp:
                break
            self.optimizer.zero_grad(set_to_none=True)
            (-logp.mean()).backward()
            self.optimizer.step()
        return logp_mean

    def state_dict(self) -> dict:
        """Optimizer and baseline state, for resuming."""
        return {
            "optimizer": self.optimizer.state_dict(),
            "baseline": None if self.baseline is None else self.baseline.tolist(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Inverse of :meth:`state_dict`."""
        self.optimizer.load_state_dict(state["optimizer"])
        self.baseline = None if state["baseline"] is None else np.asarray(state["baseline"])
