"""Train the PPO teacher.

python scripts/train_teacher.py --preset smoke --out runs/smoke
python scripts/train_teacher.py --preset fast --out runs/fast env.obstacles=false
python scripts/train_teacher.py --resume runs/fast --max-minutes 9     # one <10 min chunk
python scripts/train_teacher.py --preset fast --init-from runs/stationary --out runs/moving
python scripts/train_teacher.py --preset fast --out runs/fast \
    --coordinator host0:1234 --num-processes 2 --process-id I   # on each host I (MULTI_GPU.md)
"""

import argparse
import os
import sys
from pathlib import Path

from pentapede import cli
from teacher import config, presets
from teacher.overrides import apply_overrides

PROG = "train_teacher.py"


def main(argv: list[str] | None = None) -> int:
    ap = cli.Parser(__doc__, prog=PROG)
    ap.add_argument("overrides", nargs="*", help="dotted overrides, e.g. ppo.learning_rate=1e-3")
    ap.add_argument("--preset", choices=sorted(presets.PRESETS), default="smoke")
    ap.add_argument("--out", type=Path, help="run directory (checkpoint, config, metrics, curves)")
    ap.add_argument("--resume", type=Path, metavar="DIR", help="continue the run in DIR exactly")
    ap.add_argument("--init-from", type=Path, metavar="DIR", help="start from DIR's params")
    ap.add_argument("--max-minutes", type=float, help="stop with a checkpoint before M minutes")
    ap.add_argument("--max-iterations", type=int, help="stop with a checkpoint after N iterations")
    ap.add_argument("--print-config", action="store_true", help="print the resolved config, exit")
    ap.add_argument(
        "--overwrite",
        action="store_true",
        help="--out may hold a run: it moves to OUT.old (nothing is deleted) and a new one starts",
    )
    add_distributed_flags(ap)
    args = ap.parse_args(argv)
    ap.need(not (args.resume and args.init_from), "--resume and --init-from exclude each other")
    ap.need(
        not (args.resume and args.out) or args.out.resolve() == args.resume.resolve(),
        "--resume writes into its own DIR; leave --out out",
    )
    ap.need(
        args.max_minutes is None or args.max_minutes > 0,
        f"--max-minutes must be > 0, got {args.max_minutes}",
    )
    ap.need(
        args.max_iterations is None or args.max_iterations >= 1,
        f"--max-iterations must be >= 1, got {args.max_iterations}",
    )
    ap.need(
        bool(args.resume or args.out or args.print_config), "--out DIR is needed (or --resume DIR)"
    )
    try:
        cfg, out = resolve(args)
    except (config.ConfigError, cli.OutputError) as e:
        return cli.refuse(PROG, e)
    except cli.InputFault as e:
        return cli.refuse(PROG, e, cli.FAILED)
    if args.print_config:
        print(config.to_json(cfg))
        return 0
    # JAX, MJX and the trainer load only now, so that the refusals above answer at once
    import jax

    from teacher import checkpoint, distributed, trainer

    try:
        distributed.initialize(
            args.coordinator, args.num_processes, args.process_id, args.auto_distributed
        )
    except ValueError as e:
        ap.error(str(e))
    main_process = distributed.is_main()  # the only one that prints progress
    if main_process and args.overwrite and (old := cli.move_aside(out)) is not None:
        print(f"the run that was in {out} is now in {old}")
    if main_process:
        print(f"run directory {out}; preset {cfg.preset}; {config.iterations(cfg)} iterations")
    try:
        result = trainer.train(
            cfg,
            out,
            resume=bool(args.resume),
            init_from=args.init_from,
            max_minutes=args.max_minutes,
            max_iterations=args.max_iterations,
            log_fn=print if main_process else None,
        )
    except config.ConfigError as e:  # what needs the env or the devices (obs keys, sizes)
        return cli.refuse(PROG, e)
    except (checkpoint.CheckpointError, trainer.TrainingDiverged) as e:
        return cli.refuse(PROG, e, cli.FAILED)
    except OSError as e:
        if not cli.disk_fault(e):
            raise
        return cli.refuse(PROG, cli.write_fault(out, e, resume_hint(out)), cli.FAILED)
    c = result.counters
    state = "stopped early (resume with --resume)" if result.stopped_early else "finished"
    if main_process:
        print(
            f"{state} at iteration {c['iteration']}, {c['env_steps']:,} env steps; "
            f"checkpoint in {out}"
        )
    if jax.process_count() > 1:
        params = distributed.digest(result.training_state.params)
        print(f"process {jax.process_index()}/{jax.process_count()}: params digest {params}")
    return 0


def resolve(args) -> tuple[config.Config, Path | None]:
    """The run's whole config and directory, checked before anything is written or compiled:
    every section's values (the env's through its EnvConfig), the checkpoints read
    (--resume, --init-from) and a writable --out."""
    if args.resume or args.init_from:
        from teacher import checkpoint  # reads the checkpoints: JAX and flax load here

        try:
            cfg, out = _from_checkpoints(args, checkpoint)
        except checkpoint.CheckpointError as e:
            raise cli.InputFault(e) from e
    else:
        cfg, out = presets.make_config(args.preset, args.overrides), args.out
    if out is not None and not args.print_config:
        cli.check_output_dir(out, "--resume" if args.resume else "--out")
        if not args.resume:
            cli.refuse_occupied(
                out, "--out", f"go on with --resume {out}, or pass --overwrite", args.overwrite
            )
    return cfg, out


def _from_checkpoints(args, checkpoint) -> tuple[config.Config, Path | None]:
    """`resolve`'s config and directory where --resume or --init-from names a checkpoint."""
    if args.resume:
        saved = checkpoint.load_checkpoint(args.resume)
        cfg, out = apply_overrides(saved.config, args.overrides), args.resume
        checkpoint.check_network(saved.config, cfg, f"--resume {args.resume}")
    else:
        cfg, out = presets.make_config(args.preset, args.overrides), args.out
    if args.init_from:
        source = checkpoint.load_checkpoint(args.init_from).config
        checkpoint.check_network(source, cfg, f"--init-from {args.init_from}")
    return cfg, out


def add_distributed_flags(parser: argparse.ArgumentParser) -> None:
    """--coordinator, --num-processes, --process-id (defaults from JAX_* env vars), --auto."""
    env = os.environ.get
    group = parser.add_argument_group("several processes (jax.distributed; docs/MULTI_GPU.md)")
    group.add_argument(
        "--coordinator",
        default=env("JAX_COORDINATOR_ADDRESS"),
        metavar="HOST:PORT",
        help="process 0's address, the same on every process [JAX_COORDINATOR_ADDRESS]",
    )
    group.add_argument(
        "--num-processes",
        type=int,
        default=env("JAX_NUM_PROCESSES"),
        metavar="N",
        help="processes in the run [JAX_NUM_PROCESSES]",
    )
    group.add_argument(
        "--process-id",
        type=int,
        default=env("JAX_PROCESS_ID"),
        metavar="I",
        help="this process, 0 .. N-1; 0 writes the files [JAX_PROCESS_ID]",
    )
    group.add_argument(
        "--auto-distributed",
        action="store_true",
        help="let JAX read the cluster (SLURM, Open MPI, ...) for what is not given",
    )


def resume_hint(out: Path) -> str:
    """How to go on after a write failed in ``out``: from its last intact checkpoint, if any."""
    from teacher import checkpoint

    try:
        iteration = checkpoint.load_checkpoint(out).counters["iteration"]
    except checkpoint.CheckpointError:
        return "run the same command again (no checkpoint was written)"
    return f"go on with --resume {out} (its checkpoint of iteration {iteration} is intact)"


if __name__ == "__main__":
    sys.exit(main())
