"""Screen settings in short paired runs: does an arm's seed-mean curve get to a return sooner?

    python benchmarks/bench_screen.py --arm NAME=SESSION[,SESSION ...] [--arm ...]
        [--target 1361.2] [--cut 200704] [--window 100000:200704] [--gain 0.2] [--json PATH]

Each arm is a setting run on the same seeds as the others (with ``--discovery-iterations``
and ``--refit-iterations`` two runs of one seed differ only where their settings do), each
SESSION a training session folder of one seed; the first arm is the baseline. Every run is
cut at ``--cut`` steps (a run's steps up to a point depend on nothing after it, so the first
steps of a longer session stand for a short run of the same setting). Per seed: the mean task
return over ``--window`` and the first step its 3-epoch average reaches ``--target``; per arm:
the same two figures of the seed-mean curve, both as ``iil-studio bench`` computes them
(``mean_curve``, ``steps_to_reach``). An arm *passes* when its mean curve reaches the target
within the cut, or its mean over the window is at least ``--gain`` (a share) above the
baseline's: the rule a screen fixes before its runs, so that only arms that pass go on to
long runs. Arms must hold the same task and seeds, or the comparison is refused.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
from common import write_json

from iil_studio.training.bench import mean_curve, steps_to_reach
from iil_studio.training.loop import TrainConfig
from iil_studio.training.session import Session


def _window(text: str) -> tuple[int, int]:
    try:
        a, b = (int(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a window is START:END in steps, got {text!r}") from None
    if not 0 <= a < b:
        raise argparse.ArgumentTypeError(f"a window needs 0 <= START < END, got {text!r}")
    return a, b


def _arm(text: str) -> tuple[str, list[Path]]:
    name, sep, folders = text.partition("=")
    if not sep or not name or not folders:
        raise argparse.ArgumentTypeError(f"an arm is NAME=SESSION[,SESSION ...], got {text!r}")
    return name, [Path(f) for f in folders.split(",") if f]


def window_mean(rows: list[dict], window: tuple[int, int]) -> float:
    """Mean task return of the epochs that logged one with ``window[0] < step <= window[1]``
    (refused if none did)."""
    v = [r["task_return"] for r in rows if r.get("task_return") is not None and window[0] < r["step"] <= window[1]]
    if not v:
        raise SystemExit(f"no episode ended in steps {window[0]:,}-{window[1]:,}: pass a wider --window")
    return float(np.mean(v))


def load_run(folder: Path, cut: int) -> tuple[dict, list[dict]]:
    """A session's config and its metric rows up to ``cut`` steps; a run short of the cut is refused."""
    session = Session.open(folder.name, folder.parent)
    rows = [r for r in session.metrics() if r["step"] <= cut]
    if not rows or rows[-1]["step"] < cut:
        reached = rows[-1]["step"] if rows else 0
        raise SystemExit(f"{folder}: its metrics end at step {reached:,}, before the cut at {cut:,}")
    return TrainConfig.from_dict(session.config).to_dict(), rows


def _reached(step: float) -> float | None:
    # None, not NaN, for "never": the JSON stays valid JSON.
    return step if math.isfinite(step) else None


def screen(arms: dict[str, list[Path]], target: float, cut: int, window: tuple[int, int], gain: float) -> dict:
    """Per arm and seed the window mean and the steps to ``target``; per arm the seed-mean
    curve's, and whether the arm passes against the first (see the module docstring)."""
    out: dict = {"target": target, "cut": cut, "window": list(window), "gain": gain, "arms": {}}
    seeds0 = env0 = None
    for name, folders in arms.items():
        runs = {}
        for folder in folders:
            config, rows = load_run(folder, cut)
            if config["seed"] in runs:
                raise SystemExit(f"arm {name}: two sessions of seed {config['seed']}")
            if env0 is not None and config["env"] != env0:
                raise SystemExit(f"arm {name}: {folder} is on {config['env']}, the others on {env0}")
            env0 = config["env"]
            runs[config["seed"]] = (folder, rows)
        if seeds0 is not None and sorted(runs) != seeds0:
            raise SystemExit(f"arm {name} has seeds {sorted(runs)}, the first arm {seeds0}: screen on the same seeds")
        seeds0 = sorted(runs)
        curve = mean_curve([{"metrics": rows} for _, rows in runs.values()])
        out["arms"][name] = {
            "per_seed": {str(s): {"session": str(f), "window_mean": window_mean(rows, window),
                                  "steps_to_target": _reached(steps_to_reach(rows, target))}
                         for s, (f, rows) in sorted(runs.items())},
            "mean_window_mean": window_mean(curve, window),
            "mean_steps_to_target": _reached(steps_to_reach(curve, target)),
        }
    base = next(iter(out["arms"].values()))["mean_window_mean"]
    for arm in out["arms"].values():
        # A share of a baseline at or below 0 means nothing; such a screen passes on the reach alone.
        arm["gain_over_first"] = arm["mean_window_mean"] / base - 1 if base > 0 else None
        arm["passes"] = bool(arm["mean_steps_to_target"] is not None
                             or (arm["gain_over_first"] is not None and arm["gain_over_first"] >= gain))
    out["env"], out["seeds"] = env0, seeds0
    return out


def _steps(x: float | None) -> str:
    return "never" if x is None else f"{int(x):,}"


def _share(x: float | None) -> str:
    return "—" if x is None else f"{x:+.0%}"


def table(result: dict) -> str:
    """The screen as a Markdown table: a row per seed, a column per arm."""
    names = list(result["arms"])
    a, b = result["window"]
    lines = [f"each cell: mean return over steps {a:,}–{b:,} @ steps to {result['target']:g} (within {result['cut']:,})",
             "| seed | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for s in (str(s) for s in result["seeds"]):
        cells = (result["arms"][n]["per_seed"][s] for n in names)
        lines.append(f"| {s} | " + " | ".join(f"{c['window_mean']:,.1f} @ {_steps(c['steps_to_target'])}" for c in cells) + " |")
    arms = [result["arms"][n] for n in names]
    lines.append("| seed-mean curve | " + " | ".join(
        f"{m['mean_window_mean']:,.1f} @ {_steps(m['mean_steps_to_target'])} ({_share(m['gain_over_first'])})"
        for m in arms) + " |")
    lines.append("| passes | " + " | ".join("baseline" if i == 0 else ("yes" if m["passes"] else "no")
                                             for i, m in enumerate(arms)) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--arm", type=_arm, action="append", required=True, metavar="NAME=SESSION[,SESSION ...]",
                    help="an arm and its sessions, one per seed; the first arm is the baseline")
    ap.add_argument("--target", type=float, required=True, help="the return to reach (PPO's final return)")
    ap.add_argument("--cut", type=int, required=True, help="steps every run is cut at")
    ap.add_argument("--window", type=_window, default=None,
                    help="START:END steps the window mean spans (default: the second half of the cut)")
    ap.add_argument("--gain", type=float, default=0.2, help="share above the baseline's window mean that passes")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    arms = dict(args.arm)
    if len(arms) != len(args.arm):
        raise SystemExit("two arms of one name")
    result = screen(arms, args.target, args.cut, args.window or (args.cut // 2, args.cut), args.gain)
    print(table(result))
    write_json(args.json, result)


if __name__ == "__main__":
    main()
