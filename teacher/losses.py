"""PPO loss: clipped surrogate (optionally advantage-mixed), clipped value loss, entropy.

One minibatch of N samples is a dict of arrays:
  obs [N, n]              normalised actor observation
  critic_obs [N, m]       normalised critic observation
  action [N, A]           action sampled in the rollout (unclipped)
  logp [N, A]             behaviour log-prob per action dimension
  mean [N, A]             behaviour policy mean (for the KL)
  advantages [N, H]       GAE advantages per value head (H = 2 under mixing: leg, arm)
  targets [N, H]          value targets (normalised space when value normalisation is on)
  values [N, H]           rollout values (same space as targets)
"""

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from teacher import gaussian


class LossSettings(NamedTuple):
    """Static settings of `ppo_loss` (from PPOConfig plus the env's action groups)."""

    clip_eps: float
    clip_value: bool
    value_loss_coef: float
    entropy_coef: float
    bounds_loss_coef: float
    normalize_advantage: bool
    advantage_mixing: bool
    active_mask: tuple[float, ...]  # [A] 1 where the env uses the action
    leg_mask: tuple[float, ...]  # [A] active leg dimensions
    arm_mask: tuple[float, ...]  # [A] active arm dimensions


def clipped_surrogate(ratio: jax.Array, advantage: jax.Array, clip_eps: float) -> jax.Array:
    """Per-sample PPO policy loss -min(r A, clip(r, 1 - eps, 1 + eps) A); [N]."""
    clipped = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps)
    return -jnp.minimum(ratio * advantage, clipped * advantage)


def _standardise(x: jax.Array) -> jax.Array:
    return (x - jnp.mean(x, axis=0)) / (jnp.std(x, axis=0) + 1e-8)


def mix_advantages(advantages: jax.Array, beta: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Leg and arm advantages from [N, 2] (leg, arm): A_leg + beta A_arm, A_arm + beta A_leg."""
    a_leg, a_arm = advantages[:, 0], advantages[:, 1]
    return a_leg + beta * a_arm, a_arm + beta * a_leg


def ppo_loss(
    params: dict,
    batch: dict[str, jax.Array],
    old_log_std: jax.Array,
    beta: jax.Array,
    actor_apply: Callable,
    critic_apply: Callable,
    s: LossSettings,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Total loss and its parts for one minibatch (see the module docstring for shapes).

    old_log_std [A] is the behaviour policy's log-std (for the KL); beta the mixing weight.
    """
    active = jnp.asarray(s.active_mask, jnp.float32)
    mean, log_std = actor_apply(params["actor"], batch["obs"])
    logp = gaussian.log_prob_per_dim(mean, log_std, batch["action"])
    log_ratio_dims = logp - batch["logp"]  # [N, A]
    adv = batch["advantages"]
    if s.normalize_advantage:
        adv = _standardise(adv)

    if s.advantage_mixing:
        leg = jnp.asarray(s.leg_mask, jnp.float32)
        arm = jnp.asarray(s.arm_mask, jnp.float32)
        ratio_leg = jnp.exp(gaussian.masked_sum(log_ratio_dims, leg))
        ratio_arm = jnp.exp(gaussian.masked_sum(log_ratio_dims, arm))
        adv_leg, adv_arm = mix_advantages(adv, beta)
        policy_loss = jnp.mean(clipped_surrogate(ratio_leg, adv_leg, s.clip_eps)) + jnp.mean(
            clipped_surrogate(ratio_arm, adv_arm, s.clip_eps)
        )
        ratios = [ratio_leg]
        if any(s.arm_mask):
            ratios.append(ratio_arm)
    else:
        ratio = jnp.exp(gaussian.masked_sum(log_ratio_dims, active))
        policy_loss = jnp.mean(clipped_surrogate(ratio, adv[:, 0], s.clip_eps))
        ratios = [ratio]
    clipfrac = jnp.mean(
        jnp.stack([(jnp.abs(r - 1.0) > s.clip_eps).astype(jnp.float32) for r in ratios])
    )

    values = critic_apply(params["critic"], batch["critic_obs"])  # [N, H]
    err = jnp.square(values - batch["targets"])
    if s.clip_value:
        v_clip = batch["values"] + jnp.clip(values - batch["values"], -s.clip_eps, s.clip_eps)
        err = jnp.maximum(err, jnp.square(v_clip - batch["targets"]))
    value_loss = 0.5 * jnp.sum(jnp.mean(err, axis=0))

    entropy = gaussian.masked_sum(gaussian.entropy_per_dim(log_std), active)
    over = jnp.square(jax.nn.relu(mean - 1.1)) + jnp.square(jax.nn.relu(-1.1 - mean))
    bounds_loss = jnp.mean(gaussian.masked_sum(over, active))

    total = (
        policy_loss
        + s.value_loss_coef * value_loss
        - s.entropy_coef * entropy
        + s.bounds_loss_coef * bounds_loss
    )
    log_ratio = gaussian.masked_sum(log_ratio_dims, active)
    kl = jnp.mean(
        gaussian.masked_sum(gaussian.kl_per_dim(batch["mean"], old_log_std, mean, log_std), active)
    )
    metrics = {
        "loss/total": total,
        "loss/policy": policy_loss,
        "loss/value": value_loss,
        "loss/entropy": entropy,
        "loss/bounds": bounds_loss,
        "loss/approx_kl": jnp.mean(jnp.expm1(log_ratio) - log_ratio),
        "loss/kl": kl,
        "loss/clipfrac": clipfrac,
    }
    return total, metrics
