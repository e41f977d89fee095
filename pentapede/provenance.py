"""What a measured figure was measured on: the code, the robot, the renderer, the policy.

Every evaluation file (``scripts/evaluate.py``'s JSON, a policy's ``reference.json``)
carries ``describe(...)``'s block:
  commit             the code's git commit (``-dirty`` when the code has changes), read once
                     per process, when its command starts (``pentapede.cli.Parser``): a
                     figure written hours later names the code that computed it, not a
                     commit made since;
  model_hash         sha256 of the compiled model (``model_hash``): the robot version;
  renderer           what drew the policy's frames (None for a policy that sees no image);
  checkpoint_sha256  sha256 of the file that holds the policy's parameters;
  labels             what the figures' labels mean (``IN_VIEW`` and, for a student, its
                     picture labels);
  device             ``device()``: the backend, the accelerator and JAX's float32 matmul
                     precision (on an Ampere or later GPU its default is TF32, which moves
                     the physics: benchmarks/bench_matmul_precision.py).
A figure whose model hash is not the current model's was measured on another robot.
"""

from __future__ import annotations

import functools
import hashlib
import subprocess
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # imported where used: a script's --help and refusals load no MuJoCo
    import mujoco

ROOT = Path(__file__).resolve().parents[1]
# What a figure depends on: its code (with experiments/ and benchmarks/, their own figures').
CODE = ("pentapede", "teacher", "student", "experiments", "scripts", "benchmarks", "assets")

# The env's in_view, the teacher's alpha (SPEC eq. 1): the one label a teacher's figures use.
IN_VIEW = (
    "eq. 1: the ball's centre within fov_deg / 2 of the hand camera's axis (a cone), and, "
    "with occlusion on, no trunk within r_tree + r_ball of the camera-ball line"
)


@functools.cache
def commit() -> str:
    """The code's git commit (with ``-dirty`` if the code has changes; data/ does not count),
    or ``unknown``: the first call's, for the rest of the process."""
    git = ["git", "-C", str(ROOT)]
    try:
        head = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True)
        status = [*git, "status", "--porcelain", "--untracked-files=no", "--", *CODE]
        dirty = subprocess.run(status, capture_output=True, text=True).stdout.strip()
        head = head.stdout.strip()
    except OSError:
        return "unknown"
    return (head + ("-dirty" if dirty else "")) or "unknown"


def model_hash(mj_model: mujoco.MjModel) -> str:
    """sha256 of a compiled model's binary form (``mj_saveModel``): every field the physics,
    the contacts and the rendering read. The same for the same model file, compile options
    and MuJoCo version, wherever the file lies; another robot, another hash."""
    import mujoco
    import numpy as np

    buffer = np.empty(mujoco.mj_sizeModel(mj_model), np.uint8)
    mujoco.mj_saveModel(mj_model, None, buffer)
    return hashlib.sha256(buffer.tobytes()).hexdigest()


def device(matmul_precision: str | None = None) -> dict:
    """What JAX computed on: backend, accelerator kind and count, matmul precision (the one
    in effect, or ``matmul_precision``: what programs traced elsewhere ran at)."""
    import jax

    devices = jax.devices()
    return {
        "backend": jax.default_backend(),
        "device": devices[0].device_kind,
        "devices": len(devices),
        "matmul_precision": matmul_precision
        or jax.config.jax_default_matmul_precision
        or "default",
    }


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


PARAMS_FILES = ("student.msgpack", "checkpoint.msgpack")  # a student's, a teacher's


def params_sha256(policy_dir: str | Path) -> str:
    """sha256 of the file that holds a policy directory's parameters (``PARAMS_FILES``)."""
    for name in PARAMS_FILES:
        if (Path(policy_dir) / name).is_file():
            return sha256_file(Path(policy_dir) / name)
    raise FileNotFoundError(f"{policy_dir} holds no {' or '.join(PARAMS_FILES)}")


def describe(
    mj_model: mujoco.MjModel,
    checkpoint_sha256: str,
    renderer: str | None = None,
    labels: dict | None = None,
) -> dict:
    """The provenance block of a figure measured on ``mj_model`` (see the module)."""
    return {
        "commit": commit(),
        "model_hash": model_hash(mj_model),
        "renderer": renderer,
        "checkpoint_sha256": checkpoint_sha256,
        "labels": {"in_view": IN_VIEW, **(labels or {})},
        "device": device(),
    }
