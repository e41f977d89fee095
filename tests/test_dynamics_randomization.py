"""Randomized dynamics (pentapede.dynamics_randomization): the draws, their reach into the
physics, and the zero-width default that leaves the env as it was.

One 50-step rollout of 9 envs with chosen dynamics serves most tests: env 0 nominal, 1-4
delayed by 1-4 substeps, 5 with a 10 kg base payload, 6-7 on low and high friction, both
starting at 1 m/s forward, 8 kicked by the env with a 0.7 m/s draw at step 25. The plain
env runs the same episodes.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import pentapede
from pentapede import actuators
from pentapede import dynamics_randomization as dr
from pentapede.model import FOOT_GEOMS
from pentapede.observations import (
    BALL_SIZE,
    PRIVILEGED_BLOCKS,
    PRIVILEGED_SIZE,
    PROPRIO,
    privileged_slices,
)

# The training ranges (teacher-roa's), on a tree-free env kicked every 0.5 s.
RANGES = dict(
    ground_friction=(0.3, 1.25),
    base_payload=(0.0, 10.0),
    base_com_shift=0.05,
    link_mass_scale=(0.9, 1.1),
    kp_scale=(0.8, 1.2),
    kd_scale=(0.8, 1.2),
    torque_scale=(0.85, 1.1),
    armature_scale=(0.8, 1.2),
    hand_payload=(0.0, 0.3),
    action_delay=(0.0, 0.02),
    push_speed=(0.0, 1.0),
)
BASE = dict(obstacles=False, action_mode="offset", episode_seconds=2.0)
STEPS, PUSH_STEP = 50, 25
CASES = 9


@pytest.fixture(scope="module")
def envs():
    plain = pentapede.make_env(**BASE)
    randomized = pentapede.make_env(
        **BASE,
        **RANGES,
        randomize_dynamics=True,
        push_interval_seconds=PUSH_STEP * 0.02,
        proprio_history_length=3,
    )
    return plain, randomized


def case_dynamics(env):
    """The [9, ...] dynamics of the rollout's envs (see the module docstring): the cells of
    scripts/robustness.py's sweep (``pentapede.robustness.cell_dynamics``), so that the tests
    below show each shifted cell changing the physics as it should."""
    from pentapede import robustness

    rand = env.randomization
    rows = [robustness.cell_dynamics(rand, robustness.NOMINAL, 0.0)]
    rows += [robustness.cell_dynamics(rand, "delay", 5.0 * k) for k in range(1, 5)]  # substeps
    rows += [robustness.cell_dynamics(rand, "base_payload", 10.0)]
    rows += [robustness.cell_dynamics(rand, "friction", f) for f in (0.3, 1.25)]
    rows += [robustness.cell_dynamics(rand, "push", 0.7)]
    return jax.tree.map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *rows)


def reset_keys():
    keys = jax.random.split(jax.random.PRNGKey(3), CASES)
    return keys.at[7].set(keys[6])  # 6 and 7: the same episode


START_SPEED = np.zeros(CASES, np.float32)
START_SPEED[6:8] = 1.0  # m/s forward at the start: the same shove on two frictions
ACTION = 0.05 * np.cos(np.arange(18))  # a constant offset from the stand


def run(env, dynamics=None):
    """(first state, states [T, B]) of the cases' episodes under ACTION, no auto-reset."""
    reset, step = jax.vmap(env.reset), jax.vmap(env.step)

    @jax.jit
    def rollout(keys, dynamics, start_speed):
        state = reset(keys)
        if dynamics is not None:
            state = dr.fix_dynamics(state, env.randomization, dynamics)
        state = state.replace(
            data=state.data.replace(qvel=state.data.qvel.at[:, 0].add(start_speed))
        )
        actions = jnp.broadcast_to(jnp.asarray(ACTION, jnp.float32), (CASES, 18))

        def body(s, _):
            s = step(s, actions)
            return s, s

        return state, jax.lax.scan(body, state, None, length=STEPS)[1]

    return rollout(reset_keys(), dynamics, START_SPEED)


@pytest.fixture(scope="module")
def rollouts(envs):
    plain, randomized = envs
    return run(plain), run(randomized, case_dynamics(randomized))


def test_draws_lie_in_their_ranges_and_differ_per_env_and_reset(envs):
    _, env = envs
    draws = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 64))
    dyn = jax.tree.map(np.asarray, draws.info["dynamics"])
    for name, (lo, hi) in env.randomization.ranges().items():
        assert (dyn[name] >= lo).all() and (dyn[name] <= hi).all(), name
        flat = dyn[name].reshape(64, -1)
        assert len({tuple(r) for r in flat}) == 64, f"{name}: two resets drew the same"
    assert np.abs(dyn["base_com_shift"]).max() <= 0.05
    assert set(dyn["action_delay"].tolist()) == {0, 1, 2, 3, 4}  # 0-20 ms in 5 ms substeps
    extrinsics = np.asarray(draws.obs["extrinsics"])
    assert extrinsics.shape == (64, env.randomization.extrinsics_size)
    assert np.allclose(extrinsics, jax.vmap(env.randomization.extrinsics)(draws.info["dynamics"]))
    assert np.abs(extrinsics).max() <= 1.0 + 1e-6  # the ranges sit within the spreads


def _max_abs_corr(a: np.ndarray, b: np.ndarray) -> float:
    """The largest |correlation| between a column of a [N, p] and one of b [N, q] (columns
    that do not vary left out)."""
    a, b = a[:, a.std(0) > 0], b[:, b.std(0) > 0]
    za, zb = (a - a.mean(0)) / a.std(0), (b - b.mean(0)) / b.std(0)
    return float(np.abs(za.T @ zb / a.shape[0]).max())


def test_no_dynamics_or_noise_draw_follows_the_ball_target_or_trees():
    """Each reset's keys are one split (RESET_KEYS): over 512 resets no drawn dynamics value
    and no observation-noise value correlates with the ball's start, its target or a tree.
    (Drawn from fold_in salts, friction was an affine function of the ball's start x: the
    correlation was 0.99999999.) With 512 resets an independent pair's correlation has a
    standard error of 0.044: the bound 0.2 is 4.5 of them."""
    env = pentapede.make_env(**RANGES, randomize_dynamics=True, observation_noise=1.0)
    clean = pentapede.make_env()
    keys = jax.random.split(jax.random.PRNGKey(3), 512)
    first = jax.jit(jax.vmap(env.reset))(keys)
    plain = jax.jit(jax.vmap(clean.reset))(keys)
    where = jax.vmap(env.layout)(first.data)
    scene = np.concatenate(
        [
            np.asarray(where["ball"]),
            np.asarray(first.info["ball_target"]),
            np.asarray(where["trees"][:, :, :2]).reshape(512, -1),
        ],
        axis=1,
    )
    assert np.array_equal(scene[:, :3], np.asarray(jax.vmap(clean.layout)(plain.data)["ball"]))
    extrinsics = np.asarray(first.obs["extrinsics"])
    noise = np.asarray(first.obs["privileged"] - plain.obs["privileged"])
    assert _max_abs_corr(extrinsics, scene) < 0.2
    assert _max_abs_corr(noise, scene) < 0.2
    assert _max_abs_corr(noise, extrinsics) < 0.2


def test_dynamics_hold_for_the_episode(rollouts, envs):
    _, (first, states) = rollouts
    for name, value in first.info["dynamics"].items():
        assert np.array_equal(
            np.asarray(states.info["dynamics"][name]),
            np.broadcast_to(value, states.info["dynamics"][name].shape),
        ), name
    assert np.array_equal(states.obs["extrinsics"][-1], first.obs["extrinsics"])


def test_zero_width_ranges_draw_the_model_own_dynamics():
    env = pentapede.make_env(**BASE, randomize_dynamics=True)
    rand = env.randomization
    draw = rand.draw(jax.random.PRNGKey(5))
    nominal = rand.nominal()
    for name in nominal:
        assert np.array_equal(np.asarray(draw[name]), np.asarray(nominal[name])), name
    assert not np.asarray(rand.extrinsics(draw)).any()


# The plain rollout as the env ran it before the sim-to-real hooks (main at 9f5fce2, with
# the suite's XLA option), the same episodes bit for bit there (checked by hand: 300 VecEnv
# steps with auto-resets, the default and teacher envs, every array equal). Recorded: sum |x|
# over the first 10 steps, per case, of qpos, qvel, obs["privileged"] and reward (another
# XLA program of the same physics rounds them apart by < 1e-4: a contact-rich rollout
# spreads rounding, so later steps are not held); the last step's key and ball, exactly.
TODAYS_FIGURES = np.array([
    [102.120065452, 102.120065452, 102.120065452, 102.120065452, 102.120065452, 102.120065452,
     102.035691400, 102.035691400, 102.120065452],
    [114.489968083, 114.489968083, 114.489968083, 114.489968083, 114.489968083, 114.489968083,
     149.011622668, 149.011622668, 114.489968083],
    [216.977054916, 288.928687214, 216.977054916, 216.977054916, 216.977054916, 216.977054916,
     305.871350670, 305.871350670, 283.340956657],
    [0.0, 3.377967358, 0.0, 0.0, 0.0, 0.0, 4.551963300, 4.551963300, 3.114206225],
])  # fmt: skip
TODAYS_KEY = [945890183, 2342692871]  # info["rng"] of case 0 after the last step
TODAYS_BALL = np.array([
    [-3.24192095, -1.45626760, 1.05398023], [1.86040866, -0.33466852, 1.39340639],
    [3.04172134, -2.96547556, 1.12366271], [0.48033598, 1.54201317, 1.18116117],
    [1.78277838, 1.66589260, 1.23160839], [-0.62586051, 0.91107059, 1.72275150],
    [1.73916864, -0.81890559, 0.94945198], [1.73916864, -0.81890559, 0.94945198],
    [2.09321022, -0.83327430, 0.94428390],
])  # fmt: skip


def test_the_plain_env_plays_as_recorded(rollouts):
    """The plain env (every range at its zero-width default) rolls out as the env did before
    the sim-to-real hooks: the same keys and ball, and physics and observations within 1e-3 of
    the recorded figures (ten times the rounding spread; a substep of delay, a motor gain, a
    mass, observation noise or another draw of the episode moves them further)."""
    (_, plain), _ = rollouts
    fields = (plain.data.qpos, plain.data.qvel, plain.obs["privileged"], plain.reward)
    figures = np.stack([
        np.abs(np.asarray(v[:10], np.float64)).reshape(10, CASES, -1).sum((0, 2)) for v in fields
    ])  # fmt: skip
    np.testing.assert_allclose(figures, TODAYS_FIGURES, rtol=1e-3, atol=1e-6)
    assert np.asarray(plain.info["rng"][-1, 0]).tolist() == TODAYS_KEY
    np.testing.assert_allclose(plain.data.mocap_pos[-1, :, 0], TODAYS_BALL, rtol=0, atol=1e-6)
    assert set(plain.obs) == {"privileged", "state"}  # no sim-to-real observation added


def test_nominal_dynamics_reproduce_the_env_bit_for_bit(rollouts):
    """Env 0 runs the randomized code path (per-env model and motors, the delay's select,
    pushes, the history) on the model's own values: every array equals the plain env's (the
    other draws of the episode, ball and forest, are untouched too)."""
    (plain_first, plain), (_, rand) = rollouts
    for name in ("qpos", "qvel", "mocap_pos", "qacc_warmstart"):
        a, b = getattr(plain.data, name)[:, 0], getattr(rand.data, name)[:, 0]
        assert np.array_equal(np.asarray(a), np.asarray(b)), name
    for tree_a, tree_b in ((plain.obs, rand.obs), (plain.metrics, rand.metrics)):
        for key, a in tree_a.items():
            assert np.array_equal(np.asarray(a[:, 0]), np.asarray(tree_b[key][:, 0])), key
    assert np.array_equal(plain.reward[:, 0], rand.reward[:, 0])
    assert np.array_equal(plain.info["rng"][:, 0], rand.info["rng"][:, 0])


def _c_mujoco_step(env, delay: int) -> np.ndarray:
    """qpos, qvel after one control step of C MuJoCo (float64) from home: the stand's targets
    for ``delay`` substeps, then ACTION's (the env's motor law before every substep)."""
    m = env.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.keyframe("home").id)
    mujoco.mj_forward(m, d)
    motors, home = actuators.from_model(m), np.asarray(env.home_targets, np.float64)
    new = np.asarray(env.joint_targets(jnp.asarray(ACTION, jnp.float32)), np.float64)
    for i in range(env.substeps):
        aim = home if i < delay else new
        torque, _ = actuators.pd_torque(motors, aim, d.qpos[7:25], d.qvel[6:24])
        d.ctrl[:] = np.asarray(torque)
        mujoco.mj_step(m, d)
    return np.concatenate([d.qpos, d.qvel])


def test_a_delay_of_k_substeps_delays_the_torque_by_k(rollouts, envs):
    """After the first step (the stand's targets before it), the env delayed by k substeps
    matches C MuJoCo delayed by k, and no other k."""
    _, env = envs
    _, (_, states) = rollouts
    mjx_state = np.concatenate([states.data.qpos[0], states.data.qvel[0]], axis=-1)  # [B, n]
    reference = np.stack([_c_mujoco_step(env, k) for k in range(env.substeps + 1)])
    for k in range(env.substeps + 1):
        errors = np.abs(reference - mjx_state[k]).max(axis=1)
        assert np.argmin(errors) == k, (k, errors)
        assert errors[k] < 0.1 * np.delete(errors, k).min(), (k, errors)


def test_an_absolute_action_env_delays_from_the_stand_at_an_episode_start():
    """With absolute targets the reset's prev_action 0 is 0 rad, not the stand: the first
    step's delayed substeps must still hold the stand the robot starts in (issue 27), as C
    MuJoCo delayed by 4 substeps does (they aimed at 0 rad before, 0.1+ rad off)."""
    env = pentapede.make_env(**{**BASE, "action_mode": "absolute"}, randomize_dynamics=True,
                             action_delay=(0.0, 0.02))  # fmt: skip
    one = env.randomization.nominal()
    one["action_delay"] = jnp.asarray(env.substeps, jnp.int32)
    dyn = jax.tree.map(lambda x: x[None], one)
    first = dr.fix_dynamics(jax.vmap(env.reset)(jax.random.PRNGKey(0)[None]), env.randomization,
                            dyn)  # fmt: skip
    action = jnp.asarray(ACTION, jnp.float32)[None]
    out = jax.jit(jax.vmap(env.step))(first, action)
    mjx_state = np.concatenate([out.data.qpos[0], out.data.qvel[0]])
    reference = _c_mujoco_step(env, env.substeps)
    assert np.abs(reference - mjx_state).max() < 1e-3, np.abs(reference - mjx_state).max()


def test_a_push_changes_the_base_velocity_by_its_draw(rollouts):
    """Env 8 is kicked by 0.7 m/s at step 25 (after its physics): until then it equals env 0,
    then its horizontal velocity differs by exactly a 0.7 m/s vector."""
    _, (_, states) = rollouts
    qvel = np.asarray(states.data.qvel)
    assert np.array_equal(qvel[: PUSH_STEP - 1, 8], qvel[: PUSH_STEP - 1, 0])
    kick = qvel[PUSH_STEP - 1, 8] - qvel[PUSH_STEP - 1, 0]
    assert abs(np.linalg.norm(kick[:2]) - 0.7) < 1e-5, kick
    assert np.abs(kick[2:]).max() == 0.0
    assert np.linalg.norm(
        states.obs["privileged"][PUSH_STEP - 1, 8, privileged_slices()["base_linvel"]]
        - states.obs["privileged"][PUSH_STEP - 1, 0, privileged_slices()["base_linvel"]]
    ) == pytest.approx(0.7, abs=1e-5)


def test_payload_and_friction_reach_the_physics(rollouts, envs):
    """A 10 kg payload sinks the stand; on friction 0.3 the same shove slides the feet
    further than on 1.25: the path the four feet travel while on the floor, summed over the
    whole second (0.82 m against 0.30 here). Not one moment's displacement: the feet slides
    at 0.5 s measured 0.086 against 0.049 on one build and 0.136 against 0.049 on another
    (and 0.78x at 0.04 s), since the shoved stand is chaotic; the summed path keeps its
    ratio near 2.7 and the bound is 1.5."""
    _, env = envs
    _, (_, states) = rollouts
    z = np.asarray(states.data.qpos[:, :, 2])
    settled = slice(STEPS - 10, STEPS)  # 0.8-1 s: C MuJoCo sinks 5 mm by then
    sink = z[settled, 0].mean() - z[settled, 5].mean()
    assert sink > 0.002, sink
    m = env.mj_model
    feet = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in FOOT_GEOMS]
    pos = np.asarray(states.data.geom_xpos[:, :, feet])  # [T, B, 4, 3]
    on_floor = pos[1:, ..., 2] < m.geom_size[feet[0], 0] + 0.01  # the sphere's radius + 1 cm
    moved = np.linalg.norm(np.diff(pos[..., :2], axis=0), axis=-1)  # [T - 1, B, 4], m
    path = (moved * on_floor).sum((0, 2))
    assert path[6] > 1.5 * path[7], path


def test_proprio_history_stacks_the_noisy_proprioception_newest_first(rollouts):
    _, (first, states) = rollouts
    # the student's obs["state"] stays the privileged obs less the ball: no extrinsics in it
    assert states.obs["state"].shape[-1] == PRIVILEGED_SIZE - BALL_SIZE
    assert np.array_equal(states.obs["state"], states.obs["privileged"][..., BALL_SIZE:])
    width = PROPRIO.size
    history = np.asarray(states.obs["proprio_history"]).reshape(STEPS, CASES, 3, width)
    now = np.asarray(states.obs["privileged"])[..., PROPRIO]
    assert np.array_equal(history[:, :, 0], now)
    assert np.array_equal(history[1:, :, 1], now[:-1])
    assert np.array_equal(history[2:, :, 2], now[:-2])
    start = np.asarray(first.obs["proprio_history"]).reshape(CASES, 3, width)
    assert np.array_equal(start, np.repeat(start[:, :1], 3, axis=1))  # a reset repeats its first


def test_observation_noise_touches_the_proprioception_only():
    """legged_gym's noise: uniform within its scales on velocities, gravity and joints; the
    ball, the trees and the previous action stay exact."""
    keys = jax.random.split(jax.random.PRNGKey(1), 32)
    clean = jax.jit(jax.vmap(pentapede.make_env(**BASE).reset))(keys).obs["privileged"]
    noisy_env = pentapede.make_env(**BASE, observation_noise=1.0)
    noisy = jax.jit(jax.vmap(noisy_env.reset))(keys).obs["privileged"]
    diff = np.abs(np.asarray(noisy) - np.asarray(clean))
    scales = dr.noise_scales(PRIVILEGED_BLOCKS)
    assert (diff <= scales + 1e-6).all()
    assert (diff[:, scales == 0] == 0).all()
    for name, scale in dr.NOISE_SCALES.items():
        assert diff[:, privileged_slices()[name]].max() > 0.5 * scale, name
    # the critic's observation keeps the exact values, its bootstrap (final_obs) too
    state = jax.jit(jax.vmap(noisy_env.reset))(keys)
    assert np.array_equal(np.asarray(state.obs["privileged_exact"]), np.asarray(clean))
    stepped = jax.jit(jax.vmap(noisy_env.step))(state, jnp.zeros((32, 18)))
    final = stepped.info["final_obs"]
    assert not np.array_equal(
        np.asarray(final["privileged"]), np.asarray(final["privileged_exact"])
    )
    from teacher import presets

    assert presets.make_config("teacher-roa").train.critic_obs_key.startswith("privileged_exact+")


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"base_payload": (0.0, 5.0)}, "randomize_dynamics is false"),
        ({"randomize_dynamics": True, "kp_scale": (1.2, 0.8)}, "low <= high"),
        ({"randomize_dynamics": True, "ground_friction": (0.0, 1.0)}, "must be > 0"),
        ({"randomize_dynamics": True, "action_delay": (0.0, 0.03)}, "one control period"),
        ({"observation_noise": -1.0}, "observation_noise must be >= 0"),
    ],
)
def test_bad_sim_to_real_config_is_rejected(overrides, message):
    with pytest.raises(ValueError, match=message):
        pentapede.make_config(**overrides)


def test_sim_to_real_overrides_parse_from_the_command_line():
    from pentapede.config import parse_overrides

    assert parse_overrides(["ground_friction=0.3,1.25"]) == {"ground_friction": (0.3, 1.25)}
    assert parse_overrides(["ground_friction=none"]) == {"ground_friction": None}


# ------------------------------------------------------------- each draw reaches the physics
# One draw at a time at an end of its training range (the review measured each of
# these by hand): case 0 nominal, the others one quantity each.
REACH = {
    "kp_high": ("kp_scale", 1.2),
    "kp_low": ("kp_scale", 0.8),
    "kd_high": ("kd_scale", 1.2),
    "torque_low": ("torque_scale", 0.85),
    "armature_high": ("armature_scale", 1.2),
    "link_mass_high": ("link_mass_scale", 1.1),
    "com_forward": ("base_com_shift", (0.05, 0.0, 0.0)),
    "hand_payload": ("hand_payload", 0.3),
}
REACH_STEPS = 50


def reach_dynamics(env):
    rows = [env.randomization.nominal() for _ in range(1 + len(REACH))]
    for row, (name, value) in zip(rows[1:], REACH.values(), strict=True):
        row[name] = jnp.broadcast_to(jnp.asarray(value, jnp.float32), row[name].shape)
    return jax.tree.map(lambda *x: jnp.stack(x), *rows)


@pytest.fixture(scope="module")
def reach_rollout(envs):
    """States [T, 1 + len(REACH)] of the same episode (one reset key) under ACTION, each case
    with its one draw, and the cases' dynamics."""
    _, env = envs
    dyn = reach_dynamics(env)
    n = 1 + len(REACH)
    reset, step = jax.vmap(env.reset), jax.vmap(env.step)

    @jax.jit
    def rollout(dyn):
        keys = jnp.tile(jax.random.PRNGKey(11), (n, 1))  # one episode, n dynamics
        state = dr.fix_dynamics(reset(keys), env.randomization, dyn)
        actions = jnp.broadcast_to(jnp.asarray(ACTION, jnp.float32), (n, 18))

        def body(s, _):
            s = step(s, actions)
            return s, s

        return jax.lax.scan(body, state, None, length=REACH_STEPS)[1]

    return rollout(dyn), dyn


def test_each_draw_sets_its_model_and_motor_fields(envs):
    """The per-env model and motors that the physics steps with hold each draw exactly."""
    _, env = envs
    rand, m = env.randomization, env.mjx_model
    dyn = reach_dynamics(env)
    case = {name: i + 1 for i, name in enumerate(REACH)}

    def model(name):
        return rand.model(m, jax.tree.map(lambda x: x[case[name]], dyn))

    def motors(name):
        return rand.motors(env.motors, jax.tree.map(lambda x: x[case[name]], dyn))

    mass, robot, ctrl = np.asarray(m.body_mass), rand.robot_bodies, np.asarray(m.actuator_ctrlrange)
    assert np.allclose(motors("kp_high").kp, 1.2 * env.motors.kp)
    assert np.allclose(motors("kp_low").kp, 0.8 * env.motors.kp)
    assert np.allclose(motors("kd_high").kd, 1.2 * env.motors.kd)
    low = motors("torque_low")
    assert np.allclose(low.peak, 0.85 * env.motors.peak)
    assert np.allclose(low.limit, 0.85 * env.motors.limit)
    assert np.allclose(model("torque_low").actuator_ctrlrange, 0.85 * ctrl)
    armature = np.asarray(model("armature_high").dof_armature)
    assert np.allclose(armature[6:], 1.2 * np.asarray(m.dof_armature)[6:])
    assert np.allclose(np.asarray(model("link_mass_high").body_mass)[robot], 1.1 * mass[robot])
    ipos = np.asarray(model("com_forward").body_ipos)[rand.base]
    assert np.allclose(ipos - np.asarray(m.body_ipos)[rand.base], (0.05, 0.0, 0.0))
    added = np.asarray(model("hand_payload").body_mass) - mass
    assert np.isclose(added[rand.hand], 0.3) and np.isclose(np.abs(added).sum(), 0.3)


def test_each_draw_moves_the_physics(reach_rollout, envs):
    """Each draw changes the episode from its first second on (nothing drops it on the way to
    the integrator), the way its physics says: stiffer gains hold the joints nearer their
    targets, a payload in the hand lowers the hand, heavier links sink the stand, a lower
    torque bound caps the motors lower."""
    _, env = envs
    states, _ = reach_rollout
    qpos = np.asarray(states.data.qpos)
    case = {name: i + 1 for i, name in enumerate(REACH)}
    for name, i in case.items():
        assert np.abs(qpos[:, i] - qpos[:, 0]).max() > 1e-4, name
    targets = np.asarray(env.joint_targets(jnp.asarray(ACTION, jnp.float32)))
    error = np.abs(qpos[-10:, :, 7:] - targets).mean((0, 2))  # the last 0.2 s, every joint
    assert error[case["kp_high"]] < error[0] < error[case["kp_low"]], error
    hand = np.asarray(states.data.xpos)[-10:, :, env.randomization.hand, 2].mean(0)
    assert hand[case["hand_payload"]] < hand[0] - 1e-4, hand
    base_z = qpos[-10:, :, 2].mean(0)
    assert base_z[case["link_mass_high"]] < base_z[0], base_z
    ctrl = np.abs(np.asarray(states.data.ctrl))
    assert (ctrl[:, case["torque_low"]] <= 0.85 * env.motors.limit + 1e-4).all()


# ------------------------------------------------ zero width, auto-reset redraws, noise
def test_zero_width_ranges_reproduce_the_plain_env_bit_for_bit(rollouts):
    """The randomized code path with every range at zero width, drawing its own dynamics
    (not fixed ones): every array of the rollout equals the plain env's."""
    (_, plain), _ = rollouts
    _, zero = run(pentapede.make_env(**BASE, randomize_dynamics=True))
    for name in ("qpos", "qvel", "mocap_pos", "qacc_warmstart"):
        assert np.array_equal(np.asarray(getattr(plain.data, name)),
                              np.asarray(getattr(zero.data, name))), name  # fmt: skip
    for key, a in plain.obs.items():
        assert np.array_equal(np.asarray(a), np.asarray(zero.obs[key])), key
    assert np.array_equal(np.asarray(plain.reward), np.asarray(zero.reward))
    assert np.array_equal(np.asarray(plain.info["rng"]), np.asarray(zero.info["rng"]))


SHORT = dict(BASE, episode_seconds=0.1, **RANGES, randomize_dynamics=True)  # 5-step episodes


def _auto_reset_rollout(**extra):
    """States [12, 4] of a VecEnv of 4 envs (auto-resets every 5 steps) under ACTION."""
    vec = pentapede.VecEnv(pentapede.make_env(**SHORT, **extra), 4)
    actions = jnp.broadcast_to(jnp.asarray(ACTION, jnp.float32), (4, 18))

    @jax.jit
    def rollout(key):
        def body(s, _):
            s = vec.step(s, actions)
            return s, s

        return jax.lax.scan(body, vec.reset(key), None, length=12)[1]

    return rollout(jax.random.PRNGKey(8))


@pytest.fixture(scope="module")
def auto_reset_rollouts():
    return _auto_reset_rollout(), _auto_reset_rollout(observation_noise=1.0)


def test_an_auto_reset_draws_new_dynamics(auto_reset_rollouts):
    """An episode keeps its draws for its 5 steps; the VecEnv's auto-reset draws anew, per env,
    and the extrinsics follow."""
    states, _ = auto_reset_rollouts
    done = np.asarray(states.done)
    assert done[4].all() and not done[:4].any()  # steps 1-5, then a new episode
    for name, value in states.info["dynamics"].items():
        v = np.asarray(value).reshape(12, 4, -1)
        assert np.array_equal(v[0], v[3]), name  # one episode: the same draw
        if name in ("action_delay",):
            continue  # five values: two envs may draw one again
        assert (v[5] != v[3]).any(-1).all(), name  # every env drew anew at its reset
    ext = np.asarray(states.obs["extrinsics"])
    assert not np.array_equal(ext[5], ext[3]) and np.array_equal(ext[0], ext[3])


def test_observation_noise_stays_out_of_the_physics_and_the_reward(auto_reset_rollouts):
    """The same episodes with and without observation noise: the actor's observation
    differs, the physics, the rewards, the episode ends and the critic's exact observation
    are the same, bit for bit."""
    clean, noisy = auto_reset_rollouts
    assert not np.array_equal(
        np.asarray(clean.obs["privileged"]), np.asarray(noisy.obs["privileged"])
    )
    for name in ("qpos", "qvel"):
        assert np.array_equal(np.asarray(getattr(clean.data, name)),
                              np.asarray(getattr(noisy.data, name))), name  # fmt: skip
    assert np.array_equal(np.asarray(clean.reward), np.asarray(noisy.reward))
    assert np.array_equal(np.asarray(clean.done), np.asarray(noisy.done))
    assert np.array_equal(np.asarray(clean.obs["privileged_exact"]),
                          np.asarray(noisy.obs["privileged_exact"]))  # fmt: skip
