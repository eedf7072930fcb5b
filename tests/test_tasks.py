"""Tasks: input names fit the real environments, sparse variants pay what they promise."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

from iil_studio.symbolic.errors import RewardError
from iil_studio.tasks import (
    MILESTONE_SPACING,
    TASKS,
    DelayedReward,
    MilestoneReward,
    UnknownTaskError,
    get_task,
    make_env,
    task_inputs,
)

BASE_TASKS = ("Hopper-v5", "HalfCheetah-v5", "Walker2d-v5", "Ant-v5", "InvertedPendulum-v5")


@pytest.mark.parametrize("env_id", BASE_TASKS)
def test_names_match_the_real_spaces(env_id):
    spec = get_task(env_id)
    env = gym.make(env_id)
    try:
        assert len(spec.obs_names) == env.observation_space.shape[0]
        assert len(spec.act_names) == env.action_space.shape[0]
    finally:
        env.close()
    assert task_inputs(env_id).names == spec.obs_names + spec.act_names
    assert spec.base_env == env_id and spec.sparse is None and spec.teacher_steps > 0


def test_ant_keeps_the_default_observation_with_contact_forces():
    names = get_task("Ant-v5").obs_names
    assert len(names) == 105 and names[27] == "cfrc_ext_torso_tx" and names[-1] == "cfrc_ext_ankle_4_fz"


def test_hopper_names_are_unchanged_for_existing_rewards():
    assert task_inputs("Hopper-v5").names == (
        "torso_height", "torso_angle", "thigh_angle", "leg_angle", "foot_angle",
        "forward_velocity", "vertical_velocity", "torso_angular_velocity",
        "thigh_angular_velocity", "leg_angular_velocity", "foot_angular_velocity",
        "thigh_torque", "leg_torque", "foot_torque",
    )


@pytest.mark.parametrize("name", ["Hopper", "HalfCheetah", "Walker2d", "Ant"])
def test_sparse_variants_are_registered(name):
    base = f"{name}-v5"
    for suffix, kind in (("Delayed", "delayed"), ("Milestone", "milestone"), ("Sparse", "delayed")):
        spec = get_task(f"iil_studio/{name}{suffix}-v0")
        assert spec.base_env == base and spec.sparse == kind and spec.inputs == task_inputs(base)
        assert spec.env_id in gym.registry


def test_sparse_is_the_delayed_variant_with_the_base_spaces():
    env = make_env("iil_studio/HopperSparse-v0")
    base = gym.make("Hopper-v5")
    try:
        assert isinstance(_find(env, DelayedReward), DelayedReward) and env.get_wrapper_attr("k") == 20
        assert env.observation_space == base.observation_space and env.action_space == base.action_space
    finally:
        env.close()
        base.close()


def _find(env: gym.Env, cls: type) -> gym.Env | None:
    while isinstance(env, gym.Wrapper):
        if isinstance(env, cls):
            return env
        env = env.env
    return None


def _random_episode(env: gym.Env, seed: int) -> tuple[list[float], list[dict]]:
    env.action_space.seed(seed)
    env.reset(seed=seed)
    rewards, infos = [], []
    while True:
        _, r, terminated, truncated, info = env.step(env.action_space.sample())
        rewards.append(float(r))
        infos.append(info)
        if terminated or truncated:
            return rewards, infos


def test_delayed_pays_the_dense_sum_every_k_steps_and_the_rest_at_the_end():
    env = make_env("iil_studio/HopperDelayed-v0", k=7)
    try:
        for seed in (0, 1):
            paid, infos = _random_episode(env, seed)
            dense = [i["task_reward_dense"] for i in infos]
            assert len(paid) > 7
            for t, r in enumerate(paid, start=1):
                if t % 7 == 0:
                    assert r == pytest.approx(sum(dense[t - 7:t]))
                elif t < len(paid):
                    assert r == 0.0
            last = len(paid) - len(paid) % 7 if len(paid) % 7 else len(paid) - 7
            assert paid[-1] == pytest.approx(sum(dense[last:]))
            assert sum(paid) == pytest.approx(sum(dense))
    finally:
        env.close()


def test_delayed_episode_returns_equal_dense_returns():
    dense_env, delayed_env = gym.make("Walker2d-v5"), make_env("iil_studio/Walker2dDelayed-v0")
    try:
        dense, _ = _random_episode(dense_env, 3)
        delayed, _ = _random_episode(delayed_env, 3)
    finally:
        dense_env.close()
        delayed_env.close()
    assert len(dense) == len(delayed) and sum(delayed) == pytest.approx(sum(dense))
    assert sum(r != 0.0 for r in delayed) == math.ceil(len(delayed) / 20)


@pytest.mark.parametrize("env_id", ["iil_studio/HalfCheetahDelayed-v0", "iil_studio/HalfCheetahSparse-v0"])
def test_delayed_pays_the_remainder_under_a_shorter_time_limit(env_id):
    env = gym.make(env_id, max_episode_steps=30)  # k = 20: steps 21-30 are owed at the end
    try:
        paid, infos = _random_episode(env, 0)
        assert len(paid) == 30 and env.spec.max_episode_steps == 30
        assert sum(paid) == pytest.approx(sum(i["task_reward_dense"] for i in infos))
        assert paid[-1] == pytest.approx(sum(i["task_reward_dense"] for i in infos[20:]))
    finally:
        env.close()
    assert gym.spec(env_id).max_episode_steps == gym.spec("HalfCheetah-v5").max_episode_steps == 1000


def test_a_sparse_env_remade_from_its_spec_keeps_its_settings():
    env = make_env("iil_studio/HopperMilestone-v0", spacing=0.5, max_episode_steps=40)
    again = gym.make(env.spec)
    try:
        assert again.get_wrapper_attr("spacing") == 0.5 and again.spec.max_episode_steps == 40
        assert isinstance(again, MilestoneReward) and _find(again.env, MilestoneReward) is None
    finally:
        env.close()
        again.close()


class _Track(gym.Env):
    """A body that moves along x by scripted amounts, reporting x_position as MuJoCo envs do."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (1,))
    action_space = gym.spaces.Box(-1.0, 1.0, (1,))

    def __init__(self, moves: list[float], x0: float = 0.3) -> None:
        self.moves, self.x0 = moves, x0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = self.x0, 0
        return np.array([self.x], dtype=np.float32), {"x_position": self.x}

    def step(self, action):
        self.x += self.moves[self.t]
        self.t += 1
        return np.array([self.x], dtype=np.float32), 5.0, False, self.t == len(self.moves), {"x_position": self.x}


def test_milestones_count_each_new_threshold_once():
    moves = [0.4, 0.7, -0.5, 0.5, 2.3, -5.0, 5.05, 0.1]
    env = MilestoneReward(_Track(moves), spacing=1.0)
    _, info = env.reset()
    assert info["milestones"] == 0
    paid = []
    for _ in moves:
        _, r, _, _, info = env.step(np.zeros(1))
        paid.append(r)
        assert info["task_reward_dense"] == 5.0
    # progress: 0.4, 1.1, 0.6, 1.1, 3.4, -1.6, 3.45, 3.55 (from x0 = 0.3)
    assert paid == [0.0, 1.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0] and info["milestones"] == 3
    env.reset()
    _, r, *_ = env.step(np.zeros(1))
    assert r == 0.0 and env.step(np.zeros(1))[1] == 1.0


def test_milestones_on_a_real_env_match_the_best_progress():
    env = make_env("iil_studio/HalfCheetahMilestone-v0", spacing=0.02)
    try:
        env.action_space.seed(0)
        _, info = env.reset(seed=0)
        x0, best, total = info["x_position"], 0.0, 0.0
        for _ in range(200):
            _, r, _, _, info = env.step(env.action_space.sample())
            total += r
            best = max(best, info["x_position"] - x0)
        assert total == math.floor(best / 0.02) == info["milestones"]
    finally:
        env.close()


def test_milestone_spacings_cover_every_locomotion_task():
    assert set(MILESTONE_SPACING) == {s.base_env for s in TASKS.values() if s.sparse}
    assert get_task("iil_studio/AntMilestone-v0").sparse == "milestone"


def test_unknown_env_lists_the_known_tasks():
    for call in (lambda: task_inputs("Humanoid-v5"), lambda: make_env("Humanoid-v5"), lambda: get_task("hopper")):
        with pytest.raises(UnknownTaskError, match="known tasks: Hopper-v5, HalfCheetah-v5") as err:
            call()
        assert isinstance(err.value, RewardError) and isinstance(err.value, ValueError)
        assert "iil_studio/HopperSparse-v0" in str(err.value)


def test_bad_wrapper_settings_are_refused():
    with pytest.raises(ValueError, match="delay k"):
        make_env("iil_studio/HopperDelayed-v0", k=0)
    with pytest.raises(ValueError, match="spacing"):
        MilestoneReward(_Track([1.0]), spacing=-1.0)
    env = MilestoneReward(gym.make("InvertedPendulum-v5"))
    with pytest.raises(ValueError, match="x_position"):
        env.reset(seed=0)
