"""Training-loop figures: environment steps per second by method, and peak memory.

Runs :class:`~iil_studio.training.loop.TrainingLoop` for ``--steps`` agent steps with each
method of ``--methods`` on ``--env`` (one after another, in child processes so each peak
is its own) and reports, per method:

* ``fps`` — agent-training steps per second over the run after the first tree (PPO's
  updates included), so ``ppo`` against ``iil-re`` is the cost of the symbolic reward and
  the explanations inside real training, in the same run;
* ``peak_rss_mb`` — the process's peak resident memory, with the policy buffer at its full
  capacity (``--buffer``, 10^6 transitions by default). The buffer is allocated up front
  but its pages are only resident once written, so a short run does not hold all of it:
  the peak of a full buffer needs a run of at least ``--buffer`` steps, e.g.
  ``--methods iil-re --steps 1000000 --refit-every 50`` (Algorithm 2 with its refits).

Prints a table and writes ``--json PATH``.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import tempfile
import time
from pathlib import Path

from common import write_json


def _one(env: str, method: str, steps: int, buffer: int, refit_every: int, out: mp.Queue) -> None:
    import torch

    from iil_studio.training.loop import Metrics, TrainConfig, TrainingLoop

    torch.set_num_threads(1)
    cfg = TrainConfig(env=env, method=method, steps=steps, buffer_size=buffer, discovery_seconds=10,
                      refit_every=refit_every, snapshot_every=10, checkpoint_every=0)
    loop = TrainingLoop(cfg)
    marks: list[tuple[float, int]] = []
    loop.subscribe(lambda e: marks.append((time.perf_counter(), e.step)) if isinstance(e, Metrics) else None)
    t0 = time.perf_counter()
    loop.run()
    total = time.perf_counter() - t0
    (ta, sa), (tb, sb) = marks[0], marks[-1]
    out.put({"method": method, "fps": (sb - sa) / (tb - ta) if tb > ta else None, "seconds": total,
             "steps": loop.step, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
             "buffer_mb": loop.buffer.nbytes / 2**20 if loop.buffer is not None else 0.0})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="iil_studio/HopperSparse-v0")
    ap.add_argument("--methods", default="ppo,iil-r,iil-re")
    ap.add_argument("--steps", type=int, default=20_480)
    ap.add_argument("--buffer", type=int, default=1_000_000)
    ap.add_argument("--refit-every", type=int, default=10_000, metavar="H",
                    help="epochs between refits (default 10000: none in a short run, so fps is the wrapper's cost; "
                         "50 for Algorithm 2 as trained)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    ctx = mp.get_context("spawn")
    rows = []
    with tempfile.TemporaryDirectory():
        for method in args.methods.split(","):
            q = ctx.Queue()
            p = ctx.Process(target=_one, args=(args.env, method, args.steps, args.buffer, args.refit_every, q))
            p.start()
            rows.append(q.get())
            p.join()
    base = next((r["fps"] for r in rows if r["method"] == "ppo"), None)
    print(f"{args.env}, {args.steps} steps, policy buffer {args.buffer:,}")
    for r in rows:
        rel = f"{(base / r['fps'] - 1) * 100:+.1f} % time/step vs ppo" if base and r["fps"] else ""
        print(f"{r['method']:<8} {r['fps']:8.0f} steps/s  peak RSS {r['peak_rss_mb']:7.0f} MB  "
              f"(buffer {r['buffer_mb']:.0f} MB)  {rel}")
    write_json(args.json, {"env": args.env, "steps": args.steps, "buffer": args.buffer,
                           "refit_every": args.refit_every, "runs": rows})


if __name__ == "__main__":
    main()
