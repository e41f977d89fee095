"""The student's ball labels (student/ball_labels.py) against what its frames show.

Random arm poses and base orientations are posed with C MuJoCo, the ball put in the
camera's view, the frame drawn by the ray camera and shifted by ``augment_images``; the
re-aimed label, projected through the simulation's own camera pose, must land on the
shifted frame's red pixels, and a ball shifted out of the frame loses its label. The
picture labels (ball pixels in the ray camera's segmentation) agree with MuJoCo's OpenGL
segmentation on random states. No physics is compiled.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import pentapede
from pentapede import model as pmodel
from pentapede.camera import crosscheck, ray_camera, ray_inputs, settings
from pentapede.observations import BALL_SIZE, PRIVILEGED_SIZE
from student import ball_labels, training

SIZE = 64


def _views(m, rng):
    """Endless random views (MjData posed, ball aim [3] in the camera frame, distance m):
    the home stand with the arm moved up to 0.6 rad a joint and the base turned, the ball
    put in the hand camera's view, 0.8-1.4 m away. ``aim(i)`` may set the i-th aim."""
    d = mujoco.MjData(m)
    cam = m.camera(settings.HAND_CAMERA).id
    arm_ids = [m.joint(j).id for j in pmodel.ARM_JOINTS]
    arm = pmodel.qpos_indices(m, pmodel.ARM_JOINTS)
    lo, hi = m.jnt_range[arm_ids, 0], m.jnt_range[arm_ids, 1]
    limited = m.jnt_limited[arm_ids].astype(bool)
    root = m.jnt_qposadr[m.body("base").jntadr[0]]  # the free joint: x y z, then w x y z
    quat = slice(root + 3, root + 7)
    while True:
        mujoco.mj_resetDataKeyframe(m, d, m.keyframe(pmodel.HOME_KEY).id)
        qpos = d.qpos.copy()
        qpos[arm] = qpos[arm] + rng.uniform(-0.6, 0.6, 6)
        qpos[arm] = np.where(limited, np.clip(qpos[arm], lo, hi), qpos[arm])
        yaw, tilt = rng.uniform(-np.pi, np.pi), rng.uniform(-0.2, 0.2)
        qpos[quat] = [np.cos(yaw / 2), tilt, 0.0, np.sin(yaw / 2)]
        qpos[quat] /= np.linalg.norm(qpos[quat])
        crosscheck.pose(m, d, qpos, d.mocap_pos.copy())
        eye, rot = d.cam_xpos[cam].copy(), d.cam_xmat[cam].reshape(3, 3).copy()
        aim = np.array([rng.uniform(-0.25, 0.25), rng.uniform(-0.25, 0.25), -1.0])
        distance = rng.uniform(0.8, 1.4)
        yield d, qpos, eye, rot, aim, distance


def _place(m, d, qpos, eye, rot, aim, distance):
    """``d`` posed with the ball ``distance`` m along ``aim`` (camera frame) from ``eye``."""
    mocap = d.mocap_pos.copy()
    mocap[int(m.body_mocapid[m.body(pmodel.BALL).id])] = (
        eye + rot @ (aim / np.linalg.norm(aim)) * distance
    )
    return crosscheck.pose(m, d, qpos, mocap), mocap


@pytest.fixture(scope="module")
def scenes():
    """(frames [N, 64, 64, 3] uint8, labels [N, 7], states [N, S], MjData copies)."""
    env = pentapede.make_env(obstacles=False)
    m = settings.render_model(env.mj_model, SIZE, SIZE)
    camera = ray_camera.RayCamera(m, SIZE, SIZE)
    render_fn = jax.jit(camera.render)
    seg_fn = jax.jit(camera.segment)
    masks = []
    cam = m.camera(settings.HAND_CAMERA).id
    base = m.body("base").id
    ball = int(m.body_mocapid[m.body(pmodel.BALL).id])
    joints = pmodel.qpos_indices(m)
    frames, labels, states, datas = [], [], [], []
    for d, qpos, eye, rot, aim, distance in _views(m, np.random.default_rng(3)):
        if len(frames) == 7:
            break
        if len(frames) == 6:  # the last: its centre past the frame's left edge, a sliver in
            aim[0] = -1.08 * np.tan(np.radians(m.cam_fovy[cam]) / 2)
        d, mocap = _place(m, d, qpos, eye, rot, aim, distance)
        frame = np.asarray(render_fn(ray_inputs.poses_of(d)))
        focal = SIZE / 2 / np.tan(np.radians(m.cam_fovy[cam]) / 2)
        disc = np.pi * (focal * pmodel.BALL_RADIUS / distance) ** 2
        if crosscheck.red_mask(frame).sum() < (0.1 if len(frames) == 6 else 0.8) * disc:
            continue  # partly hidden by the robot's body (test_a_ball_the_body_hides_...)
        to_base = d.xmat[base].reshape(3, 3).T
        label = np.concatenate(
            [[1.0], to_base @ (mocap[ball] - eye), to_base @ (mocap[ball] - d.xpos[base])]
        )
        state = np.zeros(PRIVILEGED_SIZE - BALL_SIZE, np.float32)
        state[ball_labels.JOINT_POS] = qpos[joints]
        frames.append(frame)
        labels.append(label)
        states.append(state)
        datas.append((d.cam_xmat[cam].reshape(3, 3).copy(), d.xmat[base].reshape(3, 3).copy()))
        masks.append(np.asarray(seg_fn(ray_inputs.poses_of(d))) == m.geom(pmodel.BALL).id)
    masks = np.asarray(ball_labels.pack_mask(jnp.asarray(np.stack(masks))))
    labels = np.stack(labels).astype(np.float32)
    return np.stack(frames), labels, np.stack(states), datas, masks


def test_a_ball_the_body_hides_has_the_picture_label_of_what_shows():
    """Balls in the camera's cone, behind the robot's own base or legs (what the scenes
    above skip): the picture label counts only the ball's pixels the frame shows (as many as
    the frame's red pixels), so a ball the body hides whole is not in the picture, though it
    is in eq. 1's cone."""
    env = pentapede.make_env(obstacles=False)
    m = settings.render_model(env.mj_model, SIZE, SIZE)
    camera = ray_camera.RayCamera(m, SIZE, SIZE)
    render_fn, seg_fn = jax.jit(camera.render), jax.jit(camera.segment)
    cam = m.camera(settings.HAND_CAMERA).id
    ball_geom = m.geom(pmodel.BALL).id
    robot = {m.body(b).id for b in range(m.nbody)} - {0, m.body(pmodel.BALL).id}
    focal = SIZE / 2 / np.tan(np.radians(m.cam_fovy[cam]) / 2)
    hidden, partly = 0, 0
    views = _views(m, np.random.default_rng(3))
    for _ in range(120):
        d, qpos, eye, rot, aim, distance = next(views)
        d, _ = _place(m, d, qpos, eye, rot, aim, distance)
        poses = ray_inputs.poses_of(d)
        frame, seg = np.asarray(render_fn(poses)), np.asarray(seg_fn(poses))
        row, col = (int(SIZE / 2 - focal * aim[1]), int(SIZE / 2 + focal * aim[0]))
        front = seg[row, col]
        if front < 0 or m.geom_bodyid[front] not in robot:
            continue  # the ball's centre shows, or the floor hides it
        pixels = int((seg == ball_geom).sum())
        truth = jnp.zeros((1, 7)).at[0, 0].set(1.0)  # in eq. 1's cone: alpha 1
        label = float(ball_labels.picture_labels(truth, jnp.asarray([pixels]))[0, 0])
        assert label == float(pixels >= ball_labels.MIN_BALL_PIXELS)
        assert abs(pixels - int(crosscheck.red_mask(frame).sum())) <= 2, (pixels, frame.shape)
        hidden += pixels < ball_labels.MIN_BALL_PIXELS
        partly += pixels >= ball_labels.MIN_BALL_PIXELS
    assert hidden >= 3, (hidden, partly)  # the body hides whole balls: label 0, cone 1


@pytest.fixture(scope="module")
def labeller():
    """(ShiftedLabels, it jitted): mjx's kinematics run op by op take tens of seconds, one
    compile a batch size a few."""
    shifted = ball_labels.ShiftedLabels(SIZE)
    return shifted, jax.jit(shifted)


def _pixel(from_camera_base, cam_rot, base_rot, focal):
    """(row, column) of a base-frame ball - camera vector, through the simulation's camera."""
    local = cam_rot.T @ (base_rot @ from_camera_base)
    depth = -local[2]
    return SIZE / 2 - focal * local[1] / depth, SIZE / 2 + focal * local[0] / depth


def _centroid(frame):
    rows, cols = np.nonzero(crosscheck.red_mask(frame))
    return rows.mean() + 0.5, cols.mean() + 0.5


def test_shifted_labels_land_on_the_shifted_ball(scenes, labeller):
    frames, labels, states, poses, _ = (x[:6] for x in scenes)  # the balls well inside
    labeller, relabel = labeller
    cfg = training.TrainConfig(brightness=0.0, color=0.0, max_shift=4)
    x = jnp.asarray(frames.astype(np.float32) / 255.0 - 0.5)
    shifted, shift = training.augment_images(jax.random.PRNGKey(7), x, cfg)
    shifted = np.asarray((shifted + 0.5) * 255.0).round().astype(np.uint8)
    assert np.abs(np.asarray(shift)).max() > 0
    moved = np.asarray(relabel(jnp.asarray(labels), jnp.asarray(states), shift))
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


def test_a_ball_shifted_out_of_the_frame_loses_its_label(scenes, labeller):
    """The training targets of a shifted frame count the ball in the shifted frame: the ball
    half out at the left edge leaves the frame when the content moves left (its re-aimed
    label would point out of the frame), and stays, re-aimed, when it moves right."""
    frames, labels, states, _, masks = scenes
    edge = 6
    seen = np.unpackbits(masks[edge], axis=-1)[:, :SIZE].astype(bool)
    assert seen.sum() >= ball_labels.MIN_BALL_PIXELS and not seen[:, 4:].any(), seen.sum(0)
    batch = {
        "ball": jnp.asarray(labels[[edge, edge]]),
        "ball_mask": jnp.asarray(masks[[edge, edge]]),
        "state": jnp.asarray(states[[edge, edge]]),
    }
    shift = jnp.array([[0, 4], [0, -4]], jnp.int32)  # content 4 px left, 4 px right
    _, relabel = labeller
    targets = np.asarray(training.ball_targets(batch, SIZE, shift, 4, relabel))
    re_aimed = np.asarray(relabel(batch["ball"], batch["state"], shift))
    np.testing.assert_array_equal(targets[0], np.zeros(7))  # gone: no label, no displacement
    assert np.linalg.norm(re_aimed[0, 1:4]) > 0.5  # the re-aimed label alone would say one
    assert targets[1, 0] == 1.0
    np.testing.assert_allclose(targets[1, 1:], re_aimed[1, 1:], atol=1e-6)
    # Unshifted, every scene's ball is in the picture, its displacements as drawn.
    plain = np.asarray(training.ball_targets({**batch, "ball": jnp.asarray(labels),
                                              "ball_mask": jnp.asarray(masks)}, SIZE))  # fmt: skip
    np.testing.assert_array_equal(plain, labels)


def test_zero_shifts_keep_the_labels(scenes, labeller):
    _, labels, states, _, _ = (x[:6] for x in scenes)  # the batch compiled above
    _, relabel = labeller
    zero = jnp.zeros((len(labels), 2), jnp.int32)
    np.testing.assert_allclose(relabel(labels, states, zero), labels, atol=1e-5)


def test_masks_pack_as_numpy_does():
    rng = np.random.default_rng(0)
    for width in (32, 30):
        mask = rng.random((3, 5, width)) < 0.3
        packed = np.asarray(ball_labels.pack_mask(jnp.asarray(mask)))
        np.testing.assert_array_equal(packed, np.packbits(mask, axis=-1))
        unpacked = ball_labels.unpack_mask(jnp.asarray(packed), width)
        np.testing.assert_array_equal(np.asarray(unpacked), mask)
        np.testing.assert_array_equal(ball_labels.mask_pixels(unpacked), mask.sum((1, 2)))
    ball = jnp.ones((3, 7))
    pixels = jnp.array([0, ball_labels.MIN_BALL_PIXELS - 1, ball_labels.MIN_BALL_PIXELS])
    np.testing.assert_array_equal(
        ball_labels.picture_labels(ball, pixels), [[0.0] * 7, [0.0] * 7, [1.0] * 7]
    )


def test_picture_labels_agree_with_gl_segmentation():
    """The in_picture label counted in the ray camera's segmentation and in MuJoCo's OpenGL
    segmentation of the same random states (trees, occlusion on): the same label in all but
    2 % of the states that show the ball, the counts a few edge pixels apart."""
    env = pentapede.make_env(obstacles=True, occlusion=True)
    m = settings.render_model(env.mj_model, SIZE, SIZE)
    camera = ray_camera.RayCamera(m, SIZE, SIZE)
    states = crosscheck.random_states(env.mj_model, np.random.default_rng(11), 80)
    result = crosscheck.compare(env, camera, states)
    ours, gl = result["ball_pixels"], result["gl_ball_pixels"]
    shown = (ours > 0) | (gl > 0)
    assert shown.sum() >= 25, shown.sum()
    n = ball_labels.MIN_BALL_PIXELS
    assert np.sum((ours >= n) != (gl >= n)) <= 0.02 * shown.sum() + 0.5
    assert np.abs(ours - gl).max() <= 6 and np.abs(ours - gl)[shown].mean() < 1.5
    # Where eq. 1 and the picture differ, the geometry says why: never a disagreement.
    assert "disagree" not in result["ball_counts"], result["ball_counts"]
    in_picture = ours >= n
    assert np.any(in_picture & (result["alpha"] == 0)), "no frame corner or rim among them"
