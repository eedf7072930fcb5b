"""The explanation policy of paper section 3.4.2: a GRU over the explanations conditions the
actor and the critic (eqs. 9 and 10).

The observation of a :class:`~iil_studio.agent.symbolic_reward.SymbolicRewardWrapper` with
explanations is ``concat(o_t, e_{t-W}, ..., e_{t-1})``. :class:`ExplanationExtractor` embeds
each explanation with a fully connected layer of 32 tanh units (``phi``), runs a GRU of 32
hidden units over the window, oldest first, from a zero hidden state, and takes its last
hidden state as ``e_bar_t = h_{t-1}`` (eq. 9). Its output ``concat(o_t, e_bar_t)`` feeds SB3's
actor and critic networks, the paper's three fully connected layers of 128 tanh units
(eq. 10). Actor and critic share the extractor (SB3's default for on-policy algorithms), so
one GRU pass serves both.

``use_gru=False`` is the paper's "no GRU" ablation (Table 3): ``e_bar_t = phi(e_{t-1})``, the
embedding of the newest explanation alone.

``gate=True`` multiplies ``e_bar_t`` by a learned per-unit scale that starts at zero, so the
untrained agent acts as PPO on ``o_t`` alone and takes up each explanation unit only as far
as the policy and value losses find it useful. Without it, the randomly initialised GRU hands
the actor 32 extra inputs of full scale from the first update on, whose meaning changes at
every swap of the tree; ``docs/measurements.md`` measures both.
"""

from __future__ import annotations

from typing import Any

import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from iil_studio.symbolic.errors import RewardError

__all__ = [
    "EMBED_DIM",
    "HIDDEN_DIM",
    "NET_ARCH",
    "ExplanationExtractor",
    "explanation_policy_kwargs",
    "mlp_policy_kwargs",
]

#: Width of the explanation embedding ``phi`` (section 4, "Experimental settings").
EMBED_DIM = 32
#: Hidden units of the GRU.
HIDDEN_DIM = 32
#: Actor and critic: three fully connected layers of 128 units.
NET_ARCH: dict[str, list[int]] = {"pi": [128, 128, 128], "vf": [128, 128, 128]}


class ExplanationExtractor(BaseFeaturesExtractor):
    """Features ``concat(o_t, e_bar_t)`` from an observation with a window of explanations.

    :param observation_space: the wrapper's observation space, of
        ``obs_dim + window * explanation_size`` entries.
    :param obs_dim: entries of the task observation ``o_t`` (first in the observation).
    :param window: explanations in the observation, oldest first.
    :param explanation_size: slots of one explanation.
    :param embed_dim: width of the embedding ``phi``.
    :param hidden_dim: hidden units of the GRU.
    :param use_gru: aggregate the window with the GRU; ``False`` embeds the newest
        explanation only (the paper's ablation).
    :param gate: scale ``e_bar_t`` by a learned per-unit gate initialised at zero.
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        obs_dim: int,
        window: int,
        explanation_size: int,
        embed_dim: int = EMBED_DIM,
        hidden_dim: int = HIDDEN_DIM,
        use_gru: bool = True,
        gate: bool = False,
    ) -> None:
        expected = obs_dim + window * explanation_size
        if observation_space.shape != (expected,):
            raise RewardError(
                f"an observation of {obs_dim} entries and {window} explanations of {explanation_size} slots has "
                f"{expected} entries, but the observation space is {observation_space.shape}"
            )
        e_dim = hidden_dim if use_gru else embed_dim
        super().__init__(observation_space, features_dim=obs_dim + e_dim)
        self.obs_dim = obs_dim
        self.window = window
        self.explanation_size = explanation_size
        self.use_gru = use_gru
        self.embed = nn.Sequential(nn.Linear(explanation_size, embed_dim), nn.Tanh())
        self.gru = nn.GRU(embed_dim, hidden_dim, batch_first=True) if use_gru else None
        self.gate = nn.Parameter(torch.zeros(e_dim)) if gate else None

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        """:param observations: (B, obs_dim + window * explanation_size).
        :return: (B, features_dim), the task observation then ``e_bar_t``."""
        obs = observations[:, : self.obs_dim]
        window = observations[:, self.obs_dim :].reshape(-1, self.window, self.explanation_size)
        if self.gru is None:
            e_bar = self.embed(window[:, -1])
        else:
            e_bar = self.gru(self.embed(window))[1][-1]
        if self.gate is not None:
            e_bar = e_bar * self.gate
        return torch.cat((obs, e_bar), dim=1)


def mlp_policy_kwargs() -> dict[str, Any]:
    """``policy_kwargs`` of the paper's actor and critic without explanations: three fully
    connected layers of 128 tanh units each."""
    return {"net_arch": {k: list(v) for k, v in NET_ARCH.items()}, "activation_fn": nn.Tanh}


def explanation_policy_kwargs(
    obs_dim: int, window: int, explanation_size: int, *, use_gru: bool = True, gate: bool = False
) -> dict[str, Any]:
    """``policy_kwargs`` for an SB3 on-policy algorithm (PPO, A2C, TRPO) whose actor and
    critic are conditioned on the explanations through :class:`ExplanationExtractor`.

    :param obs_dim: entries of the task observation.
    :param window: explanations in the observation.
    :param explanation_size: slots of one explanation.
    :param use_gru: see :class:`ExplanationExtractor`.
    :param gate: see :class:`ExplanationExtractor`.
    :return: the keyword arguments, to pass as ``policy_kwargs=``.
    """
    return {
        **mlp_policy_kwargs(),
        "features_extractor_class": ExplanationExtractor,
        "features_extractor_kwargs": {
            "obs_dim": obs_dim,
            "window": window,
            "explanation_size": explanation_size,
            "use_gru": use_gru,
            "gate": gate,
        },
    }
