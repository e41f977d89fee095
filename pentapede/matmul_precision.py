"""JAX's float32 matmul precision, program by program.

On an Ampere or later GPU JAX's default computes float32 dots in TF32, which moves MJX's
physics (benchmarks/bench_matmul_precision.py: falls 5 of 256 against 0). So a teacher's
episodes run at the precision it trained at (``train.matmul_precision``), and so do the
episodes a student learns in and is scored in: its dataset's (student/collect.py). A program
compiled with XLA's deterministic ops (pentapede/deterministic_ops.py, as evaluations are)
computes its dots near float32 at "default" too (measured on an H200).

A dot's precision is fixed when it is traced (``jax.default_matmul_precision``), so a
function ``traced_at`` a precision keeps it inside any program that calls it.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable

# "default" is TF32 on an Ampere or later GPU, "highest" float32; a CPU computes float32 at
# all three.
MATMUL_PRECISIONS = ("default", "high", "highest")


def at(precision: str | None) -> contextlib.AbstractContextManager:
    """A context in which dots are traced at ``precision``; None leaves the caller's (and
    JAX_DEFAULT_MATMUL_PRECISION's), where ``jax.default_matmul_precision(None)`` would
    reset it to JAX's default."""
    if precision is None:
        return contextlib.nullcontext()
    import jax  # here: a script's --help reads MATMUL_PRECISIONS without loading JAX

    return jax.default_matmul_precision(precision)


def traced_at(precision: str | None, fn: Callable) -> Callable:
    """``fn`` with every dot it traces at ``precision`` (None: at the caller's)."""

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with at(precision):
            return fn(*args, **kwargs)

    return wrapped
