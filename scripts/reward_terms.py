"""What a policy's reward is made of, term by term, split by situation.

  python scripts/reward_terms.py data/teacher --preset teacher      # the v2 terms, old policy
  python scripts/reward_terms.py stand --preset teacher --noise-log-std -1.5
  python scripts/reward_terms.py runs/teacher --env ball_speed=1 --json terms.json

POLICY is a teacher run directory, or ``stand`` (the home pose held: the stand a fresh
policy starts from). The env is the policy's own (the phase of its checkpoint), or with
--preset that teacher preset's phase-2 env (its reward terms), plus --env overrides.
Every step of --num-envs envs over --steps policy steps counts (episodes auto-reset),
deterministic actions unless --noise-log-std adds Gaussian noise of std e^X (a PPO
rollout's exploration). Per situation (all; ball out of view; in view < 1 m, 1-1.5 m,
1.5-2.5 m, > 2.5 m from the base, XY; a base or shank within 0.3 m of a trunk): each
term's mean and its share of the summed magnitudes, the penalties' sum, the reward after
``only_positive_rewards``' clip and the share of steps the clip zeroes (no penalty passes a
gradient there). Seed 2000 by default: not a reporting seed.
"""

from __future__ import annotations

import sys

from pentapede import cli

PROG = "reward_terms.py"


def parse_args(argv=None):
    from teacher import presets

    p = cli.Parser(__doc__, prog=PROG)
    p.add_argument("policy", help="a teacher run directory, or 'stand'")
    p.add_argument("--preset", choices=sorted(presets.PRESETS), help="its phase-2 env terms")
    p.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE", help="env overrides")
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--steps", type=int, default=1000, help="policy steps (default: 20 s)")
    p.add_argument("--seed", type=int, default=2000)
    p.add_argument("--noise-log-std", type=float, help="action noise std e^X (default none)")
    p.add_argument("--json", help="write the table here as JSON")
    args = p.parse_args(argv)
    p.need(args.num_envs >= 1, f"--num-envs must be >= 1, got {args.num_envs}")
    p.need(args.steps >= 1, f"--steps must be >= 1, got {args.steps}")
    p.need(args.seed >= 0, f"--seed must be >= 0, got {args.seed}")
    p.need_output(args.json, "--json")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    from pentapede import matmul_precision, provenance, reward_breakdown
    from pentapede.config import parse_overrides
    from teacher import checkpoint, policy, presets
    from teacher.config import phase_env_overrides

    try:
        overrides = parse_overrides(args.env)
        terms = phase_env_overrides(presets.PRESETS[args.preset](), 2) if args.preset else {}
        directory = None if args.policy == "stand" else args.policy
        teacher, env = policy.load_with_env(directory, overrides, base=terms)
    except (ValueError, FileNotFoundError) as e:
        return cli.refuse(PROG, e)
    except checkpoint.CheckpointError as e:
        return cli.refuse(PROG, e, cli.FAILED)

    if teacher is None:
        import jax.numpy as jnp

        home = 0.0 if env.config.action_mode == "offset" else env.home_targets / env._action_scale

        def act_fn(state):
            return jnp.broadcast_to(home, (state.reward.shape[0], env.action_size))
    else:

        def act_fn(state):
            return teacher(state.obs)

    act = reward_breakdown.noisy(act_fn, args.noise_log_std)
    precision = None if teacher is None else teacher.matmul_precision  # as it was trained
    with matmul_precision.at(precision):
        result = reward_breakdown.breakdown(env, act, args.num_envs, args.steps, args.seed)
    result.update(
        matmul_precision=provenance.device(precision)["matmul_precision"],  # stand: the process's
        policy=args.policy,
        preset=args.preset,
        env_overrides=overrides,
        num_envs=args.num_envs,
        steps=args.steps,
        seed=args.seed,
        noise_log_std=args.noise_log_std,
    )
    print(reward_breakdown.format_table(result))
    return cli.write_printed_json(PROG, args.json, result) if args.json else 0


if __name__ == "__main__":
    sys.exit(main())
