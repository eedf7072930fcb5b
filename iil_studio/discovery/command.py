"""``iil-studio discover``: fit a reward tree to (obs, act, cost) data from the command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from iil_studio.cli import check_output, positive_int, positive_seconds, seed_int
from iil_studio.discovery.dataset import CostDataset, load_dataset
from iil_studio.discovery.search import Discovery, DiscoveryConfig, DiscoveryResult, Progress
from iil_studio.discovery.training_signal import FitMetrics
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.operators import OPERATOR_NAMES
from iil_studio.symbolic.tree import HierarchicalReward, InputSpace, Reward, as_tree


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``iil-studio discover``."""
    p.add_argument("data", nargs="?", help=".npz with obs, act, cost (or X, y), or .csv with a header (last column: cost)")
    p.add_argument("--demo", action="store_true",
                   help="instead of DATA: collect real Hopper-v5 states, plant a known reward on them and recover it")
    p.add_argument("--budget-seconds", type=positive_seconds, default=60.0, help="wall-clock budget (default 60)")
    p.add_argument("--iterations", type=positive_int, default=None, help="stop after this many iterations")
    p.add_argument("--seed", type=seed_int, default=0, help="random seed (runs are reproducible per seed)")
    p.add_argument("--out", type=Path, default=None, help="write the best reward tree here (reward JSON)")
    p.add_argument("--json", type=Path, default=None, dest="json_path", help="write metrics and history here")
    p.add_argument("--ops", default=None, help=f"comma-separated operator library (default: all {len(OPERATOR_NAMES)})")
    p.add_argument("--max-length", type=positive_int, default=None, help="longest flat or HI tree (default 40)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--flat", dest="mode", action="store_const", const="flat", help="one generator")
    mode.add_argument("--hierarchical", dest="mode", action="store_const", const="hierarchical",
                      help="one HI and K LO generators, Algorithm 1 (default)")
    p.add_argument("--update-rule", choices=["risk_seeking", "reinforce"], default=None)
    p.add_argument("--fit-constants", action="store_true", help="refine float constants of the best trees (scipy)")
    p.add_argument("--warm-start", type=Path, default=None,
                   help="reward JSON to start from; its trees read the data's columns by their input names")
    p.add_argument("--checkpoint", type=Path, default=None, help="save the search state here when it stops")
    p.add_argument("--resume", type=Path, default=None, help="continue a search saved with --checkpoint")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _config(args: argparse.Namespace) -> DiscoveryConfig:
    kw: dict = {"budget_seconds": args.budget_seconds, "seed": args.seed, "max_iterations": args.iterations}
    if args.ops:
        kw["operators"] = tuple(o.strip() for o in args.ops.split(",") if o.strip())
    if args.max_length is not None:
        kw["max_length"] = args.max_length
    if args.mode:
        kw["mode"] = args.mode
    if args.update_rule:
        kw["update_rule"] = args.update_rule
    kw["fit_constants"] = args.fit_constants
    return DiscoveryConfig(**kw)


def reward_text(reward: Reward, inputs: InputSpace) -> str:
    """The executable tree in infix, with the HI/LO structure below it when hierarchical."""
    from iil_studio.symbolic.text import to_infix

    text = to_infix(as_tree(reward), inputs)
    if isinstance(reward, HierarchicalReward):
        used = sorted(reward.hi.refs())
        lines = [f"  HI: {to_infix(reward.hi, inputs)}"]
        lines += [f"  x{k}: {to_infix(reward.lo[k - 1], inputs)}" for k in used]
        text += "\n" + "\n".join(lines)
    return text


def format_metrics(name: str, m: FitMetrics | None) -> str:
    """One line of figures."""
    if m is None:
        return f"{name:>9}: -"
    return f"{name:>9}: R {m.r:.6f}  RMSE {m.rmse:.6g}  NRMSE {m.nrmse:.4g}  |x-c|>0.1 on {100 * m.disagreement:.2f}% of {m.n}"


def _run_with_progress(dataset: CostDataset, cfg: DiscoveryConfig, args: argparse.Namespace) -> DiscoveryResult:
    """Run the search under a progress bar; Ctrl-C stops it and keeps the best reward
    found so far (and the search state, with ``--checkpoint``)."""
    from rich.progress import BarColumn, TextColumn, TimeElapsedColumn
    from rich.progress import Progress as Bar

    warm = None
    if args.warm_start is not None:
        from iil_studio.symbolic.files import load_reward

        warm, warning = load_reward(args.warm_start).reading(dataset.inputs, dataset.source, str(args.warm_start))
        if warning is not None:
            print(f"iil-studio discover: warning: {warning}", file=sys.stderr)
    if args.resume is not None:
        if warm is not None:
            raise RewardError("give either --warm-start or --resume, not both")
        search = Discovery.load_state(args.resume, dataset, same_data=True)
    else:
        search = Discovery(dataset, cfg, warm)
    start_elapsed = search.elapsed
    columns = [TextColumn("discover"), BarColumn(), TextColumn("{task.description}"), TimeElapsedColumn()]
    with Bar(*columns, disable=args.quiet, transient=False) as bar:
        task = bar.add_task("starting", total=cfg.budget_seconds)

        def on_progress(p: Progress) -> None:
            bar.update(task, completed=p.elapsed - start_elapsed, description=f"it {p.iteration}  best R {p.best_r:.5f}")

        try:
            stopped = search.run(cfg.budget_seconds, cfg.max_iterations, on_progress)
        except KeyboardInterrupt:
            stopped = "interrupted"
        bar.update(task, completed=cfg.budget_seconds)
    if cfg.fit_constants:
        from iil_studio.discovery.constants import refine_best

        refine_best(search)
    return search.result(stopped)


def run(args: argparse.Namespace) -> int:
    """Run ``iil-studio discover``."""
    if args.demo == (args.data is not None):
        raise RewardError("give a DATA file or --demo (one of the two)")
    if args.demo:
        from iil_studio.discovery.planted import demo_dataset

        dataset, planted = demo_dataset(seed=args.seed)
        print(f"demo: {dataset.n} real Hopper-v5 transitions; planted cost c = {planted}")
    else:
        dataset = load_dataset(args.data)
    cfg = _config(args)
    for option, path in (("--out", args.out), ("--json", args.json_path), ("--checkpoint", args.checkpoint)):
        if path is not None:
            check_output(path, option)  # before the search, whose result an unwritable path would lose
    result = _run_with_progress(dataset, cfg, args)
    search = result.discovery
    if args.checkpoint is not None:
        search.save_state(args.checkpoint)
    print(f"best reward ({search.cfg.mode}, {result.iterations} iterations, {result.elapsed:.1f} s, stopped: {result.stopped}):")
    print("  " + reward_text(result.best, dataset.inputs))
    print(format_metrics("train", result.metrics["train"]))
    print(format_metrics("held-out", result.metrics["holdout"]))
    if args.out is not None:
        from iil_studio.symbolic.files import save_reward

        meta = {"source": str(dataset.source), "metrics": {k: (v.as_dict() if v else None) for k, v in result.metrics.items()},
                "config": search.cfg.as_dict()}
        save_reward(args.out, result.best, dataset.inputs, meta)
        print(f"wrote {args.out}")
    if args.json_path is not None:
        from iil_studio.symbolic.text import to_infix

        out = {
            "best": to_infix(as_tree(result.best), dataset.inputs),
            "metrics": {k: (v.as_dict() if v else None) for k, v in result.metrics.items()},
            "iterations": result.iterations,
            "elapsed": result.elapsed,
            "stopped": result.stopped,
            "config": search.cfg.as_dict(),
            "front": [{"length": n, "r": r, "tree": to_infix(as_tree(t), dataset.inputs)} for n, r, t in result.front],
            "history": result.history,
        }
        args.json_path.write_text(json.dumps(out, indent=2))
    return 0
