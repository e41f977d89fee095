"""XLA's deterministic GPU ops, program by program.

XLA's GPU scatters and reductions may add in any order, so one compiled program need not
repeat itself, and MJX's contact dynamics grow those last bits into other trajectories. On
one H100 at TF32, three runs of one compiled evaluation of ``open-eih/1`` gave 42, 15 and
47 falls of 256 episodes; compiled with ``xla_gpu_deterministic_ops`` (then set through
XLA_FLAGS) it gave 0 falls three times, bit for bit, as the CPU does (float32 with XLA's
own ops: 0, 0 and 1). benchmarks/bench_matmul_precision.py --ops measures it; the figures
are in docs/BENCHMARKS.md.

Here it is a compile option of each program rather than XLA_FLAGS, which hold for the
whole process: one benchmark can time both kinds side by side, and a process that trains
keeps XLA's own ops for its training. On a CPU the option changes nothing; XLA's CPU
programs repeat themselves anyway.
"""

from __future__ import annotations

# "default": XLA's own GPU ops; "deterministic": ones that repeat to the bit.
OPS = ("default", "deterministic")


def compiler_options(ops: str) -> dict | None:
    """``jax.jit``'s ``compiler_options`` for ``ops`` (one of ``OPS``)."""
    if ops not in OPS:
        raise ValueError(f"ops must be one of {OPS}, got {ops!r}")
    return {"xla_gpu_deterministic_ops": True} if ops == "deterministic" else None
