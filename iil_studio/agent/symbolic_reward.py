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
  starts them over when the new tree's scale is known to differ, and
  :meth:`SymbolicRewardWrapper.estimate_statistics` sets them from the new tree's bonus on
  the agent's recent steps, which the training loop does at every swap by default
  (``TrainConfig(bonus_statistics="refit")``): kept statistics have counted every step of
  every earlier tree, so after 10^5 steps they hardly move, and a new tree whose returns
  are ten times larger would keep a bonus ten times the weight ``beta`` asks for.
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
(``info["symbolic_nonfinite"]``, on the steps where it happens). A tree can still produce a huge finite value
(``n2(n2(n2(exp(80))))`` is 8e277), which would overflow the running variance and, in
float32, the network input; so the bonus is clipped to ``±value_bound`` before it enters
the statistics, and so is every explanation value. The final reward is checked as well
(a task environment may return NaN): a non-finite reward is replaced by 0, flagged in
``info["reward_guarded"]`` and counted in :attr:`SymbolicRewardWrapper.guarded_rewards`.

**Cost.** Per step, one compiled call (:func:`_step`) stores ``a_t`` beside ``s_t`` in the
input row, evaluates the tree, stores ``s_{t+1}`` for the next step, updates the bonus
statistics and computes the final reward; with explanations it also stores ``e_t`` and fills
the new observation. That observation is one of two rows the wrapper owns, taken only when
nothing outside holds it any more (its reference count says so: every reference, a view of it
or a buffer exported from it counts), else a row never handed out before: callers may keep the
observations they are given, and a ``VecEnv``, which copies each one into its own buffer, gets
the same row back every step. A fresh array on every step was most of the explanations' cost: making and freeing
it runs on the cold caches a MuJoCo step leaves.
A reset is one compiled call too (:func:`_reset`), since episodes can be a few steps long.
Without a tree the same call runs the constant tree 0. The fixed cost of entering compiled
code from Python right after a MuJoCo step, on cold caches, is most of the wrapper's cost and
does not grow with the tree, so the wrapper keeps all its state in two arrays (every array
argument costs an unboxing) and calls the specialisation for its spaces' dtypes directly,
past numba's type dispatch. The compiled step and reset allocate nothing and are compiled
without numba's reference-counted runtime (``_nrt=False``): with it, every array argument is
wrapped in a freshly allocated ``MemInfo`` on entry and freed on exit, which made a call with
five arrays more than twice as slow. Copies in compiled code loop over views indexed from 0,
so that LLVM can vectorise them (see :func:`_step_explained`). ``docs/measurements.md`` gives the measured
figures per task.
:func:`steps_per_second` measures it.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numba import from_dtype, njit, types
from numba.core.errors import NumbaError

from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.evaluate import compile_step, step_kernel
from iil_studio.symbolic.explain import explanation_indices, explanation_size
from iil_studio.symbolic.tree import Const, Reward, Tree

_ndarray = np.ndarray  # a module global: one lookup fewer per step than ``np.ndarray``
_getrefcount = sys.getrefcount

__all__ = [
    "DEFAULT_BETA",
    "DEFAULT_WINDOW",
    "VALUE_BOUND",
    "ExplanationLayout",
    "SymbolicRewardWrapper",
    "bonus_return_statistics",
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


# The wrapper's state lives in two arrays that the compiled step reads and writes: settings,
# running statistics and the explanation ring are updated in compiled code, nothing but the
# step's results comes back to Python, and the call's argument types are the same for every
# tree and setting, so that one specialisation, called directly (:func:`_direct`), serves all.
#
# ``meta`` (int64): the header below, then the explanation's node indices, then the tree's
# program (``4 * n`` entries, rows of :func:`step_kernel`'s program).
_Q, _NOBS, _W, _P, _HEAD, _S0, _PO, _NP, _CO, _VO, _NT, _IO, _NI, _PGO = range(14)
_HEADER = 14
# ``f`` (float64): the inputs ``x`` (q), the explanation ring (window * P, row ``head``
# newest), the state block at ``meta[_S0]`` (offsets below), then the tree's params,
# constants and node values.
_RET, _MEAN, _VAR, _COUNT, _BETA, _GAMMA, _CLIP, _BOUND, _NORMALIZE, _TRAINING, _TASK = range(11)
_STATE = 11
#: Observations allocated at once for callers that keep the wrapper's two rows.
_BLOCK_ROWS = 64


def _direct(kernel: Any, *arg_types: types.Type) -> Any:
    """``kernel``'s specialisation for ``arg_types``, called without numba's type dispatch
    (``Dispatcher.compile`` and ``get_overload``): right after a MuJoCo step, on cold caches,
    that dispatch is a fifth of the wrapper's cost. Its callers must pass exactly these types,
    since compiled code does not check them; where numba cannot compile them, ``kernel``
    itself (the normal dispatch, which reports the problem on the first step)."""
    try:
        kernel.compile(arg_types)
        return kernel.get_overload(arg_types)
    except (NumbaError, AttributeError, TypeError):
        return kernel


def _array(dtype: np.dtype, layout: str = "C") -> types.Array:
    return types.Array(from_dtype(np.dtype(dtype)), 1, layout)


def _finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise RewardError(f"{name} must be finite, got {value}")


def _unit(name: str, value: float) -> None:
    if not 0.0 <= value <= 1.0:
        raise RewardError(f"{name} must lie in [0, 1], got {value}")


def _positive(name: str, value: float) -> None:
    # A bound c <= 0 makes min(max(x, -c), c) the constant -c, whatever the tree says.
    if not value > 0.0:
        raise RewardError(f"{name} must be positive, got {value}")


def _positive_finite(name: str, value: float) -> None:
    _positive(name, value)
    _finite(name, value)


class _Setting:
    """A wrapper setting kept in the state block, where the compiled step reads it;
    ``check(name, value)`` raises a :class:`RewardError` for a value it refuses."""

    def __init__(self, slot: int, kind: type, check: Callable[[str, float], None] | None = None) -> None:
        self.slot, self.kind, self.check = slot, kind, check
        self.name = ""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj: SymbolicRewardWrapper | None, owner: type) -> Any:
        if obj is None:
            return self
        return self.kind(obj._f[obj._s0 + self.slot])

    def __set__(self, obj: SymbolicRewardWrapper, value: Any) -> None:
        obj._f[obj._s0 + self.slot] = self.validate(value)

    def validate(self, value: Any) -> float:
        """``value`` as stored, once ``check`` accepts it."""
        value = float(value)
        if self.check is not None:
            self.check(self.name, value)
        return value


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
        ``clip_reward``), positive; ``None`` for no clip.
    :param value_bound: bound of the raw bonus and of explanation values, positive and finite.
    :param version: version number of ``reward``.
    """

    #: Weight of the bonus.
    beta = _Setting(_BETA, float, _finite)
    #: Include the task reward.
    use_task_reward = _Setting(_TASK, bool)
    #: Divide the bonus by the running standard deviation of its returns.
    normalize = _Setting(_NORMALIZE, bool)
    #: Discount of the running return of the bonus.
    gamma = _Setting(_GAMMA, float, _unit)
    #: Bound of the normalised bonus (``inf`` for none).
    clip = _Setting(_CLIP, float, _positive)
    #: Bound of the raw bonus and of explanation values.
    value_bound = _Setting(_BOUND, float, _positive_finite)
    #: Update the normalising statistics (``VecNormalize.training``); switch off to
    #: evaluate a trained agent with frozen statistics.
    training = _Setting(_TRAINING, bool)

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
        if isinstance(window, bool) or not isinstance(window, int | np.integer):
            raise RewardError(f"the explanation window is a number of explanations, an integer; got {window!r}")
        if window < 1:
            raise RewardError(f"the explanation window must hold at least one explanation, got {window}")
        # Checked before anything is built; the properties check later assignments.
        cls = type(self)
        for name, value in (("beta", beta), ("gamma", gamma), ("clip", math.inf if clip is None else clip),
                            ("value_bound", value_bound)):
            getattr(cls, name).validate(value)
        self.explanations = bool(explanations)
        #: Steps whose final reward was non-finite and replaced by 0.
        self.guarded_rewards = 0
        #: Node values the evaluator sanitised, over all steps.
        self.nonfinite_values = 0
        self._obs_dim = obs_space.shape[0]
        self.depth = depth
        size = explanation_size(depth)
        #: Observation layout with explanations; ``None`` without.
        self.explanation_layout: ExplanationLayout | None = None
        if self.explanations:
            self.explanation_layout = ExplanationLayout(self._obs_dim, window, size)
            bound = np.full(window * size, float(value_bound))
            self.observation_space = spaces.Box(
                low=np.concatenate((obs_space.low, -bound)).astype(obs_space.dtype),
                high=np.concatenate((obs_space.high, bound)).astype(obs_space.dtype),
                dtype=obs_space.dtype,
            )
        q = self._obs_dim + act_space.shape[0]
        self._window = window
        # Allocated by numpy, filled by the compiled step: cheaper than an array made and
        # boxed inside compiled code. Two rows, so that a caller holding the latest
        # observation while it steps (``obs = env.step(policy(obs))[0]``) gets the other;
        # see "Cost" in the module docstring. Each row owns its memory, so that a view of
        # it counts as a reference to it (a view of a view of a block would not).
        self._out_size = self._obs_dim + window * size
        self._out_dtype = obs_space.dtype
        self._row = np.empty(self._out_size, dtype=self._out_dtype)
        self._spare = np.empty(self._out_size, dtype=self._out_dtype)
        row = self._row
        # A row that only the wrapper holds, read as :meth:`step` reads it (the attribute,
        # a local, the call's argument): the count it sees when the row is free.
        self._free_refs = _getrefcount(row)
        self._block: Iterator[np.ndarray] = iter(())
        # The compiled steps for the spaces' dtypes (what a VecEnv passes), called directly;
        # anything else (other dtypes, lists, 2-D arrays) goes through numba's dispatch.
        self._act_dtype, self._obs_dtype = np.dtype(act_space.dtype), np.dtype(obs_space.dtype)
        # Any layout ("A") for the action and observation, so that telling whether a step
        # can take the direct call needs no look at their strides.
        typed = (_array(np.int64), _array(np.float64), _array(self._act_dtype, "A"), _array(self._obs_dtype, "A"),
                 types.float64, types.boolean)
        self._direct_step = _direct(_step, *typed)
        self._direct_explained = _direct(_step_explained, *typed, _array(self._out_dtype))
        meta_t, f_t, _, obs_t = typed[:4]
        self._direct_reset = _direct(_reset, meta_t, f_t, obs_t)
        self._direct_reset_explained = _direct(_reset_explained, meta_t, f_t, obs_t, _array(self._out_dtype))
        s0 = self._s0 = q + window * size
        self._meta = np.zeros(_HEADER, dtype=np.int64)
        self._meta[[_Q, _NOBS, _W, _P, _HEAD, _S0]] = (q, self._obs_dim, window, size, window - 1, s0)
        self._f = np.zeros(s0 + _STATE, dtype=np.float64)
        self.beta, self.use_task_reward, self.normalize = beta, task_reward, normalize
        self.gamma, self.value_bound, self.training = gamma, value_bound, True
        self.clip = math.inf if clip is None else float(clip)
        self.reset_statistics()

        # Without a tree the wrapper runs the constant tree 0 with no explanation slots:
        # b = 0, an all-padding explanation, and the same compiled step as with a tree.
        self._no_tree = compile_step(Tree((Const(0.0),)))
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
        q = int(self._meta[_Q])
        evaluator = self._no_tree
        idx = np.zeros(0, dtype=np.int64)
        if reward is not None:
            evaluator = compile_step(reward)
            if evaluator.n_inputs > q:
                raise RewardError(
                    f"the tree reads input s{evaluator.n_inputs - 1} but this environment has "
                    f"{q} inputs (observation then action)"
                )
            idx = np.asarray(explanation_indices(evaluator.tree, self.depth), dtype=np.int64)
        prog, cv, vals, params = evaluator.kernel_args
        # Rebuild both arrays around the new tree; inputs, ring and state carry over.
        meta = self._meta[:_HEADER].copy()
        keep = int(meta[_S0]) + _STATE
        meta[_PO], meta[_NP] = keep, params.shape[0]
        meta[_CO] = keep + params.shape[0]
        meta[_VO] = meta[_CO] + cv.shape[0]
        meta[_NT], meta[_IO], meta[_NI] = prog.shape[0], _HEADER, idx.shape[0]
        meta[_PGO] = _HEADER + idx.shape[0]
        self._meta = np.concatenate((meta, idx, prog.ravel()))
        self._f = np.concatenate((self._f[:keep], params, cv, np.zeros_like(vals)))
        self._ring = self._f[q : self._s0].reshape(self._window, -1)
        self._stats = self._f[self._s0 + _RET : self._s0 + _COUNT + 1]
        self.reward = reward
        self.version = int(version)
        if reset_statistics:
            self.reset_statistics()

    def reset_statistics(self) -> None:
        """Start the running return and its mean/variance over, as a fresh
        ``RunningMeanStd`` (mean 0, variance 1, count 1e-4)."""
        self._f[self._s0 + _RET : self._s0 + _COUNT + 1] = (0.0, 0.0, 1.0, 1e-4)

    def get_statistics(self) -> list[float]:
        """The bonus normaliser's state (running return, mean, variance, count), for checkpoints."""
        return [float(v) for v in self._stats]

    def set_statistics(self, stats: list[float] | tuple[float, ...]) -> None:
        """Restore a state from :meth:`get_statistics`."""
        values = tuple(float(v) for v in stats)
        if len(values) != 4 or not all(math.isfinite(v) for v in values) or values[2] < 0 or values[3] <= 0:
            raise RewardError(f"invalid bonus statistics {list(stats)!r}")
        self._stats[:] = values

    def estimate_statistics(self, bonus: np.ndarray) -> None:
        """Set the normaliser's mean, variance and count from the discounted running returns
        of ``bonus`` (:func:`bonus_return_statistics`), the current tree's raw values on the
        agent's recent steps in time order, so that a new tree's ``b / sigma`` starts at its
        own scale; the running return of the episode in progress is kept. With no values, or
        returns of no spread at all (a tree that is 0 on every one of those steps), the
        statistics start over (:meth:`reset_statistics`): a variance of 0 counted over
        thousands of steps would divide the first bonus the tree pays anywhere else by
        ``sqrt(epsilon) = 1e-4``, up to the clip, for as many steps."""
        ret = float(self._stats[_RET])
        b = np.asarray(bonus, dtype=np.float64).reshape(-1)
        mean, var, count = bonus_return_statistics(b, self.gamma, value_bound=self.value_bound) if b.size else (0, 0, 0)
        if var > 0.0:
            self._stats[_MEAN:] = (mean, var, count)
        else:
            self.reset_statistics()
        self._stats[_RET] = ret

    @property
    def bonus_std(self) -> float:
        """The current ``sigma`` that the bonus is divided by."""
        return math.sqrt(float(self._stats[_VAR]) + RETURN_EPSILON)

    # -- explanations --------------------------------------------------------------------

    def explanation_window(self) -> np.ndarray:
        """The explanations in the latest observation, (window, P), oldest first; a copy."""
        order = (int(self._meta[_HEAD]) + 1 + np.arange(self._window)) % self._window
        return self._ring[order]

    # -- gymnasium -----------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset the task; the running return restarts and the window is all zeros."""
        obs, info = self.env.reset(seed=seed, options=options)
        info["reward_version"] = self.version
        # One compiled call, as in :meth:`step`: short episodes (a random InvertedPendulum
        # falls within about 6 steps) make the reset part of the per-step cost.
        typed = type(obs) is _ndarray and obs.dtype is self._obs_dtype and obs.ndim == 1
        if not self.explanations:
            (self._direct_reset if typed else _reset)(self._meta, self._f, obs)
            return obs, info
        out = self._row  # as in :meth:`step`
        if _getrefcount(out) != self._free_refs:
            out = self._other_row(out)
        (self._direct_reset_explained if typed else _reset_explained)(self._meta, self._f, obs, out)
        return out, info

    def _other_row(self, held: np.ndarray) -> np.ndarray:
        # The latest row is held outside: the spare if it is free, else the next row of a
        # block, handed out once and never reused (taking one costs a third of making an
        # array; a view of a block's row would not count as a reference to the row, so such
        # rows never join the two the wrapper reuses).
        spare = self._spare
        if _getrefcount(spare) == self._free_refs:
            self._row, self._spare = spare, held
            return spare
        out = next(self._block, None)
        if out is None:
            self._block = iter(np.empty((_BLOCK_ROWS, self._out_size), dtype=self._out_dtype))
            out = next(self._block)
        return out

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the task and add ``beta * b(s_t, a_t) / sigma`` to its reward.

        ``info`` gains ``task_reward`` (``r_t``), ``symbolic_bonus`` (raw ``b_t``) and
        ``reward_version``, and on the steps where they happen ``symbolic_nonfinite`` (values
        the evaluator sanitised, absent when none was) and ``reward_guarded`` (``True``: the
        final reward was non-finite and replaced by 0; absent otherwise).
        """
        obs, task_reward, terminated, truncated, info = self.env.step(action)
        # One compiled call per step: see "Cost" in the module docstring. The direct call
        # needs exactly the types it was compiled for (numba's entry does not check dtype
        # or ndim), so this one test, cheaper than anything numba's dispatch does, decides.
        if (type(action) is _ndarray and type(obs) is _ndarray and action.dtype is self._act_dtype
                and obs.dtype is self._obs_dtype and action.ndim == 1 and obs.ndim == 1):
            act = action
            direct = True
        else:
            act = np.asarray(action, dtype=np.float64).reshape(-1)
            direct = False
        task_reward = float(task_reward)
        if self.explanations:
            # The row if nothing outside holds it (see "Cost" in the module docstring); the
            # test is inlined, since a call would cost as much as the test.
            out = self._row
            if _getrefcount(out) != self._free_refs:
                out = self._other_row(out)
            reward, b, nonfinite, guarded = (self._direct_explained if direct else _step_explained)(
                self._meta, self._f, act, obs, task_reward, terminated or truncated, out)
            obs = out
        else:
            reward, b, nonfinite, guarded = (self._direct_step if direct else _step)(
                self._meta, self._f, act, obs, task_reward, terminated or truncated)
        info["task_reward"] = task_reward
        info["symbolic_bonus"] = b
        info["reward_version"] = self.version
        # The two flags only on the steps that raise them, as SB3's Monitor adds "episode"
        # only at an episode's end: two more keys on every step cost more than the rest of
        # the info (a dict of a cheap task's one key outgrows its table at the sixth).
        if nonfinite:
            self.nonfinite_values += nonfinite
            info["symbolic_nonfinite"] = nonfinite
        if guarded:
            self.guarded_rewards += 1
            info["reward_guarded"] = True
        return obs, reward, terminated, truncated, info


# Without NRT (see "Cost" in the module docstring): these four functions must not allocate,
# so arrays are copied by index loops (a slice assignment from an array may allocate a
# temporary in case source and destination overlap).
@njit(cache=True, error_model="numpy", _nrt=False)
def _step(meta, f, act, obs, task_reward, done):
    """One step of the wrapper's arithmetic on its two state arrays (layout above):
    store ``a_t`` beside ``s_t``, evaluate ``b``, store ``s_{t+1}``, update the statistics
    of the returns of ``b`` as ``VecNormalize`` does, and return
    ``(reward, b, sanitised values, guarded)``."""
    n = obs.shape[0]
    q = meta[_Q]
    if n != meta[_NOBS] or n + act.shape[0] != q:
        # Compiled code does not check bounds: a wrong shape must stop here.
        raise ValueError("observation and action do not match the wrapper's spaces")
    for j in range(act.shape[0]):
        f[n + j] = act[j]
    nt = meta[_NT]
    pgo, co, vo, po = meta[_PGO], meta[_CO], meta[_VO], meta[_PO]
    prog = meta[pgo : pgo + 4 * nt].reshape((nt, 4))
    b = step_kernel(prog, f[co : co + nt], f[:q], f[vo : vo + nt + 1], f[po : po + meta[_NP]])
    for i in range(n):
        f[i] = obs[i]

    s = meta[_S0]
    bound = f[s + _BOUND]
    bonus = min(max(b, -bound), bound)
    if f[s + _NORMALIZE] != 0.0:
        ret = f[s + _RET] * f[s + _GAMMA] + bonus
        mean, var, count = f[s + _MEAN], f[s + _VAR], f[s + _COUNT]
        if f[s + _TRAINING] != 0.0:
            # RunningMeanStd.update_from_moments with a batch of one (variance 0).
            total = count + 1.0
            delta = ret - mean
            mean += delta / total
            var = (var * count + delta * delta * count / total) / total
            f[s + _MEAN], f[s + _VAR], f[s + _COUNT] = mean, var, total
        f[s + _RET] = 0.0 if done else ret
        clip = f[s + _CLIP]
        bonus = min(max(bonus / np.sqrt(var + RETURN_EPSILON), -clip), clip)
    reward = f[s + _BETA] * bonus
    if f[s + _TASK] != 0.0:
        reward += task_reward
    guarded = not np.isfinite(reward)
    if guarded:
        reward = 0.0
    return reward, b, int(f[vo + nt]), guarded


@njit(cache=True, error_model="numpy", _nrt=False)
def _step_explained(meta, f, act, obs, task_reward, done, out):
    """:func:`_step`, then the explanation ``e_t = clip(values[idx])`` (zero-padded) into
    the ring's next row and ``concat(obs, window)`` into ``out``, the window in time order
    (newest last)."""
    res = _step(meta, f, act, obs, task_reward, done)
    n, q, window, size = obs.shape[0], meta[_Q], meta[_W], meta[_P]
    head = meta[_HEAD] + 1
    if head == window:
        head = 0
    meta[_HEAD] = head
    bound = f[meta[_S0] + _BOUND]
    vo, io = meta[_VO], meta[_IO]
    row = q + head * size
    f[row : row + size] = 0.0
    for j in range(meta[_NI]):
        f[row + j] = min(max(f[vo + meta[io + j]], -bound), bound)
    for i in range(n):
        out[i] = obs[i]
    # The window in time order is the ring from the oldest row (head + 1) to its end, then
    # from its start to the newest. Copied through views indexed from 0: an index with an
    # offset read from ``meta`` keeps numba's negative-index check in the loop, which stops
    # LLVM from vectorising it and made this copy most of the explanations' cost.
    ring = f[q : q + window * size]
    oldest = (head + 1) * size if head + 1 < window else 0
    first = ring[oldest:]
    to_first = out[n : n + first.shape[0]]
    for j in range(first.shape[0]):
        to_first[j] = first[j]
    second = ring[:oldest]
    to_second = out[n + first.shape[0] : n + window * size]
    for j in range(second.shape[0]):
        to_second[j] = second[j]
    return res


@njit(cache=True, error_model="numpy", _nrt=False)
def _reset(meta, f, obs):
    """Store ``s_0`` as the next step's input and restart the running return."""
    n = obs.shape[0]
    if n != meta[_NOBS]:
        raise ValueError("observation does not match the wrapper's observation space")
    for i in range(n):
        f[i] = obs[i]
    f[meta[_S0] + _RET] = 0.0


@njit(cache=True, error_model="numpy", _nrt=False)
def _reset_explained(meta, f, obs, out):
    """:func:`_reset`, then an all-zero window and ``concat(s_0, zeros)`` into ``out``."""
    _reset(meta, f, obs)
    n, q, window = obs.shape[0], meta[_Q], meta[_W]
    meta[_HEAD] = window - 1
    f[q : q + window * meta[_P]] = 0.0
    for i in range(n):
        out[i] = obs[i]
    out[n:] = 0.0


def bonus_return_statistics(bonus: np.ndarray, gamma: float, *,
                            value_bound: float = VALUE_BOUND) -> tuple[float, float, float]:
    """Mean, variance and count of the running returns ``R_t = gamma * R_{t-1} + b_t`` of a
    time-ordered bonus sequence, the quantities :class:`SymbolicRewardWrapper` divides the
    bonus by (values are clipped to ``±value_bound`` and non-finite ones count as 0, as in the
    wrapper's step).

    The sequence is treated as one stream: episode boundaries are not known in the policy
    buffer, and with ``gamma = 0.99`` a return forgets a boundary within about 100 steps, so
    the estimate is close for episodes much longer than that; the count it returns makes the
    wrapper's live updates outweigh it after as many steps.

    :param bonus: (N,) raw bonus values, oldest first; N >= 1.
    :param gamma: the discount of the running return.
    :param value_bound: bound of a raw value.
    :return: ``(mean, var, count)`` for the normaliser.
    """
    from scipy.signal import lfilter

    b = np.asarray(bonus, dtype=np.float64).reshape(-1)
    if b.size == 0:
        raise RewardError("bonus statistics need at least one value")
    if not 0.0 <= gamma <= 1.0:
        raise RewardError(f"gamma must lie in [0, 1], got {gamma}")
    b = np.clip(np.nan_to_num(b, nan=0.0, posinf=0.0, neginf=0.0), -value_bound, value_bound)
    returns = lfilter([1.0], [1.0, -gamma], b)
    return float(returns.mean()), float(returns.var()), float(b.size)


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
