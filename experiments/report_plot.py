"""docs/experiments.png: the learning curves of the table's shipped runs, a row per group
of cells, the seeds' mean and range per cell.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from experiments.run_states import Layout, read_shipped

CURVE_PANELS = (
    ("train/in_view", "in view (share of steps)"),
    ("train/xy_distance", "xy distance (m)"),
    ("train/episode/return", "episode return"),
)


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
                    read_shipped(layout.ship_dir(c["name"], r["seed"]) / "curve.json")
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
