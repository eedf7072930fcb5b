"""Where a finished run's return falls, and whether the falls follow reward swaps.

    python benchmarks/bench_falls.py SESSION [SESSION ...] [--window 50000] [--drop 0.25] [--json PATH]

Each SESSION is a training session folder of any method. Its task return is averaged over
windows of ``--window`` steps; a *fall* is a window whose mean is more than ``--drop`` (a share)
below the window before it. A fall is *near a swap* when a new reward version came into force
in either of its two windows. If swaps caused the falls, pairs of consecutive windows near a
swap would hold falls more often than the other pairs; a run without swaps (``ppo``) shows how
often the agent falls on its own.

Sessions whose metrics carry SB3's update diagnostics (``train/approx_kl``, ``train/std``, …,
logged since ``38270a5``) also get, per fall, those diagnostics' means in the fall's window and
the window before, and per method the median ratio of each (window over the window before)
over the falls against the same ratio over the pairs without a fall: a diagnostic that moves
with the falls and not elsewhere is a lead on their cause.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from common import write_json

from iil_studio.training.bench import _curve, final_return
from iil_studio.training.loop import TrainConfig
from iil_studio.training.session import Session


def windows(rows: list[dict], width: int) -> tuple[np.ndarray, np.ndarray]:
    """Start step and mean task return of each window of ``width`` steps that holds an epoch."""
    steps, ret = _curve(rows)
    # Whole windows only: the run's last epochs past the last multiple of ``width`` would
    # make a window of one or two epochs.
    starts = np.arange(0, steps.max() - width + 1, width) if steps.size else np.zeros(0)
    held = [(a, ret[(steps > a) & (steps <= a + width)]) for a in starts]
    held = [(a, v.mean()) for a, v in held if v.size]
    return np.array([a for a, _ in held]), np.array([m for _, m in held])


#: SB3's update diagnostics read against the falls (the keys that PPO, A2C or TRPO log).
DIAGNOSTICS = ("train/approx_kl", "train/clip_fraction", "train/std", "train/entropy_loss",
               "train/explained_variance", "train/value_loss", "train/policy_gradient_loss")


def window_diagnostics(rows: list[dict], starts: np.ndarray, width: int) -> dict[str, np.ndarray]:
    """Mean of each diagnostic the rows carry, per window (NaN where a window has none)."""
    steps = np.array([r["step"] for r in rows], dtype=float)
    out = {}
    for key in DIAGNOSTICS:
        v = np.array([r.get(key) if r.get(key) is not None else np.nan for r in rows], dtype=float)
        if np.isfinite(v).any():
            out[key] = np.array([np.nanmean(w) if np.isfinite(w := v[(steps > a) & (steps <= a + width)]).any()
                                 else np.nan for a in starts])
    return out


def swap_steps(rows: list[dict]) -> list[int]:
    """Steps of the first epoch logged under each new reward version."""
    out, prev = [], None
    for r in rows:
        v = r.get("reward_version")
        if prev is not None and v != prev:
            out.append(int(r["step"]))
        prev = v
    return out


def run_session(folder: Path, width: int, drop: float) -> dict:
    """The windows, swaps and falls of one session."""
    session = Session.open(folder.name, folder.parent)
    rows = session.metrics()
    if not rows:
        raise SystemExit(f"{folder}: no metrics rows")
    starts, means = windows(rows, width)
    if means.size < 2:
        raise SystemExit(f"{folder}: fewer than two whole windows of {width:,} steps; pass a smaller --window")
    swaps = np.array(swap_steps(rows), dtype=float)

    # near[k]: a swap inside windows k-1 and k (near[0] is unused).
    near = [False] + [bool(((swaps > starts[k - 1]) & (swaps <= starts[k] + width)).any())
                      for k in range(1, len(means))]
    pairs = range(1, len(means))
    falls = [{"step": int(starts[k]), "before": float(means[k - 1]), "after": float(means[k]),
              "share": float(1 - means[k] / means[k - 1]), "near_swap": near[k],
              "steps_since_swap": int(starts[k] - swaps[swaps <= starts[k]].max()) if (swaps <= starts[k]).any() else None}
             for k in pairs if means[k - 1] > 0 and means[k] < (1 - drop) * means[k - 1]]
    diag = window_diagnostics(rows, starts, width)
    fell = {f["step"] for f in falls}
    ratios: dict[str, dict[str, list[float]]] = {}
    for key, v in diag.items():
        for f in falls:
            k = int(np.searchsorted(starts, f["step"]))
            f[key] = [float(v[k - 1]), float(v[k])]
        # A ratio of magnitudes, so that a sign (entropy_loss is negative) does not flip it.
        r = {"falls": [], "elsewhere": []}
        for k in pairs:
            if np.isfinite(v[k - 1]) and np.isfinite(v[k]) and v[k - 1] != 0:
                r["falls" if int(starts[k]) in fell else "elsewhere"].append(float(abs(v[k]) / abs(v[k - 1])))
        ratios[key] = r
    peak = int(np.argmax(means))
    return {"session": folder.name, "method": TrainConfig.from_dict(session.config).method,
            "final": final_return(rows), "peak": float(means[peak]), "peak_step": int(starts[peak]),
            "swaps": [int(s) for s in swaps], "pairs": len(pairs),
            "pairs_near_swap": sum(near[1:]), "falls": falls,
            "windows": [round(float(m), 1) for m in means], "diagnostic_ratios": ratios}


def _ratio(x: float | None) -> str:
    return "—" if x is None else f"{x:.2f}×"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sessions", nargs="+", type=Path)
    ap.add_argument("--window", type=int, default=50_000, help="steps a window spans (default 50,000)")
    ap.add_argument("--drop", type=float, default=0.25, help="share a fall loses at least (default 0.25)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    if args.window <= 0 or not 0 < args.drop < 1:
        ap.error("--window must be positive and --drop between 0 and 1")
    rows = [run_session(folder, args.window, args.drop) for folder in args.sessions]
    for r in rows:
        falls = ", ".join(f"{f['step'] // 1000}k {f['before']:.0f}->{f['after']:.0f}"
                          f"{' (swap)' if f['near_swap'] else ''}" for f in r["falls"]) or "none"
        print(f"{r['session']}: final {r['final']:.1f}, peak {r['peak']:.1f} at {r['peak_step'] // 1000}k, "
              f"{len(r['swaps'])} swaps; falls: {falls}")
    by_method: dict[str, dict] = {}
    for r in rows:
        m = by_method.setdefault(r["method"], {"runs": 0, "falls": 0, "falls_near_swap": 0, "pairs": 0,
                                               "pairs_near_swap": 0, "peak_to_final": [],
                                               "diagnostic_ratios": {}})
        m["runs"] += 1
        m["falls"] += len(r["falls"])
        m["falls_near_swap"] += sum(f["near_swap"] for f in r["falls"])
        m["pairs"] += r["pairs"]
        m["pairs_near_swap"] += r["pairs_near_swap"]
        m["peak_to_final"].append(1 - r["final"] / r["peak"] if r["peak"] > 0 else None)
        for key, rr in r["diagnostic_ratios"].items():
            agg = m["diagnostic_ratios"].setdefault(key, {"falls": [], "elsewhere": []})
            agg["falls"] += rr["falls"]
            agg["elsewhere"] += rr["elsewhere"]
    for method, m in by_method.items():
        drops = [d for d in m["peak_to_final"] if d is not None]
        near, far = m["pairs_near_swap"], m["pairs"] - m["pairs_near_swap"]
        m["fall_rate_near_swap"] = m["falls_near_swap"] / near if near else None
        m["fall_rate_elsewhere"] = (m["falls"] - m["falls_near_swap"]) / far if far else None
        print(f"{method}: {m['runs']} runs, {m['falls']} falls in {m['pairs']} window pairs; near a swap "
              f"{m['falls_near_swap']} in {near} pairs, elsewhere {m['falls'] - m['falls_near_swap']} in {far}; "
              f"final below peak by {np.median(drops):.0%} (median)")
        for key, agg in m["diagnostic_ratios"].items():
            med = {k: float(np.median(v)) if v else None for k, v in agg.items()}
            agg["median"] = med
            print(f"  {key}: window over the one before, median {_ratio(med['falls'])} over "
                  f"{len(agg['falls'])} falls, {_ratio(med['elsewhere'])} over {len(agg['elsewhere'])} other pairs")
    write_json(args.json, {"window": args.window, "drop": args.drop, "methods": by_method, "sessions": rows})


if __name__ == "__main__":
    main()
