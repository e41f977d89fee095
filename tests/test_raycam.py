"""The ray camera (pentapede/camera/ray_*.py) against MuJoCo's OpenGL renderer and mjx.ray.

States are posed with C MuJoCo; no physics is compiled, so the file runs in about a
minute on 2 cores.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import pentapede
from pentapede import model as pmodel
from pentapede.camera import (
    crosscheck,
    randomization,
    ray_camera,
    ray_inputs,
    ray_renderer,
    settings,
)
from pentapede.camera.randomization_ranges import (
    BALL_HUE_BAND,
    NONE,
    TRAINING,
    VISUAL_SHIFT,
    ImageRandomization,
)

SIZE = 64


@pytest.fixture(scope="module")
def env():
    return pentapede.make_env(obstacles=True, occlusion=True)


@pytest.fixture(scope="module")
def ref_model(env):
    return settings.render_model(env.mj_model, SIZE, SIZE)


@pytest.fixture(scope="module")
def camera(ref_model):
    return ray_camera.RayCamera(ref_model, SIZE, SIZE)


def _poses(m, states):
    d = mujoco.MjData(m)
    return [ray_inputs.poses_of(crosscheck.pose(m, d, *state)) for state in states]


def test_segmentation_and_ball_agree_with_gl(env, camera):
    """>= 98 % of pixels carry EGL's geom id; the ball's pixels agree with alpha."""
    states = crosscheck.random_states(env.mj_model, np.random.default_rng(5), 40)
    result = crosscheck.compare(env, camera, states)
    assert result["agreement_mean"] >= 0.98, result["agreement"]
    assert np.mean(result["agreement"] >= 0.98) >= 0.9, result["agreement"]
    assert result["colour_diff_mean"] < 2.0  # of 255
    counts = result["ball_counts"]
    assert "disagree" not in counts, counts
    assert counts.get("in", 0) >= 5 and counts.get("out", 0) >= 5, counts


def home_with_ball(m, ahead_m):
    """MjData of the home stand with the ball ``ahead_m`` m along the camera's axis."""
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.keyframe(pmodel.HOME_KEY).id)
    crosscheck.pose(m, d, d.qpos.copy(), d.mocap_pos.copy())
    cam = m.camera(settings.HAND_CAMERA).id
    eye, axis = d.cam_xpos[cam].copy(), -d.cam_xmat[cam].reshape(3, 3)[:, 2]
    mocap = d.mocap_pos.copy()
    mocap[int(m.body_mocapid[m.body(pmodel.BALL).id])] = eye + ahead_m * axis
    return crosscheck.pose(m, d, d.qpos.copy(), mocap)


def test_ball_ahead_is_red_at_centre_and_behind_is_not_drawn(env, ref_model, camera):
    render_fn = jax.jit(camera.render)
    c = SIZE // 2
    for sign, expect in ((1.0, True), (-1.0, False)):
        frame = np.asarray(render_fn(ray_inputs.poses_of(home_with_ball(ref_model, sign * 1.5))))
        red = crosscheck.red_mask(frame)
        if expect:
            assert red[c - 2 : c + 2, c - 2 : c + 2].all(), "the ball straight ahead is not red"
            assert red.mean() < 0.5
        else:
            assert not red.any(), f"{red.sum()} red pixels with the ball behind the camera"


def assert_same_frames(a, b):
    """The same frames but for rounding: two XLA programs of one picture (one env, a vmapped
    batch, the chunked batch) may round a shading sum differently, one level on a pixel or
    two (measured: 2 of 49,152 values)."""
    diff = np.abs(np.asarray(a).astype(int) - np.asarray(b))
    assert diff.max() <= 1 and np.mean(diff > 0) < 1e-3, (diff.max(), np.mean(diff > 0))


@pytest.mark.parametrize("batch", [1, 4])
def test_frames_identical_under_jit_and_vmap(env, ref_model, camera, batch):
    states = crosscheck.random_states(env.mj_model, np.random.default_rng(batch), batch)
    poses = _poses(ref_model, states)
    stacked = ray_inputs.stack_poses(poses)
    single = jax.jit(camera.render)
    vmapped = np.asarray(jax.jit(jax.vmap(camera.render))(stacked))
    batched = np.asarray(jax.jit(camera.render_batch)(stacked))
    chunked = np.asarray(jax.jit(lambda p: camera.render_batch(p, chunk=3))(stacked))
    assert vmapped.shape == (batch, SIZE, SIZE, 3) and vmapped.dtype == np.uint8
    seg = np.asarray(jax.jit(jax.vmap(camera.segment))(stacked))
    single_seg = jax.jit(camera.segment)
    for i, pose_i in enumerate(poses):
        # The ray hits are the same bit for bit; the shading within a level (assert_same_frames).
        np.testing.assert_array_equal(np.asarray(single_seg(pose_i)), seg[i])
        assert_same_frames(np.asarray(single(pose_i)), vmapped[i])
    assert_same_frames(batched, vmapped)
    np.testing.assert_array_equal(chunked, batched)
    np.testing.assert_array_equal(np.asarray(jax.jit(camera.segment_batch)(stacked)), seg)


def test_tile_culling_and_its_fallback_change_nothing(env, ref_model, camera):
    """Tiled and untiled tracing give the same ids; a chunk whose tiles hold more geoms
    than max_per_tile takes the untiled path."""
    states = crosscheck.random_states(env.mj_model, np.random.default_rng(7), 6)
    stacked = ray_inputs.stack_poses(_poses(ref_model, states))
    dense = np.asarray(jax.jit(jax.vmap(camera.segment))(stacked))
    assert not np.asarray(jax.jit(camera.overflow_batch)(stacked)).any()
    np.testing.assert_array_equal(np.asarray(jax.jit(camera.segment_batch)(stacked)), dense)
    tight = ray_camera.RayCamera(ref_model, SIZE, SIZE, max_per_tile={"capsule": 1, "sphere": 1})
    overflow = np.asarray(jax.jit(lambda p: tight.overflow_batch(p, chunk=2))(stacked))
    assert overflow.shape == (3,) and overflow.any()
    tiled = jax.jit(lambda p: tight.segment_batch(p, chunk=2))
    np.testing.assert_array_equal(np.asarray(tiled(stacked)), dense)


def test_ids_and_depths_match_mjx_ray(env):
    """MJX's own ray is the reference: same first geom and depth per pixel (camera outside
    every geom, hits beyond the near plane)."""
    m = env.mj_model
    size = 16
    camera = ray_camera.RayCamera(m, size, size)
    mx = mjx.put_model(m)
    group = tuple(int(g) for g in mujoco.MjvOption().geomgroup)

    def reference(dx):
        vec = jnp.asarray(camera.scene.lens.rays) @ dx.cam_xmat[camera.camera_id].T
        dist, gid = jax.vmap(lambda v: mjx.ray(mx, dx, dx.cam_xpos[camera.camera_id], v, group))(
            vec
        )
        return dist.reshape(size, size), gid.reshape(size, size)

    reference = jax.jit(reference)
    ours = jax.jit(lambda dx: (camera.segment(dx), camera.depth(dx)))
    rng = np.random.default_rng(0)
    arm = pmodel.qpos_indices(m, pmodel.ARM_JOINTS)
    home_arm = m.keyframe(pmodel.HOME_KEY).qpos[arm]
    compared = 0
    for qpos, mocap in crosscheck.random_states(m, rng, 8)[::2]:  # no tree put by the camera
        qpos[arm] = home_arm + rng.uniform(-0.3, 0.3, 6)  # the hand clear of the body
        d = crosscheck.pose(m, mujoco.MjData(m), qpos, mocap)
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
    camera = ray_camera.RayCamera(m, h, w, camera="eye", tile=16)
    assert sorted(m.geom(int(g)).name for g in camera.geom_ids) == [
        "bead",
        "crate",
        "egg",
        "floor",
        "rod",
    ]
    d = mujoco.MjData(m)
    with crosscheck.GLReference(m, h, w, camera="eye") as gl:
        for shift in (0.0, 0.3):
            d.mocap_pos[0] = [-0.1 + shift, -0.4, 0.5 + shift]
            d.mocap_quat[0] = [math.cos(shift), 0.0, math.sin(shift), 0.0]
            crosscheck.pose(m, d, d.qpos, d.mocap_pos)
            poses = ray_inputs.poses_of(d)
            seg = np.asarray(jax.jit(camera.segment)(poses))
            assert np.mean(seg == gl.segment(d)) >= 0.98
            assert len(np.unique(seg)) == 6  # five geoms and the sky
            rgb = np.asarray(jax.jit(camera.render)(poses))
            assert np.mean(np.abs(rgb.astype(int) - gl.rgb(d))) < 3.0


def test_unsupported_visible_geom_raises():
    xml = GENERIC_XML.replace('group="3"', "")
    with pytest.raises(ValueError, match="hidden.*CYLINDER"):
        ray_camera.RayCamera(mujoco.MjModel.from_xml_string(xml), 8, 8, camera="eye")


# ------------------------------------------------------------- image randomization
@pytest.fixture(scope="module")
def randomizers(env, ref_model):
    """{"training", "visual-shift"}: ImageRandomizers over one RayCamera (its near margin
    the wider set's), so the tests below share its compiled programs."""
    shift = VISUAL_SHIFT
    camera = ray_camera.RayCamera(
        ref_model, SIZE, SIZE, settings.HAND_CAMERA, near_margin=shift.near_margin()
    )
    sets = {"training": TRAINING, "visual-shift": shift}
    return {k: randomization.ImageRandomizer(camera, r, env.mj_model) for k, r in sets.items()}


@pytest.fixture(scope="module")
def ahead(ref_model):
    """Poses [16] of the home stand with the ball 1.5 m straight ahead of the camera."""
    return ray_inputs.stack_poses([ray_inputs.poses_of(home_with_ball(ref_model, 1.5))] * 16)


def _hue_deg(rgb):
    """Hue (deg, -180..180, red 0) of colours [..., 3]."""
    h, _, _ = randomization._rgb_to_hsv(jnp.asarray(rgb, jnp.float32))
    return (np.asarray(h) + 0.5) % 1.0 * 360.0 - 180.0


def test_zero_ranges_and_nominal_looks_give_todays_frames(env, ref_model, camera):
    """Randomization off (zero ranges: every Looks field None) and the randomized path with
    the model's own values in every field both draw today's frames, bit for bit."""
    states = crosscheck.random_states(env.mj_model, np.random.default_rng(9), 6)
    stacked = ray_inputs.stack_poses(_poses(ref_model, states))
    plain = np.asarray(jax.jit(camera.render_batch)(stacked))
    off = randomization.ImageRandomizer(camera, NONE, env.mj_model)
    looks = off.draw(jax.random.PRNGKey(0), 6)
    assert all(field is None for field in looks)
    drawn = jax.jit(lambda p, lk: camera.render_segment_batch(p, lk))(stacked, looks)
    np.testing.assert_array_equal(np.asarray(drawn[0]), plain)
    np.testing.assert_array_equal(np.asarray(drawn[1]), jax.jit(camera.segment_batch)(stacked))
    nominal = camera.nominal_looks()._replace(noise=None)  # noise 0 would still need a key
    nominal = jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x), (6, *np.shape(x))), nominal)
    assert all(field is not None for field in nominal[:-2])
    filled = jax.jit(lambda p, lk: camera.render_batch(p, looks=lk))(stacked, nominal)
    np.testing.assert_array_equal(np.asarray(filled), plain)


def test_draws_stay_in_their_ranges_and_differ_per_env_and_reset(env, randomizers):
    m = env.mj_model
    r = TRAINING
    randomizer = randomizers["training"]
    camera, n = randomizer.camera, 64
    looks = jax.tree.map(np.asarray, randomizer.draw(jax.random.PRNGKey(1), n))
    nominal = camera.nominal_looks()
    for name, value in looks._asdict().items():  # every quantity drawn, per env
        if name == "light_ambient":  # the lights are directional: their ambient is in base
            assert value is None
            continue
        assert value is not None and value.shape[0] == n, name
        assert np.ptp(value.reshape(n, -1), axis=0).max() > 0, f"{name} the same in every env"
    assert np.abs(looks.mount_pos).max() <= r.mount_m + 1e-7
    turn = np.degrees(
        np.arccos(np.clip((np.trace(looks.mount_rot, axis1=1, axis2=2) - 1) / 2, -1, 1))
    )
    assert turn.max() <= r.mount_deg + 1e-3
    fovy = 2 * np.degrees(np.arctan(looks.ray_scale * camera.tan_y))
    assert np.abs(fovy - float(m.cam_fovy[camera.camera_id])).max() <= r.fov_deg + 1e-3
    for name, scale in (("exposure", r.exposure), ("gamma", r.gamma)):
        assert np.abs(getattr(looks, name) - 1).max() <= scale + 1e-6, name
    assert 0 <= looks.noise.min() and looks.noise.max() <= r.noise
    classes = randomizer._classes
    ball = classes == randomization.CLASSES.index("ball")
    lit = (nominal.rgb > 0.05) & ~ball[:, None]
    ratio = looks.rgb[:, lit] / nominal.rgb[lit]
    assert ratio.min() >= 1 - r.colour - 1e-6 and ratio.max() <= 1 + r.colour + 1e-6
    # one gain per class and channel: the ten trees share theirs
    trees = np.nonzero(classes == randomization.CLASSES.index("trees"))[0]
    np.testing.assert_allclose(looks.rgb[:, trees], looks.rgb[:, trees[:1]].repeat(10, 1))
    hue = _hue_deg(looks.rgb[:, ball])
    assert np.abs(hue).max() <= r.ball_hue_deg + 1e-3 and np.abs(hue).max() > 0.5 * r.ball_hue_deg
    tilt = camera.light_directional & ~camera.light_headlight
    cos = np.sum(looks.light_dir * nominal.light_dir, -1) / np.linalg.norm(looks.light_dir, axis=-1)
    cos /= np.linalg.norm(nominal.light_dir, axis=-1)
    assert np.degrees(np.arccos(np.clip(cos[:, tilt], -1, 1))).max() <= r.light_angle_deg + 1e-3
    np.testing.assert_allclose(
        looks.light_dir[:, ~tilt], np.broadcast_to(nominal.light_dir[~tilt], (n, (~tilt).sum(), 3))
    )
    gain = looks.light_diffuse / nominal.light_diffuse
    assert np.abs(gain - 1).max() <= (1 + r.light_intensity) * (1 + r.light_colour) - 1 + 1e-6
    textured = camera.textured
    assert textured.any()
    scale = looks.texture[:, textured, 0] / nominal.texture[textured, 0]
    assert np.abs(scale - 1).max() <= r.texture_scale + 1e-6
    assert (
        np.abs(looks.texture[:, textured, 2:] - nominal.texture[textured, 2:]).max()
        <= r.texture_offset + 1e-6
    )
    np.testing.assert_array_equal(
        looks.texture[:, ~textured],
        np.broadcast_to(nominal.texture[~textured], looks.texture[:, ~textured].shape),
    )
    # A new key draws anew; a redraw changes the envs that start an episode, and only them.
    other = randomizer.draw(jax.random.PRNGKey(2), n)
    assert not np.allclose(np.asarray(other.mount_pos), looks.mount_pos)
    new = np.arange(n) % 3 == 0
    redrawn = randomizer.redraw(
        jax.random.PRNGKey(3), jax.tree.map(jnp.asarray, looks), jnp.asarray(new)
    )
    for a, b in zip(jax.tree.leaves(redrawn), jax.tree.leaves(looks), strict=True):
        a = np.asarray(a).reshape(n, -1)
        np.testing.assert_array_equal(a[~new], b.reshape(n, -1)[~new])
        assert np.all(np.any(a[new] != b.reshape(n, -1)[new], axis=1))


def test_visual_shift_draws_lie_outside_the_training_ranges(randomizers):
    r = TRAINING
    randomizer = randomizers["visual-shift"]
    looks = jax.tree.map(np.asarray, randomizer.draw(jax.random.PRNGKey(4), 64))
    assert np.abs(looks.mount_pos).min() >= r.mount_m - 1e-7
    assert np.abs(looks.exposure - 1).min() >= r.exposure - 1e-6
    assert np.abs(looks.gamma - 1).min() >= r.gamma - 1e-6
    assert looks.noise.min() >= r.noise - 1e-7
    ball = randomizer._classes == randomization.CLASSES.index("ball")
    hue = np.abs(_hue_deg(looks.rgb[:, ball]))
    assert hue.min() >= r.ball_hue_deg - 1e-3 and hue.max() <= BALL_HUE_BAND + 1e-3


QUANTITIES = [f.name for f in dataclasses.fields(ImageRandomization)][:-1]  # not band


def _filled(looks, camera, n):
    """``looks`` [n] with every None field the model's own (one structure: one compile)."""
    nominal = camera.nominal_looks()
    return ray_inputs.Looks(*(
        jnp.broadcast_to(jnp.asarray(own), (n, *np.shape(own))) if drawn is None else drawn
        for drawn, own in zip(looks, nominal, strict=True)
    ))  # fmt: skip


def test_held_out_looks_lie_outside_the_training_support(env, ahead, randomizers):
    """Each of the 16 quantities alone (issue 28): every held-out draw changes the frame (an
    upward gain on the ball's full saturation and value clipped back to the model's own in
    half of the draws, training's and held-out alike); a held-out texture offset has no
    equivalent in the training range (an offset wraps each period, and the checker repeats
    at half a period on both axes: +0.6 drew -0.4's frame); and every Looks field a
    training draw sets changes the frame alone (light_ambient changed nothing: both lights
    are directional, their ambient is in ``base``)."""
    camera = randomizers["training"].camera
    n = 8
    draw = jax.jit(camera.render_segment_batch)
    keys = jax.random.split(jax.random.PRNGKey(5), n)
    poses = type(ahead)(*(x[:n] for x in ahead))

    def frame(looks):
        return np.asarray(draw(poses, _filled(looks, camera, n), keys)[0])

    plain = frame(ray_inputs.Looks())
    assert len(QUANTITIES) == 16
    for q in QUANTITIES:
        ranges = ImageRandomization(**{q: getattr(TRAINING, q)})
        held = dataclasses.replace(ranges, band=VISUAL_SHIFT.band)
        looks = randomization.ImageRandomizer(camera, held, env.mj_model).draw(
            jax.random.PRNGKey(6), n
        )
        change = np.abs(frame(looks).astype(int) - plain).max(axis=(1, 2, 3))
        assert change.min() >= 1, (q, change)  # no held-out draw renders the model's frame
    # the texture offset: a held-out draw, then its equivalents one period and half a period
    # (both axes) away, which render its frame; none of them lies in the training range
    r = TRAINING.texture_offset
    held = ImageRandomization(texture_offset=r, band=VISUAL_SHIFT.band)
    looks = randomization.ImageRandomizer(camera, held, env.mj_model).draw(jax.random.PRNGKey(7), n)
    textured = np.asarray(camera.textured)
    offset = np.asarray(looks.texture)[:, textured][:, 0, 2:]  # [n, 2] periods
    base = frame(looks)
    for shift in ((1.0, 0.0), (0.0, -1.0), (0.5, 0.5), (-0.5, 0.5)):
        moved = np.asarray(looks.texture).copy()
        moved[:, textured, 2:] += np.asarray(shift, np.float32)
        same = frame(looks._replace(texture=jnp.asarray(moved)))
        assert np.abs(same.astype(int) - base).mean() < 0.5, shift  # the renderer's symmetry
    for dx in (-1.0, -0.5, 0.0, 0.5, 1.0):
        for dy in {0.0: (-1.0, 0.0, 1.0), 0.5: (-0.5, 0.5)}[abs(dx) % 1.0]:
            inside = np.all(np.abs(offset + [dx, dy]) <= r, axis=1)
            assert not inside.any(), (dx, dy, offset[inside])
    # every field a training draw sets acts on the frame by itself
    drawn = randomizers["training"].draw(jax.random.PRNGKey(8), n)
    for name, value in drawn._asdict().items():
        if value is None:
            continue
        alone = frame(ray_inputs.Looks(**{name: value}))
        assert np.abs(alone.astype(int) - plain).max() >= 1, f"Looks.{name} changes nothing"
    assert drawn.light_ambient is None  # directional lights only: ``base`` carries it


def test_randomized_frames_keep_the_ball_red_and_compile_once(env, ahead, randomizers):
    """Every draw (training and visual-shift) changes the picture and keeps the ball red:
    the mean colour of its pixels, as lit and exposed, within 15 deg (training) or 30 deg
    (visual shift) of red's hue. A new draw is new arrays, not a new compile."""
    ball_geom = env.mj_model.geom(pmodel.BALL).id
    camera = randomizers["training"].camera  # both sets' camera
    draw = jax.jit(camera.render_segment_batch)
    plain = np.asarray(jax.jit(camera.render_batch)(ahead))
    for name, band in (("training", 15.0), ("visual-shift", 30.0)):
        randomizer = randomizers[name]
        for seed in range(2):
            looks = randomizer.draw(jax.random.PRNGKey(seed), 16)
            keys = jax.random.split(jax.random.PRNGKey(10 + seed), 16)
            rgb, seg = map(np.asarray, draw(ahead, looks, keys))
            assert np.abs(rgb.astype(int) - plain).mean(axis=(1, 2, 3)).min() > 1.0
            pixels = seg == ball_geom
            assert pixels.sum(axis=(1, 2)).min() >= 10
            mean = np.stack([rgb[i][pixels[i]].mean(0) / 255 for i in range(16)])
            assert np.abs(_hue_deg(mean)).max() <= band, _hue_deg(mean)
    assert draw._cache_size() == 1  # one program for every draw of both sets


def test_ray_renderer_draws_looks_at_each_episode_start(env, ahead, randomizers):
    """RayRenderer with a randomizer: an env's looks are drawn when its episode starts
    (info["step"] 0) and kept while it runs; the sensor noise is new in every frame."""
    from pentapede.env import State

    renderer = ray_renderer.RayRenderer(env, SIZE, SIZE, randomizer=randomizers["training"], seed=3)

    def state(steps):  # what RayRenderer reads of a State: its data's poses, info["step"]
        return State(ahead, {}, None, None, {}, {"step": jnp.asarray(steps)})

    first = renderer.render(state(np.zeros(16, np.int32)))
    looks = jax.tree.map(np.asarray, renderer.looks)
    second = renderer.render(state(np.full(16, 5, np.int32)))
    for a, b in zip(jax.tree.leaves(renderer.looks), jax.tree.leaves(looks), strict=True):
        np.testing.assert_array_equal(np.asarray(a), b)
    assert np.any(first != second)  # noise, frame by frame
    assert np.abs(first.astype(int) - second).mean() < 3.0
    restart = np.arange(16) < 4
    renderer.render(state(np.where(restart, 0, 6).astype(np.int32)))
    mount = np.asarray(renderer.looks.mount_pos)
    assert np.all(np.any(mount[restart] != looks.mount_pos[restart], axis=1))
    np.testing.assert_array_equal(mount[~restart], looks.mount_pos[~restart])
