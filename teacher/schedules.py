"""Learning-rate, advantage-mixing and penalty-ramp schedules."""

import jax
import jax.numpy as jnp

from teacher.config import Config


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


def penalty_weight(cfg: Config, counters: dict) -> float:
    """The penalties' weight in [0, 1] for the next iteration (train.penalty_ramp_steps):
    linear from the switch to phase 2 if phase 1 has no penalties, else from step 0.
    counters: the trainer's (env_steps, phase, and phase2_start once phase 2 began)."""
    ramp = cfg.train.penalty_ramp_steps
    if ramp <= 0:
        return 1.0
    if cfg.train.phase1_steps > 0 and not cfg.train.phase1_penalties:
        if counters["phase"] == 1:
            return 0.0  # phase 1's env has no penalty terms: none is charged
        start = counters.get("phase2_start", cfg.train.phase1_steps)
    else:
        start = 0
    return float(min(max((counters["env_steps"] - start) / ramp, 0.0), 1.0))
