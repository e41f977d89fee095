"""Suite-wide settings: XLA's fast CPU option and a persistent JAX compilation cache, shared
by every test and every script a test runs (through the environment).

MJX steps take tens of seconds to compile on the CPU; the cache lets identical
computations (the same env step inside different jitted wrappers, a rerun of the
suite, a script run as a subprocess) compile once.
"""

import os
from pathlib import Path

import jax

from pentapede import xla_cpu


def pytest_configure(config):
    xla_cpu.use_fast_cpu_flags()  # before any test starts JAX's backend
    cache = Path(config.rootpath) / ".pytest_cache" / "jax"
    cache.mkdir(parents=True, exist_ok=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = str(cache)  # for the scripts tests run
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "1"
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
