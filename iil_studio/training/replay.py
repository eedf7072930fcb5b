"""``iil-studio replay SESSION``: open a session's Rerun recording in the Rerun viewer.

The recording's parts (one per process that ran the session, all under one recording id)
are handed to the ``rerun`` viewer that ships with rerun-sdk, which merges them. On a
machine without a display, ``--web`` serves the web viewer instead, and ``--check`` only
reads each part back (``rerun rrd stats``), prints what it holds, and fails on a part it
cannot decode or one that ends before its footer (``rerun rrd verify``: its process was
killed, or the file was cut), other than the part a running training is writing.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from iil_studio.training.session import Session

__all__ = ["add_arguments", "rerun_executable", "run"]

_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def rerun_executable() -> str:
    """The ``rerun`` command of this environment (beside the Python running us, else on PATH)."""
    beside = Path(sys.executable).with_name("rerun")
    found = str(beside) if beside.exists() else shutil.which("rerun")
    if not found:
        from iil_studio.training.session import SessionError

        raise SessionError("the rerun viewer is not installed (it comes with rerun-sdk)")
    return found


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``iil-studio replay``."""
    p.add_argument("session", metavar="SESSION", help="session name (under --sessions-dir) or folder")
    p.add_argument("--sessions-dir", type=Path, default=Path("sessions"), metavar="DIR",
                   help="folder of sessions (default ./sessions)")
    p.add_argument("--web", action="store_true", help="serve the web viewer instead of opening a window")
    p.add_argument("--check", action="store_true", help="only read the recording back and print its statistics")


def run(args: argparse.Namespace) -> int:
    """Open (or check) the recording."""
    from iil_studio.training.session import Session, SessionError

    session = Session.open(args.session, args.sessions_dir)
    parts = session.recording_parts()
    if not parts:
        raise SessionError(f"session {session.name} has no recording yet")
    exe = rerun_executable()
    if args.check:
        return _check(session, parts, exe)
    command = [exe, *(["--serve-web"] if args.web else []), *map(str, parts)]
    print(" ".join(command), flush=True)
    return subprocess.call(command)


def _check(session: Session, parts: list[Path], exe: str) -> int:
    """``--check``: read every part back; fail on damage, print what each holds."""
    from iil_studio.training.session import SessionError

    writer = session.writer()
    # Parts whose process is known to have been killed (noted when the session was next
    # opened for writing): cut short, or even empty, as expected, and no sign of damage.
    killed = {e.get("recording_part") for e in session.events() if e.get("kind") == "interrupted"}
    incomplete = []
    for part in parts:
        out = subprocess.run([exe, "rrd", "stats", str(part)], capture_output=True, text=True)
        # ``rrd stats`` exits 0 on a file it cannot decode: it logs ERROR and counts nothing.
        errors = [line for line in out.stderr.splitlines() if "ERROR" in line]
        chunks = re.search(r"^num_chunks = ([\d\s]+)$", out.stdout, re.MULTILINE)
        n = int(re.sub(r"\s", "", chunks.group(1))) if chunks else 0
        if n == 0 and not errors and part.name in killed:
            print(f"{part}: empty: its process was killed before it wrote anything, as the session's events record")
            continue
        if out.returncode != 0 or errors or n == 0:
            why = (errors or out.stderr.strip().splitlines() or ["it holds no data"])[-1]
            raise SessionError(f"{part}: rerun cannot read it: {_ANSI.sub('', why).strip()[:300]}")
        status = f"{part}: readable, {n:,} chunks, {part.stat().st_size:,} bytes"
        if writer is not None and part == parts[-1]:
            print(f"{status}; being written by the training process {writer}, so not yet complete")
            continue
        # A part is closed by a footer when its process ends; ``rrd verify`` finds a part
        # without one (a process killed, a file cut), which ``rrd stats`` reads to the cut.
        verify = subprocess.run([exe, "rrd", "verify", str(part)], capture_output=True, text=True)
        if verify.returncode == 0:
            print(status)
            continue
        lines = _ANSI.sub("", verify.stdout + verify.stderr).strip().splitlines()
        why = next((line for line in lines if str(part) in line), lines[0] if lines else "")
        why = why.replace(f'"{part}": ', "").strip()[:300]
        if part.name in killed:
            print(f"{status}; ends before its footer ({why}): its process was killed, as the session's events "
                  "record; the viewer shows what it holds")
        else:
            incomplete.append(part.name)
            print(f"{status}; INCOMPLETE: {why} (the process writing it was killed, or the file was cut: the "
                  "viewer shows what it holds)")
    print(f"recording id {session.recording_id}, {len(parts)} part(s)")
    if incomplete:
        raise SessionError(f"session {session.name}: {len(incomplete)} recording part(s) end before their footer "
                           f"without a record of why: {', '.join(incomplete)}")
    return 0
