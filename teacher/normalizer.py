"""Running mean/variance statistics (parallel Welford) for observations and returns."""

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class RunningStats:
    """Mean and variance of everything seen so far, per feature.

    mean, var: [n] float32; count: [] float32 (number of samples folded in).
    """

    mean: jax.Array
    var: jax.Array
    count: jax.Array


def init_stats(size: int) -> RunningStats:
    """Empty statistics for `size` features (identity normalisation until updated)."""
    return RunningStats(
        mean=jnp.zeros((size,), jnp.float32),
        var=jnp.ones((size,), jnp.float32),
        count=jnp.zeros((), jnp.float32),
    )


def update_stats(stats: RunningStats, x: jax.Array, axis_name: str | None = None) -> RunningStats:
    """Fold a batch `x` [..., n] into `stats` (Chan et al. parallel combination).

    Under `shard_map`/`pmap`, pass `axis_name` to combine the batches of all devices, so
    every device ends with the same statistics.
    """
    x = x.reshape(-1, x.shape[-1]).astype(jnp.float32)
    n = jnp.float32(x.shape[0])
    batch_sum = jnp.sum(x, axis=0)
    if axis_name is not None:
        n = jax.lax.psum(n, axis_name)
        batch_sum = jax.lax.psum(batch_sum, axis_name)
    batch_mean = batch_sum / n
    sq = jnp.sum(jnp.square(x - batch_mean), axis=0)
    if axis_name is not None:
        sq = jax.lax.psum(sq, axis_name)
    batch_var = sq / n
    total = stats.count + n
    delta = batch_mean - stats.mean
    mean = stats.mean + delta * (n / total)
    m2 = stats.var * stats.count + batch_var * n + jnp.square(delta) * stats.count * n / total
    return RunningStats(mean=mean, var=m2 / total, count=total)


def normalize(stats: RunningStats, x: jax.Array, clip: float) -> jax.Array:
    """(x - mean) / std, clipped to [-clip, clip]; x [..., n]."""
    std = jnp.sqrt(stats.var + 1e-8)
    return jnp.clip((x - stats.mean) / std, -clip, clip)


def denormalize(stats: RunningStats, y: jax.Array) -> jax.Array:
    """Inverse of `normalize` without the clip (used for value outputs)."""
    return y * jnp.sqrt(stats.var + 1e-8) + stats.mean


def rebase(stats: RunningStats, count: float) -> RunningStats:
    """``stats`` made to weigh as at most ``count`` samples, mean and variance kept: the next
    batches then move them as much as if only that many had come before (a new phase's
    return scale takes over within a few iterations instead of being averaged into every
    sample of the old phase's)."""
    return stats.replace(count=jnp.minimum(stats.count, count))
