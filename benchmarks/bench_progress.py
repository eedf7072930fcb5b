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
agent is paid the bonus is.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from common import latest_buffer_inputs, open_checkpointed_session, report_sessions
from scipy.stats import spearmanr

from iil_studio.symbolic.evaluate import evaluate
from iil_studio.tasks import task_inputs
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
    task = float(np.median([r["task_return"] for r in tail])) if tail else float("nan")
    bonus = float(np.median([r["augmented_return"] - r["task_return"] for r in tail])) if tail else float("nan")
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
            "bonus_share": abs(bonus) / (abs(task) + abs(bonus)) if tail and (task or bonus) else float("nan")}


LINE = ("{session}: rank correlation of the tree with forward_velocity {rho_summary}; last 10 % of epochs: "
        "bonus {episode_bonus:+.1f} an episode against a task return of {episode_task_return:.1f} "
        "({bonus_share:.1%} of the total)")

if __name__ == "__main__":
    report_sessions(__doc__, run_session, LINE, samples=20_480)
