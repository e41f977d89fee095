"""DAgger rounds (Ross et al. 2011, as rsl_rl's ``Distillation``): the student drives.

A batched ``VecEnv`` with the hand camera rendered every step; with probability
``beta`` per env and step the teacher's action is executed instead; the teacher
labels every visited state (its action; the ball's truth and its pixels in the frame,
``ball_labels.BallPictures``); the samples are written as a shard of the round, join
the training samples and training goes on. A later chunk of rounds (``--init-from``)
aggregates the earlier rounds' shards again (``prior_dagger_rounds``).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from student import dataset as dataset_lib
from student import networks, policy
from student.ball_labels import BallPictures, mask_pixels, picture_labels, unpack_mask
from student.configs import DaggerConfig

DAGGER_EPISODE_OFFSET = 1 << 44  # DAgger episode ids: (round + 1) * offset + env * 2**20 + local


class DistillError(RuntimeError):
    """A dataset or teacher that cannot be used for distillation (one-line message)."""


class DaggerCollector:
    """The student drives ``num_envs`` envs (the teacher's action with probability beta),
    the teacher labels each state; the hand camera is rendered every control step.

    ``teacher_fn(obs_dict) -> [B, 18]`` must be jittable (``TeacherPolicy.policy_fn``).
    """

    def __init__(self, env, teacher_fn: Callable, net_cfg: networks.NetworkConfig, num_envs: int):
        from pentapede import VecEnv

        self.env, self.net_cfg, self.num_envs = env, net_cfg, num_envs
        self.vec = VecEnv(env, num_envs)
        self._reset = jax.jit(self.vec.reset)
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

        self._step = jax.jit(step)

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
        from student.collect_config import EPISODE_STRIDE

        net = self.net_cfg
        key_reset, key_mix = jax.random.split(key)
        state = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), self._reset(key_reset))
        stacker = policy.FrameStacker(self.num_envs, net.frame_stack, net.frame_stride)
        local = np.zeros(self.num_envs, np.int64)
        env_ids = np.arange(self.num_envs, dtype=np.int64)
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
                record["episode"] = episode_base + env_ids * EPISODE_STRIDE + local
                parts.append(record)
            for k, v in stats.items():
                totals[k] = totals.get(k, 0.0) + float(np.sum(v))
            local += np.asarray(stats["done"]).astype(np.int64)
        out = {k: np.concatenate([p[k] for p in parts]) for k in dataset_lib.SHARD_FIELDS}
        return out, summarize(totals, steps * self.num_envs, len(out["state"]))


def mix_actions(key: jax.Array, beta, teacher_action: jax.Array, student_action: jax.Array):
    """The executed actions [B, 18]: the teacher's with probability ``beta`` per env, else the
    student's; and where the teacher's was taken (bool [B])."""
    use_teacher = jax.random.uniform(key, teacher_action.shape[:1]) < beta
    return jnp.where(use_teacher[:, None], teacher_action, student_action), use_teacher


def step_stats(nxt, student_action, ball, record: dict, use_teacher) -> dict[str, jax.Array]:
    """Per-env figures [B] of one DAgger step (``summarize`` adds them up): the step's reward,
    in_view, done, fell; the student's action MSE to the label ``record["action"]``; its
    squared ball - base error where the ball is in the picture (``record["ball"]``: the
    truth, ``record["ball_mask"]`` its pixels)."""
    teacher_action = record["action"]
    width = 8 * record["ball_mask"].shape[-1]  # padded columns are never set
    labels = picture_labels(record["ball"], mask_pixels(unpack_mask(record["ball_mask"], width)))
    return {
        "reward": nxt.reward,
        "in_view": nxt.metrics["in_view"],
        "done": nxt.done,
        "fell": nxt.metrics["fell"],
        "action_mse": jnp.mean(jnp.square(jnp.clip(student_action, -1, 1) - teacher_action), -1),
        "ball_sq": labels[:, 0] * jnp.sum(jnp.square(ball[:, 4:7] - labels[:, 4:7]), -1),
        "teacher_driven": use_teacher.astype(jnp.float32),
        "visible": labels[:, 0],
    }


def summarize(totals: dict, n: int, recorded: int) -> dict:
    """A round's summary from ``step_stats`` summed over its ``n`` env steps."""
    t = {k: float(v) for k, v in totals.items()}
    summary = {
        "reward_per_step": t["reward"] / n,
        "in_view": t["in_view"] / n,
        "episodes_ended": t["done"],
        "falls": t["fell"],
        "student_teacher_action_mse": t["action_mse"] / n,
        "teacher_driven": t["teacher_driven"] / n,
        "recorded": recorded,
    }
    summary["in_picture"] = t["visible"] / n
    if t["visible"] > 0:
        summary["ball_position_rmse"] = math.sqrt(t["ball_sq"] / t["visible"])
    return summary


def prior_dagger_rounds(
    initial: policy.StudentPolicy, manifest: dict, log_fn
) -> tuple[list[dict], int]:
    """The DAgger rounds a saved student was trained on, to aggregate again in a later chunk:
    its config's ``dagger_data`` (or, for a student saved before that key, the rounds in its
    metrics.jsonl, files under its ``dagger/``). A round whose file is gone (a student
    shipped without its data) is left out with a warning; one whose sha256 differs, or a
    student labelled by another teacher than the dataset's, is refused. Returns the rounds
    found and how many rounds the student went through (later rounds are numbered on)."""
    config, directory = initial.config, initial.directory
    if "dagger_data" in config:
        entries = [dict(e) for e in config["dagger_data"]]
    else:
        metrics = directory / policy.METRICS
        lines = metrics.read_text().splitlines() if metrics.is_file() else []
        records = [json.loads(line) for line in lines]
        done = config.get("counters", {}).get("dagger_rounds", 0)  # rounds it was trained on
        rounds = directory / "dagger"
        entries = [
            {"path": str(rounds / f"round_{r['round']:03d}.npz"), "sha256": r["sha256"]}
            for r in records
            if r.get("phase") == "dagger" and r["round"] <= done
        ]
    if not entries:
        return [], 0
    teacher = config.get("teacher", {}).get("sha256")
    labelled_by = manifest.get("teacher", {}).get("sha256")
    if teacher and labelled_by and teacher != labelled_by:
        raise DistillError(
            f"--init-from {directory}: its DAgger rounds were labelled by teacher "
            f"{teacher[:12]}..., the dataset by {labelled_by[:12]}..."
        )
    found = []
    for entry in entries:
        path = Path(entry["path"])
        if not path.is_file():
            if log_fn:
                log_fn(f"warning: DAgger round {path} of {directory} is gone; going on without it")
            continue
        digest = dataset_lib.sha256_file(path)
        if digest != entry["sha256"]:
            raise DistillError(
                f"DAgger round {path}: sha256 {digest[:12]}... is not the saved one (changed or "
                "truncated); put the saved file back, or remove it to go on without that round"
            )
        found.append({"path": str(path.resolve()), "sha256": digest})
    if log_fn:
        log_fn(f"student {directory}: aggregating {len(found)} of {len(entries)} DAgger rounds")
    return found, len(entries)


def load_prior_rounds(
    initial: policy.StudentPolicy, manifest: dict, log_fn
) -> tuple[list[dict], int, dict[str, np.ndarray] | None]:
    """``prior_dagger_rounds`` with their shards loaded: (entries with their ``frames``,
    rounds the student went through, the rounds' samples in one dict or None)."""
    dagger_data, prior_rounds = prior_dagger_rounds(initial, manifest, log_fn)
    rounds = [dataset_lib.load_shard(entry["path"]) for entry in dagger_data]
    for entry, arrays in zip(dagger_data, rounds, strict=True):
        entry["frames"] = int(len(arrays["state"]))
    if not rounds:
        return dagger_data, prior_rounds, None
    # one concatenation, not one per round
    return dagger_data, prior_rounds, {k: np.concatenate([a[k] for a in rounds]) for k in rounds[0]}


def record_every_of(cfg: DaggerConfig, net_cfg: networks.NetworkConfig) -> int:
    """Control steps between recorded states: ``record_every``, or the frame stride."""
    record_every = cfg.record_every or net_cfg.frame_stride
    if net_cfg.frame_stack > 1 and record_every != net_cfg.frame_stride:
        raise DistillError(
            f"dagger.record_every ({record_every}) must equal the frame stride "
            f"({net_cfg.frame_stride}) when frames are stacked"
        )
    return record_every


def run_rounds(
    run, cfg: DaggerConfig, collector: DaggerCollector, renderer, first: int, last: int, seed: int
):
    """DAgger rounds ``first`` .. ``last`` of a distillation ``run`` (``student.train.Run``):
    collect with the current student, write the round's shard under ``run.out / "dagger"``,
    aggregate it, retrain, save. Returns the last metrics."""
    record_every = record_every_of(cfg, collector.net_cfg)
    (run.out / "dagger").mkdir(exist_ok=True)
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 1)
    metrics = run.last
    trainer = run.trainer
    for r in range(first, last + 1):
        if run.out_of_time(r):
            break
        round_start = time.monotonic()
        start = time.perf_counter()
        beta = cfg.beta_of(r)
        arrays, stats = collector.rollout(
            trainer.params,
            trainer.normalizer,
            renderer,
            cfg.steps_per_round,
            jax.random.fold_in(key, r),
            beta,
            record_every,
            r * DAGGER_EPISODE_OFFSET,
        )
        run.aggregate(arrays)
        seconds = time.perf_counter() - start
        detail = f"{stats['recorded']} new frames ({len(run.samples)} total) in {seconds:.1f} s"
        save_round(run, r, f"{r}/{last}", beta, arrays, stats, detail)
        if cfg.train_steps:
            metrics = run.fit(cfg.train_steps, f"dagger{r}")
        run.save(metrics, next_round=r + 1)
        run.timed(time.monotonic() - round_start)
    return metrics


def save_round(run, r: int, title: str, beta: float, arrays: dict, stats: dict, detail: str):
    """Round ``r``'s samples written to ``run.out/dagger/round_NNN.npz`` (a shard), listed
    in ``run.dagger_data`` and counted; its record and line (``title``, ``detail``) logged."""
    shard = (run.out / "dagger" / f"round_{r:03d}.npz").resolve()
    digest = dataset_lib.write_shard(shard, arrays)
    frames = int(len(arrays["state"]))
    run.dagger_data.append({"path": str(shard), "sha256": digest, "frames": frames})
    run.counters["dagger_rounds"] += 1
    run.counters["dagger_frames"] += frames
    record = {"phase": "dagger", "round": r, "beta": beta, "sha256": digest, **stats}
    run.trainer.log(
        record,
        f"dagger round {title}: beta {beta:.2f}, {detail} | "
        f"reward/step {stats['reward_per_step']:.4f} "
        f"in view {stats['in_view']:.2f} falls {stats['falls']:.0f} | "
        f"student-teacher action mse {stats['student_teacher_action_mse']:.4f}",
    )
