"""Does the learned reward track the task's progress, and how much of the return is it?

    python benchmarks/bench_progress.py SESSION [SESSION ...] [--samples 20480] [--json PATH]

Each SESSION is a finished training session folder of a method with a symbolic bonus on a
locomotion task (an input named ``forward_velocity``) with a checkpoint. Every stored
reward version is evaluated on the last ``--samples`` agent transitions of the
checkpoint's policy buffer; its Spearman rank correlation with the forward velocity there
says whether the tree pays for moving forward on the states the final policy visits
(+1: a monotone function of it). From ``metrics.jsonl``, over the last 10 % of epochs
(as the bench's final return), the median episode bonus ``beta * sum(b / sigma)``
(augmented minus task return) against the median task return says how much of what the
agent is paid the bonus is; for a run with ``normalize_reward`` both are put in the units the
agent was paid in, the task reward divided by the normaliser's return std at the checkpoint
(``task_reward_scale``).

A share of the return can hide a bonus that steers the policy: the policy gradient compares
actions in the same state, and a tree that reads the action pays for it on the very step.
So the final version is also put on the reward's per-step scale, ``u = beta * clip(b /
sigma)`` with the ``sigma`` of the last epoch, and the script reports the spread of ``u``
and of its *action part* ``u(s, a) - u(s, a')``, ``a'`` the action of another, random
transition of the same buffer, beside the mean task reward per step and, where the task
has one, the action part of its own control cost ``w * |a|^2`` under the same swap (the
only term of a MuJoCo locomotion reward that the action pays on the very step).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
from common import latest_buffer_inputs, open_checkpointed_session, report_sessions
from scipy.stats import spearmanr

from iil_studio.agent.symbolic_reward import DEFAULT_CLIP
from iil_studio.symbolic.evaluate import evaluate
from iil_studio.tasks import get_task, task_inputs
from iil_studio.training.loop import TrainConfig

PROGRESS_INPUT = "forward_velocity"


def run_session(folder: Path, samples: int) -> dict:
    """Rank correlations of every version with the forward velocity, and the bonus's share."""
    session = open_checkpointed_session(folder)
    config = TrainConfig.from_dict(session.config)
    column = task_inputs(config.env).index(PROGRESS_INPUT)
    if column is None:
        raise SystemExit(f"{folder}: task {config.env} has no input named {PROGRESS_INPUT!r}")
    versions = session.reward_versions()
    if not versions:
        raise SystemExit(f"{folder}: method {config.method} stored no reward version")
    x = latest_buffer_inputs(session, samples)
    rho = {}
    for v in versions:
        b = evaluate(v.reward, x)
        # A constant tree has no rank order: no correlation to report, not a zero.
        rho[v.version] = float(spearmanr(b, x[:, column]).statistic) if np.ptp(b) > 0 else None
    rows = [r for r in session.metrics() if r.get("task_return") is not None and r.get("augmented_return") is not None]
    tail = rows[-max(1, len(rows) // 10):] if rows else []
    # With --normalize-reward the agent is paid the task reward divided by the running std
    # of its returns, and the augmented return is in those units: compare in them.
    scale = task_reward_scale(session, config)
    task = float(np.median([r["task_return"] * scale for r in tail])) if tail else float("nan")
    bonus = (float(np.median([r["augmented_return"] - r["task_return"] * scale for r in tail]))
             if tail else float("nan"))
    spec = get_task(config.env)
    base = gym.make(spec.base_env)
    ctrl_cost_weight = getattr(base.unwrapped, "_ctrl_cost_weight", None)
    base.close()
    step = per_step_bonus(x, versions[-1].reward, len(spec.obs_names), config.beta,
                          rows[-1].get("bonus_std") if rows else None, ctrl_cost_weight)
    step["ctrl_cost_action_std"] *= scale  # the control cost is part of the task reward
    lengths = [r["episode_length"] for r in tail if r.get("episode_length")]
    task_per_step = task / float(np.median(lengths)) if lengths else float("nan")
    live = [r for r in rho.values() if r is not None]
    final = rho[versions[-1].version]
    summary = (f"{'n/a' if final is None else f'{final:+.2f}'} for the final version, "
               + (f"{min(live):+.2f} to {max(live):+.2f} over the versions (median {np.median(live):+.2f})"
                  if live else "every version constant"))
    return {"session": folder.name, "folder": str(folder), "env": config.env, "method": config.method,
            "samples": int(x.shape[0]), "forward_velocity_mean": float(x[:, column].mean()),
            "rho_final": final, "rho_median": float(np.median(live)) if live else None,
            "rho_min": min(live) if live else None, "rho_max": max(live) if live else None,
            "rho_summary": summary, "rho_per_version": rho, "episode_task_return": task, "episode_bonus": bonus,
            "bonus_share": abs(bonus) / (abs(task) + abs(bonus)) if tail and (task or bonus) else float("nan"),
            "task_reward_per_step": task_per_step, "task_reward_scale": scale, **step}


def task_reward_scale(session, config: TrainConfig) -> float:
    """What the agent's task reward was multiplied by at the checkpoint: 1, or with
    ``normalize_reward`` ``1 / sqrt(var + 1e-8)`` of the normaliser's return statistics."""
    if not config.normalize_reward:
        return 1.0
    state = json.loads((session.checkpoint / "state.json").read_text())
    stats = state.get("reward_statistics") or []
    if not stats:
        raise SystemExit(f"{session.folder}: normalize_reward is set but the checkpoint has no reward statistics")
    return 1.0 / math.sqrt(float(stats[0][1]) + 1e-8)


def per_step_bonus(x: np.ndarray, reward, n_obs: int, beta: float, sigma: float | None,
                   ctrl_cost_weight: float | None) -> dict:
    """Spread of the final tree's per-step bonus ``beta * clip(b / sigma)`` on the inputs ``x``
    and of its action part (each row's action swapped for another row's), and the action part
    of the control cost ``ctrl_cost_weight * |a|^2`` under the same swap; NaN where unknown."""
    nan = float("nan")
    swapped = x.copy()
    swapped[:, n_obs:] = x[np.random.default_rng(0).permutation(len(x)), n_obs:]
    ctrl = (float((ctrl_cost_weight * ((x[:, n_obs:] ** 2).sum(1) - (swapped[:, n_obs:] ** 2).sum(1))).std())
            if ctrl_cost_weight is not None else nan)
    if not sigma or not np.isfinite(sigma):
        return {"bonus_step_std": nan, "bonus_step_action_std": nan, "sigma": nan, "ctrl_cost_action_std": ctrl}

    def u(inputs: np.ndarray) -> np.ndarray:
        return beta * np.clip(evaluate(reward, inputs) / sigma, -DEFAULT_CLIP, DEFAULT_CLIP)

    per_step = u(x)
    return {"bonus_step_std": float(per_step.std()), "bonus_step_action_std": float((per_step - u(swapped)).std()),
            "sigma": float(sigma), "ctrl_cost_action_std": ctrl}


LINE = ("{session}: rank correlation of the tree with forward_velocity {rho_summary}; last 10 % of epochs: "
        "bonus {episode_bonus:+.1f} an episode against a task return of {episode_task_return:.1f} "
        "({bonus_share:.1%} of the total); per step, the final version's bonus has a standard deviation of "
        "{bonus_step_std:.4f}, and swapping the action for another moves it by {bonus_step_action_std:.4f} "
        "(standard deviation; the control cost by {ctrl_cost_action_std:.4f}), against a mean task reward of "
        "{task_reward_per_step:.2f} a step")

if __name__ == "__main__":
    report_sessions(__doc__, run_session, LINE, samples=20_480)
