"""Offscreen rendering of a batch of MJX states with C MuJoCo's OpenGL renderer.

MJX has no renderer, so each frame is drawn from the C model: the few fields the
picture depends on (``qpos``, ``mocap_pos``, ``mocap_quat``) are copied from the
batched ``mjx.Data`` to numpy, set into one ``mujoco.MjData``, and
``mj_kinematics`` + ``mj_camlight`` (cheaper than ``mj_forward``) place the bodies,
cameras and lights before ``mjv_updateScene`` / ``mjr_render`` draw them. Frames
are drawn as tiles of one large offscreen buffer and read back together (a
readback waits for the GPU; once per frame it stalls the pipeline at every frame).
Shadows, reflections, skybox, fog, haze and multisampling are off: on a software
rasteriser they cost far more than the pixels.

``CameraRenderer`` renders any named camera; ``HandCameraRenderer`` (the student's
eye-in-hand view, ``hand_camera``) and ``TrackingRenderer`` (third person,
``track``, for videos) only pick the camera and image size. With ``workers=N > 1``
the batch is split across N processes (spawn context, one GL context each) that
draw into one shared-memory array; only the poses travel over the pipes.

The OpenGL backend is chosen by ``pentapede.gl`` before ``mujoco`` is imported.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import runpy
import traceback
from multiprocessing import shared_memory

import mujoco  # the backend was chosen by pentapede.gl, imported first by pentapede/__init__
import numpy as np

_WORKER_RUN_NAME = "__pentapede_render_worker__"
if __name__ == _WORKER_RUN_NAME:  # a worker runs this file alone: the package stays unloaded
    _setup = runpy.run_path(os.path.join(os.path.dirname(__file__), "camera_setup.py"))
    FLAGS_OFF, render_model = _setup["FLAGS_OFF"], _setup["render_model"]
else:
    from pentapede.camera_setup import FLAGS_OFF, render_model

MAX_BUFFER_PX = 2048  # the tiled offscreen buffer's largest side, px
DEFAULT_TILES = 1024  # frames per readback by default (32 x 32 tiles at 64x64)
# The workers' shared frames at most: /dev/shm is 64 MB in a default Docker container.
SHARED_BYTES = 32 * 2**20

HAND_CAMERA = "hand_camera"
TRACK_CAMERA = "track"

# Camera / light modes whose pose needs the subtree centres of mass (mj_comPos).
_COM_MODES = (
    mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM,
    mujoco.mjtCamLight.mjCAMLIGHT_TARGETBODYCOM,
)


def default_workers() -> int:
    """Render processes to use by default: 1 on a GPU host, else the cores this process may use.

    On a GPU, contexts of several processes are time-sliced by the driver and queue
    rather than overlap (docs/BENCHMARKS.md: 16 workers drew no faster than one);
    on a CPU (llvmpipe) each worker adds a core.
    """
    from pentapede import gl

    if gl.has_gpu_device():
        return 1
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def red_mask(frames: np.ndarray) -> np.ndarray:
    """Pixels of the red ball: [..., H, W, 3] uint8 -> [..., H, W] bool.

    Red dominates both other channels by a wide margin; shading changes the
    brightness, not that ratio, so the test holds on the lit and the dark side.
    """
    f = frames.astype(np.int16)
    r, g, b = f[..., 0], f[..., 1], f[..., 2]
    return (r >= 60) & (r > 2 * g + 20) & (r > 2 * b + 20)


def state_arrays(state) -> dict[str, np.ndarray]:
    """The fields a frame depends on, copied to numpy from a (batched) ``State`` or ``mjx.Data``."""
    data = getattr(state, "data", state)
    return {
        "qpos": np.asarray(data.qpos, dtype=np.float64),
        "mocap_pos": np.asarray(data.mocap_pos, dtype=np.float64),
        "mocap_quat": np.asarray(data.mocap_quat, dtype=np.float64),
    }


class GLUnavailableError(RuntimeError):
    """No OpenGL backend could create an offscreen context."""


class _FrameMaker:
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
            from pentapede import gl

            self.close()
            raise GLUnavailableError(
                f"offscreen OpenGL failed ({gl.describe()}: {type(err).__name__}: "
                f"{str(err).splitlines()[0] if str(err) else ''}); {gl.INSTALL_HINT}"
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


class _SharedFrames:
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


def _worker_main(
    conn, model_bytes: bytes, camera: str, width: int, height: int, depth: bool, tiles: int
):
    """A render worker: build one context, then draw the requested rows into shared memory.

    Requests: ``("render", shm_name, capacity, lo, arrays)`` draws ``arrays`` (each
    [n, ...]) into rows ``lo : lo + n`` of the shared frames; ``("close",)`` ends it.
    """
    try:
        maker = _FrameMaker(pickle.loads(model_bytes), camera, width, height, depth, tiles)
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
                frames = _SharedFrames(capacity, height, width, depth, name)
            hi = lo + arrays["qpos"].shape[0]
            dep = frames.depth[lo:hi] if depth else None
            maker.render_into(arrays, frames.rgb[lo:hi], dep)
        except Exception:
            conn.send(("error", traceback.format_exc(limit=3)))
            continue
        conn.send(("ok", None))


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
        self._frames: _SharedFrames | None = None
        self._conns: list = []
        self._procs: list = []
        if workers == 1:
            self._maker = _FrameMaker(model, camera, width, height, depth, tiles)
            self.gl_renderers = [self._maker.gl_renderer]
        else:
            self._start_pool(model, workers)

    def _start_pool(self, model, workers: int) -> None:
        ctx = mp.get_context("spawn")
        model_bytes = pickle.dumps(model)
        args = (self.camera, self.width, self.height, self.depth, self.tiles)
        for _ in range(workers):
            parent, child = ctx.Pipe()
            # The worker runs this file as a script, so it imports mujoco and numpy only,
            # not the pentapede package (jax, mjx): it starts in a fraction of a second.
            proc = ctx.Process(
                target=runpy.run_path,
                args=(__file__,),
                kwargs={
                    "init_globals": {"_WORKER_ARGS": (child, model_bytes, *args)},
                    "run_name": _WORKER_RUN_NAME,
                },
                daemon=True,
            )
            proc.start()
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
            self._frames = _SharedFrames(chunk, self.height, self.width, self.depth)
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


def compose_frame(main: np.ndarray, inset: np.ndarray, lines: list[str]) -> np.ndarray:
    """A BGR video frame: ``main`` [H, W, 3] RGB, ``inset`` RGB in its top-right corner, text lines.

    The text goes top-left in white on a dark outline, so it reads on sky and floor.
    """
    import cv2

    frame = np.ascontiguousarray(main[..., ::-1])
    h, w = inset.shape[:2]
    margin = 8
    x0 = frame.shape[1] - w - margin
    frame[margin : margin + h, x0 : x0 + w] = inset[..., ::-1]
    cv2.rectangle(frame, (x0 - 1, margin - 1), (x0 + w, margin + h), (255, 255, 255), 1)
    scale = max(0.4, frame.shape[0] / 900)
    for i, text in enumerate(lines):
        org = (margin, margin + int((i + 1) * (30 * scale + 4)))
        cv2.putText(frame, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(
            frame, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA
        )
    return frame


def write_video(
    env,
    policy_fn,
    path: str,
    seconds: float = 10.0,
    seed: int = 0,
    width: int = 640,
    height: int = 480,
    inset: int | None = None,
) -> int:
    """Roll ``policy_fn`` (obs dict -> action [1, 18]) in one env and write an mp4; return frames.

    ``record_video`` with the hand camera as the picture-in-picture (``inset`` px square,
    a third of the height by default).
    """
    import jax

    inset = inset or max(32, height // 3)
    act = jax.jit(policy_fn)
    with HandCameraRenderer(env, inset, inset, tiles=1) as hand:  # one frame per call

        def view(state):
            return act(state.obs), hand.render(state)[0], []

        return record_video(env, view, path, seconds, seed, width, height)


def record_video(
    env, view, path: str, seconds: float = 10.0, seed: int = 0, width: int = 640, height: int = 480
) -> int:
    """Roll one env driven by ``view`` and write an mp4 of it; return the frames written.

    ``view(state) -> (action [1, 18], inset RGB [h, w, 3], lines)`` acts on the batched
    ``State`` of one env and gives the picture-in-picture and text lines of its frame.
    Each frame is the third-person ``track`` view with the inset and the step's alpha,
    distance to the ball and reward written on it (then ``lines``). One frame per control
    step, so the video plays in real time at ``1 / ctrl_dt`` frames/s.
    """
    import cv2
    import jax

    from pentapede.vec_env import VecEnv

    vec = VecEnv(env, 1)
    step_fn = jax.jit(vec.step)
    state = jax.jit(vec.reset)(jax.random.PRNGKey(seed))
    fps = 1.0 / env.config.ctrl_dt
    steps = max(1, int(round(seconds * fps)))
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    if not writer.isOpened():
        raise RuntimeError(f"write_video: OpenCV cannot open {path} for writing (mp4v)")
    total = 0.0
    with TrackingRenderer(env, width, height, tiles=1) as track:  # one frame per call
        try:
            for t in range(steps):
                alpha = float(state.obs["privileged"][0, 0])
                dist = float(state.metrics["xy_distance"][0])
                lines = [
                    f"t {t * env.config.ctrl_dt:5.2f} s",
                    f"alpha {alpha:.0f}",
                    f"ball xy {dist:.2f} m",
                    f"reward {float(state.reward[0]):.3f} (sum {total:.2f})",
                ]
                action, inset, more = view(state)
                writer.write(compose_frame(track.render(state)[0], inset, lines + list(more)))
                state = step_fn(state, action)
                total += float(state.reward[0])
        finally:
            writer.release()
    return steps


if __name__ == _WORKER_RUN_NAME:  # a render worker started by CameraRenderer
    _worker_main(*_WORKER_ARGS)  # noqa: F821  (given by runpy's init_globals)
