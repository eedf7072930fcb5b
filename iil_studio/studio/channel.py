"""The channel between the Studio and its training process.

Training runs in its own process (``multiprocessing``, *spawn* start method) so that PPO,
the discriminator and the search can use a core fully while the web server stays
responsive. The two processes share nothing but two ``multiprocessing.Queue`` objects:

``commands`` (Studio → training)
    The loop's command dataclasses (:class:`~iil_studio.training.loop.SwapReward`,
    :class:`~iil_studio.training.loop.Pause`, ``Resume``, ``Stop``, ``Checkpoint``), pickled;
    ``None`` ends the command reader.
``events`` (training → Studio)
    Every event the loop emits (:class:`~iil_studio.training.loop.StageChanged`,
    ``Metrics``, ``NewRewardVersion``, ``RolloutSnapshot``, ``CheckpointSaved``,
    ``CommandFailed``, ``Finished``), pickled, in order; then :class:`ProcessExited`.

The training process ignores SIGINT: Ctrl-C in the terminal reaches the Studio, which sends
``Stop``, so the loop finishes its step and writes a checkpoint before it exits — the session
stays resumable. A SIGTERM that reaches the training process itself (sent to the process
group) is turned into the same ``Stop``. Everything durable goes through the session folder, not the channel: a
Studio that restarts reads the history from disk.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import signal
import time
import traceback
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from iil_studio.symbolic.errors import RewardError
from iil_studio.training.loop import Command, Event, Stop

__all__ = ["ProcessExited", "TrainingProcess"]


@dataclass(frozen=True)
class ProcessExited:
    """The training process has ended: ``reason`` is the loop's (``done``/``stopped``) or
    ``"error"`` with the traceback in ``detail``."""

    reason: str
    detail: str = ""


def _wait_for_kernels(marker: str, limit: float = 60.0) -> Any:
    """A loop listener that holds the first search until the evaluator's kernels are
    compiled (by :func:`~iil_studio.symbolic.evaluate.warm_up` in another process): compiling
    them here as well would cost the same 20 s again."""
    done = {"waited": False}

    def listen(event: Any) -> None:
        from iil_studio.training.loop import StageChanged

        if done["waited"] or not isinstance(event, StageChanged) or event.stage != "discovery":
            return
        done["waited"] = True
        deadline = time.monotonic() + limit
        while not Path(marker).exists() and time.monotonic() < deadline:
            time.sleep(0.1)

    return listen


def _worker(session_folder: str, steps: int | None, commands: Any, events: Any, marker: str | None = None) -> None:
    """The training process: resume (or start) the session's loop and serve the channel."""
    import threading

    import torch

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(1)
    try:
        from iil_studio.training.loop import CommandFailed, TrainingError, TrainingLoop
        from iil_studio.training.session import Session

        loop = TrainingLoop.resume(Session.open(session_folder), steps)
        if marker is not None:
            loop.subscribe(_wait_for_kernels(marker))
        loop.subscribe(events.put)
        # A SIGTERM to the whole process group (a service manager, `timeout`) stops cleanly too.
        signal.signal(signal.SIGTERM, lambda *_: loop.send(Stop()))

        def read_commands() -> None:
            while True:
                command = commands.get()
                if command is None:
                    return
                try:
                    loop.send(command)
                except TrainingError as exc:  # training ended while the command was on its way
                    events.put(CommandFailed(type(command).__name__.lower(), str(exc)))

        threading.Thread(target=read_commands, daemon=True, name="iil-commands").start()
        reason = loop.run()
        events.put(ProcessExited(reason))
    except BaseException as exc:  # noqa: BLE001 - the Studio must learn why training died
        events.put(ProcessExited("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))
    finally:
        events.close()
        events.join_thread()


class TrainingProcess:
    """The Studio's handle on the training process of one session.

    :param session_folder: the session (created beforehand, e.g. by the ``serve`` command).
    :param steps: a new total step budget (default: the session's).
    """

    def __init__(self, session_folder: str | Path, steps: int | None = None, *, warm_kernels: bool = True) -> None:
        ctx = mp.get_context("spawn")
        self.commands: Any = ctx.Queue()
        self.events: Any = ctx.Queue()
        self.warm_up: Any = None
        marker = None
        if warm_kernels:
            from iil_studio.symbolic.evaluate import warm_up

            # The kernels compile on the second core while training collects its first
            # transitions; the loop's first search then loads them from numba's cache.
            marker = str(Path(session_folder) / ".kernels-ready")
            Path(marker).unlink(missing_ok=True)
            self.warm_up = ctx.Process(target=warm_up, args=(marker,), name="iil-warm-up", daemon=True)
        self.process = ctx.Process(target=_worker, args=(str(session_folder), steps, self.commands, self.events,
                                                         marker), name="iil-training", daemon=False)
        self.exited: ProcessExited | None = None
        self.session_folder = Path(session_folder)

    def start(self) -> None:
        """Start the process (and the kernel warm-up beside it)."""
        if self.warm_up is not None:
            self.warm_up.start()
        self.process.start()

    @property
    def alive(self) -> bool:
        """The process is running."""
        return self.process.is_alive()

    def send(self, command: Command) -> None:
        """Send a command to the loop."""
        self.commands.put(command)

    def poll(self, timeout: float | None = 0.0) -> Iterator[Event | ProcessExited]:
        """Events that have arrived: waits up to ``timeout`` for the first, then takes what is
        there without waiting."""
        wait = timeout
        while True:
            try:
                event = self.events.get(timeout=wait) if wait else self.events.get_nowait()
            except queue.Empty:
                code = self.process.exitcode
                if self.exited is None and code is not None:
                    # Killed (SIGKILL, out of memory) before it could say why: the queue is
                    # empty for good, and the page must not go on showing a live stage.
                    self.exited = ProcessExited("error", f"the training process died (exit code {code}) "
                                                         "without reporting why")
                    self._note_death()
                    yield self.exited
                return
            wait = None
            if isinstance(event, ProcessExited):
                self.exited = event
            yield event

    def _note_death(self) -> None:
        # The dead process left session.json "running"; taking its lock, free now, records
        # that it was interrupted (Session.acquire), so that the session says so on disk.
        from iil_studio.training.session import Session

        try:
            session = Session.open(self.session_folder)
            session.acquire()
            session.release()
        except (RewardError, OSError):
            pass  # another process took the session meanwhile, or it is gone: nothing to note

    def send_stop(self) -> None:
        """Ask the loop to stop after its current step (it then writes a checkpoint)."""
        if self.process.is_alive():
            self.send(Stop())

    def stop(self, timeout: float = 120.0) -> None:
        """Ask the loop to stop (it writes a checkpoint), wait for the process, and end it
        forcibly only if it does not exit within ``timeout`` seconds."""
        self.send_stop()
        deadline = time.monotonic() + timeout
        while self.process.is_alive() and time.monotonic() < deadline:
            # Keep the pipe drained: a child blocks at exit until its queued events are read.
            for _ in self.poll(timeout=0.1):
                pass
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(10)
        self.commands.put(None)
