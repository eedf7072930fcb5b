"""Stage 3, the agent side: the GRU over the explanations (eqs. 9, 10), the paper's network
and PPO settings, and PPO/A2C/TRPO built and run on a wrapped InvertedPendulum."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from sb3_contrib import TRPO
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.vec_env import VecNormalize
from torch import nn

from iil_studio.agent import (
    METHODS,
    ExplanationExtractor,
    ExplanationLayout,
    SymbolicRewardWrapper,
    explanation_policy_kwargs,
    make_agent,
    restart_explanation_statistics,
)
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.explain import explanation_size
from iil_studio.symbolic.text import parse

torch.set_num_threads(1)

P = explanation_size(3)
TREE = parse("s1 * 0.5 + greater_than(s0, s4) * sin(s2)")


def _box(n: int) -> spaces.Box:
    return spaces.Box(-np.inf, np.inf, (n,), np.float32)


def test_extractor_outputs_obs_and_gru_state_and_trains_the_gru():
    torch.manual_seed(0)
    obs_dim, window = 4, 8
    ext = ExplanationExtractor(_box(obs_dim + window * P), obs_dim, window, P)
    assert ext.features_dim == obs_dim + 32
    assert ext.gru.hidden_size == 32 and ext.embed[0].out_features == 32
    x = torch.randn(5, obs_dim + window * P)
    out = ext(x)
    assert out.shape == (5, obs_dim + 32)
    torch.testing.assert_close(out[:, :obs_dim], x[:, :obs_dim])  # o_t passes through
    out.pow(2).sum().backward()
    for p in (*ext.gru.parameters(), *ext.embed.parameters()):
        assert p.grad is not None and p.grad.abs().sum() > 0
    # The GRU aggregates over time: the oldest explanation still moves e_bar_t ...
    y = x.clone()
    y[:, obs_dim : obs_dim + P] += 1.0
    assert not torch.allclose(ext(y)[:, obs_dim:], out[:, obs_dim:])
    # ... which the paper's "no GRU" ablation ignores, seeing e_{t-1} alone.
    flat = ExplanationExtractor(_box(obs_dim + window * P), obs_dim, window, P, use_gru=False)
    assert flat.features_dim == obs_dim + 32 and flat.gru is None
    torch.testing.assert_close(flat(y), flat(x))
    z = x.clone()
    z[:, -P:] += 1.0
    assert not torch.allclose(flat(z), flat(x))


def test_a_gated_extractor_starts_without_the_explanations_and_learns_to_open_the_gate():
    torch.manual_seed(0)
    obs_dim, window = 4, 8
    ext = ExplanationExtractor(_box(obs_dim + window * P), obs_dim, window, P, gate=True)
    x = torch.randn(5, obs_dim + window * P)
    out = ext(x)
    torch.testing.assert_close(out[:, :obs_dim], x[:, :obs_dim])
    assert torch.count_nonzero(out[:, obs_dim:]) == 0  # the untrained agent sees o_t alone
    head = nn.Linear(ext.features_dim, 1)
    head(out).pow(2).sum().backward()
    assert ext.gate.grad.abs().sum() > 0  # ... but the loss reaches the gate
    opt = torch.optim.Adam(ext.parameters(), lr=1e-2)
    opt.step()
    y = x.clone()
    y[:, obs_dim : obs_dim + P] += 1.0
    assert not torch.allclose(ext(y)[:, obs_dim:], ext(x)[:, obs_dim:])  # and then the explanations count
    assert explanation_policy_kwargs(4, 8, P, gate=True)["features_extractor_kwargs"]["gate"] is True


def test_extractor_refuses_a_mismatched_layout():
    with pytest.raises(RewardError, match="entries"):
        ExplanationExtractor(_box(10), 4, 8, P)


def test_policy_kwargs_are_the_papers_network():
    kw = explanation_policy_kwargs(4, 8, P)
    assert kw["net_arch"] == {"pi": [128, 128, 128], "vf": [128, 128, 128]}
    assert kw["activation_fn"] is nn.Tanh
    assert kw["features_extractor_class"] is ExplanationExtractor
    assert kw["features_extractor_kwargs"] == {"obs_dim": 4, "window": 8, "explanation_size": P, "use_gru": True,
                                           "gate": False}


def _env(explanations: bool = True, window: int = 8) -> SymbolicRewardWrapper:
    return SymbolicRewardWrapper(gym.make("InvertedPendulum-v5"), TREE, explanations=explanations, window=window)


def test_ppo_with_explanations_runs_end_to_end():
    agent = make_agent("ppo", _env(window=4), explanations=True, seed=0, n_steps=256)
    assert isinstance(agent, PPO)
    assert (agent.learning_rate, agent.batch_size, agent.n_epochs) == (7e-4, 128, 4)
    venv = agent.get_env()
    assert isinstance(venv, VecNormalize) and venv.norm_obs and not venv.norm_reward
    extractor = agent.policy.features_extractor
    assert isinstance(extractor, ExplanationExtractor) and extractor.window == 4
    before = [p.detach().clone() for p in extractor.gru.parameters()]
    agent.learn(512)
    assert agent.num_timesteps == 512
    assert any(not torch.equal(b, p) for b, p in zip(before, extractor.gru.parameters()))
    obs = venv.reset()
    action, _ = agent.predict(obs, deterministic=True)
    assert action.shape == (1, 1) and np.all(np.isfinite(action))
    # Every step went through the wrapper, and no reward needed guarding.
    assert venv.get_attr("guarded_rewards") == [0] and venv.get_attr("bonus_std")[0] != 1.0


@pytest.mark.parametrize(("algo", "cls"), [("ppo", PPO), ("a2c", A2C), ("trpo", TRPO)])
@pytest.mark.parametrize("explanations", [True, False])
def test_make_agent_builds_each_algorithm_with_the_same_network(algo, cls, explanations):
    agent = make_agent(algo, _env(explanations), explanations=explanations, seed=1)
    assert isinstance(agent, cls)
    policy = agent.policy
    linears = [m for m in policy.mlp_extractor.policy_net if isinstance(m, nn.Linear)]
    assert [m.out_features for m in linears] == [128, 128, 128]
    assert all(isinstance(m, nn.Tanh) for m in policy.mlp_extractor.value_net if not isinstance(m, nn.Linear))
    assert isinstance(policy.features_extractor, ExplanationExtractor) == explanations
    if explanations:
        assert linears[0].in_features == 4 + 32


def test_trpo_trains_through_the_gru():
    # TRPO's Fisher-vector products differentiate twice through the GRU.
    agent = make_agent("trpo", _env(window=2), explanations=True, seed=0, n_steps=128)
    agent.learn(128)
    assert agent.num_timesteps == 128


def test_make_agent_needs_a_layout_for_explanations():
    with pytest.raises(RewardError, match="SymbolicRewardWrapper"):
        make_agent("ppo", gym.make("InvertedPendulum-v5"), explanations=True)
    with pytest.raises(RewardError, match="unknown algorithm"):
        make_agent("sac", gym.make("InvertedPendulum-v5"), explanations=False)  # type: ignore[arg-type]
    agent = make_agent(
        "a2c", _env(window=3), explanations=True, layout=ExplanationLayout(4, 3, P), normalize_obs=False
    )
    assert not isinstance(agent.get_env(), VecNormalize)


def test_methods_table():
    assert list(METHODS) == ["ppo", "gail", "ppo-gp", "iil-r", "iil-re", "iil-e"]
    uses = {name: (m.symbolic_bonus, m.explanations, m.gail_reward) for name, m in METHODS.items()}
    assert uses == {
        "ppo": (False, False, False),
        "gail": (False, False, True),
        "ppo-gp": (True, False, False),
        "iil-r": (True, False, False),
        "iil-re": (True, True, False),
        "iil-e": (False, True, False),
    }
    assert all(m.task_reward for m in METHODS.values())
    assert METHODS["ppo-gp"].tree_source == "genetic_programming" and not METHODS["gail"].needs_tree
    assert METHODS["iil-e"].wrapper_kwargs() == {"beta": 0.0, "task_reward": True, "explanations": True}
    assert METHODS["iil-re"].wrapper_kwargs()["beta"] == 0.3
    with pytest.raises(RewardError):
        METHODS["ppo"].wrapper_kwargs()


def test_explanation_statistics_restart_for_a_new_tree_and_keep_the_task_entries():
    agent = make_agent("ppo", _env(window=4), explanations=True, seed=0, n_steps=256)
    venv = agent.get_env()
    agent.learn(256)
    layout = venv.get_attr("explanation_layout")[0]
    n = layout.obs_dim
    assert (layout.window, layout.explanation_size) == (4, P)
    rms = venv.obs_rms
    task_mean, task_var, count = rms.mean[:n].copy(), rms.var[:n].copy(), rms.count
    rng = np.random.default_rng(0)
    e = np.zeros((1000, P))
    e[:, 0] = rng.normal(50.0, 20.0, 1000)  # a node on another scale than the old tree's
    e[:, 1] = rng.normal(-0.1, 0.01, 1000)
    assert restart_explanation_statistics(venv, layout, e)
    for w in range(4):
        slot = slice(n + w * P, n + (w + 1) * P)
        np.testing.assert_allclose(rms.mean[slot][:2], e[:, :2].mean(0))
        np.testing.assert_allclose(rms.var[slot][:2], e[:, :2].var(0))
        assert np.all(rms.var[slot][2:] == 0.0) and np.all(rms.mean[slot][2:] == 0.0)
    np.testing.assert_array_equal(rms.mean[:n], task_mean)
    np.testing.assert_array_equal(rms.var[:n], task_var)
    assert rms.count == count
    # What the policy sees of the new node is whitened, not pinned at the clip.
    obs = np.concatenate((np.zeros(n), np.tile(e[0], 4)))[None]
    seen = venv.normalize_obs(obs)[0, n]
    assert abs(seen - (e[0, 0] - e[:, 0].mean()) / e[:, 0].std()) < 1e-3
    # No samples: the entries start over at mean 0 and variance 1.
    assert restart_explanation_statistics(venv, layout, np.zeros((0, P)))
    assert np.all(rms.mean[n:] == 0.0) and np.all(rms.var[n:] == 1.0)
    with pytest.raises(RewardError, match=rf"explanations must be \(N, {P}\), got \(3, 7\)"):
        restart_explanation_statistics(venv, layout, np.zeros((3, 7)))
    with pytest.raises(RewardError, match="the normaliser has"):
        restart_explanation_statistics(venv, ExplanationLayout(n, 2, P), e)
    # An environment without observation normalisation has nothing to restart.
    assert not restart_explanation_statistics(venv.venv, layout, e)
