"""Generalised advantage estimation that keeps truncation apart from termination."""

import jax
import jax.numpy as jnp


def compute_gae(
    rewards: jax.Array,
    values: jax.Array,
    next_values: jax.Array,
    terminations: jax.Array,
    dones: jax.Array,
    gamma: float,
    gae_lambda: float,
) -> tuple[jax.Array, jax.Array]:
    """Advantages and value targets over a rollout.

    Args (all [T, B] or [T, B, H] for H value heads; `terminations`/`dones` broadcast):
      rewards: r_t, the reward of step t.
      values: V(s_t), the value of the observation the action of step t was chosen from.
      next_values: V(s'_t), the value of `info["final_obs"]` reached by step t, i.e. the
        state before any auto-reset; equals V(s_{t+1}) where the episode goes on.
      terminations: 1 where step t ended the episode by failure (done and not truncation):
        no bootstrap.
      dones: 1 where step t ended the episode for any reason: the GAE trace stops there.
        A truncated step (done, not terminated) still bootstraps from `next_values`.
    Returns:
      advantages A_t and value targets A_t + V(s_t), same shape as `rewards`.

    delta_t = r_t + gamma * (1 - term_t) * V(s'_t) - V(s_t)
    A_t     = delta_t + gamma * lambda * (1 - done_t) * A_{t+1}
    """
    if rewards.ndim > terminations.ndim:
        terminations = terminations[..., None]
        dones = dones[..., None]
    deltas = rewards + gamma * (1.0 - terminations) * next_values - values
    decay = gamma * gae_lambda * (1.0 - dones)

    def backward(carry, x):
        delta, d = x
        adv = delta + d * carry
        return adv, adv

    _, advantages = jax.lax.scan(backward, jnp.zeros_like(deltas[0]), (deltas, decay), reverse=True)
    return advantages, advantages + values
