"""The comparison table's state in a few files, to carry it between machines: `pack` the
unfinished runs (their whole checkpoints, and their env states while the pack stays under
a size), the shipped runs and the docs into experiments.tgz.NN parts; `unpack` them on
another machine (or back here) in place of what is there.
"""

from __future__ import annotations

import gzip
import io
import re
import shutil
import tarfile
import zlib
from collections.abc import Callable, Sequence
from pathlib import Path

from experiments.cells import ExperimentError, Table
from experiments.run_states import Layout, table_states
from pentapede import atomic_files
from teacher import checkpoint

PACK = "experiments.tgz"
PART_BYTES = 15 * 2**20
DOC_FILES = ("EXPERIMENTS.md", "experiments.json", "experiments.png")


def _pack_bytes(table: Table, layout: Layout, with_env_state: bool) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz", compresslevel=6) as tar:
        for s in table_states(table, layout):
            if s.state in ("training", "trained", "diverged"):
                run = layout.run_dir(s.cell, s.seed)
                for f in sorted(run.iterdir()):
                    env = f.name == checkpoint.ENV_STATE
                    keep_env = with_env_state and s.state == "training"
                    if f.is_file() and f.name != checkpoint.CURVES and (keep_env or not env):
                        tar.add(f, arcname=f"runs/{s.cell}/{s.seed}/{f.name}")
        if layout.data.is_dir():
            tar.add(layout.data, arcname="data", filter=_no_temporaries)
        for name in DOC_FILES:
            if (layout.docs / name).is_file():
                tar.add(layout.docs / name, arcname=f"docs/{name}")
    return buf.getvalue()


def _no_temporaries(info: tarfile.TarInfo) -> tarfile.TarInfo | None:
    return None if ".tmp" in info.name else info


def pack(
    table: Table,
    layout: Layout,
    out_dir: str | Path,
    limit_mb: float = 55.0,
    log_fn: Callable[[str], None] | None = print,
) -> list[Path]:
    """The unfinished runs (env states included while the whole fits in `limit_mb`),
    the shipped runs and the docs as experiments.tgz.NN parts of at most 15 MiB."""
    limit = limit_mb * 2**20
    env_files = [
        layout.run_dir(s.cell, s.seed) / checkpoint.ENV_STATE
        for s in table_states(table, layout)
        if s.state == "training"
    ]
    env_bytes = sum(f.stat().st_size for f in env_files if f.is_file())
    # an env state gzips to about 1/8 (12 % measured on 64 envs after 20 steps): a try
    # with them is hopeless beyond 4 x the limit (memory cells: 21.6 kB an env, 507 MiB for
    # 3 x 8192 envs, so their env states never come along at the default 55 MiB)
    hopeful = env_bytes < 4 * limit
    data = _pack_bytes(table, layout, with_env_state=hopeful)
    if not hopeful or len(data) > limit:
        if log_fn:
            log_fn(
                f"pack: the env states ({env_bytes / 2**20:.0f} MiB unpacked) do not fit in "
                f"{limit_mb} MiB: packing without them (those runs' resumes restart their envs)"
            )
        if hopeful:
            data = _pack_bytes(table, layout, with_env_state=False)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    parts = []
    for i in range(0, max(len(data), 1), PART_BYTES):
        path = out_dir / f"{PACK}.{i // PART_BYTES:02d}"
        atomic_files.atomic_write(path, data[i : i + PART_BYTES])
        parts.append(path)
    for old in out_dir.glob(f"{PACK}.*"):
        if old not in parts:
            old.unlink()
    if log_fn:
        log_fn(f"pack: {len(data) / 2**20:.1f} MiB in {len(parts)} part(s) in {out_dir}")
    return parts


_PART = re.compile(re.escape(PACK) + r"\.(\d{2,})$")


def check_pack_parts(parts: Sequence[str | Path]) -> list[Path]:
    """The parts of one pack in order: files named experiments.tgz.00, .01, ... with none
    missing, the first a gzip stream; ExperimentError (one line) otherwise."""
    paths = [Path(p) for p in parts]
    for p in paths:
        if not p.is_file():
            raise ExperimentError(f"{p}: no such file (give the parts {PACK}.NN of a pack)")
        if not _PART.match(p.name):
            raise ExperimentError(f"{p} is not a part of a pack: its name is not {PACK}.NN")
    paths.sort(key=lambda p: int(_PART.match(p.name).group(1)))
    numbers = [int(_PART.match(p.name).group(1)) for p in paths]
    if numbers != list(range(len(paths))):
        missing = sorted(set(range(max(numbers) + 1)) - set(numbers))
        detail = f"{PACK}.{missing[0]:02d} is missing" if missing else "a part is given twice"
        raise ExperimentError(f"{paths[0].parent}: {detail}; give every part of the pack")
    with open(paths[0], "rb") as f:
        if f.read(2) != b"\x1f\x8b":
            raise ExperimentError(f"{paths[0]} is not a pack: it is not gzip data")
    return paths


def _aside(root: Path) -> Path:
    return root.with_name(root.name + ".replaced")


def _staging(root: Path) -> Path:
    """An empty folder beside ``root`` that a new tree is unpacked into."""
    new = root.with_name(root.name + ".unpacking")
    if new.exists():
        shutil.rmtree(new)  # a cut unpack's: the tree at root (or aside) is the whole one
    new.mkdir(parents=True)
    return new


def _swap_in(new: Path, root: Path) -> None:
    """The complete tree ``new`` takes ``root``'s place: the old tree moves aside first and is
    removed only once the new one is in place."""
    old = _aside(root)
    if root.exists():
        root.rename(old)
    new.rename(root)
    if old.exists():
        shutil.rmtree(old)


def _recover(root: Path) -> None:
    """Put back the old tree of an unpack cut between its two renames."""
    if not root.exists() and _aside(root).exists():
        _aside(root).rename(root)


def unpack(parts: Sequence[str | Path], layout: Layout, log_fn=print) -> None:
    """Replace the layout's runs, shipped runs and docs by those of a pack's parts. The
    whole pack is read and checked (gzip's CRC, every member, at least one run, unfinished
    or shipped) before anything is replaced; the new trees are written beside the old ones,
    which move aside and go only once the new ones are whole (a kill leaves one or the
    other)."""
    parts = check_pack_parts(parts)
    try:
        raw = gzip.decompress(b"".join(p.read_bytes() for p in parts))
        tar = tarfile.open(fileobj=io.BytesIO(raw), mode="r:")
        members = tar.getmembers()
    except (OSError, EOFError, zlib.error, tarfile.TarError) as e:
        raise ExperimentError(
            f"{parts[0]}: a cut or corrupt pack ({type(e).__name__}: {e}); give every part of "
            "one pack, as the call that made it wrote them"
        ) from None
    with tar:
        for m in members:
            top = m.name.split("/", 1)[0]
            if top not in ("runs", "data", "docs") or ".." in m.name.split("/"):
                raise ExperimentError(f"{parts[0]}: unexpected member {m.name!r}")
            if not (m.isfile() or m.isdir()):
                raise ExperimentError(f"{parts[0]}: {m.name!r} is not a file or a folder")
        # between two cells a pack has shipped runs and no unfinished one: that is whole
        if not any(m.isfile() and m.name.split("/", 1)[0] in ("runs", "data") for m in members):
            raise ExperimentError(
                f"{parts[0]}: the pack holds no run, unfinished or shipped; nothing was "
                "replaced (unpacking it would empty the local runs)"
            )
        roots = {"runs": layout.runs, "data": layout.data, "docs": layout.docs}
        for top in ("runs", "data"):
            _recover(roots[top])
        staged = {top: _staging(roots[top]) for top in ("runs", "data")}
        layout.docs.mkdir(parents=True, exist_ok=True)
        for m in members:
            if not m.isfile():
                continue
            top, rest = m.name.split("/", 1)
            dest = staged.get(top, roots[top]) / rest
            dest.parent.mkdir(parents=True, exist_ok=True)
            atomic_files.atomic_write(dest, tar.extractfile(m).read())
        for top in ("runs", "data"):  # every file is written: now the trees change places
            _swap_in(staged[top], roots[top])
    if log_fn:
        log_fn(f"unpacked {len(parts)} part(s) into {layout.runs}, {layout.data}, {layout.docs}")
