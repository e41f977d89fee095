"""Screening recipe variants: K variants of one recipe trained together at a short budget,
evaluated on a selection seed and ranked by a rule written before the run.

A screen file (experiments/teacher_v3_screen.toml) names a teacher preset, the budget, the
selection seed, the rule and the variants (dotted overrides each). The variants may differ
only in what a population lets its members differ in (reward scales, the initial action
std: teacher/population.py), so they train as one vmapped program on one seed. Each variant
then plays the same ``eval_episodes`` episodes of ``eval_seed`` (pentapede.evaluation, one
compiled episode for all: the shared env with each variant's reward scales), and the rule
ranks them: the gates each fails, then the XY distance (in steps of ``xy_step``), then in
view, then the legs within the motors' speed. The winner's run goes on alone to
``full_steps`` (``train_teacher.py --resume``): the same schedule, so exactly the run a
full-budget training of that variant would have made.

Layout under the output folder: ``<variant>/`` (the trainer's run directory, with
``eval_<seed>.json``), ``ranking.json`` and ``ranking.md``.
"""

from __future__ import annotations

import dataclasses
import json
import re
import tomllib
from pathlib import Path
from typing import Any

import jax.numpy as jnp

from pentapede import atomic_files, deterministic_ops, evaluation, matmul_precision, provenance
from teacher import checkpoint, policy, population, population_configs, presets
from teacher import config as config_lib
from teacher.config import phase_env_overrides

RANKED = (  # the figures of the ranking table, each a key of pentapede.evaluation's summary
    "xy_distance",
    "settled_share",
    "in_view",
    "fall_rate",
    "tree_collision_rate",
    "arm_hit_rate",
    "joint_speed_within_limit",
    "mechanical_power",
    "return",
)
_NAME = re.compile(r"^[a-z0-9][a-z0-9-]*$")
_KEYS = {
    "screen": {"preset", "total_steps", "full_steps", "seed", "eval_seed", "eval_episodes",
               "overrides"},
    "variant": {"name", "why", "overrides"},
}  # fmt: skip


class ScreenError(ValueError):
    """A bad screen file, or run folders that the screen file no longer describes."""


@dataclasses.dataclass(frozen=True)
class Gate:
    """``metric`` at most or at least ``bound`` (an evaluation figure on the selection seed)."""

    metric: str
    bound: float
    at_most: bool

    def passes(self, metrics: dict) -> bool:
        value = metrics.get(self.metric)
        if value is None:
            return False
        return value <= self.bound if self.at_most else value >= self.bound

    def text(self) -> str:
        return f"{self.metric} {'<=' if self.at_most else '>='} {self.bound:g}"


@dataclasses.dataclass(frozen=True)
class Variant:
    name: str
    why: str
    overrides: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class Screen:
    path: Path
    preset: str
    total_steps: int
    full_steps: int
    seed: int
    eval_seed: int
    eval_episodes: int
    overrides: tuple[str, ...]
    gates: tuple[Gate, ...]
    xy_step: float
    variants: tuple[Variant, ...]


def _need(ok: bool, path: Path, message: str) -> None:
    if not ok:
        raise ScreenError(f"{path}: {message}")


def load_screen(path: str | Path) -> Screen:
    """Read and check a screen file; ScreenError (one line) for anything it cannot run."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ScreenError(f"{path}: no such screen file") from None
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ScreenError(f"{path}: unreadable: {e}") from None
    _need(set(raw) == {"screen", "rule", "variant"}, path, "needs [screen], [rule], [[variant]]")
    head, rule = raw["screen"], dict(raw["rule"])
    _need(set(head) == _KEYS["screen"], path, f"[screen] needs exactly {sorted(_KEYS['screen'])}")
    for key in ("total_steps", "full_steps", "eval_episodes"):
        _need(isinstance(head[key], int) and head[key] >= 1, path, f"{key} must be an int >= 1")
    _need(head["full_steps"] >= head["total_steps"], path, "full_steps must be >= total_steps")
    _need(head["preset"] in presets.PRESETS, path, f"unknown preset {head['preset']!r}")
    xy_step = rule.pop("xy_step", 0.0)
    _need(isinstance(xy_step, int | float) and xy_step >= 0, path, "xy_step must be >= 0")
    gates = []
    for metric, bound in rule.items():
        _need(metric in RANKED, path, f"[rule] {metric!r} is not one of {', '.join(RANKED)}")
        _need(
            isinstance(bound, dict) and len(bound) == 1 and set(bound) <= {"at_most", "at_least"},
            path,
            f"[rule] {metric} needs one of {{ at_most = X }} or {{ at_least = X }}",
        )
        ((side, value),) = bound.items()
        gates.append(Gate(metric, float(value), side == "at_most"))
    variants = []
    for v in raw["variant"]:
        _need(
            set(v) == _KEYS["variant"],
            path,
            f"a [[variant]] needs exactly {sorted(_KEYS['variant'])}",
        )
        _need(bool(_NAME.match(v["name"])), path, f"variant name {v['name']!r}: use a-z, 0-9, -")
        variants.append(Variant(v["name"], v["why"], tuple(v["overrides"])))
    names = [v.name for v in variants]
    _need(len(set(names)) == len(names) and names, path, f"variant names must be distinct: {names}")
    screen = Screen(
        path=path,
        preset=head["preset"],
        total_steps=head["total_steps"],
        full_steps=head["full_steps"],
        seed=head["seed"],
        eval_seed=head["eval_seed"],
        eval_episodes=head["eval_episodes"],
        overrides=tuple(head["overrides"]),
        gates=tuple(gates),
        xy_step=float(xy_step),
        variants=tuple(variants),
    )
    configs(screen)  # every variant valid, and all of them one population
    return screen


def variant_config(screen: Screen, variant: Variant) -> config_lib.Config:
    """A variant's whole Config: the preset, the screen's and the variant's overrides, the
    screen's budget and seed."""
    budget = (f"train.total_steps={screen.total_steps}", f"train.seed={screen.seed}")
    try:
        return presets.make_config(screen.preset, [*screen.overrides, *variant.overrides, *budget])
    except config_lib.ConfigError as e:
        raise ScreenError(f"{screen.path}: variant {variant.name}: {e}") from None


def configs(screen: Screen) -> list[config_lib.Config]:
    """Every variant's Config, checked to train as one population."""
    cfgs = [variant_config(screen, v) for v in screen.variants]
    try:
        population_configs.check_population(cfgs)
    except config_lib.ConfigError as e:
        raise ScreenError(f"{screen.path}: the variants cannot train together: {e}") from None
    return cfgs


def run_dirs(screen: Screen, out: Path) -> list[Path]:
    return [out / v.name for v in screen.variants]


def trained(screen: Screen, out: Path) -> list[dict | None]:
    """Each variant's checkpoint counters, or None where it has none yet; ScreenError where a
    run folder holds another config than the screen file's."""
    states = []
    for v, cfg, d in zip(screen.variants, configs(screen), run_dirs(screen, out), strict=True):
        if not (d / checkpoint.CHECKPOINT).exists():
            states.append(None)
            continue
        saved = checkpoint.load_checkpoint(d)
        if config_lib.to_json(saved.config) != config_lib.to_json(cfg):
            raise ScreenError(
                f"{d} was trained with another config than {screen.path}'s variant {v.name}; "
                "move it away or restore the screen file"
            )
        states.append(saved.counters)
    return states


def train(
    screen: Screen, out: Path, max_minutes: float | None = None, log_fn=print, **kwargs
) -> bool:
    """Train the variants (fresh, or on from their checkpoints) until their budget or
    ``max_minutes``; True once every variant has its whole budget. ``kwargs`` go to
    ``population.train_population`` (max_iterations, make_env_fn, ...)."""
    states = trained(screen, out)
    if all(s is not None and s["env_steps"] >= screen.total_steps for s in states):
        return True
    started = [s is not None for s in states]
    if any(started) and not all(started):
        missing = [v.name for v, s in zip(screen.variants, states, strict=True) if s is None]
        raise ScreenError(
            f"{out}: variants {missing} have no checkpoint while the others have: the screen "
            "trains all together; move the folder away to start over"
        )
    results = population.train_population(
        configs(screen),
        run_dirs(screen, out),
        resume=all(started),
        max_minutes=max_minutes,
        log_fn=log_fn,
        **kwargs,
    )
    return all(r.counters["env_steps"] >= screen.total_steps for r in results)


def evaluate_variants(screen: Screen, out: Path, log_fn=print) -> dict[str, dict]:
    """Each variant's figures on ``eval_seed`` (its ``eval_<seed>.json``, written once per
    checkpoint: a file of the same checkpoint's sha256 and of deterministic GPU ops is read
    back; one from before evaluations named their ops ran XLA's own, and is made again)."""
    cfgs = configs(screen)
    shared = population_configs.shared_config(cfgs)
    import pentapede

    env = pentapede.make_env(**phase_env_overrides(shared, 2))
    scales = population_configs.member_scales(cfgs, 2)
    policies = [policy.load_policy(d, env) for d in run_dirs(screen, out)]
    apply_fn = policies[0].apply_fn  # one network and observation for all: one program

    def act(state, params):
        return apply_fn(params[0], params[1], state.obs)

    results = {}
    for k, (variant, teacher, d) in enumerate(
        zip(screen.variants, policies, run_dirs(screen, out), strict=True)
    ):
        path = d / f"eval_{screen.eval_seed}.json"
        sha = provenance.sha256_file(d / checkpoint.CHECKPOINT)
        if path.is_file():
            saved = json.loads(path.read_text())
            same_ops = saved.get("gpu_ops", "default") == deterministic_ops.EVALUATION
            if saved.get("provenance", {}).get("checkpoint_sha256") == sha and same_ops:
                results[variant.name] = saved
                continue
        own = {name: v[k] for name, v in scales.items()}

        def first(states, own=own):
            shape = states.reward.shape
            mine = {name: jnp.broadcast_to(v, shape) for name, v in own.items()}
            return states.replace(info={**states.info, "reward_scales": mine})

        with matmul_precision.at(teacher.matmul_precision):  # as it was trained
            metrics = evaluation.evaluate(
                env,
                act,
                screen.eval_episodes,
                screen.eval_seed,
                params=(teacher.params, teacher.obs_stats),
                first_state_fn=first,
                ops=deterministic_ops.EVALUATION,
            )
            metrics.update(
                variant=variant.name,
                seed=screen.eval_seed,
                env_steps=teacher.counters["env_steps"],
                provenance=provenance.describe(env.mj_model, sha),
            )
        atomic_files.atomic_write(path, json.dumps(metrics, indent=2).encode())
        results[variant.name] = metrics
        if log_fn:
            log_fn(f"{variant.name}: " + ", ".join(_cells(metrics)))
    return results


def _cells(metrics: dict) -> list[str]:
    return [f"{k} {_show(metrics.get(k))}" for k in RANKED]


def _show(value: Any) -> str:
    return "-" if value is None else f"{value:.3g}"


def rank(screen: Screen, results: dict[str, dict]) -> list[dict]:
    """The variants best first under the screen's rule, each with the gates it fails."""

    def key(row):
        xy = row["metrics"].get("xy_distance")
        bucket = (
            float("inf") if xy is None else (round(xy / screen.xy_step) if screen.xy_step else xy)
        )
        return (
            len(row["fails"]),
            bucket,
            -row["metrics"]["in_view"],
            -row["metrics"]["joint_speed_within_limit"],
        )

    rows = [
        {
            "variant": v.name,
            "why": v.why,
            "overrides": list(v.overrides),
            "fails": [g.text() for g in screen.gates if not g.passes(results[v.name])],
            "metrics": {k: results[v.name].get(k) for k in RANKED},
        }
        for v in screen.variants
    ]
    rows.sort(key=key)
    for i, row in enumerate(rows):
        row["rank"] = i + 1
    return rows


def winner_command(screen: Screen, out: Path, winner: str, run: str = "runs/teacher") -> str:
    """The commands that train the winner on to ``full_steps`` in ``run``, a copy of its
    screening run (which stays as the screen measured it): repeat the second until it
    prints "finished"."""
    return (
        f"cp -r {out / winner} {run} && python scripts/train_teacher.py --resume {run} "
        f"train.total_steps={screen.full_steps} --max-minutes 9"
    )


def format_ranking(screen: Screen, rows: list[dict], out: Path) -> str:
    """The ranking as a markdown table, the rule above it and the winner's command below."""
    gates = "; ".join(g.text() for g in screen.gates) or "none"
    head = "| rank | variant | " + " | ".join(RANKED) + " | gates failed |"
    lines = [
        f"Screen `{screen.path}`: {len(rows)} variants of `--preset {screen.preset}` at "
        f"{screen.total_steps:,} env steps each (seed {screen.seed}), evaluated on seed "
        f"{screen.eval_seed} ({screen.eval_episodes} episodes).",
        "",
        f"Rule: gates ({gates}) first, then xy_distance in steps of {screen.xy_step:g} m, "
        "then in_view, then joint_speed_within_limit.",
        "",
        head,
        "|---" * (len(RANKED) + 3) + "|",
    ]
    for r in rows:
        cells = [_show(r["metrics"][k]) for k in RANKED]
        fails = ", ".join(r["fails"]) or "none"
        lines.append(f"| {r['rank']} | {r['variant']} | " + " | ".join(cells) + f" | {fails} |")
    lines += [
        "",
        "Winner's full run:",
        "",
        f"    {winner_command(screen, out, rows[0]['variant'])}",
    ]
    return "\n".join(lines)


def write_ranking(screen: Screen, out: Path, results: dict[str, dict]) -> list[dict]:
    """ranking.json and ranking.md in ``out``; the ranked rows."""
    rows = rank(screen, results)
    doc = {
        "screen": str(screen.path),
        "preset": screen.preset,
        "total_steps": screen.total_steps,
        "seed": screen.seed,
        "eval_seed": screen.eval_seed,
        "eval_episodes": screen.eval_episodes,
        "gates": [g.text() for g in screen.gates],
        "xy_step": screen.xy_step,
        "ranking": rows,
        "winner": rows[0]["variant"],
        "winner_command": winner_command(screen, out, rows[0]["variant"]),
    }
    atomic_files.atomic_write(out / "ranking.json", json.dumps(doc, indent=2).encode())
    atomic_files.atomic_write(
        out / "ranking.md", (format_ranking(screen, rows, out) + "\n").encode()
    )
    return rows


def run(
    screen: Screen, out: Path, max_minutes: float | None = None, log_fn=print, **kwargs
) -> list[dict] | None:
    """Train what is left (within ``max_minutes``), then evaluate and rank: the ranked rows,
    or None when the training stopped before its budget (run again to go on)."""
    out.mkdir(parents=True, exist_ok=True)
    if not train(screen, out, max_minutes, log_fn, **kwargs):
        return None
    return write_ranking(screen, out, evaluate_variants(screen, out, log_fn))
