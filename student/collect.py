"""The student's image dataset: a teacher drives batched MJX envs; the hand camera is rendered.

Each shard is an independent, seeded rollout: shard ``i`` resets ``num_envs`` envs from
``fold_in(PRNGKey(seed), i)``, rolls ``warmup_steps + steps_per_shard`` control steps
(``VecEnv`` auto-resets finished episodes) and keeps every ``render_every``-th state:
its hand-camera image, the ball's pixels in it (``ball_mask``, from the ray camera's
segmentation of the same state), ``obs["state"]``, the ball's truth
(``ball_labels.BallPictures.ball_truth``) and the teacher's deterministic action (the
label; the executed action may carry Gaussian noise, for coverage). So a resumed
collection skips finished shards and redoes the rest bit for bit, and a larger
``num_shards`` extends a dataset.

``renderer="gl"``: the frames are drawn by MuJoCo's OpenGL renderer on the host, and the
physics of the next ``render_every`` steps (one jitted ``lax.scan``) is dispatched
before the current frames are drawn, so on a GPU host the env steps while the CPU
workers draw. ``renderer="raycam"``: the ray camera draws them inside the jitted
rollout, with image randomization (``randomization``, a
``pentapede.camera.randomization`` preset) drawn per env at each episode's start.

The rollout runs at the teacher's float32 matmul precision (``Collector``), which the
manifest names (``dataset.matmul_precision``).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from pentapede import VecEnv
from pentapede.camera import randomization_ranges
from pentapede.camera.gl_renderer import HandCameraRenderer, default_workers
from pentapede.camera.randomization import make_randomizer
from pentapede.env import config_dict
from pentapede.matmul_precision import traced_at
from student import dataset
from student.ball_labels import MIN_BALL_PIXELS, BallPictures
from student.collect_config import EPISODE_STRIDE, CollectConfig


def checkpoint_hash(path: str | Path) -> str:
    """sha256 of a teacher checkpoint: of the file, or of a directory's files (names and bytes)."""
    path = Path(path)
    if path.is_file():
        return dataset.sha256_file(path)
    if not path.is_dir():
        raise FileNotFoundError(f"teacher checkpoint {path} does not exist")
    main = path / "checkpoint.msgpack"
    if main.is_file():  # teacher/checkpoint.py's commit point: params and normalisers
        return dataset.sha256_file(main)
    digest = hashlib.sha256()
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        digest.update(str(f.relative_to(path)).encode() + b"\0")
        digest.update(dataset.sha256_file(f).encode())
    return digest.hexdigest()


def _strong(tree):
    """Strip weak types so the first fed-back state does not compile the step again."""
    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), tree)


class Collector:
    """Jitted rollout pieces for one env, policy and collection config; reuse it across runs.

    ``policy_fn(obs_dict) -> action [B, 18]`` must be jittable (``TeacherPolicy`` is).
    ``pictures`` (``ball_labels.BallPictures``) gives the ball's truth and pixels, from the
    randomizer's camera with image randomization. ``matmul_precision``: JAX's float32 matmul
    precision the rollout is traced at, the teacher's (``TeacherPolicy.matmul_precision``):
    its physics and its labels as it was trained.
    """

    def __init__(
        self, env, policy_fn: Callable, config: CollectConfig, matmul_precision: str = "default"
    ):
        self.env, self.policy_fn, self.config = env, policy_fn, config
        self.matmul_precision = matmul_precision
        self.vec = VecEnv(env, config.num_envs)
        ranges = randomization_ranges.preset(config.randomization)
        self.randomizer = None
        if ranges.enabled:
            self.randomizer = make_randomizer(env.mj_model, config.height, config.width, ranges)
            self.pictures = BallPictures(env, self.randomizer.camera)
        else:
            self.pictures = BallPictures.for_env(env, config.height, config.width)
        self._reset = jax.jit(traced_at(matmul_precision, self.vec.reset))
        self._chunk = jax.jit(traced_at(matmul_precision, self._make_chunk()))

    def _make_chunk(self):
        vec, policy_fn, cfg = self.vec, self.policy_fn, self.config
        pictures, randomizer = self.pictures, self.randomizer
        noisy_sensor = randomizer is not None and randomizer.ranges.noise > 0

        def one_step(carry, key):
            state, episodes, looks = carry
            clean = policy_fn(state.obs)
            noisy = clean + cfg.action_noise * jax.random.normal(key, clean.shape)
            state = vec.step(state, noisy if cfg.action_noise > 0 else clean)
            if randomizer is not None:  # an env that starts an episode gets new looks
                looks = randomizer.redraw(
                    jax.random.fold_in(key, 1), looks, state.info["step"] == 0
                )
            return (state, episodes + state.done.astype(jnp.int32), looks), clean

        def chunk(state, episodes, looks, key):
            """Record ``state``, then roll ``render_every`` steps: (state, episodes, looks,
            record)."""
            data = state.data
            record = {
                "state": state.obs["state"],
                "ball": pictures.truth(data),
                "step": state.info["step"],
                "local_episode": episodes,
            }
            if cfg.renderer == "raycam":
                frame_keys = None
                if noisy_sensor:
                    frame_keys = jax.random.split(jax.random.fold_in(key, 1), cfg.num_envs)
                frames, seg = pictures.camera.render_segment_batch(data, looks, frame_keys)
                record.update(images=frames, ball_mask=pictures.mask(seg))
            else:  # drawn by OpenGL on the host from these
                record.update(qpos=data.qpos, mocap_pos=data.mocap_pos, mocap_quat=data.mocap_quat)
                record["ball_mask"] = pictures.mask(pictures.camera.segment_batch(data))
            keys = jax.random.split(key, cfg.render_every)
            (state, episodes, looks), actions = jax.lax.scan(
                one_step, (state, episodes, looks), keys
            )
            record["action"] = actions[0]
            return state, episodes, looks, record

        return chunk

    def rollout_shard(self, index: int, renderer=None) -> dict[str, np.ndarray]:
        """The arrays of shard ``index`` (deterministic in the seed and the index);
        ``renderer``: the GL renderer (``renderer="gl"``)."""
        cfg = self.config
        key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), index)
        key_reset, key_noise = jax.random.split(key)
        state = _strong(self._reset(key_reset))
        episodes = jnp.zeros(cfg.num_envs, jnp.int32)
        looks = None
        if self.randomizer is not None:
            looks = self.randomizer.draw(jax.random.fold_in(key_reset, 1), cfg.num_envs)
        skip = cfg.warmup_steps // cfg.render_every
        total = skip + cfg.steps_per_shard // cfg.render_every
        pending = self._chunk(state, episodes, looks, jax.random.fold_in(key_noise, 0))
        parts = []
        for j in range(total):
            state, episodes, looks, record = pending
            if j + 1 < total:  # dispatch the next physics before rendering this frame
                key_j = jax.random.fold_in(key_noise, j + 1)
                pending = self._chunk(state, episodes, looks, key_j)
            if j < skip:
                continue
            record = jax.device_get(record)
            if cfg.renderer == "gl":
                record["images"] = renderer.render_arrays(
                    record.pop("qpos"), record.pop("mocap_pos"), record.pop("mocap_quat")
                )
            parts.append(record)
        out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        envs = np.tile(np.arange(cfg.num_envs, dtype=np.int64), len(parts))
        local = out.pop("local_episode").astype(np.int64)
        out["episode"] = (index * cfg.num_envs + envs) * EPISODE_STRIDE + local
        return out


def precision_for(out_dir: str | Path, teacher_precision: str) -> str:
    """JAX's float32 matmul precision a collection into ``out_dir`` runs at: the teacher's,
    or that of the dataset already there (one collected before manifests named it ran at
    JAX's default), so that a resumed dataset stays one physics and no shard is lost."""
    try:
        return dataset.matmul_precision(dataset.read_manifest(out_dir))
    except dataset.DatasetError:  # nothing there yet, or a manifest collect() refuses itself
        return teacher_precision


def collect(
    out_dir: str | Path,
    collector: Collector,
    teacher_sha256: str,
    env_overrides: dict,
    teacher_path: str = "",
    renderer=None,
    progress_fn: Callable[[str], None] = print,
    max_minutes: float | None = None,
) -> dict:
    """Collect (or resume) ``config.num_shards`` shards in ``out_dir``; return the manifest.

    Finished shards whose sha256 matches the manifest are skipped; a shard that is
    missing or fails its checksum is collected again. A directory collected with
    another config, env or teacher is refused. ``max_minutes``: no shard starts that
    would end (at the slowest shard's pace) later than this after the call began; the
    manifest then says ``complete: false`` and the same call goes on.
    """
    deadline = None if max_minutes is None else time.monotonic() + 60.0 * max_minutes
    slowest = 0.0
    cfg = collector.config
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    header = _jsonish(
        {
            "format": dataset.FORMAT_VERSION,
            "config": {"collect": cfg.identity(), "env_overrides": dict(env_overrides)},
            "env_config": config_dict(collector.env),
            "teacher": {"path": str(teacher_path), "sha256": teacher_sha256},
            "matmul_precision": collector.matmul_precision,
            "image_shape": [cfg.height, cfg.width, 3],
            "fields": list(dataset.SHARD_FIELDS),
        }
    )
    done: dict[int, dict] = {}
    if (out / dataset.MANIFEST).exists():
        old = dataset.read_manifest(out)
        old = {**old, "matmul_precision": dataset.matmul_precision(old)}
        for name in ("config", "teacher", "matmul_precision", "image_shape"):
            if _jsonish(old.get(name)) != _jsonish(header[name]):
                raise dataset.DatasetError(
                    f"{out}: collected with a different {name} ({old.get(name)!r} vs "
                    f"{header[name]!r}); collect into a new directory"
                )
        for entry in old.get("shards", []):
            try:
                dataset.verify_shard(out, entry)
            except dataset.DatasetError as err:
                progress_fn(f"collect: {err}; collecting it again")
                continue
            done[entry["index"]] = entry

    def manifest():
        shards = [done[i] for i in sorted(done)]
        return {
            **header,
            "num_shards": cfg.num_shards,
            "shards": shards,
            "total_frames": sum(s["count"] for s in shards),
            "complete": all(i in done for i in range(cfg.num_shards)),
        }

    todo = [i for i in range(cfg.num_shards) if i not in done]
    if done:
        progress_fn(
            f"collect: resuming, {len(done)} shard(s) done, {len(todo)} to go (matmul "
            f"precision {collector.matmul_precision})"
        )
    own = renderer is None and bool(todo) and cfg.renderer == "gl"
    if own:
        workers = cfg.workers or default_workers()
        renderer = HandCameraRenderer(collector.env, cfg.width, cfg.height, workers=workers)
    try:
        for i in todo:
            if deadline is not None and time.monotonic() + slowest > deadline:
                progress_fn(f"collect: stopping before shard {i + 1}: the time given is spent")
                break
            start = time.perf_counter()
            arrays = collector.rollout_shard(i, renderer)
            name = dataset.shard_name(i)
            digest = dataset.write_shard(out / name, arrays)
            count = len(arrays["images"])
            done[i] = {"index": i, "file": name, "count": count, "sha256": digest}
            dataset.write_manifest(out, manifest())
            seconds = time.perf_counter() - start
            slowest = max(slowest, seconds)
            note = ", with the jit compile" if i == todo[0] else ""
            in_view, in_picture = arrays["ball"][:, 0].mean(), picture_share(arrays["ball_mask"])
            progress_fn(
                f"collect: shard {i + 1}/{cfg.num_shards}: {count} frames in {seconds:.1f} s "
                f"({count / seconds:.0f} frames/s{note}; in view {in_view:.2f}, "
                f"in the picture {in_picture:.2f})"
            )
    finally:
        if own:
            renderer.close()
    result = manifest()
    dataset.write_manifest(out, result)
    return result


def picture_share(ball_mask: np.ndarray) -> float:
    """Share of frames whose packed ball mask [N, H, W / 8] shows the ball (in_picture)."""
    pixels = np.unpackbits(ball_mask, axis=-1).sum(axis=(1, 2))
    return float(np.mean(pixels >= MIN_BALL_PIXELS)) if len(pixels) else 0.0


def _jsonish(x):
    """``x`` as it reads back from JSON (tuples become lists), for comparisons."""
    return json.loads(json.dumps(x))
