"""Train the PPO teacher.

python scripts/train_teacher.py --preset smoke --out runs/smoke
python scripts/train_teacher.py --preset fast --out runs/fast env.obstacles=false
python scripts/train_teacher.py --resume runs/fast --max-minutes 9     # one <10 min chunk
python scripts/train_teacher.py --preset fast --init-from runs/stationary --out runs/moving
python scripts/train_teacher.py --preset fast --out runs/fast \
    --coordinator host0:1234 --num-processes 2 --process-id I   # on each host I (MULTI_GPU.md)
"""

import argparse
import sys
from pathlib import Path

import jax

from teacher import checkpoint, config, distributed, trainer


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("overrides", nargs="*", help="dotted overrides, e.g. ppo.learning_rate=1e-3")
    ap.add_argument("--preset", choices=sorted(config.PRESETS), default="smoke")
    ap.add_argument("--out", type=Path, help="run directory (checkpoint, config, metrics, curves)")
    ap.add_argument("--resume", type=Path, metavar="DIR", help="continue the run in DIR exactly")
    ap.add_argument("--init-from", type=Path, metavar="DIR", help="start from DIR's params")
    ap.add_argument("--max-minutes", type=float, help="stop with a checkpoint before M minutes")
    ap.add_argument("--max-iterations", type=int, help="stop with a checkpoint after N iterations")
    ap.add_argument("--print-config", action="store_true", help="print the resolved config, exit")
    distributed.add_flags(ap)
    args = ap.parse_args(argv)

    try:
        if args.resume:
            if args.init_from:
                ap.error("--resume and --init-from exclude each other")
            if args.out and args.out.resolve() != args.resume.resolve():
                ap.error("--resume writes into its own DIR; leave --out out")
            cfg = config.apply_overrides(checkpoint.read_config(args.resume), args.overrides)
            out = args.resume
        else:
            cfg = config.make_config(args.preset, args.overrides)
            out = args.out
        if args.print_config:
            print(config.to_json(cfg))
            return 0
        if out is None:
            ap.error("--out DIR is needed (or --resume DIR)")
        try:
            distributed.initialize(
                args.coordinator, args.num_processes, args.process_id, args.auto_distributed
            )
        except ValueError as e:
            ap.error(str(e))
        main_process = distributed.is_main()  # the only one that prints progress
        if main_process:
            print(f"run directory {out}; preset {cfg.preset}; {config.iterations(cfg)} iterations")
        result = trainer.train(
            cfg,
            out,
            resume=bool(args.resume),
            init_from=args.init_from,
            max_minutes=args.max_minutes,
            max_iterations=args.max_iterations,
            log_fn=print if main_process else None,
        )
    except (config.ConfigError, checkpoint.CheckpointError, trainer.TrainingDiverged) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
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


if __name__ == "__main__":
    sys.exit(main())
