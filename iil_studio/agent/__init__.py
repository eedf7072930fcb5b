"""Stage 3 of iIL: training an agent on the symbolic reward and its explanations.

* :class:`SymbolicRewardWrapper` adds ``beta * b`` (normalised) to the task reward and the
  window of explanations to the observation, with hot-swappable, versioned reward trees.
* :class:`ExplanationExtractor` is the GRU over the explanations that conditions the actor
  and the critic (eqs. 9 and 10).
* :func:`make_agent` builds PPO (the paper's settings), A2C or TRPO with that network;
  :data:`METHODS` lists the methods of the paper's comparison;
  :func:`restart_explanation_statistics` re-estimates the whitening of the explanation
  entries when the tree changes.
"""

from iil_studio.agent.algorithms import (
    ALGORITHMS,
    METHODS,
    PPO_SETTINGS,
    Algorithm,
    Method,
    make_agent,
    restart_explanation_statistics,
)
from iil_studio.agent.explanation_policy import (
    NET_ARCH,
    ExplanationExtractor,
    explanation_policy_kwargs,
    mlp_policy_kwargs,
)
from iil_studio.agent.symbolic_reward import (
    DEFAULT_BETA,
    DEFAULT_WINDOW,
    ExplanationLayout,
    SymbolicRewardWrapper,
    steps_per_second,
)

__all__ = [
    "ALGORITHMS",
    "DEFAULT_BETA",
    "DEFAULT_WINDOW",
    "METHODS",
    "NET_ARCH",
    "PPO_SETTINGS",
    "Algorithm",
    "ExplanationExtractor",
    "ExplanationLayout",
    "Method",
    "SymbolicRewardWrapper",
    "explanation_policy_kwargs",
    "make_agent",
    "mlp_policy_kwargs",
    "restart_explanation_statistics",
    "steps_per_second",
]
