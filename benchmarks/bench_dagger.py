"""Today's host DAgger round beside the device round, in one process.

  python benchmarks/bench_dagger.py                    # GPU: 1024 envs x 50 steps, 500 train steps
  python benchmarks/bench_dagger.py --num-envs 16 --steps 10 --train-steps 20   # a CPU

Both rounds: the shipped teacher's env, the rollouts at its float32 matmul precision and
the gradient steps at the process's (as a distillation on images it collects runs them),
the student's default network at --size px, the student acting (beta = 0.5: the teacher's
action instead on half the env steps), the teacher labelling every --record-every-th
state. Each phase is called once to compile and once timed:
  host collect    ``student.dagger.host.DaggerCollector.rollout``: a jitted step per control
                  step, the frames drawn by MuJoCo's OpenGL renderer (``--workers``) and
                  stacked and copied on the host: frames/s (env steps x envs / s)
  host train      ``training.make_train_step`` on minibatches gathered on the host from
                  ``student.samples.Samples`` (``Trainer.fit``'s loop without its scoring):
                  gradient steps/s
  device collect  ``student.dagger.device.make_collect_fn``: one jitted scan, ray-cast
                  frames, labels into the device ring buffer: frames/s
  device train    ``make_train_fn``: one jitted scan (on a CPU: a jitted step per
                  gradient step, ``--train-loop``), minibatches drawn and gathered on
                  the device: gradient steps/s
  device round    collect then train dispatched back to back, one wait: s per round
The host round's samples fill the device buffer first, so both train on the same data.
Writes ``--json`` (default ``$OUT/bench_dagger.json`` if ``OUT`` is set) after each phase.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

from pentapede import cli

PROG = "bench_dagger.py"


def parse_args(argv=None) -> argparse.Namespace:
    p = cli.Parser(__doc__, prog=PROG)
    p.add_argument("--teacher", default="data/teacher", help="teacher run directory")
    p.add_argument("--num-envs", type=int, default=1024, help="envs per round (default 1024)")
    p.add_argument("--steps", type=int, default=50, help="control steps per round (default 50)")
    p.add_argument("--train-steps", type=int, default=500, help="gradient steps (default 500)")
    p.add_argument("--batch-size", type=int, default=256, help="minibatch (default 256)")
    p.add_argument("--size", type=int, default=64, help="square image size, px (default 64)")
    p.add_argument("--record-every", type=int, default=1, help="keep every k-th state")
    p.add_argument("--beta", type=float, default=0.5, help="teacher's share of the actions")
    p.add_argument("--workers", type=int, default=0, help="host render processes (0: default)")
    p.add_argument(
        "--train-loop",
        choices=("scan", "dispatch"),
        help="device train: one lax.scan, or a jitted step per gradient step "
        "(default: scan on a GPU, dispatch on a CPU; see student.dagger.device.make_train_fn)",
    )
    p.add_argument("--skip-host", action="store_true", help="time the device round only")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="output JSON (default $OUT/bench_dagger.json)")
    args = p.parse_args(argv)
    for flag in ("num_envs", "steps", "train_steps", "batch_size", "record_every"):
        value = getattr(args, flag)
        p.need(value >= 1, f"--{flag.replace('_', '-')} must be >= 1, got {value}")
    p.need(args.size >= 16, f"--size must be >= 16 px, got {args.size}")
    p.need(0 <= args.beta <= 1, f"--beta must be in [0, 1], got {args.beta}")
    p.need(args.workers >= 0, f"--workers must be >= 0, got {args.workers}")
    p.need_output(args.json, "--json")
    return args


def _twice(fn):
    """(result of the timed second call, s of the first call (compile + run), s of the second)."""
    t0 = time.perf_counter()
    fn()
    t1 = time.perf_counter()
    out = fn()
    return out, t1 - t0, time.perf_counter() - t1


def _line(name: str, rate: float, unit: str, timed: float, first: float) -> str:
    return f"{name:<23}{rate:>10,.1f} {unit} ({timed:.2f} s; first call {first:.1f} s)"


def main(argv=None) -> int:
    args = parse_args(argv)
    import jax
    import jax.numpy as jnp
    import numpy as np

    import teacher as teacher_lib
    from pentapede.camera import gl_backend
    from pentapede.camera.gl_renderer import HandCameraRenderer, default_workers
    from student import networks, samples, training
    from student.dagger import device as device_dagger
    from student.dagger import host as host_dagger
    from student.dagger import ring_buffer

    out_path = args.json or (
        os.path.join(os.environ["OUT"], "bench_dagger.json") if os.environ.get("OUT") else None
    )
    t_start = time.perf_counter()
    n, steps, every = args.num_envs, args.steps, args.record_every
    try:
        teacher = teacher_lib.load_policy(args.teacher)
    except (OSError, RuntimeError, ValueError) as err:  # a missing, corrupt or wrong checkpoint
        return cli.refuse(PROG, err, cli.FAILED)
    env = teacher.make_env()
    net = networks.NetworkConfig(image_height=args.size, image_width=args.size)
    train_cfg = training.TrainConfig(batch_size=args.batch_size, seed=args.seed)
    params = networks.init_params(net, jax.random.PRNGKey(args.seed))
    norm = {k: jnp.asarray(v) for k, v in networks.identity_normalizer().items()}
    key = jax.random.PRNGKey(args.seed + 1)
    device = jax.devices()[0]
    workers = args.workers or default_workers()
    frames = n * steps
    report = {
        "script": "benchmarks/bench_dagger.py",
        "argv": sys.argv[1:] if argv is None else list(argv),
        "machine": f"{platform.node()}, {cli.cpu_name()}",
        "jax": f"{jax.__version__} {jax.default_backend()} ({device.device_kind})",
        "gl": gl_backend.describe(),
        "num_envs": n,
        "steps": steps,
        "record_every": every,
        "train_steps": args.train_steps,
        "batch_size": args.batch_size,
        "image": [args.size, args.size, 3],
        "host_workers": workers,
        "rollout_matmul_precision": teacher.matmul_precision,
    }

    def save(line=None):
        report["wall_s"] = time.perf_counter() - t_start
        if out_path:
            with open(out_path, "w") as f:
                json.dump(report, f, indent=1)
        if line:
            print(line, flush=True)

    print(f"{report['machine']}; jax {report['jax']}; {report['gl']}")
    print(f"{n} envs x {steps} steps ({frames} frames), {args.train_steps} gradient steps of "
          f"{args.batch_size}, {args.size}x{args.size} px, record every {every}")  # fmt: skip

    # ---- today's host round: collect, then the host-gathered training steps
    precision = teacher.matmul_precision  # a distillation's, on images this teacher collects
    collector = host_dagger.DaggerCollector(env, teacher.policy_fn, net, n, precision)
    with HandCameraRenderer(env, args.size, args.size, workers=workers) as renderer:

        def host_collect():
            return collector.rollout(params, norm, renderer, steps, key, args.beta, every, 0)

        if args.skip_host:
            (arrays, _), first, timed = host_collect(), 0.0, None
        else:
            (arrays, _), first, timed = _twice(host_collect)
            report["host_collect"] = {"frames_per_s": frames / timed, "s": timed, "first_s": first}
            save(_line("host collect", frames / timed, "frames/s", timed, first))
        report["gl_renderers"] = renderer.gl_renderers
    data = samples.Samples(arrays, net.frame_stack)
    rows = np.arange(len(data))
    step = training.make_train_step(net, train_cfg)
    rng = np.random.default_rng(args.seed)
    optimizer = training.make_optimizer(train_cfg)

    def fresh():  # params and optimiser state of their own: the train steps donate them
        mine = jax.tree.map(jnp.copy, params)
        return mine, optimizer.init(mine)

    host = dict(zip(("params", "opt"), fresh(), strict=True), key=key)

    def host_train(count):
        for _ in range(count):  # Trainer.fit's loop
            batch = data.batch(rows[rng.integers(0, len(rows), args.batch_size)])
            host["key"], key_step = jax.random.split(host["key"])
            host["params"], host["opt"], metrics = step(
                host["params"], host["opt"], norm, batch, key_step
            )
        jax.block_until_ready(metrics)

    if not args.skip_host:
        t0 = time.perf_counter()
        host_train(2)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        host_train(args.train_steps)
        timed = time.perf_counter() - t0
        rate = args.train_steps / timed
        report["host_train"] = {"steps_per_s": rate, "s": timed, "first_s": first}
        save(_line("host train", rate, "steps/s", timed, first))

    # ---- the device round: the same samples in the ring buffer, then collect and train
    recorded = device_dagger.round_rows(steps, n, every)
    capacity = len(data) + 2 * recorded
    t0 = time.perf_counter()
    buffer = ring_buffer.fill(ring_buffer.make_buffer(capacity, net), data, rows)
    buffer = jax.block_until_ready(buffer)
    fill_s = time.perf_counter() - t0
    camera, _ = device_dagger.make_camera(env, net)
    collect = device_dagger.make_collect_fn(
        env, teacher.policy_fn, camera, net, n, steps, every, matmul_precision=precision
    )
    loop = args.train_loop or ("dispatch" if jax.default_backend() == "cpu" else "scan")
    train = device_dagger.make_train_fn(net, train_cfg, args.train_steps, loop)
    box = dict(zip(("params", "opt"), fresh(), strict=True), buffer=buffer)

    def device_collect():
        box["buffer"], totals, _ = collect(params, norm, box["buffer"], key, args.beta)
        return jax.block_until_ready(totals)

    _, first, timed = _twice(device_collect)
    report["device_collect"] = {
        "frames_per_s": frames / timed,
        "s": timed,
        "first_s": first,
        "buffer_frames": capacity,
        "buffer_gib": ring_buffer.buffer_bytes(capacity, net) / 2**30,
        "fill_s": fill_s,
    }
    save(_line("device collect", frames / timed, "frames/s", timed, first))

    def device_train():
        box["params"], box["opt"], metrics = train(
            box["params"], box["opt"], norm, box["buffer"], key
        )
        return jax.block_until_ready(metrics)

    metrics, first, timed = _twice(device_train)
    rate = args.train_steps / timed
    loss = float(np.mean(np.asarray(metrics["loss/total"])))
    report["device_train"] = {"steps_per_s": rate, "s": timed, "first_s": first, "loss": loss}
    report["device_train"]["loop"] = loop
    save(_line(f"device train ({loop})", rate, "steps/s", timed, first))

    t0 = time.perf_counter()
    box["buffer"], _, _ = collect(params, norm, box["buffer"], key, args.beta)
    box["params"], box["opt"], metrics = train(box["params"], box["opt"], norm, box["buffer"], key)
    jax.block_until_ready(metrics)
    round_s = time.perf_counter() - t0
    report["device_round"] = {"s": round_s}
    line = f"{'device round':<23}{round_s:.2f} s (collect + train, one wait)"
    if "host_collect" in report:
        host_s = report["host_collect"]["s"] + report["host_train"]["s"]
        report["speedup"] = {
            "collect": report["device_collect"]["frames_per_s"]
            / report["host_collect"]["frames_per_s"],
            "train": report["device_train"]["steps_per_s"] / report["host_train"]["steps_per_s"],
            "round": host_s / round_s,
        }
        line += f"; host round {host_s:.2f} s: x{host_s / round_s:.1f}"
    save(line)
    wrote = f"; wrote {out_path}" if out_path else ""
    print(f"wall {time.perf_counter() - t_start:.0f} s{wrote}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
