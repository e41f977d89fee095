"""The table's documents, from the shipped runs alone: docs/experiments.json (every cell,
seed and metric), docs/EXPERIMENTS.md (the table and the hypotheses, with Student-t
intervals over seeds) and docs/experiments.png (learning curves: the seeds' mean and range).

The document (`collect`) and the hypotheses' tests and verdicts are here; its markdown is
experiments/report_markdown.py's, its plot experiments/report_plot.py's.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from experiments import stats
from experiments.cells import (
    ALPHA,
    METRICS,
    Hypothesis,
    Table,
    cell_config,
    env_steps_per_run,
)
from experiments.report_markdown import markdown
from experiments.report_plot import plot
from experiments.run_states import Layout, read_shipped, table_states

# why a run's metric can be None (pentapede.evaluation)
UNDEFINED = {"xy_distance": "no episode lasted 5 s"}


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


def _resumes(cells: list[dict]) -> dict[str, list[str]]:
    """The done runs' resumes (calls that went on from a checkpoint) by what their envs did
    (calls.jsonl's ``resumed_envs``: restored, restarted, or not recorded by older calls),
    each as ``cell seeds at iteration N``."""
    seeds: dict[tuple[str, str, int], list[int]] = {}
    for cell in cells:
        for r in cell["runs"]:
            if r["state"] != "done":
                continue
            for c in r["run"]["calls"]:
                if c["from_iteration"] > 0:
                    key = (c.get("resumed_envs", "not recorded"), cell["name"], c["from_iteration"])
                    seeds.setdefault(key, []).append(r["seed"])
    out: dict[str, list[str]] = {}
    for (what, name, it), ss in seeds.items():
        out.setdefault(what, []).append(f"{name} {', '.join(map(str, ss))} at {it}")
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
                run["directory"] = layout.shown(ship)
                run["metrics"] = read_shipped(ship / "eval.json")
                run["run"] = read_shipped(ship / "run.json")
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
    tests = tested_hypotheses(table, by_name)
    return {
        "generated_by": "scripts/run_experiments.py",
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
            "resumes": _resumes(cells),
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


def tested_hypotheses(table: Table, cells: dict) -> list[dict]:
    """Every hypothesis of the table tested on ``cells`` (name -> `collect`'s cell, its done
    runs' ``metrics``), Holm-corrected over the family, with its verdict."""
    tests = [_hypothesis(h, cells) for h in table.hypotheses]
    for h, p_holm in zip(tests, stats.holm([h["p"] for h in tests]), strict=True):
        h["p_holm"] = p_holm if h["p"] is not None else None
        h["verdict"] = verdict(h, p_holm)
    return tests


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


# ---------------------------------------------------------------------------- all
def write_report(table: Table, layout: Layout) -> list[Path]:
    """Write the JSON, the markdown and the plot into layout.docs; returns their paths."""
    from pentapede.atomic_files import atomic_write

    doc = collect(table, layout)
    layout.docs.mkdir(parents=True, exist_ok=True)
    paths = [layout.docs / n for n in ("experiments.json", "EXPERIMENTS.md", "experiments.png")]
    atomic_write(paths[0], (json.dumps(json_safe(doc), indent=1) + "\n").encode())
    atomic_write(paths[1], markdown(doc, paths[2].name).encode())
    plot(doc, layout, paths[2])
    return paths


def json_safe(x: Any) -> Any:
    """JSON-safe: non-finite floats become None."""
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
