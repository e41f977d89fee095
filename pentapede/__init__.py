"""Pentapede: ANYmal C + WidowX-250s learning to track a ball with an eye-in-hand camera."""

# First: pick MuJoCo's OpenGL backend (MUJOCO_GL) before anything imports mujoco.
from pentapede import gl  # noqa: F401  isort: skip
from pentapede.config import EnvConfig, make_config
from pentapede.env import PRIVILEGED_SIZE, PentapedeEnv, State, make_env, privileged_slices
from pentapede.vec_env import VecEnv

__all__ = [
    "EnvConfig",
    "PRIVILEGED_SIZE",
    "PentapedeEnv",
    "State",
    "VecEnv",
    "make_config",
    "make_env",
    "privileged_slices",
]
