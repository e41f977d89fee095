"""How a policy holds up when the robot is not the one it trained on: one-factor shifts.

  python scripts/robustness.py data/teacher --episodes 32 --seed 1000 --out docs/robustness
  python scripts/robustness.py runs/teacher runs/teacher-roa --latent oracle adapted \\
      --episodes 256 --seed 1000 --out runs/robustness

Every cell moves one factor (pentapede/robustness.py: ground friction, base payload, hand
payload, motor strength, action delay, push size, with values inside and outside
teacher-roa's training ranges) from the model's own dynamics and runs the same seeded
episodes (``--episodes`` of ``--seed``: the balls, targets and forests of evaluate.py's
episodes) in every cell. DIR is a teacher or a student (evaluated in closed loop, rendering:
slow on a CPU); an ROA teacher gets a line per ``--latent`` (``adapted``: what a robot can
run). Writes OUT.json (after every cell: a rerun of the same command goes on from there),
OUT.md (a table per metric, return, falls, in view, tree contacts and arm hits: a row per
cell, a column per policy, each value with its 95 % interval over the episodes) and OUT.png
(the five against each factor, a line per policy, the intervals shaded). Policies whose
returns count different rewards (pentapede.robustness.reward_recipe) are refused: sweep
them into separate --out files. Seed 1000 is for reporting; select on 2000.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path

from pentapede import cli

PROG = "robustness.py"


def parse_args(argv=None):
    from pentapede import robustness

    p = cli.Parser(__doc__, prog=PROG)
    p.add_argument("policy_dirs", nargs="+", metavar="DIR", help="teacher or student directories")
    p.add_argument("--out", required=True, help="output prefix: OUT.json, OUT.md, OUT.png")
    p.add_argument("--episodes", type=int, default=32, help="episodes per cell")
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument(
        "--latent",
        nargs="+",
        choices=("oracle", "adapted"),
        default=["oracle"],
        help="an ROA teacher's latents, a line each (other policies have none)",
    )
    p.add_argument(
        "--factors",
        nargs="+",
        default=list(robustness.FACTOR_NAMES),
        help=f"of {', '.join(robustness.FACTOR_NAMES)}",
    )
    p.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE", help="env overrides")
    p.add_argument("--workers", type=int, default=0, help="students: render processes")
    args = p.parse_args(argv)
    p.need(args.episodes >= 1, f"--episodes must be >= 1, got {args.episodes}")
    p.need(args.seed >= 0, f"--seed must be >= 0, got {args.seed}")
    p.need(args.workers >= 0, f"--workers must be >= 0, got {args.workers}")
    unknown = sorted(set(args.factors) - set(robustness.FACTOR_NAMES))
    p.need(not unknown, f"--factors must be of {', '.join(robustness.FACTOR_NAMES)}, got {unknown}")
    for d in args.policy_dirs:
        kind = (Path(d) / "checkpoint.msgpack").is_file() or (Path(d) / "student.msgpack").is_file()
        p.need(kind, f"{d} is neither a teacher (checkpoint.msgpack) nor a student directory")
    for suffix in (".json", ".md", ".png"):
        p.need_output(args.out + suffix, "--out")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    from pentapede.config import parse_overrides

    try:
        overrides = parse_overrides(args.env)
        result = start(args, overrides, sys.argv[1:] if argv is None else argv)
        lines = [line for d in args.policy_dirs for line in policy_lines(d, args, overrides)]
        check_reward_recipes(lines, result)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)  # not at the first save
    except (ValueError, FileNotFoundError) as e:
        return cli.refuse(PROG, e)
    except RuntimeError as e:  # a missing, corrupt or mismatched checkpoint
        return cli.refuse(PROG, e, cli.FAILED)
    t0 = time.perf_counter()
    from pentapede import matmul_precision

    for line in lines:  # a teacher in the physics it was trained in (its matmul precision)
        with matmul_precision.at(line["policy"].matmul_precision):
            sweep_policy(line, args, result)
    result["wall_seconds"] = round(result.get("wall_seconds", 0.0) + time.perf_counter() - t0, 1)
    save(result, args.out, with_plot=True)
    print(f"wrote {args.out}.json, {args.out}.md, {args.out}.png", flush=True)
    return 0


def start(args, overrides: dict, argv: list[str]) -> dict:
    """The sweep so far: OUT.json when it holds these settings, else a new one (refused when
    OUT.json holds a sweep with other settings)."""
    from pentapede import deterministic_ops, robustness

    chosen = robustness.factors(args.factors)
    settings = json.loads(json.dumps({  # as JSON holds it: tuples as lists
        "episodes": args.episodes,
        "seed": args.seed,
        "env": overrides,
        "cells": robustness.cells(chosen),
        "gpu_ops": deterministic_ops.EVALUATION,  # the cells' (an older sweep's: XLA's own)
    }))  # fmt: skip
    path = Path(args.out + ".json")
    if path.is_file():
        saved = json.loads(path.read_text())
        differ = [k for k, v in settings.items() if saved.get(k) != v]
        if differ:
            raise ValueError(
                f"{path} holds a sweep with other {', '.join(differ)}; choose another --out "
                "or remove it"
            )
        return saved
    return {
        **settings,
        "policies": {},
        "command": "python scripts/robustness.py " + " ".join(argv),
        "machine": machine(),
        "date": time.strftime("%Y-%m-%d"),
    }


def machine() -> str:
    import jax

    return f"{cli.cpu_name()} ({os.cpu_count()} cores), {jax.devices()[0].device_kind}"


def policy_lines(policy_dir: str, args, overrides: dict) -> list[dict]:
    """The policy lines of a directory: (label, kind, policy, env) each; an ROA teacher one per
    --latent, anything else one."""
    from student.saved_env import check_env_overrides

    check_env_overrides(policy_dir, overrides)
    from pentapede import robustness
    from student import policy as student_policy

    if student_policy.is_student_dir(policy_dir):
        policies = [("student", None, student_policy.load_student(policy_dir))]
    else:
        import teacher
        from teacher import checkpoint

        roa = checkpoint.read_config(policy_dir).roa.enabled
        if not roa and "oracle" not in args.latent:
            raise ValueError(
                f"--latent {' '.join(args.latent)}: {policy_dir} was trained without ROA and "
                "acts on its observation alone; add oracle to --latent for its line"
            )
        latents = args.latent if roa else ["oracle"]
        policies = [("teacher", lat if roa else None, teacher.load_policy(policy_dir, latent=lat))
                    for lat in latents]  # fmt: skip
    lines, env = [], None
    for kind, latent, policy in policies:
        if env is None:  # the latents of one teacher share its env
            env = policy.make_env(**robustness.env_overrides({**policy.env_overrides, **overrides}))
        policy.check_env(env)
        label = policy_dir + (f" ({latent})" if latent else "")
        lines.append(dict(label=label, dir=policy_dir, kind=kind, latent=latent, policy=policy,
                          env=env))  # fmt: skip
    return lines


def check_reward_recipes(lines: list[dict], result: dict) -> None:
    """Refuse, in one line (ValueError), policies whose returns count different rewards: with
    each other, and with those the saved sweep holds (a line swept again: its new recipe)."""
    from pentapede import robustness
    from pentapede.config import make_config

    def recipe_of(config) -> dict:
        return json.loads(json.dumps(robustness.reward_recipe(config)))

    recipes = {}
    for label, saved in result["policies"].items():  # an older sweep's: from its saved env
        recipes[label] = saved.get("reward_recipe") or recipe_of(make_config(**saved["env"]))
    for line in lines:
        line["reward_recipe"] = recipes[line["label"]] = recipe_of(line["env"].config)
    (first_label, first), *others = recipes.items()
    for label, recipe in others:
        if recipe != first:
            differ = sorted(k for k in {*first, *recipe} if first.get(k) != recipe.get(k))
            raise ValueError(
                f"{first_label} and {label} count their returns in different rewards "
                f"({', '.join(differ)} differ); sweep them into separate --out files"
            )


def sweep_policy(line: dict, args, result: dict) -> None:
    import jax
    import jax.numpy as jnp

    from pentapede import dynamics_randomization, evaluation, provenance, robustness

    env, policy, episodes = line["env"], line["policy"], args.episodes
    entry = result["policies"].setdefault(
        line["label"],
        {"dir": line["dir"], "kind": line["kind"], "latent": line["latent"], "cells": {}},
    )
    block = provenance.describe(
        env.mj_model,
        provenance.params_sha256(line["dir"]),
        None if line["kind"] == "teacher" else policy.renderer,
    )
    saved = entry.get("provenance", {})
    if entry["cells"] and (saved.get("checkpoint_sha256"), saved.get("model_hash")) != (
        block["checkpoint_sha256"],
        block["model_hash"],
    ):  # a retrained policy, or another robot: its cells are another policy's
        print(f"{line['label']}: the saved cells are of another checkpoint or robot model; "
              "running them again", flush=True)  # fmt: skip
        entry["cells"] = {}
    entry["env"] = json.loads(json.dumps(dataclasses.asdict(env.config)))
    entry["reward_recipe"] = line["reward_recipe"]
    entry["provenance"] = block
    todo = [tuple(c) for c in result["cells"]]
    left = sum(robustness.cell_key(*c) not in entry["cells"] for c in todo)
    print(f"{line['label']}: {left} of {len(todo)} cells to run, {episodes} episodes each "
          f"(seed {args.seed})", flush=True)  # fmt: skip

    def first_states(factor, value):
        dyn = robustness.cell_dynamics(env.randomization, factor, value)
        batch = jax.tree.map(lambda x: jnp.broadcast_to(x, (episodes, *x.shape)), dyn)
        return lambda s: dynamics_randomization.fix_dynamics(s, env.randomization, batch)

    if line["kind"] == "teacher":

        def act(state, params):  # one object for every cell: the episode compiles once
            return policy.apply_fn(params[0], params[1], state.obs)

        def evaluate_cell(factor, value):
            return evaluation.evaluate(
                env, act, episodes, args.seed, params=(policy.params, policy.obs_stats),
                first_state_fn=first_states(factor, value),
            )  # fmt: skip
    else:

        def evaluate_cell(factor, value):
            from pentapede.camera.gl_renderer import default_workers
            from student.closed_loop import ClosedLoopStudent

            actor = ClosedLoopStudent(policy, env, workers=args.workers or default_workers())
            try:
                return evaluation.evaluate(
                    env, actor, episodes, args.seed, jittable=False, observer=actor,
                    first_state_fn=first_states(factor, value),
                )  # fmt: skip
            finally:
                actor.close()

    t0 = time.perf_counter()

    def log(text):
        print(f"{text}  ({time.perf_counter() - t0:.0f} s)", flush=True)

    robustness.run(evaluate_cell, todo, entry["cells"], lambda: save(result, args.out), log)
    save(result, args.out, with_plot=True)


def save(result: dict, prefix: str, with_plot: bool = False) -> None:
    from pentapede import robustness
    from pentapede.atomic_files import atomic_write

    atomic_write(prefix + ".json", (json.dumps(result, indent=1) + "\n").encode())
    atomic_write(prefix + ".md", robustness.markdown(result).encode())
    if with_plot:
        robustness.plot(result, prefix + ".png")


if __name__ == "__main__":
    sys.exit(main())
