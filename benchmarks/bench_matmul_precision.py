"""What the GPU's default float32 matmuls do to the physics and to a policy's evaluation, side
by side in one process (what full float32 costs: bench_env_costs.py --precisions).

  python benchmarks/bench_matmul_precision.py data/experiments/open-eih/1 --json out.json

On Ampere and later GPUs (the H100, the H200) XLA runs a float32 dot at JAX's default
precision in TF32 (a 10-bit mantissa); `jax.default_matmul_precision("highest")` makes it
float32 (MuJoCo Playground's note on its issue 86). For each precision of --precisions,
every program below is traced inside `jax.default_matmul_precision(p)`:
  accuracy  the accelerations (qacc) of mjx.forward at --states states of the policy's own
            episodes against C MuJoCo's mj_forward in float64 at the same states: the
            relative error |qacc - qacc_ref| / |qacc_ref| per state, its percentiles, the
            states over 1 % and their contacts (and how often C's solver stopped at the
            model's iteration cap: an unconverged solve's answer depends on the arithmetic)
  eval      the policy on --episodes held-out episodes of seed --seed (pentapede.evaluation,
            as the comparison table evaluates): return, in view, XY, falls; --repeats N
            runs it N times (one compiled program), and says whether they agree to the bit
            (XLA's GPU scatters and reductions need not)
With ``--ops default,deterministic`` every program is also compiled with XLA's deterministic
GPU ops (pentapede/deterministic_ops.py, a compile option of each program), in rows named
``PRECISION+deterministic``: whether TF32, or the order of the GPU's sums, moves the episodes.
On a CPU every precision is the same program (XLA's CPU dots are float32 whatever the
setting): the rows then differ only by noise, and show the float32 figures.
The cost of each precision, the stages of the env step timed side by side:
  python benchmarks/bench_env_costs.py --num-envs 8192 --stages env --precisions default,highest
"""

from __future__ import annotations

import json
import os
import sys
import time

import jax
import mujoco
import numpy as np

import pentapede
import teacher
from pentapede import cli, deterministic_ops, evaluation, provenance
from pentapede.matmul_precision import MATMUL_PRECISIONS
from pentapede.quiet_mjx import mjx
from teacher import checkpoint

PROG = "bench_matmul_precision.py"
EVAL_KEYS = (
    "return",
    "in_view",
    "xy_distance",
    "fall_rate",
    "tree_collision_rate",
    "nan_reset_rate",
)


def episode_states(policy, env, count: int, steps: int, seed: int) -> mjx.Data:
    """`count` states of the policy's episodes (full precision): `count` envs after
    `steps` control steps of seed `seed`, stacked."""
    vec = pentapede.VecEnv(env, count)
    arrays = (policy.params, policy.obs_stats)

    def run(key):
        def body(state, _):
            return vec.step(state, policy.apply_fn(*arrays, state.obs)), None

        return jax.lax.scan(body, vec.reset(key), None, length=steps)[0].data

    with jax.default_matmul_precision("highest"):
        return jax.jit(run)(jax.random.PRNGKey(seed))


def reference(mj_model: mujoco.MjModel, states: mjx.Data) -> dict:
    """C MuJoCo's mj_forward (float64) at each state (positions, velocities, controls, mocaps
    and the solver's warm start, as MJX had them): its qacc, contact count and solver
    iterations."""
    data = mujoco.MjData(mj_model)
    fields = ("qpos", "qvel", "ctrl", "mocap_pos", "mocap_quat", "qacc_warmstart")
    host = [np.asarray(getattr(states, f)) for f in fields]
    out = {"qacc": [], "contacts": [], "iterations": []}
    for values in zip(*host, strict=True):
        for name, value in zip(fields, values, strict=True):
            getattr(data, name)[:] = value
        mujoco.mj_forward(mj_model, data)
        out["qacc"].append(data.qacc.copy())
        out["contacts"].append(data.ncon)
        out["iterations"].append(int(data.solver_niter[0]))
    return {k: np.asarray(v) for k, v in out.items()}


def accuracy(env, states: mjx.Data, ref: dict, precision: str, ops: str) -> dict:
    """mjx.forward's qacc at `precision` and `ops` against the float64 reference, per state;
    the reference's contacts on the states that err by over 1 % and on the others."""
    with jax.default_matmul_precision(precision):
        forward = deterministic_ops.jit(jax.vmap(lambda d: mjx.forward(env.mjx_model, d).qacc), ops)
        qacc = np.asarray(forward(states), np.float64)
    norm = np.maximum(np.linalg.norm(ref["qacc"], axis=1), 1e-9)
    err = np.linalg.norm(qacc - ref["qacc"], axis=1) / norm
    far = err > 0.01
    return {
        "states": len(err),
        **{f"qacc_rel_error_p{q}": float(np.percentile(err, q)) for q in (50, 80, 90, 99)},
        "states_over_1pc": int(far.sum()),
        "contacts_over_1pc": float(ref["contacts"][far].mean()) if far.any() else None,
        "contacts_others": float(ref["contacts"][~far].mean()) if (~far).any() else None,
    }


def evaluate(policy, env, act_fn, precision: str, ops: str, episodes: int, seed: int) -> dict:
    """The eval row; ``act_fn(state, arrays)``, one object for every call, so that a repeat
    of a row runs the program its first call compiled."""
    arrays = (policy.params, policy.obs_stats)
    with jax.default_matmul_precision(precision):
        t0 = time.perf_counter()
        metrics = evaluation.evaluate(env, act_fn, episodes, seed, params=arrays, ops=ops)
    out = {k: metrics[k] for k in EVAL_KEYS}
    out.update(episodes=episodes, seed=seed, wall_s=time.perf_counter() - t0)
    return out


def main(argv=None) -> int:
    ap = cli.Parser(__doc__, prog=PROG)
    ap.add_argument("policy_dir", help="a teacher's run or shipped directory")
    ap.add_argument("--precisions", default="default,highest", help=f"of {MATMUL_PRECISIONS}")
    ap.add_argument("--ops", default="default", help=f"XLA's GPU ops, of {deterministic_ops.OPS}")
    ap.add_argument("--states", type=int, default=256, help="states for the accuracy rows")
    ap.add_argument("--state-steps", type=int, default=200, help="control steps into episodes")
    ap.add_argument("--episodes", type=int, default=256, help="0: no evaluation rows")
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=1, help="evaluations per precision")
    ap.add_argument("--json", help="write the figures here (after every part)")
    args = ap.parse_args(argv)
    precisions = ap.need_names(args.precisions, MATMUL_PRECISIONS, "--precisions")
    ops_list = ap.need_names(args.ops, deterministic_ops.OPS, "--ops")
    for name in ("states", "state_steps"):
        value = getattr(args, name)
        ap.need(value >= 1, f"--{name.replace('_', '-')} must be >= 1, got {value}")
    ap.need(args.episodes >= 0, f"--episodes must be >= 0, got {args.episodes}")
    ap.need(args.repeats >= 1, f"--repeats must be >= 1, got {args.repeats}")
    ap.need_output(args.json, "--json")
    try:
        policy = teacher.load_policy(args.policy_dir)
    except (OSError, ValueError, checkpoint.CheckpointError) as e:
        return cli.refuse(PROG, e)
    env = policy.make_env()
    policy.check_env(env)
    out = {**provenance.device(), "policy_dir": args.policy_dir, "precisions": {}}
    out["xla_flags"] = os.environ.get("XLA_FLAGS", "")
    cases = [(p, o) for o in ops_list for p in precisions]
    names = {case: deterministic_ops.named(*case) for case in cases}  # precision[+ops]
    rows = {case: out["precisions"].setdefault(names[case], {}) for case in cases}

    def write():
        if args.json:
            with open(args.json, "w") as f:
                json.dump(out, f, indent=1)

    print(f"device: {out['device']}; {args.policy_dir}", flush=True)
    states = episode_states(policy, env, args.states, args.state_steps, args.seed + 1)
    ref = reference(env.mj_model, states)
    cap = env.mj_model.opt.iterations
    at_cap = int((ref["iterations"] >= cap).sum())
    out["reference"] = {"solver_iterations_cap": cap, "states_at_cap": at_cap}
    print(
        f"  C MuJoCo's solver stopped at its {cap} iterations in {at_cap} of {args.states} states"
    )
    for case in cases:
        rows[case]["accuracy"] = accuracy(env, states, ref, *case)
        a = rows[case]["accuracy"]
        print(
            f"  {names[case]:22s} qacc vs C MuJoCo (float64): median "
            f"{a['qacc_rel_error_p50']:.2e}, p90 {a['qacc_rel_error_p90']:.2e}, p99 "
            f"{a['qacc_rel_error_p99']:.2e}; over 1 % in {a['states_over_1pc']} of "
            f"{a['states']} states",
            flush=True,
        )
    write()

    def act_fn(state, arrays):
        return policy.apply_fn(*arrays, state.obs)

    for case in cases if args.episodes else ():
        row, name = rows[case], names[case]
        for i in range(args.repeats):
            e = evaluate(policy, env, act_fn, *case, args.episodes, args.seed)
            row.setdefault("eval", e)  # the first
            repeats = row.setdefault("eval_repeats", [])
            repeats.append(e)
            row["repeats_identical"] = all(
                [r[k] for k in EVAL_KEYS] == [e[k] for k in EVAL_KEYS] for r in repeats
            )
            xy = "-" if e["xy_distance"] is None else f"{e['xy_distance']:.2f} m"
            print(
                f"  {name:22s} eval {i + 1}: return {e['return']:.3f}, in view {e['in_view']:.4f}, "
                f"XY {xy}, falls {e['fall_rate']:.4f}, NaN resets {e['nan_reset_rate']:.4f} "
                f"({e['episodes']} episodes, seed {e['seed']}, {e['wall_s']:.0f} s)",
                flush=True,
            )
            write()
        if args.repeats > 1:
            print(f"  {name:22s} {args.repeats} evaluations identical: {row['repeats_identical']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
