"""Checkpoints: everything needed to continue a run exactly, written atomically.

Layout of a run directory:
  checkpoint.msgpack  training state (params, optimiser, normalisers, adaptive lr, key),
                      counters (iteration, env steps, phase, phase-switch window) and the
                      env meta (obs keys and sizes, action size and mask, variant fields)
  env_state.msgpack   the VecEnv state at the same iteration, cut to what the next step
                      reads (``pentapede.vec_env.integration_state``; leaves of the
                      pytree), so a resumed run continues the very same episodes
  config.json         the resolved Config
  metrics.jsonl       one JSON line per iteration
  curves.png          training curves

Each file is written to a temporary name and moved into place with os.replace, the env
state first: checkpoint.msgpack is the commit point, and both carry the iteration. While
a new env state is being committed the one it replaces waits as env_state.prev.msgpack,
so a kill between the two renames still leaves the env state of the checkpoint on disk.
"""

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, NamedTuple

import flax.serialization
import jax
import numpy as np

from pentapede.atomic_files import atomic_write
from teacher import config as config_lib

FORMAT_VERSION = 1
CHECKPOINT = "checkpoint.msgpack"
ENV_STATE = "env_state.msgpack"
ENV_STATE_PREV = "env_state.prev.msgpack"  # the last one, until the checkpoint is committed
# env_state.msgpack holds pentapede.vec_env.integration_state (the older "full" format held
# the whole State, "integration" the metrics and reward scales too; neither is read: a resume
# from one restarts its envs)
ENV_STATE_FORMAT = "integration-2"
CONFIG = "config.json"
METRICS = "metrics.jsonl"
CURVES = "curves.png"

# Env config fields that change what a policy sees or does; must match to reuse a checkpoint.
VARIANT_FIELDS = ("fixed_camera", "history_length", "action_mode")
# RoaConfig fields that shape the actor's parameters (teacher/roa.py).
ROA_ARCHITECTURE = (
    "enabled", "latent_size", "encoder_hidden", "adaptation_channels", "adaptation_kernel"
)  # fmt: skip


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable or corrupt."""


class CheckpointMismatchError(CheckpointError):
    """A checkpoint does not fit the env or network it is being loaded into."""


class Checkpoint(NamedTuple):
    """A loaded checkpoint before its arrays are placed into a template."""

    directory: Path
    config: config_lib.Config
    training_state: dict  # raw state dict of TrainingState
    counters: dict  # iteration, env_steps, phase, recent_rewards
    meta: dict  # see make_meta


def make_meta(cfg: config_lib.Config, env: Any, spec: Any) -> dict:
    """What a checkpoint must agree with in an env: obs keys/sizes, actions, variants."""
    env_cfg = dataclasses.asdict(env.config) if dataclasses.is_dataclass(env.config) else {}
    return {
        "obs_key": cfg.train.obs_key,
        "obs_size": int(spec.obs_size),
        "critic_obs_key": cfg.train.critic_obs_key,
        "critic_obs_size": int(spec.critic_obs_size),
        "action_size": int(spec.action_size),
        "action_mask": [float(x) for x in spec.active_mask],
        "variant": {k: env_cfg[k] for k in VARIANT_FIELDS if k in env_cfg},
        "advantage_mixing": bool(cfg.ppo.advantage_mixing),
        "obs_parts": [int(x) for x in spec.obs_parts],  # widths of obs_key's "+" parts
    }


def check_compatible(saved: dict, current: dict, where: str) -> None:
    """Raise CheckpointMismatchError (one line) where `saved` and `current` meta differ."""
    problems = []
    for key in ("obs_key", "obs_size", "critic_obs_key", "critic_obs_size", "action_size"):
        if saved.get(key) != current.get(key):
            problems.append(f"{key} {saved.get(key)!r} in the checkpoint, {current.get(key)!r} now")
    if list(saved.get("action_mask", [])) != list(current.get("action_mask", [])):
        problems.append("action_mask differs (fixed camera?)")
    for key, value in saved.get("variant", {}).items():
        now = current.get("variant", {}).get(key)
        if now != value:
            problems.append(f"env.{key}={value!r} in the checkpoint, {now!r} now")
    if problems:
        raise CheckpointMismatchError(
            f"checkpoint {where} does not match the env: " + "; ".join(problems)
        )


def check_network(saved: config_lib.Config, cfg: config_lib.Config, where: str) -> None:
    """Raise CheckpointMismatchError (one line, saying what to do) if the checkpoint at
    ``where`` holds another network than ``cfg``'s: its arrays could not be loaded."""
    a, b = _architecture(saved), _architecture(cfg)
    differ = [k for k in a if a[k] != b[k]]
    if differ:
        shown = "; ".join(
            f"{k}={config_lib.show(a[k])} there, {config_lib.show(b[k])} here" for k in differ
        )
        raise CheckpointMismatchError(
            f"{where} holds another network: {shown}; use its network (network.* in its "
            "config.json) or start a new run"
        )


def _architecture(cfg: config_lib.Config) -> dict:
    """The config fields that shape the saved arrays: network.* (but the initial std) and
    ROA's encoder and adaptation module (teacher/roa.py)."""
    net = {f"network.{k}": v for k, v in dataclasses.asdict(cfg.network).items()}
    del net["network.init_log_std"]
    return {**net, **{f"roa.{k}": getattr(cfg.roa, k) for k in ROA_ARCHITECTURE}}


def _to_host(tree: Any) -> Any:
    return jax.tree.map(np.asarray, jax.device_get(tree))


def save_checkpoint(
    directory: str | os.PathLike,
    cfg: config_lib.Config,
    training_state: Any,
    counters: dict,
    meta: dict,
    env_state: Any | None = None,
) -> None:
    """Write env_state.msgpack (if given), checkpoint.msgpack and config.json, each atomically.
    The checkpoint holds its config too, and the loader reads that one: a kill between the
    files can leave an older config.json (the readable copy), never a config beside params
    it was not saved with."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    text = config_lib.to_json(cfg)
    if env_state is not None:
        leaves = jax.tree.leaves(_to_host(env_state))
        payload = {
            "iteration": int(counters["iteration"]),
            "format": ENV_STATE_FORMAT,
            "leaves": {str(i): x for i, x in enumerate(leaves)},
        }
        _set_aside_env_state(directory)
        atomic_write(directory / ENV_STATE, flax.serialization.msgpack_serialize(payload))
    payload = {
        "format_version": FORMAT_VERSION,
        "training_state": flax.serialization.to_state_dict(_to_host(training_state)),
        "counters": {
            "iteration": int(counters["iteration"]),
            "env_steps": int(counters["env_steps"]),
            "phase": int(counters["phase"]),
            "recent_rewards": np.asarray(counters.get("recent_rewards", []), np.float64),
            **(
                {"phase2_start": int(counters["phase2_start"])}
                if "phase2_start" in counters
                else {}
            ),
        },
        "meta": meta,
        "config": text,
    }
    atomic_write(directory / CHECKPOINT, flax.serialization.msgpack_serialize(payload))
    (directory / ENV_STATE_PREV).unlink(missing_ok=True)
    atomic_write(directory / CONFIG, text.encode())


def _set_aside_env_state(directory: Path) -> None:
    """Before a new env state is written, keep the one of the committed checkpoint as
    env_state.prev.msgpack. Both files there means the last save was cut short: the one that
    is not the checkpoint's goes."""
    current, prev = directory / ENV_STATE, directory / ENV_STATE_PREV
    if current.exists() and prev.exists():
        try:
            raw = flax.serialization.msgpack_restore((directory / CHECKPOINT).read_bytes())
            committed = int(raw["counters"]["iteration"])
            ahead = _read_env_state(current)[0] != committed
        except Exception:  # no checkpoint to pair it with, or unreadable: keep the older one
            ahead = True
        if ahead:
            current.unlink()
            return
    if current.exists():
        os.replace(current, prev)


def load_checkpoint(directory: str | os.PathLike) -> Checkpoint:
    """Read a run directory's checkpoint and config; CheckpointError if missing/corrupt."""
    directory = Path(directory)
    path = directory / CHECKPOINT
    if not path.is_file():
        kind = " (it is a student: it holds student.msgpack)"
        kind = kind if (directory / "student.msgpack").is_file() else ""
        raise CheckpointError(
            f"no checkpoint at {path}{kind}; give a teacher run directory (checkpoint.msgpack)"
        )
    try:
        raw = flax.serialization.msgpack_restore(path.read_bytes())
        counters = raw["counters"]
        version = raw["format_version"]
        meta = raw["meta"]
        state = raw["training_state"]
    except Exception as e:  # msgpack raises several types on truncated/garbled data
        raise CheckpointError(f"corrupt checkpoint {path}: {type(e).__name__}: {e}") from None
    if version != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path} has format {version}, expected {FORMAT_VERSION}")
    if "config" not in raw and not (directory / CONFIG).is_file():  # saved before it held one
        raise CheckpointError(f"no {CONFIG} next to {path}")
    source = path if "config" in raw else directory / CONFIG
    try:
        cfg = config_lib.from_json(raw["config"] if "config" in raw else source.read_text())
    except Exception as e:
        raise CheckpointError(f"unreadable config in {source}: {e}") from None
    counters = {
        "iteration": int(counters["iteration"]),
        "env_steps": int(counters["env_steps"]),
        "phase": int(counters["phase"]),
        "recent_rewards": [float(x) for x in np.asarray(counters["recent_rewards"]).ravel()],
        # the env step phase 2 began at (the penalty ramp's start); older checkpoints lack it
        **({"phase2_start": int(counters["phase2_start"])} if "phase2_start" in counters else {}),
    }
    meta = dict(meta)
    meta["action_mask"] = [float(x) for x in np.asarray(meta["action_mask"]).ravel()]
    return Checkpoint(directory, cfg, state, counters, meta)


def restore_into(template: Any, state_dict: dict, what: str, where: Path | str) -> Any:
    """Place saved arrays into `template`'s structure, checking every shape."""
    try:
        restored = flax.serialization.from_state_dict(template, state_dict)
    except Exception as e:
        raise CheckpointMismatchError(f"{what} in {where} does not fit: {e}") from None
    t_leaves = jax.tree_util.tree_leaves_with_path(template)
    r_leaves = jax.tree.leaves(restored)
    for (path, t), r in zip(t_leaves, r_leaves, strict=True):
        if np.shape(t) != np.shape(r):
            name = jax.tree_util.keystr(path)
            raise CheckpointMismatchError(
                f"{what} in {where} does not fit: {name} has shape {np.shape(r)} in the "
                f"checkpoint, {np.shape(t)} now (network or env changed?); use the network it "
                "was trained with (network.* in its config.json)"
            )
    return jax.tree.map(lambda t, r: np.asarray(r, dtype=np.asarray(t).dtype), template, restored)


def load_env_state(directory: str | os.PathLike, template: Any, iteration: int) -> Any:
    """The saved VecEnv state of ``iteration`` in `template`'s structure (shape-dtype structs
    allowed): env_state.msgpack's, or the previous one's if a kill came between the two."""
    directory = Path(directory)
    path = directory / ENV_STATE
    if not path.is_file() and not (directory / ENV_STATE_PREV).is_file():
        raise CheckpointError(f"no {ENV_STATE} in {directory}: cannot resume exactly")
    saved_iteration, leaves = _read_env_state(path) if path.is_file() else (None, [])
    if saved_iteration != iteration and (directory / ENV_STATE_PREV).is_file():
        prev_iteration, prev_leaves = _read_env_state(directory / ENV_STATE_PREV)
        if prev_iteration == iteration:
            path, saved_iteration, leaves = directory / ENV_STATE_PREV, prev_iteration, prev_leaves
    if saved_iteration != iteration:
        raise CheckpointError(
            f"{path} is from iteration {saved_iteration}, the checkpoint from {iteration}"
        )
    t_leaves, treedef = jax.tree.flatten(template)
    if len(t_leaves) != len(leaves):
        raise CheckpointMismatchError(
            f"{path} has {len(leaves)} arrays, the env state {len(t_leaves)} (env changed?)"
        )
    out = []
    for t, x in zip(t_leaves, leaves, strict=True):
        if tuple(t.shape) != tuple(np.shape(x)):
            raise CheckpointMismatchError(
                f"{path}: an env-state array has shape {np.shape(x)}, the env {tuple(t.shape)}"
            )
        out.append(np.asarray(x, dtype=t.dtype))
    return jax.tree.unflatten(treedef, out)


def _read_env_state(path: Path) -> tuple[int, list]:
    """(iteration, leaves) of an env-state file; CheckpointError if corrupt or of old format."""
    try:
        raw = flax.serialization.msgpack_restore(path.read_bytes())
        saved_iteration = int(raw["iteration"])
        saved_format = raw.get("format", "full")
        leaves = [raw["leaves"][str(i)] for i in range(len(raw["leaves"]))]
    except Exception as e:
        raise CheckpointError(f"corrupt {path}: {type(e).__name__}: {e}") from None
    if saved_format != ENV_STATE_FORMAT:
        raise CheckpointError(
            f"{path} holds the {saved_format!r} env state of an older version, this code reads "
            f"{ENV_STATE_FORMAT!r}"
        )
    return saved_iteration, leaves


def read_config(directory: str | os.PathLike) -> config_lib.Config:
    """The resolved Config of a run directory."""
    path = Path(directory) / CONFIG
    if not path.is_file():
        raise CheckpointError(f"no {CONFIG} in {directory}")
    return config_lib.from_json(path.read_text())


def start_fresh(directory: str | os.PathLike) -> None:
    """Make ``directory`` ready for a run from iteration 0: FileExistsError if it holds a
    checkpoint (a run, which only a resume may go on with); a metrics.jsonl without one is
    the log of a run killed before its first save, and goes."""
    directory = Path(directory)
    if (directory / CHECKPOINT).exists():
        raise FileExistsError(f"{directory} holds a run: resume it, or train into another folder")
    directory.mkdir(parents=True, exist_ok=True)
    (directory / METRICS).unlink(missing_ok=True)


def truncate_metrics(directory: str | os.PathLike, iteration: int) -> None:
    """Drop metrics.jsonl lines past `iteration` (logged by a run killed after its checkpoint)."""
    path = Path(directory) / METRICS
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line).get("iteration", 0) <= iteration:
                keep.append(line)
        except json.JSONDecodeError:
            continue
    atomic_write(path, ("\n".join(keep) + ("\n" if keep else "")).encode())
