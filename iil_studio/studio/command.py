"""``iil-studio serve``: the Studio on a session, with its training in a second process.

A new ``--session`` is created (defaults: the bundled default task, a sparse Hopper, with
iIL-re); an existing one is resumed. The page is served on 127.0.0.1 unless ``--host``
says otherwise. Ctrl-C stops training (which writes a checkpoint) and then the server, so
``iil-studio serve --session NAME`` later continues where it stopped.
"""

from __future__ import annotations

import argparse
import signal
import threading
from typing import Any

__all__ = ["SERVE_DEFAULTS", "add_arguments", "run"]

#: Settings of a new session started from the Studio, over TrainConfig's: a long run, and a
#: first discovery short enough that the first tree shows within a minute on a fresh machine
#: (where numba also compiles the evaluator, about 20 s, once).
SERVE_DEFAULTS: dict[str, Any] = {"steps": 1_000_000, "discovery_seconds": 15.0}


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``iil-studio serve``."""
    from iil_studio.training.command import add_train_options

    add_train_options(p)
    p.add_argument("--host", default="127.0.0.1", help="interface to serve on (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080)")
    p.add_argument("--no-training", action="store_true", help="show the stored session without training")


def run(args: argparse.Namespace) -> int:
    """Start training and the Studio; serve until Ctrl-C (or, with a step budget, until
    training ends and Ctrl-C is pressed)."""
    from iil_studio.studio.app import Studio
    from iil_studio.studio.channel import TrainingProcess
    from iil_studio.training.command import open_or_create_session

    session, resumed = open_or_create_session(args, "studio", SERVE_DEFAULTS)
    process = None
    if not args.no_training:
        process = TrainingProcess(session.folder, args.steps if resumed else None)
        process.start()
    studio = Studio(session, process, host=args.host, port=args.port)
    print(f"iIL Studio: {studio.url}  (session {session.folder}; Ctrl-C stops training and the server)", flush=True)
    stop = threading.Event()
    previous = signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        while not stop.wait(0.5):
            pass
    finally:
        # A second Ctrl-C must not cut the checkpoint short: shutting down ignores it.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        if process is not None and process.alive:
            print("stopping training (writing a checkpoint) ...", flush=True)
        elif process is not None:
            print("training had already ended" + (f" ({process.exited.reason})" if process.exited else ""), flush=True)
        try:
            if process is not None:
                studio.close_training(process)
            studio.close()
        finally:
            signal.signal(signal.SIGINT, previous)
    print(f"stopped; resume with: iil-studio serve --session {session.name}", flush=True)
    return 0
