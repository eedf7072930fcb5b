"""How much the symbolic bonus weighed at a session's checkpoint, against what beta asks.

    python benchmarks/bench_bonus_scale.py SESSION [SESSION ...] [--samples 10240] [--json PATH]

Each SESSION is a training session folder of a method with a symbolic bonus (``iil-r``,
``iil-re``, ``ppo-gp``) with a checkpoint. Every stored reward version is evaluated on the
last ``--samples`` agent transitions of the checkpoint's policy buffer, and the standard
deviation of its discounted returns is estimated there as the loop does at a swap
(:func:`~iil_studio.agent.symbolic_reward.bonus_return_statistics`). The wrapper divides the
bonus by its own ``sigma`` (the checkpoint's normaliser); the ratio ``own / divided by`` of
the tree in force is how many times the weight ``beta`` asks for its bonus carried: 1 when
the statistics belong to that tree. The spread of the versions' own ``sigma`` on the same
states says how far apart in scale the run's trees were.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from common import latest_buffer_inputs, open_checkpointed_session, report_sessions

from iil_studio.agent.symbolic_reward import RETURN_EPSILON, bonus_return_statistics
from iil_studio.symbolic.evaluate import evaluate
from iil_studio.training.loop import TrainConfig

#: The discount of the bonus's running return: the wrapper's default, which the loop keeps.
GAMMA = 0.99


def run_session(folder: Path, samples: int) -> dict:
    """The bonus scale of every version and of the normaliser at the session's checkpoint."""
    session = open_checkpointed_session(folder)
    config = TrainConfig.from_dict(session.config)
    state = json.loads((session.checkpoint / "state.json").read_text())
    stats = state.get("bonus_statistics") or []
    if not stats:
        raise SystemExit(f"{folder}: method {config.method} trains without a symbolic bonus")
    x = latest_buffer_inputs(session, samples)
    own = {}
    for v in session.reward_versions():
        _, var, _ = bonus_return_statistics(evaluate(v.reward, x), GAMMA)
        own[v.version] = math.sqrt(var + RETURN_EPSILON)
    divided_by = math.sqrt(stats[0][2] + RETURN_EPSILON)
    in_force = own[int(state["version"])]
    values = list(own.values())
    return {"session": folder.name, "folder": str(folder), "bonus_statistics": config.bonus_statistics,
            "step": int(state["step"]), "version": int(state["version"]), "samples": int(x.shape[0]),
            "sigma_divided_by": divided_by, "sigma_own": in_force, "weight_vs_beta": in_force / divided_by,
            "sigma_versions_min": min(values), "sigma_versions_median": float(np.median(values)),
            "sigma_versions_max": max(values), "sigma_per_version": own}


LINE = ("{session} ({bonus_statistics}, step {step:,}, version {version}): bonus divided by sigma "
        "{sigma_divided_by:.3g}, the tree's own {sigma_own:.3g}: weight {weight_vs_beta:.2f} x beta's; the "
        "versions' own sigma {sigma_versions_min:.3g}-{sigma_versions_max:.3g} (median {sigma_versions_median:.3g})")

if __name__ == "__main__":
    report_sessions(__doc__, run_session, LINE, samples=10_240)
