"""The student's pieces that need no env step: network shapes, frame stacking, losses,
augmentation, checkpoints (round trip, corrupt, mismatched) and the ONNX export's parity."""

from __future__ import annotations

import dataclasses
import json

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pentapede
from student import configs, export, networks, policy, samples, training

SMALL = networks.NetworkConfig(image_height=32, image_width=32, conv_channels=(8, 16, 16))


def perturbed_params(cfg, seed=0):
    """Init params plus noise, so no layer is near zero (the action head starts tiny)."""
    params = networks.init_params(cfg, jax.random.PRNGKey(seed))
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.PRNGKey(seed + 1), len(leaves))
    noisy = [x + 0.1 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys, strict=True)]
    return jax.tree.unflatten(tree, noisy)


def random_normalizer(size=networks.STATE_SIZE, seed=0):
    rng = np.random.default_rng(seed)
    return {
        "mean": rng.normal(size=size).astype(np.float32),
        "std": rng.uniform(0.5, 2.0, size).astype(np.float32),
    }


@pytest.mark.parametrize("frame_stack", [1, 3])
def test_shapes_and_size(frame_stack):
    cfg = networks.NetworkConfig(frame_stack=frame_stack)
    params = networks.init_params(cfg, jax.random.PRNGKey(0))
    apply = networks.make_apply_fn(cfg)
    images = jnp.zeros((5, 64, 64, 3 * frame_stack), jnp.uint8)
    action, ball = apply(params, networks.identity_normalizer(), images, jnp.zeros((5, 93)))
    assert action.shape == (5, 18) and ball.shape == (5, 7)
    assert np.all((ball[:, 0] > 0) & (ball[:, 0] < 1))  # alpha is a probability
    # The default network is small: ~137k parameters at k = 1 (the first conv grows with k).
    assert 100_000 < networks.param_count(params) < 200_000
    assert "parameters" in networks.describe(cfg, params)


def test_sizes_match_the_env():
    from pentapede import observations

    assert networks.BALL_SIZE == observations.BALL_SIZE
    assert networks.STATE_SIZE == observations.PRIVILEGED_SIZE - observations.BALL_SIZE
    assert configs.ACTION_SIZE == pentapede.make_env().action_size
    assert set(networks.ACTIVATIONS) == set(configs.ACTIVATIONS)  # the names configs accepts


def test_config_is_validated():
    with pytest.raises(ValueError, match="conv_kernel must be odd"):
        networks.NetworkConfig(conv_kernel=4)
    with pytest.raises(ValueError, match="unknown fields"):
        networks.NetworkConfig.from_dict({"latent": 3})


def test_network_differences():
    """Params serve another config only where nothing but a single frame's stride differs."""
    one = networks.NetworkConfig(frame_stack=1, frame_stride=2)
    assert one.differences(networks.NetworkConfig(frame_stack=1, frame_stride=5)) == []
    stacked = networks.NetworkConfig(frame_stack=3, frame_stride=2)
    assert stacked.differences(dataclasses.replace(stacked, frame_stride=5)) == ["frame_stride"]
    assert one.differences(stacked) == ["frame_stack"]
    assert one.differences(dataclasses.replace(one, latent_size=8)) == ["latent_size"]


def test_stack_index_and_the_runtime_stacker_agree():
    # Two episodes recorded every 2 control steps, rows interleaved as the collector writes
    # them (one row per env per recorded step): episode 7 at steps 0, 2, 4; episode 9 at 6, 8.
    episode = np.array([7, 9, 7, 9, 7])
    step = np.array([0, 6, 2, 8, 4])
    idx = samples.stack_index(episode, step, 3)
    # Oldest first; an episode's first row stands in for the frames before it.
    np.testing.assert_array_equal(idx, [[0, 0, 0], [1, 1, 1], [0, 0, 2], [1, 1, 3], [0, 2, 4]])

    # The same frames at run time: env 0 plays episode 7 from its start, one push per control
    # step; the dataset kept every 2nd step, so the stacker's stride is 2.
    frames = np.arange(5 * 2 * 2 * 3, dtype=np.uint8).reshape(5, 2, 2, 3)  # frame t at step t
    stacker = policy.FrameStacker(num_envs=1, frame_stack=3, stride=2)
    got = [stacker.push(frames[t][None], np.array([t == 0]))[0] for t in range(5)]
    recorded = frames[[0, 2, 4]]  # what the dataset holds for episode 7: steps 0, 2, 4
    for row, t in ((0, 0), (2, 2), (4, 4)):
        expected = samples.gather_images(recorded, np.array([[0, 0, 0], [0, 0, 1], [0, 1, 2]]))
        np.testing.assert_array_equal(got[t], expected[row // 2])
    # A new episode refills the history with its first frame.
    again = stacker.push(frames[1][None], np.array([True]))[0]
    np.testing.assert_array_equal(again, np.concatenate([frames[1]] * 3, axis=-1))


def test_losses_worked_example():
    # Two samples: the first sees the ball (alpha 1), the second does not (targets 0).
    batch = {
        "action": jnp.array([[1.0, 0.0], [0.0, 0.0]]),
        "ball": jnp.array([[1.0, 1, 1, 1, 2, 2, 2], [0.0, 0, 0, 0, 0, 0, 0]]),
    }
    action = jnp.array([[0.0, 0.0], [0.0, 1.0]])  # squared errors 1 and 1 over 4 values
    aux = jnp.array([[0.0, 1, 1, 1, 2, 2, 0], [0.0, 5, 5, 5, 5, 5, 5]])  # logits 0
    t = training.losses(action, aux, batch)
    assert float(t["action_mse"]) == pytest.approx(0.5)
    assert float(t["alpha_bce"]) == pytest.approx(np.log(2.0))  # sigmoid(0) = 0.5 both
    # Only the visible sample counts: one displacement off by 2 -> 4 / (6 * 1).
    assert float(t["ball_mse"]) == pytest.approx(4.0 / 6.0)
    assert float(t["ball_base_sq_sum"]) == pytest.approx(4.0)
    assert float(t["visible"]) == 1.0


def test_augmentation():
    cfg = configs.TrainConfig(brightness=0.3, color=0.2, max_shift=3)
    x = networks.image_to_float(
        jax.random.randint(jax.random.PRNGKey(0), (4, 16, 16, 6), 0, 256).astype(jnp.uint8)
    )
    y, shift = training.augment_images(jax.random.PRNGKey(1), x, cfg)
    assert shift.shape == (4, 2) and int(jnp.abs(shift).max()) <= 3
    assert y.shape == x.shape and float(y.min()) >= -0.5 and float(y.max()) <= 0.5
    assert not np.allclose(y, x)
    np.testing.assert_array_equal(y, training.augment_images(jax.random.PRNGKey(1), x, cfg)[0])
    off = configs.TrainConfig(brightness=0.0, color=0.0, max_shift=0)
    np.testing.assert_allclose(
        training.augment_images(jax.random.PRNGKey(1), x, off)[0], x, atol=1e-6
    )


def test_prev_action_dropout_blanks_only_that_input():
    """rate 1: the loss does not see prev_action (perturbing it changes nothing) but does
    see the rest of the state; rate 0.5 blanks about half the rows, whole."""
    s = jax.random.normal(jax.random.PRNGKey(0), (400, SMALL.state_size))
    dropped = training.drop_prev_action(jax.random.PRNGKey(1), s, 0.5)
    blank = np.all(np.asarray(dropped[:, training.PREV_ACTION]) == 0, axis=1)
    assert 150 < blank.sum() < 250
    outside = np.ones(SMALL.state_size, bool)
    outside[training.PREV_ACTION] = False
    np.testing.assert_array_equal(dropped[:, outside], s[:, outside])
    np.testing.assert_array_equal(dropped[~blank], s[~blank])

    keys = jax.random.split(jax.random.PRNGKey(2), 3)
    batch = {
        "images": jax.random.randint(keys[0], (8, 32, 32, 3), 0, 256).astype(jnp.uint8),
        "state": jax.random.normal(keys[1], (8, SMALL.state_size)),
        "ball": jnp.zeros((8, 7)),
        "ball_mask": jnp.zeros((8, 32, 4), jnp.uint8),  # no ball pixels (32 x 32, packed)
        "action": jax.random.normal(keys[2], (8, SMALL.action_size)),
    }
    norm = {k: jnp.asarray(v) for k, v in networks.identity_normalizer().items()}

    def loss(rate, column):
        cfg = configs.TrainConfig(prev_action_dropout=rate, augment=False)
        step = training.make_train_step(SMALL, cfg)
        params = networks.init_params(SMALL, jax.random.PRNGKey(0))
        opt_state = training.make_optimizer(cfg).init(params)
        state = batch["state"].at[:, column].add(3.0)
        _, _, metrics = step(params, opt_state, norm, {**batch, "state": state}, keys[0])
        return float(metrics["loss/total"])

    prev, other = training.PREV_ACTION.start, training.PREV_ACTION.stop
    base = loss(1.0, slice(0, 0))
    assert loss(1.0, prev) == base and loss(1.0, other) != base
    assert loss(0.0, prev) != loss(0.0, slice(0, 0))
    with pytest.raises(ValueError, match="prev_action_dropout must be in"):
        configs.TrainConfig(prev_action_dropout=1.5)


def save_small(tmp_path, cfg=SMALL, env_config=None):
    params = perturbed_params(cfg)
    norm = random_normalizer()
    config = {"network": cfg.to_dict(), "env_overrides": {"obstacles": False}}
    if env_config is not None:
        config["env_config"] = env_config
    policy.save_checkpoint(tmp_path, params, norm, config)
    return params, norm


def test_checkpoint_round_trip(tmp_path):
    params, norm = save_small(tmp_path)
    assert policy.is_student_dir(tmp_path) and not list(tmp_path.glob("*.tmp*"))
    student = policy.load_student(tmp_path, image_size=(32, 32), frame_stack=1)
    assert student.network == SMALL
    assert json.loads((tmp_path / policy.CONFIG).read_text())["network"]["conv_channels"] == [
        8,
        16,
        16,
    ]
    inputs = export.random_inputs(SMALL, 3)
    want_action, want_ball = networks.make_apply_fn(SMALL)(
        params, norm, inputs["image"], inputs["state"]
    )
    action, ball = student.infer(inputs["image"], inputs["state"])
    np.testing.assert_allclose(action, want_action, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ball, want_ball, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        student.predict_ball(inputs["image"], inputs["state"]), want_ball, rtol=1e-5, atol=1e-6
    )  # its own compiled program: float32 rounding of a few ulp (1.5e-6 at 3.7 seen in CI)
    assert student.env_overrides == {"obstacles": False}


def test_checkpoint_mismatch_and_corruption(tmp_path):
    save_small(tmp_path, env_config={"fixed_camera": False, "action_mode": "absolute"})
    with pytest.raises(policy.StudentMismatchError, match="takes 32x32 images, not 64x64"):
        policy.load_student(tmp_path, image_size=(64, 64))
    with pytest.raises(policy.StudentMismatchError, match="stacks 1 frame"):
        policy.load_student(tmp_path, frame_stack=3)
    student = policy.load_student(tmp_path)
    inputs = export.random_inputs(SMALL, 2)
    with pytest.raises(policy.StudentMismatchError, match="images are 64x64 with 3 channels"):
        student.act(np.zeros((2, 64, 64, 3), np.uint8), inputs["state"])
    with pytest.raises(policy.StudentMismatchError, match="state obs has 100 values"):
        student.act(inputs["image"], np.zeros((2, 100), np.float32))
    # An env whose variant differs from the one it was trained in.
    with pytest.raises(policy.StudentMismatchError, match="env.fixed_camera=False"):
        student.check_env(pentapede.make_env(obstacles=False, fixed_camera=True))
    student.check_env(pentapede.make_env(obstacles=False, action_mode="absolute"))

    # A config.json network that the saved params do not fit: refused, not half-loaded.
    raw = flax.serialization.msgpack_restore((tmp_path / policy.STUDENT_FILE).read_bytes())
    config = json.loads(raw["config"])
    config["network"]["latent_size"] = 32
    raw["config"] = json.dumps(config)
    (tmp_path / policy.STUDENT_FILE).write_bytes(flax.serialization.msgpack_serialize(raw))
    with pytest.raises(
        policy.StudentMismatchError,
        match=r"has shape \(\d+, 64\), the network config needs \(\d+, 64\)",
    ):
        policy.load_student(tmp_path)

    (tmp_path / policy.STUDENT_FILE).write_bytes(b"\x00garbage")
    with pytest.raises(policy.StudentCheckpointError, match="corrupt student checkpoint"):
        policy.load_student(tmp_path)
    with pytest.raises(policy.StudentCheckpointError, match="no student checkpoint"):
        policy.load_student(tmp_path / "nowhere")


@pytest.mark.parametrize(
    ("cfg", "image_dtype"),
    [
        (SMALL, "uint8"),
        (networks.NetworkConfig(frame_stack=2, activation="relu"), "float32"),
        (dataclasses.replace(SMALL, state_input="measured"), "uint8"),
    ],
)
def test_onnx_parity(tmp_path, cfg, image_dtype):
    params, norm = perturbed_params(cfg), random_normalizer()
    student = policy.StudentPolicy(cfg, params, norm, {"network": cfg.to_dict()})
    path = export.export_onnx(student, tmp_path / "student.onnx", image_dtype)
    diff = export.parity(student, path, batch=6, image_dtype=image_dtype)
    assert diff["action"] <= 1e-4 and diff["ball"] <= 1e-4, diff
    # The graph takes any batch size, batch 1 included, and agrees there too.
    session = export.make_session(path)
    inputs = export.random_inputs(cfg, 1, seed=3)
    out = session.run(
        None, {"image": inputs["image"].astype(image_dtype), "state": inputs["state"]}
    )
    assert [o.shape for o in out] == [(1, 18), (1, 7), (1, 1)]
    diff = export.parity(student, path, batch=1, image_dtype=image_dtype)
    assert diff["action"] <= 1e-4 and diff["ball"] <= 1e-4, diff


def test_the_deployable_student_reads_only_what_a_robot_measures():
    """state_input="measured": the trees' true positions and the true base velocity (the
    privileged truth in obs["state"]) change nothing, in JAX and in ONNX, while the
    report's student reads them; everything else still counts."""
    from pentapede.observations import UNMEASURED, state_slices

    measured = dataclasses.replace(SMALL, state_input="measured")
    rng = np.random.default_rng(4)
    images = rng.integers(0, 256, (3, *SMALL.image_shape), dtype=np.uint8)
    state = rng.standard_normal((3, SMALL.state_size)).astype(np.float32)
    blocks = state_slices()
    truth = np.zeros(SMALL.state_size, bool)
    for name in UNMEASURED:
        truth[blocks[name]] = True
    assert truth.sum() == 33  # 10 trees x 3, the base's linear velocity
    other = state.copy()
    other[:, truth] = rng.standard_normal((3, truth.sum())) * 5
    moved = state.copy()
    moved[:, blocks["joint_pos"]] += 0.5
    norm = random_normalizer()
    for cfg, reads_truth in ((SMALL, True), (measured, False)):
        apply = jax.jit(networks.make_apply_fn(cfg))
        params = perturbed_params(cfg)
        a, b = (np.asarray(apply(params, norm, images, x)[0]) for x in (state, other))
        assert (np.abs(a - b).max() > 1e-4) == reads_truth, cfg.state_input
        assert np.abs(a - np.asarray(apply(params, norm, images, moved)[0])).max() > 1e-4
    with pytest.raises(ValueError, match="state_input must be one of"):
        networks.NetworkConfig(state_input="robot")


def test_the_deployable_recipe_is_student_v2_on_the_measured_state():
    from student import recipes

    v2, deployable = recipes.recipe("student-v2"), recipes.recipe("student-v2-deployable")
    assert deployable == dataclasses.replace(v2, network={"state_input": "measured"})
    assert networks.NetworkConfig(**deployable.network).state_mask.sum() == 60
