"""Offscreen rendering of a batch of MJX states with C MuJoCo's OpenGL renderer.

MJX has no renderer, so each frame is drawn from the C model by a
``gl_frames.FrameMaker`` (one GL context; frames as tiles of one offscreen buffer).
Shadows, reflections, skybox, fog, haze and multisampling are off: on a software
rasteriser they cost far more than the pixels.

``CameraRenderer`` renders any named camera; ``HandCameraRenderer`` (the student's
eye-in-hand view, ``hand_camera``) and ``TrackingRenderer`` (third person,
``track``, for videos) only pick the camera and image size. With ``workers=N > 1``
the batch is split across N processes (spawn context, one GL context each) that
draw into one shared-memory array; only the poses travel over the pipes.

The OpenGL backend is chosen by ``camera.gl_backend`` before ``mujoco`` is imported.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle

import numpy as np

from pentapede.camera.gl_frames import (
    DEFAULT_TILES,
    FrameMaker,
    GLUnavailableError,
    SharedFrames,
    start_worker,
)
from pentapede.camera.settings import HAND_CAMERA, TRACK_CAMERA

# The workers' shared frames at most: /dev/shm is 64 MB in a default Docker container.
SHARED_BYTES = 32 * 2**20


def default_workers() -> int:
    """Render processes to use by default: 1 on a GPU host, else the cores this process may use.

    On a GPU, contexts of several processes are time-sliced by the driver and queue
    rather than overlap (docs/BENCHMARKS.md: 16 workers drew no faster than one);
    on a CPU (llvmpipe) each worker adds a core.
    """
    from pentapede.camera import gl_backend

    if gl_backend.has_gpu_device():
        return 1
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def state_arrays(state) -> dict[str, np.ndarray]:
    """The fields a frame depends on, copied to numpy from a (batched) ``State`` or ``mjx.Data``."""
    data = getattr(state, "data", state)
    return {
        "qpos": np.asarray(data.qpos, dtype=np.float64),
        "mocap_pos": np.asarray(data.mocap_pos, dtype=np.float64),
        "mocap_quat": np.asarray(data.mocap_quat, dtype=np.float64),
    }


class CameraRenderer:
    """Renders camera ``camera`` of ``env.mj_model`` for a batch of states.

    ``render(state)`` returns uint8 ``[B, H, W, 3]`` for a batched ``State`` (from
    ``VecEnv``) or ``[H, W, 3]`` for a single env's; with ``depth=True`` it returns
    ``(rgb, depth)``, depth float32 ``[B, H, W]`` in metres along the camera axis.
    ``workers > 1`` spreads each batch over that many processes (one GL context
    each), which draw into shared memory. ``tiles`` caps the frames drawn into one
    offscreen buffer per readback (1: render and read each frame on its own).
    ``gl_renderers`` names each context's GL_RENDERER. Close it (or use it as a
    context manager) to free the contexts.
    """

    def __init__(
        self,
        env,
        camera: str,
        width: int = 64,
        height: int = 64,
        depth: bool = False,
        workers: int = 1,
        tiles: int = DEFAULT_TILES,
    ):
        if width < 1 or height < 1:
            raise ValueError(f"render: width and height must be >= 1, got {width}x{height}")
        if workers < 1:
            raise ValueError(f"render: workers must be >= 1, got {workers}")
        if tiles < 1:
            raise ValueError(f"render: tiles must be >= 1, got {tiles}")
        model = getattr(env, "mj_model", env)
        self.camera = camera
        self.width, self.height, self.depth = width, height, depth
        self.workers, self.tiles = workers, tiles
        self.gl_renderers: list[str] = []
        self._maker = None
        self._frames: SharedFrames | None = None
        self._conns: list = []
        self._procs: list = []
        if workers == 1:
            self._maker = FrameMaker(model, camera, width, height, depth, tiles)
            self.gl_renderers = [self._maker.gl_renderer]
        else:
            self._start_pool(model, workers)

    def _start_pool(self, model, workers: int) -> None:
        ctx = mp.get_context("spawn")
        model_bytes = pickle.dumps(model)
        args = (self.camera, self.width, self.height, self.depth, self.tiles)
        for _ in range(workers):
            parent, child = ctx.Pipe()
            proc = start_worker(ctx, child, model_bytes, *args)
            child.close()
            self._conns.append(parent)
            self._procs.append(proc)
        errors = []
        for conn, proc in zip(self._conns, self._procs, strict=True):
            try:
                kind, msg = conn.recv()
            except EOFError:
                proc.join(timeout=5)
                kind, msg = (
                    "error",
                    (
                        f"exited during start-up (exit code {proc.exitcode}); a script that "
                        "starts render workers needs an `if __name__ == '__main__':` guard"
                    ),
                )
            if kind == "error":
                errors.append(msg)
            else:
                self.gl_renderers.append(msg)
        if errors:
            self.close()
            raise GLUnavailableError(f"render worker failed: {errors[0]}")

    def render(self, state):
        """Frames of ``state`` (a ``State`` or ``mjx.Data``, batched or not); see the class."""
        return self.render_arrays(**state_arrays(state))

    def render_arrays(self, qpos, mocap_pos, mocap_quat):
        """Frames for ``qpos`` [B, nq], ``mocap_pos`` [B, nmocap, 3], ``mocap_quat`` [B, nmocap, 4].

        Unbatched inputs ([nq], ...) give unbatched frames.
        """
        arrays = {
            "qpos": np.asarray(qpos, np.float64),
            "mocap_pos": np.asarray(mocap_pos, np.float64),
            "mocap_quat": np.asarray(mocap_quat, np.float64),
        }
        single = arrays["qpos"].ndim == 1
        if single:
            arrays = {k: v[None] for k, v in arrays.items()}
        n = arrays["qpos"].shape[0]
        rgb = np.empty((n, self.height, self.width, 3), np.uint8)
        dep = np.empty((n, self.height, self.width), np.float32) if self.depth else None
        if self._maker is not None:
            self._maker.render_into(arrays, rgb, dep)
        else:
            self._render_pool(arrays, rgb, dep)
        if single:
            rgb = rgb[0]
            dep = dep[0] if dep is not None else None
        return (rgb, dep) if self.depth else rgb

    def _render_pool(self, arrays, rgb, dep) -> None:
        """Split the batch over the workers, in chunks that fit the shared block."""
        if not self._conns:
            raise RuntimeError("render: this renderer is closed")
        n = rgb.shape[0]
        frame_bytes = self.height * self.width * (3 + (4 if self.depth else 0))
        chunk = max(1, min(n, SHARED_BYTES // frame_bytes))
        if self._frames is None or self._frames.capacity < chunk:
            if self._frames is not None:
                self._frames.close(unlink=True)
            self._frames = SharedFrames(chunk, self.height, self.width, self.depth)
        for lo in range(0, n, chunk):
            hi = min(n, lo + chunk)
            self._render_chunk({k: v[lo:hi] for k, v in arrays.items()}, hi - lo)
            rgb[lo:hi] = self._frames.rgb[: hi - lo]
            if dep is not None:
                dep[lo:hi] = self._frames.depth[: hi - lo]

    def _render_chunk(self, arrays, n: int) -> None:
        """Workers draw ``arrays`` ([n, ...]) into rows 0..n-1 of the shared frames."""
        frames = self._frames
        bounds = np.linspace(0, n, len(self._conns) + 1).astype(int)
        busy = []
        for conn, lo, hi in zip(self._conns, bounds[:-1], bounds[1:], strict=True):
            if hi > lo:
                part = {k: v[lo:hi] for k, v in arrays.items()}
                conn.send(("render", frames.name, frames.capacity, int(lo), part))
                busy.append(conn)
        errors = []
        for conn in busy:
            try:
                kind, msg = conn.recv()
            except EOFError:
                self.close()
                raise RuntimeError("render: a worker process died") from None
            if kind == "error":
                errors.append(msg)
        if errors:
            raise RuntimeError(f"render worker failed:\n{errors[0]}")

    def close(self) -> None:
        """Free the GL context(s), stop the workers and free the shared frames."""
        if self._maker is not None:
            self._maker.close()
            self._maker = None
        for conn in self._conns:
            try:
                conn.send(("close",))
                conn.close()
            except (BrokenPipeError, OSError):
                pass
        for proc in self._procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()
        self._conns, self._procs = [], []
        if self._frames is not None:
            self._frames.close(unlink=True)
            self._frames = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


class HandCameraRenderer(CameraRenderer):
    """The student's eye-in-hand view (camera ``hand_camera``, 80 deg), 64x64 by default."""

    def __init__(self, env, width=64, height=64, depth=False, workers=1, tiles=DEFAULT_TILES):
        super().__init__(env, HAND_CAMERA, width, height, depth, workers, tiles)


class TrackingRenderer(CameraRenderer):
    """The third-person view that follows the base (camera ``track``), for videos."""

    def __init__(self, env, width=640, height=480, depth=False, workers=1, tiles=DEFAULT_TILES):
        super().__init__(env, TRACK_CAMERA, width, height, depth, workers, tiles)
