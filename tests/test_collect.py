"""Image collection: shard round trip, corrupt and empty datasets, deterministic resume.

A stand-in teacher (a fixed jittable function) drives 3 envs; the real teacher is
only loaded through ``teacher.load_policy`` by the script, tested for its errors.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pentapede
from pentapede.camera.crosscheck import red_mask
from pentapede.config import parse_overrides
from student import collect as collect_lib
from student import dataset
from student.collect_config import CollectConfig

ROOT = Path(__file__).resolve().parents[1]
OVERRIDES = {"obstacles": False}
CONFIG = CollectConfig(
    num_shards=2,
    num_envs=3,
    steps_per_shard=4,
    render_every=2,
    action_noise=0.2,
    width=32,
    height=32,
    seed=2,  # the ball in view in some frames (86 ball pixels in all)
    workers=1,
)


def stand_in_teacher(obs):
    """Deterministic, jittable, obs-dependent: [B, 18] in [-1, 1]."""
    return jnp.tanh(0.1 * obs["state"][:, :18])


@pytest.fixture(scope="session")
def collector():
    env = pentapede.make_env(**OVERRIDES)
    return collect_lib.Collector(env, stand_in_teacher, CONFIG)


@pytest.fixture(scope="session")
def collected(collector, tmp_path_factory):
    out = tmp_path_factory.mktemp("images")
    manifest = collect_lib.collect(out, collector, "f" * 64, OVERRIDES, progress_fn=lambda _: None)
    return out, manifest


def _copy(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    return dst


def test_round_trip(collected):
    out, manifest = collected
    per_shard = CONFIG.frames_per_shard
    assert manifest["complete"] and manifest["total_frames"] == 2 * per_shard == 12
    assert manifest["teacher"]["sha256"] == "f" * 64
    assert manifest["config"]["env_overrides"] == OVERRIDES
    assert manifest["config"]["collect"]["render_every"] == 2
    assert json.loads((out / dataset.MANIFEST).read_text()) == manifest
    data = dataset.load_dataset(out)
    assert data["images"].shape == (12, 32, 32, 3) and data["images"].dtype == np.uint8
    assert data["state"].shape == (12, 93) and data["ball"].shape == (12, 7)
    assert data["action"].shape == (12, 18)
    assert data["ball_mask"].shape == (12, 32, 4) and data["ball_mask"].dtype == np.uint8
    # The label is the teacher's clean action on the stored observation.
    np.testing.assert_allclose(
        data["action"], np.tanh(0.1 * data["state"][:, :18]), rtol=1e-5, atol=1e-6
    )
    assert set(np.unique(data["ball"][:, 0])) <= {0.0, 1.0}
    # The ball's truth is never masked: ball - base is its distance even where alpha is 0.
    assert np.all(np.linalg.norm(data["ball"][:, 4:7], axis=1) > 0.1)
    # The ball mask is what the frame shows: the GL frame's red pixels lie on the ray
    # camera's ball pixels (red_mask misses the ball's darkest side; edges differ by a pixel).
    mask = np.unpackbits(data["ball_mask"], axis=-1)[..., :32].astype(bool)
    red = red_mask(data["images"])
    assert mask.sum() >= 40, "the seed shows too little of the ball"
    assert np.sum(red & ~mask) <= 0.05 * red.sum() and red.sum() >= 0.5 * mask.sum()
    # Frames at steps 0 and 2 of each env; episode ids unique per (shard, env) here.
    np.testing.assert_array_equal(data["step"][:6], [0, 0, 0, 2, 2, 2])
    assert len(np.unique(data["episode"])) == 6
    assert data["images"].std() > 1.0
    assert dataset.verify(out) == manifest
    assert not list(out.glob("*.tmp"))


def test_corrupt_shard_is_named(collected, tmp_path):
    out = _copy(collected[0], tmp_path / "bad")
    shard = out / dataset.shard_name(1)
    raw = bytearray(shard.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    shard.write_bytes(bytes(raw))
    with pytest.raises(dataset.DatasetError, match=r"shard_00001\.npz is corrupt"):
        dataset.verify(out)
    with pytest.raises(dataset.DatasetError, match=r"shard_00001\.npz is corrupt"):
        dataset.load_dataset(out)
    # Unreadable (not a zip) but listed with a matching checksum: named as unreadable.
    shard.write_bytes(b"not an npz")
    manifest = json.loads((out / dataset.MANIFEST).read_text())
    manifest["shards"][1]["sha256"] = dataset.sha256_file(shard)
    (out / dataset.MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(dataset.DatasetError, match=r"shard_00001\.npz is unreadable"):
        dataset.verify(out)
    (out / dataset.shard_name(0)).unlink()
    with pytest.raises(dataset.DatasetError, match=r"shard_00000\.npz .* missing"):
        dataset.verify(out)


def test_a_dataset_of_format_1_is_refused(collected, tmp_path):
    """Collected before the student's labels came from its picture: no ball masks."""
    out = _copy(collected[0], tmp_path / "old")
    manifest = json.loads((out / dataset.MANIFEST).read_text())
    dataset.write_manifest(out, {**manifest, "format": 1})
    with pytest.raises(dataset.DatasetError, match="format 1.*no ball_mask.*collect it again"):
        dataset.load_dataset(out)


def test_empty_dataset_is_an_error(tmp_path):
    with pytest.raises(dataset.DatasetError, match="no manifest.json"):
        dataset.load_dataset(tmp_path)
    dataset.write_manifest(tmp_path, {"format": dataset.FORMAT_VERSION, "shards": []})
    with pytest.raises(dataset.DatasetError, match="empty"):
        dataset.load_dataset(tmp_path)
    with pytest.raises(dataset.DatasetError, match="empty"):
        dataset.verify(tmp_path)


def test_resume_skips_finished_and_redoes_the_rest(collector, collected, tmp_path):
    src, manifest = collected
    out = _copy(src, tmp_path / "resume")
    # A crash after shard 0: shard 1 gone from disk and manifest; shard 0 left untouched.
    (out / dataset.shard_name(1)).unlink()
    partial = {**manifest, "shards": manifest["shards"][:1], "complete": False}
    dataset.write_manifest(out, partial)
    mtime0 = (out / dataset.shard_name(0)).stat().st_mtime_ns
    messages = []
    resumed = collect_lib.collect(out, collector, "f" * 64, OVERRIDES, progress_fn=messages.append)
    assert any("resuming, 1 shard(s) done" in m for m in messages)
    assert (out / dataset.shard_name(0)).stat().st_mtime_ns == mtime0
    # The redone shard is bit-identical: its key is fold_in(seed, 1).
    assert resumed["shards"] == manifest["shards"]
    # A corrupt shard found on resume is collected again, the same bytes.
    shard = out / dataset.shard_name(0)
    shard.write_bytes(b"garbage")
    messages.clear()
    again = collect_lib.collect(out, collector, "f" * 64, OVERRIDES, progress_fn=messages.append)
    assert any("shard_00000.npz is corrupt" in m for m in messages)
    assert again["shards"] == manifest["shards"]


def test_resume_refuses_another_teacher_or_env(collector, collected, tmp_path):
    out = _copy(collected[0], tmp_path / "other")
    with pytest.raises(dataset.DatasetError, match="different teacher"):
        collect_lib.collect(out, collector, "0" * 64, OVERRIDES, progress_fn=lambda _: None)
    with pytest.raises(dataset.DatasetError, match="different config"):
        collect_lib.collect(out, collector, "f" * 64, {}, progress_fn=lambda _: None)


def test_the_rollout_runs_at_the_teachers_matmul_precision(collector, collected, tmp_path):
    """The teacher's float32 matmul precision (a GPU's TF32 default moves MJX's physics): the
    rollout's dots are traced at it, the manifest names it and a resume at another is
    refused; a manifest from before it named one ran at JAX's default, and is resumed at
    that."""
    assert collected[1]["matmul_precision"] == "default"
    assert dataset.matmul_precision(dataset.read_manifest(collected[0])) == "default"
    highest = collect_lib.Collector(collector.env, stand_in_teacher, CONFIG, "highest")
    key = jax.random.PRNGKey(0)
    assert "HIGHEST" in highest._reset.lower(key).as_text()
    assert "HIGHEST" not in collector._reset.lower(key).as_text()
    out = _copy(collected[0], tmp_path / "float32")
    with pytest.raises(dataset.DatasetError, match="different matmul_precision"):
        collect_lib.collect(out, highest, "f" * 64, OVERRIDES, progress_fn=lambda _: None)
    old = json.loads((out / dataset.MANIFEST).read_text())
    del old["matmul_precision"]
    (out / dataset.MANIFEST).write_text(json.dumps(old))
    # the scripts go on with a dataset at its own precision, a new one at the teacher's
    assert collect_lib.precision_for(out, "highest") == "default"
    assert collect_lib.precision_for(tmp_path / "new", "highest") == "highest"
    resumed = collect_lib.collect(out, collector, "f" * 64, OVERRIDES, progress_fn=lambda _: None)
    assert resumed["shards"] == collected[1]["shards"]  # nothing collected again
    assert resumed["matmul_precision"] == "default"


def test_checkpoint_hash(tmp_path):
    (tmp_path / "checkpoint.msgpack").write_bytes(b"params")
    (tmp_path / "metrics.jsonl").write_text("{}\n")
    before = collect_lib.checkpoint_hash(tmp_path)
    assert before == dataset.sha256_file(tmp_path / "checkpoint.msgpack")
    (tmp_path / "metrics.jsonl").write_text("{}\n{}\n")  # logs do not change the hash
    assert collect_lib.checkpoint_hash(tmp_path) == before
    with pytest.raises(FileNotFoundError):
        collect_lib.checkpoint_hash(tmp_path / "missing")


def test_config_is_validated_and_overrides_parse():
    with pytest.raises(ValueError, match="multiple of render_every"):
        CollectConfig(steps_per_shard=7, render_every=5)
    with pytest.raises(ValueError, match="renderer must be one of"):
        CollectConfig(renderer="vulkan")
    with pytest.raises(ValueError, match="give renderer raycam"):
        CollectConfig(randomization="training")
    with pytest.raises(ValueError, match="randomization must be one of"):
        CollectConfig(renderer="raycam", randomization="wild")
    assert parse_overrides(["obstacles=false", "ball_speed=1.0", "reward=eq3"]) == {
        "obstacles": False,
        "ball_speed": 1.0,
        "reward": "eq3",
    }


def _script(*args):
    return subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "collect_images.py"), *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )


def test_script_verify_and_missing_checkpoint(collected, tmp_path):
    ok = _script("--verify", str(collected[0]))
    assert ok.returncode == 0, ok.stderr
    assert "12 frames in 2 shard(s)" in ok.stdout
    bad = _script(str(tmp_path / "no_such_run"), "--out", str(tmp_path / "x"))
    assert bad.returncode == 1
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1 and "no_such_run" in lines[0], bad.stderr
