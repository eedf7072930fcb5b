"""Discovery benchmark: iteration speed, recovery of planted rewards, gplearn beside us, noise.

    python benchmarks/bench_discovery.py --json benchmarks/results/discovery.json

* speed — one generator iteration (sample 256 + evaluate on 10^4 samples + update), split
  into sampling, evaluation and update (median of ``--speed-iterations``), then a whole
  iteration with the genetic offspring, and the neighbourhood search's step beside it;
* recovery — every planted expression of :data:`PLANTED_HOPPER` over real Hopper-v5
  transitions, searched flat and hierarchical with ``--budget`` seconds each; recovered
  means R >= 0.999 on held-out samples or sympy equivalence with the planted tree; the
  time to recovery is when the best tree first met that;
* gplearn — ``SymbolicRegressor`` (standing for the paper's PPO-GP) on the same data with
  the same wall-clock budget, built from our operators
  (:mod:`iil_studio.discovery.genetic_programming`);
* rules — risk-seeking against REINFORCE (flat searches of ``--rules-budget`` seconds),
  the measurement behind the default update rule;
* noise — the suite again with Gaussian noise on the cost (paper, section 4.4.4): with
  probability ``--noise-p`` per sample, noise of std = RMS(c); recovery is checked
  against the clean held-out cost.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
from common import write_json

from iil_studio.discovery import CostDataset, DiscoveryConfig
from iil_studio.discovery.genetic_programming import fit_genetic_program
from iil_studio.discovery.planted import PLANTED_HOPPER, add_noise, collect_transitions, planted_dataset
from iil_studio.discovery.search import Discovery
from iil_studio.discovery.training_signal import fit_metrics
from iil_studio.symbolic.evaluate import evaluate
from iil_studio.symbolic.text import equivalent, to_infix
from iil_studio.symbolic.tree import Tree, as_tree

RECOVERED_R = 0.999


def bench_speed(X: np.ndarray, iterations: int, mode: str) -> dict:
    """Median seconds of sampling, evaluation and update per iteration."""
    ds, _ = planted_dataset(PLANTED_HOPPER[7], X)
    search = Discovery(ds, DiscoveryConfig(mode=mode, holdout=0.0, max_samples=10_000, seed=0))
    # "total" is sample + evaluate + update of the generator; "with_mutations" is a whole
    # search iteration, which also evaluates the offspring of elite trees.
    times: dict[str, list[float]] = {"sample": [], "evaluate": [], "update": [], "total": [], "with_mutations": []}
    if mode == "flat":
        lvl = search.flat
        for i in range(iterations + 2):
            t0 = time.perf_counter()
            batch, trees = lvl.sample(256, search.rng)
            t1 = time.perf_counter()
            r = search._score(trees[0])
            t2 = time.perf_counter()
            lvl.pg.step(batch, r[None, :])
            t3 = time.perf_counter()
            search._flat_iteration()
            t4 = time.perf_counter()
            if i >= 2:  # the first iterations pay for JIT compilation
                for k, v in zip(times, (t1 - t0, t2 - t1, t3 - t2, t3 - t0, t4 - t3)):
                    times[k].append(v)
    else:
        for i in range(iterations + 2):
            t0 = time.perf_counter()
            search._hierarchical_iteration()
            if i >= 2:
                times["with_mutations"].append(time.perf_counter() - t0)
        del times["sample"], times["evaluate"], times["update"], times["total"]
    # The neighbourhood search beside each iteration (its first calls score the enumerated
    # short trees; later ones expand kept trees' neighbourhoods).
    times["neighbourhood"] = []
    for _ in range(iterations):
        t0 = time.perf_counter()
        search._neighbourhood_step()
        times["neighbourhood"].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()} | {"samples": search.fit_data.n, "mode": mode}


def _recovered(tree: Tree, planted: Tree, heldout: CostDataset) -> tuple[bool, float]:
    r = fit_metrics(evaluate(tree, heldout.X), heldout.cost).r
    if r >= RECOVERED_R:
        return True, r
    return bool(equivalent(tree, planted)), r


def run_ours(ds: CostDataset, planted: Tree, clean_heldout: CostDataset, mode: str, budget: float, seed: int,
             rule: str = "risk_seeking", neighbourhood: int | None = None) -> dict:
    """One search; stops as soon as the best tree counts as recovered."""
    cfg = DiscoveryConfig(mode=mode, budget_seconds=budget, seed=seed, update_rule=rule)
    if neighbourhood is not None:
        cfg.neighbourhood = neighbourhood
    search = Discovery(ds, cfg)
    found: dict = {}
    last = {"key": None}

    def cb(p) -> bool:
        key = as_tree(p.best)
        if key != last["key"]:
            last["key"] = key
            ok, _ = _recovered(key, planted, clean_heldout)
            if ok:
                found["time"] = p.elapsed
                return False
        return True

    stopped = search.run(callback=cb)
    best = as_tree(search.best)
    ok, r = _recovered(best, planted, clean_heldout)
    return {
        "recovered": ok,
        "time": found.get("time", search.elapsed if ok else None),
        "heldout_r": r,
        "best": to_infix(best, ds.inputs),
        "iterations": search.iteration,
        "stopped": stopped,
    }


def run_gplearn(ds: CostDataset, clean_heldout: CostDataset, budget: float, seed: int) -> dict:
    """gplearn, one generation at a time (warm start) until the wall-clock budget is spent."""
    found: dict = {}
    last: dict = {"key": None, "r": -math.inf}
    t0 = time.perf_counter()

    def cb(generation: int, tree: Tree, r: float) -> bool:
        if tree != last["key"]:
            last["key"] = tree
            last["r"] = fit_metrics(evaluate(tree, clean_heldout.X), clean_heldout.cost).r
            if last["r"] >= RECOVERED_R:
                found["time"] = time.perf_counter() - t0
                return False
        return True

    res = fit_genetic_program(ds, budget, seed, callback=cb)
    return {
        "recovered": "time" in found,
        "time": found.get("time"),
        "heldout_r": last["r"],
        "best": to_infix(res.tree, ds.inputs),
        "generations": res.generations,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    ap.add_argument("--budget", type=float, default=60.0, help="seconds per search (default 60)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--speed-iterations", type=int, default=20)
    ap.add_argument("--only", default="speed,recovery,gplearn,noise,rules", help="comma-separated parts to run")
    ap.add_argument("--exprs", type=int, default=len(PLANTED_HOPPER), help="use the first N planted expressions")
    ap.add_argument("--pick", default=None, metavar="I,J,...", help="use only these planted expressions (0-based indices)")
    ap.add_argument("--noise-p", type=float, default=0.1)
    ap.add_argument("--neighbourhood", type=int, default=None, metavar="N",
                    help="trees per iteration for the neighbourhood search (default: the config's; 0: the generator "
                         "and genetic operators alone, the ablation)")
    ap.add_argument("--noise-budget", type=float, default=None, help="seconds per noisy search (default --budget)")
    ap.add_argument("--rules-budget", type=float, default=20.0,
                    help="seconds per search when comparing the update rules (part 'rules', flat searches)")
    args = ap.parse_args()
    parts = set(args.only.split(","))
    X = collect_transitions("Hopper-v5", 15_000, seed=args.seed)
    out: dict = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version()}, "budget": args.budget}
    if "speed" in parts:
        out["speed"] = [
            bench_speed(X, args.speed_iterations, "flat"),
            bench_speed(X, args.speed_iterations, "hierarchical"),
        ]
        for s in out["speed"]:
            keys = ("total", "sample", "evaluate", "update", "with_mutations", "neighbourhood")
            split = "  ".join(f"{k} {1000 * s[k]:.1f} ms" for k in keys if k in s)
            print(f"speed [{s['mode']}] per iteration: {split}  ({s['samples']} samples)")
    suites = {}
    exprs = PLANTED_HOPPER[: args.exprs]
    if args.pick:
        exprs = tuple(PLANTED_HOPPER[int(i)] for i in args.pick.split(","))
    for name in ("recovery", "noise"):
        if name not in parts:
            continue
        rows = []
        for expr in exprs:
            clean, planted = planted_dataset(expr, X)
            train, heldout = clean.split(0.2, args.seed)
            data = add_noise(train, args.noise_p, 1.0, args.seed) if name == "noise" else train
            row = {"planted": expr}
            budget = args.noise_budget if name == "noise" and args.noise_budget else args.budget
            for mode in ("flat", "hierarchical"):
                row[mode] = run_ours(data, planted, heldout, mode, budget, args.seed, neighbourhood=args.neighbourhood)
            if name == "recovery" and "gplearn" in parts:
                row["gplearn"] = run_gplearn(data, heldout, args.budget, args.seed)
            rows.append(row)
            cells = []
            for m in ("flat", "hierarchical", "gplearn"):
                if m in row:
                    c = row[m]
                    cells.append(
                        f"{m}: {'yes' if c['recovered'] else 'no '} {(c['time'] or 0):5.1f}s R={c['heldout_r']:.4f}"
                    )
            print(f"{name:8} {expr:70.70}  " + "  ".join(cells), flush=True)
        summary = {}
        for m in ("flat", "hierarchical", "gplearn"):
            got = [r[m] for r in rows if m in r]
            if got:
                times = [g["time"] for g in got if g["recovered"]]
                summary[m] = {
                    "recovered": sum(g["recovered"] for g in got),
                    "of": len(got),
                    "median_time": statistics.median(times) if times else None,
                }
                print(
                    f"{name} {m}: {summary[m]['recovered']}/{len(got)} recovered within {budget:.0f} s"
                    + (f", median time {summary[m]['median_time']:.1f} s" if times else "")
                )
        suites[name] = {"rows": rows, "summary": summary, "budget": budget}
    if "rules" in parts:
        # The update-rule comparison behind the default: flat searches, same data and budget.
        rows = []
        for expr in exprs:
            clean, planted = planted_dataset(expr, X)
            train, heldout = clean.split(0.2, args.seed)
            row = {"planted": expr}
            for rule in ("risk_seeking", "reinforce"):
                row[rule] = run_ours(train, planted, heldout, "flat", args.rules_budget, args.seed, rule,
                                     neighbourhood=args.neighbourhood)
            rows.append(row)
            print(f"rules    {expr:70.70}  " + "  ".join(
                f"{rule}: {'yes' if row[rule]['recovered'] else 'no '} R={row[rule]['heldout_r']:.4f}"
                for rule in ("risk_seeking", "reinforce")), flush=True)
        summary = {rule: sum(r[rule]["recovered"] for r in rows) for rule in ("risk_seeking", "reinforce")}
        for rule, n in summary.items():
            print(f"rules {rule}: {n}/{len(rows)} recovered within {args.rules_budget:.0f} s (flat)")
        suites["rules"] = {"rows": rows, "summary": summary, "budget": args.rules_budget}
    out.update(suites)
    write_json(args.json, out)


if __name__ == "__main__":
    main()
