"""Several robustness sweeps in one table: falls and in view per cell, a column per line.

  python scripts/compare_sweeps.py docs/robustness/shipped_teacher.json \\
      docs/robustness/teacher_v2.json docs/robustness/teacher_roa.json \\
      --name "data/teacher=old teacher" --out runs/compare.md

scripts/robustness.py refuses policies whose returns count different rewards in one sweep;
this puts such sweeps side by side on what they share (falls, in view, tree contacts; no
returns), with the worst and the mean over the cells inside teacher-roa's ranges. The
sweeps must hold the same episodes, seed and cells, each finished. Prints the table, and
writes it to --out too.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from pentapede import cli

PROG = "compare_sweeps.py"


def parse_args(argv=None):
    p = cli.Parser(__doc__, prog=PROG)
    p.add_argument("sweeps", nargs="+", metavar="SWEEP.json", help="robustness.py's OUT.json")
    p.add_argument(
        "--name", nargs="*", default=[], metavar="LABEL=NAME", help="a line's column heading"
    )
    p.add_argument("--out", help="also write the table here (markdown)")
    args = p.parse_args(argv)
    for item in args.name:
        p.need("=" in item, f"--name takes LABEL=NAME, got {item!r}")
    p.need(args.out is None or args.out.endswith(".md"), f"--out takes a FILE.md, got {args.out}")
    p.need_output(args.out, "--out")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    from pentapede import robustness

    names = dict(item.split("=", 1) for item in args.name)
    try:
        sweeps = [read_sweep(path) for path in args.sweeps]
        table = robustness.comparison(sweeps, names)
    except (OSError, ValueError) as e:
        return cli.refuse(PROG, e)
    print(table, end="")
    if args.out:
        Path(args.out).write_text(table)
    return 0


def read_sweep(path: str) -> dict:
    """robustness.py's OUT.json, or ValueError naming the file that is not one."""
    try:
        sweep = json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not JSON ({e}): give robustness.py's OUT.json") from None
    missing = [k for k in ("episodes", "seed", "cells", "policies") if k not in sweep]
    if missing:
        raise ValueError(f"{path} is not a robustness sweep (no {', '.join(missing)})")
    return sweep


if __name__ == "__main__":
    sys.exit(main())
