"""The ray camera (pentapede/raycam.py) against MuJoCo's OpenGL renderer and mjx.ray.

States are posed with C MuJoCo; no physics is compiled, so the file runs in about a
minute on 2 cores.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import pentapede
from pentapede import model as pmodel
from pentapede import raycam, raycheck, render

SIZE = 64


@pytest.fixture(scope="module")
def env():
    return pentapede.make_env(obstacles=True, occlusion=True)


@pytest.fixture(scope="module")
def ref_model(env):
    return raycheck.reference_model(env.mj_model, SIZE, SIZE)


@pytest.fixture(scope="module")
def camera(ref_model):
    return raycam.RayCamera(ref_model, SIZE, SIZE)


def _poses(m, states):
    d = mujoco.MjData(m)
    return [raycam.poses_of(raycheck.pose(m, d, *state)) for state in states]


def test_segmentation_and_ball_agree_with_gl(env, camera):
    """>= 98 % of pixels carry EGL's geom id; the ball's pixels agree with alpha."""
    states = raycheck.random_states(env.mj_model, np.random.default_rng(5), 40)
    result = raycheck.compare(env, camera, states)
    assert result["agreement_mean"] >= 0.98, result["agreement"]
    assert np.mean(result["agreement"] >= 0.98) >= 0.9, result["agreement"]
    assert result["colour_diff_mean"] < 2.0  # of 255
    counts = result["ball_counts"]
    assert "disagree" not in counts, counts
    assert counts.get("in", 0) >= 5 and counts.get("out", 0) >= 5, counts


def test_ball_ahead_is_red_at_centre_and_behind_is_not_drawn(env, ref_model, camera):
    m = ref_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.keyframe(pmodel.HOME_KEY).id)
    raycheck.pose(m, d, d.qpos.copy(), d.mocap_pos.copy())
    cam = m.camera(raycam.HAND_CAMERA).id
    eye, axis = d.cam_xpos[cam].copy(), -d.cam_xmat[cam].reshape(3, 3)[:, 2]
    ball = int(m.body_mocapid[m.body(pmodel.BALL).id])
    render_fn = jax.jit(camera.render)
    c = SIZE // 2
    for sign, expect in ((1.0, True), (-1.0, False)):
        mocap = d.mocap_pos.copy()
        mocap[ball] = eye + sign * 1.5 * axis
        frame = np.asarray(render_fn(raycam.poses_of(raycheck.pose(m, d, d.qpos.copy(), mocap))))
        red = render.red_mask(frame)
        if expect:
            assert red[c - 2 : c + 2, c - 2 : c + 2].all(), "the ball straight ahead is not red"
            assert red.mean() < 0.5
        else:
            assert not red.any(), f"{red.sum()} red pixels with the ball behind the camera"


@pytest.mark.parametrize("batch", [1, 4])
def test_frames_identical_under_jit_and_vmap(env, ref_model, camera, batch):
    states = raycheck.random_states(env.mj_model, np.random.default_rng(batch), batch)
    poses = _poses(ref_model, states)
    stacked = raycam.stack_poses(poses)
    single = jax.jit(camera.render)
    vmapped = np.asarray(jax.jit(jax.vmap(camera.render))(stacked))
    batched = np.asarray(jax.jit(camera.render_batch)(stacked))
    chunked = np.asarray(jax.jit(lambda p: camera.render_batch(p, chunk=3))(stacked))
    assert vmapped.shape == (batch, SIZE, SIZE, 3) and vmapped.dtype == np.uint8
    seg = np.asarray(jax.jit(jax.vmap(camera.segment))(stacked))
    single_seg = jax.jit(camera.segment)
    for i, pose_i in enumerate(poses):
        # The ray hits are the same; the shading of a lone frame is another XLA program, whose
        # float32 rounding moved 2 of 12,288 channel values by one level in CI (not here).
        np.testing.assert_array_equal(np.asarray(single_seg(pose_i)), seg[i])
        diff = np.abs(np.asarray(single(pose_i)).astype(int) - vmapped[i])
        assert diff.max() <= 1 and (diff > 0).mean() < 1e-3, (diff.max(), (diff > 0).sum())
    np.testing.assert_array_equal(batched, vmapped)
    np.testing.assert_array_equal(chunked, vmapped)
    np.testing.assert_array_equal(np.asarray(jax.jit(camera.segment_batch)(stacked)), seg)


def test_tile_culling_and_its_fallback_change_nothing(env, ref_model, camera):
    """Tiled and untiled tracing give the same ids; a chunk whose tiles hold more geoms
    than max_per_tile takes the untiled path."""
    states = raycheck.random_states(env.mj_model, np.random.default_rng(7), 6)
    stacked = raycam.stack_poses(_poses(ref_model, states))
    dense = np.asarray(jax.jit(jax.vmap(camera.segment))(stacked))
    assert not np.asarray(jax.jit(camera.overflow_batch)(stacked)).any()
    np.testing.assert_array_equal(np.asarray(jax.jit(camera.segment_batch)(stacked)), dense)
    tight = raycam.RayCamera(ref_model, SIZE, SIZE, max_per_tile={"capsule": 1, "sphere": 1})
    overflow = np.asarray(jax.jit(lambda p: tight.overflow_batch(p, chunk=2))(stacked))
    assert overflow.shape == (3,) and overflow.any()
    tiled = jax.jit(lambda p: tight.segment_batch(p, chunk=2))
    np.testing.assert_array_equal(np.asarray(tiled(stacked)), dense)


def test_ids_and_depths_match_mjx_ray(env):
    """MJX's own ray is the reference: same first geom and depth per pixel (camera outside
    every geom, hits beyond the near plane)."""
    m = env.mj_model
    size = 16
    camera = raycam.RayCamera(m, size, size)
    mx = mjx.put_model(m)
    group = tuple(int(g) for g in mujoco.MjvOption().geomgroup)

    def reference(dx):
        vec = jnp.asarray(camera._rays) @ dx.cam_xmat[camera.camera_id].T
        dist, gid = jax.vmap(lambda v: mjx.ray(mx, dx, dx.cam_xpos[camera.camera_id], v, group))(
            vec
        )
        return dist.reshape(size, size), gid.reshape(size, size)

    reference = jax.jit(reference)
    ours = jax.jit(lambda dx: (camera.segment(dx), camera.depth(dx)))
    rng = np.random.default_rng(0)
    home_arm = m.keyframe(pmodel.HOME_KEY).qpos[19:25]
    compared = 0
    for qpos, mocap in raycheck.random_states(m, rng, 8)[::2]:  # no tree put by the camera
        qpos[19:25] = home_arm + rng.uniform(-0.3, 0.3, 6)  # the hand clear of the body
        d = raycheck.pose(m, mujoco.MjData(m), qpos, mocap)
        dx = mjx.put_data(m, d)
        dist, gid = map(np.asarray, reference(dx))
        seg, depth = map(np.asarray, ours(dx))
        beyond_near = (gid < 0) | ((dist >= camera.near) & (dist <= camera.far))
        np.testing.assert_array_equal(seg[beyond_near], np.where(gid < 0, -1, gid)[beyond_near])
        hit = beyond_near & (gid >= 0)
        np.testing.assert_allclose(depth[hit], dist[hit], rtol=1e-4)
        compared += int(hit.sum())
    assert compared > 200


GENERIC_XML = """
<mujoco>
  <visual><headlight active="0"/><map znear="0.02"/></visual>
  <statistic extent="1"/>
  <asset>
    <texture name="c" type="2d" builtin="checker" width="64" height="64" rgb1="0.9 0.9 0.9"
      rgb2="0.2 0.3 0.6"/>
    <material name="c" texture="c" texrepeat="3 2"/>
  </asset>
  <worldbody>
    <light name="spot" pos="0.5 -0.5 2" dir="-0.2 0.2 -1" cutoff="60" exponent="2"
      attenuation="1 0.1 0"/>
    <light name="sun" directional="true" dir="0 0.5 -1" diffuse="0.4 0.4 0.4"
      ambient="0.1 0.1 0.1"/>
    <geom name="floor" type="plane" size="2 1.5 0.1" material="c"/>
    <geom name="egg" type="ellipsoid" size="0.3 0.15 0.2" pos="0.2 0 0.3" euler="0.3 0.5 0"
      rgba="0.2 0.8 0.3 1"/>
    <geom name="crate" type="box" size="0.2 0.1 0.15" pos="-0.4 0.3 0.15" euler="0 0 0.7"
      rgba="0.8 0.6 0.2 1"/>
    <geom name="hidden" type="cylinder" size="0.1 0.1" pos="0 -0.5 0.1" group="3"/>
    <geom name="clear" type="sphere" size="0.3" pos="0 -0.3 0.4" rgba="1 1 1 0"/>
    <body name="float" mocap="true" pos="-0.1 -0.4 0.5">
      <geom name="bead" type="sphere" size="0.12" pos="0 0 0.05" rgba="0.9 0.1 0.1 1"/>
      <geom name="rod" type="capsule" size="0.04" fromto="0.1 0 0 0.4 0.2 0.1"
        rgba="0.5 0.2 0.7 1" material="c"/>
    </body>
    <camera name="eye" pos="1.6 -1.2 1.1" xyaxes="0.6 0.8 0 -0.35 0.26 0.9" fovy="55"/>
  </worldbody>
</mujoco>
"""


def test_any_model_matches_gl():
    """Nothing is specific to the robot: ellipsoid, box, capsule, spheres, a finite textured
    plane, spot and directional lights, a mocap body; hidden and transparent geoms skipped."""
    m = mujoco.MjModel.from_xml_string(GENERIC_XML)
    h, w = 48, 64
    camera = raycam.RayCamera(m, h, w, camera="eye", tile=16)
    assert sorted(m.geom(int(g)).name for g in camera.geom_ids) == [
        "bead",
        "crate",
        "egg",
        "floor",
        "rod",
    ]
    d = mujoco.MjData(m)
    with raycheck.GLReference(m, h, w, camera="eye") as gl:
        for shift in (0.0, 0.3):
            d.mocap_pos[0] = [-0.1 + shift, -0.4, 0.5 + shift]
            d.mocap_quat[0] = [math.cos(shift), 0.0, math.sin(shift), 0.0]
            raycheck.pose(m, d, d.qpos, d.mocap_pos)
            poses = raycam.poses_of(d)
            seg = np.asarray(jax.jit(camera.segment)(poses))
            assert np.mean(seg == gl.segment(d)) >= 0.98
            assert len(np.unique(seg)) == 6  # five geoms and the sky
            rgb = np.asarray(jax.jit(camera.render)(poses))
            assert np.mean(np.abs(rgb.astype(int) - gl.rgb(d))) < 3.0


def test_unsupported_visible_geom_raises():
    xml = GENERIC_XML.replace('group="3"', "")
    with pytest.raises(ValueError, match="hidden.*CYLINDER"):
        raycam.RayCamera(mujoco.MjModel.from_xml_string(xml), 8, 8, camera="eye")
