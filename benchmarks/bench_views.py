"""Studio view latencies: posing a rollout frame, and drawing a large reward tree.

* **set_frame** — :meth:`RolloutPlayer.set_frame` on a recorded Hopper-v5 episode: sets the
  MuJoCo state of that frame, runs forward kinematics and pushes every body's pose to the
  viser scene (no client connected, so this is the server's share of a scrub). Frames are
  visited in a shuffled order, as a drag back and forth does.
* **tree render** — :func:`render_tree_svg` on a hierarchical reward of one HI tree of 40
  tokens over five LO trees of 15 (115 nodes, branch values and a selection), the largest
  drawing the editor shows.

Prints median, p95 and best of each and writes them with ``--json PATH``. Targets:
set_frame mean ≤ 50 ms (a smooth scrub at 20 frames/s), tree render ≤ 10 ms (the editor
redraws on every choice).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import viser
from common import free_port, latency_stats, write_json

from iil_studio.rollouts import RolloutRecorder
from iil_studio.studio.rollout_view import RolloutPlayer
from iil_studio.studio.tree_view import node_values, render_tree_svg
from iil_studio.symbolic.tree import HierarchicalReward, random_tree


def measure_set_frame(n: int, episode_steps: int = 200) -> tuple[list[float], int]:
    """Seconds per :meth:`RolloutPlayer.set_frame` over ``n`` shuffled frames of a Hopper
    episode, and the episode's length."""
    env = RolloutRecorder(gym.make("Hopper-v5", max_episode_steps=episode_steps))
    env.reset(seed=0)
    env.action_space.seed(0)
    done = False
    while not done:  # small random actions: the hopper falls slowly and the episode is long
        _, _, terminated, truncated, _ = env.step(0.3 * env.action_space.sample())
        done = terminated or truncated
    (rollout,) = env.drain_rollouts()
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    player = RolloutPlayer(server, env.unwrapped.model, dt=env.unwrapped.dt)
    try:
        player.load(rollout)
        frames = np.random.default_rng(0).integers(0, rollout.length + 1, size=n)
        out = []
        for i in frames:
            t0 = time.perf_counter()
            player.set_frame(int(i))
            out.append(time.perf_counter() - t0)
        return out, rollout.length
    finally:
        player.close()
        server.stop()
        env.close()


def measure_tree_render(n: int) -> tuple[list[float], int]:
    """Seconds per :func:`render_tree_svg` of a 115-node hierarchical reward, and its node count."""
    rng = np.random.default_rng(0)
    hi = random_tree(rng, 17, 40, n_refs=5, min_length=38)
    arith = ("add", "sub", "mul", "div", "sin", "cos", "n2", "neg", "abs", "max", "min")
    lo = tuple(random_tree(rng, 17, 15, operators=arith, min_length=13) for _ in range(5))
    reward = HierarchicalReward(hi, lo)
    values = node_values(reward, rng.normal(size=17))
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        render_tree_svg(reward, values=values, selected=("lo:3", ()))
        out.append(time.perf_counter() - t0)
    return out, len(hi) + sum(len(t) for t in lo)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=200, help="set_frame calls to time")
    ap.add_argument("--renders", type=int, default=100, help="tree renders to time")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    results: dict = {"machine": "2-core CPU"}
    times, length = measure_set_frame(args.frames)
    results["set_frame"] = {**latency_stats(times), "episode_length": length}
    times, size = measure_tree_render(args.renders)
    results["tree_render"] = {**latency_stats(times), "nodes": size}
    for key, target in (("set_frame", "mean ≤ 50 ms"), ("tree_render", "≤ 10 ms")):
        r = results[key]
        print(f"{key:<12} mean {r['mean_ms']:7.2f} ms   median {r['median_ms']:7.2f} ms   p95 {r['p95_ms']:7.2f} ms"
              f"   best {r['best_ms']:7.2f} ms   (n={r['n']}; target {target})")
    print(f"episode: {length} frames; tree: {size} nodes")
    write_json(args.json, results)


if __name__ == "__main__":
    main()
