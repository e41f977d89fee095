"""A shipped policy's reference figures (``POLICY_DIR/reference.json``): what CI holds it to.

The figures of a seeded evaluation, their tolerances (``SIGMAS`` standard errors of the
difference of two means, at least a floor), how they were made, recorded atomically; read
back only for the checkpoint they were measured on; compared with a re-evaluation.
``scripts/evaluate.py --reference`` records one, ``--check-reference`` replays it.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

from pentapede import cli
from pentapede.atomic_files import atomic_write

REFERENCE = "reference.json"
CHECKED = ("return", "in_view")  # the figures a reference holds a policy to: not lower
CHECKED_RATES = ("fall_rate", "tree_collision_rate", "arm_hit_rate")  # not higher
SIGMAS = 3.0  # tolerance: this many standard errors of the difference of two N-episode means
FLOORS = {"return": 0.01, "in_view": 0.01}  # least tolerance: 1% of the return, 0.01 in view
RATE_FLOOR_EPISODES = 2  # least tolerance of a rate: this many episodes of the N
MIN_REFERENCE_EPISODES = 32


def tolerances(metrics: dict, episodes: int) -> dict:
    """Per checked figure: SIGMAS standard errors of the difference of two ``episodes``-
    episode means, from the reference run's own per-episode spread, at least its floor."""
    out = {}
    for key in CHECKED:
        sigma = metrics[f"{key}_std"] * math.sqrt(2.0 / episodes)
        floor = FLOORS[key] * (abs(metrics[key]) if key == "return" else 1.0)
        out[key] = max(SIGMAS * sigma, floor)
    for key in CHECKED_RATES:
        rate = metrics[key]
        sigma = math.sqrt(2.0 * rate * (1.0 - rate) / episodes)
        out[key] = max(SIGMAS * sigma, RATE_FLOOR_EPISODES / episodes)
    return out


def record(
    policy_dir, metrics: dict, episodes: int, frames: dict, env_overrides: dict, command: str
) -> Path:
    """Write ``policy_dir``/reference.json atomically: the figures, tolerances and how they
    were made (``frames``: a student's renderer and image randomization, None for a
    teacher's, which the check draws its frames with again; ``env_overrides``: the command's
    --env on top of the policy's own; ``command``: the command line that records it again)."""
    import jax

    from pentapede import provenance

    reference = {
        "policy": metrics["policy"],
        "checkpoint_sha256": provenance.params_sha256(policy_dir),
        "model_hash": metrics["provenance"]["model_hash"],
        "provenance": metrics["provenance"],
        "episodes": episodes,
        "seed": metrics["seed"],
        "workers": metrics.get("workers"),
        "frames": dict(frames),
        "env": dict(metrics["env"]),
        "env_overrides": dict(env_overrides),
        **{key: metrics[key] for key in (*CHECKED, *CHECKED_RATES)},
        "std": {f"{key}_std": metrics[f"{key}_std"] for key in CHECKED},
        "tolerance": tolerances(metrics, episodes),
        "rule": (
            f"a re-evaluation fails if the return or in view is more than its tolerance "
            f"below, or a rate of falls, tree contacts or arm hits more than its tolerance "
            f"above; tolerance = {SIGMAS:g} x the per-episode std x sqrt(2 / {episodes}) (a "
            f"rate's: binomial), at least 1% of the return, 0.01 in view and "
            f"{RATE_FLOOR_EPISODES} episodes of a rate"
        ),
        "other_metrics": {k: metrics[k] for k in ("xy_distance", "episode_length")},
        "command": command,
        "machine": f"{cli.cpu_name()} ({os.cpu_count()} cores), {jax.devices()[0].device_kind}, "
        f"jax {jax.__version__}",
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "date": time.strftime("%Y-%m-%d"),
        "wall_seconds": round(metrics["wall_seconds"], 1),
    }
    path = Path(policy_dir) / REFERENCE
    atomic_write(path, (json.dumps(reference, indent=1) + "\n").encode())
    return path


def compare(reference: dict, metrics: dict) -> list[str]:
    """The lines that say where ``metrics`` fell more than the tolerance below ``reference``."""
    problems = []
    for key in CHECKED:
        floor = reference[key] - reference["tolerance"][key]
        if not metrics[key] >= floor:
            problems.append(
                f"{key} {metrics[key]:.4f} < {floor:.4f} (reference {reference[key]:.4f} - "
                f"tolerance {reference['tolerance'][key]:.4f})"
            )
    for key in CHECKED_RATES:
        ceiling = reference[key] + reference["tolerance"][key]
        if not metrics[key] <= ceiling:
            problems.append(
                f"{key} {metrics[key]:.4f} > {ceiling:.4f} (reference {reference[key]:.4f} + "
                f"tolerance {reference['tolerance'][key]:.4f})"
            )
    return problems


def read(policy_dir) -> dict:
    """``policy_dir``/reference.json, refused (ValueError, saying what to do) when it is missing
    or was recorded for another checkpoint than the one now in ``policy_dir``."""
    from pentapede import provenance  # mujoco: not for a script's --help

    path = Path(policy_dir) / REFERENCE
    if not Path(policy_dir).is_dir():
        raise ValueError(f"{policy_dir}: no such folder")
    if not path.is_file():
        raise ValueError(f"no {path}; record it with --reference (see --help)")
    try:
        reference = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(
            f"{path} is unreadable ({cli.one_line(e)}); record it again with --reference --force"
        ) from None
    if reference["checkpoint_sha256"] != provenance.params_sha256(policy_dir):
        raise ValueError(
            f"{path} was recorded for another checkpoint than the one in {policy_dir}; "
            f"record it again: {reference['command']}"
        )
    return reference
