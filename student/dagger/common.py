"""What DAgger's two backends share, so that neither reads the other: the round loop and
what it asks of a backend (``Backend``, ``run_rounds``), the executed action
(``mix_actions``), a step's figures and a round's summary (``step_stats``, ``summarize``),
the recorded samples' episode ids, the round's shard on disk (``save_round``) and the
rounds a saved student was trained on, to aggregate again (``prior_dagger_rounds``).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Protocol

import jax
import jax.numpy as jnp
import numpy as np

from student import dataset as dataset_lib
from student import networks, policy
from student.ball_labels import mask_pixels, picture_labels, unpack_mask
from student.collect_config import EPISODE_STRIDE
from student.configs import DaggerConfig
from student.distill_inputs import DistillError

DAGGER_EPISODE_OFFSET = 1 << 44  # DAgger episode ids: (round + 1) * offset + env * 2**20 + local
ROUNDS_DIR = "dagger"  # a student directory's folder of round shards
# step_stats's figures (each [B]), which summarize adds up over a round
STATS = ("reward", "in_view", "done", "fell", "action_mse", "ball_sq", "teacher_driven", "visible")


class Backend(Protocol):
    """One way of running a DAgger round (``host.HostBackend``, ``device.DeviceBackend``):
    what ``run_rounds`` asks of it. It holds the distillation ``run`` it was made for."""

    label: str  # the log's name of it, after "dagger round r/last": "" or " (device)"

    def collect(
        self, key: jax.Array, beta: float, episode_base: int
    ) -> tuple[dict[str, np.ndarray], dict, str]:
        """``cfg.steps_per_round`` control steps of ``cfg.num_envs`` envs from a fresh reset,
        the current student acting (the teacher's action with probability ``beta``); the
        recorded samples join the training samples. Returns them as a ``student.dataset``
        shard (episode ids from ``episode_base``), their ``summarize`` and the log line's
        detail (frames, seconds)."""
        ...

    def train(self, phase: str) -> dict:
        """``cfg.train_steps`` gradient steps on the aggregate, logged as ``phase``: the
        last metrics."""
        ...

    def close(self) -> None:
        """Free what it holds (render processes)."""
        ...


def run_rounds(run, cfg: DaggerConfig, backend: Backend, first: int, last: int, seed: int):
    """DAgger rounds ``first`` .. ``last`` of a distillation ``run`` (``student.train.Run``):
    collect with the current student (``backend``), write the round's shard under
    ``run.out / "dagger"``, retrain, save. Returns the last metrics."""
    (run.out / ROUNDS_DIR).mkdir(exist_ok=True)
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 1)
    metrics = run.last
    for r in range(first, last + 1):
        if run.out_of_time(r):
            break
        round_start = time.monotonic()
        beta = cfg.beta_of(r)
        arrays, stats, detail = backend.collect(
            jax.random.fold_in(key, r), beta, r * DAGGER_EPISODE_OFFSET
        )
        save_round(run, r, f"{r}/{last}{backend.label}", beta, arrays, stats, detail)
        if cfg.train_steps:
            metrics = backend.train(f"dagger{r}")
        run.save(metrics, next_round=r + 1)
        run.timed(time.monotonic() - round_start)
    return metrics


def record_every_of(cfg: DaggerConfig, net_cfg: networks.NetworkConfig) -> int:
    """Control steps between recorded states: ``record_every``, or the frame stride."""
    record_every = cfg.record_every or net_cfg.frame_stride
    if net_cfg.frame_stack > 1 and record_every != net_cfg.frame_stride:
        raise DistillError(
            f"dagger.record_every ({record_every}) must equal the frame stride "
            f"({net_cfg.frame_stride}) when frames are stacked"
        )
    return record_every


def mix_actions(key: jax.Array, beta, teacher_action: jax.Array, student_action: jax.Array):
    """The executed actions [B, 18]: the teacher's with probability ``beta`` per env, else the
    student's; and where the teacher's was taken (bool [B])."""
    use_teacher = jax.random.uniform(key, teacher_action.shape[:1]) < beta
    return jnp.where(use_teacher[:, None], teacher_action, student_action), use_teacher


def step_stats(nxt, student_action, ball, record: dict, use_teacher) -> dict[str, jax.Array]:
    """Per-env figures [B] of one DAgger step (``STATS``; ``summarize`` adds them up): the
    step's reward, in_view, done, fell; the student's action MSE to the label
    ``record["action"]``; its squared ball - base error where the ball is in the picture
    (``record["ball"]``: the truth, ``record["ball_mask"]`` its pixels)."""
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


def episode_ids(episode_base: int, local: np.ndarray) -> np.ndarray:
    """The recorded samples' episode ids, int64 [..., B]: ``episode_base`` + env *
    ``EPISODE_STRIDE`` + ``local`` (the episodes the env ended before, [..., B])."""
    env_ids = np.arange(np.shape(local)[-1], dtype=np.int64)
    return episode_base + env_ids * EPISODE_STRIDE + np.asarray(local).astype(np.int64)


def round_file(directory: Path, r: int) -> Path:
    """Where round ``r``'s samples of the student in ``directory`` are (a shard)."""
    return directory / ROUNDS_DIR / f"round_{r:03d}.npz"


def save_round(run, r: int, title: str, beta: float, arrays: dict, stats: dict, detail: str):
    """Round ``r``'s samples written to ``run.out/dagger/round_NNN.npz`` (a shard), listed
    in ``run.dagger_data`` and counted; its record and line (``title``, ``detail``) logged."""
    shard = round_file(run.out, r).resolve()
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


def prior_dagger_rounds(
    initial: policy.StudentPolicy, manifest: dict, log_fn
) -> tuple[list[dict], int]:
    """The DAgger rounds a saved student was trained on, to aggregate again in a later chunk:
    its config's ``dagger_data`` (or, for a student saved before that key, the rounds in its
    metrics.jsonl, files under its ``dagger/``). A round whose file is gone (a student
    shipped without its data) is left out with a warning; one whose sha256 differs, or a
    student labelled by another teacher than the dataset's or rolled out at another matmul
    precision (one its config names), is refused. Returns the rounds found and how many
    rounds the student went through (later rounds are numbered on)."""
    config, directory = initial.config, initial.directory
    if "dagger_data" in config:
        entries = [dict(e) for e in config["dagger_data"]]
    else:
        metrics = directory / policy.METRICS
        lines = metrics.read_text().splitlines() if metrics.is_file() else []
        records = [json.loads(line) for line in lines]
        done = config.get("counters", {}).get("dagger_rounds", 0)  # rounds it was trained on
        entries = [
            {"path": str(round_file(directory, r["round"])), "sha256": r["sha256"]}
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
    rolled_at, this_run = initial.matmul_precision, dataset_lib.matmul_precision(manifest)
    if rolled_at is not None and rolled_at != this_run:
        raise DistillError(
            f"--init-from {directory}: its DAgger rounds were rolled out at float32 matmul "
            f"precision {rolled_at!r}, this run's at the dataset's {this_run!r}: one aggregate "
            "would mix two physics; go on with a dataset collected at its precision, or train "
            "a new student"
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
