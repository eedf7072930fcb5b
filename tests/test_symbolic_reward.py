"""Stage 3, the environment side: the symbolic bonus as SB3's VecNormalize would normalise it,
hot swaps with versions, no non-finite reward ever, and the window of explanations."""

from __future__ import annotations

import weakref
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from iil_studio.agent import SymbolicRewardWrapper, steps_per_second
from iil_studio.agent.symbolic_reward import bonus_return_statistics
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.explain import explain, explanation_size
from iil_studio.symbolic.text import parse
from iil_studio.symbolic.tree import HierarchicalReward
from iil_studio.tasks import task_inputs

ENV = "InvertedPendulum-v5"
INPUTS = task_inputs(ENV)
P = explanation_size(3)


def _wrapped(reward: str | None, **kwargs: Any) -> SymbolicRewardWrapper:
    tree = None if reward is None else parse(reward, INPUTS)
    return SymbolicRewardWrapper(gym.make(ENV), tree, **kwargs)


def _rollout(env: gym.Env, n: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray, Any, float, dict]]:
    """(obs the action was taken in, action, next obs, reward, info) of ``n`` random steps."""
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    out = []
    for _ in range(n):
        act = env.action_space.sample()
        nxt, reward, terminated, truncated, info = env.step(act)
        out.append((obs, act, nxt, reward, info))
        obs = env.reset()[0] if terminated or truncated else nxt
    return out


def test_bonus_is_beta_b_over_sigma_as_vecnormalize_computes_it():
    steps = _rollout(_wrapped("pole_angle * 0.5 + cart_force", beta=0.3), 300)
    # The same bonus, normalised by SB3 itself: b as the reward of a VecNormalize'd env.
    raw = VecNormalize(
        DummyVecEnv([lambda: _wrapped("pole_angle * 0.5 + cart_force", beta=1.0, task_reward=False, normalize=False)]),
        norm_obs=False,
        norm_reward=True,
        gamma=0.99,
    )
    raw.seed(0)
    raw.action_space.seed(0)
    raw.reset()
    episodes = 0
    for obs, act, _, reward, info in steps:
        b = 0.5 * obs[1] + act[0]
        assert info["symbolic_bonus"] == pytest.approx(b, rel=1e-12, abs=1e-15)
        assert info["reward_version"] == 0
        _, normalised, done, _ = raw.step(act[None])
        # VecEnv rewards are float32
        assert reward == pytest.approx(info["task_reward"] + 0.3 * normalised[0], rel=1e-6, abs=1e-6)
        episodes += int(done[0])
    assert episodes >= 3  # the running return was reset at episode ends on both sides


def test_options_unnormalised_and_without_task_reward():
    for obs, _, _, reward, info in _rollout(_wrapped("pole_angle * 0.5", beta=0.3, normalize=False), 50):
        assert reward == pytest.approx(info["task_reward"] + 0.3 * 0.5 * obs[1], rel=1e-12, abs=1e-15)
    env = _wrapped("pole_angle * 0.5", beta=0.3, task_reward=False)
    for *_, reward, _ in _rollout(env, 50):
        # sigma after the update of this step; it is the one the reward was divided by
        assert abs(reward) <= 0.3 * 10.0 + 1e-12
    assert reward == pytest.approx(0.3 * info["symbolic_bonus"] / env.bonus_std, rel=1e-9)
    # beta = 0 (iil-e): the task reward alone
    for *_, reward, info in _rollout(_wrapped("pole_angle * 0.5", beta=0.0), 30):
        assert reward == info["task_reward"]


def test_swap_mid_episode_takes_effect_on_the_next_step():
    env = _wrapped("pole_angle * 0.5", normalize=False, beta=1.0, task_reward=False)
    env.action_space.seed(1)
    obs, info = env.reset(seed=1)
    assert info["reward_version"] == 0
    for _ in range(3):
        obs, reward, *_, info = env.step(np.zeros(1))
    assert info["reward_version"] == 0
    env.set_reward(parse("cart_position * 2.0 + cart_force", INPUTS), version=7)
    act = np.array([0.25])
    nxt, reward, terminated, truncated, info = env.step(act)
    assert not (terminated or truncated)
    assert info["reward_version"] == 7
    assert reward == pytest.approx(2.0 * obs[0] + 0.25, rel=1e-12)
    assert env.step(act)[-1]["reward_version"] == 7
    with pytest.raises(RewardError, match="s5"):
        env.set_reward(parse("s5"), version=8)
    with pytest.raises(RewardError, match="integer"):
        env.set_reward(parse("s0"), version=1.5)  # type: ignore[arg-type]
    assert env.version == 7  # a refused swap leaves the reward as it was
    env.set_reward(None, version=9)
    assert env.step(act)[1] == 0.0
    # A hierarchical reward runs as its flattened tree.
    env.set_reward(HierarchicalReward(parse("x1 - s0", max_ref=1), (parse("s1 * 0.5"),)), version=10)
    obs = env.step(act)[0]
    reward = env.step(act)[1]
    assert reward == pytest.approx(0.5 * obs[1] - obs[0], rel=1e-12)


class _BrokenEnv(gym.Env):
    """Observations and task rewards that turn NaN, ±inf and huge."""

    observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
    BAD = (np.nan, np.inf, -np.inf, 1e300, 1.0)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.t = 0
        return np.ones(2), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.t += 1
        bad = self.BAD[self.t % len(self.BAD)]
        return np.array([bad, 2.0]), (np.nan if self.t % 3 == 0 else 1.0), False, self.t >= 40, {}


@pytest.mark.parametrize(
    ("reward", "sanitises"),
    [
        ("n2(n2(n2(n2(exp(80 + s1)))))", True),  # overflows to inf at the root: the evaluator gives 0
        ("n2(n2(n2(exp(80 + s1))))", False),  # 8e277: finite, beyond any variance's range
        ("log(s0 - s0) + inv(s0 - s0) + s0 / (s1 - s1) + sqrt(s0) * tan(s0)", True),  # NaN and inf inputs
        ("mult_by_10(mult_by_10(n2(n2(n2(n2(mult_by_10(mult_by_10(s0))))))))", True),
    ],
)
def test_no_non_finite_reward_or_observation_ever(reward, sanitises):
    env = SymbolicRewardWrapper(_BrokenEnv(), parse(reward), explanations=True, window=3)
    obs, _ = env.reset(seed=0)
    sanitised = 0
    for _ in range(80):
        obs, r, terminated, truncated, info = env.step(np.array([0.5], dtype=np.float32))
        assert np.isfinite(r) and isinstance(r, float)
        assert np.all(np.isfinite(obs[2:])) and np.all(np.abs(obs[2:]) <= env.value_bound)
        assert np.isfinite(info["symbolic_bonus"])
        # Each flag is there only on the steps that raise it.
        assert info.get("reward_guarded", False) == (not np.isfinite(info["task_reward"]))
        assert info.get("symbolic_nonfinite", 1) > 0
        sanitised += info.get("symbolic_nonfinite", 0)
        if terminated or truncated:
            obs, _ = env.reset()
    assert env.guarded_rewards > 0 and env.nonfinite_values == sanitised and (sanitised > 0) == sanitises
    assert np.isfinite(env.bonus_std)


def test_huge_bonus_is_clipped_before_the_statistics():
    env = _wrapped("n2(n2(n2(exp(80 + pole_angle))))", beta=1.0)
    for *_, reward, info in _rollout(env, 50):
        assert info["symbolic_bonus"] > 1e270 and "symbolic_nonfinite" not in info
        assert np.isfinite(reward) and abs(reward - info["task_reward"]) <= 10.0
    assert np.isfinite(env.bonus_std)


def test_explanation_window_holds_the_previous_explanations_newest_last():
    window = 4
    tree = parse("if_then_else(pole_angle * 0.5, sin(cart_velocity), greater_than(cart_force, 0.1)) + cart_position", INPUTS)
    env = SymbolicRewardWrapper(gym.make(ENV), tree, explanations=True, window=window)
    assert env.observation_space.shape == (4 + window * P,)
    assert env.explanation_layout.size == 4 + window * P
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (4 + window * P,) and not obs[4:].any()
    assert obs in env.observation_space
    history: list[np.ndarray] = []
    for _ in range(7):
        act = rng.uniform(-0.3, 0.3, 1).astype(np.float32)  # small pushes: the pole stays up
        x_prev = np.concatenate((obs[:4], act))  # the (s, a) of this step
        obs, _, terminated, truncated, info = env.step(act)
        assert not (terminated or truncated)
        history.append(explain(tree, x_prev[None])[0])
        expected = np.zeros((window, P))
        recent = history[-window:]
        expected[window - len(recent) :] = recent
        got = obs[4:].reshape(window, P)
        np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(env.explanation_window(), got)
        assert got[-1, 0] == info["symbolic_bonus"]  # slot 0 is the root: b itself
    obs, _ = env.reset()
    assert not obs[4:].any() and not env.explanation_window().any()


def test_kept_observations_with_explanations_are_never_overwritten():
    # The wrapper reuses its rows when nothing holds them: a caller that keeps every
    # observation (a trajectory buffer) must see each as it was given, across resets.
    env = SymbolicRewardWrapper(gym.make(ENV), parse("pole_angle * 3 + cart_force", INPUTS), explanations=True)
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    kept = [(obs, obs.copy())]
    for _ in range(300):
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        kept.append((obs, obs.copy()))
        if terminated or truncated:
            obs, _ = env.reset()
            kept.append((obs, obs.copy()))
    for given, copy in kept:
        np.testing.assert_array_equal(given, copy)
    assert len({id(given) for given, _ in kept}) == len(kept)


def test_dropped_observations_are_reused_and_held_ones_are_not():
    # What makes explanations cheap under a VecEnv: a row nobody holds comes back.
    env = SymbolicRewardWrapper(gym.make(ENV), parse("pole_angle * 3", INPUTS), explanations=True)
    env.action_space.seed(0)
    first = weakref.ref(env.reset(seed=0)[0])
    again = env.step(env.action_space.sample())[0]
    assert again is first()  # the reset's row, dropped, is the step's
    # The usual loop holds the latest observation while it steps: two rows take turns.
    obs, seen = again, set()
    del again
    for _ in range(6):
        nxt = env.step(env.action_space.sample())[0]
        assert nxt is not obs
        seen.add(id(nxt))
        obs = nxt
    assert len(seen) == 2


def test_views_buffers_and_tensors_of_an_observation_keep_it_from_reuse():
    torch = pytest.importorskip("torch")
    env = SymbolicRewardWrapper(gym.make(ENV), parse("pole_angle * 3 + cart_force", INPUTS), explanations=True)
    env.action_space.seed(1)
    env.reset(seed=1)
    # (what the caller keeps of an observation, how to read it back whole)
    ways = [(lambda o: o[2:], lambda k: k), (memoryview, np.asarray),
            (torch.from_numpy, lambda k: k.numpy()), (lambda o: o.reshape(1, -1), lambda k: k[0])]
    held = []
    for keep, read in ways:
        obs = env.step(env.action_space.sample())[0]
        kept = keep(obs)
        held.append((kept, read, read(kept).copy()))
        del obs
    for _ in range(50):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    for kept, read, copy in held:
        np.testing.assert_array_equal(read(kept), copy)


def test_a_vecenv_terminal_observation_is_not_overwritten_by_the_reset():
    # DummyVecEnv keeps the terminal observation in ``info`` and resets before copying it:
    # the reset must not write into the row the info still holds.
    venv = DummyVecEnv([lambda: SymbolicRewardWrapper(gym.make(ENV), parse("pole_angle", INPUTS), explanations=True)])
    venv.seed(0)
    venv.reset()
    ends = 0
    for _ in range(200):
        obs, _, dones, infos = venv.step(np.array([[3.0]]))  # full force: the pole falls within a few steps
        if dones[0]:
            terminal = infos[0]["terminal_observation"]
            assert abs(terminal[1]) > 0.2 and abs(obs[0, 1]) < 0.01  # fallen, then reset upright
            ends += 1
    assert ends >= 5


def test_explanation_follows_a_swap_and_padding_is_cleared():
    big = parse("add(sub(s0, s1), mul(s2, s3))")  # 7 nodes, all at depth <= 2
    env = SymbolicRewardWrapper(gym.make(ENV), big, explanations=True, window=2)
    env.reset(seed=0)
    obs, *_ = env.step(np.zeros(1))
    assert np.count_nonzero(obs[4 + P :]) > 1
    env.set_reward(parse("s0"), version=1)
    x = obs[:4]
    obs, *_ = env.step(np.zeros(1))
    newest = obs[4 + P :]
    assert newest[0] == x[0] and not newest[1:].any()
    env.set_reward(None, version=2)
    obs, *_ = env.step(np.zeros(1))
    assert not obs[4 + P :].any() and newest[0] == obs[4 : 4 + P][0]


def test_steps_per_second_measures_a_wrapped_env():
    rate = steps_per_second(_wrapped("pole_angle * 0.5", explanations=True), 200)
    assert rate > 100


def test_malformed_settings_are_refused_by_name():
    nan, inf = float("nan"), float("inf")
    for kwargs, message in (
        (dict(beta=nan), "beta must be finite, got nan"),
        (dict(beta=inf), "beta must be finite, got inf"),
        (dict(clip=-1.0), "clip must be positive, got -1.0"),
        (dict(clip=0.0), "clip must be positive, got 0.0"),
        (dict(clip=nan), "clip must be positive, got nan"),
        (dict(value_bound=-1.0), "value_bound must be positive, got -1.0"),
        (dict(value_bound=inf), "value_bound must be finite, got inf"),
        (dict(gamma=nan), r"gamma must lie in \[0, 1\], got nan"),
        (dict(window=2.5, explanations=True), "window is a number of explanations, an integer; got 2.5"),
        (dict(window=0), "at least one explanation, got 0"),
    ):
        with pytest.raises(RewardError, match=message):
            _wrapped("cart_position", **kwargs)
    env = _wrapped("cart_position", clip=None, window=np.int64(2))
    assert env.clip == inf
    # The settable properties check what they are given, and keep the old value on a refusal.
    for name, value, message in (("beta", nan, "beta must be finite"), ("clip", -1.0, "clip must be positive"),
                                 ("value_bound", 0.0, "value_bound must be positive"),
                                 ("gamma", 1.5, r"gamma must lie in \[0, 1\]")):
        before = getattr(env, name)
        with pytest.raises(RewardError, match=message):
            setattr(env, name, value)
        assert getattr(env, name) == before
    env.beta, env.clip, env.value_bound, env.gamma = 0.5, inf, 10.0, 0.9
    assert (env.beta, env.clip, env.value_bound, env.gamma) == (0.5, inf, 10.0, 0.9)


def test_action_or_observation_of_the_wrong_size_is_refused():
    env = SymbolicRewardWrapper(_BrokenEnv(), parse("s0 + s2"), explanations=True)
    env.reset(seed=0)
    env.step(np.zeros(1, dtype=np.float32))
    # The compiled step does not check bounds, so the wrapper must: nothing is written
    # past the input row.
    with pytest.raises(ValueError, match="do not match"):
        env.step(np.zeros(3))
    env.step([0.5])  # a list is taken as an array


class _StridedEnv(gym.Env):
    """Observations as contiguous, strided or reversed float64 views (the direct call) and as
    float32 copies (numba's dispatch)."""

    observation_space = spaces.Box(-np.inf, np.inf, (3,), np.float64)
    action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    @staticmethod
    def observation(t: int) -> np.ndarray:
        base = np.arange(6.0) * t + 1.0
        return (base[:3].copy(), base[::2], base[2::-1], base[:3].astype(np.float32))[t % 4]

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.t = 0
        return self.observation(0), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.t += 1
        return self.observation(self.t), 1.0, False, False, {}


def test_every_dtype_and_layout_of_obs_and_act_gives_the_same_reward():
    # The wrapper calls its compiled step directly only for 1-D arrays of its spaces' dtypes,
    # in any layout; anything else must take numba's dispatch and give the same numbers.
    tree = parse("s0 * 10 + s1 + s2 * 0.5 + s3 - s4 * 3")
    typed = SymbolicRewardWrapper(_StridedEnv(), tree, explanations=True, window=2)
    other = SymbolicRewardWrapper(_StridedEnv(), tree, explanations=True, window=2)
    typed.reset(seed=0)
    other.reset(seed=0)
    row = np.array([0.25, -0.5, 0.75, 0.125], dtype=np.float32)
    variants = (row[:2].astype(np.float64), row[::2], row[1::-1], [0.25, -0.5], row[:2].copy())
    for t in range(1, 11):
        act = variants[t % len(variants)]
        obs_a, r_a, *_, info_a = typed.step(np.array(act, dtype=np.float32))
        obs_b, r_b, *_, info_b = other.step(act)
        x = np.concatenate((_StridedEnv.observation(t - 1), np.asarray(act, dtype=np.float64)))
        assert info_a["symbolic_bonus"] == pytest.approx(x[0] * 10 + x[1] + x[2] * 0.5 + x[3] - x[4] * 3)
        assert info_b["symbolic_bonus"] == info_a["symbolic_bonus"] and r_b == r_a
        np.testing.assert_array_equal(obs_b, obs_a)


class _ResetLayoutEnv(_StridedEnv):
    """Resets to each of :meth:`_StridedEnv.observation`'s layouts in turn, then to one of
    the wrong size."""

    resets = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        gym.Env.reset(self, seed=seed)
        self.t, k = 0, self.resets
        self.resets += 1
        return (self.observation(k) if k < 4 else np.zeros(4)), {}


def test_reset_stores_the_first_observation_whatever_its_layout():
    # The reset is one compiled call too (direct for the space's dtype, numba's dispatch
    # otherwise): the first step's bonus must read s_0, the window must start empty, and an
    # observation of the wrong size must be refused before anything is written.
    env = SymbolicRewardWrapper(_ResetLayoutEnv(), parse("s0 * 10 + s1 + s2 * 0.5 + s3"), explanations=True, window=2)
    for k in range(4):
        obs, _ = env.reset()
        first = _StridedEnv.observation(k)
        np.testing.assert_array_equal(obs[:3], first)
        assert obs.shape == env.observation_space.shape and not obs[3:].any()
        _, _, _, _, info = env.step(np.array([0.5, 0.0], dtype=np.float32))
        assert info["symbolic_bonus"] == pytest.approx(first[0] * 10 + first[1] + first[2] * 0.5 + 0.5, rel=1e-6)
        assert env.explanation_window()[0].sum() == 0 and env.explanation_window()[1].any()
    stats = env.get_statistics()
    with pytest.raises(ValueError, match="observation does not match"):
        env.reset()
    assert env.get_statistics() == stats


def test_bonus_return_statistics_match_the_wrappers_running_statistics():
    # HalfCheetah never terminates, so 400 random steps are one stream of returns, as the
    # estimate assumes; from fresh statistics the live update pools the same returns.
    inputs = task_inputs("HalfCheetah-v5")
    env = SymbolicRewardWrapper(gym.make("HalfCheetah-v5"), parse("tanh(forward_velocity * 3) + front_tip_angle", inputs))
    bonus = np.array([info["symbolic_bonus"] for *_, info in _rollout(env, 400)])
    ret, mean, var, count = env.get_statistics()
    est_mean, est_var, est_count = bonus_return_statistics(bonus, 0.99)
    assert est_count == 400 and count == pytest.approx(400, abs=1e-3)
    assert est_mean == pytest.approx(mean, rel=1e-6) and est_var == pytest.approx(var, rel=1e-5)
    # The running return R_399 is the last of the returns the estimate pooled.
    r = 0.0
    for b in bonus:
        r = 0.99 * r + b
    assert ret == pytest.approx(r, rel=1e-9)


def test_estimated_statistics_set_the_scale_of_the_next_bonus():
    env = _wrapped("pole_angle * 0.5 + cart_force", beta=0.3)
    env.reset(seed=0)
    env.step(np.array([0.1], dtype=np.float32))
    ret = env.get_statistics()[0]
    bonus = np.array([0.0, 100.0, -50.0, np.nan, np.inf, 2e6])
    env.estimate_statistics(bonus)
    mean, var, count = bonus_return_statistics(bonus, 0.99)
    # Non-finite values count as 0 and huge ones are clipped, as in the step.
    assert (mean, var, count) == bonus_return_statistics(np.array([0.0, 100.0, -50.0, 0.0, 0.0, 1e6]), 0.99)
    assert env.get_statistics() == [ret, mean, var, count] and count == 6
    assert env.bonus_std == pytest.approx(np.sqrt(var + 1e-8))
    env.estimate_statistics(np.zeros(0))
    assert env.get_statistics() == [ret, 0.0, 1.0, 1e-4]
    # A tree that paid 0 on every recent step: sigma would be 1e-4 for thousands of steps.
    env.estimate_statistics(np.ones(3))
    env.estimate_statistics(np.zeros(5000))
    assert env.get_statistics() == [ret, 0.0, 1.0, 1e-4]
    with pytest.raises(RewardError, match="gamma must lie in"):
        bonus_return_statistics(bonus, 1.5)
    with pytest.raises(RewardError, match="at least one value"):
        bonus_return_statistics(np.zeros(0), 0.99)
