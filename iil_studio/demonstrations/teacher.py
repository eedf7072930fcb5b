"""PPO teachers and the recording of their demonstrations (from those or from any saved
Stable-Baselines3 model, see :func:`load_teacher`).

The paper's expert "is a teacher policy (PPO) that has been trained to achieve a
near-optimal solution". A teacher always trains on the dense base environment of a task
(a sparse variant only changes the reward, and a teacher should be an expert on the task
itself). Hyper-parameters (:data:`TEACHER_CONFIGS`) are rl-baselines3-zoo's tuned PPO
settings for the MuJoCo v3 tasks (``hyperparams/ppo.yml``; Ant uses the zoo's settings for
AntBulletEnv-v0, because its untuned Ant-v3 entry flailed on Ant-v5, and Hopper SB3's PPO
defaults, because the zoo's Hopper settings learned to stand rather than hop on Hopper-v5),
with observation and reward normalisation by SB3's
``VecNormalize``. PPO's last policy is often not its best (on Hopper it swings between
hopping and standing), so training evaluates the deterministic policy every
``eval_every`` steps and keeps the best one. The
InvertedPendulum teacher uses a fast setting of our own (rollouts of 512 steps, 10 epochs,
learning rate 10^-3) that balances the pole for all 1000 steps within about 10^4 steps.

Demonstrations are recorded with the deterministic policy (the mean action), on raw
observations: the teacher normalises its own input with the statistics it was trained with.
"""

from __future__ import annotations

import io
import json
import pickle
import zipfile
import zlib
from collections.abc import Callable, Iterator
from contextlib import closing
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from itertools import islice
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from iil_studio.demonstrations import DemonstrationError, Demonstrations
from iil_studio.provenance import code_provenance
from iil_studio.symbolic.files import replace_file
from iil_studio.tasks import get_task

if TYPE_CHECKING:
    from stable_baselines3 import PPO
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.vec_env import VecNormalize


@dataclass(frozen=True)
class TeacherConfig:
    """PPO hyper-parameters of a teacher; defaults are Stable-Baselines3's PPO defaults.

    :param n_steps: environment steps per rollout.
    :param batch_size: minibatch size of the PPO update.
    :param n_epochs: passes over each rollout.
    :param learning_rate: Adam learning rate (constant).
    :param gamma: discount factor (also used by the reward normaliser).
    :param gae_lambda: GAE λ.
    :param clip_range: PPO clipping ε.
    :param ent_coef: entropy bonus weight.
    :param vf_coef: value-loss weight.
    :param max_grad_norm: gradient-norm clip.
    :param net_arch: hidden sizes of the actor and of the critic (separate networks).
    :param activation: ``"tanh"`` or ``"relu"``.
    :param log_std_init: initial log standard deviation of the Gaussian policy.
    :param ortho_init: orthogonal weight initialisation.
    :param normalize: wrap the training env in ``VecNormalize`` (observations and rewards).
    """

    n_steps: int = 2048
    batch_size: int = 64
    n_epochs: int = 10
    learning_rate: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    net_arch: tuple[int, ...] = (64, 64)
    activation: Literal["tanh", "relu"] = "tanh"
    log_std_init: float = 0.0
    ortho_init: bool = True
    normalize: bool = True

    def ppo_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``stable_baselines3.PPO`` for this configuration."""
        from torch import nn

        activation = {"tanh": nn.Tanh, "relu": nn.ReLU}[self.activation]
        arch = list(self.net_arch)
        return {
            "n_steps": self.n_steps, "batch_size": self.batch_size, "n_epochs": self.n_epochs,
            "learning_rate": self.learning_rate, "gamma": self.gamma, "gae_lambda": self.gae_lambda,
            "clip_range": self.clip_range, "ent_coef": self.ent_coef, "vf_coef": self.vf_coef,
            "max_grad_norm": self.max_grad_norm,
            "policy_kwargs": {"net_arch": {"pi": arch, "vf": list(arch)}, "activation_fn": activation,
                              "log_std_init": self.log_std_init, "ortho_init": self.ortho_init},
        }


_ZOO_RELU = {"net_arch": (256, 256), "activation": "relu", "log_std_init": -2.0, "ortho_init": False}

#: Teacher hyper-parameters per base environment.
TEACHER_CONFIGS: dict[str, TeacherConfig] = {
    # The zoo's Hopper settings (gamma 0.999) learned only to stand here (return 1008 after
    # 10^6 steps); SB3's defaults hop (see the README for the shipped teacher's return).
    "Hopper-v5": TeacherConfig(),
    "HalfCheetah-v5": TeacherConfig(
        n_steps=512, batch_size=64, n_epochs=20, learning_rate=2.0633e-05, gamma=0.98, gae_lambda=0.92,
        clip_range=0.1, ent_coef=0.000401762, vf_coef=0.58096, max_grad_norm=0.8, **_ZOO_RELU),
    "Walker2d-v5": TeacherConfig(
        n_steps=512, batch_size=32, n_epochs=20, learning_rate=5.05041e-05, gamma=0.99, gae_lambda=0.95,
        clip_range=0.1, ent_coef=0.000585045, vf_coef=0.871923, max_grad_norm=1.0),
    # SB3's defaults (the zoo's untuned Ant-v3 entry) gave a teacher of return 477 ± 236 here;
    # the zoo's AntBulletEnv-v0 settings (one env instead of 16, no gSDE) gave 2294 ± 663.
    "Ant-v5": TeacherConfig(
        n_steps=512, batch_size=128, n_epochs=20, learning_rate=3e-5, gamma=0.99, gae_lambda=0.9,
        clip_range=0.4, **_ZOO_RELU),
    "InvertedPendulum-v5": TeacherConfig(n_steps=512, batch_size=64, n_epochs=10, learning_rate=1e-3, gae_lambda=0.9),
}


def teacher_config(env_id: str) -> TeacherConfig:
    """The teacher hyper-parameters of ``env_id`` (a sparse variant uses its base env's)."""
    return TEACHER_CONFIGS[get_task(env_id).base_env]


@dataclass
class Teacher:
    """A trained policy and the observation statistics it normalises its input with.

    :param model: the Stable-Baselines3 model (PPO for the teachers this tool trains).
    :param env_id: the dense Gymnasium environment it was trained on.
    :param normalizer: the ``VecNormalize`` of training (frozen), or ``None``.
    :param config: the hyper-parameters it was trained with, when known.
    :param selected_step: the training step of the kept policy, when the best was kept.
    :param evaluations: (step, mean deterministic return) of each evaluation in training.
    """

    model: BaseAlgorithm
    env_id: str
    normalizer: VecNormalize | None = None
    config: TeacherConfig | None = None
    selected_step: int | None = None
    evaluations: list[tuple[int, float]] | None = None

    @property
    def steps_trained(self) -> int:
        """Environment steps the policy has been trained for."""
        return int(self.model.num_timesteps)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The deterministic action (the policy mean, clipped to the action bounds) for a raw observation."""
        if self.normalizer is not None:
            obs = self.normalizer.normalize_obs(obs)
        action, _ = self.model.predict(obs, deterministic=True)
        return np.asarray(action, dtype=np.float32)

    def save(self, folder: str | Path) -> list[Path]:
        """Write ``<env>-teacher.zip`` (SB3) and, if it normalises, ``<env>-teacher-vecnormalize.pkl``
        (:func:`teacher_files`), each replaced atomically; returns the paths written."""
        zip_path, pkl_path = teacher_files(folder, self.env_id)
        model = io.BytesIO()
        self.model.save(model)
        contents = {zip_path: model.getvalue()}
        if self.normalizer is not None:
            # The bytes VecNormalize.save writes, which opens the file in place instead.
            contents[pkl_path] = pickle.dumps(self.normalizer)
        for path, data in contents.items():
            replace_file(path, data, DemonstrationError)
        return list(contents)


def teacher_files(folder: str | Path, env_id: str) -> tuple[Path, Path]:
    """The model ``.zip`` and observation statistics ``.pkl`` that :meth:`Teacher.save` writes in ``folder``."""
    zip_path = Path(folder) / f"{env_id}-teacher.zip"
    return zip_path, _normalizer_path(zip_path)


def _normalizer_path(zip_path: Path) -> Path:
    return zip_path.with_name(f"{zip_path.stem}-vecnormalize.pkl")


def train_teacher(env_id: str, steps: int | None = None, seed: int = 0, config: TeacherConfig | None = None,
                  progress_bar: bool = True, eval_every: int | None = None, eval_episodes: int = 5,
                  log: Callable[[str], None] | None = None) -> Teacher:
    """Train a PPO teacher on the dense base environment of ``env_id``.

    :param env_id: a task id; a sparse variant trains on its base environment.
    :param steps: environment steps (default: the task's ``teacher_steps``).
    :param seed: seeds the environment, PyTorch and the policy.
    :param config: hyper-parameters (default :func:`teacher_config`).
    :param progress_bar: show SB3's progress bar.
    :param eval_every: every this many steps (and at the end), evaluate the deterministic
        policy over ``eval_episodes`` episodes and return the best one seen rather than the
        last (``None`` or 0: the last; negative raises ``ValueError``).
    :param eval_episodes: episodes per evaluation.
    :param log: receives one line per evaluation.
    """
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    spec = get_task(env_id)
    steps = spec.teacher_steps if steps is None else steps
    if steps < 1:
        raise ValueError(f"steps must be positive, got {steps}")
    if eval_every is not None and eval_every < 0:
        raise ValueError(f"eval_every must be 0 or more steps, got {eval_every}")
    config = config or TEACHER_CONFIGS[spec.base_env]
    venv = make_vec_env(spec.base_env, n_envs=1, seed=seed)
    normalizer = VecNormalize(venv, gamma=config.gamma) if config.normalize else None
    model = PPO("MlpPolicy", normalizer or venv, seed=seed, device="cpu", verbose=0, **config.ppo_kwargs())
    keep = _KeepBest(spec.base_env, eval_every, eval_episodes, seed, log) if eval_every else None
    model.learn(total_timesteps=steps, progress_bar=progress_bar, callback=keep)
    if normalizer is not None:
        normalizer.training = False
        normalizer.norm_reward = False
    if keep is None:
        return Teacher(model, spec.base_env, normalizer, config)
    keep.restore(model, normalizer)
    return Teacher(model, spec.base_env, normalizer, config, keep.best_step, keep.history)


class _KeepBest(BaseCallback):
    """Every ``every`` steps, evaluate the deterministic policy and keep the best one seen.

    PPO on Hopper swings between hopping and merely standing (the healthy reward pays for
    both), so the final policy is often not the best one the run produced. Evaluating
    with the training normaliser's current statistics matches how :meth:`Teacher.act`
    will use them.
    """

    def __init__(self, env_id: str, every: int, episodes: int, seed: int,
                 log: Callable[[str], None] | None = None) -> None:
        super().__init__()
        self.env_id, self.every, self.episodes, self.seed, self.log = env_id, every, episodes, seed, log
        self.best_return = -np.inf
        self.best_step = 0
        self.history: list[tuple[int, float]] = []
        self._next = every
        self._best: dict[str, Any] | None = None

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            self._next += self.every
            self._evaluate()
        return True

    def _on_training_end(self) -> None:
        if not self.history or self.history[-1][0] != self.num_timesteps:
            self._evaluate()

    def _evaluate(self) -> None:
        import copy

        normalizer = self.model.get_vec_normalize_env()
        frozen = None
        if normalizer is not None:
            frozen = copy.deepcopy(normalizer)
            frozen.training, frozen.norm_reward = False, False
        returns = evaluate_teacher(Teacher(self.model, self.env_id, frozen), self.episodes, self.seed + 10_000)
        mean = float(np.mean(returns))
        self.history.append((int(self.num_timesteps), mean))
        if self.log is not None:
            self.log(f"step {self.num_timesteps}: deterministic return {mean:.1f} over {self.episodes} episodes"
                     f" (best {max(mean, self.best_return):.1f})")
        if mean > self.best_return:
            self.best_return, self.best_step = mean, int(self.num_timesteps)
            self._best = {"policy": copy.deepcopy(self.model.policy.state_dict()),
                          "obs_rms": copy.deepcopy(normalizer.obs_rms) if normalizer is not None else None}

    def restore(self, model: PPO, normalizer: VecNormalize | None) -> None:
        """Put the best policy (and the statistics it was evaluated with) into ``model``."""
        if self._best is None:
            return
        model.policy.load_state_dict(self._best["policy"])
        if normalizer is not None and self._best["obs_rms"] is not None:
            normalizer.obs_rms = self._best["obs_rms"]


#: The algorithm that loads a teacher, by the module of its policy class (which SB3 writes
#: in the zip's ``data``). DDPG uses TD3's policies; PPO, A2C and sb3-contrib's TRPO share
#: ``ActorCriticPolicy`` and are told apart by their own hyper-parameters (:func:`_teacher_class`).
TEACHER_ALGORITHMS = {
    "stable_baselines3.common.policies": ("stable_baselines3", "PPO"),
    "stable_baselines3.ppo.policies": ("stable_baselines3", "PPO"),
    "stable_baselines3.sac.policies": ("stable_baselines3", "SAC"),
    "stable_baselines3.td3.policies": ("stable_baselines3", "TD3"),
    "sb3_contrib.tqc.policies": ("sb3_contrib", "TQC"),
}


def _teacher_class(path: Path) -> type:
    """The SB3 class that loads the model at ``path``, from its policy's module."""
    import importlib

    try:
        with zipfile.ZipFile(path) as z:
            data = json.loads(z.read("data"))
        policy = data.get("policy_class", {})
    except (zipfile.BadZipFile, zlib.error, KeyError, ValueError, OSError, AttributeError) as exc:
        raise DemonstrationError(f"{path}: not a Stable-Baselines3 model file ({exc})") from None
    module = policy.get("__module__") if isinstance(policy, dict) else None
    if module not in TEACHER_ALGORITHMS:
        raise DemonstrationError(f"{path}: a policy of {module or 'an unknown module'}; a teacher is a model of "
                                 "PPO, A2C, TRPO, SAC, TD3, DDPG or TQC")
    package, name = TEACHER_ALGORITHMS[module]
    if module == "stable_baselines3.common.policies":
        package, name = ("sb3_contrib", "TRPO") if "cg_max_steps" in data else (
            ("stable_baselines3", "PPO") if "clip_range" in data else ("stable_baselines3", "A2C"))
    elif name == "TD3" and data.get("policy_delay") == 1 and data.get("target_noise_clip") == 0.0:
        name = "DDPG"  # how DDPG's constructor sets up TD3
    return getattr(importlib.import_module(package), name)


def load_teacher(path: str | Path, env_id: str, *, stats: str | Path | None = None,
                 raw_observations: bool = False) -> Teacher:
    """Load a teacher: a Stable-Baselines3 model (PPO, A2C, TRPO, SAC, TD3, DDPG or TQC, told
    apart by its policy) and the ``VecNormalize`` statistics it normalises its observations
    with. The statistics are required unless ``raw_observations`` says the teacher was
    trained on raw observations: the zip does not say whether it normalises, and a policy
    without its statistics would silently act on unscaled observations. SB3 files hold
    pickled objects: load only teachers you trust.

    :param path: the model's ``.zip`` (:meth:`Teacher.save` writes one).
    :param env_id: the task it acts in; its spaces must match the model's.
    :param stats: the statistics file (default: ``<zip stem>-vecnormalize.pkl`` beside the zip,
        as :meth:`Teacher.save` writes it).
    :param raw_observations: the teacher takes raw observations; no statistics are read.
    :raises DemonstrationError: naming the file, for a missing, foreign or damaged model or
        statistics file, or one made for other spaces.
    """
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    path = Path(path)
    base = get_task(env_id).base_env
    if raw_observations and stats is not None:
        raise DemonstrationError("give either the teacher's observation statistics or raw observations, not both")
    if not path.is_file():
        raise DemonstrationError(f"{path}: {'is a folder, not a teacher file' if path.is_dir() else 'no such teacher file'}")
    algorithm = _teacher_class(path)
    try:  # SB3 asserts that the zip holds its "data" member
        model = algorithm.load(path, device="cpu")
    except (zipfile.BadZipFile, zlib.error, KeyError, ValueError, RuntimeError, EOFError, OSError, AssertionError,
            TypeError) as exc:
        raise DemonstrationError(f"{path}: not a readable Stable-Baselines3 {algorithm.__name__} file ({exc})") from None
    env = gym.make(base)
    try:
        for what, mine, theirs in (("observation", env.observation_space, model.observation_space),
                                   ("action", env.action_space, model.action_space)):
            if mine.shape != theirs.shape:
                raise DemonstrationError(f"{path}: the teacher's {what} space has shape {theirs.shape}, "
                                         f"{base}'s has {mine.shape}")
    finally:
        env.close()
    if raw_observations:
        return Teacher(model, base)
    stats = _normalizer_path(path) if stats is None else Path(stats)
    if not stats.is_file():
        raise DemonstrationError(f"{path}: its observation statistics {stats} are missing; the teacher normalises "
                                 "its input with them (keep the .pkl that was saved beside the .zip; a teacher trained "
                                 "on raw observations loads with raw_observations=True, --teacher-raw-observations)")
    venv = DummyVecEnv([lambda: gym.make(base)])
    try:
        normalizer = VecNormalize.load(str(stats), venv)
    except AssertionError as exc:  # SB3 asserts that the spaces agree
        venv.close()
        raise DemonstrationError(f"{stats}: not observation statistics for {base} ({exc})") from None
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError, KeyError, TypeError,
            ValueError, OSError) as exc:
        venv.close()
        raise DemonstrationError(f"{stats}: not a readable VecNormalize statistics file ({exc})") from None
    normalizer.training = False
    normalizer.norm_reward = False
    return Teacher(model, base, normalizer)


@dataclass
class _Step:
    obs: np.ndarray
    act: np.ndarray
    reward: float
    next_obs: np.ndarray
    terminated: bool
    truncated: bool


def _steps(teacher: Teacher, seed: int) -> Iterator[_Step]:
    """Endless transitions of the deterministic teacher, resetting after each episode."""
    env = gym.make(teacher.env_id)
    try:
        obs, _ = env.reset(seed=seed)
        while True:
            act = teacher.act(obs)
            nxt, reward, terminated, truncated, _ = env.step(act)
            yield _Step(obs, act, float(reward), nxt, bool(terminated), bool(truncated))
            obs = env.reset()[0] if terminated or truncated else nxt
    finally:
        env.close()


def evaluate_teacher(teacher: Teacher, episodes: int = 10, seed: int = 1) -> list[float]:
    """Returns of ``episodes`` full episodes of the deterministic teacher in its dense env."""
    if episodes < 1:
        raise ValueError(f"episodes must be positive, got {episodes}")
    returns: list[float] = []
    total = 0.0
    with closing(_steps(teacher, seed)) as steps:
        while len(returns) < episodes:
            step = next(steps)
            total += step.reward
            if step.terminated or step.truncated:
                returns.append(total)
                total = 0.0
    return returns


def record_demonstrations(teacher: Teacher, transitions: int = 10_000, seed: int = 0, eval_episodes: int = 10,
                          task: str | None = None) -> Demonstrations:
    """Record ``transitions`` steps of the deterministic teacher and evaluate it.

    Recording starts from ``env.reset(seed=seed)``; the evaluation episodes run from
    ``seed + 1``. The metadata holds ``env_id``, ``task``, ``obs_names``, ``act_names``,
    ``n_transitions``, ``episodes`` (started in the recording), ``complete_episodes``,
    ``teacher_mean_return`` and ``teacher_std_return`` over ``teacher_eval_episodes``,
    ``teacher_algorithm``, ``teacher_hyperparameters`` (when known), ``steps_trained``,
    ``teacher_selected_step`` and ``teacher_training_evaluations`` (when the best policy was kept),
    ``seed``, ``date`` (UTC) and ``versions``.

    :param teacher: the policy to record.
    :param transitions: number of transitions M.
    :param seed: seed of the first reset.
    :param eval_episodes: episodes of the return evaluation.
    :param task: the task id asked for, kept in the metadata (default: the teacher's env).
    """
    if transitions < 1:
        raise ValueError(f"transitions must be positive, got {transitions}")
    spec = get_task(teacher.env_id)
    with closing(_steps(teacher, seed)) as stream:
        steps = list(islice(stream, transitions))
    done = np.array([st.terminated or st.truncated for st in steps])
    returns = evaluate_teacher(teacher, eval_episodes, seed + 1)
    complete = int(done.sum())
    algorithm = type(teacher.model)
    package = algorithm.__module__.split(".")[0].replace("_", "-")  # stable-baselines3 or sb3-contrib
    meta: dict[str, Any] = {
        "env_id": spec.base_env,
        "task": task or spec.base_env,
        "obs_names": list(spec.obs_names),
        "act_names": list(spec.act_names),
        "n_transitions": transitions,
        "episodes": complete + (0 if done[-1] else 1),
        "complete_episodes": complete,
        "teacher_mean_return": float(np.mean(returns)),
        "teacher_std_return": float(np.std(returns)),
        "teacher_eval_episodes": eval_episodes,
        "teacher_algorithm": f"{algorithm.__name__} ({package}), deterministic actions",
        "teacher_hyperparameters": asdict(teacher.config) if teacher.config else None,
        "steps_trained": teacher.steps_trained,
        "teacher_selected_step": teacher.selected_step,
        "teacher_training_evaluations": teacher.evaluations,
        "seed": seed,
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "versions": code_provenance(),
    }
    # The JSON round trip turns tuples into lists, so a loaded file compares equal.
    return Demonstrations(
        obs=np.array([st.obs for st in steps]), act=np.array([st.act for st in steps]),
        next_obs=np.array([st.next_obs for st in steps]), done=done,
        terminated=np.array([st.terminated for st in steps]), rewards=np.array([st.reward for st in steps]),
        metadata=json.loads(json.dumps(meta)), source=f"teacher on {spec.base_env}",
    )
