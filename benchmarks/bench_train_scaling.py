"""Data-parallel scaling of the teacher's training iteration over this process's devices.

python benchmarks/bench_train_scaling.py --preset fast --envs-per-device 8192 --iterations 5
XLA_FLAGS=--xla_force_host_platform_device_count=2 python benchmarks/bench_train_scaling.py \\
    --preset smoke --envs-per-device 8 --iterations 2 train.num_envs=16 train.horizon=4 \\
    ppo.minibatch_size=16 ppo.num_epochs=2 network.actor_hidden=16,16   # a CPU check

For D = 1, 2, 4, ... devices (the first D of jax.devices()) it trains with D x
envs-per-device envs and the preset's number of minibatches per epoch, so every device
does the same work at every D; a perfect scaling keeps the iteration time constant.
Figures: the median of `--iterations` timed iterations after a first one (the compile).
Efficiency = steps/s at D / (D x steps/s at 1 device).
"""

import sys

import jax
import numpy as np

from pentapede import cli
from teacher import config, presets, trainer
from teacher.overrides import apply_overrides

PROG = "bench_train_scaling.py"


def device_counts(available: int) -> list[int]:
    """1, 2, 4, ... up to `available` (and `available` itself)."""
    counts = [1]
    while counts[-1] * 2 <= available:
        counts.append(counts[-1] * 2)
    return counts if counts[-1] == available else counts + [available]


def main(argv=None) -> int:
    ap = cli.Parser(__doc__, prog=PROG)
    ap.add_argument("overrides", nargs="*", help="dotted config overrides")
    ap.add_argument("--preset", choices=sorted(presets.PRESETS), default="fast")
    ap.add_argument("--envs-per-device", type=int, default=8192)
    ap.add_argument("--iterations", type=int, default=5, help="timed iterations per D")
    args = ap.parse_args(argv)
    ap.need(
        args.envs_per_device >= 1, f"--envs-per-device must be >= 1, got {args.envs_per_device}"
    )
    ap.need(args.iterations >= 1, f"--iterations must be >= 1, got {args.iterations}")
    try:
        base = presets.make_config(args.preset, args.overrides)
    except config.ConfigError as e:
        return cli.refuse(PROG, e)
    run(args, base)
    return 0


def run(args, base: config.Config) -> None:
    t = base.train
    num_minibatches = t.num_envs * t.horizon // base.ppo.minibatch_size
    devices = jax.devices()
    kind = devices[0].device_kind
    print(f"jax {jax.__version__} {jax.default_backend()}: {len(devices)} x {kind}")
    print(f"preset {base.preset}; {args.envs_per_device} envs x {t.horizon} steps per device")
    print("| devices | envs | iteration s | env steps/s | efficiency |")
    print("|---|---|---|---|---|")
    single = None
    for d in device_counts(len(devices)):
        num_envs = d * args.envs_per_device
        batch = num_envs * t.horizon
        cfg = apply_overrides(
            base,
            [
                f"train.num_devices={d}",
                f"train.num_envs={num_envs}",
                f"ppo.minibatch_size={batch // num_minibatches}",
                f"train.total_steps={(args.iterations + 1) * batch}",
                "train.phase1_steps=0",
                "train.eval_every=0",
            ],
        )
        print(
            f"{d} device(s): compiling, then {args.iterations} timed iterations ...",
            file=sys.stderr,
            flush=True,
        )
        result = trainer.train(cfg, None, log_fn=None)
        step_s = float(np.median([r["train/iteration_s"] for r in result.history[1:]]))
        rate = batch / step_s
        single = single or rate
        print(
            f"| {d} | {num_envs} | {step_s:.3f} | {rate:,.0f} | {rate / (d * single):.2f} |",
            flush=True,
        )


if __name__ == "__main__":
    sys.exit(main())
