"""Device DAgger's pieces without an env: the ring buffer, the frame stack in jnp, the
projection of the student video's markers. (The round on the real env: test_student.py.)"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from student import networks, policy, training, video
from student.dagger import device, ring_buffer

NET = networks.NetworkConfig(
    image_height=8, image_width=8, conv_channels=(4,), latent_size=4, policy_hidden=(4,)
)


def _rows(start: int, n: int) -> dict:
    """n rows whose every value is its row number (start, start + 1, ...)."""
    v = np.arange(start, start + n, dtype=np.float32)
    return {
        "images": jnp.asarray(
            np.broadcast_to(v[:, None, None, None] % 256, (n, 8, 8, 3)), jnp.uint8
        ),
        "ball_mask": jnp.asarray(np.broadcast_to(v[:, None, None] % 256, (n, 8, 1)), jnp.uint8),
        "state": jnp.asarray(np.repeat(v[:, None], 93, 1)),
        "ball": jnp.asarray(np.repeat(v[:, None], 7, 1)),
        "action": jnp.asarray(np.repeat(v[:, None], 18, 1)),
    }


def test_ring_buffer_wraps_and_masks():
    buffer = ring_buffer.make_buffer(5, NET)
    buffer = buffer.add(_rows(0, 3))
    assert (int(buffer.write), int(buffer.count)) == (3, 3)
    # rows 10..13 with 11 left out: 10, 12, 13 go to slots 3, 4, 0 (the oldest, row 0)
    buffer = buffer.add(_rows(10, 4), jnp.array([True, False, True, True]))
    assert (int(buffer.write), int(buffer.count)) == (1, 5)
    np.testing.assert_array_equal(np.asarray(buffer.state[:, 0]), [13, 1, 2, 10, 12])
    np.testing.assert_array_equal(np.asarray(buffer.images[:, 0, 0, 0]), [13, 1, 2, 10, 12])
    np.testing.assert_array_equal(np.asarray(buffer.ball_mask[:, 0, 0]), [13, 1, 2, 10, 12])
    buffer = buffer.add(_rows(20, 2), False)  # a step that records nothing
    assert (int(buffer.write), int(buffer.count)) == (1, 5)
    # minibatches come from the filled rows only
    partial = ring_buffer.make_buffer(50, NET).add(_rows(7, 4))
    drawn = np.asarray(partial.sample(jax.random.PRNGKey(0), 256)["action"][:, 0])
    assert set(drawn) == {7.0, 8.0, 9.0, 10.0}


def test_push_frames_is_the_frame_stacker():
    """k = 3 frames 2 steps apart, envs restarting episodes at different steps."""
    k, stride, envs = 3, 2, 3
    host = policy.FrameStacker(envs, k, stride)
    history = jnp.zeros(((k - 1) * stride + 1, envs, 2, 2, 3), jnp.uint8)
    rng = np.random.default_rng(0)
    for t in range(9):
        frames = rng.integers(0, 256, (envs, 2, 2, 3), dtype=np.uint8)
        new = np.array([t == 0, t in (0, 4), t in (0, 5, 6)])
        expected = host.push(frames, new)
        history, images = device.push_frames(history, frames, jnp.asarray(new), k, stride)
        np.testing.assert_array_equal(np.asarray(images), expected)


def test_projection_by_hand():
    """Camera looks along -z: straight ahead is the image centre; the ray through the
    top-right corner (tan(fovy/2) * W/H, tan(fovy/2), -1) is (W, 0); behind is None."""
    h, w, fovy = 48, 64, 90.0  # tan(45 deg) = 1
    np.testing.assert_allclose(video.project([0, 0, -3], h, w, fovy), (32, 24))
    np.testing.assert_allclose(video.project([4 / 3, 1, -1], h, w, fovy), (64, 0), atol=1e-9)
    np.testing.assert_allclose(video.project([-0.5, -0.5, -1], h, w, fovy), (20, 36))
    assert video.project([0, 0, 1], h, w, fovy) is None


def test_train_loops_agree():
    """The scanned and the dispatched gradient steps: the same keys, the same params."""
    cfg = training.TrainConfig(batch_size=4, augment=False)
    buffer = ring_buffer.make_buffer(6, NET).add(_rows(0, 6))
    norm = {k: jnp.asarray(v) for k, v in networks.identity_normalizer().items()}
    out = []
    for loop in ("scan", "dispatch"):
        params = networks.init_params(NET, jax.random.PRNGKey(0))
        opt_state = training.make_optimizer(cfg).init(params)
        train = device.make_train_fn(NET, cfg, 3, loop)
        out.append(train(params, opt_state, norm, buffer, jax.random.PRNGKey(1)))
    (p_scan, _, m_scan), (p_loop, _, m_loop) = out
    assert m_scan["loss/total"].shape == (3,)
    np.testing.assert_allclose(m_scan["loss/total"], m_loop["loss/total"], rtol=1e-5)
    for a, b in zip(jax.tree.leaves(p_scan), jax.tree.leaves(p_loop), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    # and both train: the three steps moved the params (two loops that did nothing agree too)
    start = networks.init_params(NET, jax.random.PRNGKey(0))
    moved = [float(np.abs(np.asarray(a) - np.asarray(b)).max()) for a, b in
             zip(jax.tree.leaves(p_scan), jax.tree.leaves(start), strict=True)]  # fmt: skip
    assert max(moved) > 1e-4, moved
