"""The comparison table's hypotheses on its shipped evaluations (the GPU's) beside the same
runs' checkpoints evaluated again elsewhere (this CPU's, deterministic), in one report.

  python benchmarks/compare_table_evaluations.py --json docs/bench/table_evaluations.json

Each other evaluation is ``--evals DIR/<cell>_<seed>_<label>_<seed of the table>.json``, as
``python scripts/evaluate.py data/experiments/<cell>/<seed> --episodes 256 --seed 1000
--json ...`` writes it: the same episodes as the shipped one (refused otherwise) and the same
checkpoint (its sha256 against the shipped evaluation's). A cell enters the second column only
when every one of its done runs has such a file. The hypotheses are tested as
``run_experiments.py --report`` tests them (experiments/report.py: Welch or TOST, Holm over
the whole family) once on each set of evaluations, so a verdict that differs between the
columns is one the evaluation's noise decides, not the training.
"""

from __future__ import annotations

import copy
import json
import sys
from pathlib import Path

from pentapede import cli

PROG = "compare_table_evaluations.py"
ROOT = Path(__file__).resolve().parent.parent
SHOWN = ("fall_rate", "return", "in_view", "xy_distance")  # the per-cell rows' metrics


def other_evaluations(table, cells: dict, folder: Path, label: str) -> dict:
    """cell name -> a copy of its `collect` entry whose done runs carry the other metrics;
    cells missing any run's file are left out. ValueError on a file of other episodes or of
    another checkpoint."""
    out = {}
    for name, cell in cells.items():
        runs = [r for r in cell["runs"] if r["state"] == "done"]
        paths = [folder / f"{name}_{r['seed']}_{label}_{table.eval_seed}.json" for r in runs]
        if not runs or not all(p.is_file() for p in paths):
            continue
        entry = copy.deepcopy(cell)
        done = [r for r in entry["runs"] if r["state"] == "done"]
        for r, path in zip(done, paths, strict=True):
            other = json.loads(path.read_text())
            episodes = (other.get("episodes"), other.get("seed"))
            if episodes != (table.eval_episodes, table.eval_seed):
                raise ValueError(
                    f"{path}: {episodes[0]} episodes of seed {episodes[1]}, the table's "
                    f"{table.eval_episodes} of seed {table.eval_seed}"
                )
            mine = r["metrics"]["provenance"]["checkpoint_sha256"]
            if other["provenance"]["checkpoint_sha256"] != mine:
                raise ValueError(f"{path} evaluated another checkpoint than {r['directory']}")
            r["metrics"] = other
        out[name] = entry
    return out


def _mean(values: list) -> str:
    if None in values:
        return "undefined"
    return f"{sum(values) / len(values):.3f} ({', '.join(f'{v:.4g}' for v in values)})"


def _p(p) -> str:
    return "-" if p is None else f"{p:.3f}"


def markdown(cells: dict, other: dict, tests: list, other_tests: list, label: str) -> str:
    lines = [f"| cell | metric | shipped (GPU): mean (runs) | {label}: mean (runs) |",
             "|---|---|---|---|"]  # fmt: skip
    for name in other:
        for m in SHOWN:
            a = [r["metrics"].get(m) for r in cells[name]["runs"] if r["state"] == "done"]
            b = [r["metrics"].get(m) for r in other[name]["runs"] if r["state"] == "done"]
            lines.append(f"| `{name}` | {m} | {_mean(a)} | {_mean(b)} |")
    lines += ["", f"| hypothesis | metric | shipped: p, Holm p, verdict | {label}: p, Holm p, "
              "verdict |", "|---|---|---|---|"]  # fmt: skip
    for h, o in zip(tests, other_tests, strict=True):
        lines.append(
            f"| {h['name']} (`{h['cell']}` vs `{h['versus']}`) | {h['metric']} | "
            f"{_p(h['p'])}, {_p(h['p_holm'])}, {h['verdict']} | "
            f"{_p(o['p'])}, {_p(o['p_holm'])}, {o['verdict']} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = cli.Parser(__doc__, prog=PROG)
    p.add_argument("--cells", default=str(ROOT / "experiments" / "cells.toml"))
    p.add_argument("--root", default=str(ROOT), help="where data/experiments lies")
    p.add_argument("--evals", default=str(ROOT / "docs" / "bench" / "experiments_cpu_eval"))
    p.add_argument("--label", default="cpu", help="the files' label (<cell>_<seed>_LABEL_...)")
    p.add_argument("--json", help="write both columns' tests here")
    args = p.parse_args(argv)
    p.need(Path(args.evals).is_dir(), f"--evals {args.evals}: no such folder")
    p.need_output(args.json, "--json")
    from experiments import cells as cells_lib
    from experiments import report, run_states

    try:
        table = cells_lib.load_table(Path(args.cells))
        doc = report.collect(table, run_states.Layout.under(Path(args.root)))
        cells = {c["name"]: c for c in doc["cells"]}
        other = other_evaluations(table, cells, Path(args.evals), args.label)
    except (ValueError, OSError, cells_lib.ExperimentError) as e:
        return cli.refuse(PROG, e)
    if not other:
        return cli.refuse(PROG, f"no cell has a {args.label} evaluation of every done run")
    # a cell without the other evaluations counts as not run there (its hypotheses: p = 1)
    unrun = {n: {**c, "runs": []} for n, c in cells.items() if n not in other}
    other_tests = report.tested_hypotheses(table, {**unrun, **other})
    print(markdown(cells, other, doc["hypotheses"], other_tests, args.label))
    if args.json:
        result = {"label": args.label, "cells": sorted(other),
                  "shipped": doc["hypotheses"], args.label: other_tests}  # fmt: skip
        return cli.write_printed_json(PROG, args.json, report.json_safe(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
