"""Planted rewards over real MuJoCo transitions: data whose true reward tree is known.

Used by ``iil-studio discover --demo`` and by ``benchmarks/bench_discovery.py`` to check
that a search recovers the tree that produced the cost. The states are real Hopper-v5
transitions (a random policy, reset on termination); the cost is a reward-like
expression of the kind a learned reward holds: inputs, conditions and constants.
"""

from __future__ import annotations

import numpy as np

from iil_studio.discovery.dataset import CostDataset
from iil_studio.symbolic.tree import Tree
from iil_studio.tasks import task_inputs

#: The recovery suite: reward-like expressions over Hopper-v5's named inputs.
PLANTED_HOPPER: tuple[str, ...] = (
    "forward_velocity",
    "tanh(forward_velocity)",
    "max(forward_velocity, 0.0)",
    "is_positive(forward_velocity)",
    "smaller_than(abs(torso_angle), 0.1)",
    "mult_by_10(abs(torso_angle))",
    "exp(neg(n2(forward_velocity)))",
    "forward_velocity - 0.1 * n2(thigh_torque)",
    "forward_velocity * is_positive(torso_angle + 0.1)",
    "if_then_else(forward_velocity, 0.5, greater_than(vertical_velocity, 0.0))",
    "min(forward_velocity, 0.5) - 0.1 * n2(torso_angular_velocity)",
    "0.5 * forward_velocity + is_negative(torso_angle + 0.1)",
)

#: The tree planted by ``iil-studio discover --demo``.
DEMO_PLANTED = "forward_velocity * is_positive(torso_angle + 0.1) - 0.1 * n2(thigh_torque)"


def collect_transitions(env_id: str = "Hopper-v5", n: int = 10_000, seed: int = 0) -> np.ndarray:
    """(n, q) rows of (obs, act) from ``env_id`` under a uniform random policy."""
    import gymnasium as gym

    env = gym.make(env_id)
    try:
        env.action_space.seed(seed)
        obs, _ = env.reset(seed=seed)
        rows = np.empty((n, env.observation_space.shape[0] + env.action_space.shape[0]))
        for i in range(n):
            act = env.action_space.sample()
            rows[i] = np.concatenate([obs, act])
            obs, _, terminated, truncated, _ = env.step(act)
            if terminated or truncated:
                obs, _ = env.reset()
    finally:
        env.close()
    return rows


def planted_dataset(expr: str, X: np.ndarray, env_id: str = "Hopper-v5") -> tuple[CostDataset, Tree]:
    """The dataset whose cost is ``expr`` evaluated on the rows ``X``, and the planted tree."""
    from iil_studio.symbolic.evaluate import evaluate_naive
    from iil_studio.symbolic.text import parse

    inputs = task_inputs(env_id)
    tree = parse(expr, inputs)
    return CostDataset(X, evaluate_naive(tree, X), inputs, f"planted: {expr}"), tree


def add_noise(dataset: CostDataset, p: float, scale: float = 1.0, seed: int = 0) -> CostDataset:
    """The paper's section 4.4.4: with probability ``p`` per sample, add Gaussian noise of
    standard deviation ``scale`` × RMS(c) to the cost."""
    rng = np.random.default_rng(seed)
    c = dataset.cost
    rms = float(np.sqrt(np.mean(c * c)))
    hit = rng.random(c.shape[0]) < p
    noisy = c + hit * rng.normal(0.0, scale * rms, c.shape[0])
    return CostDataset(dataset.X, noisy, dataset.inputs, f"{dataset.source} + noise p={p}")


def demo_dataset(seed: int = 0, n: int = 12_500) -> tuple[CostDataset, str]:
    """Real Hopper-v5 transitions with :data:`DEMO_PLANTED` as the cost."""
    X = collect_transitions("Hopper-v5", n, seed)
    ds, _ = planted_dataset(DEMO_PLANTED, X)
    return ds, DEMO_PLANTED
