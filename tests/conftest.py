"""Suite-wide settings: a persistent JAX compilation cache shared by every test.

MJX steps take tens of seconds to compile on the CPU; the cache lets identical
computations (the same env step inside different jitted wrappers, a rerun of the
suite) compile once.
"""

from pathlib import Path

import jax


def pytest_configure(config):
    cache = Path(config.rootpath) / ".pytest_cache" / "jax"
    cache.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
