"""The dataset D = {(s_i, a_i, c_i)} that a reward tree is fitted to (the paper's eq. 2).

Read from an ``.npz`` with arrays ``obs``, ``act``, ``cost`` (or ``X``, ``y``) or from a
``.csv`` with a header whose last column is the cost. The inputs of a tree are the
columns of (obs, act) in order; their names come from the file (``input_names`` in an
``.npz``, the header of a ``.csv``) or default to ``s0 … s{q-1}``.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.files import read_npz, write_npz
from iil_studio.symbolic.tree import InputSpace


class DatasetError(RewardError):
    """Data that cannot be used to fit or score a reward tree."""


@dataclass(frozen=True)
class CostDataset:
    """Inputs and expert cost.

    :param X: (N, q) float64 array, the rows of the concatenation (obs, act).
    :param cost: (N,) float64 expert cost c.
    :param inputs: names of the q inputs.
    :param source: where the data came from, for messages.
    """

    X: np.ndarray
    cost: np.ndarray
    inputs: InputSpace
    source: str = "<array>"

    def __post_init__(self) -> None:
        X = np.asarray(self.X)
        c = np.asarray(self.cost)
        where = self.source
        if X.ndim != 2:
            raise DatasetError(f"{where}: inputs must be a 2-D array (N samples, q inputs), got shape {X.shape}")
        if c.ndim != 1:
            raise DatasetError(f"{where}: cost must be a 1-D array of N values, got shape {c.shape}")
        if X.shape[0] != c.shape[0]:
            raise DatasetError(f"{where}: {X.shape[0]} input rows but {c.shape[0]} cost values")
        if X.shape[0] == 0 or X.shape[1] == 0:
            raise DatasetError(f"{where}: the dataset is empty (shape {X.shape})")
        for name, arr in (("inputs", X), ("cost", c)):
            if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
                raise DatasetError(f"{where}: {name} must be real numbers, got dtype {arr.dtype}")
        X = X.astype(np.float64)
        c = c.astype(np.float64)
        bad_rows = ~np.isfinite(X).all(axis=1)
        if bad_rows.any():
            r, col = np.argwhere(~np.isfinite(X))[0]
            raise DatasetError(
                f"{where}: {int(bad_rows.sum())} input row(s) hold NaN or inf (first: row {r}, "
                f"column {self.inputs.name(int(col)) if col < self.inputs.size else col})"
            )
        if not np.isfinite(c).all():
            raise DatasetError(f"{where}: {int((~np.isfinite(c)).sum())} cost value(s) are NaN or inf "
                               f"(first at row {int(np.argmax(~np.isfinite(c)))})")
        if self.inputs.size != X.shape[1]:
            raise DatasetError(f"{where}: {self.inputs.size} input names for {X.shape[1]} input columns")
        object.__setattr__(self, "X", X)
        object.__setattr__(self, "cost", c)

    @property
    def n(self) -> int:
        """Number of samples."""
        return int(self.X.shape[0])

    @property
    def q(self) -> int:
        """Number of inputs."""
        return int(self.X.shape[1])

    def subset(self, idx: np.ndarray) -> CostDataset:
        """The samples at ``idx``."""
        return CostDataset(self.X[idx], self.cost[idx], self.inputs, self.source)

    def split(self, holdout: float, seed: int = 0) -> tuple[CostDataset, CostDataset]:
        """A random (train, held-out) split with ``holdout`` of the samples held out."""
        if not 0.0 < holdout < 1.0:
            raise DatasetError(f"holdout must be in (0, 1), got {holdout}")
        perm = np.random.default_rng(seed).permutation(self.n)
        k = max(1, int(round(self.n * holdout)))
        return self.subset(perm[k:]), self.subset(perm[:k])

    def save_npz(self, path: str | Path) -> None:
        """Write to ``path`` as ``.npz`` with ``X``, ``y`` and ``input_names``, replacing an
        existing file atomically (a failed write raises :class:`DatasetError` and leaves it as it was)."""
        write_npz(path, DatasetError, X=self.X, y=self.cost, input_names=np.array(self.inputs.names))


def _names_or_default(names: object, q: int, where: str) -> InputSpace:
    if names is None:
        return InputSpace.default(q)
    try:
        return InputSpace(tuple(str(n) for n in names))
    except RewardError as exc:
        raise DatasetError(f"{where}: {exc}") from None


def _load_npz(path: Path) -> CostDataset:
    where = str(path)
    arrays = read_npz(path, DatasetError, where)
    if "X" in arrays and "y" in arrays:
        X, c = arrays["X"], arrays["y"]
    elif {"obs", "act", "cost"} <= arrays.keys():
        obs, act = arrays["obs"], arrays["act"]
        if obs.ndim != 2 or act.ndim != 2 or obs.shape[0] != act.shape[0]:
            raise DatasetError(f"{where}: obs {obs.shape} and act {act.shape} must be 2-D with the same number of rows")
        X, c = np.concatenate([obs, act], axis=1), arrays["cost"]
    else:
        raise DatasetError(
            f"{where}: expected arrays 'obs', 'act', 'cost' or 'X', 'y'; found {sorted(arrays) or 'none'}"
        )
    names = arrays.get("input_names")
    q = X.shape[1] if X.ndim == 2 else 0
    inputs = _names_or_default(None if names is None else names.tolist(), q, where)
    return CostDataset(X, c, inputs, where)


def _load_csv(path: Path) -> CostDataset:
    where = str(path)
    try:
        # utf-8-sig drops the byte-order mark that spreadsheets write at the start of a "CSV UTF-8" export.
        with path.open(newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f)
            rows = list(reader)
    except UnicodeDecodeError:
        raise DatasetError(f"{where}: not a UTF-8 text file") from None
    except csv.Error as exc:
        # e.g. a stray quote, which makes the rest of the file one field longer than csv's limit
        raise DatasetError(f"{where}: not a readable CSV ({exc}; stopped at line {reader.line_num})") from None
    rows = [r for r in rows if r]
    if not rows:
        raise DatasetError(f"{where}: the file is empty")
    header = [h.strip() for h in rows[0]]
    if len(header) < 2:
        raise DatasetError(f"{where}: need at least one input column and a cost column, header is {header}")
    data = []
    for line, r in enumerate(rows[1:], start=2):
        if len(r) != len(header):
            raise DatasetError(f"{where}: line {line} has {len(r)} fields, the header has {len(header)}")
        try:
            data.append([float(v) for v in r])
        except ValueError:
            bad = next(v for v in r if not _is_float(v))
            raise DatasetError(f"{where}: line {line}: {bad!r} is not a number") from None
    if not data:
        raise DatasetError(f"{where}: the file has a header but no rows")
    arr = np.asarray(data, dtype=np.float64)
    inputs = _names_or_default(header[:-1], len(header) - 1, where)
    return CostDataset(arr[:, :-1], arr[:, -1], inputs, where)


def _is_float(v: str) -> bool:
    try:
        float(v)
    except ValueError:
        return False
    return True


def load_dataset(path: str | Path) -> CostDataset:
    """Read a dataset from ``.npz`` or ``.csv``; :class:`DatasetError` names what is wrong."""
    p = Path(path)
    if not p.exists():
        raise DatasetError(f"{p}: no such file")
    if p.is_dir():
        raise DatasetError(f"{p}: is a folder, expected a .npz or .csv file")
    suffix = p.suffix.lower()
    if suffix == ".npz":
        return _load_npz(p)
    if suffix == ".csv":
        return _load_csv(p)
    raise DatasetError(f"{p}: unknown data format {suffix or '(no extension)'}; use .npz or .csv")
