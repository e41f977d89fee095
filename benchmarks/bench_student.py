"""Student inference latency per frame on one CPU core: onnxruntime and jitted JAX, batch 1.

  python benchmarks/bench_student.py                         # the default network, random init
  python benchmarks/bench_student.py --student runs/student  # a trained student
  python benchmarks/bench_student.py --frame-stack 3 --calls 5000 --json bench.json

The process is pinned to one core (--core) before JAX or onnxruntime start; onnxruntime
runs with 1 intra-op and 1 inter-op thread, XLA with its Eigen thread pool off. Each
figure is the median (and 90th percentile) of --calls timed calls after a warm-up, with
uint8 64x64 images (the student's size) and the state obs as inputs.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time

PROG = "bench_student.py"


def pin(core: int | None) -> int:
    """Pin this process to one core (the first allowed one by default); return it."""
    allowed = sorted(os.sched_getaffinity(0))
    core = allowed[0] if core is None else core
    os.sched_setaffinity(0, {core})
    flags = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = (
        f"{flags} --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1".strip()
    )
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    return core


def time_calls(fn, calls: int, warmup: int) -> dict:
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(calls):
        t = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t)
    samples.sort()
    return {
        "median_ms": 1e3 * statistics.median(samples),
        "p90_ms": 1e3 * samples[int(0.9 * (len(samples) - 1))],
        "min_ms": 1e3 * samples[0],
    }


def main(argv=None) -> int:
    from pentapede import cli

    p = cli.Parser(__doc__, prog=PROG)
    p.add_argument("--student", help="student directory (default: the default network, random)")
    p.add_argument("--frame-stack", type=int, default=1, help="without --student")
    p.add_argument("--size", type=int, default=64, help="image side, px, without --student")
    p.add_argument("--calls", type=int, default=2000)
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument("--core", type=int, help="CPU core to pin to (default: the first allowed)")
    p.add_argument("--json", help="write the figures here")
    args = p.parse_args(argv)
    p.need(args.calls >= 1, f"--calls must be >= 1, got {args.calls}")
    p.need(args.warmup >= 0, f"--warmup must be >= 0, got {args.warmup}")
    p.need(args.size >= 8, f"--size must be >= 8 px, got {args.size}")
    p.need(args.frame_stack >= 1, f"--frame-stack must be >= 1, got {args.frame_stack}")
    cores = sorted(os.sched_getaffinity(0))
    p.need(
        args.core is None or args.core in cores, f"--core must be one of {cores}, got {args.core}"
    )
    p.need_output(args.json, "--json")
    try:
        if args.student:
            from student import policy

            policy.load_student(args.student)
    except RuntimeError as e:
        return cli.refuse(PROG, e, cli.FAILED)
    core = pin(args.core)

    import jax
    import numpy as np

    from student import export, networks, policy

    if args.student:
        student = policy.load_student(args.student)
    else:
        cfg = networks.NetworkConfig(
            image_height=args.size, image_width=args.size, frame_stack=args.frame_stack
        )
        params = networks.init_params(cfg, jax.random.PRNGKey(0))
        student = policy.StudentPolicy(cfg, params, networks.identity_normalizer(), {})
    cfg = student.network
    inputs = export.random_inputs(cfg, 1)
    session = export.make_session(
        export.build_model(cfg, student.params, student.normalizer), threads=1
    )
    feed = {"image": inputs["image"], "state": inputs["state"]}
    ort = time_calls(lambda: session.run(None, feed), args.calls, args.warmup)

    apply = jax.jit(networks.make_apply_fn(cfg))
    image, state = jax.device_put(inputs["image"]), jax.device_put(inputs["state"])
    params, norm = student.params, student.normalizer

    def jax_call():
        jax.block_until_ready(apply(params, norm, image, state))

    jx = time_calls(jax_call, args.calls, args.warmup)

    def jax_host_call():  # numpy in, numpy out: what a control loop pays
        np.asarray(apply(params, norm, inputs["image"], inputs["state"])[0])

    jx_host = time_calls(jax_host_call, args.calls, args.warmup)

    result = {
        "machine": f"{cli.cpu_name()}, pinned to core {core} of {os.cpu_count()}",
        "load_average_1min": os.getloadavg()[0],
        "image": list(cfg.image_shape),
        "parameters": networks.param_count(student.params),
        "onnxruntime": ort,
        "jax_jit": jx,
        "jax_jit_numpy_io": jx_host,
        "versions": {
            "jax": jax.__version__,
            "onnxruntime": __import__("onnxruntime").__version__,
        },
    }
    print(f"student inference, batch 1, {cfg.image_shape} uint8, {result['machine']}")
    print(f"  parameters          {result['parameters']:,}")
    for name in ("onnxruntime", "jax_jit", "jax_jit_numpy_io"):
        r = result[name]
        print(f"  {name:18s}  median {r['median_ms']:.3f} ms  p90 {r['p90_ms']:.3f} ms")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
