"""Cost of the symbolic reward in the environment loop: steps/s of the bare task against
SymbolicRewardWrapper with the bonus, and with the bonus plus explanations, in one run.

    python benchmarks/bench_wrapper.py [--steps 5000] [--repeats 5] [--json out.json]

The tree is a random 30-40 token tree over all operators; the environments are timed
interleaved and the best of ``--repeats`` is kept, since the machine is shared. A fourth
environment, "floor", is a wrapper that enters compiled code once per step with the same
arguments and writes the same ``info`` keys but does no work: what any wrapper built this
way pays, against which the bonus and explanations can be read.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np
from common import write_json
from numba import njit, types

from iil_studio.agent import SymbolicRewardWrapper, steps_per_second
from iil_studio.agent.symbolic_reward import _array, _direct
from iil_studio.symbolic.tree import random_tree
from iil_studio.tasks import task_inputs


@njit(cache=True)
def _noop(meta, f, act, obs, task_reward, done):
    return task_reward, 0.0, 0, False


class FloorWrapper(gym.Wrapper):
    """One direct call of a compiled no-op per step, with the wrapper's arguments and info keys."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._meta, self._f = np.zeros(16, dtype=np.int64), np.zeros(64)
        self._call = _direct(_noop, _array(np.int64), _array(np.float64), _array(env.action_space.dtype),
                             _array(env.observation_space.dtype), types.float64, types.boolean)

    def step(self, action):
        obs, task_reward, terminated, truncated, info = self.env.step(action)
        task_reward = float(task_reward)
        reward, b, nonfinite, guarded = self._call(self._meta, self._f, action, obs, task_reward, terminated or truncated)
        info["task_reward"] = task_reward
        info["symbolic_bonus"] = b
        info["reward_version"] = 0
        info["symbolic_nonfinite"] = nonfinite
        info["reward_guarded"] = guarded
        return obs, reward, terminated, truncated, info


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--envs", default="InvertedPendulum-v5,Hopper-v5,HalfCheetah-v5,Walker2d-v5,Ant-v5")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    out = {}
    for env_id in args.envs.split(","):
        tree = random_tree(np.random.default_rng(3), task_inputs(env_id).size, max_length=40, min_length=30)
        envs = {
            "bare": gym.make(env_id),
            "floor": FloorWrapper(gym.make(env_id)),
            "bonus": SymbolicRewardWrapper(gym.make(env_id), tree),
            "bonus+explanations": SymbolicRewardWrapper(gym.make(env_id), tree, explanations=True),
        }
        for env in envs.values():
            steps_per_second(env, 500)  # warm-up: numba cache load, MuJoCo buffers
        best = dict.fromkeys(envs, 0.0)
        for _ in range(args.repeats):
            for name, env in envs.items():
                best[name] = max(best[name], steps_per_second(env, args.steps))
        out[env_id] = {"tree_tokens": len(tree), "steps_per_s": best,
                       "slowdown": {k: best["bare"] / v - 1 for k, v in best.items()}}
        print(f"{env_id} (tree of {len(tree)} tokens): " + ", ".join(
            f"{k} {v:,.0f} steps/s ({100 * (best['bare'] / v - 1):+.1f}% time per step)" for k, v in best.items()))
    write_json(args.json, out)


if __name__ == "__main__":
    main()
