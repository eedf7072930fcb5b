"""Stage 1 of iIL: the expert cost c = D(s, a) of a GAIL discriminator (paper section 3.1).

A discriminator D(s, a) is trained to tell expert transitions from the agent's; its output
is the expert cost c that stage 2 fits a reward tree to, over the balanced dataset
D = {(s_i, a_i, c_i)} of eq. (2) (:func:`build_cost_dataset`).

Label convention (the field's, as in HumanCompatibleAI/imitation): expert transitions are
labelled 1 and agent transitions 0, the loss is binary cross-entropy on the logits, and

    c = D(s, a) = sigmoid(logit(s, a)) = P(expert | s, a),

so c is near 1 where a transition looks like the expert's and near 0 where it looks like
the agent's; a larger c is better, which is how the paper uses it (an agent maximises
extrinsic reward + c, section 4 "Baseline methods"). Eq. (1) of the paper,
L = E_agent[log D] + E_expert[log(1 − D)], is minimised over the discriminator, which
drives D to 1 on expert and to 0 on agent transitions: the same direction. (It is Ho &
Ermon's GAIL objective, which they maximise, so their D is the probability of "agent";
minimising it turns D round into the expert probability used here.) Taken literally, that
minimisation is unbounded (log D → −∞); the bounded loss with the same optimum
D* = p_expert / (p_expert + p_agent) for balanced classes is the cross-entropy
−E_expert[log D] − E_agent[log(1 − D)], which is what :meth:`ExpertCost.train_round`
minimises.

For the ``gail`` baseline the policy reward is −log(1 − D) = −logsigmoid(−logit)
= softplus(logit) (:func:`gail_reward_from_logits`), imitation's GAIL reward: positive,
growing without bound as a transition becomes more expert-like.

The discriminator is an MLP with two hidden layers of 100 tanh units, the architecture of
the original GAIL paper (Ho & Ermon 2016), which the iIL paper says it keeps ("GAIL uses
the same hyperparameters as in the original implementation"). Its inputs are whitened by a
running mean and standard deviation fitted on both expert and agent samples (every
training minibatch updates it, as imitation's ``RunningNorm`` does in training mode).
Each round makes several updates (8 by default, imitation's tuned value for HalfCheetah),
each on a minibatch of ``batch_size`` expert and ``batch_size`` agent transitions, both
drawn uniformly with replacement.

**Gradient penalty** (``DiscriminatorConfig(gradient_penalty=λ)``, off by default as in the
paper). Trained this way, D separates the two sets almost perfectly and saturates: at the
end of two 10^6-step sparse-Ant runs 97 % of the agent's transitions in the cost dataset
had c < 10^-6, so the cost, and any tree fitted to it, is flat on every state the agent
visits. With λ > 0 each update also adds ``λ · E[(‖∇ₓ logit(x̂)‖ − 1)²]`` at points x̂
drawn uniformly on segments between the minibatch's expert and agent rows, in whitened
inputs (Gulrajani et al. 2017's penalty, which Kostrikov et al. 2019 use on the
discriminator of their off-policy GAIL, DAC): the logit may change by about one per
standard deviation of the inputs, so D stays graded between the two sets instead of
jumping from 0 to 1. ``benchmarks/bench_cost_saturation.py`` measures what it does to a
session's cost dataset.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from iil_studio.demonstrations import Demonstrations
from iil_studio.discovery.dataset import CostDataset
from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.tree import InputSpace

#: Label of expert transitions (agent transitions are 0).
EXPERT_LABEL = 1.0

# Rows per forward pass when scoring many transitions, to bound memory.
_CHUNK = 65_536


class ExpertCostError(RewardError):
    """Data or settings the discriminator cannot use."""


def _rows(name: str, arr: object, dim: int) -> np.ndarray:
    """``arr`` as a finite float32 (N, dim) array, or a clear error."""
    a = np.asarray(arr)
    if not (np.issubdtype(a.dtype, np.number) or a.dtype == np.bool_) or np.iscomplexobj(a):
        raise ExpertCostError(f"{name} must hold real numbers, got dtype {a.dtype}")
    if a.ndim != 2 or a.shape[1] != dim:
        raise ExpertCostError(f"{name} must be a 2-D array (N, {dim}), got shape {a.shape}")
    # Checked after the cast: a float64 beyond float32's range would be stored as inf.
    with np.errstate(over="ignore"):
        a = np.ascontiguousarray(a, dtype=np.float32)
    bad = ~np.isfinite(a)
    if bad.any():
        raise ExpertCostError(f"{name} holds {int(bad.sum())} NaN, inf or beyond-float32 value(s) "
                              f"(first in row {int(np.argwhere(bad)[0][0])})")
    return a


def _pair(obs: object, act: object, obs_dim: int, act_dim: int) -> tuple[np.ndarray, np.ndarray]:
    o, a = _rows("obs", obs, obs_dim), _rows("act", act, act_dim)
    if o.shape[0] != a.shape[0]:
        raise ExpertCostError(f"{o.shape[0]} observations but {a.shape[0]} actions")
    return o, a


@dataclass(frozen=True)
class DiscriminatorConfig:
    """Settings of the discriminator and its training.

    :param hidden_sizes: widths of the hidden layers.
    :param activation: ``"tanh"`` or ``"relu"``.
    :param learning_rate: Adam learning rate.
    :param updates_per_round: gradient steps per :meth:`ExpertCost.train_round`.
    :param batch_size: expert transitions per minibatch, and as many agent transitions.
    :param normalize: whiten inputs with running statistics of both sets.
    :param gradient_penalty: weight λ of the gradient penalty (see the module docstring);
        0, the default and the paper's, for none.
    :param seed: seeds the weights and the minibatch sampling.
    """

    hidden_sizes: tuple[int, ...] = (100, 100)
    activation: Literal["tanh", "relu"] = "tanh"
    learning_rate: float = 1e-3
    updates_per_round: int = 8
    batch_size: int = 256
    normalize: bool = True
    gradient_penalty: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.hidden_sizes or any(int(h) < 1 for h in self.hidden_sizes):
            raise ExpertCostError(f"hidden_sizes must be positive widths, got {self.hidden_sizes}")
        if self.activation not in ("tanh", "relu"):
            raise ExpertCostError(f"activation must be 'tanh' or 'relu', got {self.activation!r}")
        if not self.learning_rate > 0:
            raise ExpertCostError(f"learning_rate must be positive, got {self.learning_rate}")
        if self.updates_per_round < 1 or self.batch_size < 1:
            raise ExpertCostError("updates_per_round and batch_size must be at least 1")
        lam = self.gradient_penalty
        if isinstance(lam, bool) or not isinstance(lam, int | float) or not (math.isfinite(lam) and lam >= 0):
            raise ExpertCostError(f"gradient_penalty must be a finite number >= 0, got {lam!r}")


class RunningNorm(nn.Module):
    """Whitening by a running mean and variance, merged batch by batch (Chan et al.'s
    parallel update, as SB3's ``RunningMeanStd``); kept as buffers so that a
    ``state_dict`` carries them.

    :param dim: number of input columns.
    :param eps: added to the variance before the square root (imitation's default), which
        also keeps a column that is constant in both sets from blowing up.
    """

    def __init__(self, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(dim, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(0.0, dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Merge the rows of ``x`` into the statistics."""
        x = x.to(torch.float64)
        n = float(x.shape[0])
        mean, var = x.mean(0), x.var(0, unbiased=False)
        total = self.count + n
        delta = mean - self.mean
        m2 = self.var * self.count + var * n + delta.square() * self.count * n / total
        self.mean += delta * n / total
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(x − mean) / sqrt(var + eps)``."""
        return ((x - self.mean) / torch.sqrt(self.var + self.eps)).to(x.dtype)


class Discriminator(nn.Module):
    """The logit of D(s, a): an MLP over the (optionally whitened) concatenation (s, a).

    :param obs_dim: observation size.
    :param act_dim: action size.
    :param hidden_sizes: widths of the hidden layers.
    :param activation: ``"tanh"`` or ``"relu"``.
    :param normalize: whiten inputs with a :class:`RunningNorm`.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden_sizes: tuple[int, ...] = (100, 100),
                 activation: Literal["tanh", "relu"] = "tanh", normalize: bool = True) -> None:
        super().__init__()
        q = obs_dim + act_dim
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.norm = RunningNorm(q) if normalize else None
        act_fn = {"tanh": nn.Tanh, "relu": nn.ReLU}[activation]
        layers: list[nn.Module] = []
        width = q
        for h in hidden_sizes:
            layers += [nn.Linear(width, int(h)), act_fn()]
            width = int(h)
        layers.append(nn.Linear(width, 1))
        self.mlp = nn.Sequential(*layers)

    def whiten(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """The MLP's input: ``(s, a)``, whitened if the discriminator normalises."""
        x = torch.cat([obs, act], dim=1)
        return x if self.norm is None else self.norm(x)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Logits, shape (B,); sigmoid of a logit is the probability of "expert"."""
        return self.mlp(self.whiten(obs, act)).squeeze(1)


def gail_reward_from_logits(logits: torch.Tensor) -> torch.Tensor:
    """The GAIL policy reward −log(1 − D) = −logsigmoid(−logit), computed stably."""
    return -F.logsigmoid(-logits)


class PolicyBuffer:
    """The paper's policy buffer D^policy: the last ``capacity`` agent transitions (s, a),
    sampled uniformly.

    A ring of two float32 arrays allocated once: ``capacity × (obs_dim + act_dim) × 4``
    bytes, e.g. 10^6 × (11 + 3) × 4 B = 56 MB for Hopper (:meth:`bytes_needed`). When full,
    each new transition overwrites the oldest.

    :param obs_dim: observation size.
    :param act_dim: action size.
    :param capacity: most transitions kept (the paper uses 10^6).
    :param seed: seeds the sampling.
    """

    def __init__(self, obs_dim: int, act_dim: int, capacity: int = 1_000_000, seed: int = 0) -> None:
        if capacity < 1 or obs_dim < 1 or act_dim < 1:
            raise ExpertCostError(f"capacity, obs_dim and act_dim must be positive, got {capacity}, {obs_dim}, {act_dim}")
        self.obs_dim, self.act_dim, self.capacity = obs_dim, act_dim, capacity
        self._obs = np.empty((capacity, obs_dim), dtype=np.float32)
        self._act = np.empty((capacity, act_dim), dtype=np.float32)
        self._next = 0
        self._size = 0
        self._rng = np.random.default_rng(seed)

    @staticmethod
    def bytes_needed(capacity: int, obs_dim: int, act_dim: int) -> int:
        """Memory of a buffer of this size, in bytes."""
        return capacity * (obs_dim + act_dim) * np.dtype(np.float32).itemsize

    @property
    def nbytes(self) -> int:
        """Memory held by the arrays, in bytes."""
        return self._obs.nbytes + self._act.nbytes

    def __len__(self) -> int:
        return self._size

    def add(self, obs: object, act: object) -> None:
        """Append (N, obs_dim) observations and (N, act_dim) actions; a batch longer than
        the capacity keeps its last ``capacity`` rows."""
        o, a = _pair(obs, act, self.obs_dim, self.act_dim)
        o, a = o[-self.capacity:], a[-self.capacity:]
        idx = (self._next + np.arange(o.shape[0])) % self.capacity
        self._obs[idx] = o
        self._act[idx] = a
        self._next = int((self._next + o.shape[0]) % self.capacity)
        self._size = min(self.capacity, self._size + o.shape[0])

    def latest(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The last ``n`` transitions added (all of them if fewer), oldest first, as copies
        of (obs, act): what the current policy does, where :meth:`sample` mixes in older ones."""
        n = max(0, min(int(n), self._size))
        order = (self._next - n + np.arange(n)) % self.capacity
        return self._obs[order], self._act[order]

    def state_dict(self) -> dict[str, np.ndarray]:
        """The filled part of the buffer in insertion order and its sampler state, for
        :meth:`load_state_dict` (e.g. through ``np.savez``)."""
        obs, act = self.latest(self._size)
        return {"obs": obs, "act": act, "capacity": np.array(self.capacity)}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Replace the contents by a :meth:`state_dict`'s (shapes are checked)."""
        self._next = self._size = 0
        self.add(state["obs"], state["act"])

    def sample(self, n: int, replace: bool = True,
               rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``n`` transitions drawn uniformly (copies of (obs, act)).

        :param n: how many.
        :param replace: draw with replacement (minibatches) or without (datasets).
        :param rng: the generator to draw with (default: the buffer's own).
        """
        if self._size == 0:
            raise ExpertCostError("the policy buffer is empty; add agent transitions first")
        if not replace and n > self._size:
            raise ExpertCostError(f"cannot draw {n} distinct transitions from a buffer of {self._size}")
        rng = rng or self._rng
        idx = rng.integers(0, self._size, n) if replace else rng.choice(self._size, n, replace=False)
        return self._obs[idx], self._act[idx]


@dataclass(frozen=True)
class RoundStats:
    """Figures of one training round, averaged over its minibatches (before each update).

    :param loss: binary cross-entropy.
    :param expert_accuracy: share of expert samples with D > 0.5.
    :param agent_accuracy: share of agent samples with D < 0.5.
    :param expert_cost: mean D on expert samples.
    :param agent_cost: mean D on agent samples.
    """

    loss: float
    expert_accuracy: float
    agent_accuracy: float
    expert_cost: float
    agent_cost: float

    @property
    def accuracy(self) -> float:
        """Accuracy on the balanced minibatches."""
        return 0.5 * (self.expert_accuracy + self.agent_accuracy)


class ExpertCost:
    """The GAIL discriminator over fixed expert transitions: train it against agent
    transitions from a :class:`PolicyBuffer`, then read the expert cost c = D(s, a).

    :param expert_obs: (M, obs_dim) expert observations.
    :param expert_act: (M, act_dim) expert actions.
    :param config: discriminator settings.
    :param inputs: names of the (obs, act) columns, for the cost dataset (default ``s0 …``).
    """

    def __init__(self, expert_obs: object, expert_act: object, config: DiscriminatorConfig | None = None,
                 inputs: InputSpace | None = None) -> None:
        o, a = np.asarray(expert_obs), np.asarray(expert_act)
        if o.ndim != 2 or a.ndim != 2:
            raise ExpertCostError(f"expert obs and act must be 2-D arrays, got shapes {o.shape} and {a.shape}")
        self.obs_dim, self.act_dim = int(o.shape[1]), int(a.shape[1])
        self.expert_obs, self.expert_act = _pair(o, a, self.obs_dim, self.act_dim)
        if self.expert_obs.shape[0] == 0:
            raise ExpertCostError("no expert transitions")
        self.inputs = inputs or InputSpace.default(self.obs_dim + self.act_dim)
        if self.inputs.size != self.obs_dim + self.act_dim:
            raise ExpertCostError(f"{self.inputs.size} input names for {self.obs_dim} + {self.act_dim} inputs")
        self.config = config or DiscriminatorConfig()
        cfg = self.config
        # Seed only the weight initialisation, leaving the caller's global torch RNG as it was.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            self.discriminator = Discriminator(self.obs_dim, self.act_dim, cfg.hidden_sizes, cfg.activation, cfg.normalize)
        self.optimizer = torch.optim.Adam(self.discriminator.parameters(), lr=cfg.learning_rate)
        self._rng = np.random.default_rng(cfg.seed)

    @classmethod
    def from_demonstrations(cls, demos: Demonstrations, config: DiscriminatorConfig | None = None) -> ExpertCost:
        """An :class:`ExpertCost` over the (obs, act) of ``demos``, named by its inputs."""
        if not isinstance(demos, Demonstrations):
            raise ExpertCostError(f"expected Demonstrations, got {type(demos).__name__}")
        return cls(demos.obs, demos.act, config, demos.inputs)

    def _check_buffer(self, agent: PolicyBuffer) -> None:
        if (agent.obs_dim, agent.act_dim) != (self.obs_dim, self.act_dim):
            raise ExpertCostError(f"the policy buffer holds ({agent.obs_dim}, {agent.act_dim})-sized transitions, "
                                  f"the expert ({self.obs_dim}, {self.act_dim})")

    def train_round(self, agent: PolicyBuffer) -> RoundStats:
        """``updates_per_round`` Adam steps on balanced minibatches of expert (label 1) and
        agent (label 0) transitions."""
        self._check_buffer(agent)
        cfg, disc = self.config, self.discriminator
        b = cfg.batch_size
        labels = torch.cat([torch.full((b,), EXPERT_LABEL), torch.zeros(b)])
        figures = np.zeros(5)
        disc.train()
        for _ in range(cfg.updates_per_round):
            e = self._rng.integers(0, self.expert_obs.shape[0], b)
            agent_obs, agent_act = agent.sample(b)
            obs = torch.from_numpy(np.concatenate([self.expert_obs[e], agent_obs]))
            act = torch.from_numpy(np.concatenate([self.expert_act[e], agent_act]))
            if disc.norm is not None:
                disc.norm.update(torch.cat([obs, act], dim=1))
            x = disc.whiten(obs, act)
            logits = disc.mlp(x).squeeze(1)
            loss = F.binary_cross_entropy_with_logits(logits, labels)
            if cfg.gradient_penalty > 0:
                loss = loss + cfg.gradient_penalty * self._gradient_penalty(x[:b], x[b:])
            self.optimizer.zero_grad()
            loss.backward()
            self.optimizer.step()
            with torch.no_grad():
                d = torch.sigmoid(logits)
                figures += [loss.item(), (d[:b] > 0.5).float().mean().item(), (d[b:] < 0.5).float().mean().item(),
                            d[:b].mean().item(), d[b:].mean().item()]
        return RoundStats(*(float(v) for v in figures / cfg.updates_per_round))

    def _gradient_penalty(self, expert_x: torch.Tensor, agent_x: torch.Tensor) -> torch.Tensor:
        """``E[(‖∇ logit(x̂)‖ − 1)²]`` at uniform points between paired whitened rows."""
        u = torch.from_numpy(self._rng.random((expert_x.shape[0], 1))).to(expert_x.dtype)
        between = (u * expert_x + (1.0 - u) * agent_x).detach().requires_grad_(True)
        (grad,) = torch.autograd.grad(self.discriminator.mlp(between).sum(), between, create_graph=True)
        return (grad.norm(dim=1) - 1.0).square().mean()

    def train(self, agent: PolicyBuffer, rounds: int) -> list[RoundStats]:
        """:meth:`train_round` ``rounds`` times."""
        return [self.train_round(agent) for _ in range(rounds)]

    def state_dict(self) -> dict:
        """Discriminator, optimiser and sampler state, for ``torch.save`` and :meth:`load_state_dict`."""
        return {"discriminator": self.discriminator.state_dict(), "optimizer": self.optimizer.state_dict(),
                "rng": self._rng.bit_generator.state}

    def load_state_dict(self, state: dict) -> None:
        """Restore a :meth:`state_dict` of a discriminator of the same shape."""
        try:
            self.discriminator.load_state_dict(state["discriminator"])
            self.optimizer.load_state_dict(state["optimizer"])
            self._rng.bit_generator.state = state["rng"]
        except (KeyError, RuntimeError, ValueError, TypeError) as exc:
            raise ExpertCostError(f"the saved discriminator does not fit this one ({exc})") from None

    @torch.no_grad()
    def logits(self, obs: object, act: object) -> np.ndarray:
        """Discriminator logits of (N, obs_dim) observations and (N, act_dim) actions, float64 (N,)."""
        o, a = _pair(obs, act, self.obs_dim, self.act_dim)
        self.discriminator.eval()
        out = [self.discriminator(torch.from_numpy(o[i:i + _CHUNK]), torch.from_numpy(a[i:i + _CHUNK]))
               for i in range(0, o.shape[0], _CHUNK)]
        return torch.cat(out).double().numpy() if out else np.zeros(0)

    def step_cost(self) -> Callable[[np.ndarray], float]:
        """A frozen copy of the current D as a float64 numpy function of one (s, a) row:
        the per-step cost of the ``gail`` baseline, about ten times cheaper than a torch
        forward pass on a single row. Later training does not change the copy."""
        disc = self.discriminator
        weights = [(m.weight.detach().double().numpy().T.copy(), m.bias.detach().double().numpy().copy())
                   for m in disc.mlp if isinstance(m, nn.Linear)]
        act = np.tanh if isinstance(disc.mlp[1], nn.Tanh) else (lambda z: np.maximum(z, 0.0))
        if disc.norm is not None:
            mean = disc.norm.mean.numpy().copy()
            scale = 1.0 / np.sqrt(disc.norm.var.numpy() + disc.norm.eps)
        else:
            mean, scale = 0.0, 1.0

        def cost(x: np.ndarray) -> float:
            h = (x - mean) * scale
            for w, b in weights[:-1]:
                h = act(h @ w + b)
            w, b = weights[-1]
            z = float(h @ w[:, 0] + b[0])
            return 1.0 / (1.0 + math.exp(-z)) if z > -700 else 0.0

        return cost

    def cost(self, obs: object, act: object) -> np.ndarray:
        """The expert cost c = D(s, a) = P(expert | s, a), in (0, 1)."""
        return 1.0 / (1.0 + np.exp(-self.logits(obs, act)))

    def gail_reward(self, obs: object, act: object) -> np.ndarray:
        """The GAIL policy reward −log(1 − D(s, a)) (:func:`gail_reward_from_logits`)."""
        return gail_reward_from_logits(torch.from_numpy(self.logits(obs, act))).numpy()


def build_cost_dataset(expert_cost: ExpertCost, agent: PolicyBuffer, n: int | None = None, seed: int = 0) -> CostDataset:
    """The balanced dataset D = {(s, a, c)} of the paper's eq. (2): ``n`` expert and ``n``
    agent transitions (both drawn uniformly without replacement; the first ``n`` rows are
    the expert's), each with its expert cost c = D(s, a), named by ``expert_cost.inputs``.

    :param expert_cost: the trained discriminator and its expert transitions.
    :param agent: the policy buffer to draw agent transitions from.
    :param n: transitions per side (default: as many as both sides have).
    :param seed: seeds the draws.
    """
    expert_cost._check_buffer(agent)
    m = expert_cost.expert_obs.shape[0]
    n = min(m, len(agent)) if n is None else n
    if n < 1 or n > m or n > len(agent):
        raise ExpertCostError(f"cannot draw {n} transitions per side from {m} expert and {len(agent)} agent transitions")
    rng = np.random.default_rng(seed)
    e = rng.choice(m, n, replace=False)
    agent_obs, agent_act = agent.sample(n, replace=False, rng=rng)
    obs = np.concatenate([expert_cost.expert_obs[e], agent_obs])
    act = np.concatenate([expert_cost.expert_act[e], agent_act])
    return CostDataset(np.concatenate([obs, act], axis=1), expert_cost.cost(obs, act), expert_cost.inputs,
                       f"expert cost: {n} expert + {n} agent transitions")
