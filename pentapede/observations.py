"""The observation's layout: the privileged blocks, their widths and slices, and the index sets
cut from them (the student's state, proprioception, the ROA teacher's state without the base's
linear velocity). Plain numpy: what a reader of an observation needs, without the env."""

from __future__ import annotations

import numpy as np

from pentapede import model

# Privileged observation blocks, in order: (name, width). All vectors in the base frame.
PRIVILEGED_BLOCKS = (
    ("alpha", 1),  # 1 if the ball is in the camera's cone (eq. 1), else 0
    ("ball_from_camera", 3),  # ball - camera, m (0 when alpha = 0)
    ("ball_from_base", 3),  # ball - base, m (0 when alpha = 0)
    ("trees_from_base", 3 * model.NUM_TREES),  # tree i - base, m (0 without obstacles)
    ("prev_action", 18),  # last clipped action in [-1, 1]
    ("base_linvel", 3),  # m/s
    ("base_angvel", 3),  # rad/s
    ("gravity", 3),  # projected gravity, unit vector
    ("joint_pos", 18),  # rad
    ("joint_vel", 18),  # rad/s
)
PRIVILEGED_SIZE = sum(w for _, w in PRIVILEGED_BLOCKS)  # 100
BALL_SIZE = 7  # alpha + the two ball displacements: what the student must see for itself


def privileged_slices() -> dict[str, slice]:
    """Name -> slice of each block in ``obs["privileged"]``."""
    out, start = {}, 0
    for name, width in PRIVILEGED_BLOCKS:
        out[name] = slice(start, start + width)
        start += width
    return out


def state_slices() -> dict[str, slice]:
    """Name -> slice of each block in ``obs["state"]``: the privileged obs after the ball's
    ``BALL_SIZE`` values (the student's state)."""
    return {
        name: slice(s.start - BALL_SIZE, s.stop - BALL_SIZE)
        for name, s in privileged_slices().items()
        if s.start >= BALL_SIZE
    }


# The blocks of obs["state"] that are privileged truth a robot does not measure: the trees'
# positions (a robot finds them in its pixels) and the base's linear velocity (it estimates it).
UNMEASURED = ("trees_from_base", "base_linvel")
# Proprioception, what a robot's joint encoders and IMU measure (and the action it sent):
# obs["proprio_history"] stacks these 60 privileged values. The base's linear velocity is
# left out, as DWBC's proprioception leaves it out: no sensor on the robot measures it.
PROPRIO_BLOCKS = ("prev_action", "base_angvel", "gravity", "joint_pos", "joint_vel")


def _indices(blocks) -> np.ndarray:
    """Indices into obs["privileged"] of ``blocks``, in the privileged order."""
    return np.concatenate(
        [np.arange(s.start, s.stop) for name, s in privileged_slices().items() if name in blocks]
    )


PROPRIO = _indices(PROPRIO_BLOCKS)
# obs["privileged_without_linvel"] (an ROA teacher's state): the privileged values but the
# base's linear velocity, which a robot would have to estimate
WITHOUT_LINVEL = _indices([name for name, _ in PRIVILEGED_BLOCKS if name != "base_linvel"])
