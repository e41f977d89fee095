"""Diagonal Gaussian policy math over a mask of active action dimensions.

The policy is a tanh-free Gaussian: the sampled action goes to the env unsquashed and
the env clips it to [-1, 1] (as rl_games and rsl_rl do for ANYmal). Log-probs, entropy
and KL are exact for the Gaussian; a tanh squash would bias the absolute joint targets
towards the limits and needs a sampled entropy. Inactive dimensions (mask 0, e.g. the
arm with a fixed camera) add nothing to any of them.
"""

import math

import jax
import jax.numpy as jnp

_LOG_2PI = math.log(2.0 * math.pi)


def log_prob_per_dim(mean: jax.Array, log_std: jax.Array, action: jax.Array) -> jax.Array:
    """log N(action; mean, exp(log_std)^2) per dimension; [..., A]."""
    z = (action - mean) * jnp.exp(-log_std)
    return -0.5 * jnp.square(z) - log_std - 0.5 * _LOG_2PI


def entropy_per_dim(log_std: jax.Array) -> jax.Array:
    """Entropy of each 1-D Gaussian; [A]."""
    return 0.5 + 0.5 * _LOG_2PI + log_std


def kl_per_dim(
    mean_old: jax.Array, log_std_old: jax.Array, mean: jax.Array, log_std: jax.Array
) -> jax.Array:
    """KL(old || new) per dimension; [..., A]."""
    var_old = jnp.exp(2.0 * log_std_old)
    var = jnp.exp(2.0 * log_std)
    return log_std - log_std_old + (var_old + jnp.square(mean_old - mean)) / (2.0 * var) - 0.5


def masked_sum(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Sum over the last axis of the dimensions where mask [A] is 1; [...]."""
    return jnp.sum(x * mask, axis=-1)


def sample(key: jax.Array, mean: jax.Array, log_std: jax.Array, mask: jax.Array) -> jax.Array:
    """A Gaussian sample, zero in inactive dimensions; [..., A]."""
    noise = jax.random.normal(key, mean.shape, mean.dtype)
    return (mean + jnp.exp(log_std) * noise) * mask
