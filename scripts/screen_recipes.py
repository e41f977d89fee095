"""Screen teacher recipe variants: train them together, evaluate on a selection seed, rank.

  python scripts/screen_recipes.py experiments/teacher_v3_screen.toml --out runs/screen \
      --max-minutes 9        # again, until it prints the ranking
  python scripts/screen_recipes.py experiments/teacher_v3_screen.toml --status --out runs/screen

The screen file (experiments/screening.py) names a preset, the variants (dotted overrides that
differ only in reward scales and the initial action std, so they train as one vmapped
population), the budget, the selection seed and the ranking rule. Each call trains on from
the variants' checkpoints within --max-minutes; once all have their budget, each is evaluated
on the selection seed (OUT/<variant>/eval_<seed>.json) and ranked (OUT/ranking.json, .md),
with the command that trains the winner on to its full budget.
"""

from __future__ import annotations

import sys
from pathlib import Path

from pentapede import cli

PROG = "screen_recipes.py"


def parse_args(argv=None):
    p = cli.Parser(__doc__, prog=PROG)
    p.add_argument("screen", type=Path, help="a screen file (experiments/*_screen.toml)")
    p.add_argument("--out", type=Path, required=True, help="the screen's folder")
    p.add_argument("--max-minutes", type=float, help="stop training (with checkpoints) before M")
    p.add_argument("--status", action="store_true", help="print how far each variant got, exit")
    args = p.parse_args(argv)
    p.need(
        args.max_minutes is None or args.max_minutes > 0,
        f"--max-minutes must be > 0, got {args.max_minutes}",
    )
    if not args.status:
        p.need_output(args.out, "--out", directory=True)
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    from experiments import screening
    from teacher import checkpoint, trainer

    try:
        screen = screening.load_screen(args.screen)
        states = screening.trained(screen, args.out)
    except screening.ScreenError as e:
        return cli.refuse(PROG, e)
    except checkpoint.CheckpointError as e:
        return cli.refuse(PROG, e, cli.FAILED)
    if args.status:
        for v, s in zip(screen.variants, states, strict=True):
            done = 0 if s is None else s["env_steps"]
            print(f"{v.name}: {done:,} of {screen.total_steps:,} env steps")
        return 0
    try:
        rows = screening.run(screen, args.out, args.max_minutes)
    except screening.ScreenError as e:
        return cli.refuse(PROG, e)
    except (checkpoint.CheckpointError, trainer.TrainingDiverged) as e:
        return cli.refuse(PROG, e, cli.FAILED)
    except OSError as e:
        if not cli.disk_fault(e):
            raise
        return cli.refuse(PROG, cli.write_fault(args.out, e, "run the same command again"), 1)
    if rows is None:
        print(f"stopped early: run the same command again to go on ({args.out})")
        return 0
    print((args.out / "ranking.md").read_text())
    print("finished")
    return 0


if __name__ == "__main__":
    sys.exit(main())
