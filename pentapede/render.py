"""Offscreen rendering of a batch of MJX states with C MuJoCo's OpenGL renderer.

MJX has no renderer, so each frame is drawn from the C model: the few fields the
picture depends on (``qpos``, ``mocap_pos``, ``mocap_quat``) are copied from the
batched ``mjx.Data`` to numpy, set into one ``mujoco.MjData``, and
``mj_kinematics`` + ``mj_camlight`` (cheaper than ``mj_forward``) place the bodies,
cameras and lights before ``mujoco.Renderer`` draws them. Shadows, reflections,
skybox, fog, haze and multisampling are off: on a software rasteriser they cost
far more than the pixels.

``CameraRenderer`` renders any named camera; ``HandCameraRenderer`` (the student's
eye-in-hand view, ``hand_camera``) and ``TrackingRenderer`` (third person,
``track``, for videos) only pick the camera and image size. With ``workers=N > 1``
the batch is split across N processes (spawn context, one GL context each); the
frames come back over pipes straight into the output array.

The OpenGL backend is chosen by ``pentapede.gl`` before ``mujoco`` is imported.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import runpy
import traceback

import mujoco  # the backend was chosen by pentapede.gl, imported first by pentapede/__init__
import numpy as np

NEAR_M, FAR_M = 0.01, 100.0  # clip planes, m

HAND_CAMERA = "hand_camera"
_WORKER_RUN_NAME = "__pentapede_render_worker__"
TRACK_CAMERA = "track"

# Render flags that cost much and add nothing to a 64x64 student image.
_FLAGS_OFF = (
    mujoco.mjtRndFlag.mjRND_SHADOW,
    mujoco.mjtRndFlag.mjRND_REFLECTION,
    mujoco.mjtRndFlag.mjRND_SKYBOX,
    mujoco.mjtRndFlag.mjRND_FOG,
    mujoco.mjtRndFlag.mjRND_HAZE,
)

# Camera / light modes whose pose needs the subtree centres of mass (mj_comPos).
_COM_MODES = (
    mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM,
    mujoco.mjtCamLight.mjCAMLIGHT_TARGETBODYCOM,
)


def default_workers() -> int:
    """The cores this process may use (``os.sched_getaffinity``), at least 1."""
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
    """One GL context drawing one camera of one model into caller-given arrays."""

    def __init__(self, model: mujoco.MjModel, camera: str, width: int, height: int, depth: bool):
        model = _render_model(model, width, height)
        self.model = model
        self.data = mujoco.MjData(model)
        self.depth = depth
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
        try:
            self.renderer = mujoco.Renderer(model, height=height, width=width)
        except Exception as err:  # the GL libraries raise many kinds
            from pentapede import gl

            raise GLUnavailableError(
                f"offscreen OpenGL failed ({gl.describe()}: {type(err).__name__}: "
                f"{str(err).splitlines()[0] if str(err) else ''}); {gl.INSTALL_HINT}"
            ) from err
        for flag in _FLAGS_OFF:
            self.renderer.scene.flags[flag] = False

    def render_into(self, arrays: dict, rgb: np.ndarray, depth: np.ndarray | None) -> None:
        """Draw frame i of ``arrays`` (each [n, ...]) into ``rgb[i]`` (and ``depth[i]``)."""
        m, d, r = self.model, self.data, self.renderer
        for i in range(rgb.shape[0]):
            d.qpos[:] = arrays["qpos"][i]
            d.mocap_pos[:] = arrays["mocap_pos"][i]
            d.mocap_quat[:] = arrays["mocap_quat"][i]
            mujoco.mj_kinematics(m, d)
            if self.needs_com:
                mujoco.mj_comPos(m, d)
            mujoco.mj_camlight(m, d)
            r.update_scene(d, camera=self.camera, scene_option=self.option)
            r.render(out=rgb[i])
            if depth is not None:
                r.enable_depth_rendering()
                r.render(out=depth[i])
                r.disable_depth_rendering()

    def close(self) -> None:
        self.renderer.close()


def _render_model(model: mujoco.MjModel, width: int, height: int) -> mujoco.MjModel:
    """A copy of ``model`` set up for cheap offscreen frames of at least ``width x height``."""
    model = pickle.loads(pickle.dumps(model))
    model.vis.quality.offsamples = 0  # no multisampling
    # MuJoCo scales the clip planes by the model's extent, which far-parked mocap bodies
    # inflate; an arm's-length near plane would then cut a tree right in front of the lens.
    extent = max(model.stat.extent, 1e-6)
    model.vis.map.znear = NEAR_M / extent
    model.vis.map.zfar = FAR_M / extent
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    return model


def _worker_main(conn, model_bytes: bytes, camera: str, width: int, height: int, depth: bool):
    """A render worker: build one context, then answer ``render`` requests until ``close``."""
    try:
        maker = _FrameMaker(pickle.loads(model_bytes), camera, width, height, depth)
    except Exception as err:
        conn.send(("error", f"{type(err).__name__}: {err}"))
        return
    conn.send(("ready", None))
    while True:
        message = conn.recv()
        if message[0] == "close":
            maker.close()
            return
        arrays = message[1]
        n = arrays["qpos"].shape[0]
        try:
            rgb = np.empty((n, height, width, 3), np.uint8)
            dep = np.empty((n, height, width), np.float32) if depth else None
            maker.render_into(arrays, rgb, dep)
        except Exception:
            conn.send(("error", traceback.format_exc(limit=3)))
            continue
        conn.send(("ok", n))
        conn.send_bytes(_bytes_view(rgb))
        if dep is not None:
            conn.send_bytes(_bytes_view(dep))


def _bytes_view(array: np.ndarray) -> np.ndarray:
    """A flat uint8 view of a C-contiguous array: ``Connection`` counts bytes by ``len()``."""
    return array.reshape(-1).view(np.uint8)


class CameraRenderer:
    """Renders camera ``camera`` of ``env.mj_model`` for a batch of states.

    ``render(state)`` returns uint8 ``[B, H, W, 3]`` for a batched ``State`` (from
    ``VecEnv``) or ``[H, W, 3]`` for a single env's; with ``depth=True`` it returns
    ``(rgb, depth)``, depth float32 ``[B, H, W]`` in metres along the camera axis.
    ``workers > 1`` spreads each batch over that many processes (one GL context
    each). Close it (or use it as a context manager) to free the contexts.
    """

    def __init__(
        self,
        env,
        camera: str,
        width: int = 64,
        height: int = 64,
        depth: bool = False,
        workers: int = 1,
    ):
        if width < 1 or height < 1:
            raise ValueError(f"render: width and height must be >= 1, got {width}x{height}")
        if workers < 1:
            raise ValueError(f"render: workers must be >= 1, got {workers}")
        model = getattr(env, "mj_model", env)
        self.camera = camera
        self.width, self.height, self.depth = width, height, depth
        self.workers = workers
        self._maker = None
        self._conns: list = []
        self._procs: list = []
        if workers == 1:
            self._maker = _FrameMaker(model, camera, width, height, depth)
        else:
            self._start_pool(model, workers)

    def _start_pool(self, model, workers: int) -> None:
        ctx = mp.get_context("spawn")
        model_bytes = pickle.dumps(model)
        args = (self.camera, self.width, self.height, self.depth)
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
        if not self._conns:
            raise RuntimeError("render: this renderer is closed")
        n = rgb.shape[0]
        bounds = np.linspace(0, n, len(self._conns) + 1).astype(int)
        busy = []
        for conn, lo, hi in zip(self._conns, bounds[:-1], bounds[1:], strict=True):
            if hi > lo:
                conn.send(("render", {k: v[lo:hi] for k, v in arrays.items()}))
                busy.append((conn, lo, hi))
        errors = []
        for conn, lo, hi in busy:
            try:
                kind, msg = conn.recv()
            except EOFError:
                self.close()
                raise RuntimeError("render: a worker process died") from None
            if kind == "error":
                errors.append(msg)
                continue
            conn.recv_bytes_into(_bytes_view(rgb[lo:hi]))
            if dep is not None:
                conn.recv_bytes_into(_bytes_view(dep[lo:hi]))
        if errors:
            raise RuntimeError(f"render worker failed:\n{errors[0]}")

    def close(self) -> None:
        """Free the GL context(s) and stop the workers."""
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

    def __init__(self, env, width=64, height=64, depth=False, workers=1):
        super().__init__(env, HAND_CAMERA, width, height, depth, workers)


class TrackingRenderer(CameraRenderer):
    """The third-person view that follows the base (camera ``track``), for videos."""

    def __init__(self, env, width=640, height=480, depth=False, workers=1):
        super().__init__(env, TRACK_CAMERA, width, height, depth, workers)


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

    The third-person ``track`` view with the hand camera as a picture-in-picture
    (``inset`` px square, a quarter of the height by default) and the step's alpha,
    distance to the ball and reward written on it. One frame per control step, so
    the video plays in real time at ``1 / ctrl_dt`` frames/s.
    """
    import cv2
    import jax

    from pentapede.vec_env import VecEnv

    inset = inset or max(32, height // 3)
    vec = VecEnv(env, 1)
    step_fn = jax.jit(lambda s: vec.step(s, policy_fn(s.obs)))
    state = jax.jit(vec.reset)(jax.random.PRNGKey(seed))
    fps = 1.0 / env.config.ctrl_dt
    steps = max(1, int(round(seconds * fps)))
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    if not writer.isOpened():
        raise RuntimeError(f"write_video: OpenCV cannot open {path} for writing (mp4v)")
    total = 0.0
    with (
        TrackingRenderer(env, width, height) as track,
        HandCameraRenderer(env, inset, inset) as hand,
    ):
        try:
            for t in range(steps):
                arrays = state_arrays(state)
                alpha = float(state.obs["privileged"][0, 0])
                dist = float(state.metrics["xy_distance"][0])
                lines = [
                    f"t {t * env.config.ctrl_dt:5.2f} s",
                    f"alpha {alpha:.0f}",
                    f"ball xy {dist:.2f} m",
                    f"reward {float(state.reward[0]):.3f} (sum {total:.2f})",
                ]
                frame = compose_frame(
                    track.render_arrays(**arrays)[0], hand.render_arrays(**arrays)[0], lines
                )
                writer.write(frame)
                state = step_fn(state)
                total += float(state.reward[0])
        finally:
            writer.release()
    return steps


if __name__ == _WORKER_RUN_NAME:  # a render worker started by CameraRenderer
    _worker_main(*_WORKER_ARGS)  # noqa: F821  (given by runpy's init_globals)
