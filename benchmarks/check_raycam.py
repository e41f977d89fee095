"""Check the ray camera against MuJoCo's OpenGL renderer on random posed states.

  python benchmarks/check_raycam.py --states 300 --size 64 --json raycam_check.json

For each state (random heading and arm joints, a random forest, the ball in or near
the view, a tree across the line of sight in every other state) it draws the hand
camera with ``pentapede.camera.ray_camera.RayCamera`` and with ``mujoco.Renderer`` (EGL or
OSMesa, the project's render flags) and reports: the fraction of pixels whose geom
id agrees with MuJoCo's segmentation image, the mean |RGB difference| (0-255),
whether the ball's visible pixels agree with the env's ``alpha`` (occlusion on; where
they differ, why: ``camera.crosscheck.ball_agrees``), and whether the student's picture label
(at least ``student.ball_labels.MIN_BALL_PIXELS`` ball pixels) is the same counted in
either segmentation. Exit status 1 if a ball verdict is "disagree", the mean agreement
is below 98 %, or the picture labels differ in more than 2 % of the states showing the ball.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from pentapede import cli

PROG = "check_raycam.py"


def parse_args(argv=None) -> argparse.Namespace:
    p = cli.Parser(__doc__, prog=PROG)
    p.add_argument("--states", type=int, default=300, help="random states (default 300)")
    p.add_argument("--size", type=int, default=64, help="square image size, px (default 64)")
    p.add_argument("--seed", type=int, default=0, help="seed of the states (default 0)")
    p.add_argument("--json", default=None, help="write the summary and per-state figures here")
    args = p.parse_args(argv)
    p.need(args.states >= 1, f"--states must be >= 1, got {args.states}")
    p.need(args.size >= 8, f"--size must be >= 8 px, got {args.size}")
    p.need_output(args.json, "--json")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    import numpy as np

    import pentapede
    from pentapede.camera import crosscheck, gl_backend, settings
    from pentapede.camera.ray_camera import RayCamera
    from student.ball_labels import MIN_BALL_PIXELS

    env = pentapede.make_env(obstacles=True, occlusion=True)
    ref_model = settings.render_model(env.mj_model, args.size, args.size)
    camera = RayCamera(ref_model, args.size, args.size)
    states = crosscheck.random_states(env.mj_model, np.random.default_rng(args.seed), args.states)
    start = time.perf_counter()
    result = crosscheck.compare(env, camera, states)
    seconds = time.perf_counter() - start
    agreement = result["agreement"]
    print(
        f"{gl_backend.describe()}; {args.states} states, {args.size}x{args.size}, {seconds:.0f} s"
    )
    share = 100 * np.mean(agreement >= 0.98)
    print(
        f"segmentation agreement: mean {100 * agreement.mean():.2f} %, "
        f"min {100 * agreement.min():.2f} %, states >= 98 %: {share:.1f} %"
    )
    print(f"mean |RGB difference|: {result['colour_diff_mean']:.2f} / 255")
    print(f"ball pixels vs alpha: {result['ball_counts']}")
    ours, theirs = result["ball_pixels"], result["gl_ball_pixels"]
    shown = (ours > 0) | (theirs > 0)
    differ = int(np.sum((ours >= MIN_BALL_PIXELS) != (theirs >= MIN_BALL_PIXELS)))
    gap = np.abs(ours - theirs)
    print(
        f"picture labels (>= {MIN_BALL_PIXELS} ball pixels), ray camera vs GL: differ in {differ} "
        f"of {int(shown.sum())} states showing the ball; ball pixel counts differ by up to "
        f"{int(gap.max())} px ({gap[shown].mean() if shown.any() else 0:.2f} on average)"
    )
    if args.json:
        out = {
            "states": args.states,
            "size": args.size,
            "seed": args.seed,
            "gl": gl_backend.describe(),
            "agreement_mean": result["agreement_mean"],
            "agreement_min": result["agreement_min"],
            "colour_diff_mean": result["colour_diff_mean"],
            "ball_counts": result["ball_counts"],
            "agreement": result["agreement"].tolist(),
            "colour_diff": result["colour_diff"].tolist(),
            "ball": result["ball"],
            **{
                k: result[k].tolist()
                for k in ("ball_pixels", "gl_ball_pixels", "ball_distance", "alpha")
            },
        }
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    ok = "disagree" not in result["ball_counts"] and agreement.mean() >= 0.98
    return 0 if ok and differ <= 0.02 * max(int(shown.sum()), 1) else 1


if __name__ == "__main__":
    sys.exit(main())
