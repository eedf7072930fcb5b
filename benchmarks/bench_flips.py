"""Does the reward in force pay the agent for a gait the expert never shows?

    python benchmarks/bench_flips.py SESSION [SESSION ...] [--input front_tip_angle]
        [--beyond 1.5708] [--window 100000] [--json PATH]

A HalfCheetah that tips onto its back early can learn to run there: a return of about
1,000 where an upright run reaches 2,000 to 3,500, and it does not come back. Each SESSION is
a finished training session folder with a checkpoint; its policy buffer holds the agent's
last transitions in the order they were made (all of them in a 10^6-step run). A row is
*flipped* where ``|input| > beyond`` (by default the front tip's pitch beyond a quarter
turn; the shipped HalfCheetah demonstrations have no such row). Per window of ``--window``
steps the script prints the share of flipped rows, and, for a method with reward versions,
per version the median of its tree on the upright and on the flipped rows collected while
it was in force (from the step the version was made to the next one's): a version that pays
flipped rows more than upright ones pays the agent for staying on its back. Beside it, the
expert cost stored at the last refit (``cost_dataset.npz``) on the expert's rows and on the
agent's upright and flipped rows: what the tree was fitted to.

The buffer's rows are placed by the checkpoint's step (the last row is the last step); a
run longer than the buffer's capacity has lost its oldest rows, and a version in force only
before them is reported without figures.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
from common import open_checkpointed_session, write_json

from iil_studio.symbolic.evaluate import evaluate
from iil_studio.tasks import task_inputs
from iil_studio.training.loop import TrainConfig

#: Rows whose tree values are evaluated per version at most (every k-th row of its span).
MAX_ROWS = 20_000


def _median(values: np.ndarray) -> float | None:
    return float(np.median(values)) if values.size else None


def run_session(folder: Path, column_name: str, beyond: float, window: int) -> dict:
    """The figures of one session (see the module docstring)."""
    session = open_checkpointed_session(folder)
    config = TrainConfig.from_dict(session.config)
    names = task_inputs(config.env)
    column = names.index(column_name)  # a given name or s_j; None if neither
    if column is None:
        raise SystemExit(f"{folder}: task {config.env} has no input named {column_name!r}")
    if not (session.checkpoint / "policy_buffer.npz").is_file():
        raise SystemExit(f"{folder}: its checkpoint has no policy buffer (method {config.method} keeps none)")
    with np.load(session.checkpoint / "policy_buffer.npz") as buf:
        x = np.concatenate((buf["obs"], buf["act"]), axis=1).astype(np.float64)
    steps_done = int(json.loads((session.checkpoint / "state.json").read_text())["step"])
    # The buffer is the last len(x) transitions up to the checkpoint, oldest first; a run
    # shorter than the buffer starts with the warm-up's rows, at steps below 0.
    first_step = steps_done - len(x)
    flipped = np.abs(x[:, column]) > beyond
    windows = [{"start": first_step + a, "flipped": float(flipped[a:a + window].mean())}
               for a in range(0, len(x), window)]
    out = {"session": folder.name, "folder": str(folder), "env": config.env, "method": config.method,
           "input": column_name, "beyond": beyond, "rows": len(x), "first_step": first_step,
           "windows": windows, "versions": []}
    versions = session.reward_versions()
    starts = [int(v.metadata.get("step", 0)) for v in versions]
    for v, a, b in zip(versions, starts, [*starts[1:], first_step + len(x)]):
        lo, hi = max(a - first_step, 0), b - first_step
        if hi <= lo:
            # In force only before the buffer's oldest row (or never: superseded at once).
            out["versions"].append({"version": v.version, "from": a, "to": b, "rows": 0})
            continue
        rows = x[lo:hi][:: max(1, (hi - lo) // MAX_ROWS)]
        f = np.abs(rows[:, column]) > beyond
        value = evaluate(v.reward, rows)
        up, down = _median(value[~f]), _median(value[f])
        out["versions"].append({
            "version": v.version, "from": a, "to": b, "rows": int(len(rows)), "flipped": float(f.mean()),
            "tree_upright": up, "tree_flipped": down,
            "pays_flipped_more": bool(up is not None and down is not None and down > up)})
    stored = session.load_cost_dataset()
    if stored is not None:
        X, y, version = stored
        n = len(y) // 2  # expert rows first, as many as the agent's
        f = np.abs(X[n:, column]) > beyond
        out["cost_dataset"] = {"version": version, "expert_flipped": float(np.mean(np.abs(X[:n, column]) > beyond)),
                               "agent_flipped": float(f.mean()), "cost_expert": _median(y[:n]),
                               "cost_agent_upright": _median(y[n:][~f]), "cost_agent_flipped": _median(y[n:][f])}
    return out


def _fmt(v: float | None) -> str:
    return "—" if v is None else f"{v:+.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sessions", nargs="+", type=Path, metavar="SESSION")
    ap.add_argument("--input", default="front_tip_angle", help="the task input that says a row is flipped")
    ap.add_argument("--beyond", type=float, default=math.pi / 2, help="|input| above this is flipped")
    ap.add_argument("--window", type=int, default=100_000)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    if not (math.isfinite(args.beyond) and args.window > 0):
        ap.error(f"--beyond must be finite and --window positive, got {args.beyond} and {args.window}")
    results = []
    for folder in args.sessions:
        r = run_session(folder, args.input, args.beyond, args.window)
        results.append(r)
        print(f"{r['session']} ({r['method']}): flipped per {args.window:,} steps "
              + " ".join(f"{w['flipped']:.0%}" for w in r["windows"]))
        for v in r["versions"]:
            if not v["rows"]:
                print(f"  v{v['version']} steps {v['from']:,}–{v['to']:,}: before the buffer's first row")
                continue
            mark = "  <- pays flipped rows more" if v["pays_flipped_more"] else ""
            print(f"  v{v['version']} steps {v['from']:,}–{v['to']:,}: flipped {v['flipped']:.1%}, tree median "
                  f"upright {_fmt(v['tree_upright'])}, flipped {_fmt(v['tree_flipped'])}{mark}")
        c = r.get("cost_dataset")
        if c:
            print(f"  stored cost (version {c['version']}): expert {_fmt(c['cost_expert'])} "
                  f"({c['expert_flipped']:.1%} flipped); agent upright {_fmt(c['cost_agent_upright'])}, "
                  f"flipped {_fmt(c['cost_agent_flipped'])} ({c['agent_flipped']:.1%} flipped)")
    write_json(args.json, {"input": args.input, "beyond": args.beyond, "window": args.window, "sessions": results})


if __name__ == "__main__":
    main()
