"""XLA's fusion emitters on or off (``pentapede.xla_cpu``), side by side in one process: the
compile time and speed of an env rollout and of a PPO iteration on a CPU.

  python benchmarks/bench_xla_cpu.py --num-envs 128 --steps 16 --repeats 5 --json bench.json

Both programs are lowered once and compiled twice, with ``xla_cpu_use_fusion_emitters``
set to true and to false by compile options, so XLA_FLAGS does not matter:
  rollout    a jitted ``lax.scan`` of ``--steps`` VecEnv steps (auto-reset included) of
             ``--num-envs`` envs of the smoke preset's env, noisy actions around the stand
  iteration  the smoke preset's PPO iteration at ``--num-envs`` envs and ``--steps`` steps
             (rollout, GAE, the update epochs; teacher.ppo.make_training_epoch)
Timings: the median of ``--repeats`` calls, interleaved. Also: the largest difference of
the two rollouts' joint positions after one step (the same computation, rounded
differently).
"""

from __future__ import annotations

import json
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import pentapede
from pentapede import cli
from teacher import ppo, presets

PROG = "bench_xla_cpu.py"
OPTIONS = {"fusion_emitters_on": True, "fusion_emitters_off": False}


def parse_args(argv):
    p = cli.Parser(description=__doc__, prog=PROG)
    p.add_argument("--num-envs", type=int, default=128)
    p.add_argument("--steps", type=int, default=16, help="control steps per call")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", help="write the figures here")
    args = p.parse_args(argv)
    p.need(args.num_envs >= 1, f"--num-envs must be >= 1, got {args.num_envs}")
    p.need(args.steps >= 1, f"--steps must be >= 1, got {args.steps}")
    p.need(args.repeats >= 1, f"--repeats must be >= 1, got {args.repeats}")
    p.need_output(args.json, "--json")
    return args


def compiled_twice(lowered) -> dict:
    """{name: (compiled, seconds to compile)} for each OPTIONS setting."""
    out = {}
    for name, on in OPTIONS.items():
        t = time.perf_counter()
        compiled = lowered.compile(compiler_options={"xla_cpu_use_fusion_emitters": on})
        out[name] = (compiled, time.perf_counter() - t)
    return out


def timed(calls: dict, repeats: int) -> dict:
    """Median seconds of each ``calls[name]()`` (which blocks), interleaved round by round."""
    for fn in calls.values():
        fn()  # the first call allocates
    samples = {name: [] for name in calls}
    for _ in range(repeats):
        for name, fn in calls.items():
            t = time.perf_counter()
            fn()
            samples[name].append(time.perf_counter() - t)
    return {name: statistics.median(s) for name, s in samples.items()}


def main(argv=None) -> int:
    args = parse_args(argv)
    jax.config.update("jax_enable_compilation_cache", False)  # compile times, not cache reads
    batch = args.num_envs * args.steps  # the smoke preset's minibatch where it divides
    minibatch = presets.make_config("smoke").ppo.minibatch_size
    cfg = presets.make_config("smoke", [
        f"train.num_envs={args.num_envs}", f"train.horizon={args.steps}",
        f"ppo.minibatch_size={minibatch if batch % minibatch == 0 else batch}",
    ])  # fmt: skip
    env = pentapede.make_env(**cfg.env)
    vec = pentapede.VecEnv(env, args.num_envs)
    state0 = jax.jit(vec.reset)(jax.random.PRNGKey(0))
    keys = jax.random.split(jax.random.PRNGKey(1), args.steps)

    def rollout(state, keys):
        def body(s, k):
            s = vec.step(s, 0.3 * jax.random.normal(k, (args.num_envs, env.action_size)))
            return s, s.data.qpos[:, 7:25]

        return jax.lax.scan(body, state, keys)

    print(f"{PROG}: compiling the rollout twice ...", flush=True)
    rollouts = compiled_twice(jax.jit(rollout).lower(state0, keys))
    first = {n: np.asarray(c(state0, keys)[1][0]) for n, (c, _) in rollouts.items()}
    qpos_diff = float(np.max(np.abs(first["fusion_emitters_on"] - first["fusion_emitters_off"])))

    mesh = ppo.make_mesh(1)
    spec = ppo.env_spec(env, cfg)
    ts0 = ppo.init_training_state(cfg, spec, jax.random.PRNGKey(2))
    env0 = ppo.make_reset_fn(vec, mesh)(jax.random.PRNGKey(3))
    epoch = ppo.make_training_epoch(cfg, spec, vec, mesh)
    print(f"{PROG}: compiling the PPO iteration twice ...", flush=True)
    iterations = compiled_twice(epoch.lower(ts0, env0, jnp.float32(0.0), jnp.float32(1.0)))
    held = {n: [jax.tree.map(jnp.copy, ts0), jax.tree.map(jnp.copy, env0)] for n in OPTIONS}

    def iterate(name):
        def call():  # both states are donated: carry them from call to call
            ts, es, _ = iterations[name][0](*held[name], jnp.float32(0.0), jnp.float32(1.0))
            jax.block_until_ready(ts)
            held[name] = [ts, es]

        return call

    print(f"{PROG}: timing {args.repeats} calls of each ...", flush=True)
    rollout_s = timed(
        {
            n: (lambda c=c: jax.block_until_ready(c(state0, keys)))
            for n, (c, _) in rollouts.items()
        },  # fmt: skip
        args.repeats,
    )
    iteration_s = timed({n: iterate(n) for n in OPTIONS}, args.repeats)
    result = {
        "machine": cli.cpu_name(),
        "jax": jax.__version__,
        "num_envs": args.num_envs,
        "steps": args.steps,
        "repeats": args.repeats,
        "qpos_max_diff_after_one_step": qpos_diff,
    }
    print(f"{PROG}: {result['machine']}, jax {jax.__version__}, {args.num_envs} envs x "
          f"{args.steps} steps, median of {args.repeats}")  # fmt: skip
    for name in OPTIONS:
        result[name] = {
            "rollout_compile_s": rollouts[name][1],
            "rollout_env_steps_per_s": batch / rollout_s[name],
            "iteration_compile_s": iterations[name][1],
            "iteration_env_steps_per_s": batch / iteration_s[name],
        }
        r = result[name]
        print(f"  {name:19s} rollout: compile {r['rollout_compile_s']:5.1f} s, "
              f"{r['rollout_env_steps_per_s']:8,.0f} env steps/s | iteration: compile "
              f"{r['iteration_compile_s']:5.1f} s, {r['iteration_env_steps_per_s']:8,.0f} "
              "env steps/s")  # fmt: skip
    print(f"  joint positions after one step differ by at most {qpos_diff:.2e} rad")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
            f.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
