"""The report's comparisons as one table: cells x seeds, trained, evaluated and shipped.

Where things live (a `Layout`):
  experiments/cells.toml          the table: budget, seeds, evaluation, cells, hypotheses
  runs/experiments/<cell>/<seed>/ working run directories in the trainer's layout (the
                                  whole checkpoint with the optimiser, env state, metrics);
                                  not committed
  data/experiments/<cell>/<seed>/ what ships: checkpoint.msgpack holding the policy alone
                                  (actor params, observation normaliser, counters, meta),
                                  config.json, eval.json, run.json, curve.json;
                                  `scripts/evaluate.py DIR` re-evaluates it
  docs/EXPERIMENTS.md, docs/experiments.json, docs/experiments.png   (teacher/experiment_report.py)

A run's state: pending (nothing yet), training (a checkpoint short of the budget), trained
(at the budget, not yet evaluated), done (shipped with its evaluation) or diverged.
`run_table` trains what is missing in populations of up to K seeds of one cell
(teacher/population.py), each population resumed from its checkpoints where the last call
stopped, then evaluates and ships every trained run, within a wall-clock budget: a GPU
call of under 10 minutes does a share and the next goes on. The cells file is read by
teacher/experiment_table.py; teacher/experiment_pack.py carries the state between machines
in a few files.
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
from typing import Any

import numpy as np

from pentapede import atomic_files, provenance
from teacher import checkpoint, population, report
from teacher import config as config_lib
from teacher.experiment_table import Cell, ExperimentError, Table, cell_config, env_steps_per_run

STATES = ("done", "trained", "training", "pending", "diverged")
CURVE_KEYS = (
    "train/in_view",
    "train/xy_distance",
    "train/direction_error",
    "train/fell",
    "train/tree_contact",
    "train/reward",
    "train/episode/return",
    "train/episode/length",
)
CURVE_POINTS = 200
DIVERGED = "diverged.json"
CALLS = "calls.jsonl"
SHIPPED = ("checkpoint.msgpack", "config.json", "eval.json", "run.json", "curve.json")


@dataclasses.dataclass(frozen=True)
class Layout:
    """The table's folders: working runs, shipped runs, docs."""

    runs: Path
    data: Path
    docs: Path

    @classmethod
    def under(cls, root: str | Path) -> Layout:
        root = Path(root)
        return cls(root / "runs" / "experiments", root / "data" / "experiments", root / "docs")

    def run_dir(self, cell: str, seed: int) -> Path:
        return self.runs / cell / str(seed)

    def ship_dir(self, cell: str, seed: int) -> Path:
        return self.data / cell / str(seed)


# ------------------------------------------------------------------------ run states
@dataclasses.dataclass(frozen=True)
class RunState:
    """Where one run of the table stands."""

    cell: str
    seed: int
    state: str  # one of STATES
    iteration: int = 0
    total_iterations: int = 0
    note: str = ""

    @property
    def label(self) -> str:
        if self.state == "training":
            return f"training {self.iteration}/{self.total_iterations}"
        return self.state


def _config_diff(a: config_lib.Config, b: config_lib.Config) -> str:
    """Dotted keys whose values differ, a=b for each."""

    def flat(d, prefix=""):
        out = {}
        for k, v in d.items():
            if isinstance(v, dict) and k != "env":
                out.update(flat(v, f"{prefix}{k}."))
            elif k == "env":
                out.update({f"env.{ek}": ev for ek, ev in v.items()})
            else:
                out[f"{prefix}{k}"] = v
        return out

    fa, fb = flat(config_lib.to_dict(a)), flat(config_lib.to_dict(b))
    keys = sorted(k for k in set(fa) | set(fb) if fa.get(k) != fb.get(k))
    return ", ".join(f"{k}: {fa.get(k)!r} there, {fb.get(k)!r} now" for k in keys)


def read_json(path: Path, then: str) -> Any:
    """A JSON file of a run; ExperimentError naming it and what to do (`then`) if corrupt."""
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ExperimentError(f"{path} is unreadable ({e}); {then}") from None


def _move_away(directory: Path) -> str:
    return f"move {directory} away (its run then starts again) or restore it from a pack"


def _check_same_config(directory: Path, expected: config_lib.Config, table: Table) -> None:
    try:
        saved = checkpoint.read_config(directory)
    except (checkpoint.CheckpointError, ValueError, TypeError, KeyError, AttributeError) as e:
        raise ExperimentError(
            f"{directory / checkpoint.CONFIG} is unreadable ({e}); {_move_away(directory)}"
        ) from None
    if saved != expected:
        raise ExperimentError(
            f"{directory} was trained with another config than {table.source} gives now "
            f"({_config_diff(saved, expected)}); move it away, or restore the cells file"
        )


def run_state(table: Table, layout: Layout, cell: Cell, seed: int) -> RunState:
    """The state of one run, from its folders; ExperimentError if they hold another config."""
    cfg = cell_config(table, cell, seed)
    total_it = config_lib.iterations(cfg)
    ship, run = layout.ship_dir(cell.name, seed), layout.run_dir(cell.name, seed)
    if all((ship / f).is_file() for f in SHIPPED):
        _check_same_config(ship, cfg, table)
        return RunState(cell.name, seed, "done", total_it, total_it)
    if (run / DIVERGED).is_file():
        then = f"delete it to train the run on from its last checkpoint, or {_move_away(run)}"
        marker = read_json(run / DIVERGED, then)
        if not isinstance(marker, dict) or not isinstance(marker.get("message"), str):
            raise ExperimentError(f"{run / DIVERGED} holds no message; {then}")
        return RunState(cell.name, seed, "diverged", note=marker["message"])
    if (run / checkpoint.CHECKPOINT).is_file():
        _check_same_config(run, cfg, table)
        try:
            counters = checkpoint.load_checkpoint(run).counters
        except checkpoint.CheckpointError as e:
            raise ExperimentError(f"{e}; {_move_away(run)}") from None
        state = "trained" if counters["env_steps"] >= cfg.train.total_steps else "training"
        return RunState(cell.name, seed, state, counters["iteration"], total_it)
    return RunState(cell.name, seed, "pending", 0, total_it)


def table_states(table: Table, layout: Layout) -> list[RunState]:
    return [run_state(table, layout, c, s) for c in table.cells for s in table.seeds]


def status_text(table: Table, layout: Layout) -> str:
    """What --status prints: a row per cell, a column per seed, then the totals."""
    states = table_states(table, layout)
    by = {(s.cell, s.seed): s for s in states}
    width = max(len(c.name) for c in table.cells) + 2
    lines = [
        f"{table.source}: {len(table.cells)} cells x {len(table.seeds)} seeds; runs in "
        f"{layout.runs}, shipped in {layout.data}",
        "cell".ljust(width) + "".join(f"seed {s}".ljust(22) for s in table.seeds) + "env steps",
    ]
    for c in table.cells:
        row = "".join(by[(c.name, s)].label.ljust(22) for s in table.seeds)
        lines.append(c.name.ljust(width) + row + f"{env_steps_per_run(table, c):,}")
    counts = {k: sum(s.state == k for s in states) for k in STATES}
    lines.append(
        f"done {counts['done']}/{len(states)}; trained, not yet evaluated {counts['trained']}; "
        f"training {counts['training']}; pending {counts['pending']}; "
        f"diverged {counts['diverged']}"
    )
    for s in states:
        if s.state == "diverged":
            lines.append(f"  {s.cell}/{s.seed} diverged: {s.note}")
    finished = counts["done"] + counts["diverged"] == len(states)
    lines.append(
        f"all done: {layout.docs / 'EXPERIMENTS.md'} holds the table"
        if finished
        else "not done: python scripts/experiments.py goes on where this stopped"
    )
    return "\n".join(lines)


# ------------------------------------------------------------------ curves and timing
def _stretches(records: Sequence[dict], calls: Sequence[dict]) -> list[tuple[int, int, float]]:
    """The records cut into the calls that logged them: (first index, end index, the call's
    wall seconds). A record belongs to the call of calls.jsonl whose (from_iteration,
    to_iteration] holds its iteration; records no call line covers (a call killed before it
    wrote its line) form stretches of their own, cut where trainer.train's clock `time_s`
    restarts, each lasting its last `time_s`."""
    out: list[list] = []
    last_t, last_call = math.inf, None
    for i, r in enumerate(records):
        it, t = int(r["iteration"]), float(r.get("time_s", 0.0))
        call = next((c for c in calls if c["from_iteration"] < it <= c["to_iteration"]), None)
        if not out or call is not last_call or (call is None and t < last_t):
            out.append([i, i + 1, 0.0])
        out[-1][1] = i + 1
        out[-1][2] = float(call["wall_s"]) if call is not None else t
        last_t, last_call = t, call
    return [tuple(x) for x in out]


def cumulative_times(records: Sequence[dict], calls: Sequence[dict] = ()) -> list[float]:
    """Wall seconds since the run's start at each record, across resumed calls: `time_s`
    (since its call began) plus the wall time of the calls before it, from calls.jsonl."""
    out, offset = [], 0.0
    for lo, hi, wall in _stretches(records, calls):
        out += [offset + float(r.get("time_s", 0.0)) for r in records[lo:hi]]
        offset += wall
    return out


def run_wall_s(records: Sequence[dict], calls: Sequence[dict]) -> float:
    """The run's wall time: every call's wall_s in calls.jsonl (compiles, saves and the
    population's shared iterations included), and the last time_s of any stretch of records
    that no call line covers."""
    return sum(wall for _, _, wall in _stretches(records, calls))


def time_to_level(
    records: Sequence[dict], key: str, level: float, window: int, calls: Sequence[dict] = ()
) -> tuple[int | None, float | None]:
    """(env steps, wall s) at the first record where the running mean of `key` over the
    last `window` records reaches `level`; (None, None) if it never does."""
    times = cumulative_times(records, calls)
    values: list[float] = []
    for r, t in zip(records, times, strict=True):
        v = r.get(key)
        values.append(float(v) if v is not None else math.nan)
        recent = values[-window:]
        if len(recent) == window and np.nanmean(recent) >= level:
            return int(r["env_steps"]), float(t)
    return None, None


def downsample_curve(
    records: Sequence[dict], points: int = CURVE_POINTS, calls: Sequence[dict] = ()
) -> dict:
    """The learning curve in at most `points` bins of whole iterations: each key's mean
    over the bin (None where it has no value), env steps and wall time at the bin's end."""
    times = cumulative_times(records, calls)
    n = len(records)
    edges = np.linspace(0, n, min(points, n) + 1).round().astype(int)
    out: dict[str, list] = {"env_steps": [], "time_s": [], "phase": []}
    out.update({k: [] for k in CURVE_KEYS})
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        if hi <= lo:
            continue
        chunk = records[lo:hi]
        out["env_steps"].append(int(chunk[-1]["env_steps"]))
        out["time_s"].append(round(times[hi - 1], 3))
        out["phase"].append(int(chunk[-1]["phase"]))
        for k in CURVE_KEYS:
            vals = [r[k] for r in chunk if r.get(k) is not None]
            out[k].append(float(np.mean(vals)) if vals else None)
    return out


# ------------------------------------------------------------------ evaluate and ship
def device_line() -> dict:
    import jax

    devices = jax.devices()
    return {
        "backend": jax.default_backend(),
        "device": devices[0].device_kind,
        "devices": len(devices),
    }


def record_call(run_dir: Path, size: int, start_iteration: int, end_iteration: int, wall_s: float):
    """One line of calls.jsonl: who trained which iterations of this run, on what."""
    line = {
        "population": size,
        "from_iteration": start_iteration,
        "to_iteration": end_iteration,
        "wall_s": round(wall_s, 3),
        **device_line(),
    }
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
        key = config_lib.to_json(population.without_seed(policy.config))
        if key not in cells:  # equal configs but for the seed act alike: one act_fn
            apply_fn = policy.apply_fn
            cells[key] = (policy.make_env(), lambda s, arrays: apply_fn(*arrays, s.obs))
        env, act_fn = cells[key]
        policy.check_env(env)
        t0 = time.perf_counter()
        arrays = (policy.params, policy.obs_stats)
        metrics = evaluation.evaluate(
            env, act_fn, table.eval_episodes, table.eval_seed, params=arrays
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
        "evaluated_on": device_line(),
    }
    tmp = ship.with_name(f".{ship.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    checkpoint.save_checkpoint(tmp, ckpt.config, policy, ckpt.counters, ckpt.meta)
    shipped_sha = provenance.sha256_file(tmp / checkpoint.CHECKPOINT)  # the actor's params
    metrics = {**metrics, "policy_dir": str(ship)}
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
                        record_call(d, len(group), group[0].iteration, end, wall)
                break  # regroup the others
            except trainer.TrainingDiverged as e:
                _mark_diverged(dirs[0], str(e))
                break
            for d, r in zip(dirs, results, strict=True):
                end = int(r.counters["iteration"])
                record_call(d, len(group), group[0].iteration, end, time.monotonic() - t0)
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
