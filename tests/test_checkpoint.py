"""Checkpoint round trip, load_policy from the directory alone, mismatches and corruption
refused. Uses the runs made in test_train_teacher.py (session fixture)."""

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import test_train_teacher

import pentapede
from pentapede import atomic_files
from teacher import acting, checkpoint, load_policy, ppo, trainer
from teacher.checkpoint import CheckpointError, CheckpointMismatchError
from teacher.overrides import apply_overrides

tiny_runs = test_train_teacher.tiny_runs  # the session fixture of the training tests


def test_round_trip_restores_training_state(tiny_runs):
    ckpt = checkpoint.load_checkpoint(tiny_runs["b"])
    assert ckpt.config == tiny_runs["cfg"]
    assert ckpt.counters["iteration"] == 4 and ckpt.counters["phase"] == 2
    assert ckpt.counters["env_steps"] == 128
    env = pentapede.make_env(**trainer.config_lib.phase_env_overrides(ckpt.config, 2))
    spec = ppo.env_spec(env, ckpt.config)
    template = ppo.init_training_state(ckpt.config, spec, jax.random.PRNGKey(123))
    restored = checkpoint.restore_into(template, ckpt.training_state, "state", ckpt.directory)
    final = tiny_runs["whole"].training_state
    for x, y in zip(jax.tree.leaves(restored), jax.tree.leaves(final), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert float(restored.lr) == pytest.approx(float(final.lr))


def test_load_policy_from_directory(tiny_runs):
    policy = load_policy(tiny_runs["b"])
    assert policy.env_overrides == dict(tiny_runs["cfg"].env)
    env = policy.make_env()
    policy.check_env(env)
    assert policy.obs_key == "privileged"
    vec = pentapede.VecEnv(env, 3)
    state = jax.jit(vec.reset)(jax.random.PRNGKey(0))
    loaded = policy(state.obs)
    assert loaded.shape == (3, 18) and np.all(np.isfinite(loaded)) and np.all(np.abs(loaded) <= 1)
    # the trained actor itself (the run's final training state, never saved or loaded) on
    # the same observations: the loaded policy acts as it does
    cfg, trained = tiny_runs["cfg"], tiny_runs["whole"].training_state
    actor, _ = ppo.make_networks(cfg, ppo.env_spec(env, cfg))
    own = acting.deterministic_action(
        actor.apply,
        trained.params["actor"],
        trained.obs_stats["actor"],
        state.obs["privileged"],
        jnp.asarray(ppo.env_spec(env, cfg).active_mask),
        cfg.ppo.normalize_obs,
        cfg.ppo.obs_clip,
    )
    np.testing.assert_allclose(loaded, own, rtol=1e-6, atol=1e-6)
    assert np.abs(np.asarray(own)).max() > 1e-3  # not a policy that acts 0 everywhere
    assert dataclasses.asdict(env.config)["moving_ball"] is True


def test_mismatched_env_refused(tiny_runs):
    with pytest.raises(CheckpointMismatchError, match="history_length"):
        load_policy(tiny_runs["b"], env=pentapede.make_env(history_length=3))
    with pytest.raises(CheckpointMismatchError, match="fixed_camera|action_mask"):
        load_policy(tiny_runs["b"], env=pentapede.make_env(fixed_camera=True))
    # Resuming with an env variant the checkpoint was not trained on is refused, one line.
    cfg = apply_overrides(tiny_runs["cfg"], ["env.fixed_camera=true"])
    with pytest.raises(CheckpointMismatchError) as err:
        trainer.train(cfg, tiny_runs["a"], resume=True, log_fn=None)
    assert "\n" not in str(err.value)


def test_network_shape_mismatch_refused(tiny_runs, tmp_path):
    cfg = apply_overrides(tiny_runs["cfg"], ["network.actor_hidden=8,8"])
    env = pentapede.make_env(**cfg.env)
    spec = ppo.env_spec(env, cfg)
    template = ppo.init_training_state(cfg, spec, jax.random.PRNGKey(0))
    ckpt = checkpoint.load_checkpoint(tiny_runs["b"])
    with pytest.raises(CheckpointMismatchError, match="shape"):
        checkpoint.restore_into(template, ckpt.training_state, "state", ckpt.directory)


def test_missing_and_corrupt_refused(tiny_runs, tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_policy(tmp_path / "nothing")
    for name in ("checkpoint.msgpack", "config.json"):
        (tmp_path / name).write_bytes((tiny_runs["b"] / name).read_bytes())
    data = (tmp_path / "checkpoint.msgpack").read_bytes()
    (tmp_path / "checkpoint.msgpack").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt"):
        load_policy(tmp_path)
    (tmp_path / "checkpoint.msgpack").write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="corrupt"):
        load_policy(tmp_path)


def test_atomic_write_leaves_no_temp_files(tmp_path):
    atomic_files.atomic_write(tmp_path / "x.bin", b"abc")
    atomic_files.atomic_write(tmp_path / "x.bin", b"defg")
    assert (tmp_path / "x.bin").read_bytes() == b"defg"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.bin"]
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "x.bin").stat().st_mode & 0o777 == 0o666 & ~umask  # as open() gives
    with pytest.raises(TypeError):  # a write that fails: the old file stays, no temporary
        atomic_files.atomic_write(tmp_path / "x.bin", None)
    assert (tmp_path / "x.bin").read_bytes() == b"defg"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.bin"]
    atomic_files.write_json(tmp_path / "new" / "x.json", {"a": [1, 2]})  # its folder is made
    assert json.loads((tmp_path / "new" / "x.json").read_text()) == {"a": [1, 2]}


def test_a_kill_between_the_files_never_pairs_a_config_with_other_params(tmp_path, monkeypatch):
    """The checkpoint holds its config: a save killed after checkpoint.msgpack, before
    config.json, loads the new params with the new config (config.json, the readable copy,
    is the old one until the next save); one killed before the checkpoint loads the old pair
    (issue 29: config.json was written first, so a kill between left a new config beside old
    params)."""
    from teacher import presets

    old_cfg = presets.make_config("smoke")
    new_cfg = apply_overrides(old_cfg, ["train.total_steps=99999"])
    meta = {"action_mask": [1.0]}
    counters = {"iteration": 1, "env_steps": 8, "phase": 2}
    checkpoint.save_checkpoint(tmp_path, old_cfg, {"w": np.zeros(2)}, counters, meta)
    real = checkpoint.atomic_write

    def killed_at(name):
        def write(path, data):
            if path.name == name:
                raise KeyboardInterrupt
            real(path, data)

        return write

    monkeypatch.setattr(checkpoint, "atomic_write", killed_at(checkpoint.CONFIG))
    with pytest.raises(KeyboardInterrupt):
        checkpoint.save_checkpoint(tmp_path, new_cfg, {"w": np.ones(2)}, counters, meta)
    saved = checkpoint.load_checkpoint(tmp_path)
    assert saved.config == new_cfg and np.array_equal(saved.training_state["w"], np.ones(2))
    assert checkpoint.read_config(tmp_path) == old_cfg  # the readable copy, one save behind
    monkeypatch.setattr(checkpoint, "atomic_write", killed_at(checkpoint.CHECKPOINT))
    with pytest.raises(KeyboardInterrupt):
        checkpoint.save_checkpoint(tmp_path, old_cfg, {"w": np.zeros(2)}, counters, meta)
    saved = checkpoint.load_checkpoint(tmp_path)
    assert saved.config == new_cfg and np.array_equal(saved.training_state["w"], np.ones(2))


def test_the_light_reader_names_the_checkpoint_files_as_the_loaders_do():
    """student/saved_env.py spells out the teacher's file names (teacher.checkpoint needs flax)."""
    from student import saved_env

    assert saved_env.TEACHER_FILE == checkpoint.CHECKPOINT
    assert saved_env.TEACHER_CONFIG == checkpoint.CONFIG
