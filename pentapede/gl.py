"""Pick MuJoCo's offscreen OpenGL backend before ``mujoco`` is first imported.

MuJoCo reads ``MUJOCO_GL`` once, when ``mujoco`` is imported
(``mujoco/rendering/classic/gl_context.py``), and its EGL and OSMesa modules fix
``PYOPENGL_PLATFORM`` to match. So the choice is made here, from a module that
imports nothing heavy and that ``pentapede/__init__.py`` imports first.

The rule (an explicit ``MUJOCO_GL`` always wins):
  1. a GPU device node (``/dev/nvidia*``, ``/dev/dri/renderD*``): ``egl`` (hardware);
  2. else ``libOSMesa`` installed: ``osmesa`` (software);
  3. else ``libEGL`` installed: ``egl``, which Mesa serves with llvmpipe (software);
  4. else none: ``egl`` is set anyway and the first renderer fails with
     :data:`INSTALL_HINT`.
"""

from __future__ import annotations

import ctypes.util
import glob
import os
import sys

INSTALL_HINT = (
    "install an OpenGL backend: `apt-get install -y libegl1 libgl1 libgl1-mesa-dri` "
    "(EGL; on a GPU host the NVIDIA driver's libEGL_nvidia) or `apt-get install -y libosmesa6` "
    "(then MUJOCO_GL=osmesa)"
)

_GPU_NODES = ("/dev/nvidia[0-9]*", "/dev/dri/renderD*")


def has_gpu_device() -> bool:
    """Whether a GPU render node is visible (NVIDIA or any DRM render device)."""
    return any(glob.glob(pattern) for pattern in _GPU_NODES)


def choose_backend() -> tuple[str, str]:
    """(backend, reason): the ``MUJOCO_GL`` value this machine should use."""
    explicit = os.environ.get("MUJOCO_GL", "").strip().lower()
    if explicit:
        return explicit, "MUJOCO_GL set by the user"
    if has_gpu_device():
        return "egl", "GPU device found: hardware EGL"
    if ctypes.util.find_library("OSMesa"):
        return "osmesa", "no GPU; libOSMesa found: software OSMesa"
    if ctypes.util.find_library("EGL"):
        return "egl", "no GPU, no libOSMesa; libEGL found: Mesa software EGL (llvmpipe)"
    return "egl", "no OpenGL library found"


def configure() -> str:
    """Set ``MUJOCO_GL`` (and a matching ``PYOPENGL_PLATFORM``) unless set; return it.

    Must run before ``import mujoco``; after it, the value already in force is
    returned unchanged (MuJoCo would ignore a change).
    """
    global REASON
    if "mujoco" in sys.modules:
        REASON = "mujoco was imported before pentapede.gl: its choice stands"
        return os.environ.get("MUJOCO_GL", "").strip().lower() or "glfw"
    backend, REASON = choose_backend()
    os.environ.setdefault("MUJOCO_GL", backend)
    if backend in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend


def describe() -> str:
    """One line naming the backend in force and why it was chosen."""
    return f"MUJOCO_GL={BACKEND} ({REASON})"


REASON = ""
BACKEND = configure()
