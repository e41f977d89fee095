"""What each stage of the teacher-v2 env step costs, side by side in one process, and the
training iteration beside the env-only rollout.

  python benchmarks/bench_env_costs.py --num-envs 8192 --steps 20 --train-iterations 4

Stages, each a jitted ``lax.scan`` of ``--steps`` control steps of ``--num-envs`` envs
(the teacher preset's env, trees on), the same noisy actions around the stand:
  physics     the substeps with an unclamped PD torque (what the old position servos cost)
  clamp       + the DC-motor clamp (pentapede.actuators)
  contacts    + each substep's robot-tree contact count and geometric pass-through tests
  kinematics  + fresh kinematics after the last substep (mjx.kinematics + camlight)
  final_pose  + the final pose's collision pass and tests (each pose tested once)
  env         the whole VecEnv step: + observations, rewards, terminations, auto-reset
  randomized  the whole VecEnv step of teacher-roa's env: + per-env dynamics drawn at each
              reset and applied every substep, pushes, observation noise, the 32-step
              proprioception history (pentapede/dynamics_randomization.py)
With ``--precisions default,highest`` every stage is also traced at the other float32 matmul
precisions (``jax.default_matmul_precision``; TF32 is the default on an Ampere or later GPU,
``highest`` is float32), named ``STAGE@PRECISION``, and timed in the same rounds. With
``--ops default,deterministic`` every stage is also compiled with XLA's deterministic GPU ops
(pentapede/deterministic_ops.py), named ``STAGE+deterministic``, timed in the same rounds
(what an evaluation that repeats itself costs; the training case stays at XLA's own ops).
Then ``--train-iterations`` PPO iterations of each ``--train-presets`` (teacher, and
teacher-roa with its encoder and adaptation module) at the same number of envs and at each
precision (train.matmul_precision; ``training@PRECISION``), interleaved round by round after
a first, compiling one (trainer.train): env steps/s end to end.
Timings: the median of ``--repeats`` calls of each stage, interleaved round by round.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

import pentapede
from pentapede import actuators, cli, deterministic_ops, provenance
from pentapede.matmul_precision import MATMUL_PRECISIONS
from pentapede.quiet_mjx import mjx
from teacher import config, presets, trainer
from teacher.overrides import apply_overrides

PROG = "bench_env_costs.py"
STAGES = ("physics", "clamp", "contacts", "kinematics", "final_pose", "env", "randomized")
WHOLE_STEPS = ("env", "randomized")  # stages that time VecEnv.step


def case_name(name: str, precision: str, ops: str = "default") -> str:
    """A stage's or training case's name in the output: NAME@PRECISION but at the default,
    then +deterministic for XLA's deterministic ops."""
    return deterministic_ops.named(name if precision == "default" else f"{name}@{precision}", ops)


def stage_step(env, stage: str):
    """One env's control step (data, targets [18]) -> (data, count) for a stage below ``env``."""
    m, motors, n = env.mjx_model, env.motors, env.substeps

    def step(data, targets):
        def substep(_, carry):
            d, count = carry
            q, qd = d.qpos[7:25], d.qvel[6:24]
            if stage == "physics":
                aim = jnp.clip(targets, motors.target_low, motors.target_high)
                torque = motors.kp * (aim - q) - motors.kd * qd
            else:
                torque, _ = actuators.pd_torque(motors, targets, q, qd)
            d = mjx.step(m, d.replace(ctrl=torque))
            if stage in ("contacts", "kinematics", "final_pose"):
                contact = d._impl.contact
                touching = (contact.dist < 0) & jnp.isin(contact.geom, env._tree_geoms).any(-1)
                arm_hit, tree_touch = env.collisions(d)
                count = count + jnp.sum(touching) + arm_hit + tree_touch
            return d, count

        data, count = jax.lax.fori_loop(0, n, substep, (data, jnp.zeros((), jnp.int32)))
        if stage == "kinematics":
            data = mjx.camlight(m, mjx.kinematics(m, data))
        if stage == "final_pose":  # as env.simulate: the final pose's own collision pass
            data = mjx.collision(m, mjx.kinematics(m, data))
            contact = data._impl.contact
            touching = (contact.dist < 0) & jnp.isin(contact.geom, env._tree_geoms).any(-1)
            arm_hit, tree_touch = env.collisions(data)
            count = count + jnp.sum(touching) + arm_hit + tree_touch
            data = mjx.camlight(m, data)
        return data, count

    return step


class Stage:
    """A stage's batch, its compiled rollout and its timings."""

    def __init__(
        self, env, stage: str, num_envs: int, steps: int, precision="default", ops="default"
    ):
        self.name = case_name(stage, precision, ops)
        self.options = deterministic_ops.compiler_options(ops)
        self.n, self.steps = num_envs, steps
        vec = pentapede.VecEnv(env, num_envs)
        home = env.home_targets
        scale = 0.3 * env._action_scale

        if stage in WHOLE_STEPS:

            def run(state, key):
                def body(s, k):
                    a = 0.3 * jax.random.normal(k, (num_envs, env.action_size))  # offset mode
                    return vec.step(s, a), None

                return jax.lax.scan(body, state, jax.random.split(key, steps))[0]

            with jax.default_matmul_precision(precision):
                state = jax.jit(vec.reset)(jax.random.PRNGKey(0))
        else:
            one = jax.vmap(stage_step(env, stage))

            def run(state, key):
                def body(d, k):
                    targets = home + scale * jax.random.normal(k, (num_envs, env.action_size))
                    return one(d, targets)[0], None

                return jax.lax.scan(body, state, jax.random.split(key, steps))[0]

            state = jax.tree.map(
                lambda x: jnp.broadcast_to(x, (num_envs, *x.shape)), env._init_data
            )
        self.state = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), state)
        with jax.default_matmul_precision(precision):  # the dots' precision is set in tracing
            self.lowered = jax.jit(run).lower(self.state, jax.random.PRNGKey(1))
        self.run, self.compile_s = None, float("nan")
        self.times: list[float] = []
        self.calls = 0

    def compile(self) -> Stage:
        t0 = time.perf_counter()
        self.run = self.lowered.compile(self.options)
        self.compile_s = time.perf_counter() - t0
        return self

    def call(self, timed: bool) -> None:
        t0 = time.perf_counter()
        self.state = self.run(self.state, jax.random.PRNGKey(self.calls))
        jax.block_until_ready(self.state)
        if timed:
            self.times.append(time.perf_counter() - t0)
        self.calls += 1

    def env_steps_per_s(self) -> float:
        return self.n * self.steps / statistics.median(self.times)


def main(argv=None) -> int:
    ap = cli.Parser(__doc__, prog=PROG)
    ap.add_argument("--num-envs", type=int, default=256)
    ap.add_argument("--steps", type=int, default=20, help="control steps per timed call")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per stage")
    ap.add_argument("--stages", nargs="+", choices=STAGES, default=list(STAGES))
    ap.add_argument(
        "--precisions", default="default", help=f"matmul precisions, of {MATMUL_PRECISIONS}"
    )
    ap.add_argument("--ops", default="default", help=f"XLA's GPU ops, of {deterministic_ops.OPS}")
    ap.add_argument("--train-iterations", type=int, default=3, help="0: no training case")
    ap.add_argument(
        "--train-presets", nargs="+", choices=("teacher", "teacher-roa"), default=["teacher"]
    )
    ap.add_argument("--json", help="write the figures here (after every case)")
    args = ap.parse_args(argv)
    for name in ("num_envs", "steps", "repeats"):
        value = getattr(args, name)
        ap.need(value >= 1, f"--{name.replace('_', '-')} must be >= 1, got {value}")
    ap.need(
        args.train_iterations >= 0, f"--train-iterations must be >= 0, got {args.train_iterations}"
    )
    precisions = ap.need_names(args.precisions, MATMUL_PRECISIONS, "--precisions")
    ops_list = ap.need_names(args.ops, deterministic_ops.OPS, "--ops")
    ap.need_output(args.json, "--json")
    cfgs = {name: sized(name, args.num_envs) for name in ("teacher", "teacher-roa")}
    batch = args.num_envs * cfgs["teacher"].train.horizon
    envs = {"teacher": pentapede.make_env(**cfgs["teacher"].env)}
    if "randomized" in args.stages:
        envs["teacher-roa"] = pentapede.make_env(**cfgs["teacher-roa"].env)
    env = envs["teacher"]
    device = jax.devices()[0].device_kind
    print(f"device: {device}; {args.num_envs} envs, {env.substeps} substeps", flush=True)
    out = {**provenance.device(), "num_envs": args.num_envs, "stages": {}}

    def write():
        if args.json:
            with open(args.json, "w") as f:
                json.dump(out, f, indent=1)

    # Trace one by one (Python), compile side by side (XLA releases the GIL).
    t0 = time.perf_counter()
    cases = [(n, p, o) for o in ops_list for p in precisions for n in args.stages]
    with ThreadPoolExecutor(max_workers=len(cases)) as pool:
        jobs = [
            pool.submit(Stage(envs[stage_env(n)], n, args.num_envs, args.steps, p, o).compile)
            for n, p, o in cases
        ]
        stages = [job.result() for job in jobs]
    print(
        f"  traced and compiled {len(stages)} stages in {time.perf_counter() - t0:.0f} s",
        file=sys.stderr,
        flush=True,
    )
    for s in stages:
        s.call(timed=False)
    for _ in range(args.repeats):
        for s in stages:
            s.call(timed=True)
    base = None
    for s in stages:
        rate = s.env_steps_per_s()
        us = 1e6 / rate
        base = base or us
        out["stages"][s.name] = {"env_steps_per_s": rate, "us_per_env_step": us}
        versus = f"{100 * (us / base - 1):+6.1f}% vs {stages[0].name}"
        env_case = s.name.replace("randomized", "env", 1)  # the same precision and ops
        if (
            s.name.startswith("randomized")
            and env_case in out["stages"]
            and env_case != stages[0].name
        ):
            whole = out["stages"][env_case]["us_per_env_step"]
            versus += f", {100 * (us / whole - 1):+6.1f}% vs {env_case}"
        print(
            f"  {s.name:22s} {rate:12,.0f} env steps/s  {us:8.3f} us/env-step  {versus}", flush=True
        )
        s.state = None
    write()

    if args.train_iterations:
        train_cases(args, cfgs, batch, precisions, out)
        write()
    return 0


def train_cases(args, cfgs: dict, batch: int, precisions: list[str], out: dict) -> None:
    """PPO iterations of each --train-presets at each precision (its train.matmul_precision),
    interleaved round by round like the stages: each round one iteration of each (a fresh
    run of it; the compiled iteration is kept in the process), the first round compiling;
    the median of the other rounds."""
    steps = [f"train.total_steps={10 * batch}", "train.phase1_steps=0", "train.eval_every=0"]
    runs = {
        (name, p): apply_overrides(cfgs[name], [*steps, f"train.matmul_precision={p}"])
        for p in precisions
        for name in args.train_presets
    }
    times: dict[tuple, list[float]] = {case: [] for case in runs}
    for _ in range(args.train_iterations + 1):
        for case, run in runs.items():
            result = trainer.train(run, None, max_iterations=1, log_fn=None)
            times[case].append(result.history[0]["train/iteration_s"])
    for (name, p), seconds in times.items():
        step_s = float(np.median(seconds[1:]))
        rate = batch / step_s
        key = case_name("training" if name == "teacher" else f"training/{name}", p)
        out[key] = {"env_steps_per_s": rate, "iteration_s": step_s, "batch": batch}
        print(
            f"  {key:10s} {rate:12,.0f} env steps/s  "
            f"({step_s:.3f} s per iteration of {batch:,} steps, PPO update included)",
            flush=True,
        )


def sized(preset: str, num_envs: int) -> config.Config:
    """A preset at ``num_envs`` envs, with as many minibatches as at its own size."""
    cfg = presets.make_config(preset)
    batch = num_envs * cfg.train.horizon
    minibatches = cfg.train.num_envs * cfg.train.horizon // cfg.ppo.minibatch_size
    return apply_overrides(
        cfg, [f"train.num_envs={num_envs}", f"ppo.minibatch_size={batch // minibatches}"]
    )


def stage_env(stage: str) -> str:
    """The preset whose env a stage steps."""
    return "teacher-roa" if stage == "randomized" else "teacher"


if __name__ == "__main__":
    sys.exit(main())
