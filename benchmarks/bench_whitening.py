"""How the explanations reach the policy: their whitened spread at a session's checkpoint.

    python benchmarks/bench_whitening.py SESSION [SESSION ...] [--samples 20480] [--json PATH]

Each SESSION is a training session folder of a method with explanations (``iil-re``,
``iil-e``) with a checkpoint. The tree in force at the checkpoint is explained on the last
``--samples`` agent inputs of its policy buffer, and each explanation slot is whitened with
the checkpoint's ``VecNormalize`` (its statistics, epsilon and clip), as the policy sees it. A
slot whose node varies (std > 1e-6 before whitening) should come out with a standard
deviation near 1: far below, its statistics belong to other nodes and the input is squashed
towards a constant; far above, it is inflated towards the clip. Prints, per session, the
live slots, how many are squashed (whitened std < 0.5) or inflated (> 2), and the median.
"""

from __future__ import annotations

import json
import pickle
import statistics
from pathlib import Path

import numpy as np
from common import latest_buffer_inputs, open_checkpointed_session, report_sessions

from iil_studio.symbolic.explain import explain, explanation_size
from iil_studio.training.loop import TrainConfig

SQUASHED, INFLATED = 0.5, 2.0


def run_session(folder: Path, samples: int) -> dict:
    """The whitened spread of each live explanation slot at the session's checkpoint."""
    session = open_checkpointed_session(folder)
    ck = session.checkpoint
    state = json.loads((ck / "state.json").read_text())
    version = next((v for v in session.reward_versions() if v.version == state["version"]), None)
    if version is None:
        raise SystemExit(f"{folder}: reward version {state['version']} of the checkpoint is not stored")
    with open(ck / "vecnormalize.pkl", "rb") as f:
        vecnormalize = pickle.load(f)  # a checkpoint our own loop wrote (VecNormalize.save)
    rms = vecnormalize.obs_rms
    x = latest_buffer_inputs(session, samples)
    e = explain(version.reward, x)
    p = explanation_size()
    newest = slice(rms.mean.shape[0] - p, rms.mean.shape[0])  # the window's last position, e_{t-1}
    clip = vecnormalize.clip_obs
    z = np.clip((e - rms.mean[newest]) / np.sqrt(rms.var[newest] + vecnormalize.epsilon), -clip, clip)
    live = [j for j in range(p) if e[:, j].std() > 1e-6]
    spread = [float(z[:, j].std()) for j in live]
    return {"session": folder.name, "folder": str(folder), "step": int(state["step"]), "version": int(state["version"]),
            "explanation_statistics": TrainConfig.from_dict(session.config).explanation_statistics,
            "live_slots": len(live), "squashed": sum(s < SQUASHED for s in spread),
            "inflated": sum(s > INFLATED for s in spread),
            "median_std": statistics.median(spread) if spread else float("nan"),
            "min_std": min(spread) if spread else float("nan"), "per_slot_std": dict(zip(live, spread))}


LINE = ("{session} ({explanation_statistics}, step {step:,}, version {version}): {live_slots} live slots, "
        f"{{squashed}} squashed (std < {SQUASHED}), {{inflated}} inflated (> {INFLATED}), "
        "whitened std median {median_std:.2f}, lowest {min_std:.2f}")

if __name__ == "__main__":
    report_sessions(__doc__, run_session, LINE, samples=20_480)
