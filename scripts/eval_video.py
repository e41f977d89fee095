"""An offscreen video of a teacher or a student: third-person view, hand camera inset, overlays.

  python scripts/eval_video.py runs/teacher --out teacher.mp4 --seconds 10
  python scripts/eval_video.py data/student --out student.mp4      # a student directory

Works on the CPU (software OpenGL; see pentapede/camera/gl_backend.py). The env is the one the
checkpoint was trained on (its phase's overrides), plus any ``--env name=value``.
A student drives in closed loop from its pixels; the inset is the frame it sees (its
renderer and size, upscaled) with its predicted ball (yellow cross) and the true one
(green ring) marked on it (student/video.py).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pentapede import cli

PROG = "eval_video.py"


def parse_args(argv=None) -> argparse.Namespace:
    p = cli.Parser(__doc__, prog=PROG)
    p.add_argument(
        "policy_dir",
        help="teacher run directory (checkpoint.msgpack) or student directory (student.msgpack)",
    )
    p.add_argument("--out", required=True, help="output video file (.mp4, mp4v codec)")
    p.add_argument("--seconds", type=float, default=10.0, help="video length, s (default 10)")
    p.add_argument("--seed", type=int, default=0, help="episode seed (default 0)")
    p.add_argument("--width", type=int, default=640, help="frame width, px (default 640)")
    p.add_argument("--height", type=int, default=480, help="frame height, px (default 480)")
    p.add_argument("--inset", type=int, default=0, help="hand-camera inset size, px (0: height/3)")
    p.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="env config override on top of the checkpoint's, e.g. --env occlusion=True",
    )
    p.add_argument(
        "--renderer",
        choices=("gl", "raycam"),
        help="a student's frames: OpenGL or the JAX ray camera (default: the student's config)",
    )
    args = p.parse_args(argv)
    p.need(args.seconds > 0, f"--seconds must be > 0, got {args.seconds}")
    p.need(args.seed >= 0, f"--seed must be >= 0, got {args.seed}")
    p.need(
        args.width >= 16 and args.height >= 16,
        f"--width, --height must be >= 16 px, got {args.width}x{args.height}",
    )
    p.need(
        0 <= args.inset <= min(args.width, args.height),
        f"--inset must be in [0, {min(args.width, args.height)}] px, got {args.inset}",
    )
    folder = Path(args.out).absolute().parent
    p.need(
        folder.is_dir(),
        f"--out {args.out}: the folder {folder} does not exist (OpenCV's writer makes no "
        "folders); make it or choose another --out",
    )
    p.need_output(args.out, "--out")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    from pentapede.config import parse_overrides
    from student.saved_env import check_env_overrides

    try:
        overrides = parse_overrides(args.env)
        check_env_overrides(args.policy_dir, overrides)
    except ValueError as err:  # a bad value, refused before the policy loads
        return cli.refuse(PROG, err)
    except (OSError, RuntimeError) as err:  # a missing or corrupt checkpoint
        return cli.refuse(PROG, err, cli.FAILED)
    import teacher
    from pentapede.camera.video import write_video
    from student import policy as student_lib

    is_student = student_lib.is_student_dir(args.policy_dir)
    try:
        load = student_lib.load_student if is_student else teacher.load_policy
        policy = load(args.policy_dir)
        env = policy.make_env(**overrides)
        policy.check_env(env)
    except (ValueError, KeyError) as err:  # a bad value
        return cli.refuse(PROG, err)
    except (OSError, RuntimeError) as err:  # a missing, corrupt or mismatched checkpoint
        return cli.refuse(PROG, err, cli.FAILED)
    from pentapede import matmul_precision

    with matmul_precision.at(policy.matmul_precision):  # the policy's own physics
        if is_student:
            from student.video import write_student_video

            frames = write_student_video(
                policy, env, args.out, args.inset or None, args.renderer,
                seconds=args.seconds, seed=args.seed, width=args.width, height=args.height,
            )  # fmt: skip
            print(f"eval_video: the student's frames from {args.renderer or policy.renderer}")
        else:
            frames = write_video(
                env,
                policy.policy_fn,
                args.out,
                args.seconds,
                args.seed,
                args.width,
                args.height,
                args.inset or None,
            )
    print(f"eval_video: wrote {frames} frames to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
