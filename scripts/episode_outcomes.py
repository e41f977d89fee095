"""How a teacher's episodes end, and where: the per-episode breakdown of evaluate's episodes.

  python scripts/episode_outcomes.py ../shared/gpu-runs/teacher-v2 --episodes 256 --seed 2000
  python scripts/episode_outcomes.py data/teacher --env tree_contact_ends_episode=false

For each of the seeded episodes (evaluate.py's keys: the same episodes for the same seed)
what ended it (a fall, a tree contact, an arm hit, exploded physics, the time limit near or
far from the ball) and the scene then: XY distance to the ball, the base's clearance from the
nearest trunk, the ball's distance from its nearest trunk, the ball's height, whether a trunk
hides the ball from the camera or stands between the base and the ball. Every alive step is
also binned by the XY distance to the ball (closing speed, in view, tree contacts there) and
by the base's clearance from the nearest trunk. The env is the teacher's own (the phase of its
checkpoint), plus --env overrides. Seed 2000 by default: not a reporting seed.
"""

from __future__ import annotations

import sys

from pentapede import cli

PROG = "episode_outcomes.py"


def parse_args(argv=None):
    p = cli.Parser(__doc__, prog=PROG)
    p.add_argument("policy", help="a teacher run directory")
    p.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE", help="env overrides")
    p.add_argument("--episodes", type=int, default=256)
    p.add_argument("--seed", type=int, default=2000)
    p.add_argument("--json", help="write the tables here as JSON")
    args = p.parse_args(argv)
    p.need(args.episodes >= 1, f"--episodes must be >= 1, got {args.episodes}")
    p.need(args.seed >= 0, f"--seed must be >= 0, got {args.seed}")
    p.need_output(args.json, "--json")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    from pentapede import episode_outcomes, matmul_precision
    from pentapede.config import parse_overrides
    from teacher import checkpoint, policy

    try:
        overrides = parse_overrides(args.env)
        teacher, env = policy.load_with_env(args.policy, overrides)
    except (ValueError, FileNotFoundError) as e:
        return cli.refuse(PROG, e)
    except checkpoint.CheckpointError as e:
        return cli.refuse(PROG, e, cli.FAILED)

    with matmul_precision.at(teacher.matmul_precision):  # as it was trained
        raw = episode_outcomes.outcomes(
            env, lambda state: teacher(state.obs), args.episodes, args.seed
        )
    table = episode_outcomes.summarize(raw, env.config.ctrl_dt)
    table.update(
        policy=args.policy,
        env_overrides=overrides,
        seed=args.seed,
        matmul_precision=teacher.matmul_precision,
    )
    print(episode_outcomes.format_tables(table))
    return cli.write_printed_json(PROG, args.json, table) if args.json else 0


if __name__ == "__main__":
    sys.exit(main())
