"""The student's ball labels: what its own frame shows, and where a shifted frame shows it.

Two labels of "the ball is seen" live in this project, and they differ:
  - the teacher's alpha (``obs["privileged"][0]``, the env's ``in_view``): eq. 1 of the
    report, the ball's centre within fov / 2 of the camera axis (a cone), and with
    occlusion on no trunk near the line of sight. It stays as the report defines it.
  - the student's ``in_picture``: at least ``MIN_BALL_PIXELS`` pixels of its frame show
    the ball, counted in the ray camera's segmentation of that frame (its looks
    included: mount, field of view). The frame is a square 80 x 80 deg, so its corners
    reach 49.9 deg off axis where the cone stops at 40; the robot's own body hides the
    ball from the camera, and eq. 1 models neither.
The student is taught ``in_picture`` and, where it holds, the true ball - camera and ball -
base (base frame, m); elsewhere 0 (``picture_labels``). A dataset row keeps the truth
unmasked (``ball_truth``: the eq. 1 alpha, ball - camera, ball - base) and the ball's
pixels (``ball_mask``, bits packed along the rows), so that training labels its
augmented frames from what they show (``translate`` then ``mask_pixels``).

Why 4 pixels (``MIN_BALL_PIXELS``), at the student's 64 x 64 (focal 38.1 px): the 0.1 m
ball covers about 45.6 / d^2 px at d m, so 4 px is a 2 x 2 blob, seen out to 3.4 m
head-on; the labels of MuJoCo's OpenGL segmentation and the ray camera's then agree in
all but 1 of 410 random states that show the ball (their counts differ by up to 5 px, 0.4
px on average: edges; ``benchmarks/check_raycam.py``, ``tests/test_ball_labels.py``), and a
blob of 1-3 px is one the sensor noise and colour draws of image randomization can make
or unmake. The count is of the student's pixels whatever its resolution: a larger frame
sees the ball further.

``ShiftedLabels`` re-aims the displacement labels of a frame translated by the training
augmentation (``training.augment_images``): the ball keeps its distance from the camera
and its direction moves with its pixel. The camera's orientation in the base frame comes
from the arm's joint angles (the student's state) through ``mjx.kinematics`` and
``mjx.camlight`` on the robot with its base at the origin.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco

from pentapede import model
from pentapede.camera.ray_camera import RayCamera
from pentapede.camera.settings import render_model
from pentapede.observations import BALL_SIZE, state_slices
from pentapede.quiet_mjx import mjx

MIN_BALL_PIXELS = 4  # the student sees the ball where its frame shows at least this many
DISTANCE_BINS = (1.0, 2.0)  # m, camera to ball: the ball error's bins (< 1, 1-2, > 2 m)
BIN_NAMES = ("under_1m", "1_to_2m", "over_2m")
# What the student's figures mean (every eval JSON's provenance carries it).
LABELS = {
    "in_picture": (
        f"at least {MIN_BALL_PIXELS} pixels of the student's frame show the ball, in the ray "
        "camera's segmentation of that frame (its looks included)"
    ),
    "ball_error": (
        "|predicted - true ball - base| (base frame, m) over alive steps with the ball in "
        "the picture, RMS; also in camera-ball distance bins < 1 m, 1-2 m, > 2 m"
    ),
}

# The 18 joint angles' columns in the student's state (obs["state"]: privileged after the ball)
JOINT_POS = state_slices()["joint_pos"]


def pack_mask(mask: jax.Array) -> jax.Array:
    """bool [..., H, W] -> uint8 [..., H, ceil(W / 8)]: bits along each row, first pixel in
    the high bit (``numpy.packbits``' order)."""
    w = mask.shape[-1]
    pad = -w % 8
    bits = jnp.pad(mask.astype(jnp.uint8), [(0, 0)] * (mask.ndim - 1) + [(0, pad)])
    bits = bits.reshape(*mask.shape[:-1], -1, 8)
    weights = jnp.array([128, 64, 32, 16, 8, 4, 2, 1], jnp.uint8)
    return jnp.sum(bits * weights, axis=-1, dtype=jnp.uint8)


def unpack_mask(packed: jax.Array, width: int) -> jax.Array:
    """uint8 [..., H, ceil(W / 8)] -> bool [..., H, W] (``pack_mask``'s inverse)."""
    shifts = jnp.arange(7, -1, -1, dtype=jnp.uint8)
    bits = (packed[..., None] >> shifts) & 1
    return bits.reshape(*packed.shape[:-1], -1)[..., :width].astype(bool)


def mask_pixels(mask: jax.Array) -> jax.Array:
    """int32 [...] pixels set in bool masks [..., H, W]."""
    return jnp.sum(mask, axis=(-2, -1), dtype=jnp.int32)


def picture_labels(ball: jax.Array, pixels: jax.Array) -> jax.Array:
    """The student's targets [B, 7]: in_picture (``pixels`` >= MIN_BALL_PIXELS), then the
    true ball - camera and ball - base of ``ball`` [B, 7] where it holds, else 0."""
    seen = (pixels >= MIN_BALL_PIXELS).astype(ball.dtype)[:, None]
    return jnp.concatenate([seen, seen * ball[:, 1:BALL_SIZE]], axis=-1)


class BallPictures:
    """The ball's truth and its pixels in the student's frames, jittable, from ``camera`` (a
    ``RayCamera`` of the env's model as the GL renderer sets it up; with image
    randomization, the randomizer's).

    ``truth(data)`` -> [B, 7] (``ball_truth`` of each env), ``mask(seg)`` -> packed ball
    masks [B, H, ceil(W / 8)] of geom ids [B, H, W], ``of(data, looks)`` -> (truth, packed
    mask) from a segmentation of its own (for frames another renderer draws).
    """

    def __init__(self, env, camera: RayCamera):
        self.env, self.camera = env, camera
        m = env.mj_model
        self.ball_geom = int(m.geom(model.BALL).id)
        self._base = int(m.body("base").id)

    @classmethod
    def for_env(cls, env, height: int, width: int) -> BallPictures:
        """With a plain ``RayCamera`` of the env's hand camera (no randomization)."""
        camera = RayCamera(render_model(env.mj_model, width, height), height, width)
        return cls(env, camera)

    def ball_truth(self, data) -> jax.Array:
        """[7] of one env: the eq. 1 alpha (the env's, occlusion included), ball - camera and
        ball - base (base frame, m), never masked: ``obs["privileged"][:7]`` where alpha is 1."""
        cam_pos, _, ball, alpha, _ = self.env.ball_view(data)
        rot = data.xmat[self._base].reshape(3, 3)  # base -> world
        base_pos = data.xpos[self._base]
        return jnp.concatenate([alpha[None], (ball - cam_pos) @ rot, (ball - base_pos) @ rot])

    def truth(self, data) -> jax.Array:
        return jax.vmap(self.ball_truth)(data)

    def mask(self, seg: jax.Array) -> jax.Array:
        return pack_mask(seg == self.ball_geom)

    def of(self, data, looks=None) -> tuple[jax.Array, jax.Array]:
        return self.truth(data), self.mask(self.camera.segment_batch(data, looks=looks))


class ShiftedLabels:
    """``labels(ball [B, 7], state [B, S], shift [B, 2]) -> ball [B, 7]`` for frames
    ``height`` px high (square pixels) whose content moved by ``shift`` = (rows, columns) px: a
    feature at pixel (r, c) of the frame is at (r - shift[0], c - shift[1]) after it. The
    displacements are re-aimed (column 0 is kept: visibility is the shifted frame's count)."""

    def __init__(self, height: int):
        m = model.load_model(obstacles=False)
        self._mjx = mjx.put_model(m)
        self._cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, model.CAMERA)
        self._data0 = mjx.make_data(self._mjx)
        self._joints = jnp.asarray(model.qpos_indices(m))
        root = int(m.jnt_qposadr[m.body("base").jntadr[0]])
        self._qpos0 = jnp.zeros(m.nq).at[root + 3].set(1.0)  # base at the origin, unrotated
        fovy = math.radians(float(m.cam_fovy[self._cam]))
        self.focal = (height / 2) / math.tan(fovy / 2)  # px, square pixels

    def camera_rotation(self, joint_pos: jax.Array) -> jax.Array:
        """Camera -> base rotations [B, 3, 3] (columns: the camera's axes) of arm poses."""

        def one(q):
            data = self._data0.replace(qpos=self._qpos0.at[self._joints].set(q))
            data = mjx.camlight(self._mjx, mjx.kinematics(self._mjx, data))
            return data.cam_xmat[self._cam].reshape(3, 3)

        return jax.vmap(one)(joint_pos)

    def __call__(self, ball: jax.Array, state: jax.Array, shift: jax.Array) -> jax.Array:
        rot = self.camera_rotation(state[:, JOINT_POS])
        alpha, from_camera, from_base = ball[:, :1], ball[:, 1:4], ball[:, 4:7]
        local = jnp.einsum("bji,bj->bi", rot, from_camera)  # base -> camera frame
        depth = -local[:, 2]  # a camera looks along its -z; > 0 for a ball ahead of it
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
        return jnp.concatenate([alpha, new_from_camera, new_from_base], axis=-1)
