"""A run's training log as the table reads it: its wall time across the calls that trained
it (calls.jsonl), the time to a level of a metric, and the learning curve it ships
(curve.json).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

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


def stretches(records: Sequence[dict], calls: Sequence[dict]) -> list[tuple[int, int, float]]:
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
    for lo, hi, wall in stretches(records, calls):
        out += [offset + float(r.get("time_s", 0.0)) for r in records[lo:hi]]
        offset += wall
    return out


def run_wall_s(records: Sequence[dict], calls: Sequence[dict]) -> float:
    """The run's wall time: every call's wall_s in calls.jsonl (compiles, saves and the
    population's shared iterations included), and the last time_s of any stretch of records
    that no call line covers."""
    return sum(wall for _, _, wall in stretches(records, calls))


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
