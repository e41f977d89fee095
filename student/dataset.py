"""Image datasets on disk: ``.npz`` shards plus a ``manifest.json`` with a sha256 per shard.

Layout of a dataset directory::

  manifest.json        format, config, teacher hash, and per shard: file, count, sha256
  shard_00000.npz      uncompressed arrays, one row per frame (see SHARD_FIELDS)
  ...

Shards and the manifest are written to a temporary name and moved into place with
``os.replace``, so a crash leaves either the old file or the new one, never half.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from pathlib import Path

import numpy as np

from pentapede.atomic_files import atomic_write
from pentapede.provenance import sha256_file

FORMAT_VERSION = 2  # 2: the ball's truth unmasked and its pixels (the picture's labels)
MANIFEST = "manifest.json"

# Arrays of a shard: name -> (dtype, shape after the row axis). H and W come from the manifest.
SHARD_FIELDS = {
    "images": np.uint8,  # [N, H, W, 3] hand-camera RGB
    "ball_mask": np.uint8,  # [N, H, ceil(W / 8)] the ball's pixels in the frame, bits packed
    "state": np.float32,  # [N, 93] the student's proprio observation, obs["state"]
    # [N, 7] student.ball_labels.BallPictures.ball_truth: the eq. 1 alpha (the teacher's),
    # ball - camera, ball - base (base frame, m), never masked; obs["privileged"][:, :7] is
    # it times alpha. The student's targets: ball_labels.picture_labels of it and the mask.
    "ball": np.float32,
    "action": np.float32,  # [N, 18] the teacher's deterministic action (the label)
    "episode": np.int64,  # [N] episode id, unique over the dataset
    "step": np.int32,  # [N] control step within the episode
}


class DatasetError(RuntimeError):
    """A dataset directory is missing, empty, inconsistent or corrupt."""


def shard_name(index: int) -> str:
    return f"shard_{index:05d}.npz"


def write_shard(path: str | Path, arrays: dict[str, np.ndarray]) -> str:
    """Write one shard atomically; return its sha256. All arrays must share the row count."""
    missing = sorted(set(SHARD_FIELDS) - set(arrays))
    if missing:
        raise ValueError(f"write_shard: missing arrays {missing}")
    rows = {k: len(v) for k, v in arrays.items()}
    if len(set(rows.values())) != 1:
        raise ValueError(f"write_shard: row counts differ: {rows}")
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(arrays[k], SHARD_FIELDS[k]) for k in SHARD_FIELDS})
    data = buf.getvalue()
    atomic_write(path, data)
    return hashlib.sha256(data).hexdigest()


def load_shard(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of one shard; a DatasetError names the shard if it cannot be read."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in SHARD_FIELDS}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        raise DatasetError(f"shard {path} is unreadable: {type(err).__name__}: {err}") from err
    return arrays


def write_manifest(directory: str | Path, manifest: dict) -> None:
    atomic_write(Path(directory) / MANIFEST, json.dumps(manifest, indent=2).encode())


def read_manifest(directory: str | Path) -> dict:
    """The manifest of ``directory``; a DatasetError if it is missing or unreadable."""
    path = Path(directory) / MANIFEST
    if not path.is_file():
        raise DatasetError(f"{directory}: no {MANIFEST} (not a dataset, or nothing collected)")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise DatasetError(f"{path} is unreadable: {err}") from err
    if manifest.get("format") == 1:
        raise DatasetError(
            f"{path}: format 1, collected before the student's labels came from its picture "
            "(no ball_mask); collect it again with scripts/collect_images.py"
        )
    if manifest.get("format") != FORMAT_VERSION:
        raise DatasetError(
            f"{path}: format {manifest.get('format')!r}, this code reads {FORMAT_VERSION}"
        )
    return manifest


def matmul_precision(manifest: dict) -> str:
    """JAX's float32 matmul precision its episodes ran at, the teacher's
    (``pentapede.matmul_precision``); a dataset collected before its manifest named one ran
    at JAX's default."""
    return manifest.get("matmul_precision", "default")


def verify_shard(directory: str | Path, entry: dict) -> None:
    """Raise a DatasetError naming the shard if its file is missing or its sha256 differs."""
    path = Path(directory) / entry["file"]
    if not path.is_file():
        raise DatasetError(f"shard {path} listed in the manifest is missing")
    digest = sha256_file(path)
    if digest != entry["sha256"]:
        raise DatasetError(
            f"shard {path} is corrupt: its sha256 {digest[:12]}... differs from the "
            f"manifest's {entry['sha256'][:12]}..."
        )


REDO = "re-run the collect_images.py command that made the dataset: it collects it again"


def _verify_listed(directory: str | Path, entry: dict) -> None:
    """`verify_shard`, its error saying what to do."""
    try:
        verify_shard(directory, entry)
    except DatasetError as err:
        raise DatasetError(f"{err}; {REDO}") from None


def verify(directory: str | Path) -> dict:
    """Check every shard of the manifest (present, sha256, readable, row counts); return it."""
    manifest = read_manifest(directory)
    shards = manifest.get("shards", [])
    if not shards or sum(s["count"] for s in shards) == 0:
        raise DatasetError(f"{directory}: the dataset is empty (no finished shards)")
    for entry in shards:
        _verify_listed(directory, entry)
        arrays = load_shard(Path(directory) / entry["file"])
        counts = {k: len(v) for k, v in arrays.items()}
        if set(counts.values()) != {entry["count"]}:
            raise DatasetError(
                f"shard {Path(directory) / entry['file']}: rows {counts}, manifest {entry['count']}"
            )
    return manifest


def load_dataset(directory: str | Path, check: bool = True) -> dict[str, np.ndarray]:
    """All shards of ``directory`` concatenated: name -> [N_total, ...] (see SHARD_FIELDS).

    With ``check`` each shard's sha256 is verified first; a bad shard raises a
    DatasetError that names it, an empty dataset one that says so.
    """
    manifest = read_manifest(directory)
    shards = sorted(manifest.get("shards", []), key=lambda s: s["index"])
    if not shards or sum(s["count"] for s in shards) == 0:
        raise DatasetError(f"{directory}: the dataset is empty (no finished shards)")
    parts = []
    for entry in shards:
        if check:
            _verify_listed(directory, entry)
        parts.append(load_shard(Path(directory) / entry["file"]))
    return {k: np.concatenate([p[k] for p in parts]) for k in SHARD_FIELDS}
