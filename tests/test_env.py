"""The task env on the CPU: shapes, geometry truths, obs against state.data, variants."""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import pentapede
from pentapede import geometry, model
from pentapede.control_period import FAR
from pentapede.env import LEG_SCALE
from pentapede.observations import BALL_SIZE, PRIVILEGED_SIZE, privileged_slices

# Shared envs and their jitted functions (one compile per variant for the whole suite).


EPISODE_STEPS = 25  # 0.5 s episodes: the 60-step rollout crosses two time limits


@pytest.fixture(scope="session")
def env():
    return pentapede.make_env(episode_seconds=EPISODE_STEPS * 0.02)


@pytest.fixture(scope="session")
def still_env():
    """No trees, a still ball, the arm locked: one compiled step for several variants."""
    env = pentapede.make_env(fixed_camera=True, obstacles=False, moving_ball=False)
    return env, jax.jit(env.step)


@pytest.fixture(scope="session")
def env_fns(env):
    return jax.jit(env.reset), jax.jit(env.step)


@pytest.fixture(scope="session")
def rollout(env):
    """A 60-step rollout of 4 auto-resetting envs: (first state, states [T, B], actions)."""
    vec = pentapede.VecEnv(env, 4)

    @jax.jit
    def run(key):
        key_reset, key_act = jax.random.split(key)
        state = vec.reset(key_reset)
        # Envs 0-1 hold the home pose with a little noise; envs 2-3 act at random.
        noise = jax.random.uniform(key_act, (60, 4, env.action_size), minval=-1.0, maxval=1.0)
        home = env.home_targets / env._action_scale  # the stand, in absolute actions
        actions = jnp.concatenate([home + 0.05 * noise[:, :2], noise[:, 2:]], axis=1)

        def body(s, a):
            s = vec.step(s, a)
            return s, s

        _, states = jax.lax.scan(body, state, actions)
        return state, states, actions

    return run(jax.random.PRNGKey(0))


def place_ball(state, env, pos):
    mocap = state.data.mocap_pos.at[env._ball_mocap].set(jnp.asarray(pos, jnp.float32))
    return state.data.replace(mocap_pos=mocap)


def camera_frame(state, env):
    cam_pos = np.asarray(state.data.cam_xpos[env._cam])
    cam_mat = np.asarray(state.data.cam_xmat[env._cam]).reshape(3, 3)
    return cam_pos, -cam_mat[:, 2], cam_mat


def test_shapes(env, env_fns, rollout):
    reset, _ = env_fns
    state = reset(jax.random.PRNGKey(1))
    assert state.obs["privileged"].shape == (PRIVILEGED_SIZE,) == (100,)
    assert state.obs["state"].shape == (PRIVILEGED_SIZE - BALL_SIZE,)
    assert env.action_size == 18
    first, states, _ = rollout
    assert states.obs["privileged"].shape == (60, 4, 100)
    assert states.reward.shape == states.done.shape == (60, 4)
    for name in ("in_view", "xy_distance", "direction_error", "tree_contacts", "fell"):
        assert states.metrics[name].shape == (60, 4)
    assert set(states.info["final_obs"]) == set(states.obs)


def test_random_rollout_has_no_nans(rollout):
    _, states, _ = rollout
    for leaf in jax.tree.leaves((states.obs, states.reward, states.metrics, states.data.qpos)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert np.all(np.asarray(states.reward) >= 0), "the default reward is never negative"


def test_alpha_in_cone(env, env_fns):
    reset, _ = env_fns
    state = reset(jax.random.PRNGKey(2))
    cam_pos, axis, cam_mat = camera_frame(state, env)
    side = cam_mat[:, 0]  # camera x: perpendicular to the axis

    def alpha_at(pos):
        return float(env.ball_view(place_ball(state, env, pos))[3])

    assert alpha_at(cam_pos + 2.0 * axis) == 1.0
    assert alpha_at(cam_pos - 2.0 * axis) == 0.0
    for deg, expected in ((39.0, 1.0), (41.0, 0.0)):
        direction = math.cos(math.radians(deg)) * axis + math.sin(math.radians(deg)) * side
        assert alpha_at(cam_pos + 2.0 * direction) == expected, deg


def test_in_cone_hand_cases():
    cos40 = math.cos(math.radians(40))
    origin, x = jnp.zeros(3), jnp.array([1.0, 0.0, 0.0])
    assert geometry.in_cone(origin, x, jnp.array([3.0, 0.0, 0.0]), cos40)[0] == 1.0
    assert geometry.in_cone(origin, x, jnp.array([-3.0, 0.0, 0.0]), cos40)[0] == 0.0
    assert geometry.in_cone(origin, x, jnp.array([1.0, 1.0, 0.0]), cos40)[0] == 0.0  # 45 deg


def test_obs_blocks_match_state_data(env, rollout):
    _, states, _ = rollout
    t, b = 30, 1
    s = jax.tree.map(lambda x: np.asarray(x[t, b]), states)
    obs = s.obs["privileged"]
    sl = privileged_slices()
    rot = s.data.xmat[env._base].reshape(3, 3)
    base = s.data.xpos[env._base]
    cam = s.data.cam_xpos[env._cam]
    axis = -s.data.cam_xmat[env._cam].reshape(3, 3)[:, 2]
    ball = s.data.mocap_pos[env._ball_mocap]
    b_d = (ball - cam) / np.linalg.norm(ball - cam)
    alpha = float(axis @ b_d >= math.cos(math.radians(40)))
    trees = s.data.mocap_pos[env._tree_mocap] - base
    atol = 1e-4
    np.testing.assert_allclose(obs[sl["alpha"]], [alpha])
    np.testing.assert_allclose(obs[sl["ball_from_camera"]], alpha * rot.T @ (ball - cam), atol=atol)
    np.testing.assert_allclose(obs[sl["ball_from_base"]], alpha * rot.T @ (ball - base), atol=atol)
    np.testing.assert_allclose(obs[sl["trees_from_base"]], (trees @ rot).reshape(-1), atol=atol)
    np.testing.assert_allclose(obs[sl["base_linvel"]], rot.T @ s.data.qvel[:3], atol=atol)
    np.testing.assert_allclose(obs[sl["base_angvel"]], s.data.qvel[3:6], atol=atol)
    np.testing.assert_allclose(obs[sl["gravity"]], rot.T @ [0, 0, -1.0], atol=atol)
    np.testing.assert_allclose(obs[sl["joint_pos"]], s.data.qpos[7:25], atol=atol)
    np.testing.assert_allclose(obs[sl["joint_vel"]], s.data.qvel[6:24], atol=atol)
    _, _, actions = rollout
    assert not np.asarray(states.done[t - 1, b]), "step t continues the episode of step t - 1"
    np.testing.assert_allclose(obs[sl["prev_action"]], np.clip(actions[t, b], -1, 1), atol=1e-6)
    np.testing.assert_allclose(s.obs["state"], obs[BALL_SIZE:])


def test_ball_speed_and_target_distance(env, rollout):
    _, states, _ = rollout
    ball = np.asarray(states.data.mocap_pos[:, :, env._ball_mocap])  # [T, B, 3]
    target = np.asarray(states.info["ball_target"])
    done = np.asarray(states.done).astype(bool)
    step = np.linalg.norm(ball[1:] - ball[:-1], axis=-1)
    moving = ~done[1:] & ~done[:-1]
    expected = env.config.ball_speed * env.config.ctrl_dt
    # A step is shorter only when the ball reaches its target.
    assert np.all(step[moving] <= expected + 1e-5)
    assert np.mean(np.isclose(step[moving], expected, atol=1e-5)) > 0.9
    assert np.all(np.linalg.norm(target - ball, axis=-1) <= env.config.max_target_distance + 1e-4)
    half = env.config.arena_half
    lo, hi = env.config.ball_z_range
    first = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(3), 256))
    start = np.asarray(first.data.mocap_pos[:, env._ball_mocap])
    assert np.all(np.abs(start[:, :2]) <= half) and np.all(
        (start[:, 2] >= lo) & (start[:, 2] <= hi)
    )


def test_tree_spacing_over_many_resets(env):
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(4), 2000))
    xy = np.asarray(states.data.mocap_pos[:, env._tree_mocap, :2])  # [N, 10, 2]
    gaps = np.linalg.norm(xy[:, :, None] - xy[:, None, :], axis=-1)
    gaps[:, np.arange(10), np.arange(10)] = np.inf
    assert gaps.min() >= env.config.tree_spacing
    assert np.linalg.norm(xy, axis=-1).min() >= env.config.tree_clearance
    assert np.abs(xy).max() <= env.config.arena_half
    assert np.std(xy[:, 0, 0]) > 1.0, "trees are re-drawn at each reset"


def test_action_scaling_into_targets(env, env_fns):
    reset, step = env_fns
    state = reset(jax.random.PRNGKey(5))
    action = jnp.linspace(-1.5, 1.5, 18)  # some beyond [-1, 1]: clipped
    clipped = np.clip(np.asarray(action), -1, 1)
    targets = np.asarray(env.joint_targets(jnp.asarray(clipped)))
    np.testing.assert_allclose(targets[:12], clipped[:12] * math.pi / 2, atol=1e-6)
    arm_scale = np.array([math.pi, 1, 1, math.pi, 1, 1])
    np.testing.assert_allclose(targets[12:], clipped[12:] * arm_scale, atol=1e-6)
    # The step's motors pull towards those targets: the last substep's torque is the law's.
    out = step(state, action)
    assert np.all(np.abs(np.asarray(out.data.ctrl)) <= env.motors.limit + 1e-4)
    np.testing.assert_allclose(
        np.asarray(out.obs["privileged"][privileged_slices()["prev_action"]]), clipped, atol=1e-6
    )


def test_fixed_camera_locks_the_arm(still_env):
    """The arm is welded at home: its joints stay exactly there whatever the arm actions and
    however the legs move the base; only the legs act."""
    env, step = still_env
    state = env.reset(jax.random.PRNGKey(6))
    legs = jnp.full(12, 0.1)
    a = step(state, jnp.concatenate([legs, jnp.full(6, -0.9)]))
    b = step(state, jnp.concatenate([legs, jnp.full(6, 0.9)]))
    np.testing.assert_array_equal(np.asarray(a.data.qpos), np.asarray(b.data.qpos))
    np.testing.assert_array_equal(np.asarray(a.obs["privileged"]), np.asarray(b.obs["privileged"]))
    for _ in range(10):  # the legs swing the base about
        a = step(a, jnp.concatenate([-legs, jnp.full(6, 0.9)]))
    assert float(jnp.abs(a.data.qvel[:6]).max()) > 0.01
    np.testing.assert_array_equal(np.asarray(a.data.qpos[19:25]), np.asarray(env.home_targets[12:]))
    np.testing.assert_array_equal(np.asarray(a.data.qvel[18:24]), 0.0)

    # The camera is welded to the trunk: in the base frame its axis is where it was at the
    # start, looking straight ahead and about 7 deg down, however the base has moved.
    def base_axis(s):
        _, axis, _ = camera_frame(s, env)
        return np.asarray(s.data.xmat[env._base]).reshape(3, 3).T @ axis

    start, moved = base_axis(state), base_axis(a)
    np.testing.assert_allclose(moved, start, atol=1e-5)
    assert abs(moved[1]) < 1e-3 and 5 < math.degrees(math.asin(-moved[2])) < 9, moved
    assert env.action_mask[:12].all() and not env.action_mask[12:].any()
    np.testing.assert_allclose(
        np.asarray(a.obs["privileged"][privileged_slices()["trees_from_base"]]), 0
    )


def test_occlusion_hides_ball_behind_tree():
    env = pentapede.make_env(occlusion=True)
    state = env.reset(jax.random.PRNGKey(7))
    cam_pos, axis, _ = camera_frame(state, env)
    ball = cam_pos + 3.0 * axis
    data = place_ball(state, env, ball)
    mocap = np.asarray(data.mocap_pos).copy()
    mocap[env._tree_mocap, :2] = [[30.0 + 3 * i, 30.0] for i in range(model.NUM_TREES)]
    clear = data.replace(mocap_pos=jnp.asarray(mocap))
    assert float(env.ball_view(clear)[3]) == 1.0
    mocap[env._tree_mocap[0], :2] = (cam_pos + 1.5 * axis)[
        :2
    ]  # a trunk halfway along the sight line
    blocked = data.replace(mocap_pos=jnp.asarray(mocap))
    assert ball[2] < env._tree_axis[1][2] + mocap[env._tree_mocap[0], 2], "below the tree top"
    assert float(env.ball_view(blocked)[3]) == 0.0
    # Without occlusion the same tree is transparent (the report's assumption).
    plain = pentapede.make_env()
    assert float(plain.ball_view(blocked)[3]) == 1.0


def test_segment_distance_hand_cases():
    d = geometry.segment_distance(
        jnp.array([0.0, -1.0, 0.5]),
        jnp.array([0.0, 1.0, 0.5]),
        jnp.array([0.3, 0.0, 0.0]),
        jnp.array([0.3, 0.0, 1.0]),
    )
    assert abs(float(d) - 0.3) < 1e-6  # crossing lines 0.3 apart
    d = geometry.segment_distance(
        jnp.array([0.0, 0.0, 2.0]),
        jnp.array([1.0, 0.0, 2.0]),
        jnp.array([0.5, 0.0, 0.0]),
        jnp.array([0.5, 0.0, 1.0]),
    )
    assert abs(float(d) - 1.0) < 1e-6  # passes 1 m above the top


def test_lowest_above_plane_hand_cases():
    up, origin = jnp.array([0.0, 0.0, 1.0]), jnp.zeros(3)
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    level = jnp.eye(3)
    rolled = jnp.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # 90 deg about x
    pitched = jnp.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # 45 deg about y
    box = jnp.array([0.5, 0.2, 0.1])
    cap = jnp.array([0.0, 0.0, 0.2])  # a capsule of half-length 0.2 along its z, radius 0.05
    pos = jnp.array([[0.0, 0.0, 0.3]] * 5)
    mat = jnp.stack([level, rolled, pitched, level, rolled])
    half = jnp.stack([box, box, box, cap, cap])
    radius = jnp.array([0.0, 0.0, 0.0, 0.05, 0.05])
    got = geometry.lowest_above_plane(pos, mat, half, radius, up, origin)
    expected = [
        0.3 - 0.1,  # level box: its bottom face
        0.3 - 0.2,  # rolled onto its side: the 0.2 half-width points down
        0.3 - (0.5 + 0.1) * c,  # pitched 45 deg: a corner 0.42 m below the centre, in the floor
        0.3 - 0.2 - 0.05,  # upright capsule: lower end of the segment less the radius
        0.3 - 0.05,  # lying capsule
    ]
    np.testing.assert_allclose(got, expected, atol=1e-6)
    lifted = geometry.lowest_above_plane(pos, mat, half, radius, up, jnp.array([0.0, 0.0, -0.5]))
    np.testing.assert_allclose(lifted, np.array(expected) + 0.5, atol=1e-6)


def _model_with_fall_pairs(m):
    """The shipped model plus the floor pairs it once had for falls (base box, thighs; condim 1)."""
    spec = mujoco.MjSpec.from_file(str(model.MODEL_PATH))
    for g in model.FALL_GEOMS:
        name = f"{model.FLOOR_GEOM}/{g}"
        spec.add_pair(name=name, geomname1=model.FLOOR_GEOM, geomname2=g, condim=1)
    with_pairs = spec.compile()
    assert with_pairs.npair == m.npair + len(model.FALL_GEOMS) and with_pairs.ngeom == m.ngeom
    return with_pairs


def _lowest_by_corners(m, d, g):
    """z of geom g's lowest point (floor z = 0): min over a box's 8 corners, or a capsule's
    segment ends less its radius. Numpy, for the test only."""
    pos, mat, size = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3), m.geom_size[g]
    if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
        return (pos + (signs * size) @ mat.T)[:, 2].min()
    ends = pos + np.outer([-1, 1], size[1] * mat[:, 2])
    return ends[:, 2].min() - size[0]


def test_ground_clearance_matches_floor_contacts(env):
    """A fall from geometry (the env's) = a floor contact with dist < 0 on the model with the
    base and thigh floor pairs put back, C MuJoCo's collider, over random poses of the robot
    and poses placed 0.01-0.1 mm either side of the threshold."""
    m = _model_with_fall_pairs(env.mj_model)
    floor = m.geom(model.FLOOR_GEOM).id
    fall = [m.geom(g).id for g in model.FALL_GEOMS]
    np.testing.assert_array_equal(env._fall_geoms, fall)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    limited = m.jnt_limited[1:].astype(bool)
    lo = np.where(limited, m.jnt_range[1:, 0], -math.pi)
    hi = np.where(limited, m.jnt_range[1:, 1], math.pi)

    def pose(z):
        quat = rng.normal(size=4)
        return np.concatenate(
            [rng.uniform(-2, 2, 2), [z], quat / np.linalg.norm(quat), rng.uniform(lo, hi)]
        )

    def place(qpos):
        d.qpos[:] = qpos
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)

    poses, margins = [], []
    for _ in range(1000):  # anywhere from the base in the floor to well above it
        poses.append(pose(rng.uniform(0.0, 0.8)))
        margins.append(np.nan)
    for _ in range(200):  # the lowest fall geom 0.1 mm or 0.01 mm from the floor
        qpos = pose(0.5)
        place(qpos)
        lowest = min(_lowest_by_corners(m, d, g) for g in fall)
        for margin in (-1e-4, -1e-5, 1e-5, 1e-4):
            poses.append(qpos + np.eye(m.nq)[2] * (margin - lowest))
            margins.append(margin)

    touching, xpos, xmat = [], [], []
    for qpos in poses:
        place(qpos)
        c = d.contact[: d.ncon]
        on_floor = ((c.geom1 == floor) & np.isin(c.geom2, fall)) | (
            (c.geom2 == floor) & np.isin(c.geom1, fall)
        )
        touching.append(bool((on_floor & (c.dist < 0)).any()))
        xpos.append(d.geom_xpos.copy())
        xmat.append(d.geom_xmat.reshape(-1, 3, 3).copy())
    touching, margins = np.array(touching), np.array(margins)

    @jax.jit
    def clearance(xpos, xmat):
        data = env._init_data
        return jax.vmap(lambda p, r: env.ground_clearance(data.replace(geom_xpos=p, geom_xmat=r)))(
            xpos, xmat
        )

    got = np.asarray(clearance(jnp.asarray(np.stack(xpos)), jnp.asarray(np.stack(xmat))))
    fell = (got < 0).any(-1)
    np.testing.assert_array_equal(fell, touching)
    near = np.isfinite(margins)
    np.testing.assert_array_equal(touching[near], margins[near] < 0)
    assert 0.2 < touching[~near].mean() < 0.8, "random poses: both falls and not"
    np.testing.assert_allclose(got[near].min(-1), margins[near], atol=2e-6)


def test_base_on_the_floor_ends_the_episode(still_env):
    """Upright with the legs up, the trunk box 1 cm into the floor: a fall, a termination (not
    a tilt, not a time limit). 1 cm above the floor: none."""
    env, step = still_env
    state = env.reset(jax.random.PRNGKey(11))
    legs = jnp.array([0.0, -1.0, -0.25] * 2 + [0.0, 1.0, 0.25] * 2)  # thighs level, shanks up
    action = jnp.full(18, 0.0).at[:12].set(legs)  # weakly typed, like the other still_env calls
    bottom = env.mj_model.geom(model.BASE_GEOM).size[2]  # 0.09 m below the base origin
    for z, fell in ((bottom - 0.01, 1.0), (bottom + 0.01, 0.0)):
        qpos = state.data.qpos.at[2].set(z).at[7:19].set(legs * LEG_SCALE)
        out = step(state.replace(data=state.data.replace(qpos=qpos)), action)
        clearance = np.asarray(env.ground_clearance(out.data))
        assert (clearance[0] < 0) == fell and (clearance[1:] > 0).all(), (z, clearance)
        assert float(out.metrics["fell"]) == fell and float(out.done) == fell, z
        assert float(out.info["truncation"]) == 0.0 and float(out.metrics["nan_reset"]) == 0.0
        up = np.asarray(out.data.xmat[env._base]).reshape(3, 3)[2, 2]
        assert up > 0.99, "upright: the fall is the floor's, not a tilt"


def test_exploded_physics_is_reset_and_counted(env, env_fns):
    reset, step = env_fns
    state = reset(jax.random.PRNGKey(8))
    bad = state.replace(data=state.data.replace(qvel=state.data.qvel.at[8].set(jnp.nan)))
    out = step(bad, jnp.zeros(18))
    assert float(out.metrics["nan_reset"]) == 1.0 and float(out.done) == 1.0
    assert float(out.info["truncation"]) == 0.0, "a reset after NaNs is not a time limit"
    assert np.all(np.isfinite(np.asarray(out.obs["privileged"])))
    assert np.all(np.isfinite(np.asarray(out.data.qpos)))
    assert float(out.reward) == 0.0


def test_time_limit_is_truncation_not_termination(rollout):
    _, states, _ = rollout
    done = np.asarray(states.done).astype(bool)
    trunc = np.asarray(states.info["truncation"]).astype(bool)
    fell = np.asarray(states.metrics["fell"]).astype(bool)
    step = np.asarray(states.info["step"])
    assert not (trunc & fell).any(), "a fall is a termination, never a truncation"
    assert np.all(trunc <= done)
    failed = done & ~trunc  # falls, and arm hits (random arm actions fold the arm in)
    assert np.all(failed[fell])
    standing = ~failed[: 2 * EPISODE_STEPS].any(0)  # envs that never failed in two episodes
    assert standing.any(), "some env must stand through its episodes"
    for b in np.flatnonzero(standing):
        np.testing.assert_array_equal(np.flatnonzero(trunc[: 2 * EPISODE_STEPS, b]), [24, 49])
        # After the auto-reset the step counter restarts for the new episode.
        assert step[24, b] == 0 and step[25, b] == 1


def test_staggered_reset_spreads_the_first_time_limits(env, env_fns):
    """Training resets start each env's first episode at a random step; the episodes are
    the same draws, only cut short, and such an env truncates at the time limit."""
    vec = pentapede.VecEnv(env, 64)
    key = jax.random.PRNGKey(5)
    plain = jax.jit(vec.reset)(key)
    staggered = jax.jit(lambda k: vec.reset(k, stagger=True))(key)
    assert (np.asarray(plain.info["step"]) == 0).all()
    steps = np.asarray(staggered.info["step"])
    assert steps.min() >= 0 and steps.max() < EPISODE_STEPS
    assert len(set(steps.tolist())) > EPISODE_STEPS // 2
    np.testing.assert_array_equal(staggered.data.mocap_pos, plain.data.mocap_pos)

    _, step = env_fns
    b = int(np.argmax(steps))
    state = jax.tree.map(lambda x: x[b], staggered)
    home = env.home_targets / env._action_scale  # the stand, in absolute actions
    for _ in range(EPISODE_STEPS - 1 - int(steps[b])):
        state = step(state, home)
        assert not state.done
    state = step(state, home)
    assert state.done and state.info["truncation"] == 1


def test_stationary_ball_stays_put(still_env):
    env, step = still_env
    state = env.reset(jax.random.PRNGKey(10))
    # Built like the fixed-camera test's actions (weakly typed), so the same compile serves.
    out = step(state, jnp.concatenate([jnp.full(12, 0.1), jnp.full(6, 0.5)]))
    np.testing.assert_allclose(
        np.asarray(out.data.mocap_pos[env._ball_mocap]),
        np.asarray(state.data.mocap_pos[env._ball_mocap]),
    )


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"reward": "eq4"}, "reward must be one of"),
        ({"ball_speed": -1.0}, "ball_speed must be >= 0"),
        ({"fov_deg": 200.0}, "fov_deg"),
        ({"history_length": 0}, "history_length"),
        ({"tree_spacing": 5.0}, "trees cannot be placed"),
        ({"ctrl_dt": 0.013}, "not a multiple"),
        ({"obstacle": False}, "unknown field"),
    ],
)
def test_bad_config_is_rejected(overrides, message):
    with pytest.raises(ValueError, match=message):
        pentapede.make_env(**overrides)


def test_env_overrides_parse_by_field_type():
    from pentapede.config import parse_overrides

    assert parse_overrides(["occlusion=true", "history_length=3", "s_dir=none"]) == {
        "occlusion": True,
        "history_length": 3,
        "s_dir": None,
    }
    with pytest.raises(ValueError, match="no EnvConfig field 'obstacle'; did you mean obstacles"):
        parse_overrides(["obstacle=false"])
    with pytest.raises(ValueError, match="'1.5' is not a int"):  # it was read as 1
        parse_overrides(["history_length=1.5"])
    with pytest.raises(ValueError, match="is not a bool"):
        parse_overrides(["obstacles=maybe"])


def test_a_brush_at_the_final_pose_alone_is_counted(env):
    """The LF shank swings outwards at 3 rad/s (about 4 mm per substep) towards a tree placed
    so that only the step's final pose is 0.5 mm into it: the step counts the contact.
    (Before, each substep tested the pose it started from, so this brush was counted one
    step late, and an episode's last pose never.) The tree's place and both gaps come from
    C MuJoCo's mj_geomDistance."""
    m = env.mj_model
    shank, tree = m.geom("LF_shank").id, env._tree_geoms[0]
    i = env._tree_mocap[0]
    probe = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, probe, m.keyframe(model.HOME_KEY).id)
    mujoco.mj_kinematics(m, probe)
    start_mid = probe.geom_xpos[shank].copy()
    probe.qpos[7] += 0.01  # which way LF_HAA moves the shank outwards (+y, the robot's left)
    mujoco.mj_kinematics(m, probe)
    outwards = np.sign(probe.geom_xpos[shank][1] - start_mid[1])
    data = env._init_data.replace(qvel=env._init_data.qvel.at[6].set(float(outwards) * 3.0))
    simulate = jax.jit(env.simulate)
    free, _ = simulate(data, env.home_targets)  # the trees parked far away: the swing alone

    def gap(qpos, tree_xy):
        d = mujoco.MjData(m)
        d.qpos[:] = qpos
        d.mocap_pos[:] = np.asarray(data.mocap_pos)
        d.mocap_pos[i, :2] = tree_xy
        mujoco.mj_kinematics(m, d)
        return mujoco.mj_geomDistance(m, d, shank, tree, 1.0, None)

    final_qpos = np.asarray(free.qpos)
    tree_xy = np.asarray(free.geom_xpos[shank][:2]) + [0.0, outwards * (model.TREE_RADIUS + 0.05)]
    for _ in range(3):  # move the tree across until the final pose is 0.5 mm in
        tree_xy[1] -= outwards * (gap(final_qpos, tree_xy) + 0.0005)
    assert gap(final_qpos, tree_xy) == pytest.approx(-0.0005, abs=1e-4)
    assert gap(np.asarray(data.qpos), tree_xy) > 0.01  # the start is well clear
    placed = data.replace(mocap_pos=data.mocap_pos.at[i, :2].set(jnp.asarray(tree_xy, jnp.float32)))
    out, sim = simulate(placed, env.home_targets)
    np.testing.assert_allclose(np.asarray(out.qpos), final_qpos, atol=1e-6)  # untouched swing
    assert float(sim["tree_touch"]) == 1.0 and float(sim["tree_contacts"]) >= 1.0
    # the tree clearance (tree_proximity's signal): the least pair distance of the poses,
    # here the final one's, as C MuJoCo's mj_geomDistance gives it; FAR with the trees away
    assert float(sim["tree_clearance"]) == pytest.approx(gap(final_qpos, tree_xy), abs=2e-5)
    assert float(simulate(data, env.home_targets)[1]["tree_clearance"]) == FAR
