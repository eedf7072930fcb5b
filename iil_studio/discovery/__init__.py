"""Stage 2 of the method: discover a symbolic reward tree x with x(s, a) ≈ c.

An autoregressive LSTM generator emits trees token by token (pre-order), constrained by
masks on its logits, and is trained by policy gradient on the training signal
R(x) = 1 / (1 + NRMSE). Flat search and the paper's hierarchical search (one HI tree
organising K LO trees, Algorithm 1) share the same code.
"""

from iil_studio.discovery.dataset import CostDataset, load_dataset
from iil_studio.discovery.search import DiscoveryConfig, DiscoveryResult, Progress, discover
from iil_studio.discovery.training_signal import FitMetrics, fit_metrics

__all__ = [
    "CostDataset",
    "DiscoveryConfig",
    "DiscoveryResult",
    "FitMetrics",
    "Progress",
    "discover",
    "fit_metrics",
    "load_dataset",
]
