"""Where the comparison table's runs live (a `Layout`) and where each stands (a `RunState`),
read from their folders; what `--status` prints.

  experiments/cells.toml          the table: budget, seeds, evaluation, cells, hypotheses
  runs/experiments/<cell>/<seed>/ working run directories in the trainer's layout (the
                                  whole checkpoint with the optimiser, env state, metrics);
                                  not committed
  data/experiments/<cell>/<seed>/ what ships: checkpoint.msgpack holding the policy alone
                                  (actor params, observation normaliser, counters, meta),
                                  config.json, eval.json, run.json, curve.json;
                                  `scripts/evaluate.py DIR` re-evaluates it
  docs/EXPERIMENTS.md, docs/experiments.json, docs/experiments.png   (experiments/report.py)

A run's state: pending (nothing yet), training (a checkpoint short of the budget), trained
(at the budget, not yet evaluated), done (shipped with its evaluation) or diverged.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from experiments.cells import Cell, ExperimentError, Table, cell_config, env_steps_per_run
from teacher import checkpoint
from teacher import config as config_lib

STATES = ("done", "trained", "training", "pending", "diverged")
DIVERGED = "diverged.json"
CALLS = "calls.jsonl"
SHIPPED = ("checkpoint.msgpack", "config.json", "eval.json", "run.json", "curve.json")


@dataclasses.dataclass(frozen=True)
class Layout:
    """The table's folders under one root: working runs, shipped runs, docs."""

    root: Path
    runs: Path
    data: Path
    docs: Path

    @classmethod
    def under(cls, root: str | Path) -> Layout:
        root = Path(root)
        return cls(
            root, root / "runs" / "experiments", root / "data" / "experiments", root / "docs"
        )

    def shown(self, path: Path) -> str:
        """`path` as the shipped files name it: relative to the root, so that a clone
        elsewhere reads the same JSON."""
        return str(path.relative_to(self.root))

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


def read_shipped(path: Path) -> Any:
    """A shipped run's JSON file (eval, run, curve); ExperimentError saying what to do if
    corrupt."""
    return read_json(path, f"re-evaluate the run, or move {path.parent} away to train it again")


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
        else "not done: python scripts/run_experiments.py goes on where this stopped"
    )
    return "\n".join(lines)
