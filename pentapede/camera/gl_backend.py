"""Pick MuJoCo's offscreen OpenGL backend before ``mujoco`` is first imported.

MuJoCo reads ``MUJOCO_GL`` once, when ``mujoco`` is imported
(``mujoco/rendering/classic/gl_context.py``), and its EGL and OSMesa modules fix
``PYOPENGL_PLATFORM`` to match. So the choice is made here, from a module that
``pentapede/__init__.py`` imports first (``pentapede.camera`` itself imports nothing);
if ``mujoco`` came first anyway, its context class is replaced (see :func:`configure`).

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
import importlib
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
    """Make MuJoCo use :func:`choose_backend`'s backend; return the one in force.

    Before ``import mujoco`` this sets ``MUJOCO_GL`` (and a matching
    ``PYOPENGL_PLATFORM``). If ``mujoco`` was imported first without ``MUJOCO_GL``
    (isort puts ``import mujoco`` above first-party imports), MuJoCo has picked GLFW,
    which needs a display; its context class is then swapped for the EGL or OSMesa
    one, which works as long as PyOpenGL has not loaded another platform yet.
    """
    global REASON
    explicit = os.environ.get("MUJOCO_GL", "").strip().lower()
    backend, REASON = choose_backend()
    if "mujoco" not in sys.modules:
        os.environ.setdefault("MUJOCO_GL", backend)
        if backend in ("egl", "osmesa"):
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
        return backend
    if explicit or backend not in ("egl", "osmesa"):
        return explicit or "glfw"
    platform = os.environ.get("PYOPENGL_PLATFORM", "").lower()
    if "OpenGL.platform" in sys.modules and platform != backend:
        REASON += f"; mujoco and PyOpenGL ({platform or 'default'}) were loaded first: left as is"
        return platform or "glfw"
    os.environ["MUJOCO_GL"] = backend  # render workers (spawned) take the plain path
    os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    import mujoco
    from mujoco.rendering.classic import gl_context

    try:
        context = importlib.import_module(f"mujoco.{backend}").GLContext
    except (ImportError, OSError, AttributeError) as err:
        REASON += f"; mujoco was imported first and mujoco.{backend} failed to load: {err}"
        return "glfw"
    gl_context.GLContext = context
    if hasattr(mujoco, "GLContext"):
        mujoco.GLContext = context
    REASON += "; mujoco was imported first: its GLContext was swapped"
    return backend


def describe() -> str:
    """One line naming the backend in force and why it was chosen."""
    return f"MUJOCO_GL={BACKEND} ({REASON})"


REASON = ""
BACKEND = configure()
