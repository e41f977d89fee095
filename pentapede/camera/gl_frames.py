"""Frames of one camera drawn by one OpenGL context: the GL renderer's frame maker and worker.

Each frame is drawn from the C model: the few fields the picture depends on (``qpos``,
``mocap_pos``, ``mocap_quat``) are set into one ``mujoco.MjData``, and ``mj_kinematics`` +
``mj_camlight`` (cheaper than ``mj_forward``) place the bodies, cameras and lights before
``mjv_updateScene`` / ``mjr_render`` draw them. Frames are drawn as tiles of one large
offscreen buffer and read back together (a readback waits for the GPU; once per frame it
stalls the pipeline at every frame).

A render worker (``gl_renderer.CameraRenderer(workers=N)``) runs this file alone, by its
path: it imports mujoco and numpy only, not the pentapede package (jax, mjx), so it starts
in a fraction of a second; it draws into shared memory (:class:`SharedFrames`).
"""

from __future__ import annotations

import os
import pickle
import runpy
import traceback
from multiprocessing import shared_memory

import mujoco  # the backend was chosen by camera.gl_backend, imported first by pentapede
import numpy as np

WORKER_RUN_NAME = "__pentapede_render_worker__"
if __name__ == WORKER_RUN_NAME:  # a worker runs this file alone: the package stays unloaded
    _setup = runpy.run_path(os.path.join(os.path.dirname(__file__), "settings.py"))
    FLAGS_OFF, render_model = _setup["FLAGS_OFF"], _setup["render_model"]
else:
    from pentapede.camera.settings import FLAGS_OFF, render_model

MAX_BUFFER_PX = 2048  # the tiled offscreen buffer's largest side, px
DEFAULT_TILES = 1024  # frames per readback by default (32 x 32 tiles at 64x64)

# Camera / light modes whose pose needs the subtree centres of mass (mj_comPos).
_COM_MODES = (
    mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM,
    mujoco.mjtCamLight.mjCAMLIGHT_TARGETBODYCOM,
)


class GLUnavailableError(RuntimeError):
    """No OpenGL backend could create an offscreen context."""


class FrameMaker:
    """One GL context drawing one camera of one model into caller-given arrays.

    Frames are drawn side by side as tiles of one offscreen buffer (``tiles`` at
    most, the buffer no wider or taller than :data:`MAX_BUFFER_PX`) and read back
    with one ``mjr_readPixels`` per buffer-full: the readback waits for the GPU, so
    one wait per frame (``tiles=1``) would stall it at every frame.
    """

    def __init__(
        self, model: mujoco.MjModel, camera: str, width: int, height: int, depth: bool, tiles: int
    ):
        self.width, self.height = width, height
        self.cols = max(1, min(tiles, MAX_BUFFER_PX // width))
        self.rows = max(1, min(-(-tiles // self.cols), MAX_BUFFER_PX // height))
        buffer_w, buffer_h = self.cols * width, self.rows * height
        model = render_model(model, buffer_w, buffer_h)
        self.model = model
        self.data = mujoco.MjData(model)
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam_id < 0:
            names = [model.camera(i).name for i in range(model.ncam)]
            raise ValueError(f"render: the model has no camera {camera!r}; it has {names}")
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.camera.fixedcamid = cam_id
        modes = list(model.cam_mode) + list(model.light_mode)
        self.needs_com = any(int(m) in (int(c) for c in _COM_MODES) for m in modes)
        self.option = mujoco.MjvOption()
        self.scene = mujoco.MjvScene(model, maxgeom=max(1000, 2 * model.ngeom))
        for flag in FLAGS_OFF:
            self.scene.flags[flag] = False
        self._gl = self.context = None
        try:
            from mujoco.rendering.classic import gl_context

            self._gl = gl_context.GLContext(buffer_w, buffer_h)
            self._gl.make_current()
            self.context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.context)
            self.context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
            self.gl_renderer = _gl_renderer_name()
        except Exception as err:  # the GL libraries raise many kinds
            from pentapede.camera import gl_backend

            self.close()
            raise GLUnavailableError(
                f"offscreen OpenGL failed ({gl_backend.describe()}: {type(err).__name__}: "
                f"{str(err).splitlines()[0] if str(err) else ''}); {gl_backend.INSTALL_HINT}"
            ) from err
        # Tile k (row-major from the top-left of the picture) is drawn at these pixels;
        # OpenGL counts rows from the bottom.
        self.viewports = [
            mujoco.MjrRect(c * width, (self.rows - 1 - r) * height, width, height)
            for r in range(self.rows)
            for c in range(self.cols)
        ]
        self._rgb = np.empty(buffer_h * buffer_w * 3, np.uint8)  # flat: a read may be narrower
        self._depth = np.empty(buffer_h * buffer_w, np.float32) if depth else None
        extent = model.stat.extent  # depth: undo the reversed-Z projection, as mujoco.Renderer
        near = np.float32(model.vis.map.znear * extent)
        far = np.float32(model.vis.map.zfar * extent)
        self._depth_c = np.float32(-0.5) * (-(far + near) / (far - near)) - np.float32(0.5)
        self._depth_d = np.float32(-0.5) * (-(np.float32(2) * far * near) / (far - near))

    def render_into(self, arrays: dict, rgb: np.ndarray, depth: np.ndarray | None) -> None:
        """Draw frame i of ``arrays`` (each [n, ...]) into ``rgb[i]`` (and ``depth[i]``)."""
        m, d, scene, ctx = self.model, self.data, self.scene, self.context
        if ctx is None:
            raise RuntimeError("render: this renderer is closed")
        self._gl.make_current()
        per_buffer = len(self.viewports)
        for lo in range(0, rgb.shape[0], per_buffer):
            count = min(per_buffer, rgb.shape[0] - lo)
            for k in range(count):
                d.qpos[:] = arrays["qpos"][lo + k]
                d.mocap_pos[:] = arrays["mocap_pos"][lo + k]
                d.mocap_quat[:] = arrays["mocap_quat"][lo + k]
                mujoco.mj_kinematics(m, d)
                if self.needs_com:
                    mujoco.mj_comPos(m, d)
                mujoco.mj_camlight(m, d)
                mujoco.mjv_updateScene(
                    m, d, self.option, None, self.camera, mujoco.mjtCatBit.mjCAT_ALL, scene
                )
                mujoco.mjr_render(self.viewports[k], scene, ctx)
            part = slice(lo, lo + count)
            self._read(count, rgb[part], None if depth is None else depth[part])

    def _read(self, count: int, rgb: np.ndarray, depth: np.ndarray | None) -> None:
        """Read the used tiles back (the top ``ceil(count / cols)`` rows; of a single row only
        its first ``count`` tiles) and cut them into frames."""
        h, w = self.height, self.width
        used = -(-count // self.cols)
        cols = self.cols if used > 1 else count
        rect = mujoco.MjrRect(0, (self.rows - used) * h, cols * w, used * h)
        pixels = used * h * cols * w
        rgb_buf = self._rgb[: 3 * pixels].reshape(used * h, cols * w, 3)
        depth_buf = None if depth is None else self._depth[:pixels].reshape(used * h, cols * w)
        mujoco.mjr_readPixels(rgb_buf, depth_buf, rect, self.context)
        rgb[:] = _tiles(rgb_buf[::-1], used, h, cols, w)[:count]
        if depth is not None:
            raw = _tiles(depth_buf[::-1], used, h, cols, w)[:count].astype(np.float64)
            depth[:] = (self._depth_d / (raw + self._depth_c)).astype(np.float32)

    def close(self) -> None:
        if self.context is not None:
            self._gl.make_current()
            self.context.free()
            self.context = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None


def _tiles(picture: np.ndarray, rows: int, h: int, cols: int, w: int) -> np.ndarray:
    """A [rows * h, cols * w, ...] picture of tiles -> [rows * cols, h, w, ...], row-major."""
    rest = picture.shape[2:]
    tiles = picture.reshape(rows, h, cols, w, *rest).swapaxes(1, 2)
    return tiles.reshape(rows * cols, h, w, *rest)


def _gl_renderer_name() -> str:
    """GL_RENDERER of the current context (says whether frames come from a GPU or llvmpipe)."""
    try:
        from OpenGL import GL

        return GL.glGetString(GL.GL_RENDERER).decode(errors="replace")
    except Exception as err:  # PyOpenGL missing or no current context: say so, do not fail
        return f"unknown ({type(err).__name__})"


class SharedFrames:
    """Frames (and depth) for up to ``capacity`` images in shared memory, for the workers."""

    def __init__(self, capacity: int, height: int, width: int, depth: bool, name=None):
        self.capacity = capacity
        rgb_bytes = capacity * height * width * 3
        size = rgb_bytes + (capacity * height * width * 4 if depth else 0)
        if name is None:
            self.shm = shared_memory.SharedMemory(create=True, size=max(size, 1))
        else:  # a worker attaching (spawned workers share the parent's resource tracker,
            # so the attach is no second owner): the parent unlinks the block
            self.shm = shared_memory.SharedMemory(name=name)
        self.name = self.shm.name
        self.rgb = np.ndarray((capacity, height, width, 3), np.uint8, self.shm.buf)
        self.depth = (
            np.ndarray((capacity, height, width), np.float32, self.shm.buf, offset=rgb_bytes)
            if depth
            else None
        )

    def close(self, unlink: bool = False) -> None:
        self.rgb = self.depth = None  # views must go before the buffer closes
        self.shm.close()
        if unlink:
            self.shm.unlink()


def worker_main(
    conn, model_bytes: bytes, camera: str, width: int, height: int, depth: bool, tiles: int
):
    """A render worker: build one context, then draw the requested rows into shared memory.

    Requests: ``("render", shm_name, capacity, lo, arrays)`` draws ``arrays`` (each
    [n, ...]) into rows ``lo : lo + n`` of the shared frames; ``("close",)`` ends it.
    """
    try:
        maker = FrameMaker(pickle.loads(model_bytes), camera, width, height, depth, tiles)
    except Exception as err:
        conn.send(("error", f"{type(err).__name__}: {err}"))
        return
    conn.send(("ready", maker.gl_renderer))
    frames = None
    while True:
        message = conn.recv()
        if message[0] == "close":
            maker.close()
            if frames is not None:
                frames.close()
            return
        _, name, capacity, lo, arrays = message
        try:
            if frames is None or frames.name != name:
                if frames is not None:
                    frames.close()
                frames = SharedFrames(capacity, height, width, depth, name)
            hi = lo + arrays["qpos"].shape[0]
            dep = frames.depth[lo:hi] if depth else None
            maker.render_into(arrays, frames.rgb[lo:hi], dep)
        except Exception:
            conn.send(("error", traceback.format_exc(limit=3)))
            continue
        conn.send(("ok", None))


def start_worker(ctx, conn, model_bytes: bytes, *args):
    """Start a render worker process (``ctx``: a spawn context) that runs this file alone
    and talks over ``conn``; ``args``: ``worker_main``'s camera, width, height, depth, tiles."""
    # Run as a script, the worker imports mujoco and numpy only, not the pentapede package
    # (jax, mjx): it starts in a fraction of a second.
    proc = ctx.Process(
        target=runpy.run_path,
        args=(__file__,),
        kwargs={
            "init_globals": {"_WORKER_ARGS": (conn, model_bytes, *args)},
            "run_name": WORKER_RUN_NAME,
        },
        daemon=True,
    )
    proc.start()
    return proc


if __name__ == WORKER_RUN_NAME:  # a render worker started by CameraRenderer
    worker_main(*_WORKER_ARGS)  # noqa: F821  (given by runpy's init_globals)
