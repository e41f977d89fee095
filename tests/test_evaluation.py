"""The evaluation's metrics on scripted policies whose answers are known."""

import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pentapede
from pentapede import deterministic_ops, evaluation

EPISODES = 6


@pytest.fixture(scope="module")
def still_env():
    # Stationary ball, no trees, 6 s episodes: a robot that holds `home` stays put, so
    # every metric follows from the first state.
    return pentapede.make_env(obstacles=False, moving_ball=False, episode_seconds=6.0)


def hold_home(env):
    home = env.home_targets / env._action_scale  # the stand, in absolute actions
    return lambda state: jnp.broadcast_to(home, (state.reward.shape[0], env.action_size))


def test_metrics_of_a_robot_holding_still(still_env):
    env = still_env
    seed = 3
    metrics = evaluation.evaluate(env, hold_home(env), EPISODES, seed)

    first = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(seed), EPISODES))
    alpha = np.asarray(first.obs["privileged"][:, 0])
    dist = np.asarray(first.metrics["xy_distance"])
    steps = env.config.episode_steps
    s_dir, s_pos = env.config.scales
    # The direction term is tiny (s_dir = 0.005); the position term dominates the return.
    expected_return = np.mean(alpha * s_pos / (1 + dist**2)) * steps

    assert metrics["episodes"] == EPISODES
    assert metrics["episode_length"] == steps
    assert metrics["gpu_ops"] == "deterministic"  # compiled with XLA's option (a CPU accepts it)
    assert metrics["fall_rate"] == 0.0
    assert metrics["tree_collision_rate"] == 0.0
    assert metrics["in_view"] == pytest.approx(alpha.mean(), abs=0.02)
    assert metrics["xy_distance"] == pytest.approx(dist.mean(), abs=0.05)
    assert metrics["return"] == pytest.approx(expected_return, rel=0.05, abs=s_dir * steps)
    # The gait of a stand: it drops 2 cm onto its feet at the start (joints up to ~2.5 rad/s
    # for a few steps), then holds still; no torque at the motors' bounds; one action change,
    # from the reset's zero previous action to the home action, in `steps`.
    home = np.clip(np.asarray(env.home_targets / env._action_scale), -1, 1)  # as the env clips
    assert metrics["joint_speed_max"] < 3.0
    assert metrics["joint_speed_p99"] < 2.0 and metrics["joint_speed_mean"] < 0.1
    assert metrics["joint_speed_within_limit"] == 1.0
    assert metrics["torque_limit_share"] == 0.0
    assert metrics["mechanical_power"] < 20.0  # W
    assert metrics["action_rate"] == pytest.approx(np.sum(home**2) / steps, rel=1e-4)
    assert metrics["arm_hit_rate"] == 0.0 and metrics["arm_hits_per_episode"] == 0.0


def test_a_collapsing_robot_falls_every_episode(still_env):
    env = still_env

    def collapse(state):
        # Hips spread out and knees straight: the base drops to the floor.
        a = jnp.zeros(env.action_size).at[jnp.array([0, 3, 6, 9])].set(jnp.array([1, -1, 1, -1.0]))
        a = a.at[jnp.array([1, 4])].set(1.0).at[jnp.array([7, 10])].set(-1.0)
        return jnp.broadcast_to(a, (state.reward.shape[0], env.action_size))

    # The Python-loop path: its jitted env step is the same computation for any policy,
    # so this shares its compile with test_python_loop_matches_jitted_scan.
    metrics = evaluation.evaluate(env, collapse, EPISODES, seed=4, jittable=False)
    assert metrics["fall_rate"] == 1.0
    assert metrics["episode_length"] < env.config.episode_steps


def test_python_loop_matches_jitted_scan(still_env):
    env = still_env
    policy = hold_home(env)
    jitted = evaluation.evaluate(env, policy, EPISODES, seed=3)
    looped = evaluation.evaluate(env, policy, EPISODES, seed=3, jittable=False)
    # Two XLA programs of one computation: they round differently (most without XLA's
    # CPU fusion emitters, pentapede.xla_cpu), and 300 steps of contact physics carry it
    # to 0.17 % of the return and 0.02 % of the distance (measured). A step more or less,
    # or another reset, changes the counts below and 0.33 % of the return.
    for key in ("in_view", "fall_rate", "episode_length"):
        assert looped[key] == jitted[key], key
    for key in ("return", "xy_distance"):
        assert looped[key] == pytest.approx(jitted[key], rel=3e-3), key
    # Another Python-loop evaluation of the env (and its first step) runs the program the
    # first step of the first one compiled.
    evaluation.evaluate(env, policy, EPISODES, seed=5, jittable=False)
    assert evaluation._advance_fn(env, deterministic_ops.EVALUATION)._cache_size() == 1


def test_zero_episodes_is_an_error(still_env):
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        evaluation.evaluate(still_env, hold_home(still_env), 0, seed=0)


def test_every_evaluation_program_is_compiled_with_its_ops(monkeypatch):
    """The episodes' programs are made by deterministic_ops.jit, which hands jax.jit the
    option: a program jitted in evaluation.py by hand would run on XLA's own GPU ops."""
    source = inspect.getsource(evaluation)
    assert "jax.jit" not in source and source.count("deterministic_ops.jit(") == 3
    seen = []
    monkeypatch.setattr(jax, "jit", lambda fn, **kwargs: seen.append(kwargs) or fn)
    deterministic_ops.jit(abs, "deterministic")
    deterministic_ops.jit(abs, "default", donate_argnums=0)
    assert seen == [
        {"compiler_options": {"xla_gpu_deterministic_ops": True}},
        {"compiler_options": None, "donate_argnums": 0},
    ]


def test_unknown_gpu_ops_are_an_error(still_env):
    with pytest.raises(ValueError, match="ops must be one of"):
        evaluation.evaluate(still_env, hold_home(still_env), 2, seed=0, ops="exact")


def test_percentile_of_histogram():
    # 100 samples: 90 in bin 0 ([0, 0.05)), 9 in bin 3, 1 in bin 10. The 99th: bin 3's top.
    counts = np.zeros(20)
    counts[[0, 3, 10]] = [90, 9, 1]
    assert evaluation.percentile_of_histogram(counts, 0.99, 0.05) == pytest.approx(0.2)
    assert evaluation.percentile_of_histogram(counts, 0.5, 0.05) == pytest.approx(0.05)
    assert evaluation.percentile_of_histogram(counts, 1.0, 0.05) == pytest.approx(0.55)


def _sums(**values):
    """Episode sums of 4 episodes for summarize: zeros but for ``values``."""
    sums = {k: np.zeros(4) for k in evaluation.update_keys()}
    sums["speed_hist"] = np.zeros((4, evaluation.SPEED_BINS))
    sums["speed_hist"][:, 0] = 1.0
    sums.update({k: np.asarray(v, np.float64) for k, v in values.items()})
    return sums


def test_xy_distance_is_none_when_every_episode_ends_early():
    """Four episodes that all fell before 5 s: no distance to report, not 0 m (the best)."""
    m = evaluation.summarize(_sums(steps=[100, 120, 80, 200], fell=[1, 1, 1, 1]))
    assert m["xy_distance"] is None and m["settled_share"] == 0.0
    # one of them lived past 5 s (late steps 50, settled): its distance alone counts
    m = evaluation.summarize(
        _sums(
            steps=[100, 300, 80, 200],
            late_steps=[0, 50, 0, 0],
            settled=[0, 1, 0, 0],
            xy_distance=[0, 25.0, 0, 0],
            fell=[1, 1, 1, 1],
        )
    )
    assert m["xy_distance"] == pytest.approx(0.5) and m["settled_share"] == 0.25


def test_safety_rates_per_1000_alive_steps():
    """2 falls, 30 tree-contact steps and 5 arm-hit steps in 4,000 alive steps: 0.5, 7.5 and
    1.25 per 1,000 steps, whatever the episodes' lengths; the per-episode rates beside."""
    m = evaluation.summarize(
        _sums(
            steps=[1000, 2000, 500, 500],
            fell=[1, 0, 1, 0],
            tree_contacts=[10, 20, 0, 0],
            tree_hit=[1, 1, 0, 0],
            arm_hit_steps=[0, 0, 5, 0],
            arm_hit=[0, 0, 1, 0],
        )
    )
    assert m["falls_per_1000_steps"] == pytest.approx(0.5)
    assert m["tree_contacts_per_1000_steps"] == pytest.approx(7.5)
    assert m["arm_hits_per_1000_steps"] == pytest.approx(1.25)
    assert m["fall_rate"] == 0.5 and m["tree_collision_rate"] == 0.5 and m["arm_hit_rate"] == 0.25
