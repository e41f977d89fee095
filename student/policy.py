"""Student checkpoints and the loaded policy: ``save_checkpoint``, ``load_student(DIR)``.

Layout of a student directory:
  config.json       the resolved config: network sizes, image size, frame stack and
                    stride, obs sizes, env overrides and config, teacher sha256,
                    dataset, training config and counters
  student.msgpack   params + state normaliser + the same config (flax.serialization);
                    the commit point, written last
  metrics.jsonl     one JSON line per logged training step / DAgger round
  dagger/           the DAgger rounds' samples (``student.dataset`` shards)

Both files are written atomically (temporary name + ``os.replace``). A directory is a
student's when it holds ``student.msgpack`` (a teacher's holds ``checkpoint.msgpack``).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from student import networks
from student.checkpoint_file import STUDENT_FILE, is_student_dir  # noqa: F401 (its API too)
from teacher.checkpoint import CHECKPOINT as TEACHER_CHECKPOINT
from teacher.checkpoint import (
    VARIANT_FIELDS,  # env fields that change what a policy sees or does
    CheckpointError,
    CheckpointMismatchError,
    atomic_write,
)

FORMAT_VERSION = 1
CONFIG = "config.json"
METRICS = "metrics.jsonl"
# Where a student's frames come from (config.json's "renderer"; "gl" when absent): MuJoCo's
# OpenGL renderer (pentapede.camera.gl_renderer: EGL or OSMesa) or the JAX ray camera
# (pentapede.camera.ray_camera).
RENDERERS = ("gl", "raycam")


class StudentCheckpointError(CheckpointError):
    """A student checkpoint is missing, unreadable or corrupt."""


class StudentMismatchError(CheckpointMismatchError):
    """A student checkpoint does not fit the images, obs or env it is given."""


def _host(tree: Any) -> Any:
    return jax.tree.map(lambda x: np.asarray(x), jax.device_get(tree))


def save_checkpoint(
    directory: str | Path, params: Any, normalizer: dict, config: dict, training: Any = None
) -> None:
    """Write config.json, then student.msgpack (the commit point), both atomically.

    ``config`` must hold ``network`` (a ``NetworkConfig`` dict) and is JSON-serialisable.
    ``training``: a pytree of arrays a resumed run needs (optimiser state, keys), kept in
    student.msgpack and read back by `load_training`; the policy itself never reads it.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    config = {"format_version": FORMAT_VERSION, **config}
    text = json.dumps(config, indent=1, sort_keys=True)
    atomic_write(directory / CONFIG, text.encode())
    payload = {
        "format_version": FORMAT_VERSION,
        "params": flax.serialization.to_state_dict(_host(params)),
        "normalizer": {k: np.asarray(v, np.float32) for k, v in normalizer.items()},
        "config": text,
    }
    if training is not None:
        payload["training"] = flax.serialization.to_state_dict(_host(training))
    atomic_write(directory / STUDENT_FILE, flax.serialization.msgpack_serialize(payload))


def check_student_dir(directory: str | Path) -> None:
    """StudentCheckpointError, saying so when it is a teacher's, if ``directory`` holds no
    student (cheap: nothing is read)."""
    path = Path(directory) / STUDENT_FILE
    if not path.is_file():
        kind = f" (it is a teacher run: it holds {TEACHER_CHECKPOINT})"
        kind = kind if (Path(directory) / TEACHER_CHECKPOINT).is_file() else ""
        raise StudentCheckpointError(
            f"no student checkpoint at {path}{kind}; give a student directory (student.msgpack)"
        )


def _read(directory: Path) -> dict:
    """The raw payload of ``directory``'s student.msgpack; StudentCheckpointError if missing
    (saying so when the directory is a teacher's) or unreadable."""
    check_student_dir(directory)
    path = directory / STUDENT_FILE
    try:
        return flax.serialization.msgpack_restore(path.read_bytes())
    except Exception as e:  # msgpack raises several types on truncated or garbled data
        raise StudentCheckpointError(
            f"corrupt student checkpoint {path}: {type(e).__name__}: {e}"
        ) from None


def saved_config(directory: str | Path) -> dict:
    """The config a student was saved with (its checkpoint file's copy, the one it loads)."""
    return json.loads(_read(Path(directory))["config"])


def load_training(directory: str | Path) -> dict | None:
    """The raw ``training`` state saved with the student of ``directory`` (None if none)."""
    return _read(Path(directory)).get("training")


def _check_image_shape(config: networks.NetworkConfig, shape: tuple, where: str) -> None:
    expected = tuple(config.image_shape)
    if tuple(shape[-3:]) != expected:
        h, w, c = (tuple(shape[-3:]) + (None, None, None))[:3]
        raise StudentMismatchError(
            f"{where}: images are {h}x{w} with {c} channels, the student takes "
            f"{expected[0]}x{expected[1]} with {expected[2]} (frame_stack {config.frame_stack} "
            "x RGB)"
        )


@dataclasses.dataclass(frozen=True)
class StudentPolicy:
    """A loaded student: ``act(images, state) -> action [B, 18]``, ``predict_ball(images, state)``.

    ``images`` uint8 [B, H, W, 3k] (k = frame_stack stacked frames, oldest first; see
    ``FrameStacker``), ``state`` obs["state"] [B, 93]. The ball values are the alpha
    probability, ball - camera and ball - base (base frame, m).
    """

    network: networks.NetworkConfig
    params: Any
    normalizer: dict
    config: dict
    directory: Path | None = None

    def __post_init__(self):
        apply = networks.make_apply_fn(self.network)
        object.__setattr__(self, "_infer", jax.jit(apply))

    @property
    def env_overrides(self) -> dict:
        return dict(self.config.get("env_overrides", {}))

    @property
    def matmul_precision(self) -> str | None:
        """JAX's float32 matmul precision its episodes run at: its dataset's, the teacher's
        (``pentapede.matmul_precision``); None for a student saved before its config named
        one: the process's (JAX_DEFAULT_MATMUL_PRECISION)."""
        return self.config.get("matmul_precision")

    @property
    def renderer(self) -> str:
        """Which renderer draws its frames (``RENDERERS``): the one of its last DAgger rounds."""
        return self.config.get("renderer", "gl")

    def make_renderer(
        self,
        env,
        workers: int = 1,
        renderer: str | None = None,
        randomization: str = "none",
        seed: int = 0,
    ):
        """Its hand camera at its image size, drawn by ``renderer`` (default: its own); with
        image ``randomization`` (a ``pentapede.camera.randomization_ranges`` preset; the ray
        camera's only) drawn per env at each episode's start from ``seed``."""
        from pentapede.camera import randomization_ranges

        renderer = renderer or self.renderer
        net = self.network
        ranges = randomization_ranges.preset(randomization)
        if renderer == "raycam":
            from pentapede.camera.randomization import make_randomizer
            from pentapede.camera.ray_renderer import RayRenderer

            if not ranges.enabled:
                return RayRenderer(env, net.image_width, net.image_height)
            randomizer = make_randomizer(env.mj_model, net.image_height, net.image_width, ranges)
            return RayRenderer(
                env, net.image_width, net.image_height, randomizer=randomizer, seed=seed
            )
        if renderer != "gl":
            raise StudentMismatchError(f"student renderer {renderer!r} is not one of {RENDERERS}")
        if ranges.enabled:
            raise ValueError(f"image randomization {randomization!r} needs the ray camera (raycam)")
        from pentapede.camera.gl_renderer import HandCameraRenderer

        return HandCameraRenderer(env, net.image_width, net.image_height, workers=workers)

    def infer(self, images, state) -> tuple[jax.Array, jax.Array]:
        """(action [B, 18], ball [B, 7]) in one call."""
        self._check(images, state)
        return self._infer(self.params, self.normalizer, jnp.asarray(images), jnp.asarray(state))

    def act(self, images, state) -> jax.Array:
        return self.infer(images, state)[0]

    def predict_ball(self, images, state) -> jax.Array:
        """The aux head's ball values [B, 7] (alpha probability, ball - camera, ball - base)."""
        return self.infer(images, state)[1]

    def _check(self, images, state) -> None:
        _check_image_shape(self.network, np.shape(images), "student.act")
        if np.shape(state)[-1] != self.network.state_size:
            raise StudentMismatchError(
                f"student.act: state obs has {np.shape(state)[-1]} values, the student takes "
                f"{self.network.state_size}"
            )

    def make_env(self, **extra: Any):
        """``pentapede.make_env`` with the student's env overrides (plus ``extra``)."""
        import pentapede

        return pentapede.make_env(**{**self.env_overrides, **extra})

    def check_env(self, env) -> None:
        """Raise StudentMismatchError if ``env`` gives other obs/actions than the student's."""
        problems = []
        size = env.observation_sizes.get("state")
        if size != self.network.state_size:
            problems.append(
                f"obs['state'] has {size} values, the student takes {self.network.state_size}"
            )
        if env.action_size != self.network.action_size:
            problems.append(
                f"{env.action_size} actions, the student gives {self.network.action_size}"
            )
        saved = self.config.get("env_config", {})
        now = dataclasses.asdict(env.config)
        for key in VARIANT_FIELDS:
            if key in saved and saved[key] != now.get(key):
                problems.append(f"env.{key}={saved[key]!r} in the checkpoint, {now.get(key)!r} now")
        if problems:
            raise StudentMismatchError("student does not fit the env: " + "; ".join(problems))

    def make_stacker(self, num_envs: int) -> FrameStacker:
        return FrameStacker(num_envs, self.network.frame_stack, self.network.frame_stride)


def load_student(
    directory: str | Path,
    env=None,
    image_size: tuple[int, int] | None = None,
    frame_stack: int | None = None,
) -> StudentPolicy:
    """Rebuild the student of ``directory``; optionally check it against an env / image size.

    Raises StudentCheckpointError (missing, corrupt) or StudentMismatchError (params that
    do not fit the config, or an env / image size / frame stack other than the student's).
    """
    directory = Path(directory)
    path = directory / STUDENT_FILE
    raw = _read(directory)
    try:
        version = raw["format_version"]
        config = json.loads(raw["config"])
        saved_params = raw["params"]
        normalizer = {k: np.asarray(raw["normalizer"][k], np.float32) for k in ("mean", "std")}
    except Exception as e:  # msgpack raises several types on truncated or garbled data
        raise StudentCheckpointError(
            f"corrupt student checkpoint {path}: {type(e).__name__}: {e}"
        ) from None
    if version != FORMAT_VERSION:
        raise StudentCheckpointError(
            f"{path} has format {version}, this code reads {FORMAT_VERSION}"
        )
    try:
        network = networks.NetworkConfig.from_dict(config["network"])
    except (KeyError, TypeError, ValueError) as e:
        raise StudentCheckpointError(f"{path}: unusable network config: {e}") from None
    template = jax.eval_shape(lambda: networks.init_params(network, jax.random.PRNGKey(0)))
    try:
        params = flax.serialization.from_state_dict(template, saved_params)
    except Exception as e:
        raise StudentMismatchError(
            f"student params in {path} do not fit its network config: {e}"
        ) from None
    for (kp, t), r in zip(
        jax.tree_util.tree_leaves_with_path(template), jax.tree.leaves(params), strict=True
    ):
        if tuple(t.shape) != tuple(np.shape(r)):
            raise StudentMismatchError(
                f"student params in {path}: {jax.tree_util.keystr(kp)} has shape {np.shape(r)}, "
                f"the network config needs {tuple(t.shape)}"
            )
    params = jax.tree.map(lambda r: jnp.asarray(r, jnp.float32), params)
    if normalizer["mean"].shape != (network.state_size,):
        raise StudentMismatchError(
            f"{path}: normaliser has {normalizer['mean'].shape[0]} values, obs['state'] "
            f"{network.state_size}"
        )
    student = StudentPolicy(network, params, normalizer, config, directory)
    if image_size is not None and tuple(image_size) != (network.image_height, network.image_width):
        raise StudentMismatchError(
            f"student {directory} takes {network.image_height}x{network.image_width} images, "
            f"not {image_size[0]}x{image_size[1]}"
        )
    if frame_stack is not None and frame_stack != network.frame_stack:
        raise StudentMismatchError(
            f"student {directory} stacks {network.frame_stack} frame(s), not {frame_stack}"
        )
    if env is not None:
        student.check_env(env)
    return student


class FrameStacker:
    """The last frames of each env, stacked along channels as the student was trained.

    ``push(frames [B, H, W, 3], new_episode [B] bool) -> [B, H, W, 3k]``: frames at lags
    ``(k-1)*stride, ..., stride, 0`` control steps, oldest first. An env starting an
    episode has its history filled with its first frame (as the dataset repeats an
    episode's earliest frame), so k = 1 returns ``frames`` unchanged.
    """

    def __init__(self, num_envs: int, frame_stack: int, stride: int):
        self.num_envs, self.k, self.stride = num_envs, frame_stack, stride
        self.length = (frame_stack - 1) * stride + 1
        self._history: np.ndarray | None = None  # [L, B, H, W, 3], index 0 newest

    def push(self, frames: np.ndarray, new_episode) -> np.ndarray:
        frames = np.asarray(frames)
        if self.k == 1:
            return frames
        new = np.asarray(new_episode, bool).reshape(-1)
        if self._history is None:
            self._history = np.repeat(frames[None], self.length, axis=0)
        else:
            self._history = np.roll(self._history, 1, axis=0)
            self._history[0] = frames
            self._history[:, new] = frames[new][None]
        lags = range((self.k - 1) * self.stride, -1, -self.stride)
        return np.concatenate([self._history[lag] for lag in lags], axis=-1)
