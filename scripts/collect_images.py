"""Collect hand-camera images with a teacher driving: shards + manifest.json in --out.

  python scripts/collect_images.py runs/teacher --out data/images --num-shards 8 \\
      --num-envs 256 --steps-per-shard 1000 --render-every 5 --action-noise 0.1

  python scripts/collect_images.py runs/teacher --out data/images_v2 --renderer raycam \\
      --randomization training --env occlusion=true      # student v2's frames

Each frame keeps the ball's pixels in it (the ray camera's segmentation of the same state):
the student's labels come from its picture (student/ball_labels.py). --renderer gl (the
default) draws the frames with MuJoCo's OpenGL renderer on the host; raycam with the ray
camera inside the jitted rollout, with --randomization (pentapede/camera/randomization.py)
drawn per env at each episode's start. Re-running the same command resumes: finished
shards (checked by sha256) are kept, the rest are collected again from their own seeds;
a larger --num-shards extends the dataset. ``--verify DIR`` only checks an existing dataset.
"""

from __future__ import annotations

import argparse
import sys

from pentapede import cli

PROG = "collect_images.py"


def parse_args(argv=None) -> argparse.Namespace:
    from student.collect_config import CollectConfig

    d = CollectConfig()
    p = cli.Parser(__doc__, prog=PROG)
    p.add_argument("policy_dir", nargs="?", help="teacher run directory (checkpoint.msgpack)")
    p.add_argument("--out", help="dataset directory")
    p.add_argument("--verify", metavar="DIR", help="verify the dataset in DIR and exit")
    p.add_argument("--num-shards", type=int, default=d.num_shards)
    p.add_argument("--num-envs", type=int, default=d.num_envs)
    p.add_argument("--steps-per-shard", type=int, default=d.steps_per_shard)
    p.add_argument("--render-every", type=int, default=d.render_every)
    p.add_argument("--warmup-steps", type=int, default=d.warmup_steps)
    p.add_argument("--action-noise", type=float, default=d.action_noise)
    p.add_argument("--width", type=int, default=d.width)
    p.add_argument("--height", type=int, default=d.height)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument(
        "--workers",
        type=int,
        default=d.workers,
        help="render processes (0: 1 on a GPU host, all cores on a CPU)",
    )
    p.add_argument("--renderer", choices=("gl", "raycam"), default=d.renderer)
    p.add_argument(
        "--randomization",
        choices=("none", "training", "visual-shift"),
        default=d.randomization,
        help="raycam: image randomization (default none)",
    )
    p.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="env override on top of the checkpoint's, e.g. --env occlusion=True",
    )
    args = p.parse_args(argv)
    p.need(
        bool(args.verify or (args.policy_dir and args.out)),
        "give POLICY_DIR and --out (or --verify DIR)",
    )
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    from student import dataset

    if args.verify:
        try:
            manifest = dataset.verify(args.verify)
        except dataset.DatasetError as err:
            return cli.refuse(PROG, err, cli.FAILED)
        print(
            f"collect_images: {args.verify}: {manifest['total_frames']} frames in "
            f"{len(manifest['shards'])} shard(s), all checksums good"
        )
        return 0

    from pentapede.config import parse_overrides
    from student.collect_config import CollectConfig

    try:  # the arguments first, before JAX and MJX load
        cfg = CollectConfig(
            num_shards=args.num_shards,
            num_envs=args.num_envs,
            steps_per_shard=args.steps_per_shard,
            render_every=args.render_every,
            warmup_steps=args.warmup_steps,
            action_noise=args.action_noise,
            width=args.width,
            height=args.height,
            seed=args.seed,
            workers=args.workers,
            renderer=args.renderer,
            randomization=args.randomization,
        )
        env_overrides = parse_overrides(args.env)
        cli.check_output_dir(args.out)
        held = cli.holds(args.out)  # an image dataset goes on; anything else stays as it is
        if held in cli.MARKERS.values() and held != cli.MARKERS["manifest.json"]:
            raise cli.OutputError(f"--out {args.out} holds {held}, not images; choose another")
    except ValueError as err:  # a bad value (cli.OutputError is one)
        return cli.refuse(PROG, err)

    from student.saved_env import check_env_overrides

    try:
        overrides = check_env_overrides(args.policy_dir, env_overrides)
        import teacher
        from student.collect import Collector, checkpoint_hash, collect, precision_for

        policy = teacher.load_policy(args.policy_dir)
        env = policy.make_env(**overrides)
        policy.check_env(env)
    except (ValueError, KeyError) as err:  # a bad value
        return cli.refuse(PROG, err)
    except (OSError, RuntimeError) as err:  # a missing, corrupt or mismatched checkpoint
        return cli.refuse(PROG, err, cli.FAILED)
    precision = precision_for(args.out, policy.matmul_precision)  # a resume keeps its own
    collector = Collector(env, policy.policy_fn, cfg, precision)
    try:
        manifest = collect(
            args.out, collector, checkpoint_hash(args.policy_dir), overrides, args.policy_dir
        )
    except dataset.DatasetError as err:
        return cli.refuse(PROG, err, cli.FAILED)
    except OSError as err:
        if not cli.disk_fault(err):
            raise
        again = "run the same command again: the finished shards are kept"
        return cli.refuse(PROG, cli.write_fault(args.out, err, again), cli.FAILED)
    print(
        f"collect_images: {manifest['total_frames']} frames in {len(manifest['shards'])} "
        f"shard(s) in {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
