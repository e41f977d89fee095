"""The ray camera beside the EGL renderer and the state-only step, in one process.

  python benchmarks/bench_raycam.py                                  # GPU: B 8192, 64 and 128 px
  python benchmarks/bench_raycam.py --num-envs 64 --steps 3 --egl-steps 2   # a CPU

At one batch size B it times, each after warm-up calls (the first two of every
jitted function compile; the third is the first timed):
  state only       the jitted ``VecEnv.step`` (fixed random actions): env steps/s
  raycam render    ``RayCamera.render_batch`` of a fixed batch of states: frames/s
  raycam pixels    a rollout that renders every step: the step and the frames as two
                   jitted calls dispatched back to back (steps/s, ratio = time / state only)
  raycam fused     the same in one jitted function (step + render_batch), as a
                   training loop would call it
  egl render       ``HandCameraRenderer.render`` (MuJoCo's OpenGL renderer, one worker,
                   tiled readback) of the same states: frames/s
  egl pixels       a rollout that renders every step with it (the next step dispatched
                   before the frames are drawn, as benchmarks/bench_render.py)
for each image size and, for the ray camera, each variant: ``tiled`` (the default:
geoms culled per 8 x 8 tile), ``tiled-big`` (4x the default chunk of envs drawn at
once), ``tiled-reduce`` (each type's tests as a reduction, not a chain of minimums),
``dense`` (every geom tested at every pixel), ``randomized`` (``tiled`` with student
v2's image randomization, ``pentapede.camera.randomization_ranges.TRAINING``: each call redraws
the looks of the envs that start an episode and draws a new sensor noise, as the
device DAgger rollout does; beside ``tiled`` it is randomization's cost; it has a fused
row too). ``overflow`` is the fraction of chunks that fell back from tiles to all geoms.
Rows run in order of need: per size the first variant (with the fused row) and EGL, then
the other variants; none starts after ``--budget-s``. The JSON (``--json``, default
``$OUT/bench_raycam.json`` if ``OUT`` is set) is rewritten after every row.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

from pentapede import cli

PROG = "bench_raycam.py"
VARIANTS = ("tiled", "tiled-big", "tiled-reduce", "dense", "randomized")
DEFAULT_VARIANTS = ("tiled", "randomized", "tiled-big", "dense")


def parse_args(argv=None) -> argparse.Namespace:
    p = cli.Parser(__doc__, prog=PROG)
    p.add_argument("--num-envs", type=int, default=8192, help="batch size B (default 8192)")
    p.add_argument("--steps", type=int, default=10, help="timed calls per row (default 10)")
    p.add_argument("--sizes", default="64,128", help="square image sizes, px (default 64,128)")
    p.add_argument(
        "--variants",
        default=",".join(DEFAULT_VARIANTS),
        help=f"ray camera variants, of {', '.join(VARIANTS)} "
        f"(default {','.join(DEFAULT_VARIANTS)})",
    )
    p.add_argument("--no-fused", action="store_true", help="skip the fused step + render rows")
    p.add_argument(
        "--egl-steps",
        type=int,
        default=3,
        help="timed calls of the EGL rows (default 3; 0 skips EGL)",
    )
    p.add_argument(
        "--budget-s",
        type=float,
        default=240.0,
        help="start no row after this many seconds (default 240; the rows done are kept)",
    )
    p.add_argument("--json", default=None, help="output JSON (default $OUT/bench_raycam.json)")
    args = p.parse_args(argv)
    p.need(args.num_envs >= 1, f"--num-envs must be >= 1, got {args.num_envs}")
    p.need(args.steps >= 1, f"--steps must be >= 1, got {args.steps}")
    p.need(args.egl_steps >= 0, f"--egl-steps must be >= 0, got {args.egl_steps}")
    p.need(args.budget_s > 0, f"--budget-s must be > 0, got {args.budget_s}")
    try:
        sizes = [int(x) for x in args.sizes.split(",")]
    except ValueError:
        sizes = []
    p.need(bool(sizes) and min(sizes) >= 8, f"--sizes must be sizes >= 8 px, got {args.sizes}")
    unknown = sorted(set(args.variants.split(",")) - set(VARIANTS))
    p.need(not unknown, f"--variants must be of {', '.join(VARIANTS)}, got {args.variants}")
    p.need_output(args.json, "--json")
    return args


def _timed(fn, calls: int, sync) -> float:
    """Seconds per call of ``fn`` over ``calls`` calls, ``sync()`` (waiting for the device)
    included once at the end."""
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    sync()
    return (time.perf_counter() - start) / calls


def _raycam_row(env, vec, actions, step_fn, box, fixed, size, variant, args, t_state):
    """Time one ray camera variant at one size: (JSON row, table line)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from pentapede.camera.ray_camera import RayCamera
    from pentapede.camera.ray_primitives import TYPE_NAMES
    from pentapede.camera.ray_scene import DEFAULT_MAX_PER_TILE

    n, calls = args.num_envs, args.steps
    kw = {}
    if variant == "dense":
        kw["max_per_tile"] = {k: 1 << 20 for k in DEFAULT_MAX_PER_TILE}
    if variant == "tiled-reduce":
        kw["unroll"] = False
    randomizer = None
    if variant == "randomized":
        from pentapede.camera.randomization import ImageRandomizer
        from pentapede.camera.randomization_ranges import TRAINING

        kw["near_margin"] = TRAINING.near_margin()
    camera = RayCamera(env.mj_model, size, size, **kw)
    if variant == "tiled-big":
        camera.chunk *= 4
    if variant == "randomized":
        randomizer = ImageRandomizer(camera, TRAINING, env.mj_model)
        box["looks"] = jax.jit(randomizer.draw, static_argnums=1)(jax.random.PRNGKey(2), n)
        box["key"] = jax.random.PRNGKey(3)

    def looked(data, step, looks, key):
        """(looks redrawn where an episode starts, this frame's noise keys)."""
        key_looks, key_noise = jax.random.split(key)
        looks = randomizer.redraw(key_looks, looks, step == 0)
        return looks, jax.random.split(key_noise, n)

    def render(data, step, looks, key):
        if randomizer is None:
            return camera.render_batch(data, return_overflow=True), looks
        looks, keys = looked(data, step, looks, key)
        return camera.render_batch(data, return_overflow=True, looks=looks, key=keys), looks

    jitted = jax.jit(render)

    def next_key():  # the randomized variant's key moves on with every call
        if randomizer is None:
            return None
        box["key"], key = jax.random.split(box["key"])
        return key

    def render_fn(data):
        key = next_key()
        (frames, overflow), box["looks"] = jitted(
            data, box["state"].info["step"], box.get("looks"), key
        )
        return frames, overflow

    t0 = time.perf_counter()
    for _ in range(2):
        frames, overflow = jax.block_until_ready(render_fn(fixed.data))
    compile_s = time.perf_counter() - t0
    assert frames.shape == (n, size, size, 3) and frames.dtype == jnp.uint8
    overflow = float(np.mean(np.asarray(overflow)))
    t_render = _timed(
        lambda: box.__setitem__("frames", render_fn(fixed.data)),
        calls,
        lambda: jax.block_until_ready(box["frames"]),
    )

    def pixels():
        box["state"] = step_fn(box["state"])
        box["frames"] = render_fn(box["state"].data)

    pixels()
    t_pix = _timed(pixels, calls, lambda: jax.block_until_ready(box["frames"]))
    row = {
        "size": size,
        "variant": variant,
        "tile": list(camera.tile),
        "max_per_tile": {TYPE_NAMES[k]: v for k, v in camera.max_per_tile.items()},
        "chunk": camera.chunk,
        "unroll": camera.unroll,
        "compile_s": compile_s,
        "frames_per_s": n / t_render,
        "pixel_steps_per_s": n / t_pix,
        "ratio": t_pix / t_state,
        "overflow_chunks": overflow,
    }
    fused_txt = f"{'':>13} {'':>6}"
    if not args.no_fused and variant in (args.variants.split(",")[0], "randomized"):

        def fused_step(s, looks, key):
            s = vec.step(s, actions)
            (frames, _), looks = render(s.data, s.info["step"], looks, key)
            return s, frames, looks

        fused_jit = jax.jit(fused_step)

        def fused():
            key = next_key()
            box["state"], box["frames"], box["looks"] = fused_jit(
                box["state"], box.get("looks"), key
            )

        t0 = time.perf_counter()
        for _ in range(3):
            fused()
            jax.block_until_ready(box["frames"])
        row["fused_compile_s"] = time.perf_counter() - t0

        t_fused = _timed(fused, calls, lambda: jax.block_until_ready(box["frames"]))
        row["fused_steps_per_s"] = n / t_fused
        row["fused_ratio"] = t_fused / t_state
        fused_txt = f"{n / t_fused:>13,.0f} {t_fused / t_state:>6.2f}"
    for name in ("frames", "looks", "key"):
        box.pop(name, None)
    line = (
        f"{size:>4}x{size:<3} {'raycam ' + variant:>20} {compile_s:>9.1f} "
        f"{n / t_render:>11,.0f} {n / t_pix:>13,.0f} {t_pix / t_state:>6.2f} "
        f"{fused_txt} {overflow:>8.2f}"
    )
    return row, line


def _egl_row(renderer_cls, env, step_fn, box, fixed, size, args):
    """Time MuJoCo's OpenGL renderer at one size: (JSON row, table line without ratio)."""
    import jax

    n = args.num_envs
    with renderer_cls(env, size, size) as renderer:
        renderer.render(fixed)  # warm: the first frame allocates buffers
        t_render = _timed(lambda: renderer.render(fixed), args.egl_steps, lambda: None)

        def egl_pixels():
            current = box["state"]
            box["state"] = step_fn(current)  # dispatched before drawing ``current``
            renderer.render(current)

        t_pix = _timed(egl_pixels, args.egl_steps, lambda: jax.block_until_ready(box["state"]))
        names = ", ".join(renderer.gl_renderers)
    row = {
        "size": size,
        "gl_renderer": names,
        "frames_per_s": n / t_render,
        "pixel_steps_per_s": n / t_pix,
        "seconds_per_pixel_step": t_pix,
    }
    line = f"{size:>4}x{size:<3} {'egl':>20} {'':>9} {n / t_render:>11,.0f} {n / t_pix:>13,.0f}"
    return row, line


def main(argv=None) -> int:
    args = parse_args(argv)
    import jax

    import pentapede
    from pentapede.camera import gl_backend
    from pentapede.camera.gl_renderer import HandCameraRenderer

    out_path = args.json or (
        os.path.join(os.environ["OUT"], "bench_raycam.json") if os.environ.get("OUT") else None
    )
    variants = [v for v in args.variants.split(",") if v]
    unknown = set(variants) - set(VARIANTS)
    if unknown:
        raise SystemExit(f"bench_raycam: unknown variants {sorted(unknown)}; choose of {VARIANTS}")
    sizes = [int(s) for s in args.sizes.split(",")]
    n, calls = args.num_envs, args.steps
    t_start = time.perf_counter()

    env = pentapede.make_env(obstacles=True)
    vec = pentapede.VecEnv(env, n)
    actions = 0.3 * jax.random.normal(jax.random.PRNGKey(1), (n, env.action_size))
    step_fn = jax.jit(lambda s: vec.step(s, actions))
    state = jax.jit(vec.reset)(jax.random.PRNGKey(0))
    t0 = time.perf_counter()
    for _ in range(3):  # compile, and the recompile a fed-back state can cause
        state = jax.block_until_ready(step_fn(state))
    step_compile = time.perf_counter() - t0
    for _ in range(5):  # move the arms away from home, so the views differ
        state = step_fn(state)
    box = {"state": jax.block_until_ready(state)}

    def sync():
        jax.block_until_ready(box["state"])

    def physics():
        box["state"] = step_fn(box["state"])

    t_state = _timed(physics, calls, sync)
    fixed = box["state"]
    device = jax.devices()[0]
    report = {
        "script": "benchmarks/bench_raycam.py",
        "argv": sys.argv[1:] if argv is None else list(argv),
        "machine": f"{platform.node()}, {platform.processor() or platform.machine()}",
        "jax": f"{jax.__version__} {jax.default_backend()} ({device.device_kind})",
        "gl": gl_backend.describe(),
        "num_envs": n,
        "calls_per_row": calls,
        "state_only": {
            "env_steps_per_s": n / t_state,
            "ms_per_step": 1e3 * t_state,
            "compile_s": step_compile,
        },
        "raycam": [],
        "egl": [],
    }

    def save():
        report["wall_s"] = time.perf_counter() - t_start
        if out_path:
            with open(out_path, "w") as f:
                json.dump(report, f, indent=1)

    print(f"{report['machine']}; jax {report['jax']}; {report['gl']}")
    print(
        f"B = {n}; state only: {n / t_state:,.0f} env steps/s ({1e3 * t_state:.1f} ms a step); "
        f"step compile {step_compile:.0f} s",
        flush=True,
    )
    save()
    header = (
        f"{'size':>8} {'renderer':>20} {'compile s':>9} {'frames/s':>11} {'pixel steps/s':>13} "
        f"{'ratio':>6} {'fused steps/s':>13} {'ratio':>6} {'overflow':>8}"
    )
    print(header)
    print("-" * len(header))
    # The main rows first (each size's first variant, with the fused step, then EGL),
    # the other variants after; no row starts once --budget-s is spent.
    plan = [row for size in sizes for row in [(size, variants[0]), (size, "egl")]]
    plan += [(size, v) for v in variants[1:] for size in sizes]
    for size, variant in plan:
        if variant == "egl" and args.egl_steps <= 0:
            continue
        if time.perf_counter() - t_start > args.budget_s:
            report.setdefault("skipped", []).append(f"{size} {variant}")
            save()
            print(f"{size:>4}x{size:<3} {variant:>20} skipped: --budget-s {args.budget_s} spent")
            continue
        try:
            if variant == "egl":
                row, line = _egl_row(HandCameraRenderer, env, step_fn, box, fixed, size, args)
                row["ratio"] = row.pop("seconds_per_pixel_step") / t_state
                line += f" {row['ratio']:>6.2f}"
            else:
                row, line = _raycam_row(
                    env, vec, actions, step_fn, box, fixed, size, variant, args, t_state
                )
        except Exception as err:  # a failing row must not lose the others
            row = {"size": size, "variant": variant, "error": f"{type(err).__name__}: {err}"}
            line = f"{size:>4}x{size:<3} {variant:>20} failed: {row['error'][:200]}"
        report["egl" if variant == "egl" else "raycam"].append(row)
        save()
        print(line, flush=True)
    wrote = f"; wrote {out_path}" if out_path else ""
    print(f"wall {time.perf_counter() - t_start:.0f} s{wrote}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
