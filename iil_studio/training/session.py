"""Session folders: everything one training run (and the people working on it) leaves on disk.

A session is a folder ``sessions/NAME/``::

    session.json            what ran: the training config, when, the code it ran on
                            (:func:`~iil_studio.provenance.code_provenance`), the Rerun recording id
    rewards/v0001.reward.json   every reward version (reward files, with provenance metadata)
    metrics.jsonl           one JSON object per epoch (step, returns, R, RMSE, ...)
    metrics-discarded.jsonl rows of epochs that a crash lost before they reached a checkpoint
                            (set aside on resume, since training repeats those steps)
    events.jsonl            stages, commands and edits, one JSON object a line
    rollouts/step-…npz      rollout snapshots (poses and tree inputs, :mod:`iil_studio.rollouts`)
    cost_dataset.npz        the latest cost dataset D = {(s, a, c)}: derived data, which each
                            refit makes again from the policy buffer and the discriminator
                            and replaces (a damaged copy is replaced at the next refit)
    checkpoints/latest/     the newest resumable checkpoint (agent, normaliser, discriminator,
                            policy buffer, loop state)
    recording/part-NNN.rrd  the Rerun recording, one part per process that ran the session;
                            all parts share one recording id, so the viewer merges them

Files are only ever added, or replaced atomically (the checkpoint folder is written beside
the old one and swapped in), so a crash or Ctrl-C at any moment leaves the last complete
state readable: a crash inside the swap is recovered from the previous checkpoint
(:meth:`Session.recover_checkpoint`), and a line torn by a killed process is left on a line
of its own, which readers skip. One process writes a session at a time: training holds an
exclusive lock on ``.lock`` (:meth:`Session.acquire`), so a second ``train`` or ``serve``
of the same session is refused before it writes anything. Opening a folder that is not a
session, or one written by a newer iIL Studio, is refused with a message naming the file.
``session.json``'s ``status`` is ``created``, ``running``, ``done``, ``stopped``, ``failed``
(with ``error``) or ``interrupted``: a process died without a word while training it, which
the next process to take the lock notes (the Studio does so as soon as its training
process dies).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import re
import shutil
import uuid
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from iil_studio.provenance import code_provenance
from iil_studio.symbolic.edits import utc_now
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.files import RewardFile, atomic_write, load_reward, read_npz, save_reward
from iil_studio.symbolic.tree import InputSpace, Reward

__all__ = ["DEFAULT_ROOT", "SESSION_FORMAT", "RewardVersion", "Session", "SessionError"]

#: ``"format"`` of ``session.json``.
SESSION_FORMAT = "iil-studio/session"
_SCHEMA_VERSION = 1
#: Where sessions live unless told otherwise (relative to the working directory).
DEFAULT_ROOT = Path("sessions")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
_VERSION_FILE = re.compile(r"^v(\d{4,})\.reward\.json$")


class SessionError(RewardError):
    """A session folder that cannot be created, opened or written."""


@dataclass(frozen=True)
class RewardVersion:
    """One stored reward version.

    :param version: its number (from 1).
    :param reward: the reward.
    :param source: what made it: ``"discovery"``, ``"refit"``, ``"genetic_programming"``,
        ``"edit"``, ``"undo"``, ``"redo"`` or ``"file"``.
    :param metadata: everything else stored with it (author, created_at, step, metrics,
        parent, edit records, note).
    :param path: the reward file.
    """

    version: int
    reward: Reward
    source: str
    metadata: dict[str, Any]
    path: Path


def _read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SessionError(f"{what} {path}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SessionError(f"{what} {path}: unreadable ({exc})") from None


class Session:
    """A session folder. Make one with :meth:`create`, open one with :meth:`open`.

    :param folder: the session's folder.
    :param data: the contents of ``session.json``.
    """

    def __init__(self, folder: Path, data: dict[str, Any]) -> None:
        self.folder = folder
        self.data = data
        self._lock_fd: int | None = None
        self._tails_checked: set[str] = set()

    # -- one writer at a time --------------------------------------------------------------

    def acquire(self) -> None:
        """Take the session's writer lock (an exclusive ``flock`` on ``.lock``, released by
        :meth:`release` or when the process ends, however it ends), so that two trainings
        cannot write one session; holding it already is fine.

        :raises SessionError: another process holds it.
        """
        if self._lock_fd is not None:
            return
        path = self.folder / ".lock"
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise SessionError(f"session {self.folder}: cannot open its lock file ({exc})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise SessionError(f"session {self.name} is in use by another process (pid {holder}); "
                               "stop it first, or choose another session") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._lock_fd = fd
        try:
            self._note_interrupted()
        except BaseException:
            self.release()
            raise

    def _note_interrupted(self) -> None:
        # Under the lock the file on disk is the truth: the last writer may have changed it
        # since this object read it, and writing the old copy back would undo that.
        data = _read_json(self.folder / "session.json", "session file")
        if isinstance(data, dict) and isinstance(data.get("config"), dict):
            self.data = data
        # A writer holds the lock for its whole life, so a session still "running" when the
        # lock is free was left by a process that died without a word (SIGKILL, out of memory).
        if self.data.get("status") == "running":
            step = self.data.get("step", 0)
            parts = self.recording_parts()
            self.update(status="interrupted")
            # The newest part is the one it was writing (each run starts one), cut short.
            self.append_event("interrupted", step=step, recording_part=parts[-1].name if parts else None,
                              message="the process that was training this session ended without recording "
                              "why (killed?); it resumes from its last checkpoint")

    def writer(self) -> int | None:
        """The pid of the process that holds the writer lock now, ``None`` if none does (a
        probe: it takes nothing and writes nothing)."""
        if self._lock_fd is not None:
            return os.getpid()
        try:
            fd = os.open(self.folder / ".lock", os.O_RDONLY)
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise SessionError(f"session {self.folder}: cannot open its lock file ({exc})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            text = os.pread(fd, 32, 0).decode(errors="replace").strip()
            return int(text) if text.isdigit() else -1
        finally:
            os.close(fd)  # closing drops the probe's shared lock, if it got one
        return None

    def release(self) -> None:
        """Give the writer lock back (nothing if not held)."""
        if self._lock_fd is not None:
            fd, self._lock_fd = self._lock_fd, None
            with contextlib.suppress(OSError):
                fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # at interpreter exit the modules may be gone
            self.release()

    # -- creating and opening --------------------------------------------------------------

    @staticmethod
    def check_name(name: str) -> str:
        """Return ``name`` if it is a valid session name (letters, digits, ``.``, ``_``,
        ``-``; at most 64; no path separators), else raise :class:`SessionError`."""
        if not isinstance(name, str) or not _NAME.fullmatch(name):
            raise SessionError(
                f"session name {name!r} is not allowed: use up to 64 letters, digits, '.', '_' or '-', "
                "starting with a letter or digit"
            )
        return name

    @classmethod
    def create(cls, name: str, config: Mapping[str, Any], root: str | Path = DEFAULT_ROOT) -> Session:
        """Create ``root/name`` for a new run of ``config``; an existing folder is refused.

        :param name: the session name.
        :param config: the JSON-able training configuration.
        :param root: the folder that holds sessions.
        """
        folder = Path(root) / cls.check_name(name)
        if (folder / "session.json").is_file():
            raise SessionError(f"session {folder} already exists; resume it or choose another name")
        if folder.exists():
            raise SessionError(f"{folder} exists and is not a session (no session.json); choose another name")
        data = {
            "format": SESSION_FORMAT, "schema_version": _SCHEMA_VERSION, "name": name,
            "created_at": utc_now(), "recording_id": str(uuid.uuid4()), "config": dict(config),
            "software": code_provenance(), "status": "created", "step": 0,
        }
        try:
            for sub in ("rewards", "rollouts", "checkpoints", "recording"):
                (folder / sub).mkdir(parents=True, exist_ok=False)
        except OSError as exc:
            raise SessionError(f"session {folder}: cannot be created ({exc})") from None
        session = cls(folder, data)
        session._write()
        return session

    @classmethod
    def open(cls, name_or_folder: str | Path, root: str | Path = DEFAULT_ROOT) -> Session:
        """Open an existing session by name (``root/name``) or by folder path (a path of
        more than one part: ``sessions/x``, ``/abs/x``). A bare name is always looked up
        under ``root``, never in the working directory, so that a folder of the same name
        there cannot be trained into by mistake."""
        candidate = Path(name_or_folder)
        folder = candidate if len(candidate.parts) > 1 else Path(root) / cls.check_name(str(candidate))
        if not folder.is_dir():
            raise SessionError(f"no session at {folder}")
        data = _read_json(folder / "session.json", "session file")
        if not isinstance(data, dict) or data.get("format") != SESSION_FORMAT:
            raise SessionError(f"{folder}: session.json is not an iIL Studio session file")
        version = data.get("schema_version")
        if not isinstance(version, int) or version > _SCHEMA_VERSION:
            raise SessionError(f"{folder}: session schema version {version!r} is newer than this iIL Studio reads")
        for key, kind in (("config", dict), ("recording_id", str), ("name", str)):
            if not isinstance(data.get(key), kind):
                raise SessionError(f"{folder}: session.json lacks a valid {key!r}")
        return cls(folder, data)

    @classmethod
    def exists(cls, name: str, root: str | Path = DEFAULT_ROOT) -> bool:
        """A session called ``name`` exists under ``root``."""
        return (Path(root) / cls.check_name(name) / "session.json").is_file()

    def _write(self) -> None:
        text = json.dumps(self.data, indent=2, allow_nan=False) + "\n"
        try:
            atomic_write(self.folder / "session.json", text.encode())
        except OSError as exc:
            raise SessionError(f"session {self.folder}: cannot write session.json ({exc})") from None

    # -- state -----------------------------------------------------------------------------

    @property
    def name(self) -> str:
        """The session's name: its folder's (a copied or renamed session is named as it is now)."""
        return self.folder.name

    @property
    def config(self) -> dict[str, Any]:
        """The training configuration it was created with (updated by :meth:`update`)."""
        return dict(self.data["config"])

    @property
    def recording_id(self) -> str:
        """The Rerun recording id all parts of the recording share."""
        return str(self.data["recording_id"])

    def update(self, **fields: Any) -> None:
        """Set top-level fields of ``session.json`` (``status``, ``step``, ``config``) and write it."""
        self.data.update(fields)
        self.data["updated_at"] = utc_now()
        self._write()

    # -- reward versions -------------------------------------------------------------------

    def _reward_path(self, version: int) -> Path:
        return self.folder / "rewards" / f"v{version:04d}.reward.json"

    def save_reward_version(self, version: int, reward: Reward, inputs: InputSpace, source: str,
                            **metadata: Any) -> Path:
        """Store reward ``version`` (refusing to overwrite an existing one).

        :param version: its number.
        :param reward: the reward.
        :param inputs: the input names.
        :param source: what made it (see :class:`RewardVersion`).
        :param metadata: JSON-able provenance (author, step, metrics, parent, edits, note).
        """
        path = self._reward_path(version)
        if path.exists():
            raise SessionError(f"reward version {version} of session {self.name} already exists")
        meta = {"version": version, "source": source, "created_at": utc_now(), **metadata}
        save_reward(path, reward, inputs, meta)
        return path

    def reward_versions(self) -> list[RewardVersion]:
        """Every stored version, oldest first (each file read strictly)."""
        out = []
        for path in sorted((self.folder / "rewards").glob("v*.reward.json")):
            rf: RewardFile = load_reward(path)
            meta = dict(rf.metadata)
            number = _VERSION_FILE.match(path.name)
            if number is None or meta.get("version") != int(number.group(1)):
                raise SessionError(f"{path}: the file name and its metadata disagree on the version number "
                                   f"({meta.get('version')!r}); the session's reward versions cannot be trusted")
            out.append(RewardVersion(int(meta["version"]), rf.reward, str(meta.get("source", "")), meta, path))
        return out

    def latest_reward(self) -> RewardVersion | None:
        """The newest stored version, or ``None`` before the first."""
        versions = self.reward_versions()
        return versions[-1] if versions else None

    # -- logs ------------------------------------------------------------------------------

    def _append(self, name: str, record: Mapping[str, Any]) -> None:
        line = json.dumps(record, allow_nan=False, default=float) + "\n"
        try:
            with open(self.folder / name, "a+b") as f:
                if name not in self._tails_checked:
                    # A process killed mid-write leaves a torn last line: the new line must not
                    # be glued to it (both would be lost), so it starts on a line of its own.
                    self._tails_checked.add(name)
                    end = f.seek(0, os.SEEK_END)
                    if end and os.pread(f.fileno(), 1, end - 1) != b"\n":
                        line = "\n" + line
                f.write(line.encode("utf-8"))
        except OSError as exc:
            raise SessionError(f"session {self.name}: cannot append to {name} ({exc})") from None

    def append_metrics(self, record: Mapping[str, Any]) -> None:
        """Append one epoch's figures to ``metrics.jsonl`` (non-finite values become null)."""
        self._append("metrics.jsonl", _finite(record))

    def append_event(self, kind: str, **fields: Any) -> None:
        """Append an event (a stage, a command, an edit) with a timestamp to ``events.jsonl``."""
        self._append("events.jsonl", _finite({"time": utc_now(), "kind": kind, **fields}))

    def _read_lines(self, name: str) -> Iterator[dict[str, Any]]:
        path = self.folder / name
        if not path.exists():
            return
        with open(path, encoding="utf-8", errors="replace") as f:
            for line in f:
                # A process killed mid-write leaves a torn line (kept on a line of its own by
                # ``_append``); it holds no complete record.
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if isinstance(row, dict):
                    yield row

    def metrics(self) -> list[dict[str, Any]]:
        """Every row of ``metrics.jsonl``."""
        return list(self._read_lines("metrics.jsonl"))

    def check_metrics(self) -> None:
        """Raise :class:`SessionError` naming the first row of ``metrics.jsonl`` whose
        ``step`` is not a whole number (every reader orders rows by it)."""
        for i, row in enumerate(self.metrics(), 1):
            step = row.get("step")
            if isinstance(step, bool) or not isinstance(step, int):
                raise SessionError(f"{self.folder / 'metrics.jsonl'}: row {i} has no whole-number step ({step!r})")

    def discard_metrics_after(self, step: int) -> int:
        """Set aside the metrics rows past ``step``, the step of the checkpoint a resume starts from.

        A run killed between two checkpoints has logged epochs that its resume trains again;
        keeping both would put two figures at the same steps of every curve. The rows move to
        ``metrics-discarded.jsonl`` (appended, so nothing stored is lost) and ``metrics.jsonl``
        is replaced atomically by the rows up to ``step``.

        :return: how many rows were set aside.
        """
        self.check_metrics()
        rows = self.metrics()
        late = [r for r in rows if int(r.get("step", 0)) > step]
        if not late:
            return 0
        for r in late:
            self._append("metrics-discarded.jsonl", r)
        kept = "".join(json.dumps(r, allow_nan=False, default=float) + "\n" for r in rows if int(r.get("step", 0)) <= step)
        try:
            atomic_write(self.folder / "metrics.jsonl", kept.encode("utf-8"))
        except OSError as exc:
            raise SessionError(f"session {self.name}: cannot rewrite metrics.jsonl ({exc})") from None
        return len(late)

    def events(self) -> list[dict[str, Any]]:
        """Every row of ``events.jsonl``."""
        return list(self._read_lines("events.jsonl"))

    # -- the cost dataset ---------------------------------------------------------------------

    @property
    def dataset_path(self) -> Path:
        """Where the latest cost dataset D = {(s, a, c)} is kept (an ``.npz`` with ``X``, ``y``)."""
        return self.folder / "cost_dataset.npz"

    def save_cost_dataset(self, X: np.ndarray, cost: np.ndarray, version: int) -> Path:
        """Replace the stored cost dataset (atomically); ``version`` is the reward version
        that was fitted to it. ``iil-studio discover``/``score`` read the file as it is."""
        tmp = self.dataset_path.with_name("cost_dataset.tmp.npz")
        np.savez(tmp, X=np.asarray(X, dtype=np.float64), y=np.asarray(cost, dtype=np.float64),
                 version=np.array(version))
        tmp.replace(self.dataset_path)
        return self.dataset_path

    def load_cost_dataset(self) -> tuple[np.ndarray, np.ndarray, int] | None:
        """``(X, cost, version)`` of the stored cost dataset, or ``None`` before the first."""
        if not self.dataset_path.exists():
            return None
        z = read_npz(self.dataset_path, SessionError, f"cost dataset {self.dataset_path}")
        try:
            return z["X"], z["y"], int(z["version"])
        except (KeyError, TypeError, ValueError) as exc:
            raise SessionError(f"{self.dataset_path}: unreadable cost dataset ({exc})") from None

    # -- rollouts, checkpoints, recording ----------------------------------------------------

    @property
    def rollout_folder(self) -> Path:
        """Where rollout snapshots are kept."""
        return self.folder / "rollouts"

    def rollout_paths(self) -> list[Path]:
        """Stored rollout snapshots, oldest first."""
        return sorted(self.rollout_folder.glob("step-*.npz"))

    @property
    def checkpoint(self) -> Path:
        """The folder of the newest complete checkpoint (it may not exist yet)."""
        return self.folder / "checkpoints" / "latest"

    def has_checkpoint(self) -> bool:
        """A complete checkpoint exists."""
        return (self.checkpoint / "state.json").is_file()

    def recover_checkpoint(self) -> bool:
        """After a crash inside :meth:`commit_checkpoint` (the latest checkpoint moved aside,
        the new one not yet in its place), put the previous complete checkpoint back.

        :return: whether a checkpoint was recovered.
        """
        previous = self.folder / "checkpoints" / ".previous"
        if self.has_checkpoint() or not (previous / "state.json").is_file():
            return False
        if self.checkpoint.exists():
            self.checkpoint.rename(self.folder / "checkpoints" / f".incomplete-{utc_now().replace(':', '')}")
        previous.rename(self.checkpoint)
        return True

    def new_checkpoint_folder(self) -> Path:
        """An empty folder to write a checkpoint into, then :meth:`commit_checkpoint`."""
        tmp = self.folder / "checkpoints" / ".incoming"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        return tmp

    def commit_checkpoint(self, tmp: Path) -> Path:
        """Make the folder from :meth:`new_checkpoint_folder` the latest checkpoint."""
        old = self.folder / "checkpoints" / ".previous"
        shutil.rmtree(old, ignore_errors=True)
        if self.checkpoint.exists():
            self.checkpoint.rename(old)
        tmp.rename(self.checkpoint)
        shutil.rmtree(old, ignore_errors=True)
        return self.checkpoint

    def recording_parts(self) -> list[Path]:
        """The parts of the Rerun recording, oldest first."""
        return sorted((self.folder / "recording").glob("part-*.rrd"))

    def new_recording_part(self) -> Path:
        """The path of the next part of the recording."""
        parts = self.recording_parts()
        n = int(parts[-1].stem.split("-")[1]) + 1 if parts else 1
        return self.folder / "recording" / f"part-{n:03d}.rrd"


def _finite(record: Mapping[str, Any]) -> dict[str, Any]:
    """``record`` with non-finite floats as ``None``, so the line stays valid JSON."""
    out: dict[str, Any] = {}
    for k, v in record.items():
        if isinstance(v, float) and not math.isfinite(v):
            out[k] = None
        elif isinstance(v, Mapping):
            out[k] = _finite(v)
        else:
            out[k] = v
    return out
