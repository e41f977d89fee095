"""One-factor robustness sweeps: a policy's metrics over shifted dynamics.

Each cell moves one factor away from the model's own dynamics (the others stay nominal)
and runs the same seeded episodes as every other cell: the episodes' balls, targets and
forests come from the seed, the dynamics from the cell (``fix_dynamics`` on the first
states). The factors and their values, with teacher-roa's training ranges (the issue
"Sim-to-real"; teacher/presets.py ``ROA_ENV``, a test pins them equal) so that a report can
tell the cells inside them from those outside:

  friction        the foot-floor sliding friction
  base_payload    kg on the base
  hand_payload    kg at the gripper
  motor_strength  one factor on every motor's kp, kd and torque (peak, limit)
  delay           ms before a new action reaches the motors (whole 5 ms substeps, at most
                  one 20 ms control period: no cell lies outside)
  push            m/s of the base kick every ``push_interval_seconds``

Nothing here knows of teachers or students: a cell is evaluated by the caller's function.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the scripts read FACTORS before they import JAX
    from pentapede.dynamics_randomization import DynamicsRandomization

# the table's and the plot's metrics, each with a 95 % interval over the cell's episodes
SHOWN = ("return", "fall_rate", "in_view", "tree_collision_rate", "arm_hit_rate")
RATES = ("fall_rate", "tree_collision_rate", "arm_hit_rate")  # shares of episodes
KEPT = (*SHOWN, "return_std", "in_view_std", "xy_distance", "settled_share",
        "falls_per_1000_steps", "episode_length", "joint_speed_within_limit",
        "gpu_ops")  # fmt: skip
Z95 = 1.959964  # the normal quantile of a two-sided 95 % interval
SHARES = ("in_view",)  # means of a per-episode share of steps: their interval stays in [0, 1]


@dataclasses.dataclass(frozen=True)
class Factor:
    name: str
    label: str  # axis label, with its unit
    values: tuple[float, ...]
    nominal: float
    trained: tuple[float, float]  # teacher-roa's training range


FACTORS = (
    Factor("friction", "ground friction", (0.15, 0.3, 0.6, 0.9, 1.25, 1.6), 0.9, (0.3, 1.25)),
    Factor("base_payload", "base payload (kg)", (0.0, 5.0, 10.0, 15.0, 20.0), 0.0, (0.0, 10.0)),
    Factor("hand_payload", "hand payload (kg)", (0.0, 0.15, 0.3, 0.5), 0.0, (0.0, 0.3)),
    Factor("motor_strength", "motor strength (x)", (0.7, 0.85, 1.0, 1.1, 1.25), 1.0, (0.85, 1.1)),
    Factor("delay", "action delay (ms)", (0.0, 5.0, 10.0, 15.0, 20.0), 0.0, (0.0, 20.0)),
    Factor("push", "push size (m/s)", (0.0, 0.5, 1.0, 1.5, 2.0), 0.0, (0.0, 1.0)),
)
FACTOR_NAMES = tuple(f.name for f in FACTORS)
NOMINAL = "nominal"


def factors(names: Sequence[str] = FACTOR_NAMES) -> tuple[Factor, ...]:
    """The named factors, in FACTORS' order; ValueError naming an unknown one."""
    unknown = sorted(set(names) - set(FACTOR_NAMES))
    if unknown:
        raise ValueError(f"unknown factor(s) {unknown}; choose from {list(FACTOR_NAMES)}")
    return tuple(f for f in FACTORS if f.name in names)


def cells(chosen: Sequence[Factor]) -> list[tuple[str, float]]:
    """(factor, value) of every cell: the nominal one first, then each factor's shifts."""
    out = [(NOMINAL, 0.0)]
    for f in chosen:
        out += [(f.name, v) for v in f.values if not math.isclose(v, f.nominal)]
    return out


def in_training_range(factor: str, value: float) -> bool:
    if factor == NOMINAL:
        return True
    lo, hi = next(f for f in FACTORS if f.name == factor).trained
    return lo - 1e-9 <= value <= hi + 1e-9


def env_overrides(policy_env: dict) -> dict:
    """The env a sweep runs a policy in: its own, with the randomized-dynamics code on (the
    draws are replaced cell by cell) and room for the largest push."""
    largest = max(next(f for f in FACTORS if f.name == "push").values)
    push = tuple(policy_env.get("push_speed", (0.0, 0.0)))
    return {
        **policy_env,
        "randomize_dynamics": True,
        "push_speed": (push[0], max(push[1], largest)),
    }


def cell_dynamics(rand: DynamicsRandomization, factor: str, value: float) -> dict:
    """One env's dynamics for a cell: the model's own, ``factor`` set to ``value``."""
    dyn = rand.nominal()
    scalar = np.float32(value)
    if factor == "friction":
        dyn["ground_friction"] = scalar
    elif factor in ("base_payload", "hand_payload"):
        dyn[factor] = scalar
    elif factor == "motor_strength":
        dyn.update(kp_scale=scalar, kd_scale=scalar, torque_scale=scalar)
    elif factor == "delay":
        dyn["action_delay"] = np.int32(round(value / 1000 / rand.substep_s))
    elif factor == "push":
        dyn["push_speed"] = scalar
    elif factor != NOMINAL:
        raise ValueError(f"unknown factor {factor!r}")
    return dyn


def run(
    evaluate_cell: Callable[[str, float], dict],
    todo: list[tuple[str, float]],
    done: dict[str, dict],
    save: Callable[[], None],
    log_fn: Callable[[str], None] = print,
) -> dict[str, dict]:
    """Evaluate every cell of ``todo`` not yet in ``done`` (key ``factor=value``), saving
    after each; returns ``done``."""
    for factor, value in todo:
        key = cell_key(factor, value)
        if key in done:
            continue
        metrics = evaluate_cell(factor, value)
        done[key] = {k: metrics.get(k) for k in KEPT}
        shown = ", ".join(f"{k} {_fmt(done[key][k])}" for k in SHOWN)
        log_fn(f"  {key:22s} {shown}")
        save()
    return done


def reward_recipe(config) -> dict:
    """What a policy's return counts (an EnvConfig): the task's equation, each term's scale
    and every other field the terms read (the clip at 0 included); two policies' returns
    compare only where these are equal."""
    from pentapede import rewards

    scales = {f"scale/{name}": float(v) for name, v in rewards.scales(config).items()}
    return {**{name: getattr(config, name) for name in rewards.RECIPE_FIELDS}, **scales}


def cell_key(factor: str, value: float) -> str:
    return NOMINAL if factor == NOMINAL else f"{factor}={value:g}"


def _fmt(value) -> str:
    return "n/a" if value is None else f"{value:.3f}"


def interval(cell: dict, metric: str, episodes: int) -> tuple[float, float] | None:
    """The 95 % interval of a cell's ``metric`` over its ``episodes``: Wilson's for a share
    of episodes (falls, tree contacts, arm hits), the normal one of a mean (return, in view:
    mean +- 1.96 std / sqrt(n), in view's cut to [0, 1]); None where the cell has no value or
    spread."""
    value = cell.get(metric)
    if value is None:
        return None
    if metric in RATES:
        n, z2 = episodes, Z95**2
        centre = (value + z2 / (2 * n)) / (1 + z2 / n)
        half = Z95 / (1 + z2 / n) * math.sqrt(value * (1 - value) / n + z2 / (4 * n * n))
        return max(centre - half, 0.0), min(centre + half, 1.0)
    std = cell.get(f"{metric}_std")
    if std is None:
        return None
    half = Z95 * std / math.sqrt(episodes)
    if metric in SHARES:  # the normal interval would reach past what a share can be
        return max(value - half, 0.0), min(value + half, 1.0)
    return value - half, value + half


def _cell_text(cell: dict | None, metric: str, episodes: int) -> str:
    if cell is None:
        return "-"
    if cell.get(metric) is None:
        return "n/a"
    digits = 0 if metric == "return" else 2
    ci = interval(cell, metric, episodes)
    span = "" if ci is None else f" [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"
    return f"{cell[metric]:.{digits}f}{span}"


def markdown(result: dict) -> str:
    """The sweep as tables, one per shown metric: a row per cell, a column per policy, each
    value with its 95 % interval over the cell's episodes."""
    labels = list(result["policies"])
    episodes = result["episodes"]
    parts = []
    for metric in SHOWN:
        head = "| factor | value | in teacher-roa's range | " + " | ".join(labels) + " |"
        rows = [f"### {metric.replace('_', ' ')}", "", head, "|" + "---|" * (3 + len(labels))]
        for factor, value in result["cells"]:
            key = cell_key(factor, value)
            inside = "yes" if in_training_range(factor, value) else "**no**"
            shown = [
                _cell_text(result["policies"][label]["cells"].get(key), metric, episodes)
                for label in labels
            ]
            value_s = "-" if factor == NOMINAL else f"{value:g}"
            rows.append(f"| {factor} | {value_s} | {inside} | " + " | ".join(shown) + " |")
        parts.append("\n".join(rows))
    overrides = ", ".join(f"{k}={v}" for k, v in result["env"].items()) or "none"
    note = (
        f"\nEach cell over {episodes} episodes of seed {result['seed']} (the same episodes in "
        "every cell), in brackets its 95 % interval (Wilson's for the shares of episodes, "
        "mean +- 1.96 std / sqrt(n) for return and in view, in view's cut to [0, 1]); each "
        f"policy in its own env, with the cell's dynamics (env overrides: {overrides}).\n"
    )
    return "\n\n".join(parts) + "\n" + note


def comparison(sweeps: Sequence[dict], names: dict[str, str] | None = None) -> str:
    """Several sweeps' lines side by side (a column each): falls and in view per cell, and
    over the cells inside teacher-roa's ranges the worst and the mean, tree contacts and
    falls per 1000 steps; the nominal cell's XY distance and episode length. No returns:
    the point is to compare sweeps whose returns count different rewards. The sweeps must
    hold the same episodes, seed and cells, every cell done (ValueError); ``names``
    renames line labels (one that names no line: ValueError)."""
    if not sweeps:
        raise ValueError("no sweeps to compare")
    first = sweeps[0]
    keys = [cell_key(f, v) for f, v in first["cells"]]
    inside = [cell_key(f, v) for f, v in first["cells"] if in_training_range(f, v)]
    lines = {}
    for sweep in sweeps:
        differ = [k for k in ("episodes", "seed", "cells") if sweep.get(k) != first.get(k)]
        if differ:
            raise ValueError(f"the sweeps differ in their {', '.join(differ)}: not comparable")
        for label, entry in sweep["policies"].items():
            if label in lines:
                raise ValueError(f"{label!r} is in two sweeps")
            missing = [k for k in keys if k not in entry["cells"]]
            if missing:
                raise ValueError(f"{label!r}: its sweep is unfinished ({missing[0]} not run)")
            lines[label] = entry["cells"]
    labels, names = list(lines), names or {}
    unknown = sorted(set(names) - set(labels))
    if unknown:
        raise ValueError(f"no line is labelled {unknown[0]!r} (the labels: {', '.join(labels)})")

    def mean_inside(label: str, metric: str) -> float:
        return float(np.mean([lines[label][k][metric] for k in inside]))

    def worst_inside(label: str) -> str:
        falls = max(lines[label][k]["fall_rate"] for k in inside)
        return f"{falls:.0%} / {min(lines[label][k]['in_view'] for k in inside):.2f}"

    head = " | ".join(names.get(label, label) for label in labels)
    rows = [f"| factor | value | in range | {head} |", "|---|---|---|" + "---|" * len(labels)]
    for (factor, value), key in zip(first["cells"], keys, strict=True):
        shown = [f"{lines[lb][key]['fall_rate']:.0%} / {lines[lb][key]['in_view']:.2f}"
                 for lb in labels]  # fmt: skip
        value_s = "-" if factor == NOMINAL else f"{value:g}"
        in_range = "yes" if in_training_range(factor, value) else "**no**"
        rows.append(f"| {factor} | {value_s} | {in_range} | " + " | ".join(shown) + " |")
    summaries = {
        f"**the {len(inside)} cells in range: worst**": worst_inside,
        f"**the {len(inside)} cells in range: mean**": lambda lb: (
            f"{mean_inside(lb, 'fall_rate'):.1%} / {mean_inside(lb, 'in_view'):.2f}"
        ),
        "tree contacts (episodes), in range mean": lambda lb: (
            f"{mean_inside(lb, 'tree_collision_rate'):.0%}"
        ),
        "falls per 1000 steps, in range mean": lambda lb: (
            f"{mean_inside(lb, 'falls_per_1000_steps'):.2f}"
        ),
        "nominal: XY (m) / episode (steps)": lambda lb: (
            f"{lines[lb][NOMINAL]['xy_distance']:.2f} / {lines[lb][NOMINAL]['episode_length']:.0f}"
        ),
    }
    for title, text in summaries.items():
        rows.append(f"| {title} | | | " + " | ".join(text(lb) for lb in labels) + " |")
    note = (
        f"\nFalls (share of the {first['episodes']} episodes of seed {first['seed']}) / in "
        "view, each line in its own sweep's env.\n"
    )
    return "\n".join(rows).replace("%", " %") + "\n" + note


def plot(result: dict, path: str | Path) -> None:
    """Each shown metric (SHOWN) against each factor, a line per policy with its 95 % interval
    shaded; the nominal cell at each factor's nominal value; teacher-roa's training range
    in grey."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    chosen = [f for f in FACTORS if any(c[0] == f.name for c in result["cells"])]
    fig, axes = plt.subplots(
        len(SHOWN), len(chosen), figsize=(3.2 * len(chosen), 2.6 * len(SHOWN)), squeeze=False
    )
    for col, f in enumerate(chosen):
        for row, metric in enumerate(SHOWN):
            ax = axes[row][col]
            ax.axvspan(*f.trained, color="0.92", zorder=0)
            for label, data in result["policies"].items():
                xs, ys, lo, hi = [], [], [], []
                for v in f.values:
                    key = NOMINAL if math.isclose(v, f.nominal) else cell_key(f.name, v)
                    m = data["cells"].get(key)
                    if m is not None and m.get(metric) is not None:
                        ci = interval(m, metric, result["episodes"]) or (m[metric], m[metric])
                        xs.append(v)
                        ys.append(m[metric])
                        lo.append(ci[0])
                        hi.append(ci[1])
                (line,) = ax.plot(xs, ys, marker="o", label=label)
                ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
            if row == len(SHOWN) - 1:
                ax.set_xlabel(f.label)
            if col == 0:
                ax.set_ylabel(metric.replace("_", " "))
    axes[0][0].legend(fontsize=7)
    fig.suptitle(
        f"One-factor shifts, {result['episodes']} episodes of seed {result['seed']} per cell, "
        "shaded: 95 % intervals (grey: teacher-roa's training range)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
