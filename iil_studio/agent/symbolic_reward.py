"""The symbolic reward and the explanations as a Gymnasium wrapper (paper sections 3.3, 3.4).

:class:`SymbolicRewardWrapper` turns a task environment into the environment an iIL agent
trains in:

* **Reward.** The agent receives ``r_t + beta * clip(b_t / sigma)`` where ``r_t`` is the task
  reward (optional), ``b_t`` the reward tree evaluated on ``(s_t, a_t)`` — the observation
  the action was taken in, then the action, the input layout of every tree — and ``sigma``
  a running estimate of the standard deviation of the *returns* of ``b``: the discounted
  running return ``R_t = gamma * R_{t-1} + b_t`` (reset to 0 when an episode ends) feeds a
  running mean/variance, exactly as Stable-Baselines3's ``VecNormalize`` normalises
  rewards (same initial statistics, same update, same ``epsilon`` and clip), but for the
  bonus alone, so the task reward keeps its scale. ``gamma`` should be the agent's
  discount (0.99, SB3's default for PPO, A2C and TRPO).
* **Hot swap.** :meth:`SymbolicRewardWrapper.set_reward` replaces the tree between two
  steps; it is compiled once per swap (:func:`~iil_studio.symbolic.evaluate.compile_step`).
  Rewards carry an integer version and every step's ``info["reward_version"]`` names the
  version that produced its bonus (under a ``VecEnv``:
  ``venv.env_method("set_reward", tree, version)``). The normalising statistics are kept across a swap by
  default (a fresh estimate would start from a handful of samples and inflate the first
  bonuses of the new tree up to the clip); ``set_reward(..., reset_statistics=True)``
  starts them over when the new tree's scale is known to differ.
* **Explanations.** With ``explanations=True`` the observation becomes
  ``concat(o_t, e_{t-window}, ..., e_{t-1})``: the task observation followed by the
  explanations (:mod:`iil_studio.symbolic.explain`, the node values at depth ``<= depth`` in
  pre-order, zero-padded to :func:`~iil_studio.symbolic.explain.explanation_size`) of the
  last ``window`` steps, newest last; at reset the window is all zeros. ``e_{t-1}`` comes
  from the same evaluation that produced ``b_{t-1}``, so explanations cost no second pass.

**Why a window and not RecurrentPPO.** Eq. (9) aggregates the explanations with a GRU. sb3-
contrib's ``RecurrentPPO`` offers only an LSTM, and it makes the whole policy recurrent:
hidden states are carried between rollout steps, minibatches become whole sequences, and
A2C or TRPO cannot share the network. Keeping the last ``window`` explanations in the
observation lets a GRU inside a features extractor
(:class:`~iil_studio.agent.explanation_policy.ExplanationExtractor`) unroll over them on
every forward pass: plain PPO/A2C/TRPO batching is kept, and the GRU is trained by
backpropagation through time truncated to the window, with ``h`` starting at zero
``window`` steps back.

**Non-finite safety.** The evaluator replaces every NaN/inf node value by 0 and counts it
(``info["symbolic_nonfinite"]``). A tree can still produce a huge finite value
(``n2(n2(n2(exp(80))))`` is 8e277), which would overflow the running variance and, in
float32, the network input; so the bonus is clipped to ``±value_bound`` before it enters
the statistics, and so is every explanation value. The final reward is checked as well
(a task environment may return NaN): a non-finite reward is replaced by 0, flagged in
``info["reward_guarded"]`` and counted in :attr:`SymbolicRewardWrapper.guarded_rewards`.

**Cost.** Per step, one compiled call stores ``a_t`` beside ``s_t`` in a preallocated input
row, evaluates the tree, stores ``s_{t+1}`` for the next step and, with explanations, stores
``e_t`` and builds the new observation (a new array, since callers may keep the observations
they are given); then scalar arithmetic for the statistics. Without a tree the same call runs
the constant tree 0. It is one call, not an evaluation and a second call for the
explanation, because the fixed cost of calling compiled code from Python right after a
MuJoCo step (numba's argument dispatch, on cold caches) is most of the wrapper's cost and
does not grow with the tree; the README gives the measured figures per task.
:func:`steps_per_second` measures it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numba import njit

from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.evaluate import compile_step, step_kernel
from iil_studio.symbolic.explain import explanation_indices, explanation_size
from iil_studio.symbolic.tree import Const, Reward, Tree

__all__ = [
    "DEFAULT_BETA",
    "DEFAULT_WINDOW",
    "VALUE_BOUND",
    "ExplanationLayout",
    "SymbolicRewardWrapper",
    "steps_per_second",
]

#: The paper's weight of the exploration reward (section 4, "Experimental settings").
DEFAULT_BETA = 0.3
#: Explanations kept in the observation for the GRU to aggregate.
DEFAULT_WINDOW = 8
#: Largest magnitude of a bonus (before normalising) and of an explanation value: far
#: beyond any useful reward, small enough that squares stay finite in the running
#: variance and values stay finite in float32.
VALUE_BOUND = 1e6
#: ``VecNormalize``'s defaults, so that the bonus is normalised as SB3 would normalise it.
RETURN_EPSILON = 1e-8
DEFAULT_CLIP = 10.0


@dataclass(frozen=True)
class ExplanationLayout:
    """How an observation with explanations is laid out: ``obs_dim`` task entries, then
    ``window`` explanations of ``explanation_size`` slots each, oldest first.

    :param obs_dim: entries of the task observation ``o_t``.
    :param window: explanations in the observation.
    :param explanation_size: slots of one explanation (``explanation_size(depth)``).
    """

    obs_dim: int
    window: int
    explanation_size: int

    @property
    def size(self) -> int:
        """Entries of the whole observation."""
        return self.obs_dim + self.window * self.explanation_size


def _flat_box(space: gym.Space, what: str) -> spaces.Box:
    if not isinstance(space, spaces.Box) or len(space.shape) != 1:
        raise RewardError(f"the {what} space must be a 1-D Box, got {space}")
    return space


class SymbolicRewardWrapper(gym.Wrapper):
    """Adds the normalised symbolic bonus ``beta * b`` to the task reward and, optionally,
    the window of explanations to the observation (see the module docstring).

    :param env: the task environment (1-D Box observation and action spaces).
    :param reward: the reward tree (or hierarchical reward) over ``(obs, act)``; ``None``
        gives ``b = 0`` and zero explanations until :meth:`set_reward`.
    :param beta: weight of the bonus; 0 for runs that use the tree only for explanations.
    :param task_reward: include the task reward ``r_t``; ``False`` trains on ``beta * b``
        alone.
    :param explanations: append the window of explanations to the observation.
    :param window: explanations kept (newest last).
    :param depth: deepest node depth in an explanation (the paper's ``d = 3``).
    :param normalize: divide ``b`` by the running standard deviation of its returns.
    :param gamma: discount of the running return that ``sigma`` is estimated from; use the
        agent's.
    :param clip: bound of the normalised bonus ``b / sigma`` (``VecNormalize``'s
        ``clip_reward``); ``None`` for no clip.
    :param value_bound: bound of the raw bonus and of explanation values.
    :param version: version number of ``reward``.
    """

    def __init__(
        self,
        env: gym.Env,
        reward: Reward | None = None,
        *,
        beta: float = DEFAULT_BETA,
        task_reward: bool = True,
        explanations: bool = False,
        window: int = DEFAULT_WINDOW,
        depth: int = 3,
        normalize: bool = True,
        gamma: float = 0.99,
        clip: float | None = DEFAULT_CLIP,
        value_bound: float = VALUE_BOUND,
        version: int = 0,
    ) -> None:
        super().__init__(env)
        obs_space = _flat_box(env.observation_space, "observation")
        act_space = _flat_box(env.action_space, "action")
        if window < 1:
            raise RewardError(f"the explanation window must hold at least one explanation, got {window}")
        if not 0.0 <= gamma <= 1.0:
            raise RewardError(f"gamma must lie in [0, 1], got {gamma}")
        self.beta = float(beta)
        self.use_task_reward = bool(task_reward)
        self.explanations = bool(explanations)
        self.normalize = bool(normalize)
        self.gamma = float(gamma)
        self.clip = math.inf if clip is None else float(clip)
        self.value_bound = float(value_bound)
        #: Update the normalising statistics (``VecNormalize.training``); switch off to
        #: evaluate a trained agent with frozen statistics.
        self.training = True
        #: Steps whose final reward was non-finite and replaced by 0.
        self.guarded_rewards = 0
        #: Node values the evaluator sanitised, over all steps.
        self.nonfinite_values = 0
        self._obs_dim = obs_space.shape[0]
        self._x = np.zeros(self._obs_dim + act_space.shape[0], dtype=np.float64)
        self.reset_statistics()

        self.depth = depth
        size = explanation_size(depth)
        #: Observation layout with explanations; ``None`` without.
        self.explanation_layout: ExplanationLayout | None = None
        if self.explanations:
            self.explanation_layout = ExplanationLayout(self._obs_dim, window, size)
            bound = np.full(window * size, self.value_bound)
            self.observation_space = spaces.Box(
                low=np.concatenate((obs_space.low, -bound)).astype(obs_space.dtype),
                high=np.concatenate((obs_space.high, bound)).astype(obs_space.dtype),
                dtype=obs_space.dtype,
            )
        # The window is a ring: row ``head`` holds the newest explanation.
        self._ring = np.zeros((window, size), dtype=np.float64)
        self._head = window - 1
        self._window = window
        self._zero_window = np.zeros(window * size, dtype=obs_space.dtype)
        # Allocated by numpy, filled by the compiled step: cheaper than an array made and
        # boxed inside compiled code.
        self._out_size = self._obs_dim + window * size
        self._out_dtype = obs_space.dtype
        self._x_obs = self._x[: self._obs_dim]

        # Without a tree the wrapper runs the constant tree 0 with no explanation slots:
        # b = 0, an all-padding explanation, and the same compiled step as with a tree.
        self._no_tree = compile_step(Tree((Const(0.0),)))
        self._kernel_args = self._no_tree.kernel_args
        self._explain_idx = np.zeros(0, dtype=np.int64)
        self.version = 0
        self.reward: Reward | None = None
        self.set_reward(reward, version)

    # -- the reward ----------------------------------------------------------------------

    def set_reward(self, reward: Reward | None, version: int, *, reset_statistics: bool = False) -> None:
        """Swap the reward tree; the next step's bonus and explanation come from it.

        :param reward: the new tree (compiled here, once), or ``None`` for ``b = 0``.
        :param version: its version number, reported in every later step's
            ``info["reward_version"]``.
        :param reset_statistics: start the bonus normalisation over (see the module
            docstring for why the default keeps it).
        """
        if isinstance(version, bool) or not isinstance(version, int | np.integer):
            raise RewardError(f"a reward version is an integer, got {version!r}")
        evaluator = None
        idx = np.zeros(0, dtype=np.int64)
        if reward is not None:
            evaluator = compile_step(reward)
            if evaluator.n_inputs > self._x.shape[0]:
                raise RewardError(
                    f"the tree reads input s{evaluator.n_inputs - 1} but this environment has "
                    f"{self._x.shape[0]} inputs (observation then action)"
                )
            idx = np.asarray(explanation_indices(evaluator.tree, self.depth), dtype=np.int64)
        self._kernel_args = (evaluator or self._no_tree).kernel_args
        self._explain_idx = idx
        self.reward = reward
        self.version = int(version)
        if reset_statistics:
            self.reset_statistics()

    def reset_statistics(self) -> None:
        """Start the running return and its mean/variance over, as a fresh
        ``RunningMeanStd`` (mean 0, variance 1, count 1e-4)."""
        # (running return, mean, variance, count) of the returns of b.
        self._stats = (0.0, 0.0, 1.0, 1e-4)

    def get_statistics(self) -> list[float]:
        """The bonus normaliser's state (running return, mean, variance, count), for checkpoints."""
        return [float(v) for v in self._stats]

    def set_statistics(self, stats: list[float] | tuple[float, ...]) -> None:
        """Restore a state from :meth:`get_statistics`."""
        values = tuple(float(v) for v in stats)
        if len(values) != 4 or not all(math.isfinite(v) for v in values) or values[2] < 0 or values[3] <= 0:
            raise RewardError(f"invalid bonus statistics {list(stats)!r}")
        self._stats = values

    @property
    def bonus_std(self) -> float:
        """The current ``sigma`` that the bonus is divided by."""
        return math.sqrt(self._stats[2] + RETURN_EPSILON)

    # -- explanations --------------------------------------------------------------------

    def explanation_window(self) -> np.ndarray:
        """The explanations in the latest observation, (window, P), oldest first; a copy."""
        order = (self._head + 1 + np.arange(self._window)) % self._window
        return self._ring[order]

    # -- gymnasium -----------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset the task; the running return restarts and the window is all zeros."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._x_obs[...] = obs
        self._stats = (0.0, *self._stats[1:])
        info["reward_version"] = self.version
        if not self.explanations:
            return obs, info
        self._ring.fill(0.0)
        self._head = self._window - 1
        return np.concatenate((obs, self._zero_window), dtype=self._zero_window.dtype), info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the task and add ``beta * b(s_t, a_t) / sigma`` to its reward.

        ``info`` gains ``task_reward`` (``r_t``), ``symbolic_bonus`` (raw ``b_t``),
        ``reward_version``, ``symbolic_nonfinite`` (values the evaluator sanitised) and
        ``reward_guarded`` (the final reward was non-finite and replaced by 0).
        """
        obs, task_reward, terminated, truncated, info = self.env.step(action)
        act = action
        if type(act) is not np.ndarray or act.ndim != 1:
            act = np.asarray(action, dtype=np.float64).reshape(-1)
        # One compiled call per step: see "Cost" in the module docstring.
        prog, cv, vals, params = self._kernel_args
        if self.explanations:
            head = self._head + 1
            if head == self._window:
                head = 0
            self._head = head
            out = np.empty(self._out_size, dtype=self._out_dtype)
            b = _bonus_explained(prog, cv, vals, params, self._x, act, obs, self._explain_idx,
                                 self.value_bound, self._ring, head, out)
            obs = out
        else:
            b = _bonus(prog, cv, vals, params, self._x, act, obs)
        nonfinite = int(vals[-1])
        self.nonfinite_values += nonfinite
        task_reward = float(task_reward)

        # Conditional expressions and one tuple of statistics, not min/max and attributes:
        # this arithmetic runs every step, and that form takes a third of the time.
        bound = self.value_bound
        bonus = -bound if b < -bound else (bound if b > bound else b)
        if self.normalize:
            ret, mean, var, count = self._stats
            ret = ret * self.gamma + bonus
            if self.training:
                # RunningMeanStd.update_from_moments with a batch of one (variance 0).
                total = count + 1.0
                delta = ret - mean
                mean += delta / total
                var = (var * count + delta * delta * count / total) / total
                count = total
            self._stats = (0.0 if (terminated or truncated) else ret, mean, var, count)
            bonus /= math.sqrt(var + RETURN_EPSILON)
            clip = self.clip
            bonus = -clip if bonus < -clip else (clip if bonus > clip else bonus)
        reward = self.beta * bonus
        if self.use_task_reward:
            reward += task_reward
        guarded = not math.isfinite(reward)
        if guarded:
            self.guarded_rewards += 1
            reward = 0.0

        info["task_reward"] = task_reward
        info["symbolic_bonus"] = b
        info["reward_version"] = self.version
        info["symbolic_nonfinite"] = nonfinite
        info["reward_guarded"] = guarded
        return obs, reward, terminated, truncated, info


@njit(cache=True, error_model="numpy", nogil=True)
def _bonus(prog, cv, vals, params, x, act, obs) -> float:
    """``b(s_t, a_t)`` with ``s_t`` already in ``x``: store ``act`` after it, evaluate, then
    store ``obs`` (``s_{t+1}``) for the next step."""
    n = obs.shape[0]
    if n + act.shape[0] != x.shape[0]:
        # Compiled code does not check bounds: a wrong shape must stop here.
        raise ValueError("observation and action do not match the wrapper's spaces")
    for j in range(act.shape[0]):
        x[n + j] = act[j]
    b = step_kernel(prog, cv, x, vals, params)
    for i in range(n):
        x[i] = obs[i]
    return b


@njit(cache=True, error_model="numpy", nogil=True)
def _bonus_explained(prog, cv, vals, params, x, act, obs, idx, bound, ring, head, out) -> float:
    """:func:`_bonus`, then the explanation ``e_t = clip(values[idx])`` (zero-padded) into
    ``ring[head]`` and ``concat(obs, window)`` into ``out``, the window in time order
    (``ring[head]`` last); returns ``b``."""
    b = _bonus(prog, cv, vals, params, x, act, obs)
    n = obs.shape[0]
    window, size = ring.shape
    row = ring[head]
    row[:] = 0.0
    for j in range(idx.shape[0]):
        row[j] = min(max(vals[idx[j]], -bound), bound)
    out[:n] = obs
    for i in range(window):
        start = n + i * size
        out[start : start + size] = ring[(head + 1 + i) % window]
    return b


def steps_per_second(env: gym.Env, n: int, seed: int = 0) -> float:
    """Environment steps per second over ``n`` steps of uniformly random actions (drawn
    before the clock starts), resetting whenever an episode ends (resets are timed too).

    :param env: the environment; it is reset first.
    :param n: steps to time.
    :param seed: seed of the reset and of the actions.
    :return: steps per second.
    """
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(n)]
    env.reset(seed=seed)
    step, reset = env.step, env.reset
    t0 = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = step(action)
        if terminated or truncated:
            reset()
    return n / (time.perf_counter() - t0)
