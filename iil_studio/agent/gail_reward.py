"""The ``gail`` baseline's reward: the task reward plus the expert cost c = D(s, a).

The paper's GAIL baseline "learns to maximize the sum of the extrinsic reward and expert
cost function c" (section 4, "Baseline methods"), so the agent receives ``r_t + c(s_t, a_t)``
with c in (0, 1) from the current discriminator (:mod:`iil_studio.expert_cost`). The
discriminator is retrained between rollouts; :meth:`GailRewardWrapper.set_cost` swaps in a
frozen copy of it (:meth:`~iil_studio.expert_cost.ExpertCost.step_cost`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

__all__ = ["GailRewardWrapper"]


class GailRewardWrapper(gym.Wrapper):
    """Add the expert cost of ``(s_t, a_t)`` to the task reward.

    :param env: the task.
    :param cost: a function of the (s, a) row; ``None`` adds nothing until :meth:`set_cost`.
    """

    def __init__(self, env: gym.Env, cost: Callable[[np.ndarray], float] | None = None) -> None:
        super().__init__(env)
        self._cost = cost
        self._obs: np.ndarray | None = None

    def set_cost(self, cost: Callable[[np.ndarray], float] | None) -> None:
        """Use ``cost`` from the next step on."""
        self._cost = cost

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset the task."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = np.asarray(obs, dtype=np.float64).ravel()
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the task; ``info`` gains ``task_reward`` and ``expert_cost``."""
        c = 0.0
        if self._cost is not None:
            c = self._cost(np.concatenate((self._obs, np.asarray(action, dtype=np.float64).ravel())))
            if not math.isfinite(c):
                c = 0.0
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._obs = np.asarray(obs, dtype=np.float64).ravel()
        info["task_reward"] = float(reward)
        info["expert_cost"] = c
        return obs, float(reward) + c, terminated, truncated, info
