"""Acting in the vectorised env: the stochastic rollout of one iteration and a
deterministic policy step. Shapes: B envs (per device), T = horizon, A = action size."""

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from teacher import gaussian
from teacher.normalizer import RunningStats, normalize


def observation(obs: dict[str, jax.Array], key: str) -> jax.Array:
    """``obs[key]``; a key of several joined by ``+`` (``privileged+extrinsics``) is their
    concatenation along the last axis, in that order."""
    parts = key.split("+")
    if len(parts) == 1:
        return obs[key]
    return jnp.concatenate([obs[k] for k in parts], axis=-1)


def normalise_obs(stats: RunningStats, x: jax.Array, enabled: bool, clip: float) -> jax.Array:
    """Apply the running normaliser when `enabled` (else the raw observation)."""
    return normalize(stats, x, clip) if enabled else x


def rollout(
    step_fn: Callable[[Any, jax.Array], Any],
    actor_apply: Callable,
    actor_params: Any,
    obs_stats: RunningStats,
    env_state: Any,
    key: jax.Array,
    horizon: int,
    obs_key: str,
    critic_obs_key: str,
    active_mask: jax.Array,
    normalize_obs: bool,
    obs_clip: float,
) -> tuple[Any, dict[str, Any]]:
    """Run `horizon` policy steps from `env_state`; returns the new state and the data.

    The data dict holds [T, B, ...] arrays: obs, critic_obs, final_critic_obs (the critic
    observation reached by each step, before auto-reset), action (unclipped sample),
    logp and mean ([T, B, A]), reward, reward_leg, reward_arm, done, truncation, and
    metrics (the env's per-step metrics dict).
    """

    def one_step(state, step_key):
        obs = observation(state.obs, obs_key)
        mean, log_std = actor_apply(
            actor_params, normalise_obs(obs_stats, obs, normalize_obs, obs_clip)
        )
        action = gaussian.sample(step_key, mean, log_std, active_mask)
        logp = gaussian.log_prob_per_dim(mean, log_std, action)
        nstate = step_fn(state, action)
        data = {
            "obs": obs,
            "critic_obs": observation(state.obs, critic_obs_key),
            "final_critic_obs": observation(nstate.info["final_obs"], critic_obs_key),
            "action": action,
            "logp": logp,
            "mean": mean,
            "reward": nstate.reward,
            "reward_leg": nstate.info["reward_leg"],
            "reward_arm": nstate.info["reward_arm"],
            "done": nstate.done,
            "truncation": nstate.info["truncation"],
            "metrics": nstate.metrics,
        }
        return nstate, data

    keys = jax.random.split(key, horizon)
    return jax.lax.scan(one_step, env_state, keys)


def deterministic_action(
    actor_apply: Callable,
    actor_params: Any,
    obs_stats: RunningStats,
    obs: jax.Array,
    active_mask: jax.Array,
    normalize_obs: bool,
    obs_clip: float,
) -> jax.Array:
    """The policy mean clipped to [-1, 1], zero in inactive dims; obs [B, n] -> [B, A]."""
    mean, _ = actor_apply(actor_params, normalise_obs(obs_stats, obs, normalize_obs, obs_clip))
    return jnp.clip(mean, -1.0, 1.0) * active_mask
