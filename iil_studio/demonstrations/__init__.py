"""Expert demonstrations: the paper's expert buffer D^expert of M transitions (section 4,
"Experimental settings": M = 10^4 transitions of a PPO teacher trained to near-optimal).

A demonstrations file is an ``.npz`` (compressed, float32) holding

``obs`` (M, n_obs), ``act`` (M, n_act), ``next_obs`` (M, n_obs)
    float32; ``next_obs[i]`` is the true successor of ``obs[i]``, also on the last step of
    an episode (never the observation after a reset).
``done`` (M,), ``terminated`` (M,)
    bool; ``done`` is terminated or truncated (the time limit); ``terminated`` alone says
    the episode ended in a terminal state, which matters when bootstrapping values.
``rewards`` (M,)
    float32, the dense task reward of the base environment.
``metadata``
    a JSON string (a 0-d unicode array, so ``np.load(..., allow_pickle=False)`` reads it):
    ``format``, ``format_version``, ``env_id`` (the dense base environment), ``task``
    (the id asked for), ``obs_names``, ``act_names``, ``teacher_mean_return``,
    ``teacher_std_return``, ``teacher_eval_episodes``, ``steps_trained``, ``seed``,
    ``date`` and more (see :func:`iil_studio.demonstrations.teacher.record_demonstrations`).

Teachers and recording live in :mod:`iil_studio.demonstrations.teacher` (it imports torch
and Stable-Baselines3); this module only reads, checks and writes files.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.files import read_npz, write_npz
from iil_studio.symbolic.tree import InputSpace
from iil_studio.tasks import TASKS, get_task

#: ``metadata["format"]`` of every demonstrations file.
FORMAT = "iil_studio.demonstrations"
#: ``metadata["format_version"]`` written by this version.
FORMAT_VERSION = 1

_FLOAT_ARRAYS = ("obs", "act", "next_obs", "rewards")
_BOOL_ARRAYS = ("done", "terminated")


class DemonstrationError(RewardError):
    """A demonstrations file or array set that cannot be used."""


@dataclass(frozen=True)
class Demonstrations:
    """M expert transitions (s, a, r, s', done) and what produced them.

    Arrays are checked and converted on construction (float32 and bool); a wrong shape,
    a non-finite value or a size that disagrees with the task's named inputs raises
    :class:`DemonstrationError`.

    :param obs: (M, n_obs) observations s.
    :param act: (M, n_act) actions a the expert took in s.
    :param next_obs: (M, n_obs) observations s' after a.
    :param done: (M,) whether the episode ended with this transition.
    :param terminated: (M,) whether it ended in a terminal state (not the time limit).
    :param rewards: (M,) dense task rewards.
    :param metadata: JSON-serialisable facts; ``metadata["env_id"]`` names the environment.
    :param source: where the data came from, for messages.
    """

    obs: np.ndarray
    act: np.ndarray
    next_obs: np.ndarray
    done: np.ndarray
    terminated: np.ndarray
    rewards: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)
    source: str = "<arrays>"

    def __post_init__(self) -> None:
        where = self.source
        arrays: dict[str, np.ndarray] = {}
        for name in _FLOAT_ARRAYS + _BOOL_ARRAYS:
            arr = np.asarray(getattr(self, name))
            if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_) or np.iscomplexobj(arr):
                raise DemonstrationError(f"{where}: {name} must hold real numbers, got dtype {arr.dtype}")
            arrays[name] = arr
        obs, act, nxt = arrays["obs"], arrays["act"], arrays["next_obs"]
        if obs.ndim != 2 or act.ndim != 2:
            raise DemonstrationError(f"{where}: obs and act must be 2-D (M, n), got {obs.shape} and {act.shape}")
        m = obs.shape[0]
        if m == 0 or obs.shape[1] == 0 or act.shape[1] == 0:
            raise DemonstrationError(f"{where}: no transitions (obs {obs.shape}, act {act.shape})")
        if nxt.shape != obs.shape:
            raise DemonstrationError(f"{where}: next_obs has shape {nxt.shape}, obs has {obs.shape}")
        for name in ("act", "done", "terminated", "rewards"):
            if arrays[name].shape[0:1] != (m,) or (name != "act" and arrays[name].ndim != 1):
                want = f"({m}, n_act)" if name == "act" else f"({m},)"
                raise DemonstrationError(f"{where}: {name} has shape {arrays[name].shape}, expected {want}")
        for name in _FLOAT_ARRAYS:
            # Checked after the cast: a float64 beyond float32's range would be stored as inf.
            with np.errstate(over="ignore"):
                arrays[name] = np.ascontiguousarray(arrays[name], dtype=np.float32)
            bad = ~np.isfinite(arrays[name])
            if bad.any():
                row = int(np.argwhere(bad)[0][0])
                raise DemonstrationError(f"{where}: {name} holds {int(bad.sum())} NaN, inf or beyond-float32 value(s) "
                                         f"(first in row {row})")
        for name in _BOOL_ARRAYS:
            if not np.isin(arrays[name], (0, 1)).all():
                raise DemonstrationError(f"{where}: {name} must hold only 0/1 or booleans")
        if (arrays["terminated"].astype(bool) & ~arrays["done"].astype(bool)).any():
            raise DemonstrationError(f"{where}: a transition is terminated but not done")
        meta = self.metadata
        if not isinstance(meta, dict) or not isinstance(meta.get("env_id"), str):
            raise DemonstrationError(f"{where}: metadata must be a dict naming the environment in 'env_id'")
        self._check_names(obs.shape[1], act.shape[1])
        for name in _FLOAT_ARRAYS:
            object.__setattr__(self, name, arrays[name])
        for name in _BOOL_ARRAYS:
            object.__setattr__(self, name, arrays[name].astype(bool))

    def _check_names(self, n_obs: int, n_act: int) -> None:
        meta, where = self.metadata, self.source
        expected = {}
        if meta["env_id"] in TASKS:
            spec = TASKS[meta["env_id"]]
            expected = {"observation": (len(spec.obs_names), n_obs), "action": (len(spec.act_names), n_act)}
        for key, kind, n in (("obs_names", "observation", n_obs), ("act_names", "action", n_act)):
            if key in meta and (not isinstance(meta[key], list) or len(meta[key]) != n):
                raise DemonstrationError(f"{where}: metadata {key} must list {n} names, one per {kind} entry")
        for kind, (want, got) in expected.items():
            if want != got:
                raise DemonstrationError(f"{where}: {meta['env_id']} has {want} {kind} entries, the data has {got}")

    @property
    def n(self) -> int:
        """Number of transitions M."""
        return int(self.obs.shape[0])

    @property
    def env_id(self) -> str:
        """The Gymnasium id of the environment the transitions come from."""
        return str(self.metadata["env_id"])

    @property
    def inputs(self) -> InputSpace:
        """Names of the (obs, act) columns: the metadata's, else the task's, else ``s0 …``."""
        meta = self.metadata
        if "obs_names" in meta and "act_names" in meta:
            try:
                return InputSpace(tuple(meta["obs_names"]) + tuple(meta["act_names"]))
            except RewardError as exc:
                raise DemonstrationError(f"{self.source}: metadata input names: {exc}") from None
        if self.env_id in TASKS:
            return TASKS[self.env_id].inputs
        return InputSpace.default(self.obs.shape[1] + self.act.shape[1])


def save_demonstrations(demos: Demonstrations, path: str | Path) -> Path:
    """Write ``demos`` as a compressed ``.npz`` (the format of this module) and return the path.

    The file is replaced atomically: a failed write (a full disk, Ctrl-C) raises
    :class:`DemonstrationError` and leaves an existing file at ``path`` as it was.
    """
    path = Path(path)
    meta = {"format": FORMAT, "format_version": FORMAT_VERSION, **demos.metadata}
    try:
        text = json.dumps(meta, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise DemonstrationError(f"metadata is not JSON-serialisable: {exc}") from None
    arrays = {name: getattr(demos, name) for name in _FLOAT_ARRAYS + _BOOL_ARRAYS}
    write_npz(path, DemonstrationError, metadata=np.array(text), **arrays)
    return path


def load_demonstrations(path: str | Path) -> Demonstrations:
    """Read and check a demonstrations ``.npz``; :class:`DemonstrationError` says what is
    wrong with a missing, foreign, corrupt or inconsistent file."""
    p = Path(path)
    where = str(p)
    if not p.is_file():
        raise DemonstrationError(f"{where}: {'is a folder' if p.is_dir() else 'no such file'}, "
                                 "expected a demonstrations .npz")
    arrays = read_npz(p, DemonstrationError, where)
    meta_arr = arrays.pop("metadata", None)
    if meta_arr is None or meta_arr.dtype.kind != "U" or meta_arr.ndim != 0:
        raise DemonstrationError(f"{where}: not an iIL Studio demonstrations file (no metadata string); "
                                 f"found arrays {sorted(arrays) or 'none'}")
    try:
        meta = json.loads(str(meta_arr[()]))
    except json.JSONDecodeError as exc:
        raise DemonstrationError(f"{where}: metadata is not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise DemonstrationError(f"{where}: not an iIL Studio demonstrations file (metadata format is "
                                 f"{meta.get('format') if isinstance(meta, dict) else meta!r})")
    version = meta.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise DemonstrationError(f"{where}: format version {version!r}; this iIL Studio reads up to {FORMAT_VERSION}")
    missing = [k for k in _FLOAT_ARRAYS + _BOOL_ARRAYS if k not in arrays]
    if missing:
        raise DemonstrationError(f"{where}: missing array(s) {', '.join(missing)}")
    return Demonstrations(**{k: arrays[k] for k in _FLOAT_ARRAYS + _BOOL_ARRAYS}, metadata=meta, source=where)


def bundled_folder() -> Path:
    """The package folder that holds the shipped demonstrations."""
    return Path(str(resources.files("iil_studio") / "data" / "demonstrations"))


def bundled_demonstrations(env_id: str) -> Path:
    """The path of the demonstrations that ship with iIL Studio for ``env_id`` (a sparse
    variant resolves to its base environment); :class:`DemonstrationError` if none ship."""
    base = get_task(env_id).base_env
    path = bundled_folder() / f"{base}.npz"
    if not path.is_file():
        shipped = sorted(p.stem for p in bundled_folder().glob("*.npz")) or ["none"]
        raise DemonstrationError(
            f"no demonstrations ship for {base}; shipped: {', '.join(shipped)}. "
            f"Make them with: iil-studio expert --env {base} --out DIR"
        )
    return path


def bundled_teacher(env_id: str) -> Path:
    """The teacher (SB3 ``.zip``, with its ``-vecnormalize.pkl`` beside it) that recorded
    the shipped demonstrations of ``env_id``; :class:`DemonstrationError` if none ships."""
    base = get_task(env_id).base_env
    path = bundled_folder() / f"{base}-teacher.zip"
    if not path.is_file():
        shipped = sorted(p.name.removesuffix("-teacher.zip") for p in bundled_folder().glob("*-teacher.zip")) or ["none"]
        raise DemonstrationError(f"no teacher ships for {base}; shipped: {', '.join(shipped)}. "
                                 f"Train one with: iil-studio expert --env {base} --out DIR")
    return path


__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "DemonstrationError",
    "Demonstrations",
    "bundled_demonstrations",
    "bundled_folder",
    "bundled_teacher",
    "load_demonstrations",
    "save_demonstrations",
]
