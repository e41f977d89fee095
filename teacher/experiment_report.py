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
from teacher.experiment_table import (
    ALPHA,
    METRICS,
    Hypothesis,
    Table,
    cell_config,
    env_steps_per_run,
)
from teacher.experiments import Layout, read_json, table_states

# (column title, digits) of each table metric
COLUMNS = {
    "in_view": ("in_view", 3),
    "xy_distance": ("xy_distance (m)", 2),
    "settled_share": ("settled_share", 2),
    "direction_error": ("direction_error (rad)", 2),
    "fall_rate": ("fall_rate", 3),
    "tree_collision_rate": ("tree_collision_rate", 2),
    "arm_hits_per_1000_steps": ("arm hits / 1000 steps", 1),
    "return": ("return", 0),
}
CURVE_PANELS = (
    ("train/in_view", "in view (share of steps)"),
    ("train/xy_distance", "xy distance (m)"),
    ("train/episode/return", "episode return"),
)
# why a run's metric can be None (pentapede.evaluation)
UNDEFINED = {"xy_distance": "no episode lasted 5 s"}


def _read(path: Path) -> Any:
    return read_json(path, f"re-evaluate the run, or move {path.parent} away to train it again")


def _summary(values: list) -> dict | None:
    """A metric over a cell's done runs: its t interval, or how many runs left it undefined
    (None): a mean of the others would drop exactly the runs that failed."""
    if not values:
        return None
    undefined = sum(v is None for v in values)
    if undefined:
        return {"undefined": undefined, "n": len(values), "values": values}
    return {**stats.mean_interval(values).to_dict(), "values": values}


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
        n = len(done)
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
                "n": n,
                "t": stats.t_quantile(0.975, n - 1) if n > 1 else None,
                "final": all(r["state"] in ("done", "diverged") for r in runs),
                "summary": {m: _summary([r["metrics"].get(m) for r in done]) for m in METRICS},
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
    tests = [_hypothesis(h, by_name) for h in table.hypotheses]
    for h, p_holm in zip(tests, stats.holm([h["p"] for h in tests]), strict=True):
        h["p_holm"] = p_holm if h["p"] is not None else None
        h["verdict"] = verdict(h, p_holm)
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
            "interval": "Student-t 95 % over a cell's done runs: mean +- t(0.975, n-1) s / "
            "sqrt(n); none when every value is the same",
            "hypothesis_test": "Welch's two-sided test of mean(cell) - k mean(versus) = 0, "
            "Satterthwaite df, its 95 % interval; equivalence: TOST within +- margin x "
            "mean(versus), two one-sided Welch tests at 5 %",
            "multiple_comparisons": f"Holm over the table's {len(tests)} hypotheses, "
            f"family-wise alpha {ALPHA} (an untested hypothesis counts as p = 1)",
            "alpha": ALPHA,
        },
        "status": {
            "runs": len(table.cells) * len(table.seeds),
            "done": n_done,
            "diverged": n_failed,
            "complete": n_done + n_failed == len(table.cells) * len(table.seeds),
            "trained_on": trained_on,
        },
        "cells": cells,
        "hypotheses": tests,
    }


def hypothesis_test(h: Hypothesis, cell: list, versus: list) -> dict:
    """The test of one hypothesis on the done runs' values of its metric (None where a run
    left it undefined), before the family's correction: `p` (None: no test), the estimate
    and its interval (directional) or the equivalence bounds (TOST), or why there is none.

    A directional hypothesis (better higher / lower) is Welch's two-sided test of
    mean(cell) - k mean(versus) = 0, k = 1 + margin (higher) or 1 - margin (lower);
    better = equal is TOST within +- margin x mean(versus)."""
    out = {"scale": 1.0, "welch": None, "equivalence": None, "interval": None, "p": None}
    if h.better != "equal":
        out["scale"] = 1.0 + h.margin if h.better == "higher" else 1.0 - h.margin
    if None in cell or None in versus:
        out["refused"] = "undefined"
        return out
    out["refused"] = None
    if h.better == "equal":
        e = stats.tost(cell, versus, h.margin, ALPHA)
        if e is not None:
            out.update(equivalence=e.to_dict(), p=e.p, reason=e.reason)
    else:
        w = stats.welch(cell, versus, scale_y=out["scale"])
        if w is not None:
            out.update(welch=w.to_dict(), p=w.p, reason=w.reason)
            out["interval"] = None if w.interval is None else w.interval.to_dict()
    return out


def verdict(h: dict, p_holm: float) -> str:
    """The hypothesis's verdict at the family-wise ALPHA, from its Holm-adjusted p."""
    if h["refused"]:
        return "refused"
    if h["p"] is None:
        return "no spread" if h.get("reason") else "not enough runs"
    if h["better"] == "equal":
        return "equivalent" if p_holm < ALPHA else "not shown equivalent"
    if p_holm >= ALPHA:
        return "not resolved"
    higher = h["welch"]["estimate"] > 0
    return "supported" if higher == (h["better"] == "higher") else "refuted"


def decide(h: Hypothesis, cell: list, versus: list, p_holm: float | None = None) -> dict:
    """`hypothesis_test` and its verdict, at `p_holm` (default: the test's own p, a family
    of one)."""
    out = {"better": h.better, **hypothesis_test(h, cell, versus)}
    p = out["p"] if p_holm is None else p_holm
    out["verdict"] = verdict(out, 1.0 if p is None else p)
    return out


def _hypothesis(h: Hypothesis, cells: dict) -> dict:
    def runs(name):
        return [r for r in cells[name]["runs"] if r["state"] == "done"]

    def values(name, metric):
        return [r["metrics"].get(metric) for r in runs(name)]

    a, b = values(h.cell, h.metric), values(h.versus, h.metric)
    undefined = [
        f"{name} seed {r['seed']}"
        for name in (h.cell, h.versus)
        for r in runs(name)
        if r["metrics"].get(h.metric) is None
    ]
    defined = None not in a and None not in b
    ratio = None
    if a and b and defined and np.mean(b) != 0:
        ratio = float(np.mean(a) / np.mean(b))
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
        "final": cells[h.cell]["final"] and cells[h.versus]["final"],
        "ratio": ratio,
        **hypothesis_test(h, a, b),
        "differences": {},
    }
    if out["refused"]:
        why = UNDEFINED.get(h.metric, "undefined")
        out["refused"] = f"{h.metric} is undefined ({why}) for {', '.join(undefined)}"
    for m in METRICS:
        x, y = values(h.cell, m), values(h.versus, m)
        iv = None if None in x or None in y else stats.welch_interval(x, y)
        out["differences"][m] = None if iv is None else iv.to_dict()
    return out


# ------------------------------------------------------------------------- markdown
def _num(x: float | None, digits: int) -> str:
    return "-" if x is None else f"{x:,.{digits}f}"


def _pm(iv: dict | None, digits: int) -> str:
    """A cell's metric: mean ± half width; the mean alone when there is no interval."""
    if iv is None:
        return "-"
    if iv.get("undefined"):
        return f"undefined in {iv['undefined']}/{iv['n']}"
    if iv.get("half_width") is None:
        same = f" (all {iv['n']} equal)" if iv.get("no_spread") else ""
        return _num(iv["estimate"], digits) + same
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


def _p(p: float | None) -> str:
    if p is None:
        return "-"
    return f"{p:.3f}" if p >= 0.001 else f"{p:.1e}"


def _prediction(h: dict) -> str:
    m = h["margin"]
    if h["better"] == "equal":
        return f"{h['metric']}: {1 - m:g} x versus < cell < {1 + m:g} x versus"
    k = "" if h["scale"] == 1 else f"{h['scale']:g} x "
    return f"{h['metric']}: cell {'>' if h['better'] == 'higher' else '<'} {k}versus"


def _test_text(h: dict, digits: int) -> tuple[str, str]:
    """(the estimate and its interval, the t values and df) of a hypothesis's test."""
    e, w = h["equivalence"], h["welch"]
    if e is not None and e["p"] is not None:
        m = h["margin"]
        bounds = (
            f"cell − {1 - m:g} versus ≥ {_num(e['lower_bound'], digits)}; "
            f"cell − {1 + m:g} versus ≤ {_num(e['upper_bound'], digits)} "
            f"(one-sided {1 - e['alpha']:.0%})"
        )
        (t_lo, t_hi), (df_lo, df_hi) = e["statistics"], e["dfs"]
        return bounds, f"t = {t_lo:.2f}, {t_hi:.2f} (df {df_lo:.1f}, {df_hi:.1f})"
    if w is not None and w["interval"] is not None:
        return _ci(w["interval"], digits), f"t = {w['statistic']:.2f} (df {w['df']:.1f})"
    return "-", "-"


def _verdict_text(h: dict) -> str:
    v = f"**{h['verdict']}**"
    if h["verdict"] == "refused":
        v += f": {h['refused']}"
    elif h["verdict"] == "no spread":
        v += f": {h['reason']}"
    if h["p"] is not None and not h["final"]:
        v += " (provisional: runs are still training)"
    return v


def markdown(doc: dict, png_name: str = "experiments.png") -> str:
    t, st = doc["table"], doc["status"]
    n = len(t["seeds"])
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
        f"- Seeds {', '.join(map(str, t['seeds']))} ({n} runs per cell). Evaluation: the same "
        f"{t['eval_episodes']} held-out episodes (seed {t['eval_seed']}) for every policy, "
        "deterministic (the policy's mean), each episode to its end (`pentapede.evaluation`, "
        "as `scripts/evaluate.py`).",
        "- Intervals: Student-t 95 % over a cell's done runs, mean ± t(0.975, n-1) s/√n, n",
        "  the runs done, shown on each row with its t (4.30 at n = 3, 12.71 at n = 2): wide,",
        "  as they should be. Values that are all equal get no interval (a zero spread over",
        "  three seeds is no evidence of a zero width).",
        "- Trained on: "
        + ("; ".join(st["trained_on"]) if st["trained_on"] else "nothing yet")
        + ".",
        "",
        "## The table",
        "",
        "| # | cell | runs | n, t | "
        + " | ".join(title for title, _ in COLUMNS.values())
        + f" | env steps to in-view {t['in_view_level']} | wall time to {t['in_view_level']} |",
        "|---|---|---|---|" + "---|" * (len(COLUMNS) + 2),
    ]
    for i, c in enumerate(doc["cells"], 1):
        done = sum(r["state"] == "done" for r in c["runs"])
        nt = f"{c['n']}, t = {c['t']:.2f}" if c["t"] is not None else f"{c['n']}, -"
        row = [str(i), f"`{c['name']}`: {c['title']}", f"{done}/{len(c['runs'])}", nt]
        row += [_pm(c["summary"][m], d) for m, (_, d) in COLUMNS.items()]
        row.append(_reach_text(c["steps_to_in_view"], 1e6, 1, " M"))
        row.append(_reach_text(c["wall_to_in_view"], 1.0, 0, " s"))
        lines.append(_row(row))
    hyps = doc["hypotheses"]
    lines += [
        "",
        "`in_view`: share of steps with the ball in the camera's view; `xy_distance`: base to",
        "ball in the plane, m, over the steps after each episode's first 5 s, undefined for a",
        "run none of whose episodes lasted 5 s (an early end must not score 0 m), read beside",
        "`settled_share`, the share of episodes that lasted 5 s (those it averages);",
        "`direction_error`: camera axis to ball, rad; `fall_rate`, `tree_collision_rate`:",
        "share of episodes with a fall, with any robot-tree contact; arm hits: steps in which",
        "the arm or camera overlapped a tree, the floor, the trunk or a leg, per 1,000 alive",
        "steps; return: the cell's own reward, so comparable only between cells of one reward",
        "(the cells' overrides below say which). A metric undefined for some of a cell's runs",
        "shows how many: a mean over the others would drop exactly the runs that failed.",
        f"Steps and wall time to in-view {t['in_view_level']}: from the training log's",
        "`train/in_view` (the share over all training envs, each episode's first seconds",
        f"included: a proxy), the first iteration whose {t['smooth_iterations']}-iteration",
        "running mean reaches the level; wall time since the run began, the wall time of",
        "each earlier call from the run's `calls.jsonl` (compiles and saves included) plus",
        "the time into the current one, on the devices named above (a population of K runs",
        "shared it). An interval when every seed reached it.",
        "",
        "## The hypotheses",
        "",
        "A directional hypothesis is Welch's two-sided test of mean(cell) - k mean(versus) = 0",
        "(k = 1 + margin for higher-is-better, 1 - margin for lower; Satterthwaite df). An",
        "equivalence hypothesis is TOST: two one-sided Welch tests at 5 % that the cell lies",
        "above (1 - margin) and below (1 + margin) times the versus mean; its p is the larger.",
        f"Holm's step-down correction over all {len(hyps)} hypotheses holds the family-wise",
        f"error at {100 * t['alpha']:g} % (a hypothesis not yet testable counts as p = 1).",
        f"Verdicts, on the Holm p: **supported** (below {t['alpha']:g}, the estimate on the",
        "predicted side), **refuted** (below it, on the other side: a result), **not",
        "resolved** (no evidence either way, which is no evidence of equality), **equivalent**",
        "(TOST's Holm p below it),",
        "**not shown equivalent**; **refused** when a run left the metric undefined, **no",
        "spread** when both cells' values are all equal. The interval shown is the unadjusted",
        "95 % one of the difference. Decide on it, not on the cells' own intervals: those may",
        "overlap while the difference's interval excludes 0.",
        "",
        "| hypothesis | cell vs versus | predicted | cell | versus | n | "
        "mean(cell) - k mean(versus), 95 % | t (df) | p | Holm p | verdict |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    cells = {c["name"]: c for c in doc["cells"]}
    for h in hyps:
        digits = COLUMNS[h["metric"]][1]
        test, tdf = _test_text(h, digits)
        row = [
            h["claim"],
            f"`{h['cell']}` vs `{h['versus']}`",
            _prediction(h),
            _pm(cells[h["cell"]]["summary"][h["metric"]], digits),
            _pm(cells[h["versus"]]["summary"][h["metric"]], digits),
            f"{len(h['cell_values'])} vs {len(h['versus_values'])}",
            test,
            tdf,
            _p(h["p"]),
            _p(h["p_holm"]),
            _verdict_text(h),
        ]
        lines.append(_row(row))
    lines += [
        "",
        "Beside each hypothesis (unadjusted Welch 95 % intervals of cell - versus):",
        "",
        "| hypothesis | ratio of means | settled_share, cell / versus | Δ in_view "
        "| Δ xy_distance (m) | Δ return |",
        "|---|---|---|---|---|---|",
    ]
    for h in hyps:
        settled = " / ".join(
            _pm(cells[name]["summary"]["settled_share"], 2) for name in (h["cell"], h["versus"])
        )
        row = [
            h["name"],
            _num(h["ratio"], 2),
            settled,
            _ci(h["differences"]["in_view"], 3),
            _ci(h["differences"]["xy_distance"], 2),
            _ci(h["differences"]["return"], 0),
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
        "Terminations. In the report's own cells only a fall ends an episode, as in the",
        "report (`env.arm_hit_ends_episode=false`): the moving arm can hit the trunk, a leg or",
        "the floor and the locked arm cannot, so ending episodes on arm hits would charge the",
        "eye-in-hand policies alone. Their arm hits are counted instead (arm hits / 1000",
        "steps). The occlusion cells keep teacher v2's safety recipe for both camera setups:",
        "tree contacts and arm hits end the episode. Only the moving arm can hit the trunk, a",
        "leg or the floor (a real arm could not pass through them): an asymmetry by design",
        "that can only cost the eye-in-hand cells; hence xy_distance is read beside",
        "settled_share.",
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
        "The memory cells' env states never come along: with the 16-step history a run's is",
        "21.6 kB an env (2.4 kB without), 507 MiB for three seeds of 8,192 envs, more than",
        "the 4 x `--pack-mb` (default 55: a pack and the repo must fit a device call's 64 MiB)",
        "that a pack tries to compress. Those runs restart their envs (staggered fresh",
        "episodes) at each call, so they are not bit-exact across calls; the others' are.",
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
    from pentapede.atomic_files import atomic_write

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
