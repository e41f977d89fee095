"""What makes a directory a student's: its checkpoint file, by name (no JAX, no flax).

``student.saved_env`` (the env check before JAX loads) and ``student.policy`` (the
loader) both read it here, so neither needs the other's module for it.
"""

from __future__ import annotations

from pathlib import Path

STUDENT_FILE = "student.msgpack"  # a student's checkpoint file


def is_student_dir(path: str | Path) -> bool:
    """Whether ``path`` is a student checkpoint directory (it holds student.msgpack)."""
    return (Path(path) / STUDENT_FILE).is_file()
