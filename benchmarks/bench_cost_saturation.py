"""Is the expert cost flat on the agent's transitions, and does a gradient penalty change that?

    python benchmarks/bench_cost_saturation.py SESSION [SESSION ...] [--penalties 0,1,10]
        [--rounds 200] [--json PATH]

Each SESSION is a training session folder of a method with an expert cost (its
``cost_dataset.npz``: the balanced dataset of eq. (2), expert rows first, as the latest refit
built it). The cost stored there is summarised first: the share of the agent's rows with
c < 10^-6 and c < 0.01 (a discriminator that separates the two sets perfectly gives the
agent c ≈ 0 everywhere, and a tree fitted to that pays nothing for any difference between
the agent's own states). Then, per ``--penalties`` weight, a fresh discriminator
(:class:`~iil_studio.expert_cost.DiscriminatorConfig` with that ``gradient_penalty``, the
run's seed) is trained for ``--rounds`` rounds (200: the training loop's fit before its first
discovery) on half of the expert rows against half of the agent rows, and scored on the
other halves: its accuracy on each, the same two shares and the median cost on the agent's
held-out rows, and, where the task names a ``forward_velocity`` input, the Spearman rank
correlation of the cost with it on those rows (whether the cost, inside the agent's own
states, ranks moving forward higher), beside that of the stored cost.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
from common import write_json
from scipy.stats import spearmanr

from iil_studio.expert_cost import DiscriminatorConfig, ExpertCost, PolicyBuffer
from iil_studio.tasks import get_task
from iil_studio.training.session import Session, SessionError


def _shares(c: np.ndarray) -> dict:
    return {"below_1e-6": float(np.mean(c < 1e-6)), "below_0.01": float(np.mean(c < 0.01)),
            "median": float(np.median(c))}


def _rho(c: np.ndarray, v: np.ndarray | None) -> float | None:
    return None if v is None else float(spearmanr(c, v)[0])


def measure(folder: Path, penalties: list[float], rounds: int) -> dict:
    """The figures of one session (see the module docstring)."""
    try:
        session = Session.open(folder.name, folder.parent)
        stored = session.load_cost_dataset()
    except SessionError as exc:
        raise SystemExit(f"{folder}: {exc}") from None
    if stored is None:
        raise SystemExit(f"{folder}: no cost dataset (a method with an expert cost writes one at its first discovery)")
    X, y, version = stored
    env_id, seed = session.config["env"], int(session.config.get("seed", 0))
    task = get_task(env_id)
    obs_dim, names = len(task.obs_names), list(task.inputs.names)
    n = len(y) // 2  # expert rows first, as many as the agent's
    expert, agent, agent_cost = X[:n], X[n:], y[n:]
    velocity = names.index("forward_velocity") if "forward_velocity" in names else None
    order = np.random.default_rng(seed).permutation(n)
    fit, held = order[: n // 2], order[n // 2 :]
    v_held = None if velocity is None else agent[held, velocity]
    out = {"session": folder.name, "env": env_id, "version": version, "rows_per_side": n,
           "stored": {**_shares(agent_cost), "rho_forward_velocity": _rho(agent_cost[held], v_held)},
           "fresh": {}}
    for lam in penalties:
        cost = ExpertCost(expert[fit, :obs_dim], expert[fit, obs_dim:], DiscriminatorConfig(seed=seed, gradient_penalty=lam))
        buffer = PolicyBuffer(obs_dim, X.shape[1] - obs_dim, capacity=len(fit), seed=seed)
        buffer.add(agent[fit, :obs_dim], agent[fit, obs_dim:])
        t0 = time.perf_counter()
        cost.train(buffer, rounds)
        seconds = time.perf_counter() - t0
        c_agent = cost.cost(agent[held, :obs_dim], agent[held, obs_dim:])
        c_expert = cost.cost(expert[held, :obs_dim], expert[held, obs_dim:])
        out["fresh"][f"{lam:g}"] = {"expert_accuracy": float(np.mean(c_expert > 0.5)),
                                    "agent_accuracy": float(np.mean(c_agent < 0.5)), **_shares(c_agent),
                                    "rho_forward_velocity": _rho(c_agent, v_held), "seconds": seconds}
    return out


def _fmt(fig: dict) -> str:
    rho = "" if fig["rho_forward_velocity"] is None else f", rho(c, forward_velocity) {fig['rho_forward_velocity']:+.3f}"
    acc = f"accuracy expert {fig['expert_accuracy']:.3f} agent {fig['agent_accuracy']:.3f}, " if "expert_accuracy" in fig else ""
    return (f"{acc}agent c < 1e-6 {100 * fig['below_1e-6']:.1f}%, < 0.01 {100 * fig['below_0.01']:.1f}%, "
            f"median {fig['median']:.2e}{rho}")


def _weights(text: str) -> list[float]:
    try:
        values = [float(p) for p in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of numbers") from None
    if not all(math.isfinite(v) and v >= 0 for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: every weight must be a finite number >= 0")
    return values


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sessions", nargs="+", type=Path, metavar="SESSION")
    ap.add_argument("--penalties", type=_weights, default=[0.0, 1.0, 10.0],
                    help="comma-separated gradient penalty weights (0: none); default 0,1,10")
    ap.add_argument("--rounds", type=int, default=200)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    results = []
    for folder in args.sessions:
        r = measure(folder, args.penalties, args.rounds)
        results.append(r)
        print(f"{r['session']} (cost dataset of version {r['version']}, {r['rows_per_side']:,} rows a side)")
        print(f"  stored cost: {_fmt(r['stored'])}")
        for lam, fig in r["fresh"].items():
            print(f"  fresh D, gradient penalty {lam}, {args.rounds} rounds ({fig['seconds']:.0f} s): {_fmt(fig)}")
    write_json(args.json, {"rounds": args.rounds, "penalties": args.penalties, "sessions": results})


if __name__ == "__main__":
    main()
