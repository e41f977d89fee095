"""End-to-end teacher training on the real env (CPU, tiny sizes): exact resume, NaN
safety, the 2-device data-parallel run, two processes, and the smoke preset's learning."""

import json
import os
import re
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import flax.serialization
import jax
import numpy as np
import pytest

from teacher import checkpoint, config, distributed, presets, trainer
from teacher.overrides import apply_overrides

REPO = Path(__file__).resolve().parents[1]

# 8 envs x 4 steps per iteration, 4 iterations; small nets. Shared by the tests here and
# in test_checkpoint.py (the compiled iteration is cached per process).
TINY = [
    "env.obstacles=true",
    "env.moving_ball=true",
    "train.num_envs=8",
    "train.horizon=4",
    "train.total_steps=128",
    "train.checkpoint_every=100",
    "train.phase1_steps=64",
    "ppo.minibatch_size=16",
    "ppo.num_epochs=2",
    "ppo.desired_kl=0.008",  # the default trust region, not the smoke preset's wide one
    "network.actor_hidden=16,16",
    "network.critic_hidden=16,16",
    # teacher v2's reward machinery: an alive term, two penalties ramped in over 2
    # iterations, a floor on the action std, whole-episode evaluations every 2 iterations
    "env.alive_scale=0.5",
    "env.power_scale=1e-4",
    "env.joint_speed_scale=0.2",
    "env.episode_seconds=1",
    "train.penalty_ramp_steps=64",
    "train.eval_every=2",
    "train.eval_envs=4",
    "ppo.min_log_std=-1.52",
]


def tiny_config(*extra: str) -> config.Config:
    return presets.make_config("smoke", TINY + list(extra))


_RUNS: dict = {}


@pytest.fixture(scope="session")
def tiny_runs(tmp_path_factory):
    """Run A: 1 iteration, then resume for 3 more. Run B: 4 iterations in one go.
    Made once per session (test_checkpoint.py imports this fixture too)."""
    if not _RUNS:
        _RUNS.update(_make_tiny_runs(tmp_path_factory))
    return _RUNS


def _make_tiny_runs(tmp_path_factory):
    cfg = tiny_config()
    a_dir = tmp_path_factory.mktemp("run_a")
    b_dir = tmp_path_factory.mktemp("run_b")
    first = trainer.train(cfg, a_dir, max_iterations=1, log_fn=None)
    resumed = trainer.train(cfg, a_dir, resume=True, log_fn=None)
    precisions = []  # JAX's matmul precision while each iteration ran
    whole = trainer.train(
        cfg,
        b_dir,
        log_fn=None,
        progress_fn=lambda s, m: precisions.append(jax.config.jax_default_matmul_precision),
    )
    return {"cfg": cfg, "a": a_dir, "b": b_dir, "first": first, "resumed": resumed,
            "whole": whole, "precisions": precisions}  # fmt: skip


def test_resume_equals_one_go(tiny_runs):
    first, resumed, whole = tiny_runs["first"], tiny_runs["resumed"], tiny_runs["whole"]
    assert first.stopped_early and first.counters["iteration"] == 1
    assert resumed.counters["iteration"] == whole.counters["iteration"] == 4
    # The resumed part steps on from the saved env state (iteration 2, phase 1), then
    # crosses the phase switch (64 steps = 2 iterations).
    assert resumed.counters["phase"] == whole.counters["phase"] == 2
    for x, y in zip(
        jax.tree.leaves(resumed.training_state), jax.tree.leaves(whole.training_state), strict=True
    ):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
    log_a = [json.loads(x) for x in (tiny_runs["a"] / "metrics.jsonl").read_text().splitlines()]
    log_b = [json.loads(x) for x in (tiny_runs["b"] / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in log_a] == [1, 2, 3, 4]
    for ra, rb in zip(log_a, log_b, strict=True):
        assert ra["loss/total"] == pytest.approx(rb["loss/total"], rel=1e-5, abs=1e-7)
        assert ra["phase"] == rb["phase"]


def test_training_runs_at_its_configs_matmul_precision(tiny_runs):
    # float32 ("highest") unless the config says otherwise; the process's own is JAX's default
    assert tiny_runs["cfg"].train.matmul_precision == "highest"
    assert tiny_runs["precisions"] == ["highest"] * 4
    assert jax.config.jax_default_matmul_precision is None


def test_run_directory_layout(tiny_runs):
    for name in ("checkpoint.msgpack", "env_state.msgpack", "config.json", "metrics.jsonl"):
        assert (tiny_runs["b"] / name).is_file(), name
    assert (tiny_runs["b"] / "curves.png").stat().st_size > 1000
    saved = json.loads((tiny_runs["b"] / "config.json").read_text())
    assert config.from_dict(saved) == tiny_runs["cfg"]
    rec = json.loads((tiny_runs["b"] / "metrics.jsonl").read_text().splitlines()[-1])
    for key in (
        "loss/policy",
        "loss/value",
        "loss/approx_kl",
        "loss/clipfrac",
        "loss/explained_variance",
        "train/learning_rate",
        "train/beta",
        "train/env_steps_per_s",
        "train/reward",
        "train/in_view",
        "train/xy_distance",
    ):
        assert key in rec, key
    for term in ("direction", "position", "alive", "power", "joint_speed", "clip_share"):
        assert f"reward/{term}" in rec, term
    log = [json.loads(x) for x in (tiny_runs["b"] / "metrics.jsonl").read_text().splitlines()]
    # the ramp: weight (env steps before the iteration) / 64, steps 0, 32, 64, 96
    assert [r["train/penalty_weight"] for r in log] == [0.0, 0.5, 1.0, 1.0]
    assert log[0]["reward/power"] == 0.0 and log[2]["reward/power"] < 0.0
    assert 0.0 <= rec["reward/clip_share"] <= 1.0
    # whole-episode evaluations on iterations 2 and 4, with evaluation.summarize's keys
    assert ["eval/return" in r for r in log] == [False, True, False, True]
    assert log[1]["eval/episodes"] == 4 and log[1]["eval/episode_length"] <= 50
    assert "eval/settled_share" in log[1] and "eval/falls_per_1000_steps" in log[1]
    assert min(r["train/log_std"] for r in log) >= -1.52 - 1e-6


def test_nan_params_stop_without_poisoning_checkpoint(tiny_runs, tmp_path):
    # Copy run B, poison its params (as if the update had diverged), resume: the loop must
    # stop naming the iteration and leave the last good checkpoint untouched.
    src = tiny_runs["b"]
    for name in ("checkpoint.msgpack", "env_state.msgpack", "config.json", "metrics.jsonl"):
        (tmp_path / name).write_bytes((src / name).read_bytes())
    payload = flax.serialization.msgpack_restore((tmp_path / "checkpoint.msgpack").read_bytes())
    kernel = payload["training_state"]["params"]["actor"]["params"]["MLP_0"]["Dense_0"]["kernel"]
    payload["training_state"]["params"]["actor"]["params"]["MLP_0"]["Dense_0"]["kernel"] = (
        np.full_like(kernel, np.nan)
    )
    (tmp_path / "checkpoint.msgpack").write_bytes(flax.serialization.msgpack_serialize(payload))
    poisoned = (tmp_path / "checkpoint.msgpack").read_bytes()
    cfg = apply_overrides(tiny_runs["cfg"], ["train.total_steps=256"])
    with pytest.raises(trainer.TrainingDiverged, match=r"non-finite .* at iteration 5"):
        trainer.train(cfg, tmp_path, resume=True, log_fn=None)
    assert (tmp_path / "checkpoint.msgpack").read_bytes() == poisoned


def test_a_fresh_start_refuses_a_folder_that_holds_a_run(tmp_path):
    """Through the API as through the CLI: a fresh run never replaces a checkpoint, and the
    run's log stays whole (it used to be deleted before the first compile)."""
    (tmp_path / checkpoint.CHECKPOINT).write_bytes(b"a run's parameters")
    (tmp_path / checkpoint.METRICS).write_text('{"iteration": 1}\n{"iteration": 2}\n')
    with pytest.raises(FileExistsError, match="holds a run: resume it"):
        trainer.train(tiny_config(), tmp_path, log_fn=None)
    assert (tmp_path / checkpoint.CHECKPOINT).read_bytes() == b"a run's parameters"
    assert len((tmp_path / checkpoint.METRICS).read_text().splitlines()) == 2


TWO_DEVICES = textwrap.dedent(
    """
    import sys, jax, numpy as np
    sys.path.insert(0, {tests!r})
    from test_train_teacher import tiny_config
    from teacher import trainer
    assert len(jax.local_devices()) == 2, jax.local_devices()
    cfg = tiny_config("train.num_devices=2", "train.phase1_steps=0", "train.total_steps=96")
    seen = []
    res = trainer.train(cfg, {out!r}, log_fn=None, progress_fn=lambda s, m: seen.append(m))
    assert res.counters["iteration"] == 3, res.counters
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(res.training_state))
    assert all(m["train/params_finite"] == 1.0 for m in seen)
    # replicated params: every device holds the same copy after the pmean'd updates
    phase = trainer._build_phase(cfg, 2, trainer.ppo.make_mesh(2), *trainer._default_env_fns())
    ts = trainer.ppo.replicate(res.training_state, trainer.ppo.make_mesh(2))
    env_state = phase.reset_fn(jax.random.PRNGKey(5))
    assert len(jax.tree.leaves(env_state)[0].addressable_shards) == 2
    ts, env_state, m = phase.epoch_fn(ts, env_state, np.float32(0.0), np.float32(1.0))
    for leaf in jax.tree.leaves(ts.params):
        a, b = (np.asarray(s.data) for s in leaf.addressable_shards)
        np.testing.assert_array_equal(a, b)
    print("OK", float(m["loss/total"]))
    """
)


@pytest.mark.slow
def test_two_device_data_parallel(tmp_path):
    code = TWO_DEVICES.format(tests=str(REPO / "tests"), out=str(tmp_path / "run"))
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2"
    env = dict(os.environ, XLA_FLAGS=flags.strip())
    proc = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "OK" in proc.stdout


@pytest.mark.slow
def test_smoke_preset_improves(tmp_path):
    """The real script, smoke preset: its critic learns (explained variance of the last 8
    iterations > 0.5, from about 0 over the first 4) and its policy does not get worse (the
    per-step reward of the last 16 iterations at least 0.9 x the first 8's). 40 iterations of
    128 envs learn little of the task: on an AMD EPYC the reward rose only 5-6 % (two builds;
    its per-iteration noise is 10 %), while the explained variance went to 0.84-0.86 in both,
    so the policy's figure is a guard against a collapse, not a proof of learning (an earlier
    10 % bound passed on one machine at +20 % and +70 % and failed on this one: issue 32)."""
    out = tmp_path / "smoke"
    proc = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "train_teacher.py"), "--preset", "smoke", "--out",
         str(out)],
        capture_output=True,
        text=True,
        timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    records = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(records) == 40
    # Per-step reward (episode means are censored early on: only short episodes end).
    first = np.mean([r["train/reward"] for r in records[:8]])
    last = np.mean([r["train/reward"] for r in records[-16:]])
    ev_first = np.mean([r["loss/explained_variance"] for r in records[:4]])
    ev_last = np.mean([r["loss/explained_variance"] for r in records[-8:]])
    print(f"smoke: reward/step {first:.4f} -> {last:.4f}, explained variance {ev_last:.2f}")
    assert ev_first < 0.2 and ev_last > 0.5, (ev_first, ev_last)
    assert last > 0.9 * first, (first, last)


TWO_PROCESSES = textwrap.dedent(
    """
    import sys, jax
    from jax.experimental import multihost_utils
    sys.path[:0] = [{tests!r}, {scripts!r}]
    import train_teacher
    from test_train_teacher import TINY
    from teacher import checkpoint, report

    pid = int(sys.argv[1])
    if pid:
        def no_writes(*args, **kwargs):
            raise AssertionError("process 1 wrote a file")
        checkpoint.atomic_write = report.append_metrics = report.plot_curves = no_writes
    flags = ["--coordinator", {address!r}, "--num-processes", "2", "--process-id", str(pid)]
    tiny = TINY + ["train.phase1_steps=0", "train.total_steps=64"]
    assert train_teacher.main(["--out", {out!r}, "--max-iterations", "1", *flags, *tiny]) == 0
    multihost_utils.sync_global_devices("checkpoint written")
    assert train_teacher.main(["--resume", {out!r}, *flags]) == 0
    """
)


@pytest.mark.slow
def test_two_processes(tmp_path):
    """Two processes of one CPU device each (jax.distributed, gloo collectives) share
    one run directory: 1 iteration, then a resume for 1 more. Process 0 alone writes;
    both end with the params the checkpoint holds."""
    with socket.socket() as s:
        s.bind(("localhost", 0))
        address = f"localhost:{s.getsockname()[1]}"
    out = tmp_path / "run"
    code = TWO_PROCESSES.format(
        tests=str(REPO / "tests"), scripts=str(REPO / "scripts"), address=address, out=str(out)
    )
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    paths = [tmp_path / f"process{pid}.log" for pid in (0, 1)]
    procs = []
    try:
        for pid, path in enumerate(paths):
            with open(path, "w") as log:
                cmd = [sys.executable, "-c", code, str(pid)]
                procs.append(subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT))
        for p in procs:
            p.wait(timeout=600)
    finally:
        for p in procs:
            p.kill()  # a no-op for those that exited
    logs = [path.read_text() for path in paths]
    for p, log in zip(procs, logs, strict=True):
        assert p.returncode == 0, log[-3000:]
    digests = [
        re.findall(rf"process {i}/2: params digest (\w+)", log) for i, log in enumerate(logs)
    ]
    assert len(digests[0]) == len(digests[1]) == 2, digests
    assert digests[0] == digests[1], digests
    saved = checkpoint.load_checkpoint(out)
    assert saved.counters["iteration"] == 2
    assert distributed.digest(saved.training_state["params"]) == digests[0][-1]
    records = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in records] == [1, 2]
