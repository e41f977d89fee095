"""Distil the teacher into the vision student: behaviour cloning, then DAgger rounds.

  python scripts/distill_student.py data/images --out runs/student --bc-steps 20000
  python scripts/distill_student.py data/images --out runs/student --teacher runs/teacher \\
      --bc-steps 20000 --dagger-rounds 4 --dagger-envs 64 --dagger-steps 500 \\
      --dagger-train-steps 5000 --frame-stack 1
  python scripts/distill_student.py data/images --out runs/student2 --teacher runs/teacher \\
      --init-from runs/student --bc-steps 0 --dagger-rounds 4     # a later chunk
  python scripts/distill_student.py data/images --out runs/student3 --teacher runs/teacher \\
      --init-from runs/student --bc-steps 0 --dagger-rounds 4 --dagger-backend device

DATASET is a directory written by scripts/collect_images.py. DAgger needs the teacher
that labelled it (--teacher; checked against the dataset's teacher sha256) and runs
the student in the env of the dataset with the hand camera rendered every step
(--dagger-backend device: by the JAX ray camera, with the aggregate and the gradient
steps on the device; dagger.buffer_frames caps its ring buffer).
Further settings as dotted overrides, e.g. network.latent_size=128
network.conv_channels=16,32,32,32 train.aux_weight=0.5 dagger.beta=0.3.
Writes config.json + student.msgpack (after BC and after each round), metrics.jsonl and
dagger/round_NNN.npz to --out.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("dataset", help="image dataset directory (manifest.json + shards)")
    p.add_argument("--out", required=True, help="student directory to write")
    p.add_argument("--teacher", help="teacher run directory (needed for DAgger)")
    p.add_argument(
        "--init-from",
        metavar="STUDENT_DIR",
        help="start from this student's params (same network) and aggregate its DAgger rounds "
        "again, e.g. more DAgger rounds in a later chunk with --bc-steps 0",
    )
    p.add_argument("--bc-steps", type=int, help="behaviour-cloning gradient steps")
    p.add_argument("--dagger-rounds", type=int, help="DAgger rounds after BC (0: BC only)")
    p.add_argument("--dagger-envs", type=int, help="envs the student drives per round")
    p.add_argument("--dagger-steps", type=int, help="control steps per env and round")
    p.add_argument("--dagger-train-steps", type=int, help="gradient steps after each round")
    p.add_argument(
        "--dagger-backend",
        choices=("host", "device"),
        help="host (default): OpenGL frames, samples in host memory; device: ray-cast frames, "
        "a ring buffer and the gradient steps on the device (student/device_dagger.py)",
    )
    p.add_argument("--frame-stack", type=int, help="frames stacked along channels")
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float, help="Adam learning rate")
    p.add_argument("--no-augment", action="store_true", help="no image augmentation")
    p.add_argument("--seed", type=int)
    p.add_argument(
        "--workers",
        type=int,
        help="render processes for DAgger (0: 1 on a GPU host, all cores on a CPU)",
    )
    p.add_argument(
        "overrides",
        nargs="*",
        metavar="SECTION.FIELD=VALUE",
        help="sections: network, train, dagger (see student/networks.py, student/train.py)",
    )
    return p.parse_intermixed_args(argv)


def _coerce(cls, name: str, text: str):
    """``text`` as the type of field ``name`` of dataclass ``cls``."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if name not in fields:
        raise ValueError(f"{cls.__name__} has no field {name!r}; fields: {sorted(fields)}")
    default = getattr(cls(), name)
    if isinstance(default, bool):
        if text.lower() not in ("true", "false"):
            raise ValueError(f"{name} takes true or false, got {text!r}")
        return text.lower() == "true"
    if isinstance(default, tuple):
        return tuple(int(x) for x in text.replace("(", "").replace(")", "").split(",") if x)
    return type(default)(text)


def build_configs(args):
    from student import networks
    from student import train as train_lib

    sections = {"network": {}, "train": {}, "dagger": {}}
    classes = {
        "network": networks.NetworkConfig,
        "train": train_lib.TrainConfig,
        "dagger": train_lib.DaggerConfig,
    }
    for item in args.overrides:
        key, sep, value = item.partition("=")
        section, dot, name = key.partition(".")
        if not sep or not dot or section not in sections:
            raise ValueError(f"override must be network|train|dagger.FIELD=VALUE, got {item!r}")
        sections[section][name] = _coerce(classes[section], name, value)
    flags = {
        ("train", "bc_steps"): args.bc_steps,
        ("train", "batch_size"): args.batch_size,
        ("train", "learning_rate"): args.lr,
        ("train", "seed"): args.seed,
        ("train", "augment"): False if args.no_augment else None,
        ("dagger", "rounds"): args.dagger_rounds,
        ("dagger", "num_envs"): args.dagger_envs,
        ("dagger", "steps_per_round"): args.dagger_steps,
        ("dagger", "train_steps"): args.dagger_train_steps,
        ("dagger", "workers"): args.workers,
        ("dagger", "backend"): args.dagger_backend,
        ("network", "frame_stack"): args.frame_stack,
    }
    for (section, name), value in flags.items():
        if value is not None:
            sections[section][name] = value
    train_cfg = train_lib.TrainConfig(**sections["train"])
    dagger_cfg = train_lib.DaggerConfig(**sections["dagger"])
    return sections["network"], train_cfg, dagger_cfg


def main(argv=None) -> int:
    args = parse_args(argv)
    from student import dataset
    from student import train as train_lib
    from teacher.checkpoint import CheckpointError

    try:
        network, train_cfg, dagger_cfg = build_configs(args)
    except (ValueError, TypeError) as err:
        print(f"distill_student: {_one_line(err)}", file=sys.stderr)
        return 2
    start = time.perf_counter()
    try:
        result = train_lib.distill(
            args.dataset,
            args.out,
            network_overrides=network,
            train_cfg=train_cfg,
            dagger_cfg=dagger_cfg,
            teacher_dir=args.teacher,
            log_fn=lambda line: print(line, flush=True),
            init_from=args.init_from,
        )
    except (dataset.DatasetError, train_lib.DistillError, CheckpointError) as err:
        print(f"distill_student: {_one_line(err)}", file=sys.stderr)
        return 1
    except (FileNotFoundError, ValueError) as err:
        print(f"distill_student: {_one_line(err)}", file=sys.stderr)
        return 2
    c = result["counters"]
    print(
        f"distill_student: {c['bc_steps']} BC steps, {c['dagger_rounds']} DAgger round(s) "
        f"({c['dagger_frames']} frames) in {time.perf_counter() - start:.0f} s; "
        f"student in {args.out}"
    )
    return 0


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split())


if __name__ == "__main__":
    sys.exit(main())
