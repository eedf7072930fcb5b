"""The training signal R(x) and the fit figures reported beside it.

The paper's eq. (4) divides the root of a sum of squares by |D|, which makes the error
shrink with the dataset size. We use the normalised RMSE instead,

    NRMSE(x) = sqrt(mean_i (c_i - x(s_i, a_i))^2) / std(c),

so R(x) = 1 / (1 + NRMSE) does not depend on |D| or on the scale of c: a constant tree
equal to mean(c) has NRMSE 1 and R 0.5; a perfect tree has R 1. The plain RMSE and the
paper's disagreement figure (share of samples with |x - c| > 0.1) are reported alongside.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

#: |x - c| above this counts as a disagreement (the paper's section 4.4.3).
DISAGREEMENT_THRESHOLD = 0.1


def cost_scale(cost: np.ndarray) -> float:
    """The normaliser std(c), floored so that a constant cost does not divide by zero."""
    return float(max(np.std(cost), 1e-12))


def nrmse_batch(values: np.ndarray, cost: np.ndarray) -> np.ndarray:
    """NRMSE of each row of ``values`` (B, N) against ``cost`` (N,), computed in the
    dtype of ``values``: the search ranks trees by it every iteration, and float32 halves
    the memory traffic (relative error of the MSE ~ N * 6e-8, far below what ranks trees)."""
    diff = values - cost.astype(values.dtype, copy=False)[None, :]
    mse = np.einsum("ij,ij->i", diff, diff) / values.shape[1]
    return np.sqrt(mse.astype(np.float64)) / cost_scale(cost)


def training_signal(nrmse: np.ndarray | float) -> np.ndarray | float:
    """R = 1 / (1 + NRMSE)."""
    return 1.0 / (1.0 + nrmse)


@dataclass(frozen=True)
class FitMetrics:
    """How well one tree fits the cost on a dataset.

    :param r: training signal R = 1 / (1 + NRMSE).
    :param rmse: plain root-mean-square error.
    :param nrmse: RMSE / std(c).
    :param disagreement: share of samples with |x - c| > 0.1.
    :param n: number of samples.
    """

    r: float
    rmse: float
    nrmse: float
    disagreement: float
    n: int

    def as_dict(self) -> dict[str, float]:
        """The figures as a JSON-able dict."""
        return asdict(self)


def fit_metrics(values: np.ndarray, cost: np.ndarray) -> FitMetrics:
    """Compute :class:`FitMetrics` of predictions ``values`` (N,) against ``cost`` (N,)."""
    v = np.asarray(values, dtype=np.float64)
    c = np.asarray(cost, dtype=np.float64)
    err = v - c
    rmse = float(np.sqrt(np.mean(err * err)))
    nrmse = rmse / cost_scale(c)
    return FitMetrics(
        r=float(training_signal(nrmse)),
        rmse=rmse,
        nrmse=nrmse,
        disagreement=float(np.mean(np.abs(err) > DISAGREEMENT_THRESHOLD)),
        n=int(c.shape[0]),
    )


def rank_agreement(values: np.ndarray, cost: np.ndarray) -> float | None:
    """Spearman rank correlation of a tree's values with the cost, over the rows where both
    are finite; ``None`` where fewer than two such rows remain or either side is constant
    there (no order to agree with).

    The training signal scores a tree on the whole balanced dataset, where most of the cost's
    spread is the expert rows against the agent's; this, on the agent's rows alone, says
    whether the tree orders the states the policy visits as the cost does."""
    from scipy.stats import spearmanr

    v, c = np.asarray(values, dtype=np.float64), np.asarray(cost, dtype=np.float64)
    ok = np.isfinite(v) & np.isfinite(c)
    v, c = v[ok], c[ok]
    if v.size < 2 or np.ptp(v) == 0 or np.ptp(c) == 0:
        return None
    return float(spearmanr(v, c).statistic)
