"""Algorithm 2: the training loop that joins the stages, and the session it leaves on disk.

* :class:`TrainingLoop` runs stages 1–3 on a task with one of the paper's methods, emits
  events and takes commands (swap the reward, pause, resume, stop, checkpoint);
* :class:`Session` is the run's folder under ``sessions/``;
* :class:`SessionRecording` is its Rerun recording.
"""

from iil_studio.training.loop import (
    Checkpoint,
    CheckpointSaved,
    Command,
    CommandFailed,
    Event,
    Finished,
    Metrics,
    NewRewardVersion,
    Pause,
    Resume,
    RolloutSnapshot,
    StageChanged,
    Stop,
    SwapReward,
    TrainConfig,
    TrainingError,
    TrainingLoop,
)
from iil_studio.training.session import RewardVersion, Session, SessionError

__all__ = [
    "Checkpoint",
    "CheckpointSaved",
    "Command",
    "CommandFailed",
    "Event",
    "Finished",
    "Metrics",
    "NewRewardVersion",
    "Pause",
    "Resume",
    "RewardVersion",
    "RolloutSnapshot",
    "Session",
    "SessionError",
    "StageChanged",
    "Stop",
    "SwapReward",
    "TrainConfig",
    "TrainingError",
    "TrainingLoop",
]
