"""Evaluate a trained policy on N seeded episodes and write the metrics as JSON.

  python scripts/evaluate.py data/teacher --episodes 256 --seed 1000 --json eval.json
  python scripts/evaluate.py data/teacher --env moving_ball=false   # a variant it can drive
  python scripts/evaluate.py data/student --episodes 256 --workers 0   # a vision student

The episodes run batched, each once to its end; seeds >= 1000 are never used in
training (held out); choose checkpoints and scales on another seed (2000). Keys: return,
in_view, xy_distance (m, after the first 5 s), direction_error (rad); safety: fall_rate,
tree_collision_rate (any robot part, any substep), arm_hit_rate, arm_hits_per_episode;
gait: joint_speed_mean / _p99 / _max (leg joints, rad/s), joint_speed_within_limit (share
of steps with every leg joint within ANYdrive's 7.5 rad/s), torque_limit_share (leg joint-
substeps at the motor's torque bound), mechanical_power (W, legs), action_rate.

A teacher's episodes run at its own training's float32 matmul precision
(train.matmul_precision: float32 for new runs, JAX's default for runs saved before the field,
which a GPU computes in TF32); a student's at its dataset's, the teacher's that drove it;
``--matmul-precision`` sets another. The episodes' programs are compiled with XLA's
deterministic GPU ops (pentapede/deterministic_ops.py), so that an evaluation on a GPU
repeats itself: with XLA's own ops one compiled TF32 evaluation gave 42, 15 and 47 falls of
256 in three runs on an H100, with deterministic ones the same figures three times
(docs/BENCHMARKS.md). Their dots then compute near float32, not TF32, at the default matmul
precision too (measured on an H200), so only ``--gpu-ops default`` runs a policy at TF32.
A student's own network and renderer are compiled apart, on XLA's own
ops. ``--gpu-ops default`` takes XLA's own, as the comparison table's evaluations ran. The
JSON names them (``gpu_ops``).

An ROA teacher (``--preset teacher-roa``, teacher/roa.py) acts on a latent of its dynamics:
``--latent oracle`` (the default) takes it from the encoder of the privileged extrinsics,
``--latent adapted`` from the adaptation module's reading of the proprioception history,
which is what a robot can run.

A student directory (it holds student.msgpack) is evaluated in closed loop: the hand
camera is rendered every step (--workers processes; --renderer gl or raycam, default the
student's own; --image-randomization training or visual-shift: the ray camera's looks
drawn per episode from --seed, visual-shift outside the training ranges), the student acts
on the pixels and obs["state"], and its ball head is scored against its own picture
(student/ball_labels.py): ball_in_picture (share of steps whose frame shows the ball),
ball_position_rmse (m, its image-predicted ball - base against the truth, on steps with
the ball in the picture; also in camera-ball distance bins < 1 m, 1-2 m, > 2 m) and
ball_alpha_accuracy. in_view stays eq. 1 (the teacher's alpha). Every JSON carries a
provenance block: commit, model hash, renderer, checkpoint sha256, label definitions, and the
device with its float32 matmul precision.

Reference figures of a shipped policy (what CI checks it against, tests/test_shipped.py):

  python scripts/evaluate.py data/teacher --episodes 32 --seed 7 --env episode_seconds=10 \\
      --reference --force  # writes data/teacher/reference.json
  python scripts/evaluate.py data/teacher --check-reference   # exit 1 if it fell below

A reference records the model hash of the robot it was measured on; --check-reference
refuses one recorded on another model before it runs anything.

A reference is the mean over at least 32 episodes of at least 5 s, and each tolerance is 3
standard errors of the difference of two such means (per-episode std x sqrt(2 / N)): on
another machine the same seeds play out as fresh episodes (the float rounding of another
CPU's code moves a chaotic rollout), so a re-evaluation more than that worse than the
reference is not a fresh draw but a policy that got worse. It holds the return and in view
(at most that much lower) and the falls, tree contacts and arm hits (share of episodes: at
most that much higher, a binomial error, at least 2 episodes of the N). It is written
atomically, and an existing one is replaced only with --force.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from pentapede import cli, deterministic_ops, matmul_precision
from pentapede import reference as reference_lib
from pentapede.reference import MIN_REFERENCE_EPISODES, REFERENCE

# Why a printed metric has no value (JSON null), each in its own words.
NO_VALUE = {
    "xy_distance": "no episode lasted 5 s",
    "ball_position_rmse": "the ball was never in the picture",
}
PROG = "evaluate.py"
TASK_KEYS = ("return", "in_view", "xy_distance", "direction_error")
SAFETY_KEYS = ("fall_rate", "tree_collision_rate", "arm_hit_rate", "arm_hits_per_episode")
GAIT_KEYS = (
    "joint_speed_mean",
    "joint_speed_p99",
    "joint_speed_max",
    "joint_speed_within_limit",
    "torque_limit_share",
    "mechanical_power",
    "action_rate",
)


def parse_args(argv=None):
    p = cli.Parser(__doc__, prog=PROG)
    p.add_argument(
        "policy_dir",
        help="a teacher run directory (checkpoint.msgpack + config.json) or a student's "
        "(student.msgpack + config.json)",
    )
    p.add_argument("--episodes", type=int, help="default 256")
    p.add_argument("--seed", type=int, help="default 1000")
    p.add_argument("--json", help="write the metrics here")
    p.add_argument(
        "--latent",
        choices=("oracle", "adapted"),
        default="oracle",
        help="an ROA teacher's latent: the encoder's (privileged) or the adaptation module's",
    )
    p.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE", help="env overrides")
    p.add_argument(
        "--workers",
        type=int,
        default=0,
        help="student only: render processes (0: 1 on a GPU host, all cores on a CPU)",
    )
    p.add_argument(
        "--renderer",
        choices=("gl", "raycam"),
        help="student only: what draws its frames (default: its config's)",
    )
    p.add_argument(
        "--image-randomization",
        default="none",
        choices=("none", "training", "visual-shift"),
        help="student on the ray camera only: looks drawn per episode from --seed "
        "(pentapede/camera/randomization.py; visual-shift: outside the training ranges)",
    )
    p.add_argument(
        "--matmul-precision",
        choices=matmul_precision.MATMUL_PRECISIONS,
        help="JAX's float32 matmul precision of the episodes (default: a teacher's own "
        "train.matmul_precision; a student's, its dataset's; a student saved before it named "
        "one: JAX_DEFAULT_MATMUL_PRECISION, else 'default', which a GPU computes in TF32)",
    )
    p.add_argument(
        "--gpu-ops",
        choices=deterministic_ops.OPS,
        help="XLA's GPU ops of the episodes (default deterministic: an evaluation repeats to "
        "the bit; 'default': XLA's own, faster; a CPU repeats either way)",
    )
    p.add_argument(
        "--reference",
        action="store_true",
        help=f"write POLICY_DIR/{REFERENCE} (see above)",
    )
    p.add_argument("--force", action="store_true", help=f"--reference: replace a {REFERENCE}")
    p.add_argument(
        "--check-reference",
        action="store_true",
        help=f"re-evaluate as POLICY_DIR/{REFERENCE} says; exit 1 if below its tolerance",
    )
    args = p.parse_args(argv)
    if args.check_reference:  # the reference says how to evaluate: nothing else may
        given = [
            flag
            for flag, value in (
                ("--episodes", args.episodes),
                ("--seed", args.seed),
                ("--json", args.json),
                ("--env", args.env or None),
                ("--latent", None if args.latent == "oracle" else args.latent),
                ("--renderer", args.renderer),
                ("--image-randomization", None if args.image_randomization == "none" else 1),
                ("--matmul-precision", args.matmul_precision),
                ("--gpu-ops", args.gpu_ops),
            )
            if value is not None
        ]
        p.need(not given, f"--check-reference evaluates as the reference says; leave out {given}")
    args.episodes = 256 if args.episodes is None else args.episodes
    args.seed = 1000 if args.seed is None else args.seed
    args.gpu_ops = args.gpu_ops or deterministic_ops.EVALUATION
    p.need(args.episodes >= 1, f"--episodes must be >= 1, got {args.episodes}")
    p.need(args.seed >= 0, f"--seed must be >= 0, got {args.seed}")
    p.need(args.workers >= 0, f"--workers must be >= 0, got {args.workers}")
    p.need(not (args.reference and args.check_reference), "--reference or --check-reference")
    p.need_output(args.json, "--json")
    if args.reference:
        target = Path(args.policy_dir) / REFERENCE
        p.need_output(target, "--reference")
        p.need(
            args.episodes >= MIN_REFERENCE_EPISODES,
            f"--reference needs --episodes >= {MIN_REFERENCE_EPISODES} (a mean that another "
            f"machine's fresh episodes can be held to), got {args.episodes}",
        )
        p.need(
            args.force or not target.exists(),
            f"{target} exists (CI holds the policy to it): pass --force to record it again",
        )
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.check_reference:
        return check_reference(args.policy_dir, workers=args.workers)
    from pentapede.config import parse_overrides

    try:
        overrides = parse_overrides(args.env)
        loaded = load(args.policy_dir, overrides, args.latent)
    except (ValueError, FileNotFoundError) as e:
        return cli.refuse(PROG, e)
    except RuntimeError as e:  # a missing, corrupt or mismatched checkpoint
        return cli.refuse(PROG, e, cli.FAILED)
    frames = {"renderer": args.renderer, "randomization": args.image_randomization}
    if loaded[1] == "teacher" and (args.renderer or args.image_randomization != "none"):
        return cli.refuse(PROG, "--renderer and --image-randomization are a student's options")
    if args.image_randomization != "none" and (args.renderer or loaded[2].renderer) != "raycam":
        return cli.refuse(PROG, "--image-randomization needs the ray camera: add --renderer raycam")
    from pentapede.evaluation import SETTLE_SECONDS

    seconds = loaded[3].config.episode_seconds
    if args.reference and seconds < SETTLE_SECONDS:
        return cli.refuse(
            PROG,
            f"--reference needs episodes of >= {SETTLE_SECONDS:g} s (xy_distance counts "
            f"after {SETTLE_SECONDS:g} s), got episode_seconds={seconds:g}",
        )
    metrics = run(
        loaded,
        args.episodes,
        args.seed,
        overrides,
        args.workers,
        frames=frames,
        precision=args.matmul_precision,
        ops=args.gpu_ops,
    )
    if args.json:
        if cli.write_printed_json(PROG, args.json, metrics):
            return cli.FAILED
        say(f"wrote {args.json}")
    if args.reference:
        drawn = {"renderer": None, "randomization": None}  # a teacher sees no frames
        if loaded[1] == "student":  # what the check draws its frames with again
            drawn = {**frames, "renderer": args.renderer or loaded[2].renderer}
        argv = sys.argv[1:] if argv is None else list(argv)
        path = reference_lib.record(
            args.policy_dir,
            metrics,
            args.episodes,
            drawn,
            _given_env(argv),
            "python scripts/evaluate.py " + " ".join(argv),
        )
        say(f"wrote {path}")
    return 0


def say(line: str) -> None:
    print(line, flush=True)


def load(policy_dir, overrides: dict, latent: str = "oracle") -> tuple:
    """(policy_dir, kind, policy, env) of a teacher or student directory, the env checked
    (from the saved config, before anything is built); ``latent``: an ROA teacher's."""
    from student.saved_env import check_env_overrides

    check_env_overrides(policy_dir, overrides)
    from student import policy as student_policy

    if student_policy.is_student_dir(policy_dir):
        if latent != "oracle":
            raise ValueError(f"--latent {latent}: {policy_dir} is a student (it has no latent)")
        policy = student_policy.load_student(policy_dir)
        kind = "student"
    else:
        import teacher

        policy = teacher.load_policy(policy_dir, latent=latent)
        kind = "teacher"
    env = policy.make_env(**overrides)
    policy.check_env(env)
    return policy_dir, kind, policy, env


def run(
    loaded: tuple,
    episodes: int,
    seed: int,
    overrides: dict,
    workers=0,
    log_fn=say,
    frames=None,
    precision: str | None = None,
    ops: str = deterministic_ops.EVALUATION,
) -> dict:
    """The metrics of ``episodes`` seeded episodes of a `load`-ed policy, printed; ``frames``:
    a student's renderer and image randomization (``main``'s); ``precision``: JAX's float32
    matmul precision of the episodes (None: the policy's own, ``policy.matmul_precision``);
    ``ops``: XLA's GPU ops of their programs (``pentapede.deterministic_ops``)."""
    from pentapede import evaluation

    policy_dir, kind, policy, env = loaded
    precision = precision or policy.matmul_precision
    t0 = time.perf_counter()
    keys = (*TASK_KEYS, *SAFETY_KEYS, *GAIT_KEYS)
    with matmul_precision.at(precision):  # its provenance names it
        if kind == "teacher":
            log_fn(f"evaluating {policy_dir} on {episodes} episodes (seed {seed})")
            metrics = evaluation.evaluate(env, lambda s: policy(s.obs), episodes, seed, ops=ops)
            metrics.update(policy="teacher", latent=policy.latent)
        else:
            frames = frames or {}
            metrics = _evaluate_student(
                policy, env, episodes, seed, workers, policy_dir, log_fn, ops, **frames
            )
            keys += ("ball_in_picture", "ball_position_rmse", "ball_alpha_accuracy")
        metrics.update(
            policy_dir=str(Path(policy_dir)),
            seed=seed,
            env=dict(policy.env_overrides, **overrides),
            wall_seconds=time.perf_counter() - t0,
            provenance=provenance_of(loaded, metrics),
        )
    for key in keys:
        log_fn(metric_line(key, metrics[key]))
    return metrics


def metric_line(key: str, value: float | None) -> str:
    """One printed metric: its value, or why it has none."""
    return f"  {key:24s} {f'n/a ({NO_VALUE[key]})' if value is None else f'{value:.4f}'}"


def _evaluate_student(
    student,
    env,
    episodes,
    seed,
    workers,
    policy_dir,
    log_fn,
    ops,
    renderer=None,
    randomization="none",
) -> dict:
    """Closed-loop evaluation of a vision student: render, act, score the ball head."""
    from pentapede import evaluation
    from pentapede.camera.gl_renderer import default_workers
    from student.closed_loop import ClosedLoopStudent

    workers = workers or default_workers()
    log_fn(
        f"evaluating student {policy_dir} on {episodes} episodes (seed {seed}), "
        f"rendering {student.network.image_height}x{student.network.image_width} with "
        f"{workers} worker(s)"
    )
    t0 = time.perf_counter()
    every = max(1, env.config.episode_steps // 10)

    def progress(t, horizon):
        if t % every == 0 or t == horizon:
            log_fn(f"  step {t}/{horizon} ({time.perf_counter() - t0:.0f} s)")

    frames = student.make_renderer(env, workers, renderer, randomization, seed)
    actor = ClosedLoopStudent(student, env, workers, frames, randomization)
    try:
        metrics = evaluation.evaluate(
            env,
            actor,
            episodes,
            seed,
            jittable=False,
            progress_fn=progress,
            observer=actor,
            ops=ops,
        )
    finally:
        frames.close()
    metrics.update(policy="student", workers=workers)  # pixels differ by worker count, a little
    return metrics


def provenance_of(loaded: tuple, metrics: dict) -> dict:
    """What an evaluation of a `load`-ed policy was measured on (``pentapede.provenance``): a
    student's renderer and picture labels from its metrics (``ClosedLoopStudent.summary``)."""
    from pentapede import provenance

    policy_dir, _, _, env = loaded
    renderer = metrics.pop("renderer", None)
    labels = metrics.pop("labels", None)
    return provenance.describe(env.mj_model, provenance.params_sha256(policy_dir), renderer, labels)


def _given_env(argv: list[str]) -> dict:
    """The --env overrides of a command line (on top of the policy's own)."""
    from pentapede.config import parse_overrides

    items, taking = [], False
    for arg in argv:
        if arg.startswith("--"):
            taking = arg == "--env"
        elif taking:
            items.append(arg)
    return parse_overrides(items)


def check_reference(policy_dir, workers: int = 0, log_fn=say) -> int:
    """Re-evaluate ``policy_dir`` as its reference.json says (its render workers too); 0 if
    within tolerance, else 1 with one line that says what fell. A reference recorded on
    another robot model (its model hash) is refused before anything runs."""
    from pentapede import provenance

    try:
        if Path(policy_dir).is_dir():
            load(policy_dir, {})  # a corrupt checkpoint is named as one, before the reference
        reference = reference_lib.read(policy_dir)
        overrides = reference["env_overrides"]
        loaded = load(policy_dir, overrides)
    except (ValueError, KeyError, RuntimeError) as e:  # JSONDecodeError is a ValueError
        return cli.refuse(PROG, e, cli.FAILED)
    path = Path(policy_dir) / REFERENCE
    now = provenance.model_hash(loaded[3].mj_model)
    recorded = {reference.get("model_hash"), reference.get("provenance", {}).get("model_hash")}
    if recorded != {now}:  # both copies: the top level's and the provenance block's
        return cli.refuse(
            PROG,
            f"{path} was recorded on another robot model (model hash "
            f"{' and '.join(sorted(map(str, recorded)))}, now {now}); record it again: "
            f"{reference['command']}",
            cli.FAILED,
        )
    frames = reference.get("frames")
    if frames is None:
        again = f"record it again: {reference['command']}"
        return cli.refuse(PROG, f"{path} does not say what drew its frames; {again}", cli.FAILED)
    if loaded[1] == "student" and frames["renderer"] != loaded[2].renderer:
        return cli.refuse(
            PROG,
            f"{path} was measured on {frames['renderer']} frames, but the student in "
            f"{policy_dir} now draws {loaded[2].renderer} frames; record it again: "
            f"{reference['command']}",
            cli.FAILED,
        )
    workers = reference.get("workers") or workers  # the reference's: pixels depend on it
    metrics = run(
        loaded, reference["episodes"], reference["seed"], overrides, workers, log_fn, frames
    )
    problems = reference_lib.compare(reference, metrics)
    if problems:
        return cli.refuse(PROG, f"{policy_dir} fell below its reference: " + "; ".join(problems), 1)
    log_fn(f"{policy_dir}: within the tolerances of its {REFERENCE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
