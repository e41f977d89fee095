"""Several processes (hosts) training one teacher through `jax.distributed`.

Every process runs the same program on its own devices; the trainer's mesh spans
jax.devices() of all of them, so the pmean'd gradients average over every device and
each device steps its own envs (keys folded with the global device index). Replicated
values (params, metrics) are the same on every process; only process 0 writes files.
With one process (the default) nothing here costs anything.
"""

import hashlib
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    auto: bool = False,
) -> bool:
    """Join a multi-process run before any JAX computation; return whether one was joined.

    Nothing given and not `auto`: a single process, jax.distributed is not touched.
    Otherwise all three are needed unless `auto` lets JAX detect the missing ones. A
    process joins once; a later call (a script's main() run again in-process) keeps it.
    """
    given = (coordinator, num_processes, process_id)
    if not auto and given == (None, None, None):
        return False
    if not auto and None in given:
        raise ValueError("--coordinator, --num-processes and --process-id go together")
    if not jax.distributed.is_initialized():
        jax.distributed.initialize(coordinator, num_processes, process_id)
    return True


def is_main() -> bool:
    """True on the process that writes checkpoints, metrics and curves."""
    return jax.process_index() == 0


def put(tree: Any, sharding: jax.sharding.Sharding) -> Any:
    """Host arrays, the same on every process, onto `sharding`. With several processes
    each places only its own slices (jax.device_put would first gather every array from
    every process to check that they agree)."""
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def one(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree.map(one, tree)


def to_host(tree: Any) -> Any:
    """Numpy copy of a pytree of (global) arrays. Arrays sharded over other processes'
    devices are gathered, a collective: every process must call this together."""

    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable and not x.is_fully_replicated:
            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(jax.device_get(x))

    return jax.tree.map(one, tree)


def from_main(flag: bool) -> bool:
    """Process 0's `flag` on every process (a collective when there are several), so
    decisions made from local clocks are taken by all processes together."""
    if jax.process_count() == 1:
        return flag
    return bool(multihost_utils.broadcast_one_to_all(np.bool_(flag)))


def digest(tree: Any) -> str:
    """Short sha256 of a pytree's bytes: equal on every process when replicas agree."""
    h = hashlib.sha256()
    for leaf in jax.tree.leaves(to_host(tree)):
        h.update(np.ascontiguousarray(leaf).tobytes())
    return h.hexdigest()[:16]
