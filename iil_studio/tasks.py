"""The MuJoCo tasks iIL Studio knows, with human names for their inputs and sparse variants.

A reward tree reads ``greater_than(torso_height, 1.2)`` rather than
``greater_than(s0, 1.2)`` because every task names each entry of its observation and
action. Names follow the Gymnasium v5 documentation of each environment (the tables
"Observation Space" and "Action Space" in ``gymnasium/envs/mujoco/*_v5.py``); the action
names follow the actuator order of each model's XML, which for Ant is not the joint order.

Tasks are the five Gymnasium v5 environments ``Hopper-v5``, ``HalfCheetah-v5``,
``Walker2d-v5``, ``Ant-v5`` (the paper's MuJoCo suite) and ``InvertedPendulum-v5`` (for fast
tests), plus sparse-reward variants of the four locomotion tasks, registered with
Gymnasium when this module is imported:

``iil_studio/<Name>Delayed-v0``
    :class:`DelayedReward`: the summed dense task reward is paid every ``k`` steps
    (``k=20`` by default) and the remainder on the last step of an episode, so an episode's
    return equals the dense return.
``iil_studio/<Name>Milestone-v0``
    :class:`MilestoneReward`: reward 1 each time the forward progress ``x − x_reset``
    crosses the next multiple of ``spacing``. Spacings (:data:`MILESTONE_SPACING`) are 1 m
    for Hopper and Walker2d and 5 m for HalfCheetah and Ant: an episode of those two lasts
    50 simulated seconds against 8 (``dt`` 0.05 s against 0.008 s, 1000 steps each), so a
    body moving at the same speed earns about as many milestones per episode in each task.
``iil_studio/<Name>Sparse-v0``
    An alias of the delayed variant. Delayed rewards keep the episode return on the dense
    scale, so returns stay comparable with the dense-task returns the paper reports (e.g.
    Table 2) and with the delayed-MuJoCo benchmarks of the intrinsic-reward literature.

``gym.make(id, k=40)`` or ``gym.make(id, spacing=2.0)`` overrides the defaults; any other
keyword goes to the base environment. ``info["task_reward_dense"]`` always holds the dense
reward of the step. An id's time limit is its base environment's, and ``gym.make`` applies the
sparse wrapper (the spec's ``additional_wrappers``) outside its ``TimeLimit``, so the wrapper
sees every episode end, also under ``gym.make(id, max_episode_steps=N)``: the delayed
variants pay the remainder on the last step of any episode. (A ``TimeLimit`` put around the
wrapper by hand stays unseen by it; put it below, as :func:`sparse_env` does.)

Ant-v5 keeps Gymnasium's default observation (``include_cfrc_ext_in_observation=True``,
105 entries) so that ``gym.make("Ant-v5")``, a teacher and its demonstrations agree. The 78
contact entries are MuJoCo's ``cfrc_ext`` of the 13 bodies, clipped to the env's
``contact_force_range`` ((−1, 1) by default), named ``cfrc_ext_<body>_<component>`` with
components ``tx ty tz fx fy fz``: MuJoCo stores spatial vectors rotation first, so torque
comes before force (the Gymnasium table lists them the other way round; a body resting on
the floor carries its weight in component 5, ``fz``). The entries of the four hip bodies
(``front_left_leg``, ``front_right_leg``, ``back_leg``, ``right_back_leg``) stayed 0 over
3000 random-policy steps; the other bodies touch the ground at times.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal, SupportsFloat

import gymnasium as gym
from gymnasium.envs.registration import WrapperSpec

from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.tree import InputSpace

SparseKind = Literal["delayed", "milestone"]

#: Namespace of the sparse variants in Gymnasium's registry.
NAMESPACE = "iil_studio"

#: Default delay of :class:`DelayedReward`, in steps.
DEFAULT_DELAY = 20


class UnknownTaskError(RewardError):
    """An environment id iIL Studio has no task for."""


def _hinge_names(parts: tuple[str, ...], quantity: str) -> tuple[str, ...]:
    return tuple(f"{p}_{quantity}" for p in parts)


_HOPPER_JOINTS = ("thigh", "leg", "foot")
_CHEETAH_JOINTS = ("back_thigh", "back_shin", "back_foot", "front_thigh", "front_shin", "front_foot")
_WALKER_JOINTS = ("thigh", "leg", "foot", "left_thigh", "left_leg", "left_foot")
# Leg order of Ant's qpos/qvel (hip_1 … hip_4 in the XML); the docs call leg 3 "back left"
# (body back_leg) and leg 4 "back right" (body right_back_leg).
_ANT_LEGS = ("front_left", "front_right", "back_left", "back_right")
_ANT_JOINTS = tuple(f"{leg}_{j}" for leg in _ANT_LEGS for j in ("hip", "ankle"))
# Ant's actuators drive hip_4, ankle_4, hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3.
_ANT_ACTUATED = ("back_right_hip", "back_right_ankle", "front_left_hip", "front_left_ankle",
                 "front_right_hip", "front_right_ankle", "back_left_hip", "back_left_ankle")
# Bodies 1 … 13 of the model (the world body is left out in v5), with the docs' names for
# the unnamed lower-leg bodies.
_ANT_BODIES = ("torso", "front_left_leg", "aux_1", "ankle_1", "front_right_leg", "aux_2", "ankle_2",
               "back_leg", "aux_3", "ankle_3", "right_back_leg", "aux_4", "ankle_4")
_SPATIAL = ("tx", "ty", "tz", "fx", "fy", "fz")


def _planar_walker(root: str, joints: tuple[str, ...]) -> tuple[str, ...]:
    """qpos without x, then qvel, as Hopper, HalfCheetah and Walker2d lay them out."""
    return (
        f"{root}_height", f"{root}_angle", *_hinge_names(joints, "angle"),
        "forward_velocity", "vertical_velocity", f"{root}_angular_velocity",
        *_hinge_names(joints, "angular_velocity"),
    )


#: (observation names, action names) per Gymnasium environment id.
TASK_INPUTS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "Hopper-v5": (_planar_walker("torso", _HOPPER_JOINTS), _hinge_names(_HOPPER_JOINTS, "torque")),
    "HalfCheetah-v5": (_planar_walker("front_tip", _CHEETAH_JOINTS), _hinge_names(_CHEETAH_JOINTS, "torque")),
    "Walker2d-v5": (_planar_walker("torso", _WALKER_JOINTS), _hinge_names(_WALKER_JOINTS, "torque")),
    "Ant-v5": (
        (
            "torso_height", "torso_qw", "torso_qx", "torso_qy", "torso_qz", *_hinge_names(_ANT_JOINTS, "angle"),
            "forward_velocity", "lateral_velocity", "vertical_velocity",
            "torso_angular_velocity_x", "torso_angular_velocity_y", "torso_angular_velocity_z",
            *_hinge_names(_ANT_JOINTS, "angular_velocity"),
            *(f"cfrc_ext_{body}_{k}" for body in _ANT_BODIES for k in _SPATIAL),
        ),
        _hinge_names(_ANT_ACTUATED, "torque"),
    ),
    "InvertedPendulum-v5": (
        ("cart_position", "pole_angle", "cart_velocity", "pole_angular_velocity"),
        ("cart_force",),
    ),
}

#: Metres of forward progress per milestone of the ``Milestone`` variants.
MILESTONE_SPACING: dict[str, float] = {"Hopper-v5": 1.0, "HalfCheetah-v5": 5.0, "Walker2d-v5": 1.0, "Ant-v5": 5.0}

#: Environment steps a PPO teacher trains for by default (rl-baselines3-zoo's budgets for
#: the locomotion tasks; InvertedPendulum's teacher reaches 1000 within about 10^4 steps).
TEACHER_STEPS: dict[str, int] = {
    "Hopper-v5": 1_000_000, "HalfCheetah-v5": 1_000_000, "Walker2d-v5": 1_000_000, "Ant-v5": 1_000_000,
    "InvertedPendulum-v5": 15_000,
}


@dataclass(frozen=True)
class TaskSpec:
    """One task: a Gymnasium id, the dense environment it builds on and its input names.

    :param env_id: the id to pass to :func:`make_env` or ``gymnasium.make``.
    :param base_env: the dense Gymnasium environment (itself for a dense task); teachers
        train on it and demonstrations are recorded in it.
    :param obs_names: one name per observation entry.
    :param act_names: one name per action entry.
    :param sparse: ``"delayed"``, ``"milestone"`` or ``None`` for the dense task.
    :param teacher_steps: default training steps of a PPO teacher for this task.
    """

    env_id: str
    base_env: str
    obs_names: tuple[str, ...]
    act_names: tuple[str, ...]
    sparse: SparseKind | None
    teacher_steps: int

    @property
    def inputs(self) -> InputSpace:
        """The named inputs of a reward tree: observation entries, then action entries."""
        return InputSpace(self.obs_names + self.act_names)


def _short_name(base_env: str) -> str:
    return base_env.split("-v")[0]


def _build_tasks() -> dict[str, TaskSpec]:
    tasks: dict[str, TaskSpec] = {}
    for base, (obs, act) in TASK_INPUTS.items():
        tasks[base] = TaskSpec(base, base, obs, act, None, TEACHER_STEPS[base])
    for base in MILESTONE_SPACING:
        obs, act = TASK_INPUTS[base]
        for suffix, kind in (("Delayed", "delayed"), ("Milestone", "milestone"), ("Sparse", "delayed")):
            env_id = f"{NAMESPACE}/{_short_name(base)}{suffix}-v0"
            tasks[env_id] = TaskSpec(env_id, base, obs, act, kind, TEACHER_STEPS[base])
    return tasks


#: Every task by its environment id: the five dense tasks and the sparse variants.
TASKS: dict[str, TaskSpec] = _build_tasks()


def get_task(env_id: str) -> TaskSpec:
    """The :class:`TaskSpec` of ``env_id``; :class:`UnknownTaskError` lists the known ids."""
    try:
        return TASKS[env_id]
    except KeyError:
        raise UnknownTaskError(f"unknown task {env_id!r}; known tasks: {', '.join(TASKS)}") from None


def task_inputs(env_id: str) -> InputSpace:
    """The named inputs (observation entries, then action entries) of ``env_id``."""
    return get_task(env_id).inputs


def make_env(task_id: str, **kwargs: Any) -> gym.Env:
    """``gymnasium.make(task_id, **kwargs)`` for a known task (an unknown id raises
    :class:`UnknownTaskError` listing the known ones)."""
    get_task(task_id)
    return gym.make(task_id, **kwargs)


class DelayedReward(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Pays the dense reward late: the sum of the last ``k`` rewards on every ``k``-th step of
    an episode, and whatever is still owed on the step that ends it (terminated or
    truncated), so the episode return is unchanged. The dense reward of each step is kept
    in ``info["task_reward_dense"]``.

    :param env: the dense environment.
    :param k: steps between payments.
    """

    def __init__(self, env: gym.Env, k: int = DEFAULT_DELAY) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, k=k)  # so that env.spec can remake the stack
        super().__init__(env)
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"the delay k must be a positive whole number of steps, got {k!r}")
        self.k = k
        self._owed = 0.0
        self._steps = 0

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Reset the environment and forget any reward still owed."""
        self._owed = 0.0
        self._steps = 0
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step, pay the owed sum on every ``k``-th step and at the end of the episode."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        dense = float(reward)
        info["task_reward_dense"] = dense
        self._owed += dense
        self._steps += 1
        paid = 0.0
        if self._steps % self.k == 0 or terminated or truncated:
            paid, self._owed = self._owed, 0.0
        return obs, paid, terminated, truncated, info


class MilestoneReward(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Reward 1 each time the forward progress ``x − x_reset`` first crosses the next
    multiple of ``spacing`` (several on one step pay several); going back pays nothing and
    costs nothing. ``x`` is ``info["x_position"]``, which the v5 locomotion envs report on
    reset and on every step. ``info["milestones"]`` counts the milestones of the episode and
    ``info["task_reward_dense"]`` keeps the dense reward.

    :param env: an environment that reports ``x_position`` in its info.
    :param spacing: metres of progress per milestone.
    """

    def __init__(self, env: gym.Env, spacing: float = 1.0) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, spacing=spacing)
        super().__init__(env)
        try:
            metres = float(spacing)
        except (TypeError, ValueError):
            metres = math.nan
        if not (math.isfinite(metres) and metres > 0):
            raise ValueError(f"the milestone spacing must be a positive number of metres, got {spacing!r}")
        self.spacing = metres
        self._x0 = 0.0
        self._reached = 0

    def _x(self, info: dict[str, Any]) -> float:
        try:
            return float(info["x_position"])
        except KeyError:
            raise ValueError(f"{self.env.spec.id if self.env.spec else self.env}: MilestoneReward needs "
                             f"info['x_position'], which this environment does not report") from None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Reset the environment; progress counts from the new start."""
        obs, info = self.env.reset(**kwargs)
        self._x0 = self._x(info)
        self._reached = 0
        info["milestones"] = 0
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step and pay 1 per newly crossed milestone."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["task_reward_dense"] = float(reward)
        crossed = max(0, math.floor((self._x(info) - self._x0) / self.spacing) - self._reached)
        self._reached += crossed
        info["milestones"] = self._reached
        return obs, float(crossed), terminated, truncated, info


def sparse_env(base_env: str, kind: SparseKind, k: int = DEFAULT_DELAY, spacing: float | None = None,
               **kwargs: Any) -> gym.Env:
    """The sparse variant ``kind`` of ``base_env``, wrapped around ``gymnasium.make(base_env, ...)``
    (``gym.make`` of an ``iil_studio/*`` id builds the same stack, see the module docstring).

    :param base_env: the dense Gymnasium id, e.g. ``"Hopper-v5"``.
    :param kind: ``"delayed"`` (:class:`DelayedReward`) or ``"milestone"`` (:class:`MilestoneReward`).
    :param k: the delay, for ``"delayed"``.
    :param spacing: metres per milestone, for ``"milestone"``; default :data:`MILESTONE_SPACING`.
    :param kwargs: passed to ``gymnasium.make(base_env, ...)`` (e.g. ``render_mode``, ``max_episode_steps``).
    """
    return _wrap(gym.make(base_env, **kwargs), base_env, kind, k, spacing)


def _wrap(env: gym.Env, base_env: str, kind: SparseKind, k: int, spacing: float | None) -> gym.Env:
    if kind == "delayed":
        return DelayedReward(env, k)
    if kind == "milestone":
        return MilestoneReward(env, MILESTONE_SPACING[base_env] if spacing is None else spacing)
    raise ValueError(f"unknown sparse kind {kind!r}; use 'delayed' or 'milestone'")


def _dense_env(base_env: str, kind: SparseKind, k: int = DEFAULT_DELAY, spacing: float | None = None,
               **kwargs: Any) -> gym.Env:
    """Entry point of the ``iil_studio/*`` ids: the bare dense environment. ``kind``, ``k`` and
    ``spacing`` are read back from the spec by :func:`_sparse_wrapper`."""
    return gym.make(base_env, max_episode_steps=-1, disable_env_checker=True, **kwargs).unwrapped


def _sparse_wrapper(env: gym.Env) -> gym.Env:
    """Additional wrapper of the ``iil_studio/*`` ids, which ``gym.make`` applies outside its
    ``TimeLimit``; the settings are the ``gym.make`` keywords, kept in the spec's ``kwargs``."""
    kw = env.unwrapped.spec.kwargs
    return _wrap(env, kw["base_env"], kw["kind"], kw.get("k", DEFAULT_DELAY), kw.get("spacing"))


def _register() -> None:
    for spec in TASKS.values():
        if spec.sparse is not None and spec.env_id not in gym.registry:
            gym.register(
                spec.env_id,
                entry_point=f"{__name__}:_dense_env",
                kwargs={"base_env": spec.base_env, "kind": spec.sparse},
                max_episode_steps=gym.spec(spec.base_env).max_episode_steps,
                additional_wrappers=(WrapperSpec(spec.sparse, f"{__name__}:_sparse_wrapper", {}),),
            )


_register()
