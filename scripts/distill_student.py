"""Distil the teacher into the vision student: behaviour cloning, then DAgger rounds.

  python scripts/distill_student.py data/images --out runs/student --bc-steps 20000
  python scripts/distill_student.py data/images --out runs/student --teacher runs/teacher \\
      --bc-steps 20000 --dagger-rounds 4 --dagger-envs 64 --dagger-steps 500 \\
      --dagger-train-steps 5000 --frame-stack 1
  python scripts/distill_student.py data/images --out runs/student2 --teacher runs/teacher \\
      --init-from runs/student --bc-steps 0 --dagger-rounds 4     # a later chunk
  python scripts/distill_student.py --resume runs/student   # go on after a stop or a kill
  python scripts/distill_student.py data/images --out runs/student3 --teacher runs/teacher \\
      --init-from runs/student --bc-steps 0 --dagger-rounds 4 --dagger-backend device
  python scripts/distill_student.py --preset student-v2 --teacher runs/teacher \\
      --out runs/student_v2 --max-minutes 8      # again and again, until it says "finished"

--preset NAME runs a whole recipe (student/recipes.py) from the teacher alone: the images
(OUT/images: the teacher driving with occlusion on, the ray camera with image
randomization, the labels from each frame's ball pixels), behaviour cloning and device
DAgger (OUT/student). student-v2 is student v2's (one H100); student-v2-tiny the same in
minutes on a CPU. With --max-minutes it stops between shards and DAgger rounds and the
same command goes on; behaviour cloning starts in a call of its own.

DATASET is a directory written by scripts/collect_images.py. DAgger needs the teacher
that labelled it (--teacher; checked against the dataset's teacher sha256) and runs
the student in the env of the dataset with the hand camera rendered every step
(--dagger-backend device: by the JAX ray camera, with the aggregate and the gradient
steps on the device; dagger.buffer_frames caps its ring buffer).
Further settings as dotted overrides, e.g. network.latent_size=128
network.conv_channels=16,32,32,32 train.aux_weight=0.5 dagger.beta=0.3.
Writes config.json + student.msgpack (after BC and after each round), metrics.jsonl and
dagger/round_NNN.npz to --out. ``--resume DIR`` goes on from DIR's last checkpoint with
its own settings (the optimiser state and keys too), as if the run had not stopped.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

from pentapede import cli

PROG = "distill_student.py"


def parse_args(argv=None) -> argparse.Namespace:
    p = cli.Parser(__doc__, prog=PROG)
    p.add_argument("dataset", nargs="?", help="image dataset directory (manifest.json + shards)")
    p.add_argument("--out", help="student directory to write")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="--out may hold a student: it moves to OUT.old (nothing is deleted) first",
    )
    p.add_argument("--resume", metavar="STUDENT_DIR", help="go on with the run saved in DIR")
    p.add_argument(
        "--preset",
        help="run a whole recipe from --teacher into --out: student-v2, student-v2-deployable, "
        "student-v2-tiny",
    )
    p.add_argument(
        "--max-minutes",
        type=float,
        help="start no DAgger round (nor, with --preset, shard) that would end later than this",
    )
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
        "a ring buffer and the gradient steps on the device (student/dagger/device.py)",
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
        help="sections: network, train, dagger (see student/configs.py)",
    )
    args = p.parse_intermixed_args(argv)
    p.need(
        args.max_minutes is None or args.max_minutes > 0,
        f"--max-minutes must be > 0, got {args.max_minutes}",
    )
    if args.preset:
        from student import recipes

        p.need(args.preset in recipes.RECIPES, f"--preset must be one of {sorted(recipes.RECIPES)}")
        given = [k for k, v in _given(args) if k not in ("preset", "teacher", "out", "max_minutes")]
        p.need(not given, f"--preset takes the recipe's settings; leave out {', '.join(given)}")
        p.need(bool(args.teacher and args.out), "--preset needs --teacher DIR and --out DIR")
    elif args.resume:
        given = [k for k, _ in _given(args) if k not in ("resume", "workers", "max_minutes")]
        p.need(not given, f"--resume takes the saved run's settings; leave out {', '.join(given)}")
    else:
        p.need(bool(args.dataset and args.out), "give DATASET and --out DIR (or --resume DIR)")
    return args


def _given(args):
    """(name, value) of the arguments given on the command line."""
    return [(k, v) for k, v in vars(args).items() if v is not None and v is not False and v != []]


def _coerce(cls, section: str, name: str, text: str):
    """``text`` as the type of field ``name`` of dataclass ``cls``."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if name not in fields:
        raise ValueError(f"{cls.__name__} has no field {name!r}; fields: {sorted(fields)}")
    default = getattr(cls(), name)
    kind = "true or false" if isinstance(default, bool) else type(default).__name__
    try:
        if isinstance(default, bool):
            if text.lower() not in ("true", "false"):
                raise ValueError(text)
            return text.lower() == "true"
        if isinstance(default, tuple):
            kind = "integers like 16,32"
            return tuple(int(x) for x in text.replace("(", "").replace(")", "").split(",") if x)
        return type(default)(text)
    except ValueError:
        raise ValueError(f"{section}.{name}={text}: must be {kind}") from None


def build_configs(args):
    """(network overrides, TrainConfig, DaggerConfig), every value checked (ValueError)."""
    from student import configs

    sections = {"network": {}, "train": {}, "dagger": {}}
    classes = {
        "network": configs.NetworkConfig,
        "train": configs.TrainConfig,
        "dagger": configs.DaggerConfig,
    }
    for item in args.overrides:
        key, sep, value = item.partition("=")
        section, dot, name = key.partition(".")
        if not sep or not dot or section not in sections:
            raise ValueError(f"override must be network|train|dagger.FIELD=VALUE, got {item!r}")
        sections[section][name] = _coerce(classes[section], section, name, value)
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
    configs.NetworkConfig(**sections["network"])  # checked now; sized by the dataset later
    train_cfg = configs.TrainConfig(**sections["train"])
    dagger_cfg = configs.DaggerConfig(**sections["dagger"])
    return sections["network"], train_cfg, dagger_cfg


def main(argv=None) -> int:
    args = parse_args(argv)
    out = args.resume or args.out
    try:
        network, train_cfg, dagger_cfg = build_configs(args)
        cli.check_output_dir(out, "--resume" if args.resume else "--out")
        check_out(args)
    except (ValueError, TypeError) as err:
        return cli.refuse(PROG, err)
    from student import dataset, policy
    from student import train as train_lib
    from teacher.checkpoint import CheckpointError, load_checkpoint

    try:  # the directories given are of the right kind (cheap: the long reads come later)
        for path in (args.init_from, args.resume):
            if path:
                policy.check_student_dir(path)
        if args.teacher:
            load_checkpoint(args.teacher)
    except CheckpointError as err:
        return cli.refuse(PROG, err, cli.FAILED)
    start = time.perf_counter()
    log_fn = lambda line: print(line, flush=True)
    if args.overwrite and (old := cli.move_aside(args.out)) is not None:
        log_fn(f"the student that was in {args.out} is now in {old}")
    try:
        if args.preset:
            from student import recipes

            result = recipes.run_recipe(
                args.preset, args.teacher, args.out, args.max_minutes, log_fn
            )
            return _recipe_line(args, result, time.perf_counter() - start)
        if args.resume:
            result = train_lib.resume_distill(
                args.resume, log_fn, workers=args.workers, max_minutes=args.max_minutes
            )
        else:
            result = train_lib.distill(
                args.dataset,
                args.out,
                network_overrides=network,
                train_cfg=train_cfg,
                dagger_cfg=dagger_cfg,
                teacher_dir=args.teacher,
                log_fn=log_fn,
                init_from=args.init_from,
                max_minutes=args.max_minutes,
            )
    except (dataset.DatasetError, train_lib.DistillError, CheckpointError) as err:
        return cli.refuse(PROG, err, cli.FAILED)
    except OSError as err:
        if not cli.disk_fault(err):
            return cli.refuse(PROG, err)
        return cli.refuse(PROG, cli.write_fault(out, err, resume_hint(out)), cli.FAILED)
    except ValueError as err:
        return cli.refuse(PROG, err)
    c = result["counters"]
    print(
        f"distill_student: {c['bc_steps']} BC steps, {c['dagger_rounds']} DAgger round(s) "
        f"({c['dagger_frames']} frames) in {time.perf_counter() - start:.0f} s; "
        f"student in {out}" + ("" if result["finished"] else f"; go on with --resume {out}")
    )
    return 0


def check_out(args) -> None:
    """Refuse an --out whose files this command would overwrite (cli.OutputError): a plain
    distillation's --out must be empty (or --overwrite); a --preset's holds its own images/
    and student/ (the same command goes on there), never a teacher run, a student or a
    dataset of its own."""
    if args.resume:
        return
    if args.preset:
        what = cli.holds(args.out)
        if what in cli.MARKERS.values():
            raise cli.OutputError(
                f"--out {args.out} already holds {what}, not a --preset folder (its images/ and "
                "student/); choose another --out"
            )
        return
    cli.refuse_occupied(
        args.out, "--out", f"go on with --resume {args.out}, or pass --overwrite", args.overwrite
    )


def _recipe_line(args, result: dict, seconds: float) -> int:
    """The last line of a --preset call: finished, or what the same command goes on with."""
    again = "run the same command again to go on"
    if result["stage"] == "images":
        state = f"{result['frames']} frames collected in {args.out}/images; {again}"
    else:
        c = result["counters"]
        state = (
            f"{c['bc_steps']} BC steps, {c['dagger_rounds']} DAgger round(s) in "
            f"{args.out}/student; " + ("finished" if result["finished"] else again)
        )
    print(f"distill_student: {args.preset}: {state} ({seconds:.0f} s)")
    return 0


def resume_hint(out: str) -> str:
    """How to go on after a write failed in ``out``: from its last intact student, if any."""
    from student import policy

    if not policy.is_student_dir(out):
        return "run the same command again (no student was saved yet)"
    return f"go on with --resume {out} (its last saved student is intact)"


if __name__ == "__main__":
    sys.exit(main())
