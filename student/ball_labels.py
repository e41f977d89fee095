"""The ball labels of a shifted frame: what the student should read from a translated image.

Training translates each frame by up to ``max_shift`` pixels (``training.augment_images``).
Left alone, the ball labels then disagree with the picture: at 64 px and the hand
camera's 80 deg fovy one pixel is 1.5 deg, so a 4 px shift moves a ball 2 m away by
0.2 m in what the image says. ``ShiftedLabels`` re-aims them instead: the ball keeps its
distance from the camera, and its direction moves with its pixel. The camera's
orientation in the base frame comes from the arm's joint angles (the student's state)
through ``mjx.kinematics`` and ``mjx.camlight`` on the robot with its base at the origin.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from pentapede import model
from pentapede.env import BALL_SIZE, privileged_slices

# The 18 joint angles' columns in the student's state (obs["state"]: privileged after the ball)
JOINT_POS = slice(
    privileged_slices()["joint_pos"].start - BALL_SIZE,
    privileged_slices()["joint_pos"].stop - BALL_SIZE,
)


class ShiftedLabels:
    """``labels(ball [B, 7], state [B, S], shift [B, 2]) -> ball [B, 7]`` for frames
    ``height`` px high (square pixels) whose content moved by ``shift`` = (rows, columns) px: a
    feature at pixel (r, c) of the frame is at (r - shift[0], c - shift[1]) after it."""

    def __init__(self, height: int):
        m = model.load_model(obstacles=False)
        self._mjx = mjx.put_model(m)
        self._cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, model.CAMERA)
        self._data0 = mjx.make_data(self._mjx)
        self._qpos0 = jnp.zeros(m.nq).at[3].set(1.0)  # the base at the origin, unrotated
        fovy = math.radians(float(m.cam_fovy[self._cam]))
        self.focal = (height / 2) / math.tan(fovy / 2)  # px, square pixels

    def camera_rotation(self, joint_pos: jax.Array) -> jax.Array:
        """Camera -> base rotations [B, 3, 3] (columns: the camera's axes) of arm poses."""

        def one(q):
            data = self._data0.replace(qpos=self._qpos0.at[7:25].set(q))
            data = mjx.camlight(self._mjx, mjx.kinematics(self._mjx, data))
            return data.cam_xmat[self._cam].reshape(3, 3)

        return jax.vmap(one)(joint_pos)

    def __call__(self, ball: jax.Array, state: jax.Array, shift: jax.Array) -> jax.Array:
        rot = self.camera_rotation(state[:, JOINT_POS])
        alpha, from_camera, from_base = ball[:, :1], ball[:, 1:4], ball[:, 4:7]
        local = jnp.einsum("bji,bj->bi", rot, from_camera)  # base -> camera frame
        depth = -local[:, 2]  # a camera looks along its -z; > 0 for a ball in its cone
        ok = depth > 1e-3
        safe = jnp.where(ok, depth, 1.0)
        # Image coordinates: u right, v up, px from the centre; rows grow downwards.
        u = self.focal * local[:, 0] / safe - shift[:, 1]
        v = self.focal * local[:, 1] / safe + shift[:, 0]
        aim = jnp.stack([u / self.focal, v / self.focal, -jnp.ones_like(u)], axis=-1)
        aim = aim / jnp.linalg.norm(aim, axis=-1, keepdims=True)
        moved = aim * jnp.linalg.norm(local, axis=-1, keepdims=True)
        moved = jnp.where(ok[:, None], moved, local)
        new_from_camera = jnp.einsum("bij,bj->bi", rot, moved)
        new_from_base = from_base + (new_from_camera - from_camera)
        visible = alpha > 0.5  # labels of an unseen ball are zeros and stay so
        return jnp.concatenate(
            [
                alpha,
                jnp.where(visible, new_from_camera, from_camera),
                jnp.where(visible, new_from_base, from_base),
            ],
            axis=-1,
        )
