"""The ``iil-studio`` command.

Each subcommand lives in the module of its concept and registers itself here through a
``(name, help, add_arguments, run)`` entry, so that ``--help`` lists them with one line
each and heavy imports (torch, mujoco) happen only for the subcommand that needs them.
Every user error — a malformed expression, a bad file, bad data — is printed as one line
and exits with code 2, as argparse does for unknown flags; tracebacks are for bugs.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
from collections.abc import Sequence
from decimal import Decimal, InvalidOperation
from pathlib import Path

from iil_studio import __version__

#: name → (module, one-line help). The module provides ``add_arguments(parser)`` and ``run(args) -> int``.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "show": ("iil_studio.symbolic.show", "parse a reward expression or file and print it as infix, prefix, LaTeX and a node list"),
    "discover": ("iil_studio.discovery.command", "find a symbolic reward tree that fits (obs, act, cost) data"),
    "score": ("iil_studio.discovery.score", "print R, RMSE and disagreement of a reward tree on a dataset"),
    "expert": ("iil_studio.demonstrations.command", "train a PPO teacher on a task and record expert demonstrations"),
    "train": ("iil_studio.training.command", "run the imitation loop (Algorithm 2) headless in a session folder"),
    "bench": ("iil_studio.training.bench", "run methods x tasks x seeds and write a Table-2-like table, curves and JSON"),
    "replay": ("iil_studio.training.replay", "open a session's Rerun recording in the Rerun viewer"),
    "serve": ("iil_studio.studio.command", "open the Studio: live training, the reward tree, rollouts and the editor"),
}


#: Largest count an option takes (steps, epochs, ...): far beyond any run, small enough to
#: stay exact in JSON and float64.
MAX_COUNT = 10**12


def positive_int(text: str) -> int:
    """argparse type: a whole number from 1 to :data:`MAX_COUNT`, also written as ``1e6``."""
    return _count(text, 1)


def count_int(text: str) -> int:
    """argparse type: a whole number from 0 to :data:`MAX_COUNT`, also written as ``1e6``."""
    return _count(text, 0)


def _count(text: str, least: int) -> int:
    try:
        # Decimal reads ``1e6`` exactly (a float would round ``1e99`` and overflow on ``1e400``).
        number = Decimal(text.strip())
    except InvalidOperation:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if not number.is_finite() or number != number.to_integral_value():
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number")
    if number < least or number > MAX_COUNT:
        raise argparse.ArgumentTypeError(f"must be from {least} to {MAX_COUNT:.0e}, got {text}")
    return int(number)


#: Seeds are what numpy's and torch's generators take: 0 to 2**32 - 1.
MAX_SEED = 2**32 - 1


def seed_int(text: str) -> int:
    """argparse type: a seed, a whole number from 0 to :data:`MAX_SEED`."""
    try:
        number = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if not 0 <= number <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"a seed is from 0 to {MAX_SEED}, got {text}")
    return number


def positive_seconds(text: str) -> float:
    """argparse type: a finite number of seconds above 0."""
    try:
        number = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(number) and number > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number above 0, got {text}")
    return number


class UserError(Exception):
    """An error caused by the user's input; printed without a traceback, exit code 2."""


def check_output(path: Path, option: str, *, folder: bool = False) -> None:
    """Refuse, before a long job starts, an output path that the job could not write when
    it ends (its search or training would be lost): ``path`` must be a folder (``folder``)
    or a file that is not a folder, and the nearest part of it that exists must be a
    folder this process can write into. Nothing is created.

    :raises UserError: naming ``option`` and the part of the path that is in the way.
    """
    if path.exists():
        if folder != path.is_dir():
            raise UserError(f"{option} {path} is {'a file' if folder else 'a folder'}, expected "
                            f"{'a folder' if folder else 'a file'}")
        target = path if folder else path.parent
    else:
        target = path.parent
    while not target.exists() and target != target.parent:
        target = target.parent
    if not target.is_dir():
        raise UserError(f"{option} {path} cannot be written: {target} is a file, not a folder")
    if not os.access(target, os.W_OK | os.X_OK):
        raise UserError(f"{option} {path} cannot be written: no permission to write in {target}")


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with one subparser per available subcommand."""
    parser = argparse.ArgumentParser(
        prog="iil-studio",
        description="iIL Studio: interpretable imitation learning with symbolic rewards.",
    )
    parser.add_argument("--version", action="version", version=f"iil-studio {__version__}")
    subs = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands")
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        sub = subs.add_parser(name, help=help_text, description=help_text)
        sub.set_defaults(_module=module_name)
        importlib.import_module(module_name).add_arguments(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``iil-studio`` console script; returns the exit code."""
    from iil_studio.symbolic.errors import RewardError

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    module = importlib.import_module(args._module)
    try:
        return int(module.run(args) or 0)
    except (UserError, RewardError, OSError) as exc:
        print(f"iil-studio {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"iil-studio {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    # ``python -m iil_studio.cli`` runs this file as ``__main__``; the subcommands import
    # ``iil_studio.cli`` (for UserError), a second copy whose classes this one would not catch.
    from iil_studio.cli import main as _main

    sys.exit(_main())
