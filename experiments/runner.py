"""The report's comparisons as one table: cells x seeds, trained, evaluated and shipped.

`run_table` trains what is missing in populations of up to K seeds of one cell
(teacher/population.py), each population resumed from its checkpoints where the last call
stopped, then evaluates and ships every trained run, within a wall-clock budget: a GPU
call of under 10 minutes does a share and the next goes on. The cells file is read by
experiments/cells.py, the runs' folders and states are experiments/run_states.py's;
experiments/packing.py carries the state between machines in a few files.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from experiments.cells import Cell, ExperimentError, Table, cell_config
from experiments.curves import downsample_curve, run_wall_s, time_to_level
from experiments.run_states import CALLS, DIVERGED, Layout, RunState, run_state, table_states
from pentapede import atomic_files, matmul_precision, provenance
from teacher import checkpoint, population, population_configs, report
from teacher import config as config_lib


# ------------------------------------------------------------------ evaluate and ship
def record_call(
    run_dir: Path,
    cfg: config_lib.Config,
    size: int,
    start: int,
    end: int,
    wall_s: float,
    resumed_envs: str | None = None,
):
    """One line of calls.jsonl: who trained iterations start to end of this run, on what;
    ``resumed_envs``, a resume's (TrainResult's: restored or restarted; None: not known)."""
    line = {
        "population": size,
        "from_iteration": start,
        "to_iteration": end,
        "wall_s": round(wall_s, 3),
        **provenance.device(cfg.train.matmul_precision),  # what the training ran under
    }
    if resumed_envs is not None:  # a fresh start's is None
        line["resumed_envs"] = resumed_envs
    report.append_metrics(run_dir / CALLS, line)


def make_evaluator(table: Table) -> Callable[[Path], dict]:
    """evaluate(run_dir) -> the eval metrics of its final policy on the table's held-out
    episodes. The policy's arrays are arguments of the jitted episode and the runs of a
    cell share its env and act function, so they share one trace and one compile."""
    import teacher
    from pentapede import evaluation

    cells: dict[str, tuple] = {}  # config but for the seed -> (env, act_fn)

    def evaluate(run_dir: Path) -> dict:
        policy = teacher.load_policy(run_dir)
        key = config_lib.to_json(population_configs.without_seed(policy.config))
        if key not in cells:  # equal configs but for the seed act alike: one act_fn
            apply_fn = policy.apply_fn
            cells[key] = (policy.make_env(), lambda s, arrays: apply_fn(*arrays, s.obs))
        env, act_fn = cells[key]
        policy.check_env(env)
        t0 = time.perf_counter()
        arrays = (policy.params, policy.obs_stats)
        with matmul_precision.at(policy.matmul_precision):  # its training's
            # XLA's own GPU ops, as the table's first 24 runs were evaluated: its cells alike
            metrics = evaluation.evaluate(
                env, act_fn, table.eval_episodes, table.eval_seed, params=arrays, ops="default"
            )
            metrics.update(
                seed=table.eval_seed,
                env=policy.env_overrides,
                wall_seconds=time.perf_counter() - t0,
                # the checkpoint hash is the run's here; ship_run names the shipped file's
                provenance=provenance.describe(
                    env.mj_model, provenance.sha256_file(run_dir / checkpoint.CHECKPOINT)
                ),
            )
        return metrics

    return evaluate


def ship_run(table: Table, layout: Layout, cell: Cell, seed: int, metrics: dict) -> Path:
    """Write the run's policy, config, evaluation, summary and curve to its ship folder
    (a temporary folder renamed into place)."""
    run = layout.run_dir(cell.name, seed)
    ship = layout.ship_dir(cell.name, seed)
    ckpt = checkpoint.load_checkpoint(run)
    state = ckpt.training_state
    policy = {
        "params": {"actor": state["params"]["actor"]},
        "obs_stats": {"actor": state["obs_stats"]["actor"]},
    }
    records = report.read_metrics(run / checkpoint.METRICS)
    calls = report.read_metrics(run / CALLS)
    steps, wall = time_to_level(
        records, "train/in_view", table.in_view_level, table.smooth_iterations, calls
    )
    summary = {
        "cell": cell.name,
        "seed": seed,
        "iterations": ckpt.counters["iteration"],
        "env_steps": ckpt.counters["env_steps"],
        "total_steps": ckpt.config.train.total_steps,
        "wall_s": round(run_wall_s(records, calls), 3),
        "in_view_level": table.in_view_level,
        "smooth_iterations": table.smooth_iterations,
        "steps_to_in_view": steps,
        "wall_to_in_view": wall,
        "calls": calls,
        "evaluated_on": metrics["provenance"]["device"],
    }
    tmp = ship.with_name(f".{ship.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    checkpoint.save_checkpoint(tmp, ckpt.config, policy, ckpt.counters, ckpt.meta)
    shipped_sha = provenance.sha256_file(tmp / checkpoint.CHECKPOINT)  # the actor's params
    metrics = {**metrics, "policy_dir": layout.shown(ship)}
    metrics["provenance"] = {**metrics["provenance"], "checkpoint_sha256": shipped_sha}
    for name, payload in (
        ("eval.json", metrics),
        ("run.json", summary),
        ("curve.json", downsample_curve(records, calls=calls)),
    ):
        atomic_files.atomic_write(tmp / name, json.dumps(payload, indent=1).encode())
    if ship.exists():
        shutil.rmtree(ship)
    ship.parent.mkdir(parents=True, exist_ok=True)
    os.replace(tmp, ship)
    return ship


# ---------------------------------------------------------------------- the schedule
@dataclasses.dataclass
class Budget:
    """The call's wall-clock budget (None = unlimited) and what it has learnt of costs."""

    max_minutes: float | None
    start: float = dataclasses.field(default_factory=time.monotonic)
    eval_s: float = 60.0  # a guess until the first evaluation of this call is timed

    def left_s(self) -> float:
        if self.max_minutes is None:
            return math.inf
        return 60 * self.max_minutes - (time.monotonic() - self.start)


# Never start a population with less left: its compile (about a minute on a GPU) would buy
# too little training, and a call that ends early gives the machine back sooner.
START_S = 180.0


def _groups(states: Sequence[RunState], size: int) -> list[list[RunState]]:
    """Unfinished runs of one cell, by iteration reached, in populations of up to `size`."""
    by_it: dict[int, list[RunState]] = {}
    for s in states:
        if s.state in ("pending", "training"):
            by_it.setdefault(s.iteration, []).append(s)
    out = []
    for it in sorted(by_it, reverse=True):  # the furthest first: it finishes soonest
        runs = by_it[it]
        out += [runs[i : i + size] for i in range(0, len(runs), size)]
    return out


def _mark_diverged(run_dir: Path, message: str) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_files.atomic_write(run_dir / DIVERGED, json.dumps({"message": message}).encode())


def _train_cell(table, layout, cell, size, budget, max_iterations, log_fn) -> bool:
    """Train the cell's unfinished runs; False once the call's time is up."""
    from teacher import trainer

    while True:
        states = [run_state(table, layout, cell, s) for s in table.seeds]
        groups = _groups(states, size)
        if not groups:
            return True
        for group in groups:
            if budget.left_s() < START_S:
                return False
            cfgs = [cell_config(table, cell, s.seed) for s in group]
            dirs = [layout.run_dir(cell.name, s.seed) for s in group]
            seeds = ", ".join(str(s.seed) for s in group)
            if log_fn:
                log_fn(f"== {cell.name} seeds {seeds}: from iteration {group[0].iteration}")
            minutes = None if budget.max_minutes is None else (budget.left_s() - 30) / 60
            t0 = time.monotonic()
            try:
                results = population.train_population(
                    cfgs,
                    dirs,
                    resume=group[0].state == "training",
                    max_minutes=minutes,
                    max_iterations=max_iterations,
                    log_fn=log_fn,
                )
            except population.PopulationDiverged as e:
                wall = time.monotonic() - t0
                for k, d in enumerate(dirs):  # the others stopped with a checkpoint
                    if k in e.members:
                        _mark_diverged(d, str(e))
                    else:
                        end = checkpoint.load_checkpoint(d).counters["iteration"]
                        resumed = e.resumed_envs[k]
                        record_call(d, cfgs[k], len(group), group[0].iteration, end, wall, resumed)
                break  # regroup the others
            except trainer.TrainingDiverged as e:
                _mark_diverged(dirs[0], str(e))
                break
            wall = time.monotonic() - t0
            for d, c, r in zip(dirs, cfgs, results, strict=True):
                end = int(r.counters["iteration"])
                record_call(d, c, len(group), group[0].iteration, end, wall, r.resumed_envs)
            if results[0].stopped_early and max_iterations is None:
                return False  # out of time
        else:
            return True


def _ship_cell(table, layout, cell, budget, evaluate, log_fn) -> bool:
    """Evaluate and ship the cell's trained runs; False once the call's time is up."""
    for seed in table.seeds:
        if run_state(table, layout, cell, seed).state != "trained":
            continue
        if budget.left_s() < 1.5 * budget.eval_s:
            return False
        t0 = time.monotonic()
        metrics = evaluate(layout.run_dir(cell.name, seed))
        budget.eval_s = time.monotonic() - t0
        ship = ship_run(table, layout, cell, seed, metrics)
        if log_fn:
            m = metrics
            xy = "none lasted 5 s" if m["xy_distance"] is None else f"{m['xy_distance']:.3f} m"
            log_fn(
                f"{cell.name}/{seed}: in_view {m['in_view']:.3f} xy {xy} (settled "
                f"{m['settled_share']:.2f}) return {m['return']:.1f} ({budget.eval_s:.0f} s) "
                f"-> {ship}"
            )
    return True


def run_table(
    table: Table,
    layout: Layout,
    *,
    population_size: int = 3,
    max_minutes: float | None = None,
    max_iterations: int | None = None,
    only: Sequence[str] | None = None,
    after_each: Callable[[], None] | None = None,
    log_fn: Callable[[str], None] | None = print,
) -> list[RunState]:
    """Train, evaluate and ship what the table still lacks, cell by cell, within
    `max_minutes`; `max_iterations` caps each population call (tests). `after_each` runs
    after each cell that made progress (a pack, so that a killed call loses little).
    Returns the states."""
    if population_size < 1:
        raise ExperimentError("the population size must be >= 1")
    cells = [table.cell(n) for n in only] if only else list(table.cells)
    for cell in cells:  # refuse a stale folder before any work
        for seed in table.seeds:
            run_state(table, layout, cell, seed)
    budget = Budget(max_minutes)
    evaluate = make_evaluator(table)
    for cell in cells:
        before = [run_state(table, layout, cell, s) for s in table.seeds]
        more = _ship_cell(table, layout, cell, budget, evaluate, log_fn)
        more = more and _train_cell(
            table, layout, cell, population_size, budget, max_iterations, log_fn
        )
        more = more and _ship_cell(table, layout, cell, budget, evaluate, log_fn)
        changed = before != [run_state(table, layout, cell, s) for s in table.seeds]
        if after_each is not None and changed:
            after_each()
        if not more:
            if log_fn:
                log_fn("out of time for this call: the next one goes on from here")
            break
    return table_states(table, layout)
