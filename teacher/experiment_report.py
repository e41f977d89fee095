"""The table's documents, from the shipped runs alone: docs/experiments.json (every cell,
seed and metric), docs/EXPERIMENTS.md (the table and the hypotheses, with Student-t
intervals over seeds) and docs/experiments.png (learning curves: the seeds' mean and range).
"""

from __future__ import annotations

import json
import math
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from teacher import stats
from teacher.experiments import (
    METRICS,
    Hypothesis,
    Layout,
    Table,
    cell_config,
    env_steps_per_run,
    table_states,
)

# (column title, digits) of each table metric
COLUMNS = {
    "in_view": ("in_view", 3),
    "xy_distance": ("xy_distance (m)", 2),
    "direction_error": ("direction_error (rad)", 2),
    "fall_rate": ("fall_rate", 3),
    "tree_collision_rate": ("tree_collision_rate", 2),
    "return": ("return", 0),
}
CURVE_PANELS = (
    ("train/in_view", "in view (share of steps)"),
    ("train/xy_distance", "xy distance (m)"),
    ("train/episode/return", "episode return"),
)


def _read(path: Path) -> Any:
    return json.loads(path.read_text())


def _interval(values: list[float]) -> dict | None:
    iv = stats.mean_interval(values)
    return None if iv is None else {**iv.to_dict(), "values": values}


def _reach(runs: list[dict], key: str) -> dict:
    """A steps/wall-to-level summary: the interval when every run reached the level."""
    values = [r["run"][key] for r in runs]
    reached = [v for v in values if v is not None]
    out = {"reached": len(reached), "runs": len(values), "values": values}
    if reached and len(reached) == len(values):
        out["interval"] = stats.mean_interval(reached).to_dict()
    return out


def collect(table: Table, layout: Layout) -> dict:
    """What docs/experiments.json holds."""
    states = {(s.cell, s.seed): s for s in table_states(table, layout)}
    cells = []
    for cell in table.cells:
        runs = []
        for seed in table.seeds:
            s = states[(cell.name, seed)]
            run = {"seed": seed, "state": s.state}
            if s.state == "done":
                ship = layout.ship_dir(cell.name, seed)
                run["directory"] = str(ship)
                run["metrics"] = _read(ship / "eval.json")
                run["run"] = _read(ship / "run.json")
            elif s.note:
                run["note"] = s.note
            runs.append(run)
        done = [r for r in runs if r["state"] == "done"]
        cfg = cell_config(table, cell, table.seeds[0])
        cells.append(
            {
                "name": cell.name,
                "title": cell.title,
                "group": cell.group,
                "preset": cell.preset,
                "phase1_share": cell.phase1_share,
                "overrides": list(cell.overrides),
                "env_steps_per_run": env_steps_per_run(table, cell),
                "num_envs": cfg.train.num_envs,
                "horizon": cfg.train.horizon,
                "runs": runs,
                "summary": {m: _interval([r["metrics"][m] for r in done]) for m in METRICS},
                "steps_to_in_view": _reach(done, "steps_to_in_view"),
                "wall_to_in_view": _reach(done, "wall_to_in_view"),
            }
        )
    by_name = {c["name"]: c for c in cells}
    trained_on = sorted(
        {
            f"{c['device']} x{c['devices']} ({c['backend']}), populations of {c['population']}"
            for cell in cells
            for r in cell["runs"]
            if r["state"] == "done"
            for c in r["run"]["calls"]
        }
    )
    n_done = sum(r["state"] == "done" for c in cells for r in c["runs"])
    n_failed = sum(r["state"] == "diverged" for c in cells for r in c["runs"])
    return {
        "generated_by": "scripts/experiments.py",
        "cells_file": table.source,
        "table": {
            "total_steps": table.total_steps,
            "seeds": list(table.seeds),
            "eval_seed": table.eval_seed,
            "eval_episodes": table.eval_episodes,
            "in_view_level": table.in_view_level,
            "smooth_iterations": table.smooth_iterations,
            "overrides": list(table.overrides),
            "interval": "Student-t 95 % over seeds: mean +- t(0.975, n-1) s / sqrt(n)",
            "hypothesis_interval": "Welch 95 %: mean(cell) - k mean(versus), Satterthwaite df",
        },
        "status": {
            "runs": len(table.cells) * len(table.seeds),
            "done": n_done,
            "diverged": n_failed,
            "complete": n_done + n_failed == len(table.cells) * len(table.seeds),
            "trained_on": trained_on,
        },
        "cells": cells,
        "hypotheses": [_hypothesis(h, by_name) for h in table.hypotheses],
    }


def decide(h: Hypothesis, cell: list[float], versus: list[float]) -> dict:
    """The Welch interval of mean(cell) - k mean(versus), k = 1 +- margin, and its verdict:
    supported (wholly on the predicted side), refuted (wholly on the other), not resolved."""
    k = 1.0 + h.margin if h.better == "higher" else 1.0 - h.margin
    iv = stats.welch_interval(cell, versus, scale_y=k)
    if iv is None:
        verdict = "not enough runs"
    else:
        above, below = iv.low > 0, iv.high < 0
        if h.better == "lower":
            above, below = below, above
        verdict = "supported" if above else "refuted" if below else "not resolved"
    return {"scale": k, "interval": None if iv is None else iv.to_dict(), "verdict": verdict}


def _hypothesis(h: Hypothesis, cells: dict) -> dict:
    def values(name, metric):
        return [r["metrics"][metric] for r in cells[name]["runs"] if r["state"] == "done"]

    a, b = values(h.cell, h.metric), values(h.versus, h.metric)
    out = {
        "name": h.name,
        "claim": h.claim,
        "cell": h.cell,
        "versus": h.versus,
        "metric": h.metric,
        "better": h.better,
        "margin": h.margin,
        "cell_values": a,
        "versus_values": b,
        "ratio": float(np.mean(a) / np.mean(b)) if a and b and np.mean(b) != 0 else None,
        **decide(h, a, b),
        "differences": {},
    }
    for m in METRICS:
        iv = stats.welch_interval(values(h.cell, m), values(h.versus, m))
        out["differences"][m] = None if iv is None else iv.to_dict()
    return out


# ------------------------------------------------------------------------- markdown
def _num(x: float | None, digits: int) -> str:
    return "-" if x is None else f"{x:,.{digits}f}"


def _pm(iv: dict | None, digits: int) -> str:
    if iv is None:
        return "-"
    if iv.get("half_width") is None:
        return _num(iv["estimate"], digits)
    return f"{_num(iv['estimate'], digits)} ± {_num(iv['half_width'], digits)}"


def _reach_text(r: dict, scale: float, digits: int, unit: str) -> str:
    if r["runs"] == 0:
        return "-"
    if "interval" in r:
        iv = r["interval"]
        scaled = {**iv, "estimate": iv["estimate"] / scale}
        if iv.get("half_width") is not None:
            scaled["half_width"] = iv["half_width"] / scale
        return _pm(scaled, digits) + unit
    if r["reached"] == 0:
        return "not reached"
    got = ", ".join(_num(v / scale, digits) for v in r["values"] if v is not None)
    return f"{r['reached']}/{r['runs']} reached ({got}{unit})"


def markdown(doc: dict, png_name: str = "experiments.png") -> str:
    t, st = doc["table"], doc["status"]
    n = len(t["seeds"])
    t_crit = stats.t_quantile(0.975, n - 1) if n > 1 else None
    steps = sorted({c["env_steps_per_run"] for c in doc["cells"]})
    lines = [
        "# Experiments: the report's comparisons over seeds",
        "",
        f"Generated by `python scripts/experiments.py` from `{doc['cells_file']}` and the shipped",
        "runs in `data/experiments/`; do not edit by hand (`--report` rewrites it).",
        "",
        f"**Status: {st['done']} of {st['runs']} runs done**"
        + (f", {st['diverged']} diverged" if st["diverged"] else "")
        + (
            " (complete)."
            if st["complete"]
            else " (not complete: the rows below hold what is done)."
        ),
        "",
        f"- Budget: {t['total_steps']:,} env steps per run, every cell (whole iterations: "
        + ", ".join(f"{s:,}" for s in steps)
        + " steps); no selection: each run's final policy is evaluated.",
        f"- Seeds {', '.join(map(str, t['seeds']))} (n = {n} per cell). Evaluation: the same "
        f"{t['eval_episodes']} held-out episodes (seed {t['eval_seed']}) for every policy, "
        "deterministic (the policy's mean), each episode to its end (`pentapede.evaluation`, "
        "as `scripts/evaluate.py`).",
        "- Intervals: Student-t 95 % over seeds, mean ± t(0.975, n-1) s/√n"
        + (f"; with {n} seeds t = {t_crit:.2f}, so the intervals are wide." if t_crit else "."),
        "- Trained on: "
        + ("; ".join(st["trained_on"]) if st["trained_on"] else "nothing yet")
        + ".",
        "",
        "## The table",
        "",
        "| # | cell | runs | "
        + " | ".join(title for title, _ in COLUMNS.values())
        + f" | env steps to in-view {t['in_view_level']} | wall time to {t['in_view_level']} |",
        "|---|---|---|" + "---|" * (len(COLUMNS) + 2),
    ]
    for i, c in enumerate(doc["cells"], 1):
        done = sum(r["state"] == "done" for r in c["runs"])
        row = [str(i), f"`{c['name']}`: {c['title']}", f"{done}/{len(c['runs'])}"]
        row += [_pm(c["summary"][m], d) for m, (_, d) in COLUMNS.items()]
        row.append(_reach_text(c["steps_to_in_view"], 1e6, 1, " M"))
        row.append(_reach_text(c["wall_to_in_view"], 1.0, 0, " s"))
        lines.append(_row(row))
    lines += [
        "",
        "`in_view`: share of steps with the ball in the camera's view; `xy_distance`: base to",
        "ball in the plane, m, after each episode's first 5 s; `direction_error`: camera axis",
        "to ball, rad; `fall_rate`, `tree_collision_rate`: share of episodes with a fall, with",
        "any robot-tree contact; return: the cell's own reward, so comparable only between",
        "cells of one reward (the cells' overrides below say which).",
        f"Steps and wall time to in-view {t['in_view_level']}: from the training log's",
        "`train/in_view` (the share over all training envs, each episode's first seconds",
        f"included: a proxy), the first iteration whose {t['smooth_iterations']}-iteration",
        "running mean reaches the level; wall time of the training loop since the run began,",
        "summed over resumed calls, compiles included, on the devices named above (a",
        "population of K runs shared it). An interval when every seed reached it.",
        "",
        "## The hypotheses",
        "",
        "Each is decided on one metric by the Welch 95 % interval of mean(cell) - k mean(versus)",
        "(k = 1 + margin for higher-is-better, 1 - margin for lower): supported when the",
        "interval lies wholly on the predicted side, refuted when wholly on the other side,",
        "not resolved when it holds 0. A refuted hypothesis is a result.",
        "",
        "| hypothesis | cell vs versus | predicted | cell | versus | ratio "
        "| mean(cell) - k mean(versus), 95 % | verdict | Δ in_view | Δ xy_distance (m) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    cells = {c["name"]: c for c in doc["cells"]}
    for h in doc["hypotheses"]:
        digits = COLUMNS[h["metric"]][1]
        k = "" if h["scale"] == 1 else f"{h['scale']:g} x "
        prediction = f"cell {'>' if h['better'] == 'higher' else '<'} {k}versus"
        row = [
            h["claim"],
            f"`{h['cell']}` vs `{h['versus']}`",
            f"{h['metric']}: {prediction}",
            _pm(cells[h["cell"]]["summary"][h["metric"]], digits),
            _pm(cells[h["versus"]]["summary"][h["metric"]], digits),
            _num(h["ratio"], 2),
            _ci(h["interval"], digits),
            f"**{h['verdict']}**",
            _ci(h["differences"]["in_view"], 3),
            _ci(h["differences"]["xy_distance"], 2),
        ]
        lines.append(_row(row))
    lines += [
        "",
        "## The cells",
        "",
        "Each cell is a preset of `teacher/config.py` plus dotted overrides; the table sets the",
        "budget, phase 1 (a still ball; teacher v2 also drops its penalties there) as a share",
        f"of it, the seed, and `{' '.join(t['overrides'])}` for every cell.",
        "",
        "| # | cell | preset | phase 1 share | envs x horizon | overrides |",
        "|---|---|---|---|---|---|",
    ]
    for i, c in enumerate(doc["cells"], 1):
        over = " ".join(f"`{o}`" for o in c["overrides"])
        row = [
            str(i),
            f"`{c['name']}`",
            c["preset"],
            f"{c['phase1_share']:g}",
            f"{c['num_envs']} x {c['horizon']}",
            over,
        ]
        lines.append(_row(row))
    lines += [
        "",
        "The fixed camera is a real lock: with `env.fixed_camera=true` the arm's six actions",
        "are masked out of the policy, its joint targets are held at the home pose, and after",
        "every physics substep its joint positions are set back to home and its velocities to",
        "zero (`PentapedeEnv.simulate`), so the camera is welded to the trunk, looking ahead.",
        "Occlusion: a tree between the camera and the ball hides it (alpha = 0). Memory: the",
        'actor reads `obs["privileged_history"]`, the last `history_length` privileged',
        "observations stacked.",
        "",
        "## Learning curves",
        "",
        f"![learning curves: the seeds' mean and range]({png_name})",
        "",
        "Per-iteration training metrics (over all training envs, both phases; the dashed line",
        "is the switch to the moving ball), the line the mean over seeds, the band their range.",
        "",
        "## Reproduce",
        "",
        "```bash",
        "python scripts/experiments.py --status        # what is done, what is left",
        "python scripts/experiments.py --max-minutes 8 --pack DIR   # one call's share",
        "python scripts/experiments.py --unpack DIR/experiments.tgz.*   # its state, here",
        "python scripts/experiments.py --report        # these docs, from data/experiments",
        "python scripts/evaluate.py data/experiments/<cell>/<seed> --episodes 256 --seed 1000",
        "```",
        "",
        "A call trains the missing runs cell by cell, all seeds of a cell in one process",
        "(`--population K`, the PPO iteration vmapped over them), stops with checkpoints",
        "before `--max-minutes`, and packs the unfinished runs (their whole checkpoints, and",
        "their env states while the pack stays under `--pack-mb`), the shipped runs and these",
        "docs into `DIR/experiments.tgz.NN` (15 MiB parts). The next call, on this machine or",
        "a fresh one after `--unpack`, goes on from there: a resume is exact when the env state",
        "came along and the population size is the same (the same program; XLA's float",
        "rounding depends on the batch's shape), else the envs restart with fresh episodes.",
        "",
        "Each shipped run (`data/experiments/<cell>/<seed>/`) holds the final policy",
        "(actor and observation normaliser, not the optimiser), its config, `eval.json`,",
        "`run.json` (budget, timings, the calls that trained it) and `curve.json`.",
        "`scripts/evaluate.py` on it runs the same policy on the same episodes, but not the",
        "same bits: it bakes the policy's arrays into its program where the table passes them",
        "as arguments (one compile for a cell's runs), and a CPU rounds unlike a GPU. The",
        "rollouts are chaotic: on the CPU an action difference of 7e-9 at the first step grew",
        "to 0.14 m of base position by step 400 (an untrained policy). So expect a row's",
        "means again to within the spread over its episodes, not to the digit.",
        "",
    ]
    return "\n".join(lines)


def _row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _ci(iv: dict | None, digits: int) -> str:
    if iv is None:
        return "-"
    return f"{_num(iv['estimate'], digits)} [{_num(iv['low'], digits)}, {_num(iv['high'], digits)}]"


# ---------------------------------------------------------------------------- plot
def plot(doc: dict, layout: Layout, path: Path) -> None:
    """Rows: the cells' groups; columns: CURVE_PANELS; a line and a band per cell."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[str, list[dict]] = {}
    for c in doc["cells"]:
        groups.setdefault(c["group"] or "cells", []).append(c)
    rows, cols = len(groups), len(CURVE_PANELS)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.0 * rows), squeeze=False)
    for (group, cells), ax_row in zip(groups.items(), axes, strict=True):
        for (key, title), ax in zip(CURVE_PANELS, ax_row, strict=True):
            ax.set_title(f"{group}: {title}", fontsize=9)
            ax.tick_params(labelsize=7)
            ax.set_xlabel("env steps (M)", fontsize=7)
            drawn = False
            for c in cells:
                curves = [
                    _read(layout.ship_dir(c["name"], r["seed"]) / "curve.json")
                    for r in c["runs"]
                    if r["state"] == "done"
                ]
                drawn |= _draw(ax, curves, key, c["name"])
            if drawn:
                ax.legend(fontsize=6)
            else:
                ax.text(0.5, 0.5, "no runs yet", ha="center", va="center", transform=ax.transAxes)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=80)
    plt.close(fig)
    os.replace(tmp, path)


def _draw(ax, curves: list[dict], key: str, label: str) -> bool:
    """Mean and min-max band over the seeds' curves (those of the commonest length)."""
    if not curves:
        return False
    lengths = [len(c["env_steps"]) for c in curves]
    n = max(set(lengths), key=lengths.count)
    curves = [c for c in curves if len(c["env_steps"]) == n]
    x = np.asarray(curves[0]["env_steps"], float) / 1e6
    y = np.asarray([[np.nan if v is None else v for v in c[key]] for c in curves], float)
    if np.all(np.isnan(y)):
        return False
    with warnings.catch_warnings():  # all-NaN columns (no episode ended) stay NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        mean, lo, hi = np.nanmean(y, 0), np.nanmin(y, 0), np.nanmax(y, 0)
    (line,) = ax.plot(x, mean, lw=1.2, label=f"{label} (n={len(curves)})")
    ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
    phases = curves[0]["phase"]
    phase1 = [xi for xi, p in zip(x, phases, strict=True) if p == 1]
    if phase1 and 2 in phases:  # the switch follows the last still-ball point
        ax.axvline(phase1[-1], color=line.get_color(), ls="--", lw=0.6)
    return True


# ---------------------------------------------------------------------------- all
def write_report(table: Table, layout: Layout) -> list[Path]:
    """Write the JSON, the markdown and the plot into layout.docs; returns their paths."""
    from teacher.checkpoint import atomic_write

    doc = collect(table, layout)
    layout.docs.mkdir(parents=True, exist_ok=True)
    paths = [layout.docs / n for n in ("experiments.json", "EXPERIMENTS.md", "experiments.png")]
    atomic_write(paths[0], (json.dumps(_finite(doc), indent=1) + "\n").encode())
    atomic_write(paths[1], markdown(doc, paths[2].name).encode())
    plot(doc, layout, paths[2])
    return paths


def _finite(x: Any) -> Any:
    """JSON-safe: non-finite floats become None."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
