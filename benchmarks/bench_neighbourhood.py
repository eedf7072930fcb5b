"""Cost of starting the neighbourhood search on tasks of few and many inputs.

    python benchmarks/bench_neighbourhood.py [--envs Hopper-v5,Ant-v5] [--json out.json]
        [--against OLD/iil_studio/discovery/neighbourhood.py]

The search scores every tree of up to three tokens and keeps one per function as the pool
of residual partners (:mod:`iil_studio.discovery.neighbourhood`). Those trees number about
``n_inputs²``, so the start is cheap on Hopper (14 inputs) and not on Ant (113): this is
what every discovery and every refit pays before its first step. Per task, on
``NEIGHBOURHOOD_SAMPLES`` real (obs, act) rows of a random policy and the default flat
library: the trees enumerated, the pool's size and bytes, the seconds to build the search,
the peak memory it adds (each measurement in a fresh process, from ``ru_maxrss``), one
residual-partner query (median of 5), the first ``step`` of 2,000 trees, and the seconds to
build the next search on the same library and other samples, as each refit of a training
run does.
``--against`` measures another checkout's module the same way, in the same run.

``--refit FIRST.npz NEXT.npz`` measures instead what the start leaves of a discovery budgeted
in seconds, as a training run spends it: a first discovery on one cost dataset (a session's
``cost_dataset.npz``, say), then a refit (``Discovery.retarget``) on the next, each
``--seconds`` long (10, the training loop's refit budget), in ``--mode`` (the training
loop's default, hierarchical); per round, in a fresh process for each variant: the
iterations each made, the trees the neighbourhood search scored and the best R. Rounds
alternate the variants, since the searches are budgeted in seconds and the machine's speed
drifts.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from common import write_json


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _module(module_path: str | None):
    """The neighbourhood module of this checkout, or the one at ``module_path``."""
    if not module_path:
        from iil_studio.discovery import neighbourhood
        return neighbourhood
    spec = importlib.util.spec_from_file_location("against_neighbourhood", module_path)
    ns_mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = ns_mod  # dataclasses look their module up
    spec.loader.exec_module(ns_mod)
    return ns_mod


def _threshold_cost(X: np.ndarray) -> np.ndarray:
    # A cost with a threshold in it, as reward-like costs have.
    return (X[:, 0] > np.median(X[:, 0])).astype(np.float64) + 0.1 * X[:, 1]


def measure(env_id: str, module_path: str | None) -> dict:
    """Build one search for ``env_id`` in this process and time it (run in a fresh one)."""
    from iil_studio.discovery.library import TokenLibrary
    from iil_studio.discovery.planted import collect_transitions
    from iil_studio.discovery.search import NEIGHBOURHOOD_SAMPLES
    from iil_studio.symbolic.tree import Tree, Var

    ns_mod = _module(module_path)
    X = collect_transitions(env_id, NEIGHBOURHOOD_SAMPLES, seed=0)
    q = X.shape[1]
    cost = _threshold_cost(X)
    lib = TokenLibrary.build(q)
    n_trees = len(ns_mod.enumerate_trees(lib)) + len(ns_mod.condition_trees(lib))
    before = _peak_mb()
    t = time.perf_counter()
    ns = ns_mod.NeighbourhoodSearch(lib, X, cost)
    build = time.perf_counter() - t
    peak = _peak_mb()
    pool_bytes = sum(a.nbytes for name in ("_pool_values", "_pool_squares") if (a := getattr(ns, name, None)) is not None)
    queries = []
    for _ in range(5):
        t = time.perf_counter()
        list(ns._residual_partners(Tree((Var(1),))))
        queries.append(time.perf_counter() - t)
    t = time.perf_counter()
    ns.step(2000)
    step = time.perf_counter() - t
    # A refit's start: the same library, other samples (a module that keeps what depends
    # on the library alone pays less here than on its first search).
    X2 = collect_transitions(env_id, NEIGHBOURHOOD_SAMPLES, seed=1)
    t = time.perf_counter()
    ns_mod.NeighbourhoodSearch(lib, X2, _threshold_cost(X2))
    next_build = time.perf_counter() - t
    return {"env": env_id, "inputs": q, "trees": n_trees, "pool": len(ns._pool), "pool_mb": pool_bytes / 2**20,
            "build_s": build, "next_build_s": next_build, "peak_added_mb": peak - before, "peak_mb": peak,
            "residual_query_ms": 1000 * statistics.median(queries), "first_step_s": step}


def measure_refit(first: str, then: str, module_path: str | None, seconds: float, mode: str) -> dict:
    """A first discovery on ``first`` and a refit on ``then``, ``seconds`` each, in this process."""
    from iil_studio.discovery import DiscoveryConfig, search
    from iil_studio.discovery.dataset import load_dataset

    # The search looks the class up in its module at each start: the other checkout's runs there.
    search.NeighbourhoodSearch = _module(module_path).NeighbourhoodSearch
    a, b = load_dataset(first), load_dataset(then)
    d = search.Discovery(a, DiscoveryConfig(mode=mode, seed=0, budget_seconds=seconds))
    def scored() -> int:  # trees the neighbourhood search of the latest start has scored
        return d.neighbourhood.evaluations if d.neighbourhood else 0

    d.run(seconds)
    out = {"first_iterations": d.iteration, "first_scored": scored(), "first_r": d.best_r}
    it = d.iteration
    d.retarget(b, d.best)
    out["refit_start_r"] = d.best_r
    d.run(seconds)
    out.update(refit_iterations=d.iteration - it, refit_scored=scored(), refit_r=d.best_r)
    return out


def main_refit(args: argparse.Namespace, variants: dict[str, str]) -> None:
    """The ``--refit`` measurement: rounds of every variant, each in a fresh process."""
    first, then = (str(p.resolve()) for p in args.refit)
    rows = []
    for r in range(args.repeats):
        for name, module in variants.items():
            out = subprocess.run([sys.executable, __file__, "--one-refit", first, then, module, str(args.seconds),
                                  args.mode], capture_output=True, text=True)
            if out.returncode != 0:
                raise SystemExit(f"refit ({name}) failed:\n{out.stderr}")
            row = {"variant": name, "round": r, **json.loads(out.stdout.strip().splitlines()[-1])}
            rows.append(row)
            print(f"round {r} {name:14s} first: {row['first_iterations']:3d} iterations, {row['first_scored']:7,d} scored, "
                  f"R {row['first_r']:.4f}; refit: {row['refit_iterations']:3d} iterations, {row['refit_scored']:7,d} "
                  f"scored, R {row['refit_start_r']:.4f} -> {row['refit_r']:.4f}", flush=True)
    summary = {}
    for name in variants:
        mine = [x for x in rows if x["variant"] == name]
        summary[name] = {k: statistics.mean(x[k] for x in mine) for k in
                         ("first_iterations", "first_scored", "first_r", "refit_iterations", "refit_scored", "refit_r")}
        print(f"mean over {len(mine)} rounds, {name}: " + ", ".join(f"{k} {v:,.4g}" for k, v in summary[name].items()))
    write_json(args.json, {"first": first, "then": then, "seconds": args.seconds, "mode": args.mode,
                           "rows": rows, "mean": summary})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", default="Hopper-v5,Ant-v5", help="comma-separated task ids")
    ap.add_argument("--against", type=Path, default=None, help="neighbourhood.py of another checkout, measured too")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    ap.add_argument("--refit", nargs=2, type=Path, metavar=("FIRST.npz", "NEXT.npz"),
                    help="measure a first discovery and a refit on these cost datasets instead")
    ap.add_argument("--seconds", type=float, default=10.0, help="budget of each discovery (--refit)")
    ap.add_argument("--mode", choices=("hierarchical", "flat"), default="hierarchical", help="discovery mode (--refit)")
    ap.add_argument("--repeats", type=int, default=5, help="rounds (--refit)")
    ap.add_argument("--one", nargs=2, metavar=("ENV", "MODULE"), help=argparse.SUPPRESS)
    ap.add_argument("--one-refit", nargs=5, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(measure(args.one[0], args.one[1] or None)))
        return
    if args.one_refit:
        first, then, module, seconds, mode = args.one_refit
        print(json.dumps(measure_refit(first, then, module or None, float(seconds), mode)))
        return
    variants = {"this checkout": ""}
    if args.against:
        variants["against"] = str(args.against.resolve())
    if args.refit:
        main_refit(args, variants)
        return
    rows = []
    for env_id in args.envs.split(","):
        for name, module in variants.items():
            out = subprocess.run([sys.executable, __file__, "--one", env_id, module], capture_output=True, text=True)
            if out.returncode != 0:
                raise SystemExit(f"{env_id} ({name}) failed:\n{out.stderr}")
            row = {"variant": name, **json.loads(out.stdout.strip().splitlines()[-1])}
            rows.append(row)
            print(f"{env_id:14s} {name:14s} inputs {row['inputs']:4d}  trees {row['trees']:7,d}  pool {row['pool']:7,d} "
                  f"({row['pool_mb']:6.1f} MB)  build {row['build_s']:5.1f} s, next {row['next_build_s']:5.1f} s  peak +{row['peak_added_mb']:6.0f} MB  "
                  f"residual query {row['residual_query_ms']:6.1f} ms  first step {row['first_step_s']:4.2f} s", flush=True)
    write_json(args.json, {"rows": rows})


if __name__ == "__main__":
    main()
