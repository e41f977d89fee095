"""DAgger's device backend: rollout, frames, labels, the aggregate and the gradient steps in jit.

A round is two jitted calls and no host work per step:
  collect  ``lax.scan`` over the control steps of a ``VecEnv``: the hand camera drawn by
           ``pentapede.camera.ray_camera`` (``render_segment_batch``: the frames and what each pixel
           shows, from one trace; with image randomization, each env's looks drawn when
           its episode starts and kept in the carry), the last frames of each env stacked
           in the carry (``push_frames``), the student acting (the teacher's action
           instead with probability beta, per env and step: ``common.mix_actions``),
           the teacher labelling (its action on ``obs["privileged"]``; the ball's truth
           and its pixels in the frame, for the aux head) into a device ``RingBuffer``
           (``student.dagger.ring_buffer``);
  train    ``lax.scan`` over gradient steps: minibatch rows drawn on the device
           (``jax.random``), gathered from the buffer, and ``training.make_train_step``'s
           loss and Adam step (on a CPU one jitted step dispatched per gradient step:
           see ``make_train_fn``).
``DeviceBackend`` runs them for ``common.run_rounds`` (``DaggerConfig.backend ==
"device"``): it fills the buffer once with the training samples, then per round collects,
hands the round's shard over (one device-to-host copy per round), trains and validates on
the held-out episodes. The buffer stores each sample's stacked input (``[H, W, 3k]``), so
k > 1 costs k x the memory of single frames.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from pentapede.camera import randomization_ranges
from pentapede.camera.randomization import make_randomizer
from pentapede.matmul_precision import traced_at
from student import networks, training
from student.ball_labels import BallPictures
from student.configs import DaggerConfig
from student.dagger.common import (
    STATS,
    episode_ids,
    mix_actions,
    record_every_of,
    step_stats,
    summarize,
)
from student.dagger.ring_buffer import RingBuffer, buffer_bytes, fill, make_buffer
from student.distill_inputs import DistillError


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
    matmul_precision: str = "default",
) -> Callable:
    """Jitted ``collect(params, normalizer, buffer, key, beta) -> (buffer, totals, meta)``.

    ``steps`` control steps of ``num_envs`` envs from a fresh reset (the keys split as
    ``host.DaggerCollector.rollout`` splits them, so with beta = 1 both visit the same states);
    every ``record_every``-th step's samples go into ``buffer`` (donated), env-major
    within a step. ``totals``: sums over envs and steps (reward, in_view, done, fell,
    action_mse, ball_sq, teacher_driven, visible); ``meta``: int32 [steps, B] ``step``
    and ``local`` (episodes the env ended before), to name the recorded rows' episodes.
    ``camera``: a ``pentapede.camera.ray_camera.RayCamera`` of the network's image size;
    ``randomizer``: its ``ImageRandomizer`` (None: the model's looks);
    ``teacher_fn(obs) -> [B, 18]`` jittable (``TeacherPolicy.policy_fn``);
    ``matmul_precision``: JAX's float32 matmul precision the rollout is traced at, the
    dataset's (``student.dataset.matmul_precision``): the teacher's physics and labels.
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

    return jax.jit(traced_at(matmul_precision, collect), donate_argnums=(2,))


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
    ranges = randomization_ranges.preset(randomization)
    h, w = net_cfg.image_height, net_cfg.image_width
    if not ranges.enabled:
        return BallPictures.for_env(env, h, w).camera, None
    randomizer = make_randomizer(env.mj_model, h, w, ranges)
    return randomizer.camera, randomizer


def round_rows(n_steps: int, num_envs: int, record_every: int) -> int:
    """Samples one round records: ``num_envs`` per recorded step."""
    return num_envs * -(-n_steps // record_every)


def round_arrays(
    buffer: RingBuffer, start: int, meta: dict, record_every: int, episode_base: int
) -> dict[str, np.ndarray]:
    """The round's samples as a ``student.dataset`` shard (its newest frame of each stack),
    read from the buffer rows it wrote from ``start`` on: one device-to-host copy."""
    meta = {k: np.asarray(v)[::record_every] for k, v in jax.device_get(meta).items()}
    steps, num_envs = meta["step"].shape
    idx = (start + np.arange(steps * num_envs)) % buffer.capacity
    rows = buffer.take(jnp.asarray(idx))
    rows = jax.device_get({**rows, "images": rows["images"][..., -3:]})  # newest frames only
    episode = episode_ids(episode_base, meta["local"])
    return {
        "images": rows["images"],
        "ball_mask": rows["ball_mask"],
        "state": rows["state"],
        "ball": rows["ball"],
        "action": rows["action"],
        "episode": episode.reshape(-1),
        "step": meta["step"].reshape(-1),
    }


class DeviceBackend:
    """DAgger rounds on the device (``common.Backend``): ray-cast frames, the aggregate in a
    ``RingBuffer`` and the gradient steps in ``make_train_fn``.

    The buffer holds ``cfg.buffer_frames`` samples, filled with the newest training samples
    (0: room for all of them and the frames of the ``rounds`` rounds to come, nothing
    overwritten: the host's aggregate). ``matmul_precision``: the rollouts'
    (``make_collect_fn``); the gradient steps run at the process's.
    """

    label = " (device)"

    def __init__(
        self,
        run,
        cfg: DaggerConfig,
        env,
        teacher_fn: Callable,
        rounds: int,
        matmul_precision: str = "default",
    ):
        trainer = run.trainer
        net_cfg, train_cfg = trainer.net_cfg, trainer.cfg
        self.run, self.cfg = run, cfg
        self.record_every = record_every_of(cfg, net_cfg)
        self.per_round = round_rows(cfg.steps_per_round, cfg.num_envs, self.record_every)
        rows = run.train_rows
        capacity = cfg.buffer_frames or len(rows) + rounds * self.per_round
        if capacity < self.per_round:
            raise DistillError(
                f"dagger.buffer_frames={capacity} holds less than one round "
                f"({self.per_round} frames)"
            )
        rows = rows[-capacity:]  # the newest: earlier DAgger rounds come last
        self.buffer = fill(make_buffer(capacity, net_cfg), run.samples, rows)
        trainer.log(
            {"phase": "dagger_buffer", "capacity": capacity, "filled": len(rows)},
            f"device DAgger: ring buffer of {capacity} frames "
            f"({buffer_bytes(capacity, net_cfg) / 2**30:.2f} GiB), "
            f"{len(rows)} training samples in it",
        )
        camera, randomizer = make_camera(env, net_cfg, cfg.randomization)
        self._collect = make_collect_fn(
            env, teacher_fn, camera, net_cfg, cfg.num_envs, cfg.steps_per_round,
            self.record_every, randomizer, matmul_precision,
        )  # fmt: skip
        self._train = (
            make_train_fn(net_cfg, train_cfg, cfg.train_steps) if cfg.train_steps else None
        )

    def collect(self, key: jax.Array, beta: float, episode_base: int):
        trainer, cfg = self.run.trainer, self.cfg
        start_row = int(self.buffer.write)
        t0 = time.perf_counter()
        self.buffer, totals, meta = self._collect(
            trainer.params, trainer.normalizer, self.buffer, key, beta
        )
        env_steps = cfg.steps_per_round * cfg.num_envs
        stats = summarize(jax.device_get(totals), env_steps, self.per_round)
        collect_s = time.perf_counter() - t0
        stats["collect_frames_per_s"] = env_steps / collect_s
        arrays = round_arrays(self.buffer, start_row, meta, self.record_every, episode_base)
        detail = (
            f"{self.per_round} new frames ({int(self.buffer.count)} in the buffer) in "
            f"{collect_s:.1f} s ({stats['collect_frames_per_s']:.0f} frames/s)"
        )
        return arrays, stats, detail

    def train(self, phase: str) -> dict:
        """One call of ``make_train_fn``'s loop on the buffer; logs its per-step metrics in
        ``log_every`` means (after the fact) and the held-out episodes' scores at the end."""
        run, trainer = self.run, self.run.trainer
        cfg = trainer.cfg
        trainer.key, key_train = jax.random.split(trainer.key)
        t0 = time.perf_counter()
        trainer.params, trainer.opt_state, metrics = self._train(
            trainer.params, trainer.opt_state, trainer.normalizer, self.buffer, key_train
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

    def close(self) -> None:
        """Nothing to free: the buffer goes with the backend."""
