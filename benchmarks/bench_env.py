"""Env steps/s of the batched, jitted Pentapede step, with and without trees.

Also prints C MuJoCo's single-thread physics steps/s of the same model beside it.
Each figure times the third call of a jitted ``lax.scan`` over ``--steps`` control
steps, with actions near the home pose plus noise. All cases are compiled first
(each on a thread pool while the next one is traced), then timed one at a time.

  python benchmarks/bench_env.py --num-envs 1 64 1024 8192 --steps 100
"""

from __future__ import annotations

import json
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import pentapede
from pentapede import cli

PROG = "bench_env.py"


class MjxRun:
    """One (model, N) case: its batch, its jitted rollout of ``steps`` env-steps, its timing."""

    def __init__(self, env, num_envs: int, steps: int):
        self.env, self.num_envs, self.steps = env, num_envs, steps
        vec = pentapede.VecEnv(env, num_envs)
        home = env.home_targets / env._action_scale  # the stand, in absolute actions

        def run(state, key):
            def body(s, k):
                a = home + 0.3 * jax.random.normal(k, (num_envs, env.action_size))
                return vec.step(s, a), None

            state, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
            return state

        # Strong types: the rollout fed its own output then matches the compiled signature.
        state = jax.jit(vec.reset)(jax.random.PRNGKey(0))
        self.state = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), state)
        self.lowered = jax.jit(run).lower(self.state, jax.random.PRNGKey(1))
        self.compiled = None

    def compile(self) -> MjxRun:
        self.compiled = self.lowered.compile()
        return self

    def env_steps_per_s(self, repeats: int = 3) -> float:
        """Env (control) steps/s of the last of ``repeats`` timed calls."""
        for i in range(repeats):
            t0 = time.perf_counter()
            self.state = self.compiled(self.state, jax.random.PRNGKey(i + 1))
            jax.block_until_ready(self.state.data.qpos)
            elapsed = time.perf_counter() - t0
        return self.num_envs * self.steps / elapsed


def bench_c_mujoco(env, seconds: float = 3.0) -> float:
    """C MuJoCo physics steps/s, one thread, holding the home pose."""
    m = env.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.keyframe("home").id)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(1000):
            mujoco.mj_step(m, d)
        n += 1000
    return n / (time.perf_counter() - t0)


def main(argv=None) -> int:
    parser = cli.Parser(__doc__, prog=PROG)
    parser.add_argument("--num-envs", type=int, nargs="+", default=[1, 16, 256, 1024])
    parser.add_argument("--steps", type=int, default=50, help="control steps per timed call")
    parser.add_argument("--json", help="also write the figures to this JSON file")
    args = parser.parse_args(argv)
    parser.need(min(args.num_envs) >= 1, f"--num-envs must be >= 1, got {args.num_envs}")
    parser.need(args.steps >= 1, f"--steps must be >= 1, got {args.steps}")
    parser.need_output(args.json, "--json")

    device = jax.devices()[0]
    print(f"device: {device.device_kind} ({jax.default_backend()}), jax {jax.__version__}")
    # Trace the cases one by one (Python, under the GIL) and hand each to a thread pool to
    # compile while the next is traced (XLA compiles with the GIL released); then time
    # them one after the other.
    envs = {obstacles: pentapede.make_env(obstacles=obstacles) for obstacles in (True, False)}
    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        jobs = [
            pool.submit(MjxRun(envs[o], n, args.steps).compile) for o in envs for n in args.num_envs
        ]
        cases = [job.result() for job in jobs]
    print(f"traced and compiled {len(cases)} cases in {time.perf_counter() - t0:.0f} s")
    rows = []
    for obstacles, env in envs.items():
        c_rate = bench_c_mujoco(env)
        print(f"obstacles={obstacles}: C MuJoCo 1 thread: {c_rate:,.0f} physics steps/s")
        for case in (c for c in cases if c.env is env):
            rate = case.env_steps_per_s()
            n = case.num_envs
            row = {
                "obstacles": obstacles,
                "num_envs": n,
                "env_steps_per_s": rate,
                "physics_steps_per_s": rate * env.substeps,
                "c_mujoco_physics_steps_per_s": c_rate,
            }
            rows.append(row)
            print(
                f"  N={n:6d}  {rate:12,.0f} env steps/s  "
                f"{rate * env.substeps:12,.0f} physics steps/s",
                flush=True,
            )
            case.state = None  # free the batch before the next, larger one runs
            if args.json:  # after every row: a run cut short keeps what it measured
                out = {"device": device.device_kind, "substeps": env.substeps, "rows": rows}
                with open(args.json, "w") as f:
                    json.dump(out, f, indent=1)
    print("done:", np.round([r["env_steps_per_s"] for r in rows]).tolist())
    return 0


if __name__ == "__main__":
    sys.exit(main())
