"""DAgger's host backend: the hand camera drawn by MuJoCo's OpenGL renderer
(``pentapede.camera.gl_renderer``) every control step, a jitted env step, the samples in
host memory.

``DaggerCollector`` rolls the student out in a batched ``VecEnv`` and labels each state;
``HostBackend`` runs a round with it for ``common.run_rounds`` (the reference data:
``DaggerConfig.backend == "host"``).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from pentapede.matmul_precision import traced_at
from student import dataset as dataset_lib
from student import networks, policy
from student.ball_labels import BallPictures
from student.configs import DaggerConfig
from student.dagger.common import episode_ids, mix_actions, record_every_of, step_stats, summarize


class DaggerCollector:
    """The student drives ``num_envs`` envs (the teacher's action with probability beta),
    the teacher labels each state; the hand camera is rendered every control step.

    ``teacher_fn(obs_dict) -> [B, 18]`` must be jittable (``TeacherPolicy.policy_fn``).
    ``matmul_precision``: JAX's float32 matmul precision the steps are traced at, the
    dataset's (``student.dataset.matmul_precision``): the teacher's physics and labels.
    """

    def __init__(
        self,
        env,
        teacher_fn: Callable,
        net_cfg: networks.NetworkConfig,
        num_envs: int,
        matmul_precision: str = "default",
    ):
        from pentapede import VecEnv

        self.env, self.net_cfg, self.num_envs = env, net_cfg, num_envs
        self.vec = VecEnv(env, num_envs)
        self._reset = jax.jit(traced_at(matmul_precision, self.vec.reset))
        apply = networks.make_apply_fn(net_cfg)
        vec = self.vec
        pictures = BallPictures.for_env(env, net_cfg.image_height, net_cfg.image_width)

        def step(params, normalizer, state, images, key, beta):
            student_action, ball = apply(params, normalizer, images, state.obs["state"])
            teacher_action = teacher_fn(state.obs)
            action, use_teacher = mix_actions(key, beta, teacher_action, student_action)
            truth, mask = pictures.of(state.data)
            record = {
                "state": state.obs["state"],
                "ball": truth,
                "ball_mask": mask,
                "action": teacher_action,
                "step": state.info["step"],
            }
            nxt = vec.step(state, action)
            stats = step_stats(nxt, student_action, ball, record, use_teacher)
            return nxt, record, stats

        self._step = jax.jit(traced_at(matmul_precision, step))

    def rollout(
        self,
        params,
        normalizer: dict,
        renderer,
        steps: int,
        key: jax.Array,
        beta: float,
        record_every: int,
        episode_base: int,
    ) -> tuple[dict[str, np.ndarray], dict]:
        """``steps`` control steps from a fresh reset: (samples dict as a shard, stats)."""
        net = self.net_cfg
        key_reset, key_mix = jax.random.split(key)
        state = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), self._reset(key_reset))
        stacker = policy.FrameStacker(self.num_envs, net.frame_stack, net.frame_stride)
        local = np.zeros(self.num_envs, np.int64)
        parts: list[dict] = []
        totals: dict[str, float] = {}
        beta = jnp.float32(beta)
        for t in range(steps):
            frames = renderer.render(state)
            images = stacker.push(frames, np.asarray(state.info["step"]) == 0)
            state, record, stats = self._step(
                params, normalizer, state, jnp.asarray(images), jax.random.fold_in(key_mix, t), beta
            )
            record, stats = jax.device_get((record, stats))
            if t % record_every == 0:
                record["images"] = frames
                record["episode"] = episode_ids(episode_base, local)
                parts.append(record)
            for k, v in stats.items():
                totals[k] = totals.get(k, 0.0) + float(np.sum(v))
            local += np.asarray(stats["done"]).astype(np.int64)
        out = {k: np.concatenate([p[k] for p in parts]) for k in dataset_lib.SHARD_FIELDS}
        return out, summarize(totals, steps * self.num_envs, len(out["state"]))


class HostBackend:
    """DAgger rounds on the host (``common.Backend``): ``DaggerCollector`` with MuJoCo's
    OpenGL renderer, the samples joining ``run.samples``, ``run.fit`` on them.

    ``renderer``: a ``pentapede.camera.gl_renderer.HandCameraRenderer`` of the student's image
    size to draw with (left open); None: a renderer of its own with ``cfg.workers`` render processes
    (0: ``default_workers()``), which ``close`` closes. ``matmul_precision``: the rollouts'
    (``DaggerCollector``); the gradient steps run at the process's.
    """

    label = ""

    def __init__(
        self,
        run,
        cfg: DaggerConfig,
        env,
        teacher_fn: Callable,
        renderer=None,
        matmul_precision: str = "default",
    ):
        net_cfg = run.trainer.net_cfg
        self.run, self.cfg = run, cfg
        self.record_every = record_every_of(cfg, net_cfg)  # fails before the envs and renderer
        self.collector = DaggerCollector(env, teacher_fn, net_cfg, cfg.num_envs, matmul_precision)
        self._own = renderer is None
        if self._own:
            from pentapede.camera.gl_renderer import HandCameraRenderer, default_workers

            workers = cfg.workers or default_workers()
            renderer = HandCameraRenderer(
                env, net_cfg.image_width, net_cfg.image_height, workers=workers
            )
        self.renderer = renderer

    def collect(self, key: jax.Array, beta: float, episode_base: int):
        run, trainer = self.run, self.run.trainer
        start = time.perf_counter()
        arrays, stats = self.collector.rollout(
            trainer.params,
            trainer.normalizer,
            self.renderer,
            self.cfg.steps_per_round,
            key,
            beta,
            self.record_every,
            episode_base,
        )
        run.aggregate(arrays)
        seconds = time.perf_counter() - start
        detail = f"{stats['recorded']} new frames ({len(run.samples)} total) in {seconds:.1f} s"
        return arrays, stats, detail

    def train(self, phase: str) -> dict:
        return self.run.fit(self.cfg.train_steps, phase)

    def close(self) -> None:
        if self._own:
            self.renderer.close()
