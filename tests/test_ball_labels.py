"""Shifted ball labels (student/ball_labels.py) against what a shifted frame shows.

Random arm poses and base orientations are posed with C MuJoCo, the ball put in the
camera's view, the frame drawn by the ray camera and shifted by ``augment_images``; the
re-aimed label, projected through the simulation's own camera pose, must land on the
shifted frame's red pixels. No physics is compiled.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import pentapede
from pentapede import model as pmodel
from pentapede import camera_setup, raycam, raycheck, render
from pentapede.env import BALL_SIZE, PRIVILEGED_SIZE
from student import ball_labels, training

SIZE = 64


@pytest.fixture(scope="module")
def scenes():
    """(frames [N, 64, 64, 3] uint8, labels [N, 7], states [N, S], MjData copies)."""
    env = pentapede.make_env(obstacles=False)
    m = camera_setup.render_model(env.mj_model, SIZE, SIZE)
    camera = raycam.RayCamera(m, SIZE, SIZE)
    render_fn = jax.jit(camera.render)
    rng = np.random.default_rng(3)
    d = mujoco.MjData(m)
    cam = m.camera(raycam.HAND_CAMERA).id
    base = m.body("base").id
    ball = int(m.body_mocapid[m.body(pmodel.BALL).id])
    lo, hi = m.jnt_range[13:19, 0], m.jnt_range[13:19, 1]  # the arm's hinges (0: free, legs)
    limited = m.jnt_limited[13:19].astype(bool)
    frames, labels, states, datas = [], [], [], []
    while len(frames) < 6:
        mujoco.mj_resetDataKeyframe(m, d, m.keyframe(pmodel.HOME_KEY).id)
        qpos = d.qpos.copy()
        qpos[19:25] = qpos[19:25] + rng.uniform(-0.6, 0.6, 6)
        qpos[19:25] = np.where(limited, np.clip(qpos[19:25], lo, hi), qpos[19:25])
        yaw, tilt = rng.uniform(-np.pi, np.pi), rng.uniform(-0.2, 0.2)
        qpos[3:7] = [np.cos(yaw / 2), tilt, 0.0, np.sin(yaw / 2)]
        qpos[3:7] /= np.linalg.norm(qpos[3:7])
        raycheck.pose(m, d, qpos, d.mocap_pos.copy())
        eye, rot = d.cam_xpos[cam].copy(), d.cam_xmat[cam].reshape(3, 3).copy()
        aim = np.array([rng.uniform(-0.25, 0.25), rng.uniform(-0.25, 0.25), -1.0])
        mocap = d.mocap_pos.copy()
        distance = rng.uniform(0.8, 1.4)
        mocap[ball] = eye + rot @ (aim / np.linalg.norm(aim)) * distance
        frame = np.asarray(render_fn(raycam.poses_of(raycheck.pose(m, d, qpos, mocap))))
        focal = SIZE / 2 / np.tan(np.radians(m.cam_fovy[cam]) / 2)
        disc = np.pi * (focal * pmodel.BALL_RADIUS / distance) ** 2
        if render.red_mask(frame).sum() < 0.8 * disc:  # partly hidden by the robot's hand
            continue
        to_base = d.xmat[base].reshape(3, 3).T
        label = np.concatenate(
            [[1.0], to_base @ (mocap[ball] - eye), to_base @ (mocap[ball] - d.xpos[base])]
        )
        state = np.zeros(PRIVILEGED_SIZE - BALL_SIZE, np.float32)
        state[ball_labels.JOINT_POS] = qpos[7:25]
        frames.append(frame)
        labels.append(label)
        states.append(state)
        datas.append((d.cam_xmat[cam].reshape(3, 3).copy(), d.xmat[base].reshape(3, 3).copy()))
    return np.stack(frames), np.stack(labels).astype(np.float32), np.stack(states), datas


def _pixel(from_camera_base, cam_rot, base_rot, focal):
    """(row, column) of a base-frame ball - camera vector, through the simulation's camera."""
    local = cam_rot.T @ (base_rot @ from_camera_base)
    depth = -local[2]
    return SIZE / 2 - focal * local[1] / depth, SIZE / 2 + focal * local[0] / depth


def _centroid(frame):
    rows, cols = np.nonzero(render.red_mask(frame))
    return rows.mean() + 0.5, cols.mean() + 0.5


def test_shifted_labels_land_on_the_shifted_ball(scenes):
    frames, labels, states, poses = scenes
    labeller = ball_labels.ShiftedLabels(SIZE)
    cfg = training.TrainConfig(brightness=0.0, color=0.0, max_shift=4)
    x = jnp.asarray(frames.astype(np.float32) / 255.0 - 0.5)
    shifted, shift = training.augment_images(jax.random.PRNGKey(7), x, cfg)
    shifted = np.asarray((shifted + 0.5) * 255.0).round().astype(np.uint8)
    assert np.abs(np.asarray(shift)).max() > 0
    moved = np.asarray(labeller(jnp.asarray(labels), jnp.asarray(states), shift))
    for i, (cam_rot, base_rot) in enumerate(poses):
        # As drawn: the label projects onto the ball's pixels (the conventions agree).
        r, c = _pixel(labels[i, 1:4], cam_rot, base_rot, labeller.focal)
        np.testing.assert_allclose((r, c), _centroid(frames[i]), atol=0.8)
        # Shifted: the re-aimed label projects onto the shifted frame's ball.
        r, c = _pixel(moved[i, 1:4], cam_rot, base_rot, labeller.focal)
        np.testing.assert_allclose((r, c), _centroid(shifted[i]), atol=0.8)
        dy, dx = np.asarray(shift[i])
        np.testing.assert_allclose(_centroid(shifted[i]), np.add(_centroid(frames[i]), (-dy, -dx)))
        # The distance and the camera's place in the base frame stay.
        np.testing.assert_allclose(
            np.linalg.norm(moved[i, 1:4]), np.linalg.norm(labels[i, 1:4]), rtol=1e-5
        )
        np.testing.assert_allclose(
            moved[i, 4:7] - moved[i, 1:4], labels[i, 4:7] - labels[i, 1:4], atol=1e-5
        )


def test_unseen_balls_and_zero_shifts_keep_their_labels(scenes):
    _, labels, states, _ = scenes
    labeller = ball_labels.ShiftedLabels(SIZE)
    zero = jnp.zeros((len(labels), 2), jnp.int32)
    np.testing.assert_allclose(labeller(labels, states, zero), labels, atol=1e-5)
    unseen = np.zeros_like(labels)
    shift = jnp.full((len(labels), 2), 3, jnp.int32)
    np.testing.assert_array_equal(labeller(jnp.asarray(unseen), states, shift), unseen)
