# First: pick MuJoCo's OpenGL backend (MUJOCO_GL) before anything imports mujoco.
from pentapede import gl  # noqa: F401  isort: skip
