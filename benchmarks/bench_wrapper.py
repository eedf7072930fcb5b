"""Cost of the symbolic reward in the environment loop: steps/s of the bare task against
SymbolicRewardWrapper with the bonus, and with the bonus plus explanations, in one run.

    python benchmarks/bench_wrapper.py [--steps 2000] [--repeats 31] [--json out.json]

The tree is a random 30-40 token tree over all operators. The environments are timed in
rounds: each round times one block of ``--steps`` random steps of every variant, in a fresh
random order, and the slowdown reported is the median over rounds of each variant's time
against the bare task's time in the same round, with its quartiles. The rounds are paired
because on a shared machine the speed drifts by more than the effect between blocks a
second apart; the best steps/s of each variant over all rounds is kept too. A fourth
environment, "floor", is a wrapper that enters compiled code once per step with the same
arguments and writes the same ``info`` keys but does no work: what any wrapper built this
way pays, against which the bonus and explanations can be read.

``--breakdown`` times instead the part of each variant's step that runs after the task's own
``env.step`` has returned (the median over rounds of its mean nanoseconds per step, resets
not included): where the wrapper's cost goes. It adds a wrapper with no tree (the constant 0)
and one whose caller keeps every observation, so that each step makes a new array instead
of reusing the wrapper's row (its own ``append`` is timed too).

``--against OLD/iil_studio/agent/symbolic_reward.py`` adds the wrapper of another checkout
(loaded from that file) as two more variants in the same rounds (in either mode), so that a
change to the wrapper is measured against the code before it in one process, where drift
between runs cannot tell them apart. Each variant is then also compared with its
counterpart round by round (``change``: the median over rounds of its time against the
other's, minus 1, with quartiles and the share of rounds it was the faster): on this
machine the quartiles of one variant's figures span tens of percent, and two medians
taken apart moved by more than a change of 0.2 µs a step, which the paired figure shows.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from collections import deque
from pathlib import Path

import gymnasium as gym
import numpy as np
from common import write_json
from numba import njit, types

from iil_studio.agent import SymbolicRewardWrapper, steps_per_second
from iil_studio.agent.symbolic_reward import _array, _direct
from iil_studio.symbolic.tree import random_tree
from iil_studio.tasks import task_inputs


@njit(cache=True, _nrt=False)  # as the wrapper's compiled step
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
        if nonfinite:
            info["symbolic_nonfinite"] = nonfinite
        if guarded:
            info["reward_guarded"] = True
        return obs, reward, terminated, truncated, info


def paired_rounds(envs: dict[str, gym.Env], repeats: int, seed: int, measure) -> dict[str, list[float]]:
    """``repeats`` rounds of ``measure(env, round)`` once per variant, in a fresh random order
    each round; the figures of each variant, round by round."""
    rng = np.random.default_rng(seed)
    names = list(envs)
    figures: dict[str, list[float]] = {name: [] for name in names}
    for r in range(repeats):
        for i in rng.permutation(len(names)):
            figures[names[i]].append(measure(envs[names[i]], r))
    return figures


AGAINST = " (against)"


def against_change(times: dict[str, np.ndarray]) -> dict:
    """Each variant that has a ``name (against)`` counterpart against it, round by round:
    ``median`` and ``quartiles`` of ``time / counterpart's time - 1`` and ``faster``, the
    share of rounds with a ratio below 1 (see the module docstring)."""
    out = {}
    for name in times:
        other = times.get(name + AGAINST)
        if other is not None:
            ratio = np.asarray(times[name]) / np.asarray(other) - 1.0
            out[name] = {"median": float(np.median(ratio)),
                         "quartiles": [float(q) for q in np.percentile(ratio, [25, 75])],
                         "faster": float(np.mean(ratio < 0.0))}
    return out


def time_variants(envs: dict[str, gym.Env], steps: int, repeats: int, seed: int = 0) -> dict:
    """Rounds of one timed block per variant, in random order; see the module docstring.

    :return: ``steps_per_s`` (best of the rounds), ``slowdown`` (median over rounds of
        ``time / bare time - 1``), ``slowdown_quartiles`` (25th and 75th percentiles) and
        ``change`` (:func:`against_change`; empty without ``--against``).
    """
    rates = paired_rounds(envs, repeats, seed, lambda env, r: steps_per_second(env, steps))
    bare = np.asarray(rates["bare"])
    ratio = {name: bare / np.asarray(r) - 1.0 for name, r in rates.items()}
    return {"steps_per_s": {k: float(max(v)) for k, v in rates.items()},
            "slowdown": {k: float(np.median(v)) for k, v in ratio.items()},
            "slowdown_quartiles": {k: [float(q) for q in np.percentile(v, [25, 75])] for k, v in ratio.items()},
            "change": against_change({k: 1.0 / np.asarray(v) for k, v in rates.items()})}


class _Clock(gym.Wrapper):
    """Notes the time at which the task's step returns, under the wrapper being timed."""

    returned = 0

    def step(self, action):
        out = self.env.step(action)
        _Clock.returned = time.perf_counter_ns()
        return out


class KeepingWrapper(SymbolicRewardWrapper):
    """The explained wrapper under a caller that keeps the last 256 observations it is given
    (a trajectory buffer): the wrapper's spare row is free again only once it leaves them, so
    all but one step in 256 make a new array."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._kept: deque = deque(maxlen=256)

    def reset(self, **kwargs):
        out = super().reset(**kwargs)
        self._kept.append(out[0])
        return out

    def step(self, action):
        out = super().step(action)
        self._kept.append(out[0])
        return out


def _ns_after_step(env: gym.Env, steps: int, seed: int) -> float:
    """Mean ns per step from the task's step returning (:class:`_Clock`) to ``env.step``
    returning, over ``steps`` random steps."""
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(steps)]
    env.reset(seed=seed)
    step, clock, total = env.step, time.perf_counter_ns, 0
    for action in actions:
        _, _, terminated, truncated, _ = step(action)
        total += clock() - _Clock.returned
        if terminated or truncated:
            env.reset()
    return total / steps


def time_after_step(envs: dict[str, gym.Env], steps: int, repeats: int, seed: int = 0) -> dict:
    """Rounds as in :func:`time_variants`, each variant built on a :class:`_Clock`: the median
    over rounds of the mean nanoseconds per step from the task's step returning to the
    variant's step returning (its own work, on the caches the task's step left)."""
    per_round = paired_rounds(envs, repeats, seed, lambda env, r: _ns_after_step(env, steps, seed + r))
    return {"ns_after_task_step": {k: float(np.median(v)) for k, v in per_round.items()},
            "change": against_change(per_round)}


def against_variants(against: type | None, make, tree) -> dict[str, gym.Env]:
    """The ``--against`` checkout's wrapper, bonus and bonus with explanations, each on a
    fresh ``make()``; none without ``--against``."""
    if against is None:
        return {}
    return {"bonus" + AGAINST: against(make(), tree),
            "bonus+explanations" + AGAINST: against(make(), tree, explanations=True)}


def print_change(change: dict) -> None:
    """One line per variant compared with its ``(against)`` counterpart."""
    for name, c in change.items():
        print(f"  {name} against {name}{AGAINST}: {100 * c['median']:+.1f}% time per step "
              f"[{100 * c['quartiles'][0]:+.1f}, {100 * c['quartiles'][1]:+.1f}], faster in "
              f"{100 * c['faster']:.0f}% of rounds")


def load_wrapper(path: Path) -> type:
    """``SymbolicRewardWrapper`` of the module at ``path`` (another checkout's copy)."""
    spec = importlib.util.spec_from_file_location("against_symbolic_reward", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"{path}: not a Python module")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # numba's cache and dataclasses look the module up by name
    spec.loader.exec_module(module)
    return module.SymbolicRewardWrapper


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=31)
    ap.add_argument("--envs", default="InvertedPendulum-v5,Hopper-v5,HalfCheetah-v5,Walker2d-v5,Ant-v5")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--against", type=Path, default=None,
                    help="symbolic_reward.py of another checkout, timed as the variants '… (against)'")
    ap.add_argument("--breakdown", action="store_true",
                    help="time each variant's own work after the task's step instead (see the docstring)")
    args = ap.parse_args()
    against = load_wrapper(args.against) if args.against else None
    out = {}
    for env_id in args.envs.split(","):
        tree = random_tree(np.random.default_rng(3), task_inputs(env_id).size, max_length=40, min_length=30)
        if args.breakdown:
            envs = {
                "nothing": gym.Wrapper(_Clock(gym.make(env_id))),
                "floor": FloorWrapper(_Clock(gym.make(env_id))),
                "no tree": SymbolicRewardWrapper(_Clock(gym.make(env_id)), None),
                "bonus": SymbolicRewardWrapper(_Clock(gym.make(env_id)), tree),
                "bonus+explanations": SymbolicRewardWrapper(_Clock(gym.make(env_id)), tree, explanations=True),
                "bonus+explanations, kept": KeepingWrapper(_Clock(gym.make(env_id)), tree, explanations=True),
                **against_variants(against, lambda e=env_id: _Clock(gym.make(e)), tree),
            }
            for env in envs.values():
                steps_per_second(env, 500)
            res = time_after_step(envs, args.steps, args.repeats)
            out[env_id] = {"tree_tokens": len(tree), "steps": args.steps, "rounds": args.repeats, **res}
            print(f"{env_id} (tree of {len(tree)} tokens; ns per step after the task's step, median over "
                  f"{args.repeats} rounds): " + ", ".join(f"{k} {v:,.0f}" for k, v in res["ns_after_task_step"].items()))
            print_change(res["change"])
            continue
        envs = {
            "bare": gym.make(env_id),
            "floor": FloorWrapper(gym.make(env_id)),
            "bonus": SymbolicRewardWrapper(gym.make(env_id), tree),
            "bonus+explanations": SymbolicRewardWrapper(gym.make(env_id), tree, explanations=True),
            **against_variants(against, lambda e=env_id: gym.make(e), tree),
        }
        for env in envs.values():
            steps_per_second(env, 500)  # warm-up: numba cache load, MuJoCo buffers
        res = time_variants(envs, args.steps, args.repeats)
        out[env_id] = {"tree_tokens": len(tree), "steps": args.steps, "rounds": args.repeats, **res}
        print(f"{env_id} (tree of {len(tree)} tokens; median over {args.repeats} rounds, quartiles): " + ", ".join(
            f"{k} {res['steps_per_s'][k]:,.0f} steps/s ({100 * res['slowdown'][k]:+.1f}% "
            f"[{100 * res['slowdown_quartiles'][k][0]:+.1f}, {100 * res['slowdown_quartiles'][k][1]:+.1f}])"
            for k in envs))
        print_change(res["change"])
    write_json(args.json, out)


if __name__ == "__main__":
    main()
