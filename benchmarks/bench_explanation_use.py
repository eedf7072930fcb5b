"""Does a trained agent act on its explanations? The final policy of a session with
explanations, run as trained and with its explanation summary ``e_bar_t`` set to zero.

    python benchmarks/bench_explanation_use.py SESSION [SESSION ...] [--samples 5000] [--json PATH]

Each SESSION is a finished ``iil-re`` or ``iil-e`` session folder with a checkpoint. The
session is resumed as training would resume it (its latest reward in force, its observation
normaliser frozen) and its policy acts deterministically for ``--samples`` steps, twice from
the same seed: as trained, and with the features extractor's ``e_bar_t`` replaced by zeros
(for a gated extractor this is closing the gate; for the paper's network it removes
the GRU's output the actor was trained with). Reported per session: the mean task return of
the episodes each run completed, and, on the observations of the run as trained, how far
the action moves when ``e_bar_t`` is zeroed (mean absolute change over action entries,
against the mean absolute action). A policy that ignores its explanations keeps both.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from common import open_checkpointed_session, report_sessions

from iil_studio.agent.explanation_policy import ExplanationExtractor
from iil_studio.training.loop import TrainingLoop


def _zero_summary(module: ExplanationExtractor, inputs: tuple, out: torch.Tensor) -> torch.Tensor:
    return torch.cat((out[:, : module.obs_dim], torch.zeros_like(out[:, module.obs_dim:])), dim=1)


def _rollout(loop: TrainingLoop, steps: int, seed: int) -> tuple[list[float], np.ndarray]:
    """Completed episodes' task returns and the (steps, obs) normalised observations seen."""
    venv, recorder = loop.venv, loop.recorders[0]
    venv.seed(seed)
    obs = venv.reset()
    recorder.episode_summaries()  # forget the training's episodes
    returns, seen = [], []
    for _ in range(steps):
        seen.append(obs[0].copy())
        action, _ = loop.model.predict(obs, deterministic=True)
        obs, _, dones, _ = venv.step(action)
        if dones[0]:
            # The recorder sits under every reward wrapper: its returns are the task's own,
            # whatever normalisation the agent was paid through.
            returns.extend(summary[0] for summary in recorder.episode_summaries())
    return returns, np.asarray(seen, dtype=np.float32)


def run_session(folder: Path, samples: int) -> dict:
    """Both runs of one session's final policy; see the module docstring."""
    torch.set_num_threads(1)  # as in training: one-sample forward passes only lose by threads
    session = open_checkpointed_session(folder)
    loop = TrainingLoop.resume(session)
    if not loop.method.explanations:
        raise SystemExit(f"{folder}: method {loop.config.method} has no explanations")
    loop.venv.training = False  # the normaliser's statistics stay as trained
    loop.venv.norm_reward = False
    extractor = loop.model.policy.features_extractor
    if not isinstance(extractor, ExplanationExtractor):
        raise SystemExit(f"{folder}: the policy has no explanation extractor")
    trained, seen = _rollout(loop, samples, seed=10_000)
    hook = extractor.register_forward_hook(_zero_summary)
    try:
        zeroed, _ = _rollout(loop, samples, seed=10_000)
        a_zero, _ = loop.model.predict(seen, deterministic=True)
    finally:
        hook.remove()
    a_trained, _ = loop.model.predict(seen, deterministic=True)
    gate = extractor.gate.detach().abs().mean().item() if extractor.gate is not None else None
    row = {"session": folder.name, "method": loop.config.method, "gate": loop.config.explanation_gate,
            "gate_mean_abs": gate, "steps": samples,
            "return_trained": float(np.mean(trained)) if trained else float("nan"), "episodes_trained": len(trained),
            "return_zeroed": float(np.mean(zeroed)) if zeroed else float("nan"), "episodes_zeroed": len(zeroed),
            "action_change": float(np.abs(a_trained - a_zero).mean()),
            "action_scale": float(np.abs(a_trained).mean())}
    print(f"{folder.name}: done", flush=True)
    return row


if __name__ == "__main__":
    report_sessions(__doc__, run_session,
                    "{session}: gate {gate} (mean |g| {gate_mean_abs}); task return as trained {return_trained:.1f} "
                    "({episodes_trained} episodes), e_bar zeroed {return_zeroed:.1f} ({episodes_zeroed}); "
                    "action change {action_change:.4f} against mean |a| {action_scale:.3f}", samples=5000)
