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
call of under 10 minutes does a share and the next goes on. `pack`/`unpack` carry the
state between machines in a few files.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import re
import shutil
import tarfile
import time
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from teacher import checkpoint, population, report
from teacher import config as config_lib

METRICS = (
    "in_view",
    "xy_distance",
    "direction_error",
    "fall_rate",
    "tree_collision_rate",
    "return",
)
BETTER = ("higher", "lower")
STATES = ("done", "trained", "training", "pending", "diverged")
TABLE_FIELDS = ("train.total_steps", "train.phase1_steps", "train.seed")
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
_NAME = re.compile(r"^[a-z0-9][a-z0-9-]*$")


class ExperimentError(ValueError):
    """A bad cells file, or a run directory that the cells file no longer describes."""


@dataclasses.dataclass(frozen=True)
class Cell:
    """One row of the table: a preset and its overrides; `phase1_share` of the budget is phase 1."""

    name: str
    title: str
    group: str
    preset: str
    phase1_share: float
    overrides: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class Hypothesis:
    """mean(cell) against (1 +- margin) mean(versus) on `metric`, `better` higher or lower."""

    name: str
    claim: str
    cell: str
    versus: str
    metric: str
    better: str
    margin: float = 0.0


@dataclasses.dataclass(frozen=True)
class Table:
    """The cells file, resolved."""

    total_steps: int
    seeds: tuple[int, ...]
    eval_seed: int
    eval_episodes: int
    in_view_level: float
    smooth_iterations: int
    overrides: tuple[str, ...]
    cells: tuple[Cell, ...]
    hypotheses: tuple[Hypothesis, ...]
    source: str

    def cell(self, name: str) -> Cell:
        for c in self.cells:
            if c.name == name:
                return c
        raise ExperimentError(f"no cell {name!r} in {self.source}")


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


# ------------------------------------------------------------------------- the table
def _need(ok: bool, where: str, message: str) -> None:
    if not ok:
        raise ExperimentError(f"{where}: {message}")


def load_table(
    path: str | Path,
    total_steps: int | None = None,
    seeds: Sequence[int] | None = None,
    eval_episodes: int | None = None,
) -> Table:
    """Read and check a cells file; the keyword arguments override its [table] values."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ExperimentError(f"{path}: {e}") from None
    where = str(path)
    t = dict(raw.get("table", {}))
    known = {
        "total_steps",
        "seeds",
        "eval_seed",
        "eval_episodes",
        "in_view_level",
        "smooth_iterations",
        "overrides",
    }
    _need(not set(t) - known, where, f"unknown [table] keys {sorted(set(t) - known)}")
    table = Table(
        total_steps=int(total_steps if total_steps is not None else t.get("total_steps", 0)),
        seeds=tuple(int(s) for s in (seeds if seeds is not None else t.get("seeds", ()))),
        eval_seed=int(t.get("eval_seed", 1000)),
        eval_episodes=int(
            eval_episodes if eval_episodes is not None else t.get("eval_episodes", 256)
        ),
        in_view_level=float(t.get("in_view_level", 0.9)),
        smooth_iterations=int(t.get("smooth_iterations", 10)),
        overrides=tuple(t.get("overrides", ())),
        cells=tuple(_cell(c, where) for c in raw.get("cell", ())),
        hypotheses=tuple(_hypothesis(h, where) for h in raw.get("hypothesis", ())),
        source=where,
    )
    _need(table.total_steps > 0, where, "table.total_steps must be > 0")
    _need(len(table.seeds) > 0, where, "table.seeds must list at least one seed")
    _need(len(set(table.seeds)) == len(table.seeds), where, "table.seeds must be distinct")
    _need(
        all(0 <= s < 1000 for s in table.seeds),
        where,
        "training seeds lie in [0, 1000): seeds >= 1000 are held out for evaluation",
    )
    _need(table.eval_seed >= 1000, where, "table.eval_seed must be a held-out seed (>= 1000)")
    _need(table.eval_episodes > 0, where, "table.eval_episodes must be > 0")
    _need(0 < table.in_view_level <= 1, where, "table.in_view_level must lie in (0, 1]")
    _need(table.smooth_iterations >= 1, where, "table.smooth_iterations must be >= 1")
    names = [c.name for c in table.cells]
    _need(len(names) > 0, where, "no [[cell]]")
    _need(len(set(names)) == len(names), where, f"cell names must be distinct: {names}")
    for h in table.hypotheses:
        for name in (h.cell, h.versus):
            _need(name in names, where, f"hypothesis {h.name!r} names no cell {name!r}")
    return table


def _cell(raw: dict, where: str) -> Cell:
    known = {"name", "title", "group", "preset", "phase1_share", "overrides"}
    name = str(raw.get("name", ""))
    _need(bool(_NAME.match(name)), where, f"cell name {name!r}: lowercase letters, digits, '-'")
    _need(not set(raw) - known, where, f"cell {name}: unknown keys {sorted(set(raw) - known)}")
    _need(
        raw.get("preset") in config_lib.PRESETS,
        where,
        f"cell {name}: preset must be one of {sorted(config_lib.PRESETS)}",
    )
    share = float(raw.get("phase1_share", 0.0))
    _need(0.0 <= share < 1.0, where, f"cell {name}: phase1_share must lie in [0, 1)")
    overrides = tuple(str(o) for o in raw.get("overrides", ()))
    for o in overrides:
        key = o.split("=", 1)[0].strip()
        _need(key not in TABLE_FIELDS, where, f"cell {name}: {key} is set by the table")
    return Cell(
        name=name,
        title=str(raw.get("title", name)),
        group=str(raw.get("group", "")),
        preset=raw["preset"],
        phase1_share=share,
        overrides=overrides,
    )


def _hypothesis(raw: dict, where: str) -> Hypothesis:
    known = {"name", "claim", "cell", "versus", "metric", "better", "margin"}
    name = str(raw.get("name", ""))
    _need(
        not set(raw) - known, where, f"hypothesis {name}: unknown keys {sorted(set(raw) - known)}"
    )
    _need(
        raw.get("metric") in METRICS, where, f"hypothesis {name}: metric must be one of {METRICS}"
    )
    _need(raw.get("better") in BETTER, where, f"hypothesis {name}: better must be one of {BETTER}")
    margin = float(raw.get("margin", 0.0))
    _need(0.0 <= margin < 1.0, where, f"hypothesis {name}: margin must lie in [0, 1)")
    return Hypothesis(
        name=name,
        claim=str(raw.get("claim", name)),
        cell=str(raw.get("cell")),
        versus=str(raw.get("versus")),
        metric=raw["metric"],
        better=raw["better"],
        margin=margin,
    )


def cell_config(table: Table, cell: Cell, seed: int) -> config_lib.Config:
    """The run's resolved Config: preset, the cell's overrides, the table's, then budget,
    phase 1 (phase1_share of the budget in whole iterations) and seed."""
    try:
        cfg = config_lib.make_config(cell.preset, list(cell.overrides) + list(table.overrides))
        batch = cfg.train.num_envs * cfg.train.horizon
        phase1 = round(cell.phase1_share * table.total_steps / batch) * batch
        fields = (table.total_steps, phase1, seed)
        return config_lib.apply_overrides(
            cfg, [f"{k}={v}" for k, v in zip(TABLE_FIELDS, fields, strict=True)]
        )
    except (config_lib.ConfigError, ValueError) as e:
        raise ExperimentError(f"{table.source}: cell {cell.name}: {e}") from None


def check_cell(table: Table, cell: Cell) -> config_lib.Config:
    """Resolve every seed's config, check that they train together and that the env makes
    what the networks read (it builds the env); returns the first seed's config."""
    import pentapede
    from teacher import ppo, trainer

    cfgs = [cell_config(table, cell, s) for s in table.seeds]
    try:
        population.check_population(cfgs)
        for phase in (1, 2):
            env = pentapede.make_env(**trainer.phase_env_overrides(cfgs[0], phase))
            ppo.env_spec(env, cfgs[0])
    except (config_lib.ConfigError, ValueError) as e:
        raise ExperimentError(f"{table.source}: cell {cell.name}: {e}") from None
    return cfgs[0]


def env_steps_per_run(table: Table, cell: Cell) -> int:
    """The env steps a run really takes: whole iterations up to the budget."""
    cfg = cell_config(table, cell, table.seeds[0])
    return config_lib.iterations(cfg) * cfg.train.num_envs * cfg.train.horizon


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


def _check_same_config(directory: Path, expected: config_lib.Config, table: Table) -> None:
    saved = checkpoint.read_config(directory)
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
        note = json.loads((run / DIVERGED).read_text()).get("message", "")
        return RunState(cell.name, seed, "diverged", note=note)
    if (run / checkpoint.CHECKPOINT).is_file():
        _check_same_config(run, cfg, table)
        counters = checkpoint.load_checkpoint(run).counters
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
def cumulative_times(records: Sequence[dict]) -> list[float]:
    """Wall seconds since the run's start at each record, across resumed calls: `time_s`
    restarts at each call (trainer.train's clock), so each restart adds the last time."""
    out, offset, last = [], 0.0, 0.0
    for r in records:
        t = float(r.get("time_s", 0.0))
        if t < last:
            offset += last
        last = t
        out.append(offset + t)
    return out


def time_to_level(
    records: Sequence[dict], key: str, level: float, window: int
) -> tuple[int | None, float | None]:
    """(env steps, wall s) at the first record where the running mean of `key` over the
    last `window` records reaches `level`; (None, None) if it never does."""
    times = cumulative_times(records)
    values: list[float] = []
    for r, t in zip(records, times, strict=True):
        v = r.get(key)
        values.append(float(v) if v is not None else math.nan)
        recent = values[-window:]
        if len(recent) == window and np.nanmean(recent) >= level:
            return int(r["env_steps"]), float(t)
    return None, None


def downsample_curve(records: Sequence[dict], points: int = CURVE_POINTS) -> dict:
    """The learning curve in at most `points` bins of whole iterations: each key's mean
    over the bin (None where it has no value), env steps and wall time at the bin's end."""
    times = cumulative_times(records)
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


def record_call(run_dir: Path, size: int, start_iteration: int, result: Any, wall_s: float):
    """One line of calls.jsonl: who trained which iterations of this run, on what."""
    line = {
        "population": size,
        "from_iteration": start_iteration,
        "to_iteration": int(result.counters["iteration"]),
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
            seed=table.eval_seed, env=policy.env_overrides, wall_seconds=time.perf_counter() - t0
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
    steps, wall = time_to_level(
        records, "train/in_view", table.in_view_level, table.smooth_iterations
    )
    times = cumulative_times(records)
    summary = {
        "cell": cell.name,
        "seed": seed,
        "iterations": ckpt.counters["iteration"],
        "env_steps": ckpt.counters["env_steps"],
        "total_steps": ckpt.config.train.total_steps,
        "wall_s": times[-1] if times else None,
        "in_view_level": table.in_view_level,
        "smooth_iterations": table.smooth_iterations,
        "steps_to_in_view": steps,
        "wall_to_in_view": wall,
        "calls": report.read_metrics(run / CALLS),
        "evaluated_on": device_line(),
    }
    tmp = ship.with_name(f".{ship.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    checkpoint.save_checkpoint(tmp, ckpt.config, policy, ckpt.counters, ckpt.meta)
    metrics = {**metrics, "policy_dir": str(ship)}
    for name, payload in (
        ("eval.json", metrics),
        ("run.json", summary),
        ("curve.json", downsample_curve(records)),
    ):
        checkpoint.atomic_write(tmp / name, json.dumps(payload, indent=1).encode())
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
    checkpoint.atomic_write(run_dir / DIVERGED, json.dumps({"message": message}).encode())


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
                for k in e.members:
                    _mark_diverged(dirs[k], str(e))
                break  # the others stopped with a checkpoint: regroup them
            except trainer.TrainingDiverged as e:
                _mark_diverged(dirs[0], str(e))
                break
            for d, r in zip(dirs, results, strict=True):
                record_call(d, len(group), group[0].iteration, r, time.monotonic() - t0)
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
            log_fn(
                f"{cell.name}/{seed}: in_view {m['in_view']:.3f} xy {m['xy_distance']:.3f} m "
                f"return {m['return']:.1f} ({budget.eval_s:.0f} s) -> {ship}"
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


# --------------------------------------------------------------------- pack / unpack
PACK = "experiments.tgz"
PART_BYTES = 15 * 2**20
DOC_FILES = ("EXPERIMENTS.md", "experiments.json", "experiments.png")


def _pack_bytes(table: Table, layout: Layout, with_env_state: bool) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz", compresslevel=6) as tar:
        for s in table_states(table, layout):
            if s.state in ("training", "trained", "diverged"):
                run = layout.run_dir(s.cell, s.seed)
                for f in sorted(run.iterdir()):
                    env = f.name == checkpoint.ENV_STATE
                    keep_env = with_env_state and s.state == "training"
                    if f.is_file() and f.name != checkpoint.CURVES and (keep_env or not env):
                        tar.add(f, arcname=f"runs/{s.cell}/{s.seed}/{f.name}")
        if layout.data.is_dir():
            tar.add(layout.data, arcname="data", filter=_no_temporaries)
        for name in DOC_FILES:
            if (layout.docs / name).is_file():
                tar.add(layout.docs / name, arcname=f"docs/{name}")
    return buf.getvalue()


def _no_temporaries(info: tarfile.TarInfo) -> tarfile.TarInfo | None:
    return None if ".tmp" in info.name else info


def pack(
    table: Table,
    layout: Layout,
    out_dir: str | Path,
    limit_mb: float = 60.0,
    log_fn: Callable[[str], None] | None = print,
) -> list[Path]:
    """The unfinished runs (env states included while the whole fits in `limit_mb`),
    the shipped runs and the docs as experiments.tgz.NN parts of at most 15 MiB."""
    limit = limit_mb * 2**20
    env_files = [
        layout.run_dir(s.cell, s.seed) / checkpoint.ENV_STATE
        for s in table_states(table, layout)
        if s.state == "training"
    ]
    env_bytes = sum(f.stat().st_size for f in env_files if f.is_file())
    # an env state gzips to about 1/8 (12 % measured on 64 envs after 20 steps): a try
    # with them is hopeless beyond 4 x the limit (memory cells: 22 kB an env)
    hopeful = env_bytes < 4 * limit
    data = _pack_bytes(table, layout, with_env_state=hopeful)
    if not hopeful or len(data) > limit:
        if log_fn:
            log_fn(
                f"pack: the env states ({env_bytes / 2**20:.0f} MiB unpacked) do not fit in "
                f"{limit_mb} MiB: packing without them (those runs' resumes restart their envs)"
            )
        if hopeful:
            data = _pack_bytes(table, layout, with_env_state=False)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    parts = []
    for i in range(0, max(len(data), 1), PART_BYTES):
        path = out_dir / f"{PACK}.{i // PART_BYTES:02d}"
        checkpoint.atomic_write(path, data[i : i + PART_BYTES])
        parts.append(path)
    for old in out_dir.glob(f"{PACK}.*"):
        if old not in parts:
            old.unlink()
    if log_fn:
        log_fn(f"pack: {len(data) / 2**20:.1f} MiB in {len(parts)} part(s) in {out_dir}")
    return parts


def unpack(parts: Sequence[str | Path], layout: Layout, log_fn=print) -> None:
    """Replace the layout's runs, shipped runs and docs by those of a pack's parts."""
    parts = sorted(Path(p) for p in parts)
    data = b"".join(p.read_bytes() for p in parts)
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
        members = tar.getmembers()
        for m in members:
            top = m.name.split("/", 1)[0]
            if top not in ("runs", "data", "docs") or ".." in m.name.split("/"):
                raise ExperimentError(f"{parts[0]}: unexpected member {m.name!r}")
            if not (m.isfile() or m.isdir()):
                raise ExperimentError(f"{parts[0]}: {m.name!r} is not a file or a folder")
        roots = {"runs": layout.runs, "data": layout.data, "docs": layout.docs}
        for top in ("runs", "data"):
            if roots[top].exists():
                shutil.rmtree(roots[top])
            roots[top].mkdir(parents=True)
        layout.docs.mkdir(parents=True, exist_ok=True)
        for m in members:
            if not m.isfile():
                continue
            top, rest = m.name.split("/", 1)
            dest = roots[top] / rest
            dest.parent.mkdir(parents=True, exist_ok=True)
            checkpoint.atomic_write(dest, tar.extractfile(m).read())
    if log_fn:
        log_fn(f"unpacked {len(parts)} part(s) into {layout.runs}, {layout.data}, {layout.docs}")
