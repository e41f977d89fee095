"""The vision student: a small CNN over the hand-camera image plus an MLP over the state.

Inputs: ``images`` uint8 [B, H, W, 3k] (k stacked RGB frames, oldest first, channels
concatenated) and ``state`` float32 [B, 93] (``obs["state"]``: the privileged
observation without the 7 ball values). Outputs: the action [B, 18] (deterministic,
no tanh: the env clips to [-1, 1]) and the auxiliary ball head [B, 7] (an alpha
logit, then ball - camera and ball - base in the base frame, m), which is what the
image has to stand in for.

The architecture is fixed (conv stack -> dense latent; MLP over [latent, normalised
state]) so that ``student/export.py`` can write the same graph with ``onnx.helper``:
every conv uses explicit symmetric padding of ``kernel // 2`` and every hidden layer
the same activation.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from student.configs import BALL_SIZE, STATE_SIZE, NetworkConfig

ACTIVATIONS = {"elu": nn.elu, "relu": nn.relu}


def make_normalizer(state: np.ndarray, min_std: float = 1e-2) -> dict[str, np.ndarray]:
    """Mean and std per feature of ``state`` [N, 93]; std floored at ``min_std`` (constants)."""
    state = np.asarray(state, np.float64)
    mean = state.mean(axis=0)
    std = np.maximum(state.std(axis=0), min_std)
    return {"mean": mean.astype(np.float32), "std": std.astype(np.float32)}


def identity_normalizer(size: int = STATE_SIZE) -> dict[str, np.ndarray]:
    return {"mean": np.zeros(size, np.float32), "std": np.ones(size, np.float32)}


def image_to_float(images: jax.Array) -> jax.Array:
    """uint8 (or float in [0, 255]) [..., C] -> float32 in [-0.5, 0.5]."""
    return images.astype(jnp.float32) / 255.0 - 0.5


def normalize_state(normalizer: dict, state: jax.Array, clip: float) -> jax.Array:
    return jnp.clip((state - normalizer["mean"]) / normalizer["std"], -clip, clip)


class Encoder(nn.Module):
    """Conv stack (stride 2 each) -> flatten -> dense latent. [B, H, W, C] -> [B, latent]."""

    config: NetworkConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg = self.config
        act = ACTIVATIONS[cfg.activation]
        pad = cfg.conv_kernel // 2
        for i, channels in enumerate(cfg.conv_channels):
            x = nn.Conv(
                channels,
                (cfg.conv_kernel, cfg.conv_kernel),
                strides=(2, 2),
                padding=((pad, pad), (pad, pad)),
                name=f"conv_{i}",
            )(x)
            x = act(x)
        x = x.reshape(x.shape[0], -1)  # NHWC order (h, w, c): export.py flattens the same way
        return act(nn.Dense(cfg.latent_size, name="latent")(x))


class StudentNetwork(nn.Module):
    """(float image in [-0.5, 0.5] [B, H, W, 3k], normalised state [B, 93]) -> (action, ball)."""

    config: NetworkConfig

    def setup(self):
        cfg = self.config
        self.encoder = Encoder(cfg, name="encoder")
        self.policy_layers = [
            nn.Dense(w, name=f"policy_{i}") for i, w in enumerate(cfg.policy_hidden)
        ]
        self.policy_out = nn.Dense(
            cfg.action_size,
            kernel_init=nn.initializers.variance_scaling(0.01, "fan_in", "normal"),
            name="policy_out",
        )
        self.aux_layers = [nn.Dense(cfg.aux_hidden, name="aux_0")] if cfg.aux_hidden > 0 else []
        self.aux_out = nn.Dense(BALL_SIZE, name="aux_out")

    def __call__(self, image: jax.Array, state: jax.Array) -> tuple[jax.Array, jax.Array]:
        latent = self.encoder(image)
        if self.config.state_input != "privileged":  # what it does not read is 0 (export too)
            state = state * jnp.asarray(self.config.state_mask)
        return self.policy(latent, state), self.aux(latent, state)

    def policy(self, latent: jax.Array, state: jax.Array) -> jax.Array:
        act = ACTIVATIONS[self.config.activation]
        x = jnp.concatenate([latent, state], axis=-1)
        for layer in self.policy_layers:
            x = act(layer(x))
        return self.policy_out(x)

    def aux(self, latent: jax.Array, state: jax.Array) -> jax.Array:
        """Raw aux outputs [B, 7]: alpha logit, then the 6 displacements (m).

        The ball comes from the image alone, but the displacements are in the base frame,
        and where the camera points relative to the base is the arm's joint angles: the
        head reads them from the state, as the policy MLP does.
        """
        act = ACTIVATIONS[self.config.activation]
        x = jnp.concatenate([latent, state], axis=-1)
        for layer in self.aux_layers:
            x = act(layer(x))
        return self.aux_out(x)


def init_params(config: NetworkConfig, key: jax.Array) -> Any:
    net = StudentNetwork(config)
    image = jnp.zeros((1, *config.image_shape), jnp.float32)
    state = jnp.zeros((1, config.state_size), jnp.float32)
    return net.init(key, image, state)


def ball_from_aux(aux: jax.Array) -> jax.Array:
    """Raw aux [..., 7] -> the 7 ball values: alpha probability (sigmoid), then displacements."""
    return jnp.concatenate([jax.nn.sigmoid(aux[..., :1]), aux[..., 1:]], axis=-1)


def make_apply_fn(config: NetworkConfig):
    """``apply(params, normalizer, images, state) -> (action [B, 18], ball [B, 7])``.

    ``images`` uint8 (or float in [0, 255]) [B, H, W, 3k]; ``state`` raw obs["state"].
    This is the deployed function: ``export.py`` writes it to ONNX, op for op.
    """
    net = StudentNetwork(config)

    def apply(params, normalizer, images, state):
        x = image_to_float(images)
        s = normalize_state(normalizer, state.astype(jnp.float32), config.state_clip)
        action, aux = net.apply(params, x, s)
        return action, ball_from_aux(aux)

    return apply


def param_count(params: Any) -> int:
    return int(sum(np.prod(np.shape(x)) for x in jax.tree.leaves(params)))


def describe(config: NetworkConfig, params: Any) -> str:
    """A few lines naming the layers, their output shapes and the parameter count."""
    h, w, c = config.image_shape
    lines = [f"input image {h}x{w}x{c} uint8, state {config.state_size}"]
    for ch in config.conv_channels:
        h, w = (h + 1) // 2, (w + 1) // 2
        lines.append(
            f"conv {config.conv_kernel}x{config.conv_kernel}/2 {config.activation} -> {h}x{w}x{ch}"
        )
    lines.append(
        f"flatten {h * w * config.conv_channels[-1]} -> dense {config.latent_size} (latent)"
    )
    hidden = " -> ".join(str(x) for x in config.policy_hidden)
    lines.append(
        f"policy MLP [latent {config.latent_size} + state {config.state_size}] -> {hidden} "
        f"-> {config.action_size}"
    )
    aux = f"{config.aux_hidden} -> " if config.aux_hidden else ""
    lines.append(
        f"aux head [latent + state] -> {aux}{BALL_SIZE} (alpha logit, ball-camera, ball-base)"
    )
    lines.append(f"parameters: {param_count(params):,}")
    return "\n".join(lines)
