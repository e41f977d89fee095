"""The student end to end at tiny scale on the real env: a dataset rendered from a smoke
teacher, behaviour cloning, one DAgger round, closed-loop evaluation, scripts' errors.

The teacher is a real teacher checkpoint (``teacher.load_policy``) of the smoke network,
untrained: PPO would cost minutes of compiles here. Its output layer is scaled up so its
actions span [-1, 1] as a trained one's do (PPO's init keeps them near 0). The dataset
is rendered with the teacher driving (DAgger's collector with beta = 1), so the one
compiled env step serves the dataset and the DAgger round; the evaluation uses the env
of tests/test_evaluation.py, whose compiled step the persistent cache shares.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pentapede
import teacher as teacher_lib
from pentapede import evaluation
from pentapede import model as pmodel
from pentapede.camera.crosscheck import red_mask
from pentapede.camera.gl_renderer import HandCameraRenderer
from pentapede.camera.ray_renderer import RayRenderer
from student import ball_labels, closed_loop, collect, dataset, networks, policy, video
from student import train as train_lib
from student.dagger import common, device, host, ring_buffer
from teacher import checkpoint, ppo

ROOT = Path(__file__).resolve().parents[1]
# The env of tests/test_evaluation.py (defaults spelled out over the smoke preset's).
ENV = {"obstacles": False, "moving_ball": False, "reward": "eq2", "action_mode": "absolute"}
SIZE = 32
NET = {
    "conv_channels": (8, 16, 16),
    "latent_size": 32,
    "policy_hidden": (64, 64),
    "aux_hidden": 32,
}
STRIDE = 2  # the dataset keeps every 2nd control step
NUM_ENVS = 4
DEVICE_STEPS = 8  # control steps of a device DAgger round (the collect compiled once)
EVAL_SEED = 29  # the closed-loop episodes: two of the six start with the ball in the picture


def write_teacher(directory: Path, seed: int) -> Path:
    """A smoke-preset teacher checkpoint at its initialisation, actions scaled up."""
    overrides = [f"env.{k}={str(v).lower()}" for k, v in ENV.items()]
    overrides += ["network.actor_hidden=32,32", "network.critic_hidden=32,32"]
    cfg = teacher_lib.make_config("smoke", overrides + [f"train.seed={seed}"])
    env = pentapede.make_env(**cfg.env)
    spec = ppo.env_spec(env, cfg)
    state = ppo.init_training_state(cfg, spec, jax.random.PRNGKey(seed))
    actor = jax.tree.map(np.array, state.params["actor"])  # writable copies
    last = sorted(actor["params"]["MLP_0"])[-1]
    actor["params"]["MLP_0"][last]["kernel"] *= 60.0
    state = state.replace(params={**state.params, "actor": actor})
    counters = {"iteration": 0, "env_steps": 0, "phase": 2, "recent_rewards": []}
    checkpoint.save_checkpoint(
        directory, cfg, state, counters, checkpoint.make_meta(cfg, env, spec)
    )
    return directory


@pytest.fixture(scope="session")
def teacher_dirs(tmp_path_factory):
    return (
        write_teacher(tmp_path_factory.mktemp("teacher"), seed=0),
        write_teacher(tmp_path_factory.mktemp("other_teacher"), seed=1),
    )


@pytest.fixture(scope="session")
def teacher(teacher_dirs):
    return teacher_lib.load_policy(teacher_dirs[0])


@pytest.fixture(scope="session")
def env(teacher):
    return teacher.make_env()


@pytest.fixture(scope="session")
def renderer(env):
    with HandCameraRenderer(env, SIZE, SIZE) as r:
        yield r


@pytest.fixture(scope="session")
def net_cfg():
    return networks.NetworkConfig(image_height=SIZE, image_width=SIZE, frame_stride=STRIDE, **NET)


@pytest.fixture(scope="session")
def dataset_dir(teacher, teacher_dirs, env, renderer, net_cfg, tmp_path_factory):
    """256 frames: 4 envs x 128 steps, every 2nd kept, the teacher driving (beta = 1)."""
    out = tmp_path_factory.mktemp("images")
    collector = host.DaggerCollector(env, teacher.policy_fn, net_cfg, NUM_ENVS)
    params = networks.init_params(net_cfg, jax.random.PRNGKey(0))
    norm = {k: jnp.asarray(v) for k, v in networks.identity_normalizer().items()}
    arrays, _ = collector.rollout(
        params, norm, renderer, 128, jax.random.PRNGKey(3), 1.0, STRIDE, episode_base=0
    )
    digest = dataset.write_shard(out / dataset.shard_name(0), arrays)
    count = len(arrays["state"])
    dataset.write_manifest(
        out,
        {
            "format": dataset.FORMAT_VERSION,
            "config": {"collect": {"render_every": STRIDE}, "env_overrides": ENV},
            "teacher": {
                "path": str(teacher_dirs[0]),
                "sha256": collect.checkpoint_hash(teacher_dirs[0]),
            },
            "image_shape": [SIZE, SIZE, 3],
            "shards": [
                {"index": 0, "file": dataset.shard_name(0), "count": count, "sha256": digest}
            ],
            "total_frames": count,
        },
    )
    return out


def run_distill(dataset_dir, out, teacher_dir, train: dict, dagger: dict, **kwargs) -> dict:
    """``distill`` of the test network with the teacher, one DAgger round: its results."""
    lines: list[str] = []
    result = train_lib.distill(
        dataset_dir,
        out,
        network_overrides=NET,
        train_cfg=train_lib.TrainConfig(
            batch_size=32, learning_rate=1e-3, val_fraction=0.25, **train
        ),
        dagger_cfg=train_lib.DaggerConfig(rounds=1, num_envs=NUM_ENVS, beta=0.5, **dagger),
        teacher_dir=teacher_dir,
        log_fn=lines.append,
        **kwargs,
    )
    records = [json.loads(x) for x in (out / policy.METRICS).read_text().splitlines()]
    return {"out": out, "result": result, "lines": lines, "records": records}


@pytest.fixture(scope="session")
def distilled(dataset_dir, teacher_dirs, renderer, tmp_path_factory):
    train = {"bc_steps": 150, "log_every": 50}
    dagger = {"steps_per_round": 10, "train_steps": 20}
    out = tmp_path_factory.mktemp("student")
    return run_distill(dataset_dir, out, teacher_dirs[0], train, dagger, renderer=renderer)


def teacher_label(teacher, ball, state):
    """The teacher's action on the privileged obs rebuilt from the ball's truth + state: the
    env's ball values are the truth's displacements times its (eq. 1) alpha."""
    alpha = ball[:, :1]
    privileged = np.concatenate([alpha, alpha * ball[:, 1:], state], axis=1)
    return np.asarray(teacher.policy_fn({"privileged": jnp.asarray(privileged)}))


def test_dataset_labels_are_the_teachers_on_the_rendered_state(dataset_dir, teacher):
    data = dataset.load_dataset(dataset_dir)
    assert data["images"].shape == (256, SIZE, SIZE, 3) and data["state"].shape == (256, 93)
    # ball is the truth of the same state (obs["privileged"][:, :7] = alpha x it): with it,
    # the teacher's label is reproduced exactly (a random-weight teacher reads every input).
    np.testing.assert_allclose(
        teacher_label(teacher, data["ball"], data["state"]), data["action"], atol=1e-5
    )
    assert data["action"].std() > 0.2  # labels span the action range, not ~0
    alpha = data["ball"][:, 0]
    assert set(np.unique(alpha)) <= {0.0, 1.0}
    assert np.all(np.linalg.norm(data["ball"][:, 4:7], axis=1) > 0.1)  # never masked
    # The ball's pixels are the GL frames' red ones (red_mask misses its darkest side).
    mask = np.unpackbits(data["ball_mask"], axis=-1)[..., :SIZE].astype(bool)
    red = red_mask(data["images"])
    # how much of the ball these 256 frames show depends on where the random-weight teacher
    # walks: 20+ red pixels on one CPU, 11 on an AMD EPYC (issue 32); 5 keep the checks below
    # meaningful (a ball is at least 4 pixels)
    assert red.sum() >= 5, "the dataset shows too little of the ball"
    assert np.sum(red & ~mask) <= 0.05 * red.sum() and red.sum() >= 0.5 * mask.sum()
    # Within an episode the kept states are STRIDE control steps apart (frame stacking).
    for e in np.unique(data["episode"]):
        steps = np.sort(data["step"][data["episode"] == e])
        np.testing.assert_array_equal(np.diff(steps), STRIDE)
    assert len(np.unique(data["episode"])) > NUM_ENVS  # some episodes ended and restarted


def test_ball_values_match_the_env_and_the_image(env, renderer):
    """obs["privileged"][:, :7] is the ball seen from the rendered camera, by hand."""
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(11), 24))
    d = state.data
    base, rot = np.asarray(d.xpos[:, env._base]), np.asarray(d.xmat[:, env._base]).reshape(-1, 3, 3)
    cam = np.asarray(d.cam_xpos[:, env._cam])
    axis = -np.asarray(d.cam_xmat[:, env._cam]).reshape(-1, 3, 3)[:, :, 2]
    ball_pos = np.asarray(d.mocap_pos[:, env._ball_mocap])
    to_ball = (ball_pos - cam) / np.linalg.norm(ball_pos - cam, axis=1, keepdims=True)
    alpha = (np.sum(axis * to_ball, 1) >= np.cos(np.radians(env.config.fov_deg) / 2)).astype(float)
    truth = np.asarray(state.obs["privileged"][:, :7])
    np.testing.assert_array_equal(truth[:, 0], alpha)
    in_base = lambda v: np.einsum("bij,bi->bj", rot, v)  # R^T v
    np.testing.assert_allclose(truth[:, 1:4], alpha[:, None] * in_base(ball_pos - cam), atol=1e-5)
    np.testing.assert_allclose(truth[:, 4:7], alpha[:, None] * in_base(ball_pos - base), atol=1e-5)
    # The frames: a ball in the cone shows red pixels.
    red = red_mask(renderer.render(state)).sum(axis=(1, 2))
    assert alpha.sum() >= 2, "seed gives too few visible balls"
    assert np.all(red[alpha == 1] > 0)
    # The student's truth: the same displacements, never masked; its alpha is eq. 1's.
    pictures = ball_labels.BallPictures.for_env(env, SIZE, SIZE)
    ball = np.asarray(jax.jit(pictures.truth)(d))
    np.testing.assert_array_equal(ball[:, 0], alpha)
    np.testing.assert_allclose(ball[:, 1:4], in_base(ball_pos - cam), atol=1e-5)
    np.testing.assert_allclose(ball[:, 4:7], in_base(ball_pos - base), atol=1e-5)
    np.testing.assert_array_equal(alpha[:, None] * ball[:, 1:], truth[:, 1:])


def test_bc_loss_falls(distilled):
    bc = [r for r in distilled["records"] if r.get("phase") == "bc"]
    first, last = bc[0], bc[-1]
    assert first["step"] == 0 and last["step"] == 150
    # Student init outputs ~0: the first action MSE is the labels' mean square.
    assert last["train/action_mse"] < 0.5 * first["train/action_mse"]
    assert last["train/alpha_bce"] < first["train/alpha_bce"]
    assert "val/action_mse" in last  # whole episodes held out
    assert any(line.startswith("bc step    150/150") for line in distilled["lines"])


def test_a_student_runs_at_its_datasets_matmul_precision(distilled, teacher, env, net_cfg):
    """Its episodes run at the float32 matmul precision its dataset was collected at, the
    teacher's (a GPU's TF32 default moves MJX's physics): the saved student names it, and
    the DAgger rollouts are traced at it. This dataset's manifest names none: JAX's default,
    though the teacher trained at float32."""
    assert teacher.matmul_precision == "highest"
    student = policy.load_student(distilled["out"])
    assert student.matmul_precision == "default"
    older = {k: v for k, v in student.config.items() if k != "matmul_precision"}
    assert dataclasses.replace(student, config=older).matmul_precision is None  # the process's
    key = jax.random.PRNGKey(0)
    for precision, traced in (("highest", True), ("default", False)):
        rollout = host.DaggerCollector(env, teacher.policy_fn, net_cfg, NUM_ENVS, precision)
        assert ("HIGHEST" in rollout._reset.lower(key).as_text()) == traced


def test_init_from_a_saved_student(distilled, dataset_dir, tmp_path):
    """A later chunk starts from the saved params and normaliser: its first score on the
    held-out episodes is the saved student's last; another network is refused."""
    out = tmp_path / "again"
    cfg = train_lib.TrainConfig(
        bc_steps=1, batch_size=32, learning_rate=1e-3, log_every=50, val_fraction=0.25
    )
    train_lib.distill(
        dataset_dir, out, network_overrides=NET, train_cfg=cfg, log_fn=None,
        init_from=distilled["out"],
    )  # fmt: skip
    first = json.loads((out / policy.METRICS).read_text().splitlines()[0])
    saved = distilled["records"][-1]
    assert first["val/action_mse"] == pytest.approx(saved["val/action_mse"], rel=1e-4)
    saved_config = json.loads((out / policy.CONFIG).read_text())
    assert saved_config["init_from"] == str(distilled["out"])
    # The saved student's DAgger round is aggregated again (its metrics.jsonl names it).
    round_1 = (distilled["out"] / "dagger" / "round_001.npz").resolve()
    digest = dataset.sha256_file(round_1)
    assert saved_config["dagger_data"] == [{"path": str(round_1), "sha256": digest, "frames": 20}]
    # A chunk from that one: a round whose file is gone is left out with a warning, one
    # whose file changed is refused.
    moved, chunk = tmp_path / "moved", policy.load_student(out)

    def resave(dagger_data, **config):  # the config inside student.msgpack is the one read
        config = {**chunk.config, "dagger_data": dagger_data, **config}
        policy.save_checkpoint(moved, chunk.params, chunk.normalizer, config)

    resave([{"path": str(tmp_path / "gone.npz"), "sha256": digest}])
    lines: list[str] = []
    train_lib.distill(
        dataset_dir, tmp_path / "third", network_overrides=NET, train_cfg=cfg,
        log_fn=lines.append, init_from=moved,
    )  # fmt: skip
    assert any("gone.npz" in line and "going on without it" in line for line in lines)
    assert json.loads((tmp_path / "third" / policy.CONFIG).read_text())["dagger_data"] == []
    resave([{"path": str(dataset_dir / "shard_00000.npz"), "sha256": digest}])
    with pytest.raises(train_lib.DistillError, match="is not the saved one"):
        train_lib.distill(
            dataset_dir, tmp_path / "fourth", network_overrides=NET, train_cfg=cfg,
            log_fn=None, init_from=moved,
        )  # fmt: skip
    # Rounds rolled out at another precision than the dataset's ("default") are refused.
    resave([{"path": str(round_1), "sha256": digest}], matmul_precision="highest")
    with pytest.raises(train_lib.DistillError, match="precision 'highest', this run's at"):
        train_lib.distill(
            dataset_dir, tmp_path / "fifth", network_overrides=NET, train_cfg=cfg,
            log_fn=None, init_from=moved,
        )  # fmt: skip
    with pytest.raises(train_lib.DistillError, match="is not this run's"):
        train_lib.distill(
            dataset_dir, tmp_path / "other", network_overrides={**NET, "latent_size": 8},
            train_cfg=cfg, log_fn=None, init_from=distilled["out"],
        )  # fmt: skip


def test_dagger_round(distilled, teacher):
    out = distilled["out"]
    shard = dataset.load_shard(out / "dagger" / "round_001.npz")
    # 4 envs x 10 steps, every 2nd state kept.
    assert shard["images"].shape == (20, SIZE, SIZE, 3)
    np.testing.assert_allclose(
        teacher_label(teacher, shard["ball"], shard["state"]), shard["action"], atol=1e-5
    )
    assert np.all(shard["episode"] >= common.DAGGER_EPISODE_OFFSET)
    dagger = [r for r in distilled["records"] if r.get("phase") == "dagger"]
    assert len(dagger) == 1 and dagger[0]["beta"] == 0.5 and dagger[0]["recorded"] == 20
    assert 0.0 < dagger[0]["teacher_driven"] < 1.0
    assert distilled["records"][-1]["phase"] == "dagger1"
    student = policy.load_student(out, image_size=(SIZE, SIZE), frame_stack=1)
    c = student.config["counters"]
    assert c == {"bc_steps": 150, "dagger_rounds": 1, "dagger_frames": 20, "gradient_steps": 170}
    assert student.config["teacher"]["sha256"] == collect.checkpoint_hash(
        student.config["teacher"]["path"]
    )


def test_closed_loop_evaluation(distilled, renderer):
    student = policy.load_student(distilled["out"])
    env = student.make_env(episode_seconds=6.0)  # tests/test_evaluation.py's still_env
    student.check_env(env)
    seen = []

    m = env.mj_model
    ball_mocap, base_body = int(m.body_mocapid[m.body(pmodel.BALL).id]), m.body("base").id

    class Recording(closed_loop.ClosedLoopStudent):
        def __call__(self, state):
            # the ball's truth by hand, from the state it acts on: ball - base, base frame
            ball = np.asarray(state.data.mocap_pos)[:, ball_mocap]  # where the ball is now
            base = np.asarray(state.data.xpos)[:, base_body]
            rot = np.asarray(state.data.xmat)[:, base_body].reshape(-1, 3, 3)
            self.ball_base = np.einsum("bi,bij->bj", ball - base, rot)
            return super().__call__(state)

        def observe(self, state, alive):
            seen.append((self._ball.copy(), self.labels[:, 0].copy(), np.asarray(alive)))
            seen[-1] += (self._distance.copy(), self.ball_base)
            super().observe(state, alive)

    actor = Recording(student, env, renderer=renderer)
    with pytest.raises(ValueError, match="observer needs the Python loop"):
        evaluation.evaluate(env, actor, 2, seed=5, observer=actor)
    # 6 episodes: the batch of tests/test_evaluation.py's loop path, so its compiled step.
    metrics = evaluation.evaluate(env, actor, 6, seed=EVAL_SEED, jittable=False, observer=actor)
    for key in ("return", "in_view", "direction_error", "fall_rate", "settled_share"):
        assert np.isfinite(metrics[key])
    # xy_distance is defined by the episodes that lasted 5 s (an untrained student may have none)
    assert (metrics["xy_distance"] is None) == (metrics["settled_share"] == 0)
    if metrics["xy_distance"] is not None:
        assert np.isfinite(metrics["xy_distance"])
    # ball_position_rmse by hand: |predicted - true ball - base| on the alive steps with the
    # ball in the picture (its labels: the frame's ball pixels), and per distance bin; the
    # truth from the state's positions, not from the evaluator's own labels.
    pred, in_picture, alive, distance, ball_base = (np.stack(x) for x in zip(*seen, strict=True))
    visible = (alive > 0) & (in_picture == 1)
    assert visible.any(), "the seed never shows the ball"
    assert metrics["ball_visible_steps"] == visible.sum()
    assert metrics["ball_in_picture"] == pytest.approx(visible.sum() / (alive > 0).sum())
    hit = ((pred[..., 0] > 0.5) == (in_picture > 0.5)) & (alive > 0)
    assert metrics["ball_alpha_accuracy"] == pytest.approx(hit.sum() / (alive > 0).sum())
    err = np.sum((pred[..., 4:7] - ball_base) ** 2, axis=-1)
    assert metrics["ball_position_rmse"] == pytest.approx(np.sqrt(err[visible].mean()), rel=1e-5)
    bins = metrics["ball_position_rmse_bins"]
    assert sum(b["steps"] for b in bins.values()) == visible.sum()
    which = np.digitize(distance, ball_labels.DISTANCE_BINS)
    for i, name in enumerate(ball_labels.BIN_NAMES):  # each bin's rmse by hand (None: empty)
        here = visible & (which == i)
        assert bins[name]["steps"] == here.sum()
        want = np.sqrt(err[here].mean()) if here.any() else None
        assert bins[name]["rmse"] == (pytest.approx(want, rel=1e-5) if here.any() else None)
    assert metrics["renderer"].startswith("gl") and "in_picture" in metrics["labels"]


def _script(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _one_error_line(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_distill_script_errors(dataset_dir, teacher_dirs, tmp_path, capsys):
    main = _script("distill_student").main
    out = str(tmp_path / "student")
    assert main([str(tmp_path / "missing"), "--out", out]) == 1
    assert "no manifest.json" in _one_error_line(capsys)
    empty = tmp_path / "empty"
    empty.mkdir()
    dataset.write_manifest(empty, {"format": dataset.FORMAT_VERSION, "shards": []})
    assert main([str(empty), "--out", out]) == 1
    assert "empty" in _one_error_line(capsys)
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    for f in dataset_dir.iterdir():
        (corrupt / f.name).write_bytes(f.read_bytes())
    (corrupt / dataset.shard_name(0)).write_bytes(b"garbage")
    assert main([str(corrupt), "--out", out]) == 1
    assert "shard_00000.npz is corrupt" in _one_error_line(capsys)
    wrong = ["--teacher", str(teacher_dirs[1]), "--dagger-rounds", "1"]
    assert main([str(dataset_dir), "--out", out, *wrong]) == 1
    assert "is not the one that labelled the dataset" in _one_error_line(capsys)
    assert main([str(dataset_dir), "--out", out, "--dagger-rounds", "1"]) == 1
    assert "need the teacher" in _one_error_line(capsys)
    assert main([str(dataset_dir), "--out", out, "network.latent=3"]) == 2
    assert "no field 'latent'" in _one_error_line(capsys)
    assert main([str(dataset_dir), "--out", out, "network.image_height=64"]) == 1
    assert "dataset's images are 32x32" in _one_error_line(capsys)
    assert not (tmp_path / "student" / policy.STUDENT_FILE).exists()


def test_export_and_evaluate_scripts(distilled, tmp_path, capsys):
    path = tmp_path / "student.onnx"
    assert _script("export_onnx").main([str(distilled["out"]), "--out", str(path)]) == 0
    assert path.is_file() and "max abs diff" in capsys.readouterr().out
    # evaluate.py takes a student directory; one that does not fit the env is refused.
    argv = [str(distilled["out"]), "--env", "fixed_camera=true"]
    assert _script("evaluate").main(argv) == 1
    assert "student does not fit the env: env.fixed_camera" in _one_error_line(capsys)


def test_missing_export_modules_and_video_folders_are_refused(
    distilled, tmp_path, monkeypatch, capsys
):
    """export_onnx.py without onnx (or onnxruntime) names the install command; eval_video.py
    refuses an --out in a folder that does not exist: one line each, nothing written."""
    export = _script("export_onnx")
    real = export.importlib.util.find_spec
    monkeypatch.setattr(
        export.importlib.util, "find_spec", lambda name: None if name == "onnx" else real(name)
    )
    out = tmp_path / "student.onnx"
    assert export.main([str(distilled["out"]), "--out", str(out)]) == 1
    line = _one_error_line(capsys)
    assert "onnx not installed" in line and 'pip install -e ".[export]"' in line, line
    assert not out.exists()
    monkeypatch.undo()
    missing = tmp_path / "missing" / "folder" / "x.mp4"
    with pytest.raises(SystemExit) as stop:
        _script("eval_video").main([str(distilled["out"]), "--out", str(missing)])
    assert stop.value.code == 2
    line = _one_error_line(capsys)
    assert "does not exist" in line and str(missing.parent) in line, line
    assert not missing.parent.exists()


def test_the_student_v2_recipe(teacher_dirs, tmp_path, capsys):
    """--preset: student v2's recipe (occlusion on, the ray camera with training image
    randomization for the images and the device DAgger rounds, labels from the picture);
    its settings are its own, and an output directory of another recipe is refused."""
    from student import recipes

    for name in recipes.RECIPES:
        r = recipes.recipe(name)
        assert r.env == {"occlusion": True}
        assert (r.collect.renderer, r.collect.randomization) == ("raycam", "training")
        assert (r.dagger.backend, r.dagger.randomization) == ("device", "training")
        assert r.dagger.rounds >= 1 and r.train.bc_steps >= 1
        assert r.train.prev_action_dropout == 0.5  # no copycat (benchmarks/bench_copycat.py)
    main = _script("distill_student").main
    out = str(tmp_path / "v2")
    teacher = str(teacher_dirs[0])
    for argv, says in (
        (["--preset", "student-v3", "--teacher", teacher, "--out", out], "must be one of"),
        (["--preset", "student-v2", "--out", out], "needs --teacher"),
        (["--preset", "student-v2", "--teacher", teacher, "--out", out, "--bc-steps", "3"],
         "leave out bc_steps"),
        (["--preset", "student-v2", "--teacher", teacher, "--out", out, "--max-minutes", "0"],
         "--max-minutes must be > 0"),
    ):  # fmt: skip
        with pytest.raises(SystemExit) as stop:
            main(argv)
        assert stop.value.code == 2 and says in _one_error_line(capsys), argv
    (tmp_path / "v2").mkdir()
    (tmp_path / "v2" / recipes.RECIPE).write_text('{"recipe": "student-v2-tiny"}')
    assert main(["--preset", "student-v2", "--teacher", teacher, "--out", out]) == 1
    assert "holds recipe 'student-v2-tiny'" in _one_error_line(capsys)


@pytest.mark.slow
def test_a_distillation_killed_in_a_dagger_round_resumes(dataset_dir, teacher_dirs, tmp_path):
    """The real script, SIGKILLed in the middle of DAgger round 1 of 2 (its samples written,
    its training begun), then ``--resume``d: the student saved after BC is intact, the resume
    redoes round 1 from it (the very same samples) and goes on to the end; metrics.jsonl
    holds each round once."""
    out = tmp_path / "student"
    net = [f"network.{k}={','.join(map(str, v)) if isinstance(v, tuple) else v}" for k, v in
           NET.items()]  # fmt: skip
    argv = [
        str(dataset_dir), "--out", str(out), "--teacher", str(teacher_dirs[0]), "--bc-steps",
        "20", "--batch-size", "32", "--dagger-rounds", "2", "--dagger-envs", str(NUM_ENVS),
        "--dagger-steps", "10", "--dagger-train-steps", "50", "--workers", "1",
        "train.log_every=25", *net,
    ]  # fmt: skip
    path = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    env = {**os.environ, "PYTHONPATH": path}
    script = str(ROOT / "scripts" / "distill_student.py")
    proc = subprocess.Popen(
        [sys.executable, script, *argv], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True, env=env,
    )  # fmt: skip
    seen = []
    for line in proc.stdout:  # killed as soon as round 1's samples are on disk
        seen.append(line)
        if line.startswith("dagger round 1/2"):
            proc.send_signal(signal.SIGKILL)
            break
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "".join(seen[-20:])
    killed = policy.load_student(out)
    assert killed.config["counters"]["dagger_rounds"] == 0  # the one saved after BC
    assert killed.config["resume"] == {"next_round": 1, "last_round": 2}
    orphan = dataset.sha256_file(out / "dagger" / "round_001.npz")  # written, not yet saved
    resumed = subprocess.run(
        [sys.executable, script, "--resume", str(out), "--workers", "1"],
        capture_output=True, text=True, env=env, timeout=600,
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stdout[-3000:] + resumed.stderr[-3000:]
    assert "resuming" in resumed.stdout and "DAgger rounds 1..2 to go" in resumed.stdout
    student = policy.load_student(out)
    c = student.config["counters"]
    assert c == {"bc_steps": 20, "dagger_rounds": 2, "dagger_frames": 40, "gradient_steps": 120}
    assert [e["sha256"] for e in student.config["dagger_data"]][0] == orphan
    records = [json.loads(x) for x in (out / policy.METRICS).read_text().splitlines()]
    assert [r["round"] for r in records if r.get("phase") == "dagger"] == [1, 2]
    assert sum(r["phase"] == "bc" for r in records) == 2  # steps 0 and 20, once each


@pytest.fixture(scope="session")
def device_distilled(distilled, dataset_dir, teacher_dirs, tmp_path_factory):
    """One device DAgger round (round 2) on from the distilled student (round 1 aggregated)."""
    train = {"bc_steps": 0, "log_every": 10}
    dagger = {"steps_per_round": DEVICE_STEPS, "train_steps": 20, "backend": "device"}
    dagger["randomization"] = "training"  # the round's frames randomized per episode
    out = tmp_path_factory.mktemp("device_student")
    return run_distill(dataset_dir, out, teacher_dirs[0], train, dagger, init_from=distilled["out"])


@pytest.fixture(scope="session")
def device_collect(teacher, env, net_cfg):
    """(the device round's jitted collect of the test env, student params, normaliser)."""
    camera, _ = device.make_camera(env, net_cfg)
    collect = device.make_collect_fn(
        env, teacher.policy_fn, camera, net_cfg, NUM_ENVS, DEVICE_STEPS, STRIDE
    )
    params = networks.init_params(net_cfg, jax.random.PRNGKey(0))
    norm = {k: jnp.asarray(v) for k, v in networks.identity_normalizer().items()}
    return collect, params, norm


def test_device_collect_is_the_host_rollout(dataset_dir, teacher, env, net_cfg, device_collect):
    """With beta = 1 (the teacher drives) and the dataset's key, the device round visits
    the dataset's states (DaggerCollector's): the same labels, steps and episodes; its
    ray-cast frames are the GL frames but for edges and shading."""
    collect, params, norm = device_collect
    buffer = ring_buffer.make_buffer(20, net_cfg)
    buffer = buffer.replace(write=jnp.int32(8))  # 16 rows from row 8: the ring wraps
    buffer, totals, meta = collect(params, norm, buffer, jax.random.PRNGKey(3), 1.0)
    assert (int(buffer.write), int(buffer.count)) == (4, 16)
    got = device.round_arrays(buffer, 8, meta, STRIDE, episode_base=0)
    want = {k: v[:16] for k, v in dataset.load_dataset(dataset_dir).items()}
    # Two XLA programs of one rollout round differently (most without XLA's CPU fusion
    # emitters, pentapede.xla_cpu) and the contact solver carries it on: the first frames
    # agree to 1e-5, after 6 steps the joint velocities (up to 19 rad/s) differ by 0.04
    # and the teacher's actions by 0.004 (measured).
    first = got["step"] == 0
    for k, later in (("state", 0.1), ("ball", 1e-3), ("action", 0.01)):
        np.testing.assert_allclose(got[k][first], want[k][first], atol=1e-5, err_msg=k)
        np.testing.assert_allclose(got[k], want[k], atol=later, err_msg=k)
    for k in ("step", "episode"):
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    # The ball's pixels: the same segmentation of the same states (the first exactly).
    np.testing.assert_array_equal(got["ball_mask"][first], want["ball_mask"][first])
    mask_diff = np.unpackbits(got["ball_mask"] ^ want["ball_mask"], axis=-1)
    assert mask_diff.sum() <= 8, mask_diff.sum()
    diff = np.abs(got["images"].astype(int) - want["images"].astype(int))
    assert diff.mean() < 2.0 and np.mean(diff.max(-1) > 32) < 0.02
    stats = common.summarize(jax.device_get(totals), DEVICE_STEPS * NUM_ENVS, 16)
    assert stats["teacher_driven"] == 1.0 and stats["recorded"] == 16


def test_device_dagger_round(device_distilled, distilled, teacher):
    out = device_distilled["out"]
    shard = dataset.load_shard(out / "dagger" / "round_002.npz")
    assert shard["images"].shape == (16, SIZE, SIZE, 3)  # 4 envs x 8 steps, every 2nd kept
    np.testing.assert_allclose(
        teacher_label(teacher, shard["ball"], shard["state"]), shard["action"], atol=1e-5
    )
    assert np.all(shard["episode"] >= 2 * common.DAGGER_EPISODE_OFFSET)
    records = device_distilled["records"]
    (buffer,) = [r for r in records if r["phase"] == "dagger_buffer"]
    # the training rows: the dataset's and round 1's (aggregated again), then round 2's
    assert buffer["filled"] == buffer["capacity"] - 16 and buffer["filled"] > 20
    (collected,) = [r for r in records if r["phase"] == "dagger"]
    assert collected["round"] == 2 and collected["recorded"] == 16
    assert 0.0 < collected["teacher_driven"] < 1.0 and collected["collect_frames_per_s"] > 0
    trained = [r for r in records if r["phase"] == "dagger2"]
    assert [r["step"] for r in trained] == [10, 20]  # log_every = 10
    assert trained[-1]["train_steps_per_s"] > 0 and np.isfinite(trained[-1]["loss/total"])
    assert "val/action_mse" in trained[-1]
    student = policy.load_student(out)
    assert student.renderer == "raycam" and student.config["dagger"]["randomization"] == "training"
    assert student.config["labels"] == ball_labels.LABELS
    c = student.config["counters"]
    assert c == {"bc_steps": 0, "dagger_rounds": 1, "dagger_frames": 16, "gradient_steps": 20}
    assert [Path(e["path"]).name for e in student.config["dagger_data"]] == [
        "round_001.npz",
        "round_002.npz",
    ]


BUMP = jnp.array([1.0, 0.5, -2.0, 3.0, -1.0, 2.0, -3.0])  # added to obs["privileged"][:7]


class BumpedBall:
    """The env with its ball values obs["privileged"][:7] bumped by BUMP: what the teacher
    reads and the student must never see."""

    def __init__(self, env):
        self._env = env

    def __getattr__(self, name):
        return getattr(self._env, name)

    def _bumped(self, state):
        privileged = state.obs["privileged"].at[:7].add(BUMP)
        return state.replace(obs={**state.obs, "privileged": privileged})

    def reset(self, key):
        return self._bumped(self._env.reset(key))

    def step(self, state, action):
        return self._bumped(self._env.step(state, action))


def test_the_device_collect_never_shows_the_student_the_ball_values(
    teacher, env, net_cfg, device_collect
):
    """The whole device collect, the student driving (beta 0), in the env and in one whose
    obs["privileged"][:7] is bumped: the same states, frames, ball masks and truth; only the
    teacher's labels move."""
    collect, params, norm = device_collect
    camera, _ = device.make_camera(env, net_cfg)
    bumped = device.make_collect_fn(
        BumpedBall(env), teacher.policy_fn, camera, net_cfg, NUM_ENVS, DEVICE_STEPS, STRIDE
    )
    rows = []
    for fn in (collect, bumped):
        buffer = ring_buffer.make_buffer(20, net_cfg)
        buffer, totals, _ = fn(params, norm, buffer, jax.random.PRNGKey(6), 0.0)
        rows.append(jax.device_get(buffer.take(jnp.arange(16))))
        assert float(totals["teacher_driven"]) == 0.0
    # Two XLA programs (the bumped env adds an op) round a shading sum differently on a pixel
    # or two, one level (tests/test_raycam.py), and the student's action by as little: the
    # states agree to float rounding grown over 8 steps (measured: 1e-4 on one CPU, 7.1e-4
    # in 32 of 1,488 values on an AMD EPYC, issue 32), well under what a leak of the bump
    # into the student's input would move them; the teacher's labels move by the bump.
    diff = np.abs(rows[0]["images"].astype(int) - rows[1]["images"])
    assert diff.max() <= 1 and np.mean(diff > 0) < 1e-3
    np.testing.assert_array_equal(rows[0]["ball_mask"], rows[1]["ball_mask"])
    for k in ("state", "ball"):
        np.testing.assert_allclose(rows[0][k], rows[1][k], atol=5e-3, err_msg=k)
    assert np.abs(rows[0]["action"] - rows[1]["action"]).max() > 0.1


def test_student_action_ignores_the_ball_values(distilled, teacher, env, renderer):
    """obs["privileged"][:7] (alpha, ball - camera, ball - base) perturbed: the student's
    action, in the device round, in closed loop and in its video (``StudentView``: action,
    inset and lines) does not move; the teacher's does."""
    student = policy.load_student(distilled["out"])
    state = jax.jit(pentapede.VecEnv(env, 2).reset)(jax.random.PRNGKey(4))
    privileged = state.obs["privileged"].at[:, :7].add(BUMP)
    perturbed = state.replace(obs={**state.obs, "privileged": privileged})
    act = device.make_student_act(student.network)
    images = jnp.asarray(renderer.render(state))
    norm = {k: jnp.asarray(v) for k, v in student.normalizer.items()}
    for a, b in zip(
        act(student.params, norm, images, state.obs),
        act(student.params, norm, images, perturbed.obs),
        strict=True,
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    closed = [
        closed_loop.ClosedLoopStudent(student, env, renderer=renderer)(s)
        for s in (state, perturbed)
    ]
    np.testing.assert_array_equal(np.asarray(closed[0]), np.asarray(closed[1]))
    view = video.StudentView(student, env, 3 * SIZE)
    one = jax.tree.map(lambda x: x[:1], state)
    seen = [view(s) for s in (one, one.replace(obs=jax.tree.map(lambda x: x[:1], perturbed.obs)))]
    view.close()
    np.testing.assert_array_equal(np.asarray(seen[0][0]), np.asarray(seen[1][0]))
    np.testing.assert_array_equal(seen[0][1], seen[1][1])
    assert seen[0][2] == seen[1][2]
    assert np.abs(teacher.policy_fn(state.obs) - teacher.policy_fn(perturbed.obs)).max() > 1e-3


def test_student_video(device_distilled, env, tmp_path, capsys):
    """The inset is the frame the student acted on, upscaled, marked; the script writes it."""
    student = policy.load_student(device_distilled["out"])
    state = jax.jit(pentapede.VecEnv(env, 1).reset)(jax.random.PRNGKey(2))
    view = video.StudentView(student, env, 3 * SIZE)
    action, inset, lines = view(state)
    frame = view.frame  # the student's renderer (its config: the ray camera) at its size
    np.testing.assert_array_equal(frame, RayRenderer(env, SIZE, SIZE).render(state)[0])
    np.testing.assert_allclose(action, student.act(frame[None], state.obs["state"]), atol=1e-6)
    plain = np.kron(frame, np.ones((3, 3, 1), np.uint8))
    unmarked = view.draw(frame, None)[: 2 * SIZE]  # above the legend
    np.testing.assert_array_equal(unmarked, plain[: 2 * SIZE])
    ahead = view.draw(frame, np.array([0.0, 0.0, -1.0]))  # straight ahead: the centre
    centre = ahead[SIZE : 2 * SIZE, SIZE : 2 * SIZE]
    assert np.any(np.all(centre == video.TRUE_RGB, -1))
    assert lines[0].startswith("student alpha")
    view.close()
    path = tmp_path / "student.mp4"
    argv = [str(device_distilled["out"]), "--out", str(path), "--seconds", "0.1"]
    assert _script("eval_video").main([*argv, "--width", "160", "--height", "120"]) == 0
    assert "the student's frames from raycam" in capsys.readouterr().out
    cap = cv2.VideoCapture(str(path))
    count = 0
    while (frame := cap.read())[0]:
        count += 1
        assert frame[1].shape == (120, 160, 3)
    cap.release()
    assert count == 5  # 0.1 s at 50 Hz
