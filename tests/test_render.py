"""Hand-camera rendering: red pixels where eq. 1 (and the occlusion rule) says the ball is in view.

States are posed with C MuJoCo (random arm joints, base yaw, ball, trees) and fed to
the renderer as arrays; alpha comes from the env's own ``ball_view``. No physics is
compiled, so the file runs in seconds.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import types

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import pentapede
from pentapede import model as pmodel
from pentapede.camera import gl_frames, gl_renderer, settings
from pentapede.camera.crosscheck import random_direction, red_mask

SIZE = 64
HALF_FOV = math.radians(40.0)
# The 80 deg cone is inscribed in the square 80 deg image; its corners lie this far off-axis.
CORNER = math.atan(math.sqrt(2.0) * math.tan(HALF_FOV))


class Poser:
    """Sets qpos / mocap into a C MjData and reads back what the env and the renderer need."""

    def __init__(self, env):
        self.env = env
        m = env.mj_model
        self.model = m
        self.data = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, self.data, m.keyframe("home").id)
        mujoco.mj_forward(m, self.data)
        self.home_qpos = self.data.qpos.copy()
        self.home_mocap = self.data.mocap_pos.copy()
        self.cam = m.camera(settings.HAND_CAMERA).id
        self.ball_mocap = int(m.body_mocapid[m.body("ball").id])
        self.ball_body = m.body("ball").id
        trees = range(pmodel.NUM_TREES) if env.config.obstacles else ()
        self.tree_mocap = [int(m.body_mocapid[m.body(f"tree_{i}").id]) for i in trees]
        self.tree_geoms = {m.geom(f"tree_{i}").id for i in trees}
        self.arm_ranges = m.jnt_range[[m.joint(j).id for j in pmodel.ARM_JOINTS]]
        self.arm = pmodel.qpos_indices(m, pmodel.ARM_JOINTS)  # their qpos addresses
        root = m.jnt_qposadr[m.body("base").jntadr[0]]  # the free joint: x y z, then w x y z
        self.quat = slice(root + 3, root + 7)

        def view(cam_xpos, cam_xmat, mocap_pos):
            data = types.SimpleNamespace(cam_xpos=cam_xpos, cam_xmat=cam_xmat, mocap_pos=mocap_pos)
            return env.ball_view(data)

        self._view = jax.jit(view)

    def pose(self, qpos, mocap_pos):
        d = self.data
        d.qpos[:] = qpos
        d.mocap_pos[:] = mocap_pos
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_camlight(self.model, d)
        cam_pos = d.cam_xpos[self.cam].copy()
        axis = -d.cam_xmat[self.cam].reshape(3, 3)[:, 2]
        return cam_pos, axis

    def alpha(self, mocap_pos):
        d = self.data
        out = self._view(jnp.asarray(d.cam_xpos), jnp.asarray(d.cam_xmat), jnp.asarray(mocap_pos))
        return float(out[3])

    def ray_hit(self, cam_pos, ball):
        """Id of the first geom hit on the ray from the camera to the ball centre."""
        geomid = np.zeros(1, np.int32)
        vec = ball - cam_pos
        mujoco.mj_ray(self.model, self.data, cam_pos, vec, None, 1, -1, geomid)
        return int(geomid[0])

    def robot_blocks(self, cam_pos, ball):
        """Whether the robot itself (not a tree, not the ball) is hit first on the centre ray."""
        g = self.ray_hit(cam_pos, ball)
        return g >= 0 and self.model.geom_bodyid[g] != self.ball_body and g not in self.tree_geoms


def _yaw_quat(yaw):
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


@pytest.fixture(scope="session")
def clear_env():
    return pentapede.make_env(obstacles=False)


@pytest.fixture(scope="session")
def forest_env():
    return pentapede.make_env(obstacles=True, occlusion=True)


@pytest.fixture(scope="session")
def clear_setup(clear_env):
    with gl_renderer.HandCameraRenderer(clear_env, SIZE, SIZE) as renderer:
        yield Poser(clear_env), renderer


@pytest.fixture(scope="session")
def forest_setup(forest_env):
    with gl_renderer.HandCameraRenderer(forest_env, SIZE, SIZE) as renderer:
        yield Poser(forest_env), renderer


def _frame(poser, renderer, qpos, mocap):
    quat = np.tile(np.array([1.0, 0, 0, 0]), (mocap.shape[0], 1))
    return renderer.render_arrays(qpos, mocap, quat)


def test_ball_ahead_is_red_at_centre_and_behind_is_absent(clear_setup):
    poser, renderer = clear_setup
    qpos = poser.home_qpos.copy()
    cam_pos, axis = poser.pose(qpos, poser.home_mocap)
    for sign, expect in ((1.0, True), (-1.0, False)):
        mocap = poser.home_mocap.copy()
        mocap[poser.ball_mocap] = cam_pos + sign * 1.5 * axis
        poser.pose(qpos, mocap)
        assert poser.alpha(mocap) == float(expect)
        frame = _frame(poser, renderer, qpos, mocap)
        red = red_mask(frame)
        c = SIZE // 2
        if expect:
            assert red[c - 2 : c + 2, c - 2 : c + 2].all(), "the ball straight ahead is not red"
            assert red.mean() < 0.5
        else:
            assert not red.any(), f"{red.sum()} red pixels with the ball behind the camera"


def test_no_red_without_ball(clear_setup):
    """Robot, floor and sky never pass the red test (the ball parked far away)."""
    poser, renderer = clear_setup
    rng = np.random.default_rng(1)
    mocap = poser.home_mocap.copy()
    mocap[poser.ball_mocap] = [100.0, 100.0, -50.0]
    for _ in range(10):
        qpos = poser.home_qpos.copy()
        qpos[poser.quat] = _yaw_quat(rng.uniform(-math.pi, math.pi))
        qpos[poser.arm] = rng.uniform(poser.arm_ranges[:, 0], poser.arm_ranges[:, 1])
        poser.pose(qpos, mocap)
        assert not red_mask(_frame(poser, renderer, qpos, mocap)).any()


def _agreement(poser, renderer, rng, n, place_tree=False):
    """Pose ``n`` random states; return rows (alpha, red pixels, theta, dist, margin, tree gap)."""
    rows = []
    while len(rows) < n:
        qpos = poser.home_qpos.copy()
        qpos[poser.quat] = _yaw_quat(rng.uniform(-math.pi, math.pi))
        qpos[poser.arm] = rng.uniform(poser.arm_ranges[:, 0], poser.arm_ranges[:, 1])
        mocap = poser.home_mocap.copy()
        if poser.env.config.obstacles:  # a random forest around the robot
            for k in poser.tree_mocap:
                mocap[k, :2] = rng.uniform(-4.0, 4.0, 2)
        cam_pos, axis = poser.pose(qpos, mocap)
        direction, theta = random_direction(rng, axis, math.radians(75.0))
        dist = rng.uniform(0.6, 2.5)
        ball = cam_pos + dist * direction
        if ball[2] < 0.4:
            continue
        gap = np.inf
        if place_tree and len(rows) % 2 == 0:  # a tree across the line of sight half of the time
            frac = rng.uniform(0.35, 0.65)
            point = cam_pos + frac * (ball - cam_pos)
            if not 0.3 < point[2] < 1.3:
                continue
            mocap[poser.tree_mocap[0], :2] = point[:2] + rng.uniform(-0.05, 0.05, 2)
        mocap[poser.ball_mocap] = ball
        poser.pose(qpos, mocap)
        if poser.robot_blocks(cam_pos, ball):
            continue  # the robot hides the ball from its own camera: eq. 1 does not model that
        if poser.env.config.obstacles:
            gap = _tree_gap(poser, mocap, cam_pos, ball)
        alpha = poser.alpha(mocap)
        red = int(red_mask(_frame(poser, renderer, qpos, mocap)).sum())
        margin = math.asin(min(1.0, pmodel.BALL_RADIUS / dist))
        rows.append((alpha, red, theta, dist, margin, gap))
    return rows


def _tree_gap(poser, mocap, cam_pos, ball):
    """Smallest distance from the segment camera -> ball to any tree axis, m."""
    env = poser.env
    lo, hi = env._tree_axis
    trees = mocap[poser.tree_mocap]
    from pentapede import geometry

    d = geometry.segment_distance(
        jnp.asarray(cam_pos)[None], jnp.asarray(ball)[None], trees + lo, trees + hi
    )
    return float(jnp.min(d))


def _check(rows, radius_tree=None):
    checked_in = checked_out = checked_hidden = 0
    for alpha, red, theta, _dist, margin, gap in rows:
        if alpha == 1.0:
            assert red > 0, f"alpha 1 but no red pixel (theta {math.degrees(theta):.1f} deg)"
            checked_in += 1
        if alpha == 0.0 and red > 0:  # seen though out of view: only at the cone's rim ...
            rim = theta > HALF_FOV - margin - math.radians(1.0)
            grazing = radius_tree is not None and abs(gap - radius_tree) <= 0.1  # ... or a tree's
            assert rim or grazing, f"{red} red pixels, alpha 0, {math.degrees(theta):.1f} deg"
        if theta > CORNER + margin + math.radians(1.0):
            assert red == 0, f"{red} red pixels, ball {math.degrees(theta):.1f} deg off-axis"
            checked_out += 1
        if radius_tree is not None and theta < HALF_FOV and gap < radius_tree - 0.1:
            assert alpha == 0.0
            assert red == 0, f"{red} red pixels, ball behind a tree (gap {gap:.2f} m)"
            checked_hidden += 1
    return checked_in, checked_out, checked_hidden


def test_alpha_agrees_with_red_pixels(clear_setup):
    poser, renderer = clear_setup
    rows = _agreement(poser, renderer, np.random.default_rng(0), 50)
    n_in, n_out, _ = _check(rows)
    assert n_in >= 10 and n_out >= 5, (n_in, n_out)  # both sides of the test were exercised


def test_alpha_agrees_with_red_pixels_with_occlusion(forest_setup):
    poser, renderer = forest_setup
    rows = _agreement(poser, renderer, np.random.default_rng(2), 50, place_tree=True)
    n_in, n_out, n_hidden = _check(rows, radius_tree=poser.env._tree_radius)
    assert n_in >= 5 and n_out >= 3 and n_hidden >= 5, (n_in, n_out, n_hidden)


def _same_frames(a: np.ndarray, b: np.ndarray) -> None:
    """Frames equal but for rasterisation ties at edges (a tile's place can flip a pixel)."""
    assert a.shape == b.shape and a.dtype == b.dtype
    assert np.mean(a != b) < 1e-3, np.mean(a != b)


def test_batch_depth_and_workers_match(clear_env, clear_setup, monkeypatch):
    """A batched State renders like the arrays; depth is finite; 2 workers give the same
    frames, also when the batch passes through the shared block in chunks."""
    poser, renderer = clear_setup
    monkeypatch.setattr(gl_renderer, "SHARED_BYTES", 2 * SIZE * SIZE * (3 + 4))  # 2 frames a chunk
    state = jax.vmap(clear_env.reset)(jax.random.split(jax.random.PRNGKey(0), 3))
    frames = renderer.render(state)
    assert frames.shape == (3, SIZE, SIZE, 3) and frames.dtype == np.uint8
    single = renderer.render(jax.tree.map(lambda x: x[1], state))
    _same_frames(single, frames[1])
    with gl_renderer.HandCameraRenderer(clear_env, SIZE, SIZE, depth=True, workers=2) as pool:
        assert len(pool.gl_renderers) == 2
        rgb, depth = pool.render(state)
        rgb_again, depth_again = pool.render(jax.tree.map(lambda x: x[:2], state))
    _same_frames(rgb, frames)
    _same_frames(rgb_again, frames[:2])
    assert depth.shape == (3, SIZE, SIZE) and depth.dtype == np.float32
    assert np.isfinite(depth).all() and (depth > 0).all()
    np.testing.assert_array_equal(depth_again, depth[:2])


def test_tiles_match_frame_by_frame(clear_env, monkeypatch):
    """Frames drawn as tiles of one buffer (several buffer-fulls, the last one partial; one
    row of tiles, and a 2 x 2 grid) equal frames drawn and read one at a time, in the same
    order; so does depth."""
    state = jax.vmap(clear_env.reset)(jax.random.split(jax.random.PRNGKey(3), 11))
    arrays = gl_renderer.state_arrays(state)
    arrays["qpos"][:, -6:] += np.random.default_rng(0).normal(0.0, 0.6, (11, 6))  # arm joints
    with gl_renderer.HandCameraRenderer(clear_env, SIZE, SIZE, depth=True, tiles=1) as one:
        rgb_one, depth_one = one.render_arrays(**arrays)
    assert len({frame.tobytes() for frame in rgb_one}) == 11  # the frames differ
    for grid in ((1, 4), (2, 2)):
        if grid == (2, 2):
            monkeypatch.setattr(gl_frames, "MAX_BUFFER_PX", 2 * SIZE)  # 2 tiles a row at most
        with gl_renderer.HandCameraRenderer(clear_env, SIZE, SIZE, depth=True, tiles=4) as tiled:
            assert (tiled._maker.rows, tiled._maker.cols) == grid
            rgb_tiled, depth_tiled = tiled.render_arrays(**arrays)
        _same_frames(rgb_tiled, rgb_one)
        close = np.isclose(depth_tiled, depth_one, rtol=1e-3)
        assert close.mean() > 0.99, (grid, close.mean())


def test_tracking_renderer_shares_code(clear_env):
    with gl_renderer.TrackingRenderer(clear_env, 96, 72) as track:
        state = clear_env.reset(jax.random.PRNGKey(0))
        frame = track.render(state)
    assert frame.shape == (72, 96, 3) and frame.std() > 1.0


@pytest.mark.parametrize("first", ["pentapede", "mujoco"])
def test_backend_is_chosen_before_mujoco(first):
    """In a fresh process without MUJOCO_GL, importing pentapede picks the backend and
    mujoco's GL context is that backend's, whether mujoco was imported after pentapede (it
    reads MUJOCO_GL then) or before it (pentapede.camera.gl_backend replaces the context class)."""
    from pentapede.camera import gl_backend

    assert gl_backend.BACKEND in ("egl", "osmesa", "glfw")
    assert "MUJOCO_GL=" in gl_backend.describe()
    with pytest.raises(ValueError, match="no camera"):
        gl_renderer.CameraRenderer(mujoco.MjModel.from_xml_string("<mujoco/>"), "nope")
    second = "mujoco" if first == "pentapede" else "pentapede"
    code = (
        f"import os, {first}, {second}; import mujoco; "
        "print(os.environ['MUJOCO_GL'], mujoco.GLContext.__module__)"
    )
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    backend, module = out.stdout.split()[-2:]
    assert backend in ("egl", "osmesa") and module == f"mujoco.{backend}", out.stdout
