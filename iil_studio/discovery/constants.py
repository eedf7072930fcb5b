"""Optional refinement of the float constants of the best trees (scipy least squares).

The generator picks constants from a fixed set; a tree of the right shape may still be
off by its constants (a threshold of 1.0 where the data say 1.2). After a search, the
constants of the best few trees can be refined by ``scipy.optimize.least_squares`` on the
fitting data, starting from their current values (DSO starts from ones and warns that it
turns minutes into hours; starting from the tree's own constants is cheap). Off by default
(``DiscoveryConfig.fit_constants``): it changes the constants people see, and the
recovery benchmark measures the search without it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.optimize import least_squares

from iil_studio.symbolic.tree import Const, HierarchicalReward, Reward, Tree, as_tree

if TYPE_CHECKING:
    from iil_studio.discovery.search import Discovery

#: Trees of the hall of fame whose constants are refined.
REFINE_TOP = 5
#: Samples the least-squares objective uses (a subsample of the fitting data).
REFINE_SAMPLES = 2000


def _trees(reward: Reward) -> list[Tree]:
    return [reward.hi, *reward.lo] if isinstance(reward, HierarchicalReward) else [reward]


def constants_of(reward: Reward) -> np.ndarray:
    """The float constants of ``reward`` in a fixed order (HI tree, then each LO tree)."""
    return np.array([v for t in _trees(reward) for _, v in t.constants()], dtype=np.float64)


def with_constants(reward: Reward, values: np.ndarray) -> Reward:
    """``reward`` with its constants (in :func:`constants_of` order) set to ``values``."""
    it = iter(float(v) for v in values)
    new = []
    for tree in _trees(reward):
        toks = tuple(Const(next(it)) if isinstance(t, Const) else t for t in tree.tokens)
        new.append(Tree.trusted(toks))
    if isinstance(reward, HierarchicalReward):
        return HierarchicalReward(new[0], tuple(new[1:]), reward.hi_max_length, reward.lo_max_length, reward.n_inputs)
    return new[0]


def refine(reward: Reward, X: np.ndarray, cost: np.ndarray, max_evaluations: int = 200) -> Reward:
    """``reward`` with constants that minimise the squared error on ``(X, cost)``, or
    ``reward`` itself when it has no constants or the fit does not improve it."""
    from iil_studio.symbolic.evaluate import evaluate

    c0 = constants_of(reward)
    if c0.size == 0:
        return reward

    def residual(c: np.ndarray) -> np.ndarray:
        return evaluate(as_tree(with_constants(reward, c)), X) - cost

    fit = least_squares(residual, c0, max_nfev=max_evaluations, method="trf")
    if not np.all(np.isfinite(fit.x)) or fit.cost >= 0.5 * float(np.sum(residual(c0) ** 2)):
        return reward
    return with_constants(reward, fit.x)


def refine_best(search: Discovery) -> None:
    """Refine the constants of the search's best hall-of-fame entries in place and offer
    the results back (the best is replaced only if a refined tree beats it)."""
    data = search.fit_data
    idx = np.random.default_rng(search.cfg.seed).permutation(data.n)[:REFINE_SAMPLES]
    X, c = data.X[idx], data.cost[idx]
    candidates = [e.reward for e in search.hof.entries()[:REFINE_TOP]]
    refined = [refine(r, X, c) for r in candidates]
    search._offer(refined, search._score([as_tree(r) for r in refined]))
