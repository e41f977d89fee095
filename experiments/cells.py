"""The comparison table's cells file (experiments/cells.toml), read, checked and resolved.

A `Table`: the budget, the seeds, the held-out evaluation, the cells (a teacher preset plus
dotted overrides each) and the hypotheses (each one metric of two cells). `load_table`
refuses, in one line, whatever would otherwise be misread or silently ignored;
`cell_config` resolves a run's whole Config. Trained by experiments/runner.py, reported by
experiments/report.py.
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from teacher import config as config_lib
from teacher import population_configs, presets
from teacher.overrides import apply_overrides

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
TABLE_FIELDS = ("train.total_steps", "train.phase1_steps", "train.seed")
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
        raw.get("preset") in presets.PRESETS,
        where,
        f"cell {name}: preset must be one of {sorted(presets.PRESETS)}",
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
        cfg = presets.make_config(cell.preset, list(cell.overrides) + list(table.overrides))
        batch = cfg.train.num_envs * cfg.train.horizon
        phase1 = round(cell.phase1_share * table.total_steps / batch) * batch
        fields = (table.total_steps, phase1, seed)
        return apply_overrides(cfg, [f"{k}={v}" for k, v in zip(TABLE_FIELDS, fields, strict=True)])
    except (config_lib.ConfigError, ValueError) as e:
        raise ExperimentError(f"{table.source}: cell {cell.name}: {e}") from None


def check_cell(table: Table, cell: Cell) -> config_lib.Config:
    """Resolve every seed's config, check that they train together and that the env makes
    what the networks read (it builds the env); returns the first seed's config."""
    import pentapede
    from teacher import ppo

    cfgs = [cell_config(table, cell, s) for s in table.seeds]
    try:
        population_configs.check_population(cfgs)
        for phase in (1, 2):
            env = pentapede.make_env(**config_lib.phase_env_overrides(cfgs[0], phase))
            ppo.env_spec(env, cfgs[0])
    except (config_lib.ConfigError, ValueError) as e:
        raise ExperimentError(f"{table.source}: cell {cell.name}: {e}") from None
    return cfgs[0]


def env_steps_per_run(table: Table, cell: Cell) -> int:
    """The env steps a run really takes: whole iterations up to the budget."""
    cfg = cell_config(table, cell, table.seeds[0])
    return config_lib.iterations(cfg) * cfg.train.num_envs * cfg.train.horizon
