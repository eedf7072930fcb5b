"""``iil-studio bench``: the methods of the paper's comparison on a grid of tasks and seeds.

Every (task, method, seed) runs :class:`~iil_studio.training.loop.TrainingLoop` in its own
session under ``OUT/sessions``, one after another (two cores do not run two PPO agents
faster than one after the other). Then it writes, in ``OUT``:

* ``table.md`` — the shape of the paper's Table 2: per task and method the final task return
  (mean of each run's last 10 % of epochs), mean ± std over seeds, the step at which the
  seed-mean learning curve (3-epoch average) first reaches ``ppo``'s mean final return
  (and its ratio to ``ppo``'s own; no ratio when ``ppo``'s curve is at its final return from
  its first epochs, since every method then "reaches" it at once), the steps each run needs
  for it (mean over the seeds that reach it; "—" if none does), and
  the learned tree's disagreement with the expert cost (share of |x − c| > 0.1);
* ``curves-<task>.png`` — learning curves (task return against environment steps, mean over
  seeds with a band of ± one std);
* ``bench.json`` — all of it, with every run's metrics and timings.

A finished run's session is reused when the grid is run again, and an unfinished one resumes
from its last checkpoint (every 50 epochs), so an interrupted grid continues where it
stopped; the epochs it had logged past that checkpoint are set aside, not counted twice.
Two bench processes with disjoint methods or seeds can
share one ``OUT`` (a last run over all of them writes the joint table). A grid without
``ppo`` runs can measure against an earlier grid's PPO with ``--ppo-reference FINAL STEPS``
(its mean final return, and the step its seed-mean curve reached it: ``bench.json``'s
``summary``); the table shows that reference as its own row. A session made with
other settings is refused rather than passed off as this grid's; settings a method never
reads (PPO's ``beta``, for one) are not compared, so one PPO run serves grids at every ``--beta``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from iil_studio.cli import positive_int, positive_seconds, seed_int

__all__ = ["add_arguments", "mean_curve", "run", "steps_to_reach", "summarise", "target_marks"]


def _curve(rows: list[dict[str, Any]], key: str = "task_return") -> tuple[np.ndarray, np.ndarray]:
    pts = [(r["step"], r[key]) for r in rows if r.get(key) is not None]
    if not pts:
        return np.zeros(0), np.zeros(0)
    s, v = np.array(pts, dtype=float).T
    return s, v


def final_return(rows: list[dict[str, Any]]) -> float:
    """Mean task return of the last 10 % of epochs (at least one)."""
    _, v = _curve(rows)
    if v.size == 0:
        return math.nan
    return float(v[-max(1, v.size // 10):].mean())


#: Epochs a learning curve is averaged over before it counts as reaching a return.
REACH_WINDOW = 3
#: Epochs between a bench run's checkpoints: a run killed part way (a 10^6-step run takes
#: most of an hour here) resumes from the last one and loses at most this many epochs.
CHECKPOINT_EVERY = 50


def steps_to_reach(rows: list[dict[str, Any]], target: float, window: int = REACH_WINDOW) -> float:
    """The first step at which the task return, averaged over ``window`` epochs, reaches
    ``target`` (``nan`` if it never does). The epochs are those that logged a return: an
    epoch in which no episode ended has none, and the average runs over the ``window``
    latest that did."""
    s, v = _curve(rows)
    if v.size == 0 or not math.isfinite(target):
        return math.nan
    k = min(window, v.size)
    smooth = np.convolve(v, np.ones(k) / k, mode="valid")
    hit = np.nonzero(smooth >= target)[0]
    return float(s[hit[0] + k - 1]) if hit.size else math.nan


def mean_curve(runs: list[dict[str, Any]]) -> list[dict[str, float]]:
    """The seed-mean learning curve of ``runs`` (one task and method), as metric rows: at each
    step any run logged a return, up to the last step every run reached, the mean over the
    runs that logged one there. Runs are matched by step, not by position: an epoch in which
    no episode ended logs no return, and pairing by position would shift that run's later
    epochs one back against the others."""
    curves = [_curve(r["metrics"]) for r in runs]
    if not curves or any(v.size == 0 for _, v in curves):
        return []
    last = min(s[-1] for s, _ in curves)
    steps = np.unique(np.concatenate([s[s <= last] for s, _ in curves]))
    table = np.full((len(curves), steps.size), np.nan)
    for row, (s, v) in zip(table, curves):
        keep = s <= last
        row[np.searchsorted(steps, s[keep])] = v[keep]
    mean = np.nanmean(table, axis=0)  # every step comes from some run, so no column is all NaN
    return [{"step": float(a), "task_return": float(b)} for a, b in zip(steps, mean)]


#: The summary key of a PPO taken from an earlier grid (``--ppo-reference``).
PPO_REFERENCE = "ppo (reference)"


def _check_reference(reference: tuple[float, float], envs: list[str], methods: list[str]) -> tuple[float, float]:
    from iil_studio.cli import UserError

    if len(set(envs)) != 1 or "ppo" in methods:
        raise UserError("--ppo-reference is for a grid of one task without ppo runs "
                        f"(this one has tasks {sorted(set(envs))} and methods {sorted(set(methods))})")
    final, steps = (float(v) for v in reference)
    if not (math.isfinite(final) and math.isfinite(steps) and steps > 0):
        raise UserError(f"--ppo-reference needs a finite return and a positive step count, got {final:g} {steps:g}")
    return final, steps


def summarise(runs: list[dict[str, Any]],
              ppo_reference: tuple[float, float] | None = None) -> dict[str, dict[str, dict[str, Any]]]:
    """Per task and method: final return mean/std, steps to ppo's final return, disagreement.

    :param runs: the grid's runs.
    :param ppo_reference: for a grid of one task without ``ppo`` runs, an earlier grid's PPO
        mean final return and the step its seed-mean curve first reached it; the reach
        columns then measure against that return and the ratios against that step.
    """
    envs = sorted({r["env"] for r in runs})
    if ppo_reference is not None:
        final, steps = _check_reference(ppo_reference, envs, [r["method"] for r in runs])
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for env in envs:
        of_env = [r for r in runs if r["env"] == env]
        ppo = [r["final_return"] for r in of_env if r["method"] == "ppo"]
        target = float(np.mean(ppo)) if ppo else math.nan
        out[env] = {}
        if ppo_reference is not None:
            target = final
            out[env][PPO_REFERENCE] = {
                "mean_curve_steps_to_ppo_final": steps, "final_mean": final, "final_std": None, "seeds": 0,
                "steps_to_ppo_final": None, "reached_in": 0, "disagreement": None, "wall_seconds": 0.0,
                "starts_at_final": False}
        for method in dict.fromkeys(r["method"] for r in of_env):
            rs = [r for r in of_env if r["method"] == method]
            finals = np.array([r["final_return"] for r in rs])
            reach = np.array([steps_to_reach(r["metrics"], target) for r in rs])
            dis = [r["disagreement"] for r in rs if r.get("disagreement") is not None]
            curve = mean_curve(rs)
            mean_reach = steps_to_reach(curve, target)
            out[env][method] = {
                "mean_curve_steps_to_ppo_final": mean_reach if math.isfinite(mean_reach) else None,
                "final_mean": float(np.nanmean(finals)), "final_std": float(np.nanstd(finals)), "seeds": len(rs),
                "steps_to_ppo_final": float(np.nanmean(reach)) if np.isfinite(reach).any() else None,
                "reached_in": int(np.isfinite(reach).sum()),
                "disagreement": float(np.mean(dis)) if dis else None,
                "wall_seconds": float(sum(r["seconds"] for r in rs)),
                # With three or four seeds the spread is most of the story: keep each one.
                "per_seed": [{"seed": r["seed"], "final_return": float(f),
                              "steps_to_ppo_final": float(x) if math.isfinite(x) else None}
                             for r, f, x in sorted(zip(rs, finals, reach), key=lambda t: t[0]["seed"])],
            }
            if method == "ppo":
                # A curve that is at its final return from its first window never improved: a
                # ratio of steps to that return says nothing (every method "reaches" it).
                first = curve[min(REACH_WINDOW, len(curve)) - 1]["step"] if curve else math.nan
                out[env][method]["starts_at_final"] = bool(mean_reach == first)
    return out


def _table(summary: dict[str, dict[str, dict[str, Any]]]) -> str:
    lines = ["| task | method | final return (mean ± std) | seed-mean curve at PPO's final return | "
             "steps to PPO's final return (mean of the seeds reaching it) | disagreement | seeds | each seed: final return @ steps to "
             "PPO's final |",
             "|---|---|---|---|---|---|---|---|"]
    for env, methods in summary.items():
        ppo = methods.get("ppo", methods.get(PPO_REFERENCE, {}))
        ppo_reach = ppo.get("mean_curve_steps_to_ppo_final")
        flat = ppo.get("starts_at_final", False)
        for method, s in methods.items():
            if method == PPO_REFERENCE:
                lines.append(f"| {env} | {method} | {s['final_mean']:.1f} (given) | {ppo_reach:,.0f} (given) | — | — "
                             "| — | — |")
                continue
            reach = "—" if s["steps_to_ppo_final"] is None else f"{s['steps_to_ppo_final']:,.0f} ({s['reached_in']}/{s['seeds']})"
            mean_reach = s.get("mean_curve_steps_to_ppo_final")
            curve = "never" if mean_reach is None else f"{mean_reach:,.0f}"
            if flat:
                curve += " (PPO never improved on its first epochs: no ratio)"
            elif mean_reach is not None and ppo_reach and method != "ppo":
                curve += f" ({mean_reach / ppo_reach:.2f} × PPO's)"
            dis = "—" if s["disagreement"] is None else f"{s['disagreement']:.1%}"
            each = "; ".join(f"s{p['seed']} {p['final_return']:.1f} @ "
                             + ("never" if p["steps_to_ppo_final"] is None else f"{p['steps_to_ppo_final']:,.0f}")
                             for p in s["per_seed"])
            lines.append(f"| {env} | {method} | {s['final_mean']:.1f} ± {s['final_std']:.1f} | {curve} | {reach} | {dis} "
                         f"| {s['seeds']} | {each} |")
    return "\n".join(lines) + "\n"


def target_marks(summary: dict[str, dict[str, dict[str, Any]]], env: str) -> tuple[float, float] | None:
    """PPO's final return on ``env`` and half the steps its seed-mean curve took to reach it
    (the issue's target: a method's curve above the first line left of the second), from the
    grid's ``ppo`` runs or the ``--ppo-reference``; ``None`` where the grid has neither, or
    PPO's curve never reached its own final return or started there (no ratio then)."""
    of_env = summary.get(env, {})
    ppo = of_env.get(PPO_REFERENCE) or of_env.get("ppo")
    if ppo is None or ppo.get("mean_curve_steps_to_ppo_final") is None or ppo.get("starts_at_final"):
        return None
    return float(ppo["final_mean"]), float(ppo["mean_curve_steps_to_ppo_final"]) / 2.0


def _plot(runs: list[dict[str, Any]], env: str, path: Path,
          marks: tuple[float, float] | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from iil_studio.agent.algorithms import METHODS

    # One colour per method whatever the grid's order, so that curves compare across figures.
    colour = {m: f"C{i}" for i, m in enumerate(METHODS)}
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for method in dict.fromkeys(r["method"] for r in runs if r["env"] == env):
        curves = [_curve(r["metrics"]) for r in runs if r["env"] == env and r["method"] == method]
        curves = [c for c in curves if c[0].size]
        if not curves:
            continue
        grid = np.linspace(0, min(c[0][-1] for c in curves), 60)
        ys = np.array([np.interp(grid, s, v) for s, v in curves])
        m, sd = ys.mean(0), ys.std(0)
        ax.plot(grid, m, label=method, color=colour.get(method))
        ax.fill_between(grid, m - sd, m + sd, alpha=0.2, color=colour.get(method))
    if marks is not None:
        final, half = marks
        ax.axhline(final, color="0.4", linestyle="--", linewidth=1, label=f"PPO's final return ({final:,.1f})")
        ax.axvline(half, color="0.4", linestyle=":", linewidth=1, label=f"half PPO's steps ({half:,.0f})")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("task return")
    ax.set_title(env)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``iil-studio bench``; the defaults are :class:`TrainConfig`'s."""
    from iil_studio.training.command import add_beta_schedule_options
    from iil_studio.training.loop import TrainConfig

    d = TrainConfig()
    p.add_argument("--envs", default=d.env, help="comma-separated task ids")
    p.add_argument("--methods", default="ppo,iil-r,iil-re", help="comma-separated methods")
    p.add_argument("--seeds", default="0,1,2", help="comma-separated seeds")
    p.add_argument("--steps", type=positive_int, default=d.steps, metavar="N", help=f"steps per run (default {d.steps:,})")
    p.add_argument("--beta", type=float, default=d.beta, metavar="B", help=f"weight of the symbolic bonus (default {d.beta:g})")
    add_beta_schedule_options(p)
    p.add_argument("--refit-every", type=positive_int, default=d.refit_every, metavar="H",
                   help=f"epochs between refits (default {d.refit_every})")
    p.add_argument("--discovery-seconds", type=positive_seconds, default=d.discovery_seconds, metavar="S",
                   help=f"first discovery budget (default {d.discovery_seconds:g})")
    p.add_argument("--refit-seconds", type=positive_seconds, default=d.refit_seconds, metavar="S",
                   help=f"refit discovery budget (default {d.refit_seconds:g})")
    p.add_argument("--discovery-iterations", type=positive_int, default=None, metavar="N",
                   help="first discovery run for N iterations instead of --discovery-seconds (a seed's run is then "
                        "the same however busy the machine is)")
    p.add_argument("--refit-iterations", type=positive_int, default=None, metavar="N",
                   help="each refit's discovery run for N iterations instead of --refit-seconds")
    p.add_argument("--flat", action="store_true", help="flat discovery instead of hierarchical (methods with a tree)")
    p.add_argument("--normalize-reward", action="store_true",
                   help="every method: the task reward divided by the running std of its returns")
    p.add_argument("--explanation-statistics", choices=("running", "refit"), default=d.explanation_statistics,
                   help="methods with explanations: their whitening kept running across trees (running) or set "
                        f"from each new tree (refit); default {d.explanation_statistics}")
    p.add_argument("--explanation-gate", action="store_true",
                   help="methods with explanations: their GRU summary scaled by a learned gate that starts at zero")
    p.add_argument("--bonus-statistics", choices=("running", "refit"), default=d.bonus_statistics,
                   help="methods with a bonus: its normalisation kept running across trees (running) or set from "
                        f"each new tree's returns (refit); default {d.bonus_statistics}")
    p.add_argument("--reward-inputs", choices=("state-action", "state"), default=d.reward_inputs,
                   help="iIL methods: the trees read every entry of (s, a) or the state's only; "
                        f"default {d.reward_inputs}")
    p.add_argument("--swap-margin", type=float, default=d.swap_margin, metavar="DR",
                   help="iIL methods: a refit's tree replaces the one in force only if its fit R is higher by at "
                        f"least DR; default {d.swap_margin:g}")
    p.add_argument("--order-gate", action="store_true",
                   help="iIL methods: a refit's tree that orders the agent's rows against the cost, and worse than "
                        "the tree in force, is not swapped in")
    p.add_argument("--gradient-penalty", type=float, default=d.gradient_penalty, metavar="L",
                   help="methods with an expert cost: weight of the discriminator's gradient penalty; "
                        f"default {d.gradient_penalty:g} (none, the paper's)")
    p.add_argument("--ppo-reference", type=float, nargs=2, metavar=("FINAL", "STEPS"),
                   help="for a one-task grid without ppo: an earlier grid's PPO mean final return and the step its "
                        "seed-mean curve reached it (its bench.json summary), to measure the reach columns against")
    p.add_argument("--out", type=Path, default=Path("bench"), metavar="DIR", help="output folder (default ./bench)")


def _grid_list(option: str, text: str, kind: Callable[[str], Any]) -> list[Any]:
    """The entries of a comma-separated grid option: none empty, none twice (a seed run
    twice would count as two seeds in the table)."""
    from iil_studio.cli import UserError

    items = [t.strip() for t in str(text).split(",")]
    if not all(items):
        raise UserError(f"{option} {text!r} has an empty entry; give comma-separated values")
    try:
        values = [kind(t) for t in items]
    except (argparse.ArgumentTypeError, ValueError) as exc:
        raise UserError(f"{option} {text!r}: {exc}") from None
    twice = sorted({str(v) for v in values if values.count(v) > 1})
    if twice:
        raise UserError(f"{option} {text!r} names {', '.join(twice)} more than once")
    return values


def run(args: argparse.Namespace) -> int:
    """Run the grid, then write the table, the curves and the JSON."""
    import torch
    from rich.console import Console

    from iil_studio.training.loop import CheckpointSaved, TrainConfig, TrainingError, TrainingLoop
    from iil_studio.training.session import Session

    torch.set_num_threads(1)
    console = Console(stderr=True, soft_wrap=True)  # paths stay whole on one line, for copying
    envs = _grid_list("--envs", args.envs, str)
    methods = _grid_list("--methods", args.methods, str)
    seeds = _grid_list("--seeds", args.seeds, seed_int)
    if args.ppo_reference is not None:
        _check_reference(args.ppo_reference, envs, methods)
    schedule = {"beta_final": args.beta_final,
                "beta_decay": None if args.beta_decay is None else tuple(args.beta_decay)}
    configs = [TrainConfig(env=e, method=m, seed=s, steps=args.steps, beta=args.beta, **schedule,
                           refit_every=args.refit_every,
                           discovery_seconds=args.discovery_seconds, refit_seconds=args.refit_seconds,
                           discovery_iterations=args.discovery_iterations, refit_iterations=args.refit_iterations,
                           discovery_mode="flat" if args.flat else "hierarchical",
                           normalize_reward=args.normalize_reward, snapshot_every=0,
                           explanation_statistics=args.explanation_statistics,
                           explanation_gate=args.explanation_gate,
                           bonus_statistics=args.bonus_statistics, reward_inputs=args.reward_inputs,
                           swap_margin=args.swap_margin, order_gate=args.order_gate, gradient_penalty=args.gradient_penalty,
                           checkpoint_every=CHECKPOINT_EVERY)
               for e in envs for m in methods for s in seeds]  # validates every setting before any run
    root = args.out / "sessions"
    root.mkdir(parents=True, exist_ok=True)
    runs = []
    t_all = time.perf_counter()
    for i, cfg in enumerate(configs, 1):
        name = f"{cfg.env.split('/')[-1]}-{cfg.method}-s{cfg.seed}-{cfg.steps}"
        console.print(f"[{i}/{len(configs)}] {cfg.env} {cfg.method} seed {cfg.seed}")
        t0 = time.perf_counter()
        wanted = cfg.outcome_settings()
        session = Session.open(name, root) if Session.exists(name, root) else None
        if session is not None:
            from iil_studio.cli import UserError

            try:
                # A setting added since the session was made takes its default, as on resume.
                stored = TrainConfig.from_dict(session.config).outcome_settings()
            except TrainingError as exc:
                raise UserError(f"{root / name}: {exc}") from None
            if stored != wanted:
                k = sorted(k for k in wanted if stored.get(k) != wanted[k])[0]
                raise UserError(f"{root / name} was run with {k}={stored.get(k)!r}, this grid asks for "
                                f"{wanted[k]!r}; give the grid another --out")
        if session is not None and session.data.get("status") == "done":
            seconds = float(session.data.get("bench_seconds", 0.0))
        else:
            session = session or Session.create(name, cfg.to_dict(), root)
            loop = TrainingLoop.resume(session)
            # A run killed part way resumes from its last checkpoint: the time up to that
            # checkpoint counts, the time after it is spent again.
            spent = float(session.data.get("bench_seconds_at_checkpoint", 0.0)) if session.has_checkpoint() else 0.0
            t0 = time.perf_counter()

            def note_time(event, session=session, spent=spent, t0=t0) -> None:
                if isinstance(event, CheckpointSaved):
                    session.update(bench_seconds_at_checkpoint=spent + time.perf_counter() - t0)

            loop.subscribe(note_time)
            loop.run()
            seconds = spent + time.perf_counter() - t0
            session.update(bench_seconds=seconds)
        rows = session.metrics()
        stored_step = session.data.get("step")
        if not rows or (isinstance(stored_step, int) and rows[-1].get("step", 0) <= stored_step - cfg.epoch_steps):
            from iil_studio.cli import UserError

            # A finished session whose metrics stop short was cut or damaged on disk: a final
            # return from it would be a figure of another length of training.
            last = rows[-1].get("step") if rows else None
            raise UserError(f"{session.folder}: metrics.jsonl ends at step {last} but the session trained "
                            f"{stored_step} steps; its figures are incomplete (give the grid another --out)")
        last_fit = [r for r in rows if r.get("disagreement") is not None]
        runs.append({"env": cfg.env, "method": cfg.method, "seed": cfg.seed, "metrics": rows, "seconds": seconds,
                     "final_return": final_return(rows),
                     "disagreement": last_fit[-1]["disagreement"] if last_fit else None,
                     "session": str(session.folder)})
        console.print(f"    final return {runs[-1]['final_return']:.1f} in {seconds:.0f} s")
    summary = summarise(runs, args.ppo_reference)
    (args.out / "table.md").write_text(_table(summary))
    for env in envs:
        _plot(runs, env, args.out / f"curves-{env.split('/')[-1]}.png", target_marks(summary, env))
    (args.out / "bench.json").write_text(json.dumps(
        {"steps": args.steps, "envs": envs, "methods": methods, "seeds": seeds, "summary": summary,
         "seconds": time.perf_counter() - t_all, "runs": runs}, indent=1, default=float))
    print(_table(summary))
    print(f"wrote {args.out / 'table.md'}, {args.out / 'bench.json'} and the curves in {args.out}")
    return 0
