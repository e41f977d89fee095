"""``mujoco.mjx``, imported with its "Failed to import warp" lines kept off stdout.

mujoco-mjx prints them on every import without warp-lang; this project does not use
MJWarp (it runs MJX's JAX backend), so the lines only clutter a command's output.
"""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401
