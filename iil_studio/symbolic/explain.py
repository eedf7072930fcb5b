"""Explanations: the paper's vector ``e`` of the node values near the root of a reward.

For a sample, ``e`` holds the values of the nodes at depth ``<= d`` (default 3) of the
executable tree, in pre-order. Its length is fixed whatever the tree, so that explanations
of different rewards line up: :func:`explanation_size` ``= sum_{i<=d} 3**i`` (40 for
``d = 3``), the most nodes a tree of ternary operators can have down to depth ``d``. The
slots after the tree's own nodes are padding and hold ``0.0``; :func:`explanation_slots`
tells which node (by path) fills which slot, for labels in a UI.

Explanations are taken on the executable tree: a :class:`HierarchicalReward` is flattened
first, so a LO tree's nodes appear where its ``x_k`` stood, at their depth in the
flattened tree, and the paths are paths of ``reward.flatten()``.
"""

from __future__ import annotations

import numpy as np

from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.evaluate import BatchEvaluator, StepEvaluator
from iil_studio.symbolic.tree import Path, Reward, as_tree

__all__ = [
    "StepExplainer",
    "explain",
    "explanation_indices",
    "explanation_paths",
    "explanation_size",
    "explanation_slots",
]

#: Largest operator arity of the language (if_then_else), which fixes the padding.
MAX_ARITY = 3


def explanation_size(depth: int = 3) -> int:
    """Length of an explanation vector: ``sum_{i<=depth} 3**i`` (40 for depth 3).

    :param depth: deepest node depth included (the root has depth 0).
    :return: the fixed number of slots.
    """
    if depth < 0:
        raise RewardError(f"explanation depth must be >= 0, got {depth}")
    return sum(MAX_ARITY**i for i in range(depth + 1))


def explanation_indices(reward: Reward, depth: int = 3) -> tuple[int, ...]:
    """Token indices (in ``as_tree(reward).tokens``) of the nodes that fill the slots.

    :param reward: a tree or a hierarchical reward (flattened).
    :param depth: deepest node depth included.
    :return: the indices of the nodes at depth ``<= depth``, in pre-order.
    """
    explanation_size(depth)  # validates depth
    tree = as_tree(reward)
    return tuple(i for i in range(len(tree)) if tree.depth(i) <= depth)


def explanation_paths(reward: Reward, depth: int = 3) -> tuple[Path, ...]:
    """Paths of the nodes that fill the first slots; the slots after them are padding.

    :param reward: a tree or a hierarchical reward (paths of ``reward.flatten()``).
    :param depth: deepest node depth included.
    :return: one path per filled slot, in slot order.
    """
    tree = as_tree(reward)
    return tuple(tree.paths[i] for i in explanation_indices(tree, depth))


def explanation_slots(reward: Reward, depth: int = 3) -> list[Path | None]:
    """The node path in every slot of the explanation vector, ``None`` for padding.

    :param reward: a tree or a hierarchical reward (paths of ``reward.flatten()``).
    :param depth: deepest node depth included.
    :return: a list of :func:`explanation_size` entries.
    """
    paths: list[Path | None] = list(explanation_paths(reward, depth))
    return paths + [None] * (explanation_size(depth) - len(paths))


def explain(reward: Reward, data: np.ndarray | BatchEvaluator, depth: int = 3) -> np.ndarray:
    """Explanation vectors of many samples, from one pass over every node.

    :param reward: a tree or a hierarchical reward (flattened).
    :param data: samples (N, q), evaluated in float64, or a :class:`BatchEvaluator`
        already bound to the samples (its dtype is kept).
    :param depth: deepest node depth included.
    :return: (N, explanation_size(depth)); row ``n`` is sample ``n``'s vector ``e``.
    """
    evaluator = data if isinstance(data, BatchEvaluator) else BatchEvaluator(data, np.float64, cache_bytes=0)
    idx = explanation_indices(reward, depth)
    out = np.zeros((evaluator.n_samples, explanation_size(depth)), dtype=evaluator.dtype)
    out[:, : len(idx)] = evaluator.node_values(reward, idx).T
    return out


class StepExplainer:
    """Explanation vectors one sample at a time (beside an environment step), float64.

    :param reward: a tree or a hierarchical reward (flattened).
    :param depth: deepest node depth included.
    """

    def __init__(self, reward: Reward, depth: int = 3) -> None:
        self.depth = depth
        #: Number of slots of every vector.
        self.size = explanation_size(depth)
        self._step = StepEvaluator(reward)
        self._idx = np.asarray(explanation_indices(self._step.tree, depth), dtype=np.int64)
        #: Paths of the filled slots (of the flattened tree); the rest are padding.
        self.paths = explanation_paths(self._step.tree, depth)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """The explanation vector of one sample.

        :param x: the inputs (q,) of the sample.
        :return: float64 (size,), padded with zeros; a new array.
        """
        self._step(x)
        out = np.zeros(self.size, dtype=np.float64)
        out[: self._idx.shape[0]] = self._step.last_values[self._idx]
        return out

    def reward(self, x: np.ndarray) -> float:
        """The reward of one sample (the first slot of its explanation)."""
        return self._step(x)
