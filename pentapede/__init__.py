"""Pentapede: ANYmal C + WidowX-250s learning to track a ball with an eye-in-hand camera.

The env's names below load on first use (PEP 562), so that a script's ``--help`` and its
argument refusals answer before JAX and MJX are imported (about 5 s on 2 cores).
"""

# First: pick MuJoCo's OpenGL backend (MUJOCO_GL) before anything imports mujoco
# (pentapede.camera's __init__ imports nothing, so this loads gl_backend alone).
from pentapede.camera import gl_backend  # noqa: F401  isort: skip
from pentapede.lazy_names import module_getattr  # isort: skip

_LAZY = {
    "EnvConfig": "pentapede.config",
    "make_config": "pentapede.config",
    "PRIVILEGED_SIZE": "pentapede.observations",
    "PentapedeEnv": "pentapede.env",
    "State": "pentapede.env",
    "make_env": "pentapede.env",
    "privileged_slices": "pentapede.observations",
    "VecEnv": "pentapede.vec_env",
}
__all__ = sorted(_LAZY)

__getattr__ = module_getattr(__name__, _LAZY)
