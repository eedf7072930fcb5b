"""The MuJoCo tasks iIL Studio knows, with human names for their inputs.

A reward tree reads ``greater_than(torso_height, 1.2)`` rather than
``greater_than(s0, 1.2)`` because every task names each entry of its observation and
action (names follow the Gymnasium v5 documentation of each environment).
"""

from __future__ import annotations

from iil_studio.symbolic.errors import RewardError
from iil_studio.symbolic.tree import InputSpace

#: (observation names, action names) per Gymnasium environment id.
TASK_INPUTS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "Hopper-v5": (
        (
            "torso_height", "torso_angle", "thigh_angle", "leg_angle", "foot_angle",
            "forward_velocity", "vertical_velocity", "torso_angular_velocity",
            "thigh_angular_velocity", "leg_angular_velocity", "foot_angular_velocity",
        ),
        ("thigh_torque", "leg_torque", "foot_torque"),
    ),
}


def task_inputs(env_id: str) -> InputSpace:
    """The named inputs (observation entries, then action entries) of ``env_id``."""
    try:
        obs, act = TASK_INPUTS[env_id]
    except KeyError:
        raise RewardError(f"unknown task {env_id!r}; known tasks: {', '.join(TASK_INPUTS)}") from None
    return InputSpace(obs + act)
