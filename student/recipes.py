"""Named distillation recipes: the images, behaviour cloning and DAgger in one command.

``student-v2``: student v2's whole recipe (issue "Student v2: labels that match the
picture"; stage 3 of the GPU queue), from a teacher directory:
  1. ``OUT/images``: the teacher drives (action noise 0.2) with occlusion on; the ray
     camera draws the hand camera inside the jitted rollout, with the ``training`` image
     randomization drawn per env at each episode's start; each frame keeps the ball's
     pixels, so the student's labels are the picture's (``student.collect``);
  2. ``OUT/student``: behaviour cloning on those frames, then DAgger rounds on the device
     (``student.dagger.device``: ray-cast, randomized frames; occlusion on), the labels
     from each frame's segmentation (``student.ball_labels``).
``student-v2-deployable``: student v2 whose state input holds only what a robot measures
(proprioception; no tree positions, no true base velocity): it finds the trees in its
pixels. Distilled from the same teacher, so its images can be shared (``OUT/images``).
``student-v2-tiny``: the same at a size that runs in minutes on a CPU (a 32 x 32 camera,
a few envs and steps, a small network): the recipe's test.

``run_recipe`` is resumable in chunks: ``max_minutes`` stops it between shards and between
DAgger rounds (each saved), behaviour cloning starts in a call of its own (it runs whole:
about 3 min of an H100 at 20 k steps), and the same call goes on from what is on disk
(shards are deterministic in their seeds: lost ones are collected again).
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path

from student.collect_config import CollectConfig
from student.configs import DaggerConfig, TrainConfig

RECIPE = "recipe.json"  # OUT/recipe.json: the recipe and teacher an output directory is for


@dataclasses.dataclass(frozen=True)
class Recipe:
    """Everything a distillation from a teacher needs, but the teacher."""

    env: dict
    """Env overrides on top of the teacher's (its phase's)."""
    collect: CollectConfig
    """The behaviour-cloning frames."""
    network: dict
    """``student.networks.NetworkConfig`` overrides (the image size is the frames')."""
    train: TrainConfig
    """Behaviour cloning, and the training inside each DAgger round."""
    dagger: DaggerConfig
    """The DAgger rounds."""


def student_v2() -> Recipe:
    """Student v2 on one H100: 614 k frames of 64 x 64, 20 k BC steps, 10 device DAgger rounds
    of 1024 envs x 200 steps (beta 0.5, halved each round), 3 k gradient steps each; the
    prev_action input blanked in half the samples (the copycat shortcut)."""
    return Recipe(
        env={"occlusion": True},
        collect=CollectConfig(
            num_shards=12,
            num_envs=1024,
            steps_per_shard=100,
            render_every=2,
            action_noise=0.2,
            renderer="raycam",
            randomization="training",
        ),
        network={},
        # prev_action blanked in half the samples: without it the student leans on the
        # teacher's last action (benchmarks/bench_copycat.py, docs/BENCHMARKS.md)
        train=TrainConfig(bc_steps=20_000, batch_size=512, prev_action_dropout=0.5),
        dagger=DaggerConfig(
            rounds=10,
            num_envs=1024,
            steps_per_round=200,
            beta=0.5,
            train_steps=3_000,
            backend="device",
            randomization="training",
            buffer_frames=1_500_000,
        ),
    )


def student_v2_tiny() -> Recipe:
    """``student_v2`` in minutes on a CPU: 4 envs, a 32 x 32 camera, a small network."""
    v2 = student_v2()
    return dataclasses.replace(
        v2,
        collect=dataclasses.replace(
            v2.collect, num_shards=2, num_envs=4, steps_per_shard=8, width=32, height=32
        ),
        network={
            "conv_channels": (8, 16, 16),
            "latent_size": 32,
            "policy_hidden": (64, 64),
            "aux_hidden": 32,
        },
        train=dataclasses.replace(
            v2.train, bc_steps=20, batch_size=16, log_every=10, val_fraction=0.25
        ),
        dagger=dataclasses.replace(
            v2.dagger,
            rounds=2,
            num_envs=4,
            steps_per_round=8,
            train_steps=10,
            buffer_frames=DaggerConfig().buffer_frames,
        ),
    )


def student_v2_deployable() -> Recipe:
    """``student_v2`` that reads only what a robot measures of its state: no tree positions,
    no true base velocity (``NetworkConfig.state_input="measured"``); it finds the trees in
    its pixels."""
    v2 = student_v2()
    return dataclasses.replace(v2, network={**v2.network, "state_input": "measured"})


RECIPES = {
    "student-v2": student_v2,
    "student-v2-deployable": student_v2_deployable,
    "student-v2-tiny": student_v2_tiny,
}


def recipe(name: str) -> Recipe:
    """The recipe of a name (``RECIPES``); ValueError naming the choices."""
    if name not in RECIPES:
        raise ValueError(f"no recipe {name!r}; choose from {sorted(RECIPES)}")
    return RECIPES[name]()


def check_out_dir(out: Path, name: str, teacher_sha256: str) -> None:
    """Refuse an output directory made by another recipe or from another teacher."""
    from student.distill_inputs import DistillError

    path = out / RECIPE
    if not path.is_file():
        return
    saved = json.loads(path.read_text())
    if saved.get("recipe") != name or saved.get("teacher_sha256") != teacher_sha256:
        raise DistillError(
            f"{out} holds recipe {saved.get('recipe')!r} from teacher "
            f"{str(saved.get('teacher_sha256'))[:12]}..., not {name!r} from "
            f"{teacher_sha256[:12]}...; give another --out"
        )


def run_recipe(
    name: str,
    teacher_dir: str | Path,
    out_dir: str | Path,
    max_minutes: float | None = None,
    log_fn: Callable[[str], None] = print,
) -> dict:
    """Run (or go on with) recipe ``name`` from the teacher in ``teacher_dir`` into
    ``out_dir`` (see the module). Returns ``{"finished": bool, "stage": "images" or
    "student", ...}``; not finished: ``max_minutes`` ran out, run it again."""
    import teacher as teacher_lib
    from pentapede.atomic_files import atomic_write
    from student import collect as collect_lib
    from student import policy, saved_env
    from student import train as train_lib

    start = time.monotonic()
    rec = recipe(name)
    out = Path(out_dir)
    teacher_dir = Path(teacher_dir)
    digest = collect_lib.checkpoint_hash(teacher_dir)
    check_out_dir(out, name, digest)
    overrides = saved_env.check_env_overrides(teacher_dir, rec.env)
    teacher_policy = teacher_lib.load_policy(teacher_dir)
    env = teacher_policy.make_env(**overrides)
    teacher_policy.check_env(env)
    out.mkdir(parents=True, exist_ok=True)
    record = {"recipe": name, "teacher": str(teacher_dir), "teacher_sha256": digest}
    atomic_write(out / RECIPE, json.dumps(record, indent=1).encode())

    def left() -> float | None:
        return None if max_minutes is None else max_minutes - (time.monotonic() - start) / 60

    images, student_dir = out / "images", out / "student"
    had = _shards(images)
    precision = collect_lib.precision_for(images, teacher_policy.matmul_precision)
    collector = collect_lib.Collector(env, teacher_policy.policy_fn, rec.collect, precision)
    manifest = collect_lib.collect(
        images, collector, digest, overrides, str(teacher_dir), progress_fn=log_fn,
        max_minutes=left(),
    )  # fmt: skip
    stop = {"finished": False, "stage": "images", "frames": manifest["total_frames"]}
    if not manifest["complete"]:
        return stop
    if max_minutes is not None and len(manifest["shards"]) > had:
        log_fn("recipe: the images are complete; behaviour cloning starts in the next call")
        return stop  # BC runs whole once begun: it gets a chunk of its own
    if policy.is_student_dir(student_dir):
        result = train_lib.resume_distill(student_dir, log_fn, max_minutes=left())
    else:
        result = train_lib.distill(
            images, student_dir, network_overrides=rec.network, train_cfg=rec.train,
            dagger_cfg=rec.dagger, teacher_dir=teacher_dir, log_fn=log_fn,
            max_minutes=left(),
        )  # fmt: skip
    return {**result, "stage": "student"}


def _shards(images: Path) -> int:
    """Finished shards listed in the dataset at ``images`` (0 if none yet)."""
    from student import dataset

    try:
        return len(dataset.read_manifest(images).get("shards", []))
    except dataset.DatasetError:
        return 0
