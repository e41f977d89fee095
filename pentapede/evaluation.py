"""Seeded, batched evaluation episodes and the task's metrics, for any policy.

A policy here is ``act_fn(state) -> action [B, 18]`` on a batched ``State``: a teacher
reads ``state.obs``; a student renders from ``state.data`` first. Each of the N
episodes runs once, to its end, from the key ``split(PRNGKey(seed), N)[i]``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from pentapede import deterministic_ops
from pentapede.env import PentapedeEnv

SETTLE_SECONDS = 5.0  # xy_distance counts only after this much of an episode
PER_STEPS = 1000.0  # the safety rates' unit: events per this many alive steps
MOTOR_SPEED_LIMIT = 7.5  # rad/s, ANYdrive's no-load speed: the leg joints' speed goal
SPEED_BIN = 0.05  # rad/s, width of the leg joint-speed histogram's bins (for its p99)
SPEED_BINS = 2000  # up to 100 rad/s (EnvConfig.max_joint_speed's default), the last open


def _accumulate(env: PentapedeEnv):
    """The per-step update of running sums (pure; shapes [B], the histogram [B, bins])."""
    settle = int(round(SETTLE_SECONDS / env.config.ctrl_dt))

    def update(sums, state, t):
        alive = sums["alive"]
        late = alive * (t >= settle)
        m = state.metrics
        speed = jnp.abs(state.data.qvel[:, 6:18])  # [B, 12] leg joints, rad/s
        bins = jnp.minimum((speed / SPEED_BIN).astype(jnp.int32), SPEED_BINS - 1)
        hist = jax.vmap(lambda b: jnp.zeros(SPEED_BINS).at[b].add(1.0))(bins)
        return {
            "alive": alive * (1.0 - state.done),
            "return": sums["return"] + alive * state.reward,
            "steps": sums["steps"] + alive,
            "in_view": sums["in_view"] + alive * m["in_view"],
            "direction_error": sums["direction_error"] + alive * m["direction_error"],
            "xy_distance": sums["xy_distance"] + late * m["xy_distance"],
            "late_steps": sums["late_steps"] + late,
            "settled": jnp.maximum(sums["settled"], late),
            "fell": jnp.maximum(sums["fell"], alive * m["fell"]),
            "nan_reset": jnp.maximum(sums["nan_reset"], alive * m["nan_reset"]),
            "tree_hit": jnp.maximum(sums["tree_hit"], alive * m["tree_contact"]),
            "tree_contacts": sums["tree_contacts"] + alive * m["tree_contacts"],
            "arm_hit": jnp.maximum(sums["arm_hit"], alive * m["arm_hit"]),
            "arm_hit_steps": sums["arm_hit_steps"] + alive * m["arm_hit"],
            "speed_sum": sums["speed_sum"] + alive * jnp.mean(speed, -1),
            "speed_max": jnp.maximum(sums["speed_max"], alive * jnp.max(speed, -1)),
            "fast_steps": sums["fast_steps"] + alive * (jnp.max(speed, -1) > MOTOR_SPEED_LIMIT),
            "speed_hist": sums["speed_hist"] + alive[:, None] * hist,
            "saturation": sums["saturation"] + alive * m["leg_saturation"],
            "power": sums["power"] + alive * m["leg_power"],
            "action_rate": sums["action_rate"] + alive * m["action_rate"],
        }

    return update


def percentile_of_histogram(counts: np.ndarray, q: float, width: float) -> float:
    """The upper edge of the bin where the cumulative share of ``counts`` [bins] reaches q."""
    cumulative = np.cumsum(counts)
    return float((np.searchsorted(cumulative, q * cumulative[-1]) + 1) * width)


def summarize(sums: dict) -> dict:
    """Per-episode sums -> the metrics (means over episodes or over alive steps)."""
    s = {k: np.asarray(v, np.float64) for k, v in sums.items()}
    steps = s["steps"].sum()
    late = s["late_steps"].sum()
    per = PER_STEPS / steps
    return {
        "episodes": int(s["steps"].size),
        "return": float(s["return"].mean()),
        "return_std": float(s["return"].std()),
        "episode_length": float(s["steps"].mean()),
        "in_view": float(s["in_view"].sum() / steps),
        "in_view_std": float((s["in_view"] / np.maximum(s["steps"], 1.0)).std()),  # over episodes
        # None when no episode lived past SETTLE_SECONDS: an early end must not score 0 m.
        "xy_distance": float(s["xy_distance"].sum() / late) if late > 0 else None,
        "settled_share": float(s["settled"].mean()),
        "direction_error": float(s["direction_error"].sum() / steps),
        "fall_rate": float(s["fell"].mean()),
        "tree_collision_rate": float(s["tree_hit"].mean()),
        "tree_contacts_per_episode": float(s["tree_contacts"].mean()),
        "arm_hit_rate": float(s["arm_hit"].mean()),
        "arm_hits_per_episode": float(s["arm_hit_steps"].mean()),
        "falls_per_1000_steps": float(s["fell"].sum() * per),
        "tree_contacts_per_1000_steps": float(s["tree_contacts"].sum() * per),
        "arm_hits_per_1000_steps": float(s["arm_hit_steps"].sum() * per),
        "nan_reset_rate": float(s["nan_reset"].mean()),
        "joint_speed_mean": float(s["speed_sum"].sum() / steps),
        "joint_speed_p99": percentile_of_histogram(s["speed_hist"].sum(0), 0.99, SPEED_BIN),
        "joint_speed_max": float(s["speed_max"].max()),
        "joint_speed_within_limit": float(1.0 - s["fast_steps"].sum() / steps),
        "torque_limit_share": float(s["saturation"].sum() / steps),
        "mechanical_power": float(s["power"].sum() / steps),
        "action_rate": float(s["action_rate"].sum() / steps),
    }


def evaluate(
    env: PentapedeEnv,
    act_fn,
    episodes: int,
    seed: int,
    jittable: bool = True,
    progress_fn=None,
    observer=None,
    params=None,
    first_state_fn=None,
    ops: str = deterministic_ops.EVALUATION,
) -> dict:
    """Run ``episodes`` seeded episodes batched and return the metrics dict.

    With ``jittable`` the whole episode is one ``lax.scan``; otherwise ``act_fn`` is
    called from Python each step (a student that renders) around a jitted env step.
    The keys: return, in_view (share of steps with alpha = 1), xy_distance (m, over the
    steps after the first 5 s; None when no episode lasted 5 s), settled_share (share of
    episodes that lasted 5 s: read xy_distance beside it), direction_error (rad),
    fall_rate, tree_collision_rate (share of episodes in which any robot part touched a
    tree in any substep), arm_hit_rate and arm_hits_per_episode (the arm or camera in a
    tree, the floor, the trunk or a leg); the same safety events per 1,000 alive steps
    (falls_per_1000_steps, tree_contacts_per_1000_steps: steps with a tree contact,
    arm_hits_per_1000_steps), which do not depend on how long episodes last;
    and the gait: joint_speed_mean / _p99 / _max (rad/s over the leg joints and steps),
    joint_speed_within_limit (share of steps with every leg joint within 7.5 rad/s),
    torque_limit_share (share of leg joint-substeps at the motor's torque bound),
    mechanical_power (W, the legs' sum |torque * speed|), action_rate (|a_t - a_t-1|^2).

    ``observer`` (Python loop only): an object with ``observe(state, alive)``, called
    each step after ``act_fn`` saw ``state`` (``alive`` [B] 1.0 for episodes still
    running), and ``summary() -> dict``, merged into the metrics: how a student reports
    metrics of its own, such as the error of its ball prediction.

    ``params`` (jittable only): a pytree handed to ``act_fn(state, params)`` as an argument
    of the jitted episode rather than baked into it, so that policies of the same shapes
    compile to the same program (JAX's persistent cache then compiles it once).

    ``first_state_fn``: applied to the batch of first states before the episodes run, e.g.
    to give them chosen dynamics (``dynamics_randomization.fix_dynamics``, the robustness
    sweep): the same seeded episodes, another robot.

    ``ops``: XLA's GPU ops of the episodes' programs (``pentapede.deterministic_ops``):
    deterministic by default, so that an evaluation on a GPU repeats itself to the bit;
    "default" for XLA's own (faster, and what the comparison table's evaluations ran on).
    The metrics name it (``gpu_ops``). Programs of ``act_fn``'s own, compiled apart (a
    student's network and renderer in the Python loop), keep theirs.
    """
    if episodes < 1:
        raise ValueError(f"evaluate: episodes must be >= 1, got {episodes}")
    if observer is not None and jittable:
        raise ValueError("evaluate: an observer needs the Python loop (jittable=False)")
    if params is not None and not jittable:
        raise ValueError("evaluate: params go with the jitted episode (jittable=True)")

    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    first = None if first_state_fn is None else first_state_fn(_reset_fn(env, ops)(keys))
    if jittable:
        cached = params is not None
        run = (_episode_fn if cached else _make_episode_fn)(env, act_fn, ops)
        sums = run(keys, params, first)
    else:
        state = _reset_fn(env, ops)(keys) if first is None else first
        sums = initial_sums(episodes)
        horizon = env.config.episode_steps
        advance = _advance_fn(env, ops)
        for t in range(horizon):
            action = jnp.asarray(act_fn(state))
            if observer is not None:
                observer.observe(state, sums["alive"])
            state, sums = advance(state, sums, action, t)
            if progress_fn is not None:
                progress_fn(t + 1, horizon)
            if not np.asarray(sums["alive"]).any():
                break
    metrics = {**summarize(sums), "gpu_ops": ops}
    if observer is not None:
        metrics.update(observer.summary())
    return metrics


def initial_sums(episodes: int) -> dict:
    """The running sums of ``episodes`` episodes before their first step."""
    sums = {k: jnp.zeros(episodes) for k in update_keys()}
    sums["speed_hist"] = jnp.zeros((episodes, SPEED_BINS))
    sums["alive"] = jnp.ones(episodes)
    return sums


def episode_sums(env: PentapedeEnv, act_fn, keys: jax.Array, params=None, first_state=None) -> dict:
    """The running sums [B] of one whole episode from each reset key of ``keys`` [B]:
    pure and traceable (a ``lax.scan``), for ``summarize``. ``act_fn(state)``, or
    ``act_fn(state, params)`` when ``params`` is given. ``first_state``: the batch of first
    states to start from instead of the resets of ``keys`` (``evaluate``'s
    ``first_state_fn``)."""
    update = _accumulate(env)
    step = jax.vmap(env.step)
    state = jax.vmap(env.reset)(keys) if first_state is None else first_state

    def body(carry, t):
        state, sums = carry
        action = act_fn(state) if params is None else act_fn(state, params)
        state = step(state, action)
        return (state, update(sums, state, t)), None

    steps = jnp.arange(env.config.episode_steps)
    (_, sums), _ = jax.lax.scan(body, (state, initial_sums(keys.shape[0])), steps)
    return sums


def _make_episode_fn(env: PentapedeEnv, act_fn, ops: str):
    """jitted (keys [B], params, first_state) -> the sums of a whole episode per key, its
    program compiled with ``ops``."""
    return deterministic_ops.jit(
        lambda keys, params, first: episode_sums(env, act_fn, keys, params, first), ops
    )


@functools.lru_cache(maxsize=4)
def _episode_fn(env: PentapedeEnv, act_fn, ops: str):
    """`_make_episode_fn`, kept for callers that pass the same env and act_fn with other
    params: they skip the trace (seconds for MJX) as well as the compile."""
    return _make_episode_fn(env, act_fn, ops)


@functools.lru_cache(maxsize=4)
def _advance_fn(env: PentapedeEnv, ops: str):
    """The jitted (state, sums, action, t) -> (state, sums) of an evaluation run in Python
    (a policy that is not jittable), compiled once per env: not again at each evaluation."""
    update = _accumulate(env)
    step = jax.vmap(env.step)

    def advance(state, sums, action, t):
        state = step(state, action)
        return state, update(sums, state, t)

    return deterministic_ops.jit(advance, ops)


@functools.lru_cache(maxsize=4)
def _reset_fn(env: PentapedeEnv, ops: str):
    """The jitted batched reset of ``env``, compiled once for the evaluations of one env
    that start from their own first states (a robustness sweep's cells) or run in Python."""
    return deterministic_ops.jit(jax.vmap(env.reset), ops)


def update_keys():
    """The per-episode running sums of shape [B] (the speed histogram is [B, bins])."""
    return (
        "return",
        "steps",
        "in_view",
        "direction_error",
        "xy_distance",
        "late_steps",
        "settled",
        "fell",
        "nan_reset",
        "tree_hit",
        "tree_contacts",
        "arm_hit",
        "arm_hit_steps",
        "speed_sum",
        "speed_max",
        "fast_steps",
        "saturation",
        "power",
        "action_rate",
    )
