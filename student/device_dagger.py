"""DAgger on the device: rollout, frames, labels, the aggregate and the gradient steps in jit.

A round is two jitted calls and no host work per step:
  collect  ``lax.scan`` over the control steps of a ``VecEnv``: the hand camera drawn by
           ``pentapede.raycam`` (``render_segment_batch``: the frames and what each pixel
           shows, from one trace; with image randomization, each env's looks drawn when
           its episode starts and kept in the carry), the last frames of each env stacked
           in the carry (``push_frames``), the student acting (the teacher's action
           instead with probability beta, per env and step, as ``student.dagger`` does),
           the teacher labelling (its action on ``obs["privileged"]``; the ball's truth
           and its pixels in the frame, for the aux head) into a device ``RingBuffer``;
  train    ``lax.scan`` over gradient steps: minibatch rows drawn on the device
           (``jax.random``), gathered from the buffer, and ``training.make_train_step``'s
           loss and Adam step (on a CPU one jitted step dispatched per gradient step:
           see ``make_train_fn``).
``run_rounds`` is the Python loop around them (a ``student.dagger.run_rounds`` twin for
``DaggerConfig.backend == "device"``): it fills the buffer once with the training samples,
then per round collects, writes the round's shard (one device-to-host copy per round),
trains, validates on the held-out episodes and saves. The buffer stores each sample's
stacked input (``[H, W, 3k]``), so k > 1 costs k x the memory of single frames.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from pentapede import image_randomization, image_ranges
from pentapede.env import BALL_SIZE
from student import networks, training
from student.ball_labels import BallPictures
from student.dagger import (
    DAGGER_EPISODE_OFFSET,
    DistillError,
    mix_actions,
    record_every_of,
    save_round,
    step_stats,
    summarize,
)

FIELDS = ("images", "ball_mask", "state", "ball", "action")  # a training batch's arrays
FILL_CHUNK = 4096  # host samples copied into the buffer at once
# dagger.step_stats's figures, summed over a round in the scan carry
STATS = ("reward", "in_view", "done", "fell", "action_mse", "ball_sq", "teacher_driven", "visible")


@struct.dataclass
class RingBuffer:
    """Training samples on the device, oldest overwritten first: each field [C, ...].

    ``images`` uint8 [C, H, W, 3k] (the stacked frames the student saw), ``ball_mask``
    uint8 [C, H, ceil(W / 8)] (the ball's pixels in the newest frame, packed), ``state``
    [C, 93] (obs["state"]), ``ball`` [C, 7] (the ball's truth,
    ``ball_labels.BallPictures.ball_truth``), ``action`` [C, 18] (the teacher's label);
    ``write`` the next row to fill, ``count`` the rows filled (int32 []).
    """

    images: jax.Array
    ball_mask: jax.Array
    state: jax.Array
    ball: jax.Array
    action: jax.Array
    write: jax.Array
    count: jax.Array

    @property
    def capacity(self) -> int:
        return self.state.shape[0]

    def add(self, rows: dict[str, jax.Array], keep=True) -> RingBuffer:
        """``rows`` (``FIELDS``, each [n, ...], n <= capacity) written at ``write`` on,
        wrapping; only rows where ``keep`` ([n] or a scalar bool) holds."""
        n, cap = rows["state"].shape[0], self.capacity
        if n > cap:
            raise ValueError(f"RingBuffer.add: {n} rows do not fit a buffer of {cap}")
        keep = jnp.broadcast_to(jnp.asarray(keep, bool), (n,))
        offset = jnp.cumsum(keep.astype(jnp.int32)) - 1
        idx = jnp.where(keep, (self.write + offset) % cap, cap)  # cap: out of range, dropped
        kept = jnp.sum(keep.astype(jnp.int32))
        new = {k: getattr(self, k).at[idx].set(rows[k], mode="drop") for k in FIELDS}
        return self.replace(
            **new, write=(self.write + kept) % cap, count=jnp.minimum(self.count + kept, cap)
        )

    def take(self, idx: jax.Array) -> dict[str, jax.Array]:
        """The rows ``idx`` [n] as a training batch (``FIELDS``)."""
        return {k: getattr(self, k)[idx] for k in FIELDS}

    def sample(self, key: jax.Array, batch_size: int) -> dict[str, jax.Array]:
        """``batch_size`` rows drawn uniformly (with replacement) from the filled ones."""
        return self.take(jax.random.randint(key, (batch_size,), 0, jnp.maximum(self.count, 1)))


def make_buffer(capacity: int, net_cfg: networks.NetworkConfig) -> RingBuffer:
    """An empty buffer of ``capacity`` samples on the default device."""
    if capacity < 1:
        raise ValueError(f"make_buffer: capacity must be >= 1, got {capacity}")
    return RingBuffer(
        images=jnp.zeros((capacity, *net_cfg.image_shape), jnp.uint8),
        ball_mask=jnp.zeros(
            (capacity, net_cfg.image_height, -(-net_cfg.image_width // 8)), jnp.uint8
        ),
        state=jnp.zeros((capacity, net_cfg.state_size), jnp.float32),
        ball=jnp.zeros((capacity, BALL_SIZE), jnp.float32),
        action=jnp.zeros((capacity, net_cfg.action_size), jnp.float32),
        write=jnp.zeros((), jnp.int32),
        count=jnp.zeros((), jnp.int32),  # not the same array: both are donated
    )


def buffer_bytes(capacity: int, net_cfg: networks.NetworkConfig) -> int:
    """Device memory of a buffer of ``capacity`` samples, bytes."""
    mask = net_cfg.image_height * -(-net_cfg.image_width // 8)
    per_row = (
        math.prod(net_cfg.image_shape)
        + mask
        + 4 * (net_cfg.state_size + BALL_SIZE + net_cfg.action_size)
    )
    return capacity * per_row


_add = jax.jit(lambda buffer, rows, keep: buffer.add(rows, keep), donate_argnums=0)


def fill(buffer: RingBuffer, samples, rows: np.ndarray, chunk: int = FILL_CHUNK) -> RingBuffer:
    """``samples.batch(rows)`` (``student.samples.Samples``, frames stacked) copied into the
    buffer in chunks of ``chunk`` rows (the last one padded and masked: one compile)."""
    chunk = min(chunk, buffer.capacity)
    for start in range(0, len(rows), chunk):
        part = rows[start : start + chunk]
        n = len(part)
        padded = np.concatenate([part, np.repeat(part[-1:], chunk - n)])
        batch = samples.batch(padded)
        keep = np.arange(chunk) < n
        buffer = _add(buffer, {k: jnp.asarray(batch[k]) for k in FIELDS}, jnp.asarray(keep))
    return buffer


def push_frames(history, frames, new_episode, frame_stack: int, stride: int):
    """``policy.FrameStacker.push`` in ``jnp``, for a scan carry.

    ``history`` uint8 [L, B, H, W, 3] (index 0 newest, L = (k - 1) * stride + 1),
    ``frames`` [B, H, W, 3], ``new_episode`` bool [B] (an env starting an episode has its
    history filled with its first frame) -> (history, images [B, H, W, 3k], oldest first).
    """
    if frame_stack == 1:
        return history, frames
    history = jnp.concatenate([frames[None], history[:-1]], axis=0)
    history = jnp.where(new_episode[None, :, None, None, None], frames[None], history)
    lags = range((frame_stack - 1) * stride, -1, -stride)
    return history, jnp.concatenate([history[lag] for lag in lags], axis=-1)


def make_student_act(net_cfg: networks.NetworkConfig) -> Callable:
    """``act(params, normalizer, images, obs) -> (action [B, 18], ball [B, 7])``: the student
    reads the images and ``obs["state"]`` only, never ``obs["privileged"]``."""
    apply = networks.make_apply_fn(net_cfg)

    def act(params, normalizer, images, obs):
        return apply(params, normalizer, images, obs["state"])

    return act


def make_collect_fn(
    env,
    teacher_fn: Callable,
    camera,
    net_cfg: networks.NetworkConfig,
    num_envs: int,
    steps: int,
    record_every: int,
    randomizer=None,
) -> Callable:
    """Jitted ``collect(params, normalizer, buffer, key, beta) -> (buffer, totals, meta)``.

    ``steps`` control steps of ``num_envs`` envs from a fresh reset (the keys split as
    ``DaggerCollector.rollout`` splits them, so with beta = 1 both visit the same states);
    every ``record_every``-th step's samples go into ``buffer`` (donated), env-major
    within a step. ``totals``: sums over envs and steps (reward, in_view, done, fell,
    action_mse, ball_sq, teacher_driven, visible); ``meta``: int32 [steps, B] ``step``
    and ``local`` (episodes the env ended before), to name the recorded rows' episodes.
    ``camera``: a ``pentapede.raycam.RayCamera`` of the network's image size;
    ``randomizer``: its ``ImageRandomizer`` (None: the model's looks);
    ``teacher_fn(obs) -> [B, 18]`` jittable (``TeacherPolicy.policy_fn``).
    """
    from pentapede import VecEnv

    if (camera.height, camera.width) != (net_cfg.image_height, net_cfg.image_width):
        raise ValueError(
            f"device DAgger: the camera draws {camera.height}x{camera.width}, the student "
            f"takes {net_cfg.image_height}x{net_cfg.image_width}"
        )
    vec = VecEnv(env, num_envs)
    act = make_student_act(net_cfg)
    pictures = BallPictures(env, camera)
    k, stride = net_cfg.frame_stack, net_cfg.frame_stride
    history_shape = ((k - 1) * stride + 1, num_envs, net_cfg.image_height, net_cfg.image_width, 3)
    noisy_sensor = randomizer is not None and randomizer.ranges.noise > 0

    def collect(params, normalizer, buffer, key, beta):
        key_reset, key_mix = jax.random.split(key)
        key_looks = jax.random.fold_in(key_reset, 1)  # the reset's own keys are left alone
        state = vec.reset(key_reset)
        looks = None if randomizer is None else randomizer.draw(key_looks, num_envs)

        def body(carry, t):
            state, looks, history, buffer, local, totals = carry
            new_episode = state.info["step"] == 0
            key_t = jax.random.fold_in(key_mix, t)
            if randomizer is not None:  # an env that starts an episode gets new looks
                looks = randomizer.redraw(jax.random.fold_in(key_looks, t), looks, new_episode)
            frame_keys = None
            if noisy_sensor:
                frame_keys = jax.random.split(jax.random.fold_in(key_t, 1), num_envs)
            frames, seg = camera.render_segment_batch(state.data, looks, frame_keys)
            history, images = push_frames(history, frames, new_episode, k, stride)
            student_action, ball = act(params, normalizer, images, state.obs)
            teacher_action = teacher_fn(state.obs)
            action, use_teacher = mix_actions(key_t, beta, teacher_action, student_action)
            rows = {
                "images": images,
                "ball_mask": pictures.mask(seg),
                "state": state.obs["state"],
                "ball": pictures.truth(state.data),
                "action": teacher_action,
            }
            buffer = buffer.add(rows, t % record_every == 0)
            meta = {"step": state.info["step"], "local": local}
            nxt = vec.step(state, action)
            stats = step_stats(nxt, student_action, ball, rows, use_teacher)
            totals = {name: totals[name] + jnp.sum(v) for name, v in stats.items()}
            local = local + nxt.done.astype(jnp.int32)
            return (nxt, looks, history, buffer, local, totals), meta

        totals = {name: jnp.zeros(()) for name in STATS}
        init = (
            state,
            looks,
            jnp.zeros(history_shape, jnp.uint8),
            buffer,
            jnp.zeros(num_envs, jnp.int32),
            totals,
        )
        (_, _, _, buffer, _, totals), meta = jax.lax.scan(body, init, jnp.arange(steps))
        return buffer, totals, meta

    return jax.jit(collect, donate_argnums=(2,))


def make_train_fn(
    net_cfg: networks.NetworkConfig, cfg: training.TrainConfig, steps: int, loop: str | None = None
) -> Callable:
    """``train(params, opt_state, normalizer, buffer, key) -> (params, opt_state, metrics)``:
    ``steps`` gradient steps of ``training.make_train_step`` on minibatches of
    ``cfg.batch_size`` drawn from ``buffer``'s filled rows on the device; metrics [steps].

    ``loop``: "scan", one jitted ``lax.scan`` over the steps (the default on a GPU), or
    "dispatch", a jitted step (draw, gather, update) dispatched per step from Python, with
    no host copy or wait (the default on a CPU, where XLA leaves a conv's weight gradient
    inside a loop on a slow path: 30x slower measured). The same keys give the same steps.
    """
    loop = loop or ("dispatch" if jax.default_backend() == "cpu" else "scan")
    if loop not in ("scan", "dispatch"):
        raise ValueError(f"make_train_fn: loop must be scan or dispatch, got {loop!r}")
    update = training.make_train_step(net_cfg, cfg)

    def step(params, opt_state, normalizer, buffer, key):
        key_rows, key_step = jax.random.split(key)
        batch = buffer.sample(key_rows, cfg.batch_size)
        return update(params, opt_state, normalizer, batch, key_step)

    if loop == "dispatch":
        step_fn = jax.jit(step, donate_argnums=(0, 1))

        def train_dispatch(params, opt_state, normalizer, buffer, key):
            history = []
            for key_i in jax.random.split(key, steps):
                params, opt_state, metrics = step_fn(params, opt_state, normalizer, buffer, key_i)
                history.append(metrics)
            return params, opt_state, jax.tree.map(lambda *m: jnp.stack(m), *history)

        return train_dispatch

    def train(params, opt_state, normalizer, buffer, key):
        def body(carry, key_i):
            params, opt_state, metrics = step(*carry, normalizer, buffer, key_i)
            return (params, opt_state), metrics

        keys = jax.random.split(key, steps)
        (params, opt_state), metrics = jax.lax.scan(body, (params, opt_state), keys)
        return params, opt_state, metrics

    return jax.jit(train, donate_argnums=(0, 1))


def make_camera(env, net_cfg: networks.NetworkConfig, randomization: str = "none"):
    """(the student's hand camera in JAX, set up as the GL renderer sets up its model; its
    ``ImageRandomizer`` of the ``randomization`` preset, or None)."""
    ranges = image_ranges.preset(randomization)
    h, w = net_cfg.image_height, net_cfg.image_width
    if not ranges.enabled:
        return BallPictures.for_env(env, h, w).camera, None
    randomizer = image_randomization.make_randomizer(env.mj_model, h, w, ranges)
    return randomizer.camera, randomizer


def round_rows(n_steps: int, num_envs: int, record_every: int) -> int:
    """Samples one round records: ``num_envs`` per recorded step."""
    return num_envs * -(-n_steps // record_every)


def round_arrays(
    buffer: RingBuffer, start: int, meta: dict, record_every: int, episode_base: int
) -> dict[str, np.ndarray]:
    """The round's samples as a ``student.dataset`` shard (its newest frame of each stack),
    read from the buffer rows it wrote from ``start`` on: one device-to-host copy."""
    from student.collect_config import EPISODE_STRIDE

    meta = {k: np.asarray(v)[::record_every] for k, v in jax.device_get(meta).items()}
    steps, num_envs = meta["step"].shape
    idx = (start + np.arange(steps * num_envs)) % buffer.capacity
    rows = buffer.take(jnp.asarray(idx))
    rows = jax.device_get({**rows, "images": rows["images"][..., -3:]})  # newest frames only
    env_ids = np.arange(num_envs, dtype=np.int64)[None]
    episode = episode_base + env_ids * EPISODE_STRIDE + meta["local"].astype(np.int64)
    return {
        "images": rows["images"],
        "ball_mask": rows["ball_mask"],
        "state": rows["state"],
        "ball": rows["ball"],
        "action": rows["action"],
        "episode": episode.reshape(-1),
        "step": meta["step"].reshape(-1),
    }


def run_rounds(run, cfg, env, teacher_fn: Callable, first: int, last: int, seed: int) -> dict:
    """DAgger rounds ``first`` .. ``last`` of a distillation ``run``
    (``student.train.Run``) on the device: ``student.dagger.run_rounds`` with ray-cast
    frames, the aggregate in a ``RingBuffer`` and the gradient steps in ``make_train_fn``.
    Each round's shard is written under ``run.out / "dagger"`` (for ``--init-from``).
    Returns the last metrics."""
    trainer = run.trainer
    net_cfg, train_cfg = trainer.net_cfg, trainer.cfg
    record_every = record_every_of(cfg, net_cfg)
    per_round = round_rows(cfg.steps_per_round, cfg.num_envs, record_every)
    rows = run.train_rows
    capacity = cfg.buffer_frames or len(rows) + (last - first + 1) * per_round
    if capacity < per_round:
        raise DistillError(
            f"dagger.buffer_frames={capacity} holds less than one round ({per_round} frames)"
        )
    rows = rows[-capacity:]  # the newest: earlier DAgger rounds come last
    buffer = fill(make_buffer(capacity, net_cfg), run.samples, rows)
    trainer.log(
        {"phase": "dagger_buffer", "capacity": capacity, "filled": len(rows)},
        f"device DAgger: ring buffer of {capacity} frames "
        f"({buffer_bytes(capacity, net_cfg) / 2**30:.2f} GiB), {len(rows)} training samples in it",
    )
    camera, randomizer = make_camera(env, net_cfg, cfg.randomization)
    collect = make_collect_fn(
        env, teacher_fn, camera, net_cfg, cfg.num_envs, cfg.steps_per_round, record_every,
        randomizer,
    )  # fmt: skip
    train = make_train_fn(net_cfg, train_cfg, cfg.train_steps) if cfg.train_steps else None
    (run.out / "dagger").mkdir(exist_ok=True)
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 1)
    metrics = run.last
    for r in range(first, last + 1):
        if run.out_of_time(r):
            break
        round_start = time.monotonic()
        beta = cfg.beta_of(r)
        start_row = int(buffer.write)
        t0 = time.perf_counter()
        buffer, totals, meta = collect(
            trainer.params, trainer.normalizer, buffer, jax.random.fold_in(key, r), beta
        )
        stats = summarize(jax.device_get(totals), cfg.steps_per_round * cfg.num_envs, per_round)
        collect_s = time.perf_counter() - t0
        stats["collect_frames_per_s"] = cfg.steps_per_round * cfg.num_envs / collect_s
        arrays = round_arrays(buffer, start_row, meta, record_every, r * DAGGER_EPISODE_OFFSET)
        title = f"{r}/{last} (device)"
        detail = (
            f"{per_round} new frames ({int(buffer.count)} in the buffer) in {collect_s:.1f} s "
            f"({stats['collect_frames_per_s']:.0f} frames/s)"
        )
        save_round(run, r, title, beta, arrays, stats, detail)
        if train is not None:
            metrics = _train(run, train, buffer, f"dagger{r}")
        run.save(metrics, next_round=r + 1)
        run.timed(time.monotonic() - round_start)
    return metrics


def _train(run, train: Callable, buffer: RingBuffer, phase: str) -> dict:
    """One call of ``train`` on the buffer; logs its per-step metrics in ``log_every``
    means (after the fact) and the held-out episodes' scores at the end."""
    trainer = run.trainer
    cfg = trainer.cfg
    trainer.key, key_train = jax.random.split(trainer.key)
    t0 = time.perf_counter()
    trainer.params, trainer.opt_state, metrics = train(
        trainer.params, trainer.opt_state, trainer.normalizer, buffer, key_train
    )
    metrics = jax.device_get(metrics)
    rate = len(metrics["loss/total"]) / (time.perf_counter() - t0)
    steps = len(metrics["loss/total"])
    for lo in range(0, steps, cfg.log_every):
        hi = min(steps, lo + cfg.log_every)
        means = {k: float(np.mean(v[lo:hi])) for k, v in metrics.items()}
        record = {"phase": phase, "step": trainer.steps_done + hi, **means}
        if hi == steps:
            record["train_steps_per_s"] = rate
            record.update(
                training.validate(
                    trainer.eval_fn,
                    trainer.params,
                    trainer.normalizer,
                    run.samples,
                    run.val_rows,
                    cfg.batch_size,
                )
            )
        line = f"{phase} step {hi:>6d}/{steps} (device) | {training.loss_text(means)}"
        if hi == steps:
            line += f" | {rate:.0f} steps/s | " + training.score_line(record)
        trainer.log(record, line)
    trainer.steps_done += steps
    return record
