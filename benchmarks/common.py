"""What the benchmark scripts share: latency statistics, a free port, the ``--json`` file.

The scripts run as ``python benchmarks/NAME.py``, so this folder is on ``sys.path`` and
``from common import …`` finds this module.
"""

from __future__ import annotations

import argparse
import json
import socket
from collections.abc import Callable
from pathlib import Path

import numpy as np

from iil_studio.training.session import Session, SessionError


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


def report_sessions(doc: str, run_session: Callable[[Path, int], dict], line: str, samples: int) -> None:
    """The command line of the scripts that read finished sessions: ``SESSION [SESSION ...]
    [--samples N] [--json PATH]``; one printed line per session, then the JSON.

    :param doc: the script's docstring (its first paragraph is the help text).
    :param run_session: the figures of one session folder, given ``--samples``.
    :param line: the printed line, a ``str.format`` template over one session's figures.
    :param samples: the default of ``--samples``.
    """
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("sessions", nargs="+", type=Path)
    ap.add_argument("--samples", type=int, default=samples)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    rows = [run_session(folder, args.samples) for folder in args.sessions]
    for r in rows:
        print(line.format_map(r))
    write_json(args.json, {"samples": args.samples, "sessions": rows})


def open_checkpointed_session(folder: Path) -> Session:
    """The training session in ``folder``; stops with a message if it has no checkpoint."""
    try:
        session = Session.open(folder.name, folder.parent)
    except SessionError as exc:
        raise SystemExit(f"{folder}: {exc}") from None
    if not session.has_checkpoint():
        raise SystemExit(f"{folder}: no checkpoint to read")
    return session


def latest_buffer_inputs(session: Session, samples: int) -> np.ndarray:
    """The last ``samples`` agent inputs (s, a) of the checkpoint's policy buffer, oldest
    first, as float64: the states the final policy visited."""
    with np.load(session.checkpoint / "policy_buffer.npz") as buf:
        return np.concatenate((buf["obs"][-samples:], buf["act"][-samples:]), axis=1).astype(np.float64)
