"""Benchmark of the reward evaluators: batched node-evaluations/s, per-step calls/s.

What is measured (all timings are the best of ``--repeats`` runs after a warm-up run):

(a) node-evaluations/s on ``--samples`` samples (a node counts once per sample whether it
    was computed, shared or taken from a cache; ``sum(len(tree)) * N`` per batch), for
    (i)  a batch of 256 distinct random trees of at most 40 tokens, and
    (ii) a batch of 256 trees shaped like a converging generator's: 32 parents, 160
         children (a parent with one random subtree replaced by a new random subtree) and
         64 exact repeats of parents and children; timed with an empty cache ("cold"), and
         with the previous generation (the parents) in the cache ("warm"), and
    (iii) 256 distinct random trees of 30 to 40 tokens (the long end of (i)).
    Each beside the naive recursive float64 numpy evaluator in the same run, with the
    ratio and the agreement of the values (share within tolerance, worst cases).
(b) single-sample evaluations/s of the per-step path (calls of a StepEvaluator from Python,
    argument conversion included), and of per-step explanation vectors.
Also the Python-side DAG compile time of a batch, and numba's compile time on a cold cache
(a subprocess with an empty NUMBA_CACHE_DIR) against loading the cache.

Trees come from ``iil_studio.symbolic.tree.random_tree`` over all 29 operators and the
paper's constants, with ``min_length`` drawn uniformly from 1..40 per tree (and at most
40 tokens). The data are states of
gymnasium's Hopper-v5 under uniformly random actions (11 observations + 3 actions = 14
inputs, episodes reset on termination), or standard normal columns with ``--data normal``.

Usage::

    python benchmarks/bench_eval.py [--samples 10000] [--repeats 7] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable

import numpy as np

from iil_studio.symbolic.evaluate import BatchEvaluator, StepEvaluator, evaluate_naive, node_values_naive
from iil_studio.symbolic.explain import StepExplainer
from iil_studio.symbolic.tree import Tree, random_tree

MAX_LEN = 40
F32_MAX = float(np.finfo(np.float32).max)


# -- data and trees ----------------------------------------------------------------------------


def hopper_samples(n: int, seed: int) -> np.ndarray:
    """``n`` rows of (obs, act) from Hopper-v5 under uniformly random actions."""
    import gymnasium as gym

    env = gym.make("Hopper-v5")
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    rows = []
    while len(rows) < n:
        act = env.action_space.sample()
        rows.append(np.concatenate([obs, act]))
        obs, _, terminated, truncated, _ = env.step(act)
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    return np.asarray(rows, dtype=np.float64)


def load_data(kind: str, n: int, seed: int) -> tuple[np.ndarray, str]:
    """The samples and a sentence saying what they are."""
    if kind == "hopper":
        try:
            return hopper_samples(n, seed), "Hopper-v5 states under uniform random actions (11 obs + 3 act)"
        except Exception as exc:  # gymnasium or mujoco missing: say so and fall back
            print(f"Hopper-v5 unavailable ({exc!r}); using standard normal data", file=sys.stderr)
    return np.random.default_rng(seed).standard_normal((n, 14)), "standard normal, 14 independent columns"


def _random(rng: np.random.Generator, q: int, max_length: int, shortest: int = 1) -> Tree:
    while True:
        t = random_tree(rng, q, max_length, min_length=int(rng.integers(min(shortest, max_length), max_length + 1)))
        if len(t) <= max_length:
            return t


def distinct_trees(rng: np.random.Generator, q: int, n: int, shortest: int = 1) -> list[Tree]:
    """``n`` random trees with distinct prefixes, at most 40 tokens each, ``min_length``
    drawn uniformly from ``shortest..40``."""
    seen: set[str] = set()
    out: list[Tree] = []
    while len(out) < n:
        t = _random(rng, q, MAX_LEN, shortest)
        if t.prefix() not in seen:
            seen.add(t.prefix())
            out.append(t)
    return out


def mutate(rng: np.random.Generator, tree: Tree, q: int) -> Tree:
    """``tree`` with one random subtree replaced by a new random subtree (<= 40 tokens)."""
    i = int(rng.integers(len(tree)))
    room = MAX_LEN - (len(tree) - (tree.subtree_end(i) - i))
    return tree.replace(tree.paths[i], _random(rng, q, max(room, 1)))


def generator_batch(rng: np.random.Generator, q: int) -> tuple[list[Tree], list[Tree]]:
    """A generation: (parents, batch of 256 = 32 parents + 160 children + 64 repeats)."""
    parents = distinct_trees(rng, q, 32)
    children = [mutate(rng, parents[int(rng.integers(32))], q) for _ in range(160)]
    pool = parents + children
    repeats = [pool[int(rng.integers(len(pool)))] for _ in range(64)]
    batch = pool + repeats
    order = rng.permutation(len(batch))
    return parents, [batch[i] for i in order]


# -- measurements ------------------------------------------------------------------------------


def best_of(fn: Callable[[], object], repeats: int) -> float:
    """Best wall time of ``repeats`` calls after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def agreement(fast: np.ndarray, naive: np.ndarray, trees: list[Tree], X: np.ndarray, rtol: float, atol: float) -> dict:
    """Share of (tree, sample) values within ``atol + rtol |naive|`` and the worst cases."""
    fast = fast.astype(np.float64)
    err = np.abs(fast - naive)
    ok = err <= atol + rtol * np.abs(naive)
    out: dict = {
        "rtol": rtol,
        "atol": atol,
        "share_within": float(ok.mean()),
        "trees_all_within": float(ok.all(1).mean()),
    }
    bad_trees = np.flatnonzero(~ok.all(axis=1))
    # A float64 node value beyond float32's range is sanitised to 0 in float32: that is
    # float32's range, not its rounding; tell the two apart.
    overflow = [int(b) for b in bad_trees if np.abs(node_values_naive(trees[b], X)).max() > F32_MAX]
    out["trees_outside"] = len(bad_trees)
    out["trees_outside_by_float32_overflow"] = len(overflow)
    out["share_outside_in_overflow_trees"] = float((~ok[overflow]).sum() / max((~ok).sum(), 1)) if overflow else 0.0
    rel = err / (atol + rtol * np.abs(naive))
    worst = []
    for flat in np.argsort(rel, axis=None)[::-1][:3]:
        b, n = np.unravel_index(flat, rel.shape)
        if ok[b, n]:
            break
        text = trees[b].prefix()
        worst.append(
            {
                "tree": text if len(text) < 90 else text[:87] + "...",
                "sample": int(n),
                "naive": float(naive[b, n]),
                "fast": float(fast[b, n]),
            }
        )
    out["worst"] = worst
    out["max_abs_error"] = float(err.max())
    return out


def bench_batch(name: str, trees: list[Tree], X: np.ndarray, repeats: int, warm_with: list[Tree] | None) -> dict:
    """Fast (float32, float64) against naive on one batch."""
    node_evals = sum(len(t) for t in trees) * X.shape[0]
    naive_s = best_of(lambda: [evaluate_naive(t, X) for t in trees], max(1, repeats // 3))
    naive = np.stack([evaluate_naive(t, X) for t in trees])
    row: dict = {
        "batch": name,
        "trees": len(trees),
        "distinct_trees": len({t.prefix() for t in trees}),
        "tokens": sum(len(t) for t in trees),
        "node_evaluations": node_evals,
        "naive_s": naive_s,
        "naive_node_evals_per_s": node_evals / naive_s,
    }
    for dtype in (np.float32, np.float64):
        tag = np.dtype(dtype).name
        ev = BatchEvaluator(X, dtype)

        def cold(ev: BatchEvaluator = ev) -> object:
            ev.clear_cache()
            return ev.evaluate(trees)

        cold()  # warm-up
        runs = [cold() for _ in range(repeats)]
        res = min(runs, key=lambda r: r.total_seconds)  # the best run, and its breakdown
        fast_s = res.total_seconds
        row[tag] = {
            "seconds": fast_s,
            "node_evals_per_s": node_evals / fast_s,
            "speedup_vs_naive": naive_s / fast_s,
            "unique_nodes_computed": res.unique_nodes,
            "dag_compile_ms": 1e3 * res.compile_seconds,
            "kernel_ms": 1e3 * res.kernel_seconds,
            "other_python_ms": 1e3 * (res.total_seconds - res.kernel_seconds - res.compile_seconds),
            "dag_compile_ms_best": 1e3 * min(r.compile_seconds for r in runs),
            "agreement": agreement(
                res.values, naive, trees, X, *((1e-3, 1e-3) if dtype == np.float32 else (1e-9, 1e-12))
            ),
        }
        if dtype == np.float32:
            row[tag]["agreement_tight"] = {
                k: v
                for k, v in agreement(res.values, naive, trees, X, 1e-5, 1e-6).items()
                if k in ("rtol", "atol", "share_within", "trees_all_within")
            }
        if warm_with is not None:

            def warm(ev: BatchEvaluator = ev) -> tuple[float, int]:
                ev.clear_cache()
                ev.evaluate(warm_with)  # the previous generation, as the generator left it
                t0 = time.perf_counter()
                hits = ev.evaluate(trees).cache_hits
                return time.perf_counter() - t0, hits

            warm()
            runs = [warm() for _ in range(repeats)]
            warm_s = min(t for t, _ in runs)
            row[tag]["warm_seconds"] = warm_s
            row[tag]["warm_node_evals_per_s"] = node_evals / warm_s
            row[tag]["warm_cache_hits"] = runs[0][1]
    return row


def bench_step(trees: list[Tree], X: np.ndarray, calls: int) -> dict:
    """Per-sample calls/s of the step path over ``trees`` (``calls`` calls per tree)."""
    xs = [X[i] for i in range(min(calls, X.shape[0]))]
    steps = [StepEvaluator(t) for t in trees]
    for s in steps:
        s(xs[0])
    t0 = time.perf_counter()
    for s in steps:
        for x in xs:
            s(x)
    call_s = (time.perf_counter() - t0) / (len(steps) * len(xs))
    explainers = [StepExplainer(t) for t in trees[:32]]
    t0 = time.perf_counter()
    for e in explainers:
        for x in xs:
            e(x)
    explain_s = (time.perf_counter() - t0) / (len(explainers) * len(xs))
    x32 = [x.astype(np.float32) for x in xs[:1000]]
    t0 = time.perf_counter()
    for s in steps[:32]:
        for x in x32:
            s(x)
    f32_s = (time.perf_counter() - t0) / (32 * len(x32))
    return {
        "trees": len(trees),
        "mean_tokens": float(np.mean([len(t) for t in trees])),
        "evaluations_per_s": 1.0 / call_s,
        "us_per_call": 1e6 * call_s,
        "float32_input_evaluations_per_s": 1.0 / f32_s,
        "explanations_per_s": 1.0 / explain_s,
    }


_COMPILE_SNIPPET = """
import json, time, numpy as np
t0 = time.perf_counter()
from iil_studio.symbolic.evaluate import BatchEvaluator, StepEvaluator
from iil_studio.symbolic.tree import Tree
t1 = time.perf_counter()
X = np.random.default_rng(0).standard_normal((100, 3))
tree = Tree.from_prefix("add sin s0 mul s1 exp s2")
out = {"import_s": t1 - t0}
for name, fn in [
    ("float32_batch_s", lambda: BatchEvaluator(X, np.float32).evaluate([tree])),
    ("float64_batch_s", lambda: BatchEvaluator(X, np.float64).evaluate([tree])),
    ("step_s", lambda: StepEvaluator(tree)(X[0])),
]:
    t = time.perf_counter(); fn(); out[name] = time.perf_counter() - t
print(json.dumps(out))
"""


def compile_times() -> dict:
    """First-call times in fresh processes: with an empty numba cache, then with it filled."""
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        for label in ("cold_cache", "warm_cache"):
            res = subprocess.run(
                [sys.executable, "-c", _COMPILE_SNIPPET], env=env, capture_output=True, text=True, check=True
            )
            out[label] = {k: round(v, 3) for k, v in json.loads(res.stdout.strip().splitlines()[-1]).items()}
    return out


# -- report ------------------------------------------------------------------------------------


def _fmt(x: float) -> str:
    return f"{x:.3g}"


def print_report(r: dict) -> None:
    """The readable table."""
    print(f"\nmachine: {r['machine']}; load average before: {r['load_average']}")
    print(f"data: {r['data']} ({r['samples']} samples x {r['inputs']} inputs)")
    print(f"trees: {r['trees']}")
    print("\n(a) node-evaluations/s (best of runs; cold = cache cleared before each run)")
    head = (
        f"{'batch':<22}{'engine':<22}{'seconds':>10}{'node-evals/s':>14}{'x naive':>9}"
        f"{'DAG ms':>8}{'kernel ms':>10}{'other ms':>9}{'computed':>10}"
    )
    print(head)
    print("-" * len(head))
    for row in r["batches"]:
        print(
            f"{row['batch']:<22}{'naive float64 numpy':<22}{row['naive_s']:>10.4f}"
            f"{_fmt(row['naive_node_evals_per_s']):>14}{'1':>9}{'':>27}{row['tokens']:>10}"
        )
        for tag in ("float32", "float64"):
            f = row[tag]
            print(
                f"{'':<22}{tag + ' kernel, cold':<22}{f['seconds']:>10.4f}{_fmt(f['node_evals_per_s']):>14}"
                f"{f['speedup_vs_naive']:>9.1f}{f['dag_compile_ms']:>8.2f}{f['kernel_ms']:>10.2f}"
                f"{f['other_python_ms']:>9.2f}{f['unique_nodes_computed']:>10}"
            )
            if "warm_seconds" in f:
                print(
                    f"{'':<22}{tag + ' kernel, warm':<22}{f['warm_seconds']:>10.4f}"
                    f"{_fmt(f['warm_node_evals_per_s']):>14}{row['naive_s'] / f['warm_seconds']:>9.1f}"
                    f"{'':>27}{'hits ' + str(f['warm_cache_hits']):>10}"
                )
    print(
        "  DAG = encode + hash-cons + register allocation; other = prefix keys, cache look-ups and copies;\n"
        "  computed = tokens for naive, operator nodes computed after hash-consing and folding for the kernels"
    )
    print("\nagreement with the naive float64 evaluator (share of (tree, sample) values within atol + rtol|naive|)")
    for row in r["batches"]:
        for tag in ("float32", "float64"):
            a = row[tag]["agreement"]
            line = (
                f"  {row['batch']:<20} {tag}: {100 * a['share_within']:.4f}% within rtol={a['rtol']:g}, atol={a['atol']:g};"
                f" trees fully within {100 * a['trees_all_within']:.1f}%; trees outside {a['trees_outside']}"
                f" ({a['trees_outside_by_float32_overflow']} with a float64 node beyond float32's range)"
            )
            if tag == "float32":
                t = row[tag]["agreement_tight"]
                line += f"; {100 * t['share_within']:.3f}% within rtol={t['rtol']:g}, atol={t['atol']:g}"
            print(line)
            for w in a["worst"]:
                print(f"      worst: naive {w['naive']:.6g} fast {w['fast']:.6g} sample {w['sample']}: {w['tree']}")
    s = r["step"]
    print(f"\n(b) per-step path ({s['trees']} trees, mean {s['mean_tokens']:.1f} tokens, float64 inputs)")
    print(f"  evaluations/s: {_fmt(s['evaluations_per_s'])} ({s['us_per_call']:.2f} us per call, Python call included)")
    print(f"  with float32 input arrays (converted per call): {_fmt(s['float32_input_evaluations_per_s'])}/s")
    print(f"  explanation vectors (depth 3, 40 slots): {_fmt(s['explanations_per_s'])}/s")
    if "compile" in r:
        c = r["compile"]
        print("\nfirst call in a fresh process (seconds): numba compiling on an empty cache / loading the cache")
        for k in ("import_s", "float32_batch_s", "float64_batch_s", "step_s"):
            print(f"  {k:<18}{c['cold_cache'][k]:>10.2f}{c['warm_cache'][k]:>10.2f}")


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark; print the table; write ``--json`` if asked."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=10_000)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--data", choices=("hopper", "normal"), default="hopper")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--step-calls", type=int, default=2000, help="per-step calls per tree")
    ap.add_argument("--no-compile", action="store_true", help="skip the cold-cache compile measurement")
    ap.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    args = ap.parse_args(argv)

    X, data_text = load_data(args.data, args.samples, args.seed)
    rng = np.random.default_rng(args.seed)
    distinct = distinct_trees(rng, X.shape[1], 256)
    parents, generation = generator_batch(rng, X.shape[1])
    long = distinct_trees(rng, X.shape[1], 256, shortest=30)
    lengths = np.array([len(t) for t in distinct])
    long_lengths = np.array([len(t) for t in long])
    report: dict = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
        "load_average": [round(v, 2) for v in os.getloadavg()],
        "data": data_text,
        "samples": X.shape[0],
        "inputs": X.shape[1],
        "trees": (
            f"random_tree over 29 operators, min_length ~ U{{1..40}}, <= 40 tokens; distinct batch lengths "
            f"mean {lengths.mean():.1f}, median {np.median(lengths):.0f}, min {lengths.min()}, max {lengths.max()}; "
            f"(iii) min_length ~ U{{30..40}}: mean {long_lengths.mean():.1f}, min {long_lengths.min()}"
        ),
        "batches": [
            bench_batch("(i) 256 distinct", distinct, X, args.repeats, None),
            bench_batch("(ii) generator-like", generation, X, args.repeats, parents),
            bench_batch("(iii) 256 long", long, X, args.repeats, None),
        ],
        "step": bench_step(distinct, X, args.step_calls),
    }
    if not args.no_compile:
        report["compile"] = compile_times()
    report["load_average_after"] = [round(v, 2) for v in os.getloadavg()]
    print_report(report)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=2)
    return report


if __name__ == "__main__":
    main()
