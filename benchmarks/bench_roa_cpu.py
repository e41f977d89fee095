"""ROA's tiny CPU run (the smoke-roa preset) with overrides: phi's error against z's spread.

  python benchmarks/bench_roa_cpu.py                          # teacher-roa's schedule
  python benchmarks/bench_roa_cpu.py roa.regularizer_weight=0 # lambda 0 throughout

Trains the tiny run (80 iterations of 16 envs x 8 steps, an 8-step history) into a temporary
folder and prints phi's error mean |z - z_hat| and z's spread mean |z - mean z| over
iterations 20-23 (before lambda's pull) and the last 10, with their ratio (phi beats
predicting z's mean below 1). Figures in docs/BENCHMARKS.md, "ROA on the CPU".
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

from pentapede import cli

PROG = "bench_roa_cpu.py"


def main(argv=None) -> int:
    p = cli.Parser(__doc__, prog=PROG)
    p.add_argument("overrides", nargs="*", metavar="SECTION.FIELD=VALUE")
    args = p.parse_args(argv)
    from teacher import config as config_lib
    from teacher import presets, report, trainer

    try:
        cfg = presets.make_config("smoke-roa", ["train.eval_every=0", *args.overrides])
    except config_lib.ConfigError as e:
        return cli.refuse(PROG, e)
    iterations = config_lib.iterations(cfg)
    with tempfile.TemporaryDirectory() as out:
        print(f"{PROG}: {iterations} iterations of the tiny ROA run {args.overrides}", flush=True)
        trainer.train(cfg, out, log_fn=None)
        rows = [json.loads(x) for x in (Path(out) / "metrics.jsonl").read_text().splitlines()]
    for name, part in (("iterations 20-23", rows[20:24]), ("last 10", rows[-10:])):
        fit = report.latent_fit(part)
        print(f"  {name:16s} error {fit['error']:.3f}  spread {fit['spread']:.3f}  "
              f"ratio {fit['ratio']:.2f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
