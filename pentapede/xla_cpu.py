"""XLA's option for MJX programs on a CPU: its older fusion emitters.

On a CPU, XLA's newer fusion emitters make MJX programs slower to compile and much slower
to run: without them (``--xla_cpu_use_fusion_emitters=false``) the smoke preset's env
rollout and PPO iteration run 3.7-3.8x faster at 128 envs and compile 1.1-1.4x faster
(``benchmarks/bench_xla_cpu.py``, jax 0.10.2; figures in docs/BENCHMARKS.md).
``use_fast_cpu_flags`` puts the option in ``XLA_FLAGS`` before JAX starts its backend: every
script does it through ``pentapede.cli.Parser``, the test suite in its conftest. The results
are the same computation rounded differently in the last bits.

XLA_FLAGS is left as it is where it names the option already (the user's choice), on a host
with a CUDA plugin (the option is for CPU code), and where this jaxlib does not know the
option: XLA ends a process whose XLA_FLAGS holds an unknown flag, so that is asked of a short
child process first (about 2 s). Its answer is kept in ``~/.cache/pentapede/xla_cpu.json`` (or
under ``$XDG_CACHE_HOME``), keyed by the Python, the jaxlib and the flags, so that a script's
``--help`` and argument refusals answer at once after the first run (children inherit
XLA_FLAGS).
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

from pentapede import atomic_files

OPTION = "xla_cpu_use_fusion_emitters"
FLAG = f"--{OPTION}=false"
CUDA_PLUGINS = ("jax_cuda12_plugin", "jax_cuda13_plugin")
PROBE = "import jax; jax.jit(lambda x: x + 1)(1.0).block_until_ready()"


def use_fast_cpu_flags(environ=os.environ) -> bool:
    """Add FLAG to ``environ["XLA_FLAGS"]`` where it applies; whether XLA_FLAGS holds it now."""
    flags = environ.get("XLA_FLAGS", "")
    if OPTION in flags:
        return FLAG in flags.split()
    if environ.get("JAX_PLATFORMS", "") != "cpu" and any(
        importlib.util.find_spec(name) for name in CUDA_PLUGINS
    ):
        return False
    wanted = f"{flags} {FLAG}".strip()
    if not _xla_accepts(wanted, environ):
        return False
    environ["XLA_FLAGS"] = wanted
    return True


def _cache_path() -> Path:
    root = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(root) / "pentapede" / "xla_cpu.json"


def _xla_accepts(flags: str, environ) -> bool:
    """Whether a CPU JAX process starts with XLA_FLAGS=``flags``: the cached answer for this
    Python, jaxlib and flags, else a child process's (then cached; a cache that cannot be
    read or written only costs the probe)."""
    try:
        jaxlib = importlib.metadata.version("jaxlib")
    except importlib.metadata.PackageNotFoundError:
        return False
    key = f"{sys.executable} jaxlib=={jaxlib} {flags}"
    path = _cache_path()
    try:
        known = json.loads(path.read_text())
    except (OSError, ValueError):
        known = {}
    if isinstance(known, dict) and isinstance(known.get(key), bool):
        return known[key]
    probe = subprocess.run(
        [sys.executable, "-c", PROBE],
        env={**environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"},
        capture_output=True,
        timeout=120,
    )
    ok = probe.returncode == 0
    try:
        atomic_files.write_json(path, {**(known if isinstance(known, dict) else {}), key: ok})
    except OSError:
        pass
    return ok
