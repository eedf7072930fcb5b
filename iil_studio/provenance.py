"""What code a run ran on, stored with what it made (sessions, demonstrations).

Runs of one seed are not reproduced across code versions and machines, so a result is
only as traceable as the record of the code behind it.
"""

from __future__ import annotations

import functools
import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

import iil_studio

__all__ = ["code_provenance"]

#: The distributions whose versions decide what a run learns.
_RECORDED_DISTRIBUTIONS = ("torch", "stable-baselines3", "sb3-contrib", "gymnasium", "mujoco", "numpy", "numba")


def _git_commit(root: Path) -> dict[str, Any]:
    """``commit`` and ``modified`` (tracked files differ from it) of the git checkout whose
    top level is ``root``; both ``None`` when ``root`` is not one (an installed wheel, a
    package folder inside someone else's repository) or git cannot be run."""
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "--show-toplevel", "HEAD"],
                             capture_output=True, text=True, timeout=10, check=True).stdout.splitlines()
        if len(out) != 2 or Path(out[0]).resolve() != root.resolve():
            return {"commit": None, "modified": None}
        status = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=10, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "modified": None}
    return {"commit": out[1], "modified": bool(status.strip())}


@functools.lru_cache(maxsize=1)
def _provenance() -> tuple[tuple[str, Any], ...]:
    info: dict[str, Any] = {"iil_studio": iil_studio.__version__, "python": platform.python_version()}
    for dist in _RECORDED_DISTRIBUTIONS:
        try:
            info[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            info[dist] = None
    info.update(_git_commit(Path(iil_studio.__file__).resolve().parent.parent))
    return tuple(info.items())


def code_provenance() -> dict[str, Any]:
    """The code this process runs: iIL Studio's version, the git ``commit`` of its checkout
    and whether tracked files were ``modified`` from it (both ``None`` outside a checkout of
    its own), Python's version and those of the libraries that decide what a run learns.

    Read once per process, at the first call: the code a process runs is the code it
    imported, whatever happens to the checkout afterwards. Two runs of one seed differ
    across these (a run is not reproduced from its seed alone), so every session stores
    them (a resume on other code says so in its ``resume`` event), and so do demonstrations.
    """
    return dict(_provenance())
