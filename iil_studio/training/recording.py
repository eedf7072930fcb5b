"""The session's Rerun recording: what the loop did, replayable in the Rerun viewer.

Entity paths (timeline ``step`` = environment steps of training; rollouts also have
``frame`` = step within the episode)::

    metrics/<name>               scalars per epoch: task_return, augmented_return, R, RMSE,
                                 disagreement, fps, discriminator accuracy, …
    reward/tree                  text document: the current reward version as formula and prefix
    reward/versions              text log: one line per new version (source, R, what changed)
    events                       text log: stages, commands and edits
    rollout/bodies               body positions (points) of the latest snapshot, per frame
    rollout/skeleton             parent–child segments of the bodies, per frame
    rollout/bonus                the tree's value b at each frame
    rollout/explanations/<path>  each explanation channel (node at depth ≤ 3) per frame

Each process writes its own part (``recording/part-NNN.rrd``) under the session's one
recording id, so ``rerun sessions/NAME/recording/*.rrd`` shows the whole session.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from iil_studio.rollouts import Rollout, body_positions

__all__ = ["APPLICATION_ID", "SessionRecording"]

#: The Rerun application id of every iIL Studio recording.
APPLICATION_ID = "iil-studio"


class SessionRecording:
    """A Rerun recording stream saving to one part file.

    :param path: the ``.rrd`` file to write.
    :param recording_id: the session's recording id.
    """

    def __init__(self, path: str | Path, recording_id: str) -> None:
        self.path = Path(path)
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        self.rec.save(str(self.path))

    def _at(self, step: int) -> None:
        self.rec.set_time("step", sequence=int(step))

    def metrics(self, step: int, values: Mapping[str, float | None]) -> None:
        """Log every finite scalar of ``values`` under ``metrics/``."""
        self._at(step)
        for name, v in values.items():
            if isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v):
                self.rec.log(f"metrics/{name}", rr.Scalars(float(v)))

    def reward_version(self, step: int, version: int, source: str, infix: str, prefix: str,
                       summary: str = "") -> None:
        """Log a new reward version: the tree as a document, one line in the version log."""
        self._at(step)
        doc = f"# Reward version {version} ({source})\n\n```\n{infix}\n```\n\nprefix: `{prefix}`\n"
        if summary:
            doc += f"\n{summary}\n"
        self.rec.log("reward/tree", rr.TextDocument(doc, media_type=rr.MediaType.MARKDOWN))
        self.rec.log("reward/versions", rr.TextLog(f"v{version} ({source}) {summary}".strip(), level="INFO"))

    def event(self, step: int, text: str, level: str = "INFO") -> None:
        """Log one line to the event log."""
        self._at(step)
        self.rec.log("events", rr.TextLog(text, level=level))

    def rollout(self, rollout: Rollout, model: Any, bonus: np.ndarray | None = None,
                explanations: np.ndarray | None = None, channel_names: Sequence[str] = ()) -> None:
        """Log a rollout snapshot, one row per frame, as columns (one call per entity).

        :param rollout: the episode.
        :param model: the task's ``mujoco.MjModel`` (for the body positions).
        :param bonus: (T,) the tree's value per frame.
        :param explanations: (C, T) explanation channels per frame.
        :param channel_names: the C channel names (node paths).
        """
        t = rollout.length
        frames = np.arange(t + 1)
        pos = body_positions(model, rollout.qpos)[:, 1:]  # body 0 is the world
        nb = pos.shape[1]
        index = [rr.TimeColumn("frame", sequence=frames), rr.TimeColumn("step", sequence=np.full(t + 1, rollout.step))]
        self.rec.send_columns("rollout/bodies", indexes=index,
                              columns=rr.Points3D.columns(positions=pos.reshape(-1, 3)).partition([nb] * (t + 1)))
        parents = np.asarray(model.body_parentid)[1:] - 1
        pairs = [(i, p) for i, p in enumerate(parents) if p >= 0]
        if pairs:
            child, parent = np.array(pairs).T
            strips = np.stack([pos[:, parent], pos[:, child]], axis=2)  # (T+1, S, 2, 3)
            self.rec.send_columns(
                "rollout/skeleton", indexes=index,
                columns=rr.LineStrips3D.columns(strips=list(strips.reshape(-1, 2, 3))).partition([len(pairs)] * (t + 1)),
            )
        step_index = [rr.TimeColumn("frame", sequence=frames[:t]), rr.TimeColumn("step", sequence=np.full(t, rollout.step))]
        if bonus is not None:
            self.rec.send_columns("rollout/bonus", indexes=step_index, columns=rr.Scalars.columns(scalars=bonus))
        if explanations is not None:
            for name, row in zip(channel_names, explanations):
                self.rec.send_columns(f"rollout/explanations/{name}", indexes=step_index,
                                      columns=rr.Scalars.columns(scalars=row))

    def flush(self) -> None:
        """Write what is buffered to the file."""
        self.rec.flush()

    def close(self) -> None:
        """Flush and close the file."""
        self.rec.flush()
        self.rec.disconnect()
