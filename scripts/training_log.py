"""What a teacher run's training log says: its rate per chunk, and an ROA run's phi against z.

  python scripts/training_log.py data/teacher-roa \\
      --ranges 1-10 250-275 440-459 600-620 900-920 1200-1220 1517-1526

Reads DIR/metrics.jsonl (or the metrics.jsonl.gz shipped in data/). Prints, for each chunk
of the run (a call of train_teacher.py: where the trainer's clock time_s restarts, as at a
--resume), its iterations, the 5th, 50th and 95th percentile of train/env_steps_per_s over
its iterations after the first (that one compiles), and its last time_s. For an ROA run it
prints a table over each --ranges A-B (iterations, both ends included): lambda, phi's error
mean |z - z_hat|, z's spread mean |z - mean z| and their ratio (teacher.report.latent_fit).
The log's rate is the trainer's own, not a benchmark run side by side.
"""

from __future__ import annotations

import gzip
import json
import sys
from pathlib import Path

from pentapede import cli

PROG = "training_log.py"


def parse_range(text: str) -> tuple[int, int]:
    first, sep, last = text.partition("-")
    if not (sep and first.isdigit() and last.isdigit() and 1 <= int(first) <= int(last)):
        raise ValueError(f"--ranges takes FIRST-LAST iterations (1 <= FIRST <= LAST), got {text!r}")
    return int(first), int(last)


def parse_args(argv=None):
    p = cli.Parser(__doc__, prog=PROG)
    p.add_argument("run", metavar="DIR", help="a teacher run directory")
    p.add_argument("--ranges", nargs="*", default=[], metavar="A-B", help="iteration ranges")
    args = p.parse_args(argv)
    try:
        args.ranges = [parse_range(r) for r in args.ranges]
    except ValueError as e:
        p.error(str(e))
    return args


def read_log(run: Path) -> list[dict]:
    """The run's records from metrics.jsonl or metrics.jsonl.gz (ValueError if neither)."""
    for name, opener in (("metrics.jsonl", open), ("metrics.jsonl.gz", gzip.open)):
        if (run / name).is_file():
            with opener(run / name, "rt") as f:
                records = [json.loads(line) for line in f if line.strip()]
            if not records:
                raise ValueError(f"{run / name} holds no records")
            return records
    raise ValueError(f"{run} holds no metrics.jsonl(.gz): not a teacher run")


def main(argv=None) -> int:
    args = parse_args(argv)
    import numpy as np

    from experiments import curves
    from teacher import report

    try:
        records = read_log(Path(args.run))
        by_iteration = {int(r["iteration"]): r for r in records}
        missing = [
            r for r in args.ranges if not all(i in by_iteration for i in range(r[0], r[1] + 1))
        ]
        if missing:
            raise ValueError(f"--ranges {missing[0][0]}-{missing[0][1]}: iterations not in the log")
        roa = all("loss/latent_error" in r for r in records)
        if args.ranges and not roa:
            raise ValueError(f"--ranges: {args.run} is not an ROA run (no loss/latent_error)")
    except (OSError, ValueError, KeyError) as e:
        return cli.refuse(PROG, e if not isinstance(e, KeyError) else f"a record has no {e}")
    for n, (lo, hi, _) in enumerate(curves.stretches(records, ()), start=1):
        chunk = records[lo:hi]
        rates = np.array([r["train/env_steps_per_s"] for r in chunk[1:]])
        rate = ""
        if len(rates):
            p5, p50, p95 = np.percentile(rates, [5, 50, 95])
            rate = f", env steps/s p5 {p5:,.0f} median {p50:,.0f} p95 {p95:,.0f}"
        first, last = chunk[0], chunk[-1]
        print(f"chunk {n}: iterations {first['iteration']}-{last['iteration']} "
              f"({last['env_steps']:,} env steps){rate}, time_s {last['time_s']:.0f}")  # fmt: skip
    if args.ranges:
        print("\n| iterations (env steps) | lambda | phi's error | z's spread | error / spread |")
        print("|---|---|---|---|---|")
        for first, last in args.ranges:
            fit = report.latent_fit([by_iteration[i] for i in range(first, last + 1)])
            steps = by_iteration[last]["env_steps"] / 1e6
            print(f"| {first}-{last} ({steps:.0f} M) | {fit['lambda']:.3f} | {fit['error']:.3f} | "
                  f"{fit['spread']:.3f} | {fit['ratio']:.2f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
