"""The env a saved teacher or student runs in, read from its checkpoint file without JAX, so
that a wrong ``--env`` value is refused at once (before the policy, MJX or JAX load).

The checkpoint file (a teacher's checkpoint.msgpack, a student's student.msgpack) holds the
config it was saved with as JSON text; msgpack reads it with the arrays left packed. A file
this cannot read (missing, corrupt, of an older layout) goes to the full loaders, which say
what is wrong with it.
"""

from __future__ import annotations

import json
from pathlib import Path

import msgpack

from pentapede.config import make_config
from student.checkpoint_file import STUDENT_FILE, is_student_dir
from teacher import config as config_lib

# a teacher's, spelled out here as teacher.checkpoint (flax) has them (tests pin them equal)
TEACHER_FILE = "checkpoint.msgpack"
TEACHER_CONFIG = "config.json"


def check_env_overrides(directory: str | Path, overrides: dict) -> dict:
    """The env config of the policy in ``directory`` (a teacher's, of the phase it was saved in,
    or a student's) with ``overrides`` on top, checked (ValueError naming the field) from the
    saved config alone, before anything is built or compiled; returns the merged overrides.
    A checkpoint that cannot be read raises the loaders' CheckpointError."""
    merged = {**saved_env_overrides(Path(directory)), **overrides}
    make_config(**merged)
    return merged


def saved_env_overrides(directory: Path) -> dict:
    """The env overrides saved with the policy in ``directory``."""
    student = is_student_dir(directory)
    path = directory / (STUDENT_FILE if student else TEACHER_FILE)
    try:
        raw = msgpack.unpackb(path.read_bytes(), ext_hook=_packed, raw=False)
        if student:
            return json.loads(raw["config"]).get("env_overrides", {})
        # a teacher saved before its file held the config: config.json, as the loader reads it
        text = raw["config"] if "config" in raw else (directory / TEACHER_CONFIG).read_text()
        cfg = config_lib.from_json(text)
        return config_lib.phase_env_overrides(cfg, int(raw["counters"]["phase"]))
    except Exception:  # not readable here: the full loader reads it, or says why it cannot
        pass
    return _loaded_env_overrides(directory, student)


def _packed(code: int, data: bytes) -> None:
    """msgpack's hook for flax's array extension types: left unread."""
    return None


def _loaded_env_overrides(directory: Path, student: bool) -> dict:
    if student:
        from student import policy

        return policy.saved_config(directory).get("env_overrides", {})
    from teacher.checkpoint import load_checkpoint

    ckpt = load_checkpoint(directory)
    return config_lib.phase_env_overrides(ckpt.config, ckpt.counters["phase"])
