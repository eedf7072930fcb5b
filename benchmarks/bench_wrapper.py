"""Cost of the symbolic reward in the environment loop: steps/s of the bare task against
SymbolicRewardWrapper with the bonus, and with the bonus plus explanations, in one run.

    python benchmarks/bench_wrapper.py [--steps 5000] [--repeats 5] [--json out.json]

The tree is a random 30-40 token tree over all operators; the three environments are
timed interleaved and the best of ``--repeats`` is kept, since the machine is shared.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import gymnasium as gym
import numpy as np

from iil_studio.agent import SymbolicRewardWrapper, steps_per_second
from iil_studio.symbolic.tree import random_tree
from iil_studio.tasks import task_inputs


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
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
