"""``iil-studio train``: run Algorithm 2 headless, in a session folder, with a progress bar.

A new ``--session NAME`` is created under ``--sessions-dir``; an existing one is resumed
from its latest checkpoint (the stored config is used; ``--steps`` may extend it). Ctrl-C
stops training after the current step and writes a checkpoint, so the session resumes
where it stopped.
"""

from __future__ import annotations

import argparse
import signal
import threading
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from iil_studio.agent.algorithms import ALGORITHMS, METHODS
from iil_studio.cli import count_int, positive_int, positive_seconds, seed_int

__all__ = ["add_arguments", "run"]


def add_beta_schedule_options(p: argparse.ArgumentParser) -> None:
    """``--beta-final`` and ``--beta-decay`` (train, serve and bench)."""
    p.add_argument("--beta-final", type=float, default=None, metavar="B",
                   help="with --beta-decay: the bonus weight goes linearly from --beta to B between two steps")
    p.add_argument("--beta-decay", type=count_int, nargs=2, default=None, metavar=("START", "END"),
                   help="the steps --beta-final's decay starts and ends at (before START --beta, after END B)")


def add_train_options(p: argparse.ArgumentParser) -> None:
    """Options shared by ``train`` and ``serve`` (what to train). Options left out take the
    :class:`~iil_studio.training.loop.TrainConfig` default for a new session and the stored
    value for a resumed one."""
    from iil_studio.training.loop import TrainConfig

    d = TrainConfig()
    p.add_argument("--env", default=None, metavar="ENV", help=f"task id (default {d.env})")
    p.add_argument("--method", default=None, choices=list(METHODS), help=f"method (default {d.method})")
    p.add_argument("--steps", type=positive_int, default=None, metavar="N",
                   help=f"environment steps of agent training (default {d.steps}; 1e6 style allowed)")
    p.add_argument("--seed", type=seed_int, default=None, metavar="S", help="seed (default 0)")
    p.add_argument("--algo", choices=list(ALGORITHMS), default=None, help="RL algorithm (default ppo)")
    p.add_argument("--n-envs", type=positive_int, default=None, metavar="K", help="environments stepped together (default 1)")
    p.add_argument("--beta", type=float, default=None, metavar="B",
                   help=f"weight of the symbolic bonus (default {d.beta:g})")
    add_beta_schedule_options(p)
    p.add_argument("--refit-every", type=positive_int, default=None, metavar="H",
                   help=f"epochs between refits of the expert cost and the tree (default {d.refit_every})")
    p.add_argument("--discovery-seconds", type=positive_seconds, default=None, metavar="S",
                   help=f"budget of the first discovery (default {d.discovery_seconds:g})")
    p.add_argument("--refit-seconds", type=positive_seconds, default=None, metavar="S",
                   help=f"budget of each refit's discovery (default {d.refit_seconds:g})")
    p.add_argument("--discovery-iterations", type=positive_int, default=None, metavar="N",
                   help="run the first discovery for N iterations instead of --discovery-seconds, so that the same "
                        "seed finds the same trees however busy the machine is")
    p.add_argument("--refit-iterations", type=positive_int, default=None, metavar="N",
                   help="run each refit's discovery for N iterations instead of --refit-seconds")
    p.add_argument("--flat", action="store_true", help="flat discovery instead of hierarchical")
    p.add_argument("--normalize-reward", action="store_true",
                   help="divide the task reward by the running std of its returns before the bonus is added")
    p.add_argument("--explanation-statistics", choices=("running", "refit"), default=None,
                   help="whiten the explanations with running statistics kept across trees (running, the "
                        "default) or with statistics set from each new tree when it is swapped in (refit)")
    p.add_argument("--explanation-gate", action="store_true",
                   help="methods with explanations: scale the GRU's summary of them by a learned gate that starts at "
                        "zero, so the agent begins as PPO on the task observation")
    p.add_argument("--bonus-statistics", choices=("running", "refit"), default=None,
                   help="normalise the bonus with statistics set from each new tree's returns when it is swapped "
                        "in (refit, the default) or with running statistics kept across trees (running)")
    p.add_argument("--reward-inputs", choices=("state-action", "state"), default=None,
                   help="what the discovered trees may read: every entry of (s, a) (state-action, the default, "
                        "the paper's) or the observation's entries only (state)")
    p.add_argument("--swap-margin", type=float, default=None, metavar="DR",
                   help="a refit's tree replaces the one in force only if its fit R is higher by at least DR "
                        f"(default {d.swap_margin:g}: any improvement)")
    p.add_argument("--order-gate", action="store_true",
                   help="a refit's tree that orders the agent's rows of the cost dataset against the cost, and "
                        "worse than the tree in force, is not swapped in")
    p.add_argument("--gradient-penalty", type=float, default=None, metavar="L",
                   help="methods with an expert cost: weight of the discriminator's gradient penalty "
                        f"(default {d.gradient_penalty:g}: none, the paper's)")
    p.add_argument("--demonstrations", type=Path, default=None, metavar="NPZ",
                   help="expert demonstrations (default: the bundled ones for the task)")
    p.add_argument("--session", default=None, metavar="NAME", help="session name (new: created; existing: resumed)")
    p.add_argument("--sessions-dir", type=Path, default=Path("sessions"), metavar="DIR",
                   help="folder of sessions (default ./sessions)")


#: The settings that :func:`config_from_args` takes from flags without a value.
_FLAGS = {"discovery_mode": "--flat", "normalize_reward": "--normalize-reward", "explanation_gate": "--explanation-gate",
          "order_gate": "--order-gate"}


def config_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The training settings given on the command line (only those given)."""
    out: dict[str, Any] = {}
    for name in ("env", "method", "steps", "seed", "algo", "n_envs", "beta", "beta_final", "refit_every", "discovery_seconds",
                 "refit_seconds", "discovery_iterations", "refit_iterations", "explanation_statistics",
                 "bonus_statistics", "reward_inputs", "swap_margin", "gradient_penalty"):
        v = getattr(args, name, None)
        if v is not None:
            out[name] = v
    if getattr(args, "beta_decay", None) is not None:
        out["beta_decay"] = tuple(args.beta_decay)
    if getattr(args, "flat", False):
        out["discovery_mode"] = "flat"
    if getattr(args, "normalize_reward", False):
        out["normalize_reward"] = True
    if getattr(args, "explanation_gate", False):
        out["explanation_gate"] = True
    if getattr(args, "order_gate", False):
        out["order_gate"] = True
    if getattr(args, "demonstrations", None) is not None:
        out["demonstrations"] = str(args.demonstrations)
    return out


def open_or_create_session(args: argparse.Namespace, prefix: str,
                           defaults: dict[str, Any] | None = None) -> tuple[Any, bool]:
    """The session ``args.session``: opened if it exists (options that would change its
    config are refused), else created from the options over ``defaults`` over
    :class:`~iil_studio.training.loop.TrainConfig`'s. Returns (session, resumed)."""
    from iil_studio.training.loop import TrainConfig, TrainingError
    from iil_studio.training.session import Session

    given = config_from_args(args)
    # An empty name is a mistake, not a request for a new session.
    name = args.session if args.session is not None else f"{prefix}-{datetime.now(UTC).strftime('%Y%m%d-%H%M%S')}"
    if Session.exists(name, args.sessions_dir):
        session = Session.open(name, args.sessions_dir)
        # A setting added since the session was made reads as it does on resume.
        stored = TrainConfig.from_dict(session.config).to_dict()
        clash = {k: v for k, v in given.items() if k != "steps" and stored.get(k) != v}
        if clash:
            k = sorted(clash)[0]
            # Settings given by a bare flag (``--flat`` sets discovery_mode) are named by it.
            option = _FLAGS.get(k) or f"--{k.replace('_', '-')} {clash[k]!r}"
            raise TrainingError(f"session {name} was created with {k}={stored.get(k)!r}; "
                                f"{option} would change it (leave it out to resume)")
        return session, True
    config = TrainConfig.from_dict({**TrainConfig().to_dict(), **(defaults or {}), **given})
    if config.uses_expert:
        # Checked before the folder exists: a session made from a file that cannot be used
        # would fail again at every resume.
        config.expert_demonstrations()
    return Session.create(name, config.to_dict(), args.sessions_dir), False


def open_or_create(args: argparse.Namespace, prefix: str) -> tuple[Any, Any]:
    """The session of ``args.session`` and its loop: resumed if it exists, else created."""
    from iil_studio.training.loop import TrainingLoop

    session, _ = open_or_create_session(args, prefix)
    return session, TrainingLoop.resume(session, getattr(args, "steps", None))


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``iil-studio train``."""
    add_train_options(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Train (or resume) a session until its step budget is spent or Ctrl-C."""
    import torch
    from rich.console import Console
    from rich.markup import escape
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from iil_studio.training.loop import Finished, Metrics, NewRewardVersion, StageChanged, Stop

    torch.set_num_threads(1)
    session, loop = open_or_create(args, "train")
    console = Console(stderr=True, soft_wrap=True)  # paths stay whole on one line, for copying
    console.print(f"session [bold]{escape(str(session.folder))}[/] · {loop.config.env} · {loop.method.label} · "
                  f"{loop.config.steps} steps")
    bar = Progress(TextColumn("{task.fields[stage]:<12}"), BarColumn(), MofNCompleteColumn(),
                   TextColumn("{task.fields[info]}"), TimeElapsedColumn(), console=console, disable=args.quiet)
    task = bar.add_task("train", total=loop.config.steps, completed=loop.step, stage="starting", info="")

    def on_event(event: Any) -> None:
        if isinstance(event, StageChanged):
            bar.update(task, stage=event.stage, info=event.message[:60])
        elif isinstance(event, Metrics):
            v = event.values
            ret = v.get("task_return")
            info = f"v{v['reward_version']} return {ret:.1f}" if ret is not None else f"v{v['reward_version']}"
            bar.update(task, completed=event.step, info=info)
        elif isinstance(event, NewRewardVersion):
            r = event.fit.get("R")
            console.print(f"reward v{event.version} ({event.source}{f', R {r:.4f}' if r is not None else ''}): "
                          f"{escape(event.infix)}")
        elif isinstance(event, Finished):
            bar.update(task, completed=event.step)

    loop.subscribe(on_event)
    # Ctrl-C asks the loop to stop at the next step, which writes a checkpoint.
    stopping = threading.Event()

    def interrupt(signum: int, frame: Any) -> None:
        if stopping.is_set():
            raise KeyboardInterrupt
        stopping.set()
        console.print("stopping after this step (Ctrl-C again to abort without a checkpoint)")
        loop.send(Stop())

    previous = signal.signal(signal.SIGINT, interrupt)
    try:
        with bar:
            reason = loop.run()
    finally:
        signal.signal(signal.SIGINT, previous)
    rows = session.metrics()
    ret = rows[-1].get("task_return") if rows else None
    console.print(f"{reason} at step {loop.step}; reward version {loop.version}; last task return "
                  f"{'none yet' if ret is None else f'{ret:.1f}'}; session {escape(str(session.folder))}")
    return 0
