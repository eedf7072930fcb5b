"""What the benchmark scripts share: latency statistics, a free port, the ``--json`` file.

The scripts run as ``python benchmarks/NAME.py``, so this folder is on ``sys.path`` and
``from common import …`` finds this module.
"""

from __future__ import annotations

import json
import socket
from pathlib import Path

import numpy as np


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def latency_stats(seconds: list[float]) -> dict:
    """Count, mean, median, p95, best and worst of a list of durations, in milliseconds."""
    a = np.asarray(seconds, dtype=float) * 1000.0
    return {"n": len(a), "mean_ms": float(a.mean()), "median_ms": float(np.median(a)),
            "p95_ms": float(np.percentile(a, 95)), "best_ms": float(a.min()), "max_ms": float(a.max())}


def write_json(path: Path | None, results: dict) -> None:
    """Write ``results`` to ``path`` (the ``--json`` argument; nothing when it is None)."""
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=2))
    print(f"wrote {path}")
