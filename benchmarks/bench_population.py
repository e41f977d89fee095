"""Aggregate training throughput of K runs x N envs in one process (teacher/population.py).

python benchmarks/bench_population.py --max-seconds 200     # one GPU call (< 4 min): JSON to $OUT
python benchmarks/bench_population.py --envs 2048 --k 1,2,4 # another N
python benchmarks/bench_population.py --preset smoke --envs 16 --k 1,2 --iterations 2 \\
    train.horizon=4 ppo.minibatch_size=16 ppo.num_epochs=2 network.actor_hidden=16,16 \\
    network.critic_hidden=16,16 --json /tmp/bench.json    # a CPU check

For each N (envs per run, --envs) and K (runs, --k) it trains K seeds of one config
together for 1 + --iterations iterations, the first of which compiles, and reports the
median of the others: the iteration time, the aggregate env steps/s (K x N x horizon per
iteration) and the speed-up over K = 1 at the same N. The config is a cell of the cells
file (--cell, default occl-eih: trees, occlusion, teacher v2's terms) or --preset with
overrides, on its moving-ball phase (phase 1 off), with as many minibatches per epoch as
at its own N. A row is skipped when the time left (--max-seconds) looks too short for it.
The JSON (--json, default $OUT/bench_population.json when OUT is set) is rewritten after
every row, so a stopped call still returns the rows done.
"""

import json
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

from experiments import cells
from pentapede import cli, provenance
from teacher import config, population, presets
from teacher.overrides import apply_overrides

PROG = "bench_population.py"

REPO = Path(__file__).resolve().parents[1]


def base_config(args) -> config.Config:
    if args.preset:
        return presets.make_config(args.preset, args.overrides)
    table = cells.load_table(args.cells)
    cfg = cells.cell_config(table, table.cell(args.cell), 0)
    return apply_overrides(cfg, args.overrides)


def row_config(base: config.Config, num_envs: int, iterations: int) -> config.Config:
    """`base` at `num_envs` envs with its number of minibatches, one phase, no evaluation."""
    t = base.train
    minibatches = t.num_envs * t.horizon // base.ppo.minibatch_size
    batch = num_envs * t.horizon
    if minibatches < 1 or batch % minibatches:
        raise config.ConfigError(
            f"{num_envs} envs x {t.horizon} steps do not split into {minibatches} minibatches"
        )
    return apply_overrides(
        base,
        [
            f"train.num_envs={num_envs}",
            f"ppo.minibatch_size={batch // minibatches}",
            f"train.total_steps={(iterations + 1) * batch}",
            "train.phase1_steps=0",
            "train.eval_every=0",
        ],
    )


def peak_gib() -> float | None:
    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2**30


def measure(cfg: config.Config, k: int, iterations: int) -> dict:
    cfgs = [apply_overrides(cfg, [f"train.seed={s}"]) for s in range(k)]
    results = population.train_population(cfgs, None, max_iterations=iterations + 1, log_fn=None)
    times = [r["train/iteration_s"] for r in results[0].history]
    step_s = float(np.median(times[1:]))
    batch = cfg.train.num_envs * cfg.train.horizon
    return {
        "k": k,
        "envs_per_run": cfg.train.num_envs,
        "envs_total": k * cfg.train.num_envs,
        "first_iteration_s": round(times[0], 3),
        "iteration_s": round(step_s, 4),
        "env_steps_per_s": round(k * batch / step_s, 1),
        "peak_gib_so_far": peak_gib(),
    }


def main(argv=None) -> int:
    ap = cli.Parser(__doc__, prog=PROG)
    ap.add_argument("overrides", nargs="*", help="dotted config overrides")
    ap.add_argument("--cells", type=Path, default=REPO / "experiments" / "cells.toml")
    ap.add_argument("--cell", default="occl-eih", help="the cell whose config is measured")
    ap.add_argument("--preset", choices=sorted(presets.PRESETS), help="a preset instead of a cell")
    ap.add_argument("--envs", default="8192,2048", help="envs per run, N (comma-separated)")
    ap.add_argument("--k", default="1,2,4", help="runs per process, K (comma-separated)")
    ap.add_argument("--iterations", type=int, default=3, help="timed iterations per row")
    ap.add_argument("--max-seconds", type=float, help="skip rows that would end after this")
    ap.add_argument("--json", type=Path, help="default: $OUT/bench_population.json if OUT is set")
    args = ap.parse_args(argv)
    ap.need(args.iterations >= 1, f"--iterations must be >= 1, got {args.iterations}")
    try:
        grid = [(int(n), int(k)) for n in args.envs.split(",") for k in args.k.split(",")]
    except ValueError:
        ap.error(f"--envs and --k must be comma-separated integers, got {args.envs!r}, {args.k!r}")
    ap.need(all(n >= 1 and k >= 1 for n, k in grid), f"--envs and --k must be >= 1, got {grid}")
    ap.need(
        args.max_seconds is None or args.max_seconds > 0,
        f"--max-seconds must be > 0, got {args.max_seconds}",
    )
    ap.need_output(args.json, "--json")
    out = args.json or (
        Path(os.environ["OUT"]) / "bench_population.json" if os.environ.get("OUT") else None
    )
    t_start = time.monotonic()
    try:
        base = base_config(args)
        cfgs = {n: row_config(base, n, args.iterations) for n, _ in grid}
    except (config.ConfigError, cells.ExperimentError, ValueError) as e:
        return cli.refuse(PROG, e)
    doc = {
        "jax": jax.__version__,
        **provenance.device(base.train.matmul_precision),  # what its training ran under
        "config": args.preset or f"{args.cells.name}:{args.cell}",
        "overrides": args.overrides,
        "horizon": base.train.horizon,
        "iterations": args.iterations,
        "rows": [],
        "skipped": [],
    }
    print(f"jax {jax.__version__} {doc['backend']}: {doc['devices']} x {doc['device']}")
    print(
        f"config {doc['config']}; horizon {base.train.horizon}; {args.iterations} timed iterations"
    )
    print(
        "| envs per run N | runs K | envs | first iteration s | iteration s | env steps/s | "
        "x over K=1 | peak GiB so far |"
    )
    print("|---|---|---|---|---|---|---|---|")
    single: dict[int, float] = {}
    for n, k in grid:
        if args.max_seconds is not None and doc["rows"]:
            last = doc["rows"][-1]
            guess = max(r["first_iteration_s"] for r in doc["rows"]) + (args.iterations + 1) * (
                last["iteration_s"] * (k * n) / last["envs_total"]
            )
            if time.monotonic() - t_start + guess > args.max_seconds:
                doc["skipped"].append({"envs_per_run": n, "k": k, "estimated_s": round(guess, 1)})
                print(
                    f"skipped N={n} K={k}: about {guess:.0f} s, not enough time left",
                    file=sys.stderr,
                )
                continue
        print(f"N={n} K={k}: compiling, then {args.iterations} iterations ...", file=sys.stderr)
        row = measure(cfgs[n], k, args.iterations)
        if k == 1:
            single[n] = row["env_steps_per_s"]
        base = single.get(n)  # None until K = 1 at this N is measured
        row["speedup_over_k1"] = None if base is None else round(row["env_steps_per_s"] / base, 3)
        doc["rows"].append(row)
        peak = "-" if row["peak_gib_so_far"] is None else f"{row['peak_gib_so_far']:.1f}"
        print(
            f"| {n} | {k} | {row['envs_total']} | {row['first_iteration_s']:.1f} | "
            f"{row['iteration_s']:.3f} | {row['env_steps_per_s']:,.0f} | "
            f"{'-' if base is None else format(row['speedup_over_k1'], '.2f')} | {peak} |",
            flush=True,
        )
        if out is not None:
            out.parent.mkdir(parents=True, exist_ok=True)
            doc["wall_s"] = round(time.monotonic() - t_start, 1)
            out.write_text(json.dumps(doc, indent=1))
    if out is not None:
        doc["wall_s"] = round(time.monotonic() - t_start, 1)
        out.write_text(json.dumps(doc, indent=1))
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
