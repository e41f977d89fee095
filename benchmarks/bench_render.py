"""Measure hand-camera rendering against the physics-only batched rollout, in one run.

  python benchmarks/bench_render.py                       # all cores, batch 256
  python benchmarks/bench_render.py --num-envs 4096 --steps 10 --workers 16   # a GPU host

For each image size, worker count and tiling (1 frame per readback, the old way, beside
the default of up to 1024 frames drawn as tiles of one buffer per readback) it reports:
  render frames/s   frames drawn per second from a fixed batch of states
  pixels steps/s    env steps per second of a rollout that renders every step (the
                    next jitted step is dispatched before the current frames are drawn)
  ratio             time with pixels / time state-only, at the same batch size
The physics-only figure is the jitted ``VecEnv.step`` alone (zero actions).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

PROG = "bench_render.py"


def parse_args(argv=None) -> argparse.Namespace:
    from pentapede import cli
    from pentapede.camera.gl_frames import DEFAULT_TILES

    p = cli.Parser(__doc__, prog=PROG)
    p.add_argument("--num-envs", type=int, default=256, help="batch size B (default 256)")
    p.add_argument("--steps", type=int, default=10, help="timed steps per measurement (default 10)")
    p.add_argument(
        "--workers",
        type=int,
        default=len(os.sched_getaffinity(0)),
        help="render processes for the multi-worker rows (default: all cores)",
    )
    p.add_argument("--sizes", default="64,128", help="square image sizes, px (default 64,128)")
    p.add_argument(
        "--tiles",
        type=int,
        default=DEFAULT_TILES,
        help=f"frames per readback of the tiled rows (default {DEFAULT_TILES})",
    )
    p.add_argument("--no-obstacles", action="store_true", help="bench without the trees")
    p.add_argument(
        "--render-only",
        action="store_true",
        help="skip the physics (no step compile): frames/s of reset states only",
    )
    args = p.parse_args(argv)
    for name in ("num_envs", "steps", "workers", "tiles"):
        value = getattr(args, name)
        p.need(value >= 1, f"--{name.replace('_', '-')} must be >= 1, got {value}")
    try:
        sizes = [int(x) for x in args.sizes.split(",")]
    except ValueError:
        sizes = []
    p.need(
        bool(sizes) and min(sizes) >= 8,
        f"--sizes must be sizes >= 8 px like 64,128, got {args.sizes}",
    )
    return args


def _timed(fn, repeats: int, sync=lambda: None) -> float:
    """Seconds for ``repeats`` calls of ``fn``, ``sync()`` (waiting for async work) included."""
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    sync()
    return time.perf_counter() - start


def main(argv=None) -> int:
    args = parse_args(argv)
    import jax
    import jax.numpy as jnp

    import pentapede
    from pentapede.camera import gl_backend
    from pentapede.camera.gl_renderer import HandCameraRenderer

    n, steps = args.num_envs, args.steps
    env = pentapede.make_env(obstacles=not args.no_obstacles)
    vec = pentapede.VecEnv(env, n)
    action = jnp.zeros((n, env.action_size))
    step_fn = jax.jit(lambda s: vec.step(s, action))
    t0 = time.perf_counter()
    state = jax.jit(vec.reset)(jax.random.PRNGKey(0))
    t_state = compile_s = float("nan")

    def sync():
        jax.block_until_ready(state)

    if not args.render_only:
        for _ in range(3):  # compile, and the recompile a fed-back state can cause
            state = jax.block_until_ready(step_fn(state))
        compile_s = time.perf_counter() - t0

        def physics():
            nonlocal state
            state = step_fn(state)

        t_state = _timed(physics, steps, sync)
        if t_state < 0.5:  # too short to trust: once more, warm
            t_state = _timed(physics, steps, sync)
    state_rate = n * steps / t_state

    print(
        f"machine: {platform.node()}, {platform.processor() or platform.machine()}, "
        f"jax {jax.default_backend()} ({jax.devices()[0].device_kind}); {gl_backend.describe()}"
    )
    print(f"batch {n} envs, {steps} timed steps; step compile {compile_s:.0f} s")
    print(f"physics only: {state_rate:,.0f} env steps/s ({1e3 * t_state / steps:.1f} ms per step)")

    sizes = [int(s) for s in args.sizes.split(",")]
    worker_counts = sorted({1, max(1, args.workers)})
    header = (
        f"{'size':>7} {'workers':>7} {'tiles':>5} {'render frames/s':>15} {'pixels steps/s':>14} "
        f"{'ratio':>6}"
    )
    print(header)
    print("-" * len(header))
    gl_names: set[str] = set()
    for size in sizes:
        for workers, tiles in [(w, t) for w in worker_counts for t in sorted({1, args.tiles})]:
            with HandCameraRenderer(env, size, size, workers=workers, tiles=tiles) as renderer:
                if not gl_names:
                    gl_names.update(renderer.gl_renderers)
                    print(f"GL_RENDERER: {', '.join(sorted(gl_names))}")
                renderer.render(state)  # warm: first frame allocates buffers
                t_render = _timed(lambda r=renderer: r.render(state), steps)
                render_rate = n * steps / t_render

                def pixels(r=renderer):
                    nonlocal state
                    current = state
                    state = step_fn(current)  # dispatched before drawing ``current``
                    r.render(current)

                t_pix = float("nan")
                if not args.render_only:
                    t_pix = _timed(pixels, steps, sync)
            ratio = t_pix / t_state
            print(
                f"{size:>4}x{size:<3}{workers:>7} {tiles:>5} {render_rate:>15,.0f} "
                f"{n * steps / t_pix:>14,.0f} {ratio:>6.2f}",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
