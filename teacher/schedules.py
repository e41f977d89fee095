"""Learning-rate and advantage-mixing schedules."""

import jax
import jax.numpy as jnp


def adapt_learning_rate(
    lr: jax.Array, kl: jax.Array, desired_kl: float, factor: float, lr_min: float, lr_max: float
) -> jax.Array:
    """rl_games/rsl_rl adaptive rule: shrink lr if kl > 2 target, grow if kl < target / 2."""
    lr = jnp.where(kl > 2.0 * desired_kl, lr / factor, lr)
    lr = jnp.where(kl < 0.5 * desired_kl, lr * factor, lr)
    return jnp.clip(lr, lr_min, lr_max)


def mixing_beta(env_steps: float, total_steps: float, ramp_fraction: float) -> float:
    """Advantage-mixing beta: 0 -> 1 linearly over the first `ramp_fraction` of training."""
    if ramp_fraction <= 0.0:
        return 1.0
    return float(min(max(env_steps / (ramp_fraction * total_steps), 0.0), 1.0))
