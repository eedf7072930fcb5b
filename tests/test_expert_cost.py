"""Stage 1: the discriminator separates expert from agent, the buffer samples uniformly, and
the dataset D is balanced and finite."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from iil_studio.demonstrations import bundled_demonstrations, load_demonstrations
from iil_studio.discovery.dataset import CostDataset
from iil_studio.expert_cost import (
    DiscriminatorConfig,
    ExpertCost,
    ExpertCostError,
    PolicyBuffer,
    RunningNorm,
    build_cost_dataset,
    gail_reward_from_logits,
)
from iil_studio.symbolic.tree import InputSpace
from iil_studio.tasks import task_inputs


def _clouds(n: int, seed: int, shift: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(shift, 1.0, (n, 5)), rng.normal(shift, 1.0, (n, 2))


def _accuracy(cost: ExpertCost, expert: tuple, agent: tuple) -> float:
    return 0.5 * ((cost.cost(*expert) > 0.5).mean() + (cost.cost(*agent) < 0.5).mean())


def test_discriminator_separates_two_gaussian_clouds():
    cost = ExpertCost(*_clouds(2000, 0, +1.0), DiscriminatorConfig(seed=1))
    buffer = PolicyBuffer(5, 2, capacity=5000)
    buffer.add(*_clouds(2000, 1, -1.0))
    stats = cost.train(buffer, rounds=30)
    assert stats[-1].loss < stats[0].loss and stats[-1].accuracy > 0.9
    held_out = _accuracy(cost, _clouds(1000, 2, +1.0), _clouds(1000, 3, -1.0))
    assert held_out > 0.9
    # expert label 1: the cost is high on expert-like transitions, and the GAIL reward follows it
    assert cost.cost(*_clouds(100, 4, +1.0)).mean() > 0.8 > 0.2 > cost.cost(*_clouds(100, 5, -1.0)).mean()
    e = _clouds(50, 6, +1.0)
    np.testing.assert_allclose(cost.gail_reward(*e), -np.log1p(-cost.cost(*e)), rtol=1e-6)


def test_gradient_penalty_keeps_the_cost_graded_between_separated_sets():
    # Far-apart clouds: the plain discriminator drives the cost on agent transitions towards
    # 0 (it saturates); with the penalty it still separates them but stays graded.
    medians = {}
    for lam in (0.0, 10.0):
        cost = ExpertCost(*_clouds(2000, 0, +3.0), DiscriminatorConfig(seed=1, gradient_penalty=lam))
        buffer = PolicyBuffer(5, 2, capacity=5000)
        buffer.add(*_clouds(2000, 1, -3.0))
        cost.train(buffer, rounds=30)
        assert _accuracy(cost, _clouds(500, 2, +3.0), _clouds(500, 3, -3.0)) > 0.99
        medians[lam] = float(np.median(cost.cost(*_clouds(500, 3, -3.0))))
    assert medians[10.0] > 10 * medians[0.0]


def test_gradient_penalty_weight_is_checked():
    for bad in (-1.0, float("nan"), float("inf"), True, "1"):
        with pytest.raises(ExpertCostError, match="gradient_penalty"):
            DiscriminatorConfig(gradient_penalty=bad)


def _random_transitions(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    env = gym.make("InvertedPendulum-v5")
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    rows_obs, rows_act = [], []
    for _ in range(n):
        act = env.action_space.sample()
        rows_obs.append(obs)
        rows_act.append(act)
        obs, _, terminated, truncated, _ = env.step(act)
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    return np.array(rows_obs), np.array(rows_act)


def test_discriminator_tells_the_inverted_pendulum_expert_from_random_play():
    demos = load_demonstrations(bundled_demonstrations("InvertedPendulum-v5"))
    cost = ExpertCost.from_demonstrations(demos)
    assert cost.inputs == task_inputs("InvertedPendulum-v5")
    buffer = PolicyBuffer(4, 1)
    buffer.add(*_random_transitions(3000, 0))
    cost.train(buffer, rounds=25)
    rng = np.random.default_rng(1)
    pick = rng.choice(demos.n, 1000, replace=False)
    assert _accuracy(cost, (demos.obs[pick], demos.act[pick]), _random_transitions(1000, 7)) > 0.9


def test_dataset_is_balanced_finite_and_named():
    demos = load_demonstrations(bundled_demonstrations("InvertedPendulum-v5"))
    cost = ExpertCost.from_demonstrations(demos, DiscriminatorConfig(updates_per_round=2))
    buffer = PolicyBuffer(4, 1)
    buffer.add(*_random_transitions(600, 0))
    cost.train(buffer, rounds=3)
    ds = build_cost_dataset(cost, buffer)
    assert isinstance(ds, CostDataset)
    assert ds.n == 1200 and ds.q == 5 and ds.inputs == task_inputs("InvertedPendulum-v5")
    assert np.isfinite(ds.X).all() and ((ds.cost > 0) & (ds.cost < 1)).all()
    np.testing.assert_allclose(ds.cost, cost.cost(ds.X[:, :4], ds.X[:, 4:]))
    # the first half are expert rows, the second half distinct rows of the buffer
    expert_rows = {r.tobytes() for r in np.concatenate([demos.obs, demos.act], 1)}
    assert all(r.astype(np.float32).tobytes() in expert_rows for r in ds.X[:600])
    assert len({r.tobytes() for r in ds.X[600:]}) == 600
    small = build_cost_dataset(cost, buffer, n=100, seed=2)
    assert small.n == 200
    with pytest.raises(ExpertCostError, match="cannot draw 700"):
        build_cost_dataset(cost, buffer, n=700)


def test_policy_buffer_is_a_bounded_ring_with_uniform_sampling():
    buffer = PolicyBuffer(2, 1, capacity=100, seed=0)
    assert len(buffer) == 0 and buffer.nbytes == PolicyBuffer.bytes_needed(100, 2, 1) == 1200
    assert PolicyBuffer.bytes_needed(10**6, 11, 3) == 56_000_000
    for start in range(0, 250, 50):
        ids = np.arange(start, start + 50, dtype=np.float32)
        buffer.add(np.stack([ids, -ids], 1), ids[:, None])
    assert len(buffer) == 100
    obs, act = buffer.sample(100_000)
    assert obs.dtype == np.float32 and set(np.unique(act)) == set(range(150, 250))
    np.testing.assert_array_equal(obs[:, 0], act[:, 0])
    counts = np.bincount(act[:, 0].astype(int) - 150, minlength=100)
    # uniform: each of the 100 kept transitions about 1000 times (binomial sd ≈ 31)
    assert counts.min() > 850 and counts.max() < 1150
    distinct, _ = buffer.sample(100, replace=False)
    assert len(np.unique(distinct[:, 0])) == 100
    obs, act = buffer.latest(60)  # the newest, oldest first, across the end of the ring
    np.testing.assert_array_equal(act[:, 0], np.arange(190, 250))
    np.testing.assert_array_equal(obs[:, 1], -np.arange(190, 250))
    assert buffer.latest(10**6)[1].shape == (100, 1) and buffer.latest(0)[0].shape == (0, 2)
    buffer.add(np.zeros((300, 2)), np.full((300, 1), 7.0))
    assert len(buffer) == 100 and set(np.unique(buffer.sample(50)[1])) == {7.0}


def test_bad_input_is_refused():
    cost = ExpertCost(*_clouds(10, 0))
    buffer = PolicyBuffer(5, 2)
    with pytest.raises(ExpertCostError, match="empty"):
        cost.train_round(buffer)
    with pytest.raises(ExpertCostError, match=r"obs must be a 2-D array \(N, 5\), got shape \(5,\)"):
        buffer.add(np.zeros(5), np.zeros((1, 2)))
    with pytest.raises(ExpertCostError, match="act holds 1 NaN"):
        buffer.add(np.zeros((2, 5)), np.array([[0.0, np.nan], [0.0, 0.0]]))
    with pytest.raises(ExpertCostError, match="3 observations but 2 actions"):
        cost.cost(np.zeros((3, 5)), np.zeros((2, 2)))
    with pytest.raises(ExpertCostError, match=r"\(N, 2\)"):
        cost.cost(np.zeros((3, 5)), np.zeros((3, 3)))
    with pytest.raises(ExpertCostError, match="inf"):
        ExpertCost(np.full((3, 5), np.inf), np.zeros((3, 2)))
    with pytest.raises(ExpertCostError, match="holds .4, 1.-sized transitions"):
        cost.train_round(PolicyBuffer(4, 1))
    with pytest.raises(ExpertCostError, match="2 input names"):
        ExpertCost(*_clouds(10, 0), inputs=InputSpace(("a", "b")))
    with pytest.raises(ExpertCostError, match="activation"):
        DiscriminatorConfig(activation="sigmoid")


def test_gail_reward_is_minus_log_one_minus_d():
    logits = torch.tensor([-30.0, -1.0, 0.0, 2.0, 40.0], dtype=torch.float64)
    reward = gail_reward_from_logits(logits)
    np.testing.assert_allclose(reward[:4].numpy(), (-torch.log1p(-torch.sigmoid(logits[:4]))).numpy(), rtol=1e-9)
    # stable where 1 − D rounds to 0: the reward grows like the logit instead of overflowing
    assert reward[4].item() == pytest.approx(40.0) and torch.isfinite(reward).all()


def test_running_norm_matches_the_pooled_statistics():
    rng = np.random.default_rng(0)
    a, b = rng.normal(3.0, 2.0, (500, 3)), rng.normal(-1.0, 0.5, (300, 3))
    norm = RunningNorm(3)
    norm.update(torch.from_numpy(a))
    norm.update(torch.from_numpy(b))
    both = np.concatenate([a, b])
    np.testing.assert_allclose(norm.mean.numpy(), both.mean(0), rtol=1e-10)
    np.testing.assert_allclose(norm.var.numpy(), both.var(0), rtol=1e-10)
    z = norm(torch.from_numpy(both)).numpy()
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-9)
    np.testing.assert_allclose(z.std(0), 1.0, atol=1e-5)


def test_training_is_reproducible_and_leaves_the_global_rng_alone():
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    runs = []
    for _ in range(2):
        cost = ExpertCost(*_clouds(200, 0), DiscriminatorConfig(seed=5, updates_per_round=2))
        buffer = PolicyBuffer(5, 2, seed=5)
        buffer.add(*_clouds(200, 1, -1.0))
        cost.train(buffer, rounds=2)
        runs.append(cost.logits(*_clouds(20, 9)))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert torch.rand(1) == before


def test_values_beyond_float32_are_refused_not_stored_as_inf():
    buffer = PolicyBuffer(4, 1)
    obs = np.zeros((10, 4))
    obs[3, 0] = 1e39  # finite in float64
    with pytest.raises(ExpertCostError, match="obs holds 1 NaN, inf or beyond-float32 value.*row 3"):
        buffer.add(obs, np.zeros((10, 1)))
    with pytest.raises(ExpertCostError, match="act holds"):
        ExpertCost(np.zeros((10, 4)), np.full((10, 1), -4e38))
    assert len(buffer) == 0
