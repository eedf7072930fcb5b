"""Flat against hierarchical discovery on real GAIL costs: the learned tree's disagreement.

    python benchmarks/bench_disagreement.py SESSION [SESSION ...] --budget 30 --json PATH

Each SESSION is a training session folder (``iil-studio train`` or ``iil-studio bench``
with an ``iil-*`` method) holding ``cost_dataset.npz``: the balanced (s, a, c) data of
its last refit, with c the GAIL discriminator's cost. On that same data, a flat and a
hierarchical search run with the same budget and seed, and the figures the paper reports
are printed for both on the held-out share of the data: disagreement (share of samples
with |x - c| > 0.1, section 4.4.3), R and RMSE, with the tree's length.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from common import write_json

from iil_studio.discovery import DiscoveryConfig, discover, load_dataset
from iil_studio.symbolic.text import to_infix
from iil_studio.symbolic.tree import as_tree

MODES = ("flat", "hierarchical")


def run_session(folder: Path, budget: float, seed: int) -> dict:
    """Both searches on one session's cost data."""
    ds = load_dataset(folder / "cost_dataset.npz")
    row: dict = {"session": folder.name, "samples": ds.n}
    for mode in MODES:
        res = discover(ds, DiscoveryConfig(mode=mode, budget_seconds=budget, seed=seed))
        held = res.metrics["holdout"] or res.metrics["train"]
        tree = as_tree(res.best)
        row[mode] = {"disagreement": held.disagreement, "r": held.r, "rmse": held.rmse, "length": len(tree),
                     "iterations": res.iterations, "tree": to_infix(tree, ds.inputs)}
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sessions", nargs="+", type=Path, help="session folders holding cost_dataset.npz")
    ap.add_argument("--budget", type=float, default=30.0, help="seconds per search (default 30)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = ap.parse_args()
    missing = [str(s) for s in args.sessions if not (s / "cost_dataset.npz").is_file()]
    if missing:
        ap.error(f"no cost_dataset.npz in: {', '.join(missing)} (only iil-* sessions past their first tree have one)")
    rows = []
    for folder in args.sessions:
        row = run_session(folder, args.budget, args.seed)
        rows.append(row)
        cells = "  ".join(f"{m}: {100 * row[m]['disagreement']:5.1f} % R={row[m]['r']:.3f} len={row[m]['length']}"
                          for m in MODES)
        print(f"{row['session']:<45} {cells}", flush=True)
    summary = {m: {"disagreement_mean": statistics.mean(r[m]["disagreement"] for r in rows),
                   "r_mean": statistics.mean(r[m]["r"] for r in rows)} for m in MODES}
    for m in MODES:
        print(f"{m}: mean disagreement {100 * summary[m]['disagreement_mean']:.1f} %, mean R {summary[m]['r_mean']:.3f}"
              f" over {len(rows)} session(s), {args.budget:.0f} s each")
    write_json(args.json, {"budget": args.budget, "seed": args.seed, "rows": rows, "summary": summary})


if __name__ == "__main__":
    main()
