"""Rollouts: what the agent did, kept for the policy buffer, for people and for replay.

:class:`RolloutRecorder` is a Gymnasium wrapper that sits right above the task environment
(below the symbolic reward) and keeps, for every step, the tree's input row ``(s_t, a_t)``
— the raw observation the action was taken in, then the action — and, for the current
episode, the MuJoCo pose (``qpos``, ``qvel``) before each step. The training loop drains the
input rows into the policy buffer of stage 1 and turns finished episodes into
:class:`Rollout` snapshots: the Studio replays them in its 3D scene, evaluates the reward
tree on their rows frame by frame, and the session keeps them as ``.npz`` files.

A rollout stores poses, not rendered frames: 1000 Hopper steps are about 140 kB, and the
scene (or :func:`body_positions`, for the Rerun recording) draws them at any size.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.files import read_npz

__all__ = ["ROLLOUT_FORMAT", "Rollout", "RolloutError", "RolloutRecorder", "body_positions", "load_rollout"]

#: ``"format"`` of a rollout file's metadata.
ROLLOUT_FORMAT = "iil-studio/rollout"
_FORMAT_VERSION = 1
_ARRAYS = ("qpos", "qvel", "X", "task_reward", "dense_reward", "reward_version")


class RolloutError(RewardError):
    """A rollout file or array that cannot be used."""


@dataclass
class Rollout:
    """One finished episode.

    :param env_id: the task it ran in.
    :param qpos: (T + 1, nq) generalised positions, before each step and after the last.
    :param qvel: (T + 1, nv) generalised velocities, likewise.
    :param X: (T, q) the reward tree's inputs ``(s_t, a_t)`` of each step.
    :param task_reward: (T,) the task's (possibly sparse) reward of each step.
    :param dense_reward: (T,) the dense reward of the base environment.
    :param reward_version: (T,) version of the reward tree in force at each step (0: none).
    :param step: the training step at which the episode ended.
    :param episode: its number among the run's episodes (from 1).
    :param terminated: it ended by termination (a fall), not by the time limit.
    :param metadata: free JSON-able data.
    """

    env_id: str
    qpos: np.ndarray
    qvel: np.ndarray
    X: np.ndarray
    task_reward: np.ndarray
    dense_reward: np.ndarray
    reward_version: np.ndarray
    step: int = 0
    episode: int = 0
    terminated: bool = False
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in _ARRAYS:
            arr = getattr(self, name)
            if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
                raise RolloutError(f"rollout {name} must hold real numbers, got dtype {arr.dtype}")
        t = self.X.shape[0] if self.X.ndim == 2 else -1
        if t < 1:
            raise RolloutError(f"a rollout needs (T, q) inputs with T >= 1, got shape {self.X.shape}")
        for name, arr, rows in (("qpos", self.qpos, t + 1), ("qvel", self.qvel, t + 1)):
            if arr.ndim != 2 or arr.shape[0] != rows:
                raise RolloutError(f"rollout {name} must have {rows} rows (T + 1), got shape {arr.shape}")
        for name in ("task_reward", "dense_reward", "reward_version"):
            arr = getattr(self, name)
            if arr.shape != (t,):
                raise RolloutError(f"rollout {name} must have shape ({t},), got {arr.shape}")
        for name in ("qpos", "qvel", "X", "task_reward", "dense_reward"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise RolloutError(f"rollout {name} holds NaN or inf")

    @property
    def length(self) -> int:
        """Steps T."""
        return int(self.X.shape[0])

    @property
    def task_return(self) -> float:
        """Sum of the task reward."""
        return float(self.task_reward.sum())

    @property
    def dense_return(self) -> float:
        """Sum of the dense reward."""
        return float(self.dense_reward.sum())

    def save(self, path: str | Path) -> Path:
        """Write the rollout as a compressed ``.npz`` with JSON metadata; returns the path."""
        path = Path(path)
        meta = {
            "format": ROLLOUT_FORMAT, "format_version": _FORMAT_VERSION, "env_id": self.env_id,
            "step": int(self.step), "episode": int(self.episode), "terminated": bool(self.terminated),
            "metadata": self.metadata,
        }
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:
            np.savez_compressed(f, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
                                **{k: getattr(self, k) for k in _ARRAYS})
        tmp.replace(path)
        return path


def load_rollout(path: str | Path) -> Rollout:
    """Read a file written by :meth:`Rollout.save`.

    :raises RolloutError: naming the file and the problem, for a missing, foreign or
        damaged file.
    """
    path = Path(path)
    where = f"rollout file {path}"
    if not path.is_file():
        raise RolloutError(f"{where}: {'is a folder' if path.is_dir() else 'no such file'}")
    arrays = read_npz(path, RolloutError, where)
    try:
        meta = json.loads(arrays.pop("meta").tobytes().decode())
    except (KeyError, UnicodeDecodeError, json.JSONDecodeError):
        raise RolloutError(f"{where}: no valid metadata; not an iIL Studio rollout") from None
    if not isinstance(meta, dict) or meta.get("format") != ROLLOUT_FORMAT:
        raise RolloutError(f"{where}: not an iIL Studio rollout")
    if not isinstance(meta.get("format_version"), int) or meta["format_version"] > _FORMAT_VERSION:
        raise RolloutError(f"{where}: format version {meta.get('format_version')!r} is newer than this iIL Studio reads")
    for key, kind in (("env_id", str), ("step", int), ("episode", int), ("terminated", bool)):
        if not isinstance(meta.get(key), kind):
            raise RolloutError(f"{where}: metadata {key!r} is {'missing' if key not in meta else f'not a {kind.__name__}'}")
    if not isinstance(meta.get("metadata", {}), dict):
        raise RolloutError(f"{where}: metadata 'metadata' is not a JSON object")
    missing = [k for k in _ARRAYS if k not in arrays]
    if missing:
        raise RolloutError(f"{where}: missing array(s) {', '.join(missing)}")
    try:
        return Rollout(meta["env_id"], *(arrays[k] for k in _ARRAYS), step=meta["step"], episode=meta["episode"],
                       terminated=meta["terminated"], metadata=meta.get("metadata", {}))
    except RolloutError as exc:
        raise RolloutError(f"{where}: {exc}") from None


class RolloutRecorder(gym.Wrapper):
    """Keep every step's tree inputs and the current episode's poses.

    Wrap the task environment directly (it reads ``env.unwrapped.data`` for the pose, so it
    needs a MuJoCo environment). The wrapper changes nothing the agent sees.

    :param env: a Gymnasium MuJoCo task.
    :param env_id: the task id, stored in each :class:`Rollout`.
    :param keep_poses: record ``qpos``/``qvel`` (off: only the policy-buffer rows).
    """

    def __init__(self, env: gym.Env, env_id: str = "", *, keep_poses: bool = True) -> None:
        super().__init__(env)
        self.env_id = env_id or (env.spec.id if env.spec else "")
        self.keep_poses = keep_poses
        #: The reward version the loop has put in force; stored with every step.
        self.reward_version = 0
        #: Set by the training loop to the current training step, stored in each rollout.
        self.training_step = 0
        self._data = getattr(env.unwrapped, "data", None)
        if keep_poses and self._data is None:
            raise RolloutError(f"{self.env_id}: RolloutRecorder(keep_poses=True) needs a MuJoCo environment")
        self._obs: np.ndarray | None = None
        self._pending: list[np.ndarray] = []
        self._episodes = 0
        self._finished: list[Rollout] = []
        self._summaries: list[tuple[float, float, int]] = []
        self._clear_episode()

    def _clear_episode(self) -> None:
        self._rows: list[np.ndarray] = []
        self._qpos: list[np.ndarray] = []
        self._qvel: list[np.ndarray] = []
        self._task: list[float] = []
        self._dense: list[float] = []
        self._versions: list[int] = []

    def _pose(self) -> None:
        if self.keep_poses:
            self._qpos.append(self._data.qpos.copy())
            self._qvel.append(self._data.qvel.copy())

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset the task and start a new episode record."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = np.asarray(obs, dtype=np.float64).ravel()
        self._clear_episode()
        self._pose()
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the task, recording ``(s_t, a_t)``, the rewards and the pose after the step."""
        row = np.concatenate((self._obs, np.asarray(action, dtype=np.float64).ravel()))
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._pending.append(row)
        self._rows.append(row)
        self._task.append(float(reward))
        self._dense.append(float(info.get("task_reward_dense", reward)))
        self._versions.append(self.reward_version)
        self._obs = np.asarray(obs, dtype=np.float64).ravel()
        self._pose()
        if terminated or truncated:
            self._episodes += 1
            self._summaries.append((float(np.sum(self._task)), float(np.sum(self._dense)), len(self._task)))
            if self.keep_poses:
                self._finished.append(self._rollout(bool(terminated)))
                del self._finished[:-4]  # only the newest few are ever shown
        return obs, reward, terminated, truncated, info

    def _rollout(self, terminated: bool) -> Rollout:
        return Rollout(
            self.env_id, np.array(self._qpos), np.array(self._qvel), np.array(self._rows),
            np.array(self._task), np.array(self._dense), np.array(self._versions, dtype=np.int64),
            step=self.training_step, episode=self._episodes, terminated=terminated,
        )

    @property
    def episodes(self) -> int:
        """Episodes finished so far (set from a checkpoint when a session resumes)."""
        return self._episodes

    @episodes.setter
    def episodes(self, value: int) -> None:
        self._episodes = int(value)

    def drain_transitions(self) -> np.ndarray:
        """The ``(s_t, a_t)`` rows recorded since the last call, (N, q) float64."""
        rows = np.array(self._pending) if self._pending else np.zeros((0, 0))
        self._pending = []
        return rows

    def episode_summaries(self) -> list[tuple[float, float, int]]:
        """(task return, dense return, length) of each episode finished since the last call."""
        out, self._summaries = self._summaries, []
        return out

    def drain_rollouts(self) -> list[Rollout]:
        """The episodes finished since the last call (at most the newest four), oldest first."""
        out, self._finished = self._finished, []
        return out


def body_positions(model: Any, qpos: np.ndarray) -> np.ndarray:
    """World positions of every body for each pose: (T, nbody, 3), by forward kinematics.

    :param model: the task's ``mujoco.MjModel``.
    :param qpos: (T, nq) generalised positions.
    """
    import mujoco

    data = mujoco.MjData(model)
    out = np.empty((qpos.shape[0], model.nbody, 3))
    for i, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        out[i] = data.xpos
    return out
