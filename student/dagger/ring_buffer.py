"""DAgger's device-side aggregate: training samples in a ring buffer on the device.

``RingBuffer`` holds each sample's stacked input and labels (a jitted scan writes to it,
minibatches are drawn and gathered from it on the device); ``fill`` copies host samples
(``student.samples.Samples``) into it in chunks; ``buffer_bytes`` sizes it.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from pentapede.observations import BALL_SIZE
from student import networks

FIELDS = ("images", "ball_mask", "state", "ball", "action")  # a training batch's arrays
FILL_CHUNK = 4096  # host samples copied into the buffer at once


@struct.dataclass
class RingBuffer:
    """Training samples on the device, oldest overwritten first: each field [C, ...].

    ``images`` uint8 [C, H, W, 3k] (the stacked frames the student saw), ``ball_mask``
    uint8 [C, H, ceil(W / 8)] (the ball's pixels in the newest frame, packed), ``state``
    [C, 93] (obs["state"]), ``ball`` [C, 7] (the ball's truth,
    ``ball_labels.BallPictures.ball_truth``), ``action`` [C, 18] (the teacher's label);
    ``write`` the next row to fill, ``count`` the rows filled (int32 []).
    """

    images: jax.Array
    ball_mask: jax.Array
    state: jax.Array
    ball: jax.Array
    action: jax.Array
    write: jax.Array
    count: jax.Array

    @property
    def capacity(self) -> int:
        return self.state.shape[0]

    def add(self, rows: dict[str, jax.Array], keep=True) -> RingBuffer:
        """``rows`` (``FIELDS``, each [n, ...], n <= capacity) written at ``write`` on,
        wrapping; only rows where ``keep`` ([n] or a scalar bool) holds."""
        n, cap = rows["state"].shape[0], self.capacity
        if n > cap:
            raise ValueError(f"RingBuffer.add: {n} rows do not fit a buffer of {cap}")
        keep = jnp.broadcast_to(jnp.asarray(keep, bool), (n,))
        offset = jnp.cumsum(keep.astype(jnp.int32)) - 1
        idx = jnp.where(keep, (self.write + offset) % cap, cap)  # cap: out of range, dropped
        kept = jnp.sum(keep.astype(jnp.int32))
        new = {k: getattr(self, k).at[idx].set(rows[k], mode="drop") for k in FIELDS}
        return self.replace(
            **new, write=(self.write + kept) % cap, count=jnp.minimum(self.count + kept, cap)
        )

    def take(self, idx: jax.Array) -> dict[str, jax.Array]:
        """The rows ``idx`` [n] as a training batch (``FIELDS``)."""
        return {k: getattr(self, k)[idx] for k in FIELDS}

    def sample(self, key: jax.Array, batch_size: int) -> dict[str, jax.Array]:
        """``batch_size`` rows drawn uniformly (with replacement) from the filled ones."""
        return self.take(jax.random.randint(key, (batch_size,), 0, jnp.maximum(self.count, 1)))


def make_buffer(capacity: int, net_cfg: networks.NetworkConfig) -> RingBuffer:
    """An empty buffer of ``capacity`` samples on the default device."""
    if capacity < 1:
        raise ValueError(f"make_buffer: capacity must be >= 1, got {capacity}")
    return RingBuffer(
        images=jnp.zeros((capacity, *net_cfg.image_shape), jnp.uint8),
        ball_mask=jnp.zeros(
            (capacity, net_cfg.image_height, -(-net_cfg.image_width // 8)), jnp.uint8
        ),
        state=jnp.zeros((capacity, net_cfg.state_size), jnp.float32),
        ball=jnp.zeros((capacity, BALL_SIZE), jnp.float32),
        action=jnp.zeros((capacity, net_cfg.action_size), jnp.float32),
        write=jnp.zeros((), jnp.int32),
        count=jnp.zeros((), jnp.int32),  # not the same array: both are donated
    )


def buffer_bytes(capacity: int, net_cfg: networks.NetworkConfig) -> int:
    """Device memory of a buffer of ``capacity`` samples, bytes."""
    mask = net_cfg.image_height * -(-net_cfg.image_width // 8)
    per_row = (
        math.prod(net_cfg.image_shape)
        + mask
        + 4 * (net_cfg.state_size + BALL_SIZE + net_cfg.action_size)
    )
    return capacity * per_row


_add = jax.jit(lambda buffer, rows, keep: buffer.add(rows, keep), donate_argnums=0)


def fill(buffer: RingBuffer, samples, rows: np.ndarray, chunk: int = FILL_CHUNK) -> RingBuffer:
    """``samples.batch(rows)`` (``student.samples.Samples``, frames stacked) copied into the
    buffer in chunks of ``chunk`` rows (the last one padded and masked: one compile)."""
    chunk = min(chunk, buffer.capacity)
    for start in range(0, len(rows), chunk):
        part = rows[start : start + chunk]
        n = len(part)
        padded = np.concatenate([part, np.repeat(part[-1:], chunk - n)])
        batch = samples.batch(padded)
        keep = np.arange(chunk) < n
        buffer = _add(buffer, {k: jnp.asarray(batch[k]) for k in FIELDS}, jnp.asarray(keep))
    return buffer
