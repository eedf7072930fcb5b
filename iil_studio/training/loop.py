"""Algorithm 2 as an object: the training loop that the command line and the Studio drive.

The loop runs the paper's update rule::

    fill the expert buffer with the demonstrations
    fill the policy buffer by running the (initial) policy
    repeat:
        stage 1  train the discriminator on expert vs policy-buffer transitions
                 and build the balanced dataset D = {(s, a, c = D(s, a))}
        stage 2  discover a reward tree on D (after the first time: fine-tune the
                 generators from the current tree, which may be a person's edit)
        swap the new tree into the running environments as the next reward version
        stage 3  train the agent for H epochs on r + beta * b, storing its transitions
                 in the policy buffer

An epoch is one rollout of the agent (1024 environment steps for the paper's PPO). The
``ppo`` method skips stages 1 and 2; ``gail`` retrains the discriminator after every epoch
and adds c to the reward (:class:`~iil_studio.agent.gail_reward.GailRewardWrapper`);
``ppo-gp`` finds its tree by genetic programming instead of the generators.

**Driving it.** :meth:`TrainingLoop.run` blocks until the step budget is spent or a
:class:`Stop` arrives. Commands (:class:`SwapReward`, :class:`Pause`, :class:`Resume`,
:class:`Stop`, :class:`Checkpoint`) may be sent from any thread with
:meth:`TrainingLoop.send`; the loop takes them between two environment steps, so a swapped
reward is in force from the next step. Events (:class:`StageChanged`, :class:`Metrics`,
:class:`NewRewardVersion`, :class:`RolloutSnapshot`, :class:`CheckpointSaved`,
:class:`CommandFailed`, :class:`Finished`) go to every function registered with
:meth:`TrainingLoop.subscribe`, on the training thread; a subscriber that raises is
reported once and dropped, so a dead client cannot stop training.

**Sessions.** With a :class:`~iil_studio.training.session.Session` the loop stores every
reward version, the metrics, rollout snapshots, checkpoints and a Rerun recording, and
:meth:`TrainingLoop.resume` continues a stopped session from its latest checkpoint.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import queue
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from gymnasium.wrappers import NormalizeReward
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from iil_studio.agent.algorithms import ALGORITHMS, METHODS, make_agent, restart_explanation_statistics
from iil_studio.agent.gail_reward import GailRewardWrapper
from iil_studio.agent.symbolic_reward import DEFAULT_BETA, SymbolicRewardWrapper
from iil_studio.demonstrations import Demonstrations, bundled_demonstrations, load_demonstrations
from iil_studio.discovery.search import Discovery, DiscoveryConfig, DiscoveryError, Progress
from iil_studio.discovery.training_signal import fit_metrics, rank_agreement
from iil_studio.expert_cost import DiscriminatorConfig, ExpertCost, PolicyBuffer, build_cost_dataset
from iil_studio.provenance import code_provenance
from iil_studio.rollouts import Rollout, RolloutRecorder
from iil_studio.symbolic.edits import format_diff
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.evaluate import BatchEvaluator, evaluate
from iil_studio.symbolic.explain import explain, explanation_indices, explanation_paths
from iil_studio.symbolic.files import validate_reward
from iil_studio.symbolic.text import to_infix
from iil_studio.symbolic.tree import InputSpace, Reward, as_tree, format_path
from iil_studio.tasks import get_task, make_env
from iil_studio.training.session import Session

__all__ = [
    "Checkpoint",
    "CheckpointSaved",
    "Command",
    "CommandFailed",
    "Event",
    "Finished",
    "Metrics",
    "NewRewardVersion",
    "Pause",
    "Resume",
    "RolloutSnapshot",
    "Stage",
    "StageChanged",
    "Stop",
    "SwapReward",
    "TrainConfig",
    "TrainingError",
    "TrainingLoop",
]

_log = logging.getLogger(__name__)

Stage = Literal["starting", "expert cost", "discovery", "agent", "paused", "stopped", "finished"]


class TrainingError(RewardError):
    """A training run that cannot start or continue (bad config, missing data, bad session)."""


#: Latest agent inputs that a new tree's explanation and bonus statistics are estimated
#: from: ten epochs of the current policy, enough for a variance and quick to explain
#: (milliseconds).
EXPLANATION_SAMPLES = 10_240


@dataclass(frozen=True)
class TrainConfig:
    """What to train. Defaults are the paper's where it gives one.

    :param env: task id (``iil_studio/HopperSparse-v0``, ``InvertedPendulum-v5``, …).
    :param method: one of :data:`~iil_studio.agent.algorithms.METHODS`.
    :param steps: environment steps of agent training in all.
    :param seed: seeds the agent, the environments, the discriminator and the search.
    :param algo: ``"ppo"``, ``"a2c"`` or ``"trpo"``.
    :param n_envs: environments stepped together (``DummyVecEnv``).
    :param beta: weight of the symbolic bonus (0.3).
    :param beta_final: with ``beta_decay``, the weight the bonus ends at: ``beta`` up to step
        ``beta_decay[0]``, then linearly to ``beta_final`` at ``beta_decay[1]`` and that on,
        set in the environments at each epoch's start. ``None`` (the default, the paper's)
        keeps ``beta`` throughout. Why: a larger weight speeds the first 10^5 steps on the
        sparse HalfCheetah and then lets trees paying a posture outbid forward progress
        (``docs/measurements.md``), so a schedule can weigh the bonus early and the task later.
    :param beta_decay: ``(start, end)`` steps of that decay, ``0 <= start < end``; given
        together with ``beta_final``.
    :param normalize_reward: divide the task reward by a running estimate of the standard
        deviation of its discounted returns (Gymnasium's ``NormalizeReward``, under every
        method's reward wrapper) before ``beta * b`` or ``c`` is added. Off by default, as
        in the paper, which normalises observations and the bonus only; see
        ``docs/measurements.md`` for what it changes.
    :param refit_every: H, epochs between refits of stages 1 and 2 (50).
    :param epoch_steps: environment steps that count as one epoch (one PPO rollout).
    :param warmup_steps: steps of the initial policy that fill the policy buffer first.
    :param discriminator_rounds: discriminator rounds before the first discovery.
    :param refit_rounds: discriminator rounds at each refit (and, for ``gail``, per epoch).
    :param discovery_seconds: wall-clock budget of the first discovery.
    :param refit_seconds: budget of each fine-tuning discovery.
    :param discovery_iterations: iterations of the first discovery (generations for
        ``ppo-gp``); ``None`` (the default) for none, so that ``discovery_seconds`` alone
        ends it. Given, the search runs exactly this many (unless it fits the cost exactly
        or is stopped) and ``discovery_seconds`` does not bound it: a run's trees then depend
        on its seed and settings only, not on how busy the machine was, so that the same
        seed trains the same run again on the same machine and thread count
        (``docs/measurements.md``).
    :param refit_iterations: the same for each refit's discovery, in place of
        ``refit_seconds``.
    :param discovery_mode: ``"hierarchical"`` (Algorithm 1) or ``"flat"``.
    :param explanation_statistics: how the explanation entries of the observation are
        whitened (methods with explanations): ``"running"`` keeps ``VecNormalize``'s running
        statistics across trees, as every run before this setting existed did; ``"refit"``
        sets them from each new tree's explanations on the agent's latest inputs when it is
        swapped in (:func:`~iil_studio.agent.algorithms.restart_explanation_statistics`).
        The default stays ``"running"``: ``"refit"`` whitens every slot correctly but, in the
        10^6-step runs measured both ways (``docs/measurements.md``), did not train better.
    :param explanation_gate: methods with explanations: scale the GRU's summary of the
        explanations by a learned per-unit gate that starts at zero, so the agent begins as
        PPO on the task observation and takes the explanations up as it learns
        (:class:`~iil_studio.agent.explanation_policy.ExplanationExtractor`). Off by default
        (the paper's network, and how every session before the setting was made trained).
    :param bonus_statistics: how the bonus is normalised across trees (methods with a
        symbolic bonus): ``"refit"`` (the default) sets the statistics of its returns, at
        every swap, from the new tree's bonus on the agent's latest transitions
        (:meth:`~iil_studio.agent.symbolic_reward.SymbolicRewardWrapper.estimate_statistics`),
        so that ``beta`` weighs every version alike; ``"running"`` keeps them across swaps,
        as every run before this setting existed did, and as sessions that do not name the
        setting read (once they have counted 10^5 steps they hardly move, so a new tree's
        bonus keeps whatever scale its returns have against the earlier trees'). iIL-r with
        ``refit`` ended higher in all three pairs of 10^6-step runs measured both ways
        (``docs/measurements.md``).
    :param reward_inputs: what the discovered trees may read: ``"state-action"`` (the
        default, the paper's: every entry of ``(s, a)``) or ``"state"`` (the observation's
        entries only, so the bonus pays nothing for the action itself; the discriminator
        still sees ``(s, a)``). Methods whose tree comes from the search only; see
        ``docs/measurements.md`` for what it changed on the sparse Walker2d.
    :param swap_margin: methods whose tree comes from the search: a refit's tree replaces the
        one in force only if it fits the refitted cost better by at least this much (in the
        search's ``R = 1 / (1 + NRMSE)``, both scored on the new cost dataset's fitting
        part); otherwise the tree in force stays, with no new version (a ``refit_kept``
        event), and the search goes on from it. ``0`` (the default,
        Algorithm 2 as written) swaps in any improvement. Why: the search returns a tree of
        another shape at nearly every refit for a gain in ``R`` of a few thousandths, and
        every such swap gives each explanation slot another node to report, so an agent that
        learnt to read the slots starts over (``docs/measurements.md``).
    :param order_gate: methods whose tree comes from the search: at a refit, a tree that
        orders the cost dataset's agent rows against the cost (a negative Spearman rank
        correlation there, ``agent_order`` in the fit figures) and worse than the tree in force
        does is not swapped in; the tree in force stays, as under ``swap_margin``. Off by
        default (Algorithm 2 as written). Why: the fit's ``R`` is mostly the expert rows
        against the agent's, so a tree can fit well and still pay the agent's own states in
        the reverse order of the cost (on one sparse-HalfCheetah run such trees paid a flipped
        cheetah more than an upright one). Measured there on six runs, it never fired, and
        the runs that stayed on their backs did so under trees that paid upright rows more
        (``docs/measurements.md``).
    :param gradient_penalty: weight of the discriminator's gradient penalty
        (:class:`~iil_studio.expert_cost.DiscriminatorConfig`), methods with an expert cost;
        0 (the default, the paper's) for none. Without it the discriminator saturates, so
        that the cost is near 0 on every transition of the agent (``docs/measurements.md``).
    :param dataset_size: transitions per side of the cost dataset (at most the M expert ones).
    :param buffer_size: capacity of the policy buffer (10^6).
    :param demonstrations: a demonstrations ``.npz`` (default: the bundled one).
    :param snapshot_every: epochs between rollout snapshots (0: none).
    :param checkpoint_every: epochs between checkpoints (0: only at the end).
    :param n_steps: override of the algorithm's rollout length (tests use short ones).
    :param batch_size: override of the minibatch size.
    """

    env: str = "iil_studio/HopperSparse-v0"
    method: str = "iil-re"
    steps: int = 100_000
    seed: int = 0
    algo: Literal["ppo", "a2c", "trpo"] = "ppo"
    n_envs: int = 1
    beta: float = DEFAULT_BETA
    beta_final: float | None = None
    beta_decay: tuple[int, int] | None = None
    normalize_reward: bool = False
    refit_every: int = 50
    epoch_steps: int = 1024
    warmup_steps: int = 4096
    discriminator_rounds: int = 200
    refit_rounds: int = 50
    discovery_seconds: float = 30.0
    refit_seconds: float = 10.0
    discovery_iterations: int | None = None
    refit_iterations: int | None = None
    discovery_mode: Literal["hierarchical", "flat"] = "hierarchical"
    explanation_statistics: Literal["running", "refit"] = "running"
    explanation_gate: bool = False
    bonus_statistics: Literal["running", "refit"] = "refit"
    reward_inputs: Literal["state-action", "state"] = "state-action"
    swap_margin: float = 0.0
    order_gate: bool = False
    gradient_penalty: float = 0.0
    dataset_size: int = 10_000
    buffer_size: int = 1_000_000
    demonstrations: str | None = None
    snapshot_every: int = 1
    checkpoint_every: int = 10
    n_steps: int | None = None
    batch_size: int | None = None

    def __post_init__(self) -> None:
        get_task(self.env)
        if self.method not in METHODS:
            raise TrainingError(f"unknown method {self.method!r}; choose one of {', '.join(METHODS)}")
        if self.algo not in ALGORITHMS:
            raise TrainingError(f"unknown algorithm {self.algo!r}; choose one of {', '.join(ALGORITHMS)}")
        for name in ("steps", "n_envs", "refit_every", "epoch_steps", "dataset_size", "buffer_size"):
            if int(getattr(self, name)) < 1:
                raise TrainingError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("warmup_steps", "discriminator_rounds", "refit_rounds", "snapshot_every", "checkpoint_every"):
            if int(getattr(self, name)) < 0:
                raise TrainingError(f"{name} must not be negative, got {getattr(self, name)}")
        for name in ("discovery_seconds", "refit_seconds", "beta"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise TrainingError(f"{name} must be a non-negative number, got {v!r}")
        for name in ("discovery_iterations", "refit_iterations"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise TrainingError(f"{name} is a number of search iterations, at least 1 (or none), got {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**32:
            raise TrainingError(f"seed must be a whole number from 0 to {2**32 - 1}, got {self.seed!r}")
        self._check_beta_schedule()
        if METHODS[self.method].tree_source is not None and not (self.discovery_seconds > 0 and self.refit_seconds > 0):
            raise TrainingError(f"method {self.method} searches for its tree: discovery_seconds and refit_seconds "
                                f"must be above 0, got {self.discovery_seconds:g} and {self.refit_seconds:g}")
        if self.discovery_mode not in ("hierarchical", "flat"):
            raise TrainingError(f"discovery_mode must be 'hierarchical' or 'flat', got {self.discovery_mode!r}")
        if self.explanation_statistics not in ("running", "refit"):
            raise TrainingError("explanation_statistics must be 'running' or 'refit', "
                                f"got {self.explanation_statistics!r}")
        if not isinstance(self.explanation_gate, bool):
            raise TrainingError(f"explanation_gate must be true or false, got {self.explanation_gate!r}")
        if self.bonus_statistics not in ("running", "refit"):
            raise TrainingError(f"bonus_statistics must be 'running' or 'refit', got {self.bonus_statistics!r}")
        if self.reward_inputs not in ("state-action", "state"):
            raise TrainingError(f"reward_inputs must be 'state-action' or 'state', got {self.reward_inputs!r}")
        if not (isinstance(self.swap_margin, int | float) and not isinstance(self.swap_margin, bool)
                and math.isfinite(self.swap_margin) and 0 <= self.swap_margin < 1):
            raise TrainingError(f"swap_margin is a gain in R in [0, 1), got {self.swap_margin!r}")
        if not isinstance(self.order_gate, bool):
            raise TrainingError(f"order_gate must be true or false, got {self.order_gate!r}")
        if not (isinstance(self.gradient_penalty, int | float) and not isinstance(self.gradient_penalty, bool)
                and math.isfinite(self.gradient_penalty) and self.gradient_penalty >= 0):
            raise TrainingError(f"gradient_penalty is a weight >= 0, got {self.gradient_penalty!r}")
        if self.reward_inputs == "state" and METHODS[self.method].tree_source == "genetic_programming":
            raise TrainingError(f"method {self.method} fits its tree with gplearn, which reads every input; "
                                "reward_inputs='state' applies to the iIL methods only")
        if METHODS[self.method].tree_source is not None or METHODS[self.method].gail_reward:
            if self.warmup_steps < 1:
                raise TrainingError(f"method {self.method} needs warmup_steps >= 1 to fill the policy buffer")

    def _check_beta_schedule(self) -> None:
        if (self.beta_final is None) != (self.beta_decay is None):
            raise TrainingError("beta_final and beta_decay go together: give both (a schedule) or neither, got "
                                f"beta_final={self.beta_final!r}, beta_decay={self.beta_decay!r}")
        if self.beta_final is None:
            return
        v = self.beta_final
        if isinstance(v, bool) or not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
            raise TrainingError(f"beta_final must be a non-negative number, got {v!r}")
        decay = self.beta_decay
        if (not isinstance(decay, list | tuple) or len(decay) != 2
                or any(isinstance(x, bool) or not isinstance(x, int) for x in decay) or not 0 <= decay[0] < decay[1]):
            raise TrainingError(f"beta_decay is (start, end) in steps with 0 <= start < end, got {decay!r}")
        # Stored as a JSON list; a tuple here, so that a config read back compares equal.
        object.__setattr__(self, "beta_decay", (int(decay[0]), int(decay[1])))

    def beta_at(self, step: int) -> float:
        """The bonus weight at ``step``: ``beta``, or the schedule's value (``beta_final``)."""
        if self.beta_final is None or self.beta_decay is None:
            return self.beta
        start, end = self.beta_decay
        if step <= start:
            return self.beta
        if step >= end:
            return self.beta_final
        return self.beta + (self.beta_final - self.beta) * (step - start) / (end - start)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict (:meth:`from_dict` inverts it)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """A config from :meth:`to_dict`'s output; unknown keys are refused. A config
        without ``bonus_statistics`` was written before the setting existed and ran with
        ``"running"``, so it reads so (a resumed session trains as it began)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise TrainingError(f"unknown training setting(s): {', '.join(unknown)}")
        try:
            return cls(**{"bonus_statistics": "running", **data})
        except (TypeError, ValueError) as exc:  # a value of the wrong kind ("steps": "lots")
            raise TrainingError(f"invalid training settings ({exc})") from None

    def outcome_settings(self) -> dict[str, Any]:
        """:meth:`to_dict` less the settings this run's method never reads (PPO has no
        ``beta``, no discriminator and no refits) and less how often it saves a checkpoint or a
        rollout snapshot (a snapshot evaluates the tree on a rollout already collected and draws
        no random number), so that runs which must train alike compare equal: the bench reuses a
        PPO session whatever ``--beta`` the grid asks for, and a ``train`` session (snapshots on)
        resumed to the grid's steps.

        :return: the settings that can change what this run does.
        """
        m = METHODS[self.method]
        unused: set[str] = {"checkpoint_every", "snapshot_every"}
        if not m.symbolic_bonus:
            unused |= {"beta", "beta_final", "beta_decay", "bonus_statistics"}
        if not m.explanations:
            unused |= {"explanation_statistics", "explanation_gate"}
        if not m.needs_tree:
            unused |= {"refit_every", "discovery_seconds", "refit_seconds", "discovery_iterations", "refit_iterations",
                       "discovery_mode", "reward_inputs"}
        if m.tree_source != "discovery":
            unused |= {"swap_margin", "order_gate"}
        if not self.uses_expert:
            unused |= {"warmup_steps", "discriminator_rounds", "refit_rounds", "dataset_size", "buffer_size",
                       "demonstrations", "gradient_penalty"}
        return {k: v for k, v in self.to_dict().items() if k not in unused}

    @property
    def uses_expert(self) -> bool:
        """The method needs demonstrations and a discriminator."""
        m = METHODS[self.method]
        return m.tree_source is not None or m.gail_reward

    def expert_demonstrations(self) -> Demonstrations:
        """The demonstrations this run learns its expert cost from (``demonstrations``, else
        the ones bundled for the task), checked against the task: recorded in its base
        environment, with its inputs. A file recorded elsewhere can have the same sizes
        (HalfCheetah and Walker2d both have 17 + 6 inputs), hence the environment check.

        :raises TrainingError: the file is for another task.
        :raises DemonstrationError: the file is missing, foreign or corrupt.
        """
        spec = get_task(self.env)
        path = Path(self.demonstrations) if self.demonstrations else bundled_demonstrations(self.env)
        demos = load_demonstrations(path)
        if demos.env_id != spec.base_env:
            raise TrainingError(f"demonstrations {path} were recorded in {demos.env_id}; task {self.env} "
                                f"needs demonstrations of {spec.base_env}")
        if demos.obs.shape[1] + demos.act.shape[1] != spec.inputs.size:
            raise TrainingError(f"demonstrations {path} have {demos.obs.shape[1]} + {demos.act.shape[1]} "
                                f"inputs, task {self.env} has {spec.inputs.size}")
        return demos


def _normalizer_state(n: NormalizeReward) -> list[float]:
    """A ``NormalizeReward``'s statistics (mean, variance, count, running return), for checkpoints."""
    rms = n.return_rms
    return [float(rms.mean), float(rms.var), float(rms.count), float(np.asarray(n.discounted_reward).ravel()[0])]


def _set_normalizer_state(n: NormalizeReward, stats: list[float]) -> None:
    values = [float(v) for v in stats]
    if len(values) != 4 or not all(math.isfinite(v) for v in values) or values[1] < 0 or values[2] <= 0:
        raise TrainingError(f"invalid reward normaliser statistics in the checkpoint: {stats!r}")
    n.return_rms.mean, n.return_rms.var, n.return_rms.count = np.float64(values[0]), np.float64(values[1]), values[2]
    n.discounted_reward = np.array([values[3]])


# -- events ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StageChanged:
    """The loop entered ``stage``; ``progress`` in [0, 1] where known."""

    stage: Stage
    step: int
    message: str = ""
    progress: float | None = None


@dataclass(frozen=True)
class Metrics:
    """Figures of the latest epoch (the keys of ``values`` are those of ``metrics.jsonl``)."""

    step: int
    values: dict[str, Any]


@dataclass(frozen=True)
class NewRewardVersion:
    """A reward version is in force from ``step`` on.

    :param version: its number.
    :param reward: the reward.
    :param infix: its formula with the task's input names.
    :param source: what made it (``discovery``, ``refit``, ``genetic_programming``, ``edit``, …).
    :param parent: the version it replaced (0: none).
    :param changes: what changed from the parent, one change a line.
    :param fit: R, RMSE and disagreement on the current cost dataset (empty without one).
    :param author: who made it (a person's name for edits).
    :param metadata: everything stored with it.
    """

    version: int
    step: int
    reward: Reward
    infix: str
    source: str
    parent: int
    changes: str
    fit: dict[str, float]
    author: str = ""
    metadata: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class RolloutSnapshot:
    """A finished episode with the tree evaluated on it.

    :param rollout: the episode.
    :param bonus: (T,) the tree's value b at each step (``None`` without a tree).
    :param channels: (C, T) explanation channels (nodes at depth ≤ 3) per step.
    :param channel_paths: the C node paths of the channels (flattened tree).
    :param path: the stored ``.npz`` (``None`` without a session).
    """

    rollout: Rollout
    bonus: np.ndarray | None
    channels: np.ndarray | None
    channel_paths: tuple[str, ...]
    path: Path | None


@dataclass(frozen=True)
class CheckpointSaved:
    """A resumable checkpoint was written at ``step``."""

    step: int
    path: Path


@dataclass(frozen=True)
class CommandFailed:
    """A command could not be carried out; nothing changed."""

    command: str
    message: str


@dataclass(frozen=True)
class Finished:
    """The loop stopped: ``reason`` is ``"done"`` (the budget is spent) or ``"stopped"``."""

    reason: str
    step: int


Event = StageChanged | Metrics | NewRewardVersion | RolloutSnapshot | CheckpointSaved | CommandFailed | Finished


# -- commands ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class SwapReward:
    """Put ``reward`` in force as the next version.

    :param reward: the new reward (checked against the task's inputs before anything changes).
    :param source: what made it (``"edit"``, ``"undo"``, ``"file"``, …).
    :param author: who.
    :param note: free text stored with it.
    :param edits: edit records (``EditRecord.to_dict()``) that produced it.
    :param locked: constants the person locked (refits keep them), as ``"target/path"`` keys (``"hi/root.1"``).
    :param base_version: the version the edit was made on; if another is in force when the
        command arrives (a refit came first), the swap is refused rather than silently
        undoing that version. ``None``: swap whatever is in force.
    """

    reward: Reward
    source: str = "edit"
    author: str = ""
    note: str = ""
    edits: tuple[dict[str, Any], ...] = ()
    locked: tuple[str, ...] = ()
    base_version: int | None = None


def _swap_metadata(command: SwapReward) -> dict[str, Any]:
    """The provenance a swap stores with its version, checked: strings for source, author and
    note, JSON objects for edits, nothing that JSON cannot hold (NaN, bytes)."""
    for name, longest in (("source", 40), ("author", 200), ("note", 10_000)):
        value = getattr(command, name)
        if not isinstance(value, str):
            raise RewardError(f"a swap's {name} must be text, got {type(value).__name__}")
        if len(value) > longest:
            raise RewardError(f"a swap's {name} is {len(value):,} characters long; at most {longest:,} are kept")
    edits = []
    for e in command.edits:
        if not isinstance(e, Mapping):
            raise RewardError(f"an edit record must be a mapping, got {type(e).__name__}")
        edits.append(dict(e))
    metadata = {"note": command.note, "edits": edits}
    try:
        json.dumps(metadata, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise RewardError(f"a swap's note or edit records cannot be stored as JSON ({exc})") from None
    return metadata


@dataclass(frozen=True)
class Pause:
    """Stop stepping until :class:`Resume` (or :class:`Stop`)."""


@dataclass(frozen=True)
class Resume:
    """Continue after :class:`Pause`."""


@dataclass(frozen=True)
class Stop:
    """Stop after the current step; a checkpoint is written."""


@dataclass(frozen=True)
class Checkpoint:
    """Write a checkpoint now."""


Command = SwapReward | Pause | Resume | Stop | Checkpoint


class _Callback(BaseCallback):
    """The SB3 hook of the loop: commands between steps, bookkeeping after each rollout."""

    def __init__(self, loop: TrainingLoop) -> None:
        super().__init__()
        self.loop = loop

    def _on_step(self) -> bool:
        loop = self.loop
        for info in self.locals.get("infos", ()):
            ep = info.get("episode")
            if ep is not None:
                loop._episode_returns.append(float(ep["r"]))
        loop._epoch_versions.add(loop.version)  # the version that paid this step's bonus
        return loop._between_steps()

    def _on_rollout_end(self) -> None:
        self.loop._after_rollout()


def order_gate_refuses(found: float | None, held: float | None) -> bool:
    """Whether :attr:`TrainConfig.order_gate` keeps the tree in force against a refit's tree,
    from the two trees' ``agent_order`` (``found``: the refit's, ``held``: the one in force;
    ``None`` where a tree orders nothing): only a tree that orders the agent's rows against
    the cost, and worse than the tree in force does, is refused."""
    return found is not None and found < 0 and (held is None or found < held)


class TrainingLoop:
    """Algorithm 2 on one task with one method (see the module docstring).

    :param config: what to train.
    :param session: where to keep everything (``None``: nothing is written).
    """

    def __init__(self, config: TrainConfig, session: Session | None = None) -> None:
        self.config = cfg = config
        self.method = METHODS[cfg.method]
        self.session = session
        self.spec = get_task(cfg.env)
        self.inputs: InputSpace = self.spec.inputs
        self._subscribers: list[Callable[[Event], None]] = []
        self._commands: queue.Queue[Command] = queue.Queue()
        self._paused = False
        self._stop = False
        self._ended = False
        #: Stages 1-2 of step 0 (warm-up, discriminator, first discovery) ran to their end.
        self._setup_done = False
        self._resume_note = ""
        self.stage: Stage = "starting"
        self.version = 0
        self.reward: Reward | None = None
        #: Every version put in force in this process, for the steps of snapshots made under it.
        self._trees: dict[int, Reward] = {}
        #: Constants a person locked, as (target, path): refits keep their values.
        self.locks: list[tuple[str, str]] = []
        self.fit: dict[str, float | None] = {}
        self.expert_cost: ExpertCost | None = None
        self.dataset = None
        self.discovery: Discovery | None = None
        self._episode_returns: list[float] = []
        self._epoch_versions: set[int] = set()
        self._epoch = 0
        self._next_refit = 0
        self._next_metrics = 0
        self._next_snapshot = 0
        self._next_checkpoint = 0
        self._epoch_t0 = time.perf_counter()
        self._epoch_step0 = 0
        self._recording = None
        self._build()

    # -- construction ----------------------------------------------------------------------

    def _make_env(self, i: int) -> Monitor:
        cfg = self.config
        rec = RolloutRecorder(make_env(cfg.env), cfg.env, keep_poses=i == 0)
        self.recorders.append(rec)
        top: Any = rec
        if cfg.normalize_reward:
            # Below the bonus: only the task reward is rescaled, and the bonus keeps its
            # own normalisation, so beta weighs two signals of comparable scale.
            top = NormalizeReward(rec, gamma=0.99)  # the agents' discount, as for the bonus
            self.reward_normalizers.append(top)
        if self.method.needs_tree:
            top = SymbolicRewardWrapper(top, None, **self.method.wrapper_kwargs(cfg.beta_at(0)))
            self.reward_wrappers.append(top)
        elif self.method.gail_reward:
            top = GailRewardWrapper(top)
            self.gail_wrappers.append(top)
        return Monitor(top)

    def _build(self) -> None:
        cfg = self.config
        self.recorders: list[RolloutRecorder] = []
        self.reward_wrappers: list[SymbolicRewardWrapper] = []
        self.gail_wrappers: list[GailRewardWrapper] = []
        self.reward_normalizers: list[NormalizeReward] = []
        envs = [self._make_env(i) for i in range(cfg.n_envs)]
        venv = DummyVecEnv([lambda e=e: e for e in envs])
        overrides: dict[str, Any] = {}
        if cfg.n_steps is not None:
            overrides["n_steps"] = cfg.n_steps
        if cfg.batch_size is not None:
            overrides["batch_size"] = cfg.batch_size
        layout = self.reward_wrappers[0].explanation_layout if self.reward_wrappers else None
        self.model = make_agent(cfg.algo, venv, self.method.explanations, seed=cfg.seed, layout=layout,
                                explanation_gate=cfg.explanation_gate, **overrides)
        self.venv: VecNormalize = self.model.get_env()
        self.mj_model = self.recorders[0].unwrapped.model
        self.buffer: PolicyBuffer | None = None
        if cfg.uses_expert:
            demos = cfg.expert_demonstrations()
            self.demonstrations = demos
            disc_cfg = DiscriminatorConfig(seed=cfg.seed, gradient_penalty=cfg.gradient_penalty)
            self.expert_cost = ExpertCost(demos.obs, demos.act, disc_cfg, self.inputs)
            self.buffer = PolicyBuffer(demos.obs.shape[1], demos.act.shape[1], cfg.buffer_size, seed=cfg.seed)

    # -- events and commands ---------------------------------------------------------------

    def subscribe(self, fn: Callable[[Event], None]) -> Callable[[], None]:
        """Call ``fn(event)`` for every later event; returns a function that unsubscribes.
        A function subscribed already stays subscribed once (it is called once per event)."""
        if not any(f is fn for f in self._subscribers):
            self._subscribers.append(fn)
        return lambda: self._unsubscribe(fn)

    def _unsubscribe(self, fn: Callable[[Event], None]) -> bool:
        # Another thread may remove it between a membership test and the removal.
        try:
            self._subscribers.remove(fn)
        except ValueError:
            return False
        return True

    def _emit(self, event: Event) -> None:
        for fn in list(self._subscribers):
            try:
                fn(event)
            except Exception as exc:  # noqa: BLE001 - a broken listener must not stop training
                if not self._unsubscribe(fn):
                    continue  # gone already (it unsubscribed itself, or was dropped before)
                message = f"{getattr(fn, '__qualname__', repr(fn))} raised {type(exc).__name__}: {exc}; dropped"
                _log.warning("event subscriber %s", message)
                if self.session is not None:
                    self.session.append_event("subscriber_failed", error=message)

    def send(self, command: Command) -> None:
        """Queue a command; thread-safe. It is carried out between two steps.

        :raises TrainingError: not a command, or training has ended (a late :class:`Stop`
            is ignored).
        """
        if not isinstance(command, SwapReward | Pause | Resume | Stop | Checkpoint):
            raise TrainingError(f"not a training command: {command!r}")
        if self._ended:
            if isinstance(command, Stop):
                return  # stopped already: a late Ctrl-C or SIGTERM asks for nothing more
            raise TrainingError(f"training has ended ({self.stage}); {type(command).__name__} cannot be carried out")
        self._commands.put(command)

    def pause(self) -> None:
        """Send :class:`Pause`."""
        self.send(Pause())

    def resume_training(self) -> None:
        """Send :class:`Resume`."""
        self.send(Resume())

    def stop(self) -> None:
        """Send :class:`Stop`."""
        self.send(Stop())

    def swap_reward(self, reward: Reward, source: str = "edit", author: str = "", note: str = "",
                    edits: tuple[dict[str, Any], ...] = (), locked: tuple[str, ...] = ()) -> None:
        """Send :class:`SwapReward`."""
        self.send(SwapReward(reward, source, author, note, tuple(edits), tuple(locked)))

    @property
    def step(self) -> int:
        """Environment steps of agent training so far."""
        return int(self.model.num_timesteps)

    def _set_stage(self, stage: Stage, message: str = "", progress: float | None = None) -> None:
        changed = stage != self.stage
        self.stage = stage
        self._emit(StageChanged(stage, self.step, message, progress))
        if changed:
            if self.session is not None:
                self.session.append_event("stage", stage=stage, step=self.step, message=message)
            if self._recording is not None:
                self._recording.event(self.step, f"stage: {stage} {message}".strip())

    def _handle(self, command: Command) -> None:
        if isinstance(command, Stop):
            self._stop = True
        elif isinstance(command, Pause):
            if not self._paused:
                self._paused = True
                self._resume_stage = self.stage
                self._set_stage("paused", "paused by request")
        elif isinstance(command, Resume):
            if self._paused:
                self._paused = False
                self._set_stage(self._resume_stage, "resumed")
        elif isinstance(command, Checkpoint):
            self.save_checkpoint()
        elif isinstance(command, SwapReward):
            if not self.method.needs_tree:
                self._emit(CommandFailed("swap_reward", f"method {self.method.name} trains without a reward tree"))
                return
            # Everything that can refuse the swap runs before anything changes; the version
            # file is written first in ``_install``, so a refusal there changes nothing either.
            try:
                if command.base_version is not None and command.base_version != self.version:
                    raise RewardError(f"the edit was made on version {command.base_version}, but version "
                                      f"{self.version} is in force now; make it again on the new tree")
                reward = validate_reward(command.reward, self.inputs.size)
                locks = self._parse_locks(reward, command.locked)
                metadata = _swap_metadata(command)
                previous, self.locks = self.locks, locks
                try:
                    self._install(reward, command.source, author=command.author, locked=self.lock_keys(), **metadata)
                except RewardError:
                    self.locks = previous
                    raise
            except RewardError as exc:
                self._emit(CommandFailed("swap_reward", str(exc)))
                return
        if self.session is not None and not isinstance(command, SwapReward):
            self.session.append_event("command", command=type(command).__name__.lower(), step=self.step)

    @staticmethod
    def _parse_locks(reward: Reward, keys: tuple[str, ...]) -> list[tuple[str, str]]:
        """``"target/path"`` keys of constants of ``reward``, checked."""
        from iil_studio.symbolic.edits import constant_at

        out = []
        for key in keys:
            if constant_at(reward, key) is None:
                raise RewardError(f"only constants can be locked; {key} is not a constant")
            target, _, path = str(key).partition("/")
            out.append((target, path))
        return out

    def _poll_stop(self) -> bool:
        """Whether a :class:`Stop` has arrived, for stages 1 and 2, which only a stop
        interrupts: other commands stay queued, in order, for the agent stage."""
        if not self._stop and not self._commands.empty():
            pending = []
            for c in self._take_queued():
                if isinstance(c, Stop):
                    self._stop = True
                    if self.session is not None:
                        self.session.append_event("command", command="stop", step=self.step)
                else:
                    pending.append(c)
            for c in pending:
                self._commands.put(c)
        return self._stop

    def _take_queued(self) -> list[Command]:
        """Every command waiting now, oldest first; the queue is left empty."""
        out = []
        while True:
            try:
                out.append(self._commands.get_nowait())
            except queue.Empty:
                return out

    def _drain_commands(self) -> None:
        # Handling one may queue more (a listener of its events sends them): those too.
        while batch := self._take_queued():
            for command in batch:
                self._handle(command)

    def _between_steps(self) -> bool:
        """Carry out waiting commands; block while paused. False stops SB3's learn()."""
        if not self._commands.empty():
            self._drain_commands()
        self._wait_while_paused()
        return not self._stop

    def _finish_commands(self) -> None:
        """Commands still queued when training ends: a swap is stored (so that a resumed
        session trains on it) and a checkpoint is the final one; pause, resume and stop mean
        nothing any more."""
        while batch := self._take_queued():
            for command in batch:
                if isinstance(command, SwapReward):
                    self._handle(command)

    def _wait_while_paused(self) -> None:
        while self._paused and not self._stop:
            try:
                self._handle(self._commands.get(timeout=0.1))
            except queue.Empty:
                pass

    # -- rewards ---------------------------------------------------------------------------

    def _fit_figures(self, reward: Reward) -> dict[str, float | None]:
        if self.dataset is None:
            return {}
        with np.errstate(over="ignore", invalid="ignore"):
            m = fit_metrics(evaluate(reward, self.dataset.X), self.dataset.cost)
        figures = {"R": m.r, "RMSE": m.rmse, "NRMSE": m.nrmse, "disagreement": m.disagreement,
                   "agent_order": self._agent_order(reward)}
        # A finite tree can still be huge (values near 1e300 square to inf in the RMSE): such
        # a figure is stored as null, since JSON has no infinity.
        return {k: float(v) if v is not None and math.isfinite(v) else None for k, v in figures.items()}

    def _agent_order(self, reward: Reward) -> float | None:
        """The tree's rank agreement with the cost on the cost dataset's agent rows (its
        second half: :func:`~iil_studio.expert_cost.build_cost_dataset` puts the expert's
        first), the figure :attr:`TrainConfig.order_gate` reads."""
        if self.dataset is None:
            return None
        n = len(self.dataset.cost) // 2
        with np.errstate(all="ignore"):
            return rank_agreement(evaluate(reward, self.dataset.X[n:]), self.dataset.cost[n:])

    def _latest_inputs(self) -> np.ndarray | None:
        """The last :data:`EXPLANATION_SAMPLES` agent inputs (s, a), oldest first, as
        float64 (the current policy's steps); ``None`` while the buffer is empty."""
        if self.buffer is None or not len(self.buffer):
            return None
        obs, act = self.buffer.latest(EXPLANATION_SAMPLES)
        return np.concatenate((obs, act), axis=1).astype(np.float64)

    def _restart_explanation_statistics(self, reward: Reward, x: np.ndarray | None) -> None:
        """Whiten the explanation entries for ``reward``: statistics of its explanations on
        the latest agent inputs ``x``."""
        w = self.reward_wrappers[0]
        layout = w.explanation_layout
        assert layout is not None
        e = np.zeros((0, layout.explanation_size))
        if x is not None:
            # The evaluator never returns a non-finite value; the bound is the wrapper's clip.
            e = np.clip(explain(reward, x, w.depth), -w.value_bound, w.value_bound)
        restart_explanation_statistics(self.venv, layout, e)

    def _estimate_bonus_statistics(self, reward: Reward, x: np.ndarray | None) -> None:
        """Normalise the bonus of ``reward`` by the statistics of its returns on the latest
        agent inputs ``x``, in time order."""
        b = np.zeros(0) if x is None else evaluate(reward, x)
        for w in self.reward_wrappers:
            w.estimate_statistics(b)

    def _install(self, reward: Reward, source: str, *, author: str = "", **metadata: Any) -> None:
        """Make ``reward`` the next version: store it, swap it into every environment, tell."""
        parent, old = self.version, self.reward
        version = self.version + 1
        fit = self._fit_figures(reward)
        changes = format_diff(old, reward, self.inputs) if old is not None else "first version"
        meta = {"step": self.step, "parent": parent, "author": author, "fit": fit, "changes": changes, **metadata}
        if self.session is not None:
            self.session.save_reward_version(version, reward, self.inputs, source, **meta)
        for w in self.reward_wrappers:
            # Before the first tree the bonus was 0 and its statistics say so; start them over.
            w.set_reward(reward, version, reset_statistics=old is None)
        refit_bonus = self.method.symbolic_bonus and self.config.bonus_statistics == "refit"
        refit_explanations = self.method.explanations and self.config.explanation_statistics == "refit"
        if refit_bonus or refit_explanations:
            x = self._latest_inputs()
            if refit_bonus:
                self._estimate_bonus_statistics(reward, x)
            if refit_explanations:
                self._restart_explanation_statistics(reward, x)
        for r in self.recorders:
            r.reward_version = version
        self.version, self.reward, self.fit = version, reward, fit
        self._trees[version] = reward
        infix = to_infix(as_tree(reward), self.inputs)
        if self.session is not None:
            self.session.append_event("reward_version", version=version, source=source, author=author,
                                      step=self.step, changes=changes)
        if self._recording is not None:
            summary = " ".join(f"{k}={v:.4g}" for k, v in fit.items() if v is not None)
            self._recording.reward_version(self.step, version, source, infix, as_tree(reward).prefix(), summary)
            for record in metadata.get("edits") or ():
                self._recording.event(self.step, f"edit by {record.get('author') or author or '?'}: {record.get('kind')} "
                                      f"{record.get('target')} {record.get('path')}: {record.get('before')} → "
                                      f"{record.get('after')}")
        self._emit(NewRewardVersion(version, self.step, reward, infix, source, parent, changes, fit, author,
                                    {"source": source, **meta}))
        if self.stage == "agent":
            self._set_stage("agent", f"training {self.method.label} with reward version {version} ({source})")

    # -- stages 1 and 2 --------------------------------------------------------------------

    def _collect_warmup(self) -> None:
        """Run the initial policy for ``warmup_steps`` to fill the policy buffer."""
        obs = self.venv.reset()
        for _ in range(math.ceil(self.config.warmup_steps / self.config.n_envs)):
            action, _ = self.model.predict(obs, deterministic=False)
            obs, _, _, _ = self.venv.step(action)
            if self._poll_stop():
                break
        self._drain_transitions()
        for r in self.recorders:
            r.drain_rollouts()
        # SB3's learn() resets the environments itself; a fresh reset then is harmless.
        self.model._last_obs = None

    def _drain_transitions(self) -> None:
        if self.buffer is None:
            return
        for r in self.recorders:
            rows = r.drain_transitions()
            if rows.size:
                obs_dim = self.buffer.obs_dim
                self.buffer.add(rows[:, :obs_dim], rows[:, obs_dim:])

    def _train_discriminator(self, rounds: int) -> dict[str, float]:
        assert self.expert_cost is not None and self.buffer is not None
        stats = []
        for _ in range(rounds):
            stats.append(self.expert_cost.train_round(self.buffer))
            if self._poll_stop():
                break
        if not stats:
            return {}
        last = stats[-1]
        return {"discriminator_loss": last.loss, "discriminator_accuracy": last.accuracy,
                "expert_cost_expert": last.expert_cost, "expert_cost_agent": last.agent_cost}

    def _refit(self, first: bool) -> bool:
        """Stages 1 and 2, then the swap; ``False`` when the tree in force was kept instead
        (:attr:`TrainConfig.swap_margin`)."""
        cfg = self.config
        assert self.expert_cost is not None and self.buffer is not None
        self._set_stage("expert cost", "training the discriminator on expert and agent transitions")
        self._train_discriminator(cfg.discriminator_rounds if first else cfg.refit_rounds)
        if self._stop:
            return False
        n = min(cfg.dataset_size, self.expert_cost.expert_obs.shape[0], len(self.buffer))
        self.dataset = build_cost_dataset(self.expert_cost, self.buffer, n, seed=cfg.seed + self.version)
        # An iteration budget replaces the seconds (see TrainConfig.discovery_iterations).
        iterations = cfg.discovery_iterations if first else cfg.refit_iterations
        seconds = cfg.discovery_seconds if first else cfg.refit_seconds
        budget = seconds if iterations is None else math.inf
        if self.method.tree_source == "genetic_programming":
            self._set_stage("discovery", "genetic programming (gplearn)", 0.0)
            from iil_studio.discovery.genetic_programming import fit_genetic_program

            result = fit_genetic_program(self.dataset, budget, seed=cfg.seed + self.version,
                                         max_generations=iterations)
            if self.session is not None:
                self.session.save_cost_dataset(self.dataset.X, self.dataset.cost, self.version + 1)
            self._install(result.tree, "genetic_programming")
            return True
        self._set_stage("discovery", "fitting the reward tree to the expert cost" if first
                        else f"fine-tuning the generators from version {self.version}", 0.0)
        # The inputs are (s, a) with the observation first, so its length marks the state's leaves.
        n_inputs = self.buffer.obs_dim if cfg.reward_inputs == "state" else None
        dcfg = DiscoveryConfig(mode=cfg.discovery_mode, budget_seconds=budget, seed=cfg.seed + self.version,
                               n_inputs=n_inputs)
        search = self.discovery
        if search is None:
            search = Discovery(self.dataset, dcfg, warm_start=self.reward)
        else:
            try:
                search.retarget(self.dataset, self.reward)
            except DiscoveryError:
                # An edit the generators cannot emit (a typed constant): start them on it.
                search = Discovery(self.dataset, dcfg, warm_start=self.reward)
        self.discovery = search
        it0, t0 = search.iteration, search.elapsed

        def progress(p: Progress) -> bool:
            done = (p.iteration - it0) / iterations if iterations is not None else (p.elapsed - t0) / budget
            self._emit(StageChanged("discovery", self.step, f"iteration {p.iteration}, best R {p.best_r:.4f}",
                                    min(1.0, done)))
            return not self._poll_stop()

        # The search starts from the tree in force, scored on the new data.
        in_force, in_force_r = search.best, search.best_r
        search.run(budget, iterations, progress)
        if self._stop:
            # An interrupted search is not a refit: nothing is stored, the tree in force stays.
            return False
        keep = not first and cfg.swap_margin > 0 and search.best_r < in_force_r + cfg.swap_margin
        orders: dict[str, float | None] = {}
        if not keep and not first and cfg.order_gate:
            found, held = self._agent_order(search.best), self._agent_order(in_force)
            keep = order_gate_refuses(found, held)
            orders = {"found_order": found, "kept_order": held} if keep else {}
        if self.session is not None:
            self.session.save_cost_dataset(self.dataset.X, self.dataset.cost, self.version + (0 if keep else 1))
        if keep:
            self._keep(search, in_force, in_force_r, search.iteration - it0, **orders)
            return False
        best = search.best
        note = ""
        if self.locks and not first:
            best, note = self._apply_locks(best)
        # The search's R of the new tree and of the one it replaces, on the same data: what
        # the swap bought (``bench_refit_stability.py`` reads them).
        gain = {} if first else {"search_r": search.best_r, "search_r_replaced": in_force_r}
        self._install(best, "discovery" if first else "refit", iterations=search.iteration - it0,
                      search_seconds=round(search.elapsed - t0, 2), locked=self.lock_keys(), note=note, **gain)
        return True

    def _keep(self, search: Discovery, kept: Reward, kept_r: float, iterations: int, **orders: float | None) -> None:
        """A refit whose best tree does not beat the tree in force by ``swap_margin``, or
        (with ``orders``: the two trees' ``agent_order``) that :attr:`TrainConfig.order_gate`
        refuses: the tree in force stays (no new version) and the search goes on from it,
        so the next refit does not refit the generators to it first."""
        found_r = search.best_r
        search.best, search.best_r = kept, kept_r
        self.fit = self._fit_figures(self.reward)
        if orders:
            held = orders["kept_order"]
            why = (f"it orders the agent's rows against the cost (rank agreement {orders['found_order']:+.3f}, "
                   f"the tree in force {'none' if held is None else f'{held:+.3f}'})")
        else:
            why = f"under the margin {self.config.swap_margin:g}"
        text = f"refit kept version {self.version}: the search's best R {found_r:.4f} against {kept_r:.4f} in force, {why}"
        if self.session is not None:
            self.session.append_event("refit_kept", version=self.version, step=self.step, found_r=found_r,
                                      kept_r=kept_r, margin=self.config.swap_margin, iterations=iterations,
                                      reason="agent_order" if orders else "margin", **orders)
        if self._recording is not None:
            self._recording.event(self.step, text)
        self._emit(StageChanged("discovery", self.step, text, 1.0))

    def lock_keys(self) -> list[str]:
        """The locked constants as ``"target/path"`` keys."""
        return [f"{t}/{p}" for t, p in self.locks]

    def _apply_locks(self, found: Reward) -> tuple[Reward, str]:
        """Keep the constants a person locked: set each locked node of the refit tree back
        to the locked value. A refit that removed a locked node is not taken: the tree in
        force stays (the note says so)."""
        from iil_studio.symbolic.edits import constant_at, set_constant

        assert self.reward is not None
        out = found
        for target, path in self.locks:
            want = constant_at(self.reward, f"{target}/{path}")  # a constant: checked when locked
            if want is None or constant_at(out, f"{target}/{path}") is None:
                return self.reward, (f"the refit removed locked constant {target}/{path}; "
                                     f"the edited tree stays in force")
            out = set_constant(out, target, path, want, inputs=self.inputs).reward
        return out, f"locked constants kept: {', '.join(self.lock_keys())}"

    # -- stage 3 bookkeeping ---------------------------------------------------------------

    def _after_rollout(self) -> None:
        cfg = self.config
        step = self.step
        for r in self.recorders:
            r.training_step = step
        self._drain_transitions()
        rollouts = self.recorders[0].drain_rollouts()
        if step < self._next_metrics:
            return
        extra: dict[str, float] = {}
        self._epoch += 1
        self._next_metrics = step + cfg.epoch_steps
        if self.method.gail_reward:
            extra = self._train_discriminator(cfg.refit_rounds)
            cost = self.expert_cost.step_cost()
            for w in self.gail_wrappers:
                w.set_cost(cost)
        self._log_metrics(extra)
        self._apply_beta()  # after the row, which names the weight that paid this epoch
        if rollouts and cfg.snapshot_every and self._epoch >= self._next_snapshot:
            self._next_snapshot = self._epoch + cfg.snapshot_every
            self._snapshot(rollouts[-1])
        if cfg.checkpoint_every and self._epoch >= self._next_checkpoint:
            self._next_checkpoint = self._epoch + cfg.checkpoint_every
            self.save_checkpoint()
        if self.method.needs_tree and self._epoch >= self._next_refit and step < cfg.steps:
            self._next_refit = self._epoch + cfg.refit_every
            kept = not self._refit(first=False)
            if not self._stop:
                self._set_stage("agent", f"training {self.method.label} with reward version {self.version}"
                                + (" (the refit kept it: no tree better by the swap margin)" if kept else ""))
        self._epoch_t0 = time.perf_counter()
        self._epoch_step0 = self.step
        # Commands sent by listeners of this epoch's events act before the next step.
        self._drain_commands()
        self._wait_while_paused()

    def _apply_beta(self) -> None:
        """The schedule's bonus weight at this step, in every environment (no schedule: nothing)."""
        if self.config.beta_final is None or not self.method.symbolic_bonus:
            return
        beta = self.config.beta_at(self.step)
        for w in self.reward_wrappers:
            w.beta = beta

    def _log_metrics(self, extra: dict[str, float]) -> None:
        step = self.step
        elapsed = time.perf_counter() - self._epoch_t0
        episodes = [r for rec in self.recorders for r in rec.episode_summaries()]
        values: dict[str, Any] = {
            # The version in force at the epoch's end, and every version that paid a bonus in
            # it (a swap mid-epoch splits its steps between two).
            "step": step, "epoch": self._epoch, "reward_version": self.version,
            "reward_versions": sorted(self._epoch_versions or {self.version}),
            "fps": (step - self._epoch_step0) / elapsed if elapsed > 0 else None,
            "episodes": sum(rec.episodes for rec in self.recorders),
        }
        if self.config.beta_final is not None and self.method.symbolic_bonus:
            values["beta"] = self.reward_wrappers[0].beta
        if episodes:
            values["task_return"] = float(np.mean([e[0] for e in episodes]))
            values["dense_return"] = float(np.mean([e[1] for e in episodes]))
            values["episode_length"] = float(np.mean([e[2] for e in episodes]))
        if self._episode_returns:
            values["augmented_return"] = float(np.mean(self._episode_returns))
            self._episode_returns = []
        values.update(self.fit)
        values.update(self._update_diagnostics())
        if self.reward_wrappers:
            values["bonus_std"] = self.reward_wrappers[0].bonus_std
            values["guarded_rewards"] = sum(w.guarded_rewards for w in self.reward_wrappers)
        values.update(extra)
        self._epoch_versions = set()
        if self.session is not None:
            self.session.append_metrics(values)
        if self._recording is not None:
            self._recording.metrics(step, values)
        self._emit(Metrics(step, values))

    def _update_diagnostics(self) -> dict[str, float]:
        # SB3 records each update's diagnostics (approx_kl, clip_fraction, entropy_loss,
        # value_loss, explained_variance, std, ...) in its logger and clears them at the dump
        # that follows the next rollout; at a rollout's end they are still there, so this
        # epoch's row carries the update made on the rollout before it: what a fall in the
        # return can be read against.
        logger = getattr(self.model, "_logger", None)
        logged = getattr(logger, "name_to_value", None) or {}
        return {name: float(v) for name, v in logged.items()
                if name.startswith("train/") and isinstance(v, int | float | np.number) and not isinstance(v, bool)
                and math.isfinite(float(v))}

    def node_values(self, rollout: Rollout) -> tuple[np.ndarray | None, np.ndarray | None, tuple[str, ...]]:
        """A rollout's b per step, each step's from the version in force when it ran (NaN
        where none was), and the explanation channels (C, T) of the current tree (NaN on
        the steps of an earlier version: its nodes are not these channels)."""
        if self.reward is None:
            return None, None, ()
        tree = as_tree(self.reward)
        values = BatchEvaluator(rollout.X).node_values(tree)
        idx = list(explanation_indices(tree))
        names = tuple(format_path(p) for p in explanation_paths(tree))
        bonus, channels = values[0].astype(np.float64), values[idx].astype(np.float64)
        versions = np.asarray(rollout.reward_version)
        earlier = versions != self.version
        if earlier.any():  # an episode that spans a swap
            bonus[earlier] = channels[:, earlier] = np.nan
            for v in np.unique(versions[earlier]):
                reward = self._trees.get(int(v))
                if reward is not None:
                    at = versions == v
                    bonus[at] = BatchEvaluator(rollout.X[at]).node_values(as_tree(reward))[0]
        return bonus, channels, names

    def _snapshot(self, rollout: Rollout) -> None:
        bonus, channels, names = self.node_values(rollout)
        path = None
        if self.session is not None:
            path = self.session.rollout_folder / f"step-{rollout.step:09d}.npz"
            n = 1
            while path.exists():  # never replace a stored snapshot
                n += 1
                path = self.session.rollout_folder / f"step-{rollout.step:09d}-{n}.npz"
            path = rollout.save(path)
        if self._recording is not None:
            self._recording.rollout(rollout, self.mj_model, bonus, channels, names)
        self._emit(RolloutSnapshot(rollout, bonus, channels, names, path))

    # -- checkpoints -----------------------------------------------------------------------

    def save_checkpoint(self) -> Path | None:
        """Write a resumable checkpoint into the session (nothing without one)."""
        if self.session is None:
            return None
        s = self.session
        tmp = s.new_checkpoint_folder()
        self.model.save(tmp / "agent.zip")
        self.venv.save(str(tmp / "vecnormalize.pkl"))
        if self.expert_cost is not None:
            torch.save(self.expert_cost.state_dict(), tmp / "expert_cost.pt")
        if self.buffer is not None:
            np.savez(tmp / "policy_buffer.npz", **self.buffer.state_dict())
        if self.discovery is not None:
            self.discovery.save_state(tmp / "discovery.pt")
        state = {
            "step": self.step, "epoch": self._epoch, "version": self.version, "next_refit": self._next_refit,
            "next_metrics": self._next_metrics, "next_snapshot": self._next_snapshot,
            "next_checkpoint": self._next_checkpoint, "locks": [list(k) for k in self.locks],
            "bonus_statistics": [w.get_statistics() for w in self.reward_wrappers],
            "reward_statistics": [_normalizer_state(n) for n in self.reward_normalizers],
            "episodes": [r.episodes for r in self.recorders],
            "setup_done": self._setup_done,
            # What a resume must find: a missing file would otherwise start that part afresh.
            "files": sorted(p.name for p in tmp.iterdir()),
        }
        (tmp / "state.json").write_text(json.dumps(state, indent=2))
        path = s.commit_checkpoint(tmp)
        s.update(step=self.step)
        self._emit(CheckpointSaved(self.step, path))
        return path

    def _load_checkpoint(self) -> None:
        assert self.session is not None
        ck = self.session.checkpoint
        with self._checkpoint_file("state.json") as path:
            state = json.loads(path.read_text())
            counters = {k: int(state[k]) for k in ("step", "epoch", "next_refit", "next_metrics", "next_snapshot",
                                                   "next_checkpoint")}
            missing = [name for name in state.get("files", ()) if not (ck / name).exists()]
            if missing:
                raise TrainingError(f"session {self.session.name}: the checkpoint lacks {', '.join(missing)} "
                                    f"(in {ck}); nothing was changed")
            # Checkpoints before this key existed: any past step 0 had ended stages 1-2.
            setup_done = state.get("setup_done", counters["step"] > 0)
        if not setup_done:
            # A stop during the warm-up or the first discovery: what they left (part of a
            # warm-up, a half-trained discriminator) is not resumed but made again from the
            # start, as an uninterrupted run makes it; restoring it would add a second warm-up
            # to the buffer. Versions stored meanwhile (an edit) stay, the newest in force.
            self._adopt_latest_version()
            return
        self._setup_done = True
        inner = self.venv.venv
        with self._checkpoint_file("vecnormalize.pkl") as path:
            self.venv = VecNormalize.load(str(path), inner)
        with self._checkpoint_file("agent.zip") as path:
            self.model = ALGORITHMS[self.config.algo].load(path, env=self.venv, device="cpu")
        if self.expert_cost is not None and (ck / "expert_cost.pt").exists():
            with self._checkpoint_file("expert_cost.pt") as path:
                self.expert_cost.load_state_dict(torch.load(path, weights_only=True))
        if self.buffer is not None and (ck / "policy_buffer.npz").exists():
            with self._checkpoint_file("policy_buffer.npz") as path, np.load(path, allow_pickle=False) as z:
                self.buffer.load_state_dict({k: z[k] for k in z.files})
        for w, stats in zip(self.reward_wrappers, state.get("bonus_statistics", [])):
            w.set_statistics(stats)
        for n, stats in zip(self.reward_normalizers, state.get("reward_statistics", [])):
            _set_normalizer_state(n, stats)
        self._epoch = counters["epoch"]
        self._next_refit = counters["next_refit"]
        self._next_metrics = counters["next_metrics"]
        self._next_snapshot = counters["next_snapshot"]
        self._next_checkpoint = counters["next_checkpoint"]
        self.locks = [(str(t), str(p)) for t, p in state.get("locks", [])]
        for r, episodes in zip(self.recorders, state.get("episodes", [])):
            r.episodes = episodes
            r.training_step = counters["step"]
        self._adopt_latest_version()
        if self.expert_cost is not None and self.buffer is not None and len(self.buffer):
            n = min(self.config.dataset_size, self.expert_cost.expert_obs.shape[0], len(self.buffer))
            self.dataset = build_cost_dataset(self.expert_cost, self.buffer, n, seed=self.config.seed + self.version)
            if (ck / "discovery.pt").exists():
                with self._checkpoint_file("discovery.pt") as path:
                    self.discovery = Discovery.load_state(path, self.dataset)

    @contextlib.contextmanager
    def _checkpoint_file(self, name: str) -> Iterator[Path]:
        """Yield the path of one checkpoint file; whatever reading it raises (each library
        raises its own types for a damaged file) becomes a :class:`TrainingError` naming it."""
        assert self.session is not None
        try:
            yield self.session.checkpoint / name
        except TrainingError:
            raise
        except Exception as exc:
            raise TrainingError(f"session {self.session.name}: checkpoint file {name} is unreadable "
                                f"({type(exc).__name__}: {str(exc)[:300]})") from None

    def _adopt_latest_version(self) -> None:
        """Put the session's newest stored reward in force. The stored versions are the
        truth: a version written after the checkpoint (an edit) is still the one in force."""
        assert self.session is not None
        latest = self.session.latest_reward()
        if latest is None:
            return
        self.version = latest.version
        self.reward = latest.reward
        self._trees[latest.version] = latest.reward
        for w in self.reward_wrappers:
            w.set_reward(latest.reward, latest.version)
        for r in self.recorders:
            r.reward_version = latest.version
        self.fit = dict(latest.metadata.get("fit") or {})

    # -- running ---------------------------------------------------------------------------

    @classmethod
    def resume(cls, session: Session, steps: int | None = None) -> TrainingLoop:
        """A loop that continues ``session`` from its latest checkpoint.

        :param session: a session written by an earlier run.
        :param steps: a new total step budget (default: the stored one).
        """
        session.acquire()  # before anything is read: another process may be writing it
        try:
            config = TrainConfig.from_dict(session.config)
            new_budget = steps is not None and steps != config.steps
            if new_budget:
                config = TrainConfig.from_dict({**config.to_dict(), "steps": int(steps)})
            loop = cls(config, session)
            session.recover_checkpoint()
            if session.has_checkpoint():
                loop._load_checkpoint()
            elif isinstance(session.data.get("step"), int) and session.data["step"] > 0:
                raise TrainingError(
                    f"session {session.name} has trained {session.data['step']} steps but has no complete checkpoint "
                    f"({session.checkpoint / 'state.json'} is missing); it is not started over, nothing was changed")
            else:
                # Stopped before its first checkpoint: start over, numbering versions after the
                # stored ones (the first discovery then starts from the newest of them).
                loop._adopt_latest_version()
            session.check_metrics()
            if new_budget and config.steps < loop.step:
                raise TrainingError(f"session {session.name} has trained {loop.step} steps; a budget of "
                                    f"{config.steps} would end it before where it is (nothing was changed)")
            if new_budget:
                # Stored only once the checkpoint has loaded: a resume that fails changes nothing.
                session.update(config=config.to_dict())
            # Epochs logged after that checkpoint by a process that then died are trained again.
            discarded = session.discard_metrics_after(loop.step)
            # Versions stored after the checkpoint stay (an edit must not be lost), the newest
            # in force; the event says which, since their ``step`` lies past where training resumes.
            later = [v.version for v in session.reward_versions()
                     if isinstance(v.metadata.get("step"), int) and v.metadata["step"] > loop.step]
            restart = session.has_checkpoint() and not loop._setup_done
            # Other code than the session was created with (or a session from before the
            # code was recorded): the event names it, since the steps from here ran on it.
            software = code_provenance()
            other_code = software != session.data.get("software")
            if discarded or later or restart or other_code:
                session.append_event("resume", step=loop.step, discarded_metrics=discarded,
                                     versions_after_checkpoint=later, stages_restarted=restart,
                                     **({"software": software} if other_code else {}))
            if discarded:
                # The recording's earlier parts cannot be cut: the viewer shows both curves
                # past this step, so the new part says which of them was trained again.
                loop._resume_note = (f"resumed from the checkpoint at step {loop.step}: the {discarded} epochs "
                                     "logged after it by the process that died are trained again (their rows "
                                     "are in metrics-discarded.jsonl); from here on, this part's values count")
        except BaseException:
            session.release()
            raise
        return loop

    def run(self) -> str:
        """Train until the budget is spent (``"done"``) or a stop arrives (``"stopped"``)."""
        from iil_studio.training.recording import SessionRecording

        cfg = self.config
        if self.session is not None:
            self.session.acquire()
            self._recording = SessionRecording(self.session.new_recording_part(), self.session.recording_id)
            if self._resume_note:
                self._recording.event(self.step, self._resume_note, "WARN")
            self.session.update(status="running")
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # small MLPs: one thread is fastest and leaves a core to the rest
        try:
            self._drain_commands()
            if not self._setup_done and not self._stop:
                if cfg.uses_expert:
                    self._set_stage("expert cost", f"running the initial policy for {cfg.warmup_steps} steps")
                    self._collect_warmup()
                    if self.method.gail_reward and not self._stop:
                        self._train_discriminator(cfg.discriminator_rounds)
                        cost = self.expert_cost.step_cost()
                        for w in self.gail_wrappers:
                            w.set_cost(cost)
                    elif not self._stop:
                        self._refit(first=True)
                self._next_refit = cfg.refit_every
                self._setup_done = not self._stop
            elif self.method.gail_reward and self.expert_cost is not None:
                cost = self.expert_cost.step_cost()
                for w in self.gail_wrappers:
                    w.set_cost(cost)
            remaining = cfg.steps - self.step
            if remaining > 0 and not self._stop:
                self._set_stage("agent", f"training {self.method.label}"
                                + (f" with reward version {self.version}" if self.version else ""))
                # Commands held during stages 1 and 2 act before the first agent step.
                self._between_steps()
            if remaining > 0 and not self._stop:
                self._apply_beta()  # a resumed run continues its schedule where it stopped
                self._epoch_t0, self._epoch_step0 = time.perf_counter(), self.step
                self.model.learn(remaining, callback=_Callback(self), reset_num_timesteps=False, progress_bar=False)
            reason = "stopped" if self._stop else "done"
            self._ended = True
            self._finish_commands()
            self.save_checkpoint()
            self._set_stage("stopped" if self._stop else "finished")
            if self.session is not None:
                self.session.update(status=reason, step=self.step)
            self._emit(Finished(reason, self.step))
            return reason
        except BaseException as exc:
            self._ended = True
            if self.session is not None:
                with contextlib.suppress(Exception):  # the error being raised says more than this one
                    self.session.update(status="failed", error=f"{type(exc).__name__}: {exc}")
            raise
        finally:
            torch.set_num_threads(threads)
            if self._recording is not None:
                self._recording.close()
                self._recording = None
            if self.session is not None:
                self.session.release()
