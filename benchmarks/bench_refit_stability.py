"""How much the reward tree, and with it what each explanation slot reports, changes from one
refit to the next in a finished session.

    python benchmarks/bench_refit_stability.py SESSION [SESSION ...] [--samples 20000] [--json PATH]

Each SESSION is a training session folder of an iIL method. For every pair of consecutive
reward versions it counts the explanation slots (:func:`~iil_studio.symbolic.explain.explanation_indices`,
the nodes at depth <= 3 of the flattened tree in pre-order) of the older version whose node
the newer one has in the same slot: the same subtree, constants included, so that the slot
reports the same quantity. An agent that learnt what slot ``j`` means keeps that knowledge
only for such slots; over every refit, one that kept the tree in force keeps every slot. It also scores every version on the session's last cost dataset (its
first ``--samples`` rows), R = 1 / (1 + NRMSE), which says how much fit a swap bought on the
data the last refit saw, and lists the refits that kept the tree in force
(``TrainConfig.swap_margin``) with the search's R of the tree it found and of the one kept,
and, for sessions that store it, what each swap gained in the search's R over the tree it
replaced.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from common import report_sessions

from iil_studio.discovery.training_signal import fit_metrics
from iil_studio.symbolic.evaluate import evaluate
from iil_studio.symbolic.explain import explanation_indices
from iil_studio.symbolic.tree import Reward, Tree, as_tree
from iil_studio.training.loop import TrainConfig
from iil_studio.training.session import Session


def slot_nodes(reward: Reward) -> list[str]:
    """The subtree (prefix text) in each filled explanation slot of ``reward``."""
    tree = as_tree(reward)
    return [Tree.trusted(tree.tokens[i : tree.subtree_end(i)]).prefix() for i in explanation_indices(tree)]


def run_session(folder: Path, samples: int) -> dict:
    """Slot persistence across the session's consecutive versions, and every version's fit
    on its last cost dataset."""
    session = Session.open(folder.name, folder.parent)
    config = TrainConfig.from_dict(session.config)
    versions = session.reward_versions()
    if len(versions) < 2:
        raise SystemExit(f"{folder}: {len(versions)} reward version(s); nothing to compare")
    same = filled = identical = 0
    for old, new in zip(versions, versions[1:]):
        a, b = slot_nodes(old.reward), slot_nodes(new.reward)
        filled += len(a)
        same += sum(1 for j, node in enumerate(a) if j < len(b) and b[j] == node)
        identical += a == b
    data = session.load_cost_dataset()
    r_last = {}
    if data is not None:
        X, cost, _ = data
        X, cost = X[:samples], cost[:samples]
        r_last = {v.version: fit_metrics(evaluate(v.reward, X), cost).r for v in versions}
    kept = [e for e in session.events() if e.get("kind") == "refit_kept"]
    gains = [e["found_r"] - e["kept_r"] for e in kept]
    # Over every refit, a kept one leaving each slot its node: what the agent sees change.
    slots_of = {v.version: len(slot_nodes(v.reward)) for v in versions}
    kept_slots = sum(slots_of.get(int(e["version"]), 0) for e in kept)
    # Sessions since the setting existed store the search's R of each refit's tree and of the
    # tree it replaced.
    swaps = [v.metadata["search_r"] - v.metadata["search_r_replaced"] for v in versions
             if "search_r_replaced" in v.metadata]
    last_two = list(r_last.values())[-2:]
    return {"session": folder.name, "folder": str(folder), "method": config.method,
            "swap_margin": config.swap_margin, "versions": len(versions), "refits_kept": len(kept),
            "kept_gain_median": float(np.median(gains)) if gains else None,
            "swap_gain_median": float(np.median(swaps)) if swaps else None, "swap_gains": swaps,
            "slots_same": same / filled if filled else 0.0, "slot_pairs": len(versions) - 1,
            "slots_same_per_refit": (same + kept_slots) / (filled + kept_slots) if filled + kept_slots else 0.0,
            "refits": len(versions) - 1 + len(kept),
            "layouts_identical": identical,
            "r_last_data_per_version": r_last,
            "r_last_gain": (last_two[1] - last_two[0]) if len(last_two) == 2 else None}


LINE = ("{session} (margin {swap_margin:g}): {versions} versions, {refits_kept} of {refits} refits kept; explanation "
        "slots keeping their node from one version to the next {slots_same:.0%} (over every refit, kept ones "
        "included, {slots_same_per_refit:.0%}), identical layouts {layouts_identical}/{slot_pairs}; R of the last "
        "swap on the last cost data {r_last_gain:+.4f}")

if __name__ == "__main__":
    report_sessions(__doc__, run_session, LINE, samples=20_000)
