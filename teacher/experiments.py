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
import gzip
import io
import json
import math
import os
import re
import shutil
import tarfile
import time
import tomllib
import zlib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from teacher import checkpoint, population, report
from teacher import config as config_lib

# The table's metrics, each a key of pentapede.evaluation's summary. xy_distance is None when
# no episode of a run lasted SETTLE_SECONDS; settled_share (the share that did) goes beside it.
METRICS = (
    "in_view",
    "xy_distance",
    "settled_share",
    "direction_error",
    "fall_rate",
    "tree_collision_rate",
    "arm_hits_per_1000_steps",
    "return",
)
# higher / lower: a directional Welch test; equal: TOST equivalence within +- margin
BETTER = ("higher", "lower", "equal")
ALPHA = 0.05  # each hypothesis's level, family-wise over the table's hypotheses (Holm)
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
    """mean(cell) against (1 +- margin) mean(versus) on `metric`: `better` higher or lower
    (a directional test), or equal (equivalence: within +- margin of mean(versus))."""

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


# TOML types a value may have: (test, what the refusal calls it)
def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


_KINDS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "int": (_is_int, "an integer"),
    "number": (lambda v: _is_int(v) or isinstance(v, float), "a number"),
    "str": (lambda v: isinstance(v, str), "a string"),
    "ints": (lambda v: isinstance(v, list) and all(map(_is_int, v)), "a list of integers"),
    "strs": (
        lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v),
        "a list of strings",
    ),
}


def _get(raw: dict, key: str, kind: str, default: Any, where: str, owner: str) -> Any:
    """raw[key] (or `default` when absent) if it has the TOML type `kind`, else a refusal
    that names `owner`.key, the type wanted and the value given."""
    if key not in raw:
        return default
    value = raw[key]
    test, wanted = _KINDS[kind]
    _need(test(value), where, f"{owner}{key} must be {wanted}, got {value!r}")
    if kind == "number":
        return float(value)
    return tuple(value) if kind in ("ints", "strs") else value


def _key(override: str) -> str:
    return override.split("=", 1)[0].strip()


def _distinct_keys(overrides: Sequence[str], where: str, owner: str) -> None:
    """Refuse a list that sets one key twice: the first value would be silently ignored."""
    keys = [_key(o) for o in overrides]
    twice = sorted({k for k in keys if keys.count(k) > 1})
    _need(not twice, where, f"{owner} set {', '.join(twice)} more than once")


def load_table(
    path: str | Path,
    total_steps: int | None = None,
    seeds: Sequence[int] | None = None,
    eval_episodes: int | None = None,
    overrides: Sequence[str] = (),
    overrides_from: str = "--override",
) -> Table:
    """Read and check a cells file; the keyword arguments override its [table] values, and
    `overrides` (named `overrides_from` in refusals) go after its table-wide overrides.

    Refused, each with one line: a value of the wrong type; a table-wide override of a
    setting the table makes itself (budget, phase 1, seed) or that a cell sets (the cell's
    value would be silently replaced); a key set twice in one list; a budget whose phase 1
    rounds to no iteration, or to all of them; a hypothesis of a cell against itself, or two
    of one name."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise ExperimentError(f"{path}: {e}") from None
    where = str(path)
    t = raw.get("table", {})
    _need(isinstance(t, dict), where, "[table] must be a table")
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
    for name in ("cell", "hypothesis"):
        items = raw.get(name, [])
        _need(
            isinstance(items, list) and all(isinstance(i, dict) for i in items),
            where,
            f"{name} must be an array of tables ([[{name}]])",
        )
    get = lambda key, kind, default: _get(t, key, kind, default, where, "table.")  # noqa: E731
    own_overrides = get("overrides", "strs", ())
    _distinct_keys(own_overrides, where, "table.overrides")
    _distinct_keys(overrides, where, overrides_from)
    table = Table(
        total_steps=total_steps if total_steps is not None else get("total_steps", "int", 0),
        seeds=tuple(seeds) if seeds is not None else get("seeds", "ints", ()),
        eval_seed=get("eval_seed", "int", 1000),
        eval_episodes=(
            eval_episodes if eval_episodes is not None else get("eval_episodes", "int", 256)
        ),
        in_view_level=get("in_view_level", "number", 0.9),
        smooth_iterations=get("smooth_iterations", "int", 10),
        overrides=own_overrides + tuple(overrides),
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
    for o in table.overrides:
        source = "table.overrides" if o in own_overrides else overrides_from
        _need(
            _key(o) not in TABLE_FIELDS,
            where,
            f"{source} {o}: {_key(o)} is set by the table itself (total_steps, seeds and each "
            "cell's phase1_share), so this value would be ignored",
        )
    names = [c.name for c in table.cells]
    _need(len(names) > 0, where, "no [[cell]]")
    _need(len(set(names)) == len(names), where, f"cell names must be distinct: {names}")
    for cell in table.cells:
        _check_cell_settings(table, cell, own_overrides, overrides_from)
    hypotheses = [h.name for h in table.hypotheses]
    twice = sorted({n for n in hypotheses if hypotheses.count(n) > 1})
    _need(not twice, where, f"hypothesis names must be distinct: {', '.join(twice)} twice")
    for h in table.hypotheses:
        for name in (h.cell, h.versus):
            _need(name in names, where, f"hypothesis {h.name!r} names no cell {name!r}")
        _need(h.cell != h.versus, where, f"hypothesis {h.name!r} compares {h.cell} with itself")
    return table


def _check_cell_settings(table: Table, cell: Cell, own: Sequence[str], extra_from: str) -> None:
    """A cell's config resolves; no table-wide override replaces what the cell sets; phase 1
    is whole iterations short of the budget."""
    where = table.source
    mine = {_key(o) for o in cell.overrides}
    for o in table.overrides:
        source = "table.overrides" if o in own else extra_from
        _need(
            _key(o) not in mine,
            where,
            f"{source} {o} would replace cell {cell.name}'s own {_key(o)}: set it in the cell",
        )
    cfg = cell_config(table, cell, table.seeds[0])
    if cell.phase1_share > 0:
        batch = cfg.train.num_envs * cfg.train.horizon
        total_it = config_lib.iterations(cfg)
        phase1_it = cfg.train.phase1_steps // batch
        _need(
            0 < phase1_it < total_it,
            where,
            f"cell {cell.name}: phase1_share {cell.phase1_share:g} of {table.total_steps:,} env "
            f"steps is {phase1_it} of its {total_it} iterations of {batch:,} steps "
            "(num_envs x horizon): both phases need at least one; give a larger budget or "
            "a smaller batch",
        )


def _cell(raw: dict, where: str) -> Cell:
    known = {"name", "title", "group", "preset", "phase1_share", "overrides"}
    name = raw.get("name", "")
    _need(
        isinstance(name, str) and bool(_NAME.match(name)),
        where,
        f"cell name {name!r}: lowercase letters, digits, '-'",
    )
    _need(not set(raw) - known, where, f"cell {name}: unknown keys {sorted(set(raw) - known)}")
    get = lambda key, kind, default: _get(raw, key, kind, default, where, f"cell {name}: ")  # noqa: E731
    _need(
        raw.get("preset") in config_lib.PRESETS,
        where,
        f"cell {name}: preset must be one of {sorted(config_lib.PRESETS)}",
    )
    share = get("phase1_share", "number", 0.0)
    _need(0.0 <= share < 1.0, where, f"cell {name}: phase1_share must lie in [0, 1)")
    overrides = get("overrides", "strs", ())
    _distinct_keys(overrides, where, f"cell {name}: overrides")
    for o in overrides:
        _need(_key(o) not in TABLE_FIELDS, where, f"cell {name}: {_key(o)} is set by the table")
    return Cell(
        name=name,
        title=get("title", "str", name),
        group=get("group", "str", ""),
        preset=raw["preset"],
        phase1_share=share,
        overrides=overrides,
    )


def _hypothesis(raw: dict, where: str) -> Hypothesis:
    known = {"name", "claim", "cell", "versus", "metric", "better", "margin"}
    name = raw.get("name", "")
    _need(isinstance(name, str) and name != "", where, f"hypothesis name {name!r}: a string")
    _need(
        not set(raw) - known, where, f"hypothesis {name}: unknown keys {sorted(set(raw) - known)}"
    )
    get = lambda key, kind, default: _get(raw, key, kind, default, where, f"hypothesis {name}: ")  # noqa: E731
    _need(
        raw.get("metric") in METRICS, where, f"hypothesis {name}: metric must be one of {METRICS}"
    )
    _need(raw.get("better") in BETTER, where, f"hypothesis {name}: better must be one of {BETTER}")
    margin = get("margin", "number", 0.0)
    _need(0.0 <= margin < 1.0, where, f"hypothesis {name}: margin must lie in [0, 1)")
    _need(
        raw["better"] != "equal" or margin > 0,
        where,
        f'hypothesis {name}: better = "equal" needs a margin > 0 (the equivalence bounds)',
    )
    return Hypothesis(
        name=name,
        claim=get("claim", "str", name),
        cell=get("cell", "str", ""),
        versus=get("versus", "str", ""),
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
    metrics = {**metrics, "policy_dir": str(ship)}
    for name, payload in (
        ("eval.json", metrics),
        ("run.json", summary),
        ("curve.json", downsample_curve(records, calls=calls)),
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
    limit_mb: float = 55.0,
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
    # with them is hopeless beyond 4 x the limit (memory cells: 21.6 kB an env, 507 MiB for
    # 3 x 8192 envs, so their env states never come along at the default 55 MiB)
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


_PART = re.compile(re.escape(PACK) + r"\.(\d{2,})$")


def check_pack_parts(parts: Sequence[str | Path]) -> list[Path]:
    """The parts of one pack in order: files named experiments.tgz.00, .01, ... with none
    missing, the first a gzip stream; ExperimentError (one line) otherwise."""
    paths = [Path(p) for p in parts]
    for p in paths:
        if not p.is_file():
            raise ExperimentError(f"{p}: no such file (give the parts {PACK}.NN of a pack)")
        if not _PART.match(p.name):
            raise ExperimentError(f"{p} is not a part of a pack: its name is not {PACK}.NN")
    paths.sort(key=lambda p: int(_PART.match(p.name).group(1)))
    numbers = [int(_PART.match(p.name).group(1)) for p in paths]
    if numbers != list(range(len(paths))):
        missing = sorted(set(range(max(numbers) + 1)) - set(numbers))
        detail = f"{PACK}.{missing[0]:02d} is missing" if missing else "a part is given twice"
        raise ExperimentError(f"{paths[0].parent}: {detail}; give every part of the pack")
    with open(paths[0], "rb") as f:
        if f.read(2) != b"\x1f\x8b":
            raise ExperimentError(f"{paths[0]} is not a pack: it is not gzip data")
    return paths


def unpack(parts: Sequence[str | Path], layout: Layout, log_fn=print) -> None:
    """Replace the layout's runs, shipped runs and docs by those of a pack's parts. The
    whole pack is read and checked (gzip's CRC, every member) before anything is replaced."""
    parts = check_pack_parts(parts)
    try:
        raw = gzip.decompress(b"".join(p.read_bytes() for p in parts))
        tar = tarfile.open(fileobj=io.BytesIO(raw), mode="r:")
        members = tar.getmembers()
    except (OSError, EOFError, zlib.error, tarfile.TarError) as e:
        raise ExperimentError(
            f"{parts[0]}: a cut or corrupt pack ({type(e).__name__}: {e}); give every part of "
            "one pack, as the call that made it wrote them"
        ) from None
    with tar:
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
