"""The report's comparisons as one table over seeds: train, evaluate, tabulate.

python scripts/run_experiments.py --status          what is done, what is left
python scripts/run_experiments.py --max-minutes 8 --pack "$OUT"
                                                   a share of the work (one GPU call), its
                                                   state packed into $OUT
python scripts/run_experiments.py --unpack DIR/experiments.tgz.*
                                                   back here: restore runs/experiments,
                                                   data/experiments and the docs
python scripts/run_experiments.py --report          rewrite the docs from data/experiments
python scripts/run_experiments.py --root /tmp/try --steps 2048 --seeds 0,1 --episodes 2 \\
    --override train.num_envs=32 train.horizon=16 ppo.minibatch_size=256 \\
    --only open-eih open-fixed                     a tiny try (CPU), outside the repo

It reads the cells file (experiments/cells.toml), trains the runs that are missing in
populations of up to --population seeds of a cell (one process, vmapped), goes on from the
checkpoints where an earlier call stopped, evaluates each finished run's final policy on
the table's held-out episodes, ships it to data/experiments/<cell>/<seed>/ and writes
docs/EXPERIMENTS.md, docs/experiments.json and docs/experiments.png.
"""

import dataclasses
import os
import sys
from pathlib import Path

from pentapede import cli

REPO = Path(__file__).resolve().parents[1]
PROG = "run_experiments.py"


def parse(argv):
    ap = cli.Parser(__doc__, prog=PROG)
    what = ap.add_mutually_exclusive_group()
    what.add_argument("--status", action="store_true", help="print what is done and exit")
    what.add_argument("--report", action="store_true", help="only rewrite the docs")
    what.add_argument("--unpack", nargs="+", type=Path, metavar="PART", help="restore a pack")
    ap.add_argument("--cells", type=Path, default=REPO / "experiments" / "cells.toml")
    ap.add_argument(
        "--root",
        type=Path,
        default=REPO,
        help="holds runs/experiments, data/experiments and docs (default: the repo)",
    )
    ap.add_argument(
        "--population",
        type=int,
        default=3,
        metavar="K",
        help="seeds of a cell trained together in one process (default 3)",
    )
    ap.add_argument("--max-minutes", type=float, help="stop (with checkpoints) before M minutes")
    ap.add_argument("--max-iterations", type=int, help="cap each population call (tests)")
    ap.add_argument("--only", nargs="+", metavar="CELL", help="these cells only")
    ap.add_argument(
        "--pack",
        type=Path,
        metavar="DIR",
        help="after each cell and at the end, pack the state into DIR",
    )
    ap.add_argument(
        "--pack-mb",
        type=float,
        default=55.0,
        help="pack size above which env states are left out (their runs then restart their "
        "envs on resume); default 55, so that a pack and the repo fit a device call's 64 MiB",
    )
    ap.add_argument("--steps", type=int, help="override the table's budget (needs --root)")
    ap.add_argument("--seeds", help="override the table's seeds, e.g. 0,1 (needs --root)")
    ap.add_argument(
        "--episodes", type=int, help="override the evaluation's episodes (needs --root)"
    )
    ap.add_argument(
        "--override",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="dotted config overrides for every cell, after the table's (needs --root)",
    )
    ap.add_argument(
        "--jax-cache",
        type=Path,
        help="JAX's persistent compilation cache (default "
        "$JAX_COMPILATION_CACHE_DIR or /tmp/pentapede-jax-cache)",
    )
    args = ap.parse_args(argv)
    tiny = [args.steps, args.seeds, args.episodes, args.override or None]
    if any(x is not None for x in tiny) and args.root.resolve() == REPO:
        ap.error("--steps, --seeds, --episodes, --override make another table: give it a --root")
    ap.need(args.population >= 1, f"--population must be >= 1, got {args.population}")
    for flag in ("max_minutes", "pack_mb"):
        value, name = getattr(args, flag), "--" + flag.replace("_", "-")
        ap.need(value is None or value > 0, f"{name} must be > 0, got {value}")
    for flag in ("max_iterations", "steps", "episodes"):
        value, name = getattr(args, flag), "--" + flag.replace("_", "-")
        ap.need(value is None or value >= 1, f"{name} must be >= 1, got {value}")
    ap.need_output(args.pack, "--pack", directory=True)
    seeds = None
    if args.seeds is not None:
        try:
            seeds = [int(s) for s in args.seeds.split(",")]
        except ValueError:
            ap.error(f"--seeds must be comma-separated integers, e.g. 0,1; got {args.seeds!r}")
    from experiments import cells, packing

    try:
        if args.unpack:
            args.unpack = packing.check_pack_parts(args.unpack)
        table = cells.load_table(args.cells, args.steps, seeds, args.episodes, args.override)
    except cells.ExperimentError as e:
        ap.error(str(e))
    names = [c.name for c in table.cells]
    for name in args.only or ():
        ap.need(name in names, f"--only {name}: {args.cells} has no such cell; its cells: {names}")
    if args.cells.resolve().is_relative_to(REPO):  # docs name it as the repo does
        table = dataclasses.replace(table, source=str(args.cells.resolve().relative_to(REPO)))
    args.table = table
    return args


def main(argv=None) -> int:
    args = parse(argv)
    from experiments import cells, packing, report, run_states, runner

    table, layout = args.table, run_states.Layout.under(args.root)
    try:
        if args.unpack:
            packing.unpack(args.unpack, layout)
            print(run_states.status_text(table, layout))
            return 0
        if args.status:
            print(run_states.status_text(table, layout))
            return 0
        if not args.report:
            import jax

            cache = args.jax_cache or os.environ.get(
                "JAX_COMPILATION_CACHE_DIR", "/tmp/pentapede-jax-cache"
            )
            jax.config.update("jax_compilation_cache_dir", str(cache))
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

            def pack():
                report.write_report(table, layout)
                packing.pack(table, layout, args.pack, args.pack_mb)

            runner.run_table(
                table,
                layout,
                population_size=args.population,
                max_minutes=args.max_minutes,
                max_iterations=args.max_iterations,
                only=args.only,
                after_each=pack if args.pack else None,
            )
        for path in report.write_report(table, layout):
            print(f"wrote {path}")
        if args.pack and not args.report:
            packing.pack(table, layout, args.pack, args.pack_mb)
        print(run_states.status_text(table, layout))
    except cells.ExperimentError as e:
        return cli.refuse(PROG, e, cli.FAILED)
    return 0


if __name__ == "__main__":
    sys.exit(main())
