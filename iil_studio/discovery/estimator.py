"""A scikit-learn-shaped front end to :func:`~iil_studio.discovery.search.discover`.

People who know PySR or gplearn expect ``fit(X, y)`` / ``predict(X)`` and a table of
candidates along the complexity–error front; this gives them that shape::

    model = SymbolicRewardRegressor(budget_seconds=30).fit(X, y)
    model.predict(X_test); model.latex(); model.front_
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import fields
from typing import Any

import numpy as np

from iil_studio.discovery.dataset import CostDataset
from iil_studio.discovery.search import DiscoveryConfig, DiscoveryResult, discover
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.tree import InputSpace, Reward, as_tree


class SymbolicRewardRegressor:
    """Fit a reward tree to ``(X, y)``; keyword arguments are :class:`DiscoveryConfig` fields.

    :param input_names: names of the columns of ``X`` (default ``s0 …``).
    :param kwargs: any :class:`DiscoveryConfig` field (``mode``, ``budget_seconds``, ``seed``, ...).
    """

    def __init__(self, input_names: Sequence[str] | None = None, **kwargs: Any) -> None:
        known = {f.name for f in fields(DiscoveryConfig)}
        unknown = set(kwargs) - known
        if unknown:
            raise RewardError(f"unknown setting(s) {', '.join(sorted(unknown))}; known: {', '.join(sorted(known))}")
        self.input_names = tuple(input_names) if input_names is not None else None
        self.params = kwargs
        self.result_: DiscoveryResult | None = None

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """scikit-learn's parameter protocol."""
        return {"input_names": self.input_names, **self.params}

    def fit(self, X: np.ndarray, y: np.ndarray) -> SymbolicRewardRegressor:
        """Search for the tree that best fits ``y`` from the columns of ``X``."""
        X = np.asarray(X)
        names = InputSpace(self.input_names) if self.input_names else InputSpace.default(X.shape[1] if X.ndim == 2 else 0)
        self.inputs_ = names
        self.result_ = discover(CostDataset(X, np.asarray(y), names), DiscoveryConfig(**self.params))
        return self

    def _fitted(self) -> DiscoveryResult:
        if self.result_ is None:
            raise RewardError("this SymbolicRewardRegressor is not fitted yet; call fit(X, y) first")
        return self.result_

    @property
    def reward_(self) -> Reward:
        """The best reward found."""
        return self._fitted().best

    def predict(self, X: np.ndarray) -> np.ndarray:
        """The best tree's value on each row of ``X``."""
        from iil_studio.symbolic.evaluate import evaluate

        reward = self.reward_  # refuses an unfitted model before its inputs are read
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.inputs_.size:
            raise RewardError(f"X must have shape (N, {self.inputs_.size}), got {X.shape}")
        return evaluate(as_tree(reward), X)

    def sympy(self):
        """The best tree as a sympy expression."""
        from iil_studio.symbolic.text import to_sympy

        return to_sympy(as_tree(self.reward_), self.inputs_)

    def latex(self) -> str:
        """The best tree in LaTeX."""
        from iil_studio.symbolic.text import to_latex

        return to_latex(as_tree(self.reward_), self.inputs_)

    @property
    def front_(self) -> list[dict[str, Any]]:
        """The complexity–error front: one row per length where accuracy improves."""
        from iil_studio.symbolic.text import to_infix

        return [
            {"length": n, "r": r, "equation": to_infix(as_tree(t), self.inputs_)} for n, r, t in self._fitted().front
        ]
