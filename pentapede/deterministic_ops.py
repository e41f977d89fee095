"""XLA's deterministic GPU ops, program by program.

XLA's GPU scatters and reductions may add in any order, so one compiled program need not
repeat itself, and MJX's contact dynamics grow those last bits into other trajectories. On
one H100 at TF32, three runs of one compiled evaluation of ``open-eih/1`` gave 42, 15 and
47 falls of 256 episodes; compiled with ``xla_gpu_deterministic_ops`` (then set through
XLA_FLAGS) it gave the same figures three times, to the bit (no fall); on one H200 this
module's compile option gave the same figures again, to the last digit.
benchmarks/bench_matmul_precision.py --ops measures it; the figures are in
docs/BENCHMARKS.md.

A deterministic program's dots are not TF32: at JAX's default precision its accelerations
err like float32's (on the H200, median 3.0e-4 against float32's 2.3e-4 and TF32's 1.5e-2),
so a TF32-trained policy's deterministic evaluation runs near float32 arithmetic (measured
at "default" and "highest", not "high"). The env step costs twice XLA's own
(bench_env_costs.py --ops: 244 k against 505 k env steps/s at 8192 envs), which is why
training keeps XLA's own ops.

Here it is a compile option of each program rather than XLA_FLAGS, which hold for the
whole process: one benchmark can time both kinds side by side, and a process that trains
keeps XLA's own ops for its training. On a CPU the option changes nothing; XLA's CPU
programs repeat themselves anyway.
"""

from __future__ import annotations

from collections.abc import Callable

# "default": XLA's own GPU ops; "deterministic": ones that repeat to the bit.
OPS = ("default", "deterministic")
EVALUATION = "deterministic"  # an evaluation's (pentapede.evaluation), unless told otherwise


def compiler_options(ops: str) -> dict | None:
    """``jax.jit``'s ``compiler_options`` for ``ops`` (one of ``OPS``)."""
    if ops not in OPS:
        raise ValueError(f"ops must be one of {OPS}, got {ops!r}")
    return {"xla_gpu_deterministic_ops": True} if ops == "deterministic" else None


def named(name: str, ops: str) -> str:
    """``name`` of a case run with ``ops``: as it is with XLA's own, ``name+deterministic``."""
    return name if ops == "default" else f"{name}+{ops}"


def jit(fn: Callable, ops: str, **kwargs) -> Callable:
    """``jax.jit(fn, **kwargs)`` whose program is compiled with ``ops``."""
    import jax  # here: a script's --help reads OPS without loading JAX

    return jax.jit(fn, compiler_options=compiler_options(ops), **kwargs)
