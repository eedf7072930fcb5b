"""The agents of stage 3 and the methods the paper compares (section 4).

:func:`make_agent` builds PPO with the paper's settings ("Experimental settings"), or A2C
(SB3) or TRPO (sb3-contrib) with the same actor and critic: three fully connected layers of
128 tanh units, conditioned on the explanations through
:class:`~iil_studio.agent.explanation_policy.ExplanationExtractor` when asked.

PPO: Adam with a fixed learning rate of 7e-4, minibatches of 128, four epochs per update.
"Trained for four epochs after each episode" is read as a rollout of 1024 steps: one
MuJoCo episode at most (1000 steps), rounded up to a multiple of the minibatch so no
minibatch is truncated. A2C and TRPO keep SB3's and sb3-contrib's defaults apart from the
network (and TRPO's minibatch, already 128); ``**kwargs`` override any setting.

Observation normalisation ("we whiten each dimension by subtracting the running mean and
then dividing by the running standard deviation") is SB3's ``VecNormalize`` with
``norm_reward=False``: observations (explanations included) are whitened and clipped to
±10, rewards are not, since the symbolic bonus is already normalised by the
:class:`~iil_studio.agent.symbolic_reward.SymbolicRewardWrapper` and the task reward keeps
its scale, as in the paper. The statistics live in the agent's ``VecNormalize``
(``agent.get_env()``); save it with the agent to reuse them.

The running statistics suit the task observation, whose entries keep their meaning, but
not the explanations: slot ``j`` holds whichever node the current tree has at pre-order
position ``j``, so after a swap its mean and variance are those of another node, averaged
over every tree of the run, and with a count in the hundreds of thousands they take
longer than a refit period to move. A slot whose earlier nodes ranged widely is squashed
to a near-constant input (on a 10^6-step Walker2d run, 4 of its 14 live slots reached the
policy with a standard deviation under 0.15). :func:`restart_explanation_statistics` sets
those entries from the new tree's explanations on the agent's latest inputs; the training
loop calls it at each swap with ``TrainConfig(explanation_statistics="refit")``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from sb3_contrib import TRPO
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize

from iil_studio.agent.explanation_policy import explanation_policy_kwargs, mlp_policy_kwargs
from iil_studio.agent.symbolic_reward import DEFAULT_BETA, ExplanationLayout
from iil_studio.symbolic.errors import RewardError

__all__ = [
    "ALGORITHMS",
    "METHODS",
    "PPO_SETTINGS",
    "Algorithm",
    "Method",
    "make_agent",
    "restart_explanation_statistics",
]

Algorithm = Literal["ppo", "a2c", "trpo"]

#: The algorithm classes by name.
ALGORITHMS: dict[str, type[BaseAlgorithm]] = {"ppo": PPO, "a2c": A2C, "trpo": TRPO}

#: PPO's settings in the paper (section 4), with the rollout length read as one episode.
PPO_SETTINGS: dict[str, Any] = {"learning_rate": 7e-4, "batch_size": 128, "n_epochs": 4, "n_steps": 1024}


@dataclass(frozen=True)
class Method:
    """One method of the paper's comparison: what the agent's reward and inputs are made of.

    :param name: the method's name in this project (``iil-re``).
    :param label: its name in the paper (``iIL-re``).
    :param task_reward: the agent receives the task reward ``r_t``.
    :param symbolic_bonus: the agent receives ``beta * b_t`` from a reward tree.
    :param explanations: the agent observes the explanations of a reward tree.
    :param gail_reward: the agent receives the GAIL reward of the discriminator.
    :param tree_source: where the tree comes from: ``"discovery"`` (iIL's generators),
        ``"genetic_programming"`` (the PPO-GP baseline) or ``None`` (no tree).
    :param description: one line for listings.
    """

    name: str
    label: str
    task_reward: bool
    symbolic_bonus: bool
    explanations: bool
    gail_reward: bool
    tree_source: Literal["discovery", "genetic_programming"] | None
    description: str

    @property
    def needs_tree(self) -> bool:
        """A reward tree is needed (for the bonus or for the explanations)."""
        return self.tree_source is not None

    def wrapper_kwargs(self, beta: float = DEFAULT_BETA) -> dict[str, Any]:
        """Keyword arguments of :class:`~iil_studio.agent.symbolic_reward.SymbolicRewardWrapper`
        for this method (``beta`` becomes 0 without the bonus); only for methods that need a
        tree.

        :param beta: weight of the bonus where the method uses one.
        :return: ``beta``, ``task_reward`` and ``explanations``.
        """
        if not self.needs_tree:
            raise RewardError(f"method {self.name!r} trains without a reward tree; it needs no symbolic reward wrapper")
        return {
            "beta": beta if self.symbolic_bonus else 0.0,
            "task_reward": self.task_reward,
            "explanations": self.explanations,
        }


#: The methods of the paper's comparison by name (section 4, "Baseline methods", and the
#: iIL-e ablation of section 4.4.2). Every method keeps the task reward, sparse or dense.
METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method(
            "ppo", "PPO", task_reward=True, symbolic_bonus=False, explanations=False, gail_reward=False,
            tree_source=None, description="PPO on the task reward",
        ),
        Method(
            "gail", "GAIL", task_reward=True, symbolic_bonus=False, explanations=False, gail_reward=True,
            tree_source=None, description="PPO on the task reward plus the GAIL reward",
        ),
        Method(
            "ppo-gp", "PPO-GP", task_reward=True, symbolic_bonus=True, explanations=False, gail_reward=False,
            tree_source="genetic_programming",
            description="PPO on the task reward plus beta * b, the tree found by genetic programming",
        ),
        Method(
            "iil-r", "iIL-r", task_reward=True, symbolic_bonus=True, explanations=False, gail_reward=False,
            tree_source="discovery", description="PPO on the task reward plus beta * b",
        ),
        Method(
            "iil-re", "iIL-re", task_reward=True, symbolic_bonus=True, explanations=True, gail_reward=False,
            tree_source="discovery", description="PPO on the task reward plus beta * b, conditioned on the explanations",
        ),
        Method(
            "iil-e", "iIL-e", task_reward=True, symbolic_bonus=False, explanations=True, gail_reward=False,
            tree_source="discovery", description="PPO on the task reward, conditioned on the explanations (beta = 0)",
        ),
    )
}


def _explanation_layout(venv: VecEnv) -> ExplanationLayout:
    try:
        layout = venv.get_attr("explanation_layout")[0]
    except AttributeError:
        layout = None
    if not isinstance(layout, ExplanationLayout):
        raise RewardError(
            "explanations need a SymbolicRewardWrapper(explanations=True) in the environment, or pass layout="
        )
    return layout


def make_agent(
    algo: Algorithm,
    env: gym.Env | VecEnv,
    explanations: bool,
    seed: int | None = 0,
    *,
    layout: ExplanationLayout | None = None,
    use_gru: bool = True,
    explanation_gate: bool = False,
    normalize_obs: bool = True,
    device: str = "cpu",
    verbose: int = 0,
    **kwargs: Any,
) -> BaseAlgorithm:
    """An agent with the paper's network, on an observation-normalised environment.

    :param algo: ``"ppo"``, ``"a2c"`` or ``"trpo"``.
    :param env: a Gymnasium environment (wrapped in ``Monitor`` and a ``DummyVecEnv``
        here) or a ``VecEnv``; a ``VecNormalize`` already around it is kept as it is.
    :param explanations: condition actor and critic on the explanations; the layout is
        read from the environment's
        :class:`~iil_studio.agent.symbolic_reward.SymbolicRewardWrapper`.
    :param seed: seed of the algorithm and the environment.
    :param layout: the observation layout, when the environment cannot tell it.
    :param use_gru: aggregate the explanations with the GRU (``False``: the paper's
        "no GRU" ablation).
    :param explanation_gate: scale the explanation features by a learned gate that starts
        at zero (:class:`~iil_studio.agent.explanation_policy.ExplanationExtractor`).
    :param normalize_obs: wrap the environment in ``VecNormalize(norm_reward=False)``.
    :param device: torch device; the networks are small, so the CPU is the default.
    :param verbose: SB3's verbosity.
    :param kwargs: settings of the algorithm, over the defaults; a ``policy_kwargs`` entry is
        merged over the paper's network.
    :return: the untrained agent; its environment is ``agent.get_env()``.
    """
    try:
        cls = ALGORITHMS[algo]
    except KeyError:
        raise RewardError(f"unknown algorithm {algo!r}; choose one of {', '.join(ALGORITHMS)}") from None
    venv = env if isinstance(env, VecEnv) else DummyVecEnv([lambda: Monitor(env)])
    if normalize_obs and not isinstance(venv, VecNormalize):
        venv = VecNormalize(venv, norm_obs=True, norm_reward=False)
    if explanations:
        lay = layout or _explanation_layout(venv)
        policy_kwargs = explanation_policy_kwargs(lay.obs_dim, lay.window, lay.explanation_size, use_gru=use_gru,
                                                    gate=explanation_gate)
    else:
        policy_kwargs = mlp_policy_kwargs()
    policy_kwargs.update(kwargs.pop("policy_kwargs", None) or {})
    settings = {**(PPO_SETTINGS if algo == "ppo" else {}), **kwargs}
    return cls("MlpPolicy", venv, policy_kwargs=policy_kwargs, seed=seed, device=device, verbose=verbose, **settings)


def restart_explanation_statistics(venv: VecEnv, layout: ExplanationLayout, explanations: np.ndarray) -> bool:
    """Set the observation statistics of the explanation entries from ``explanations``,
    for every position of the window; the task observation's statistics and the shared
    count are kept (see the module docstring for why a swap needs this).

    :param venv: the agent's environment; only a ``VecNormalize`` that normalises
        observations has statistics to set.
    :param layout: the observation layout of the explanations.
    :param explanations: (N, explanation_size) explanations of the new tree on recent agent
        inputs; with N = 0 the entries start over at mean 0 and variance 1.
    :return: whether statistics were set.
    """
    if not isinstance(venv, VecNormalize) or not venv.norm_obs:
        return False
    e = np.asarray(explanations, dtype=np.float64)
    if e.ndim != 2 or e.shape[1] != layout.explanation_size:
        raise RewardError(f"explanations must be (N, {layout.explanation_size}), got {e.shape}")
    rms = venv.obs_rms
    if rms.mean.shape != (layout.size,):
        raise RewardError(f"the normaliser has {rms.mean.shape} statistics, the layout {layout.size} entries")
    if e.shape[0]:
        e = np.nan_to_num(e, nan=0.0, posinf=0.0, neginf=0.0)
        mean, var = e.mean(axis=0), e.var(axis=0)
    else:
        mean, var = np.zeros(layout.explanation_size), np.ones(layout.explanation_size)
    rms.mean[layout.obs_dim:] = np.tile(mean, layout.window)
    rms.var[layout.obs_dim:] = np.tile(var, layout.window)
    return True
