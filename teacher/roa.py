"""Regularized Online Adaptation (ROA; Fu, Cheng and Pathak 2022, "Deep Whole-Body Control").

The actor reads one packed observation, ``train.obs_key = STATE+extrinsics+proprio_history``
([B, S + E + H * P], normalised as a whole), and acts on ``[STATE, z]``:

  encoder mu      z     = mu(extrinsics)          the privileged dynamics draws -> [Z]
  adaptation phi  z_hat = phi(proprio history)    what a robot can run -> [Z]

In training the policy acts on z (``latent="oracle"``); on a robot on z_hat
(``latent="adapted"``), and then its action does not depend on the extrinsics at all. One
stage, as in the paper: PPO's loss (through z into mu), plus

  lambda |z - sg(z_hat)|^2     on mu: pulls z towards what phi can tell from the history
  |sg(z) - z_hat|^2            on phi: phi regresses z; RL's loss never reaches phi

lambda is 0 for the first ``roa.regularizer_start`` of the budget (a share of
train.total_steps), then ramps linearly over the next ``roa.regularizer_ramp`` to
``roa.regularizer_weight`` (DWBC's schedule ``[0, 0.1, 3000, 7000]``; the defaults: 0 to
30 % of the budget, 0.1 from 70 %). Every ``roa.adapted_rollout_every``-th iteration
(DWBC's ``dagger_update_freq = 20``) rolls out on z_hat instead (``AdaptiveActor.act_on``):
the policy acts on [state, sg(z_hat)], PPO updates it on those same inputs (z_hat from phi
as it acted in the rollout, so the ratios see only the policy's change), and phi regresses
z on the states that the adapted policy visits, which a z-conditioned policy alone never
shows it. phi steps at its own rate (``roa.adaptation_learning_rate``). The schedule and
the iteration are read from the optimizer's update count, which a checkpoint carries, so a
resumed run goes on where it stopped.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from teacher.networks import _ACTIVATIONS, MLP

LATENTS = ("oracle", "adapted")


class AdaptationModule(nn.Module):
    """phi: a proprioception history [..., steps * P] (newest first) -> z_hat [..., Z]: a
    per-step dense embedding, 1-D convolutions over time (stride 2, as RMA's), a dense head."""

    steps: int
    latent_size: int
    channels: Sequence[int]
    kernel: int
    activation: str = "elu"

    @nn.compact
    def __call__(self, history: jax.Array) -> jax.Array:
        act = _ACTIVATIONS[self.activation]
        x = history.reshape(history.shape[:-1] + (self.steps, -1))  # [..., T, P]
        x = act(nn.Dense(self.channels[0], name="embed")(x))
        for i, width in enumerate(self.channels):
            conv = nn.Conv(width, (self.kernel,), strides=(2,), padding="VALID", name=f"conv_{i}")
            x = act(conv(x))
        x = x.reshape(x.shape[:-2] + (-1,))
        return nn.Dense(self.latent_size, name="head")(x)


class AdaptiveActor(nn.Module):
    """Gaussian policy on [state, z] of a packed [state, extrinsics, history] observation:
    mean [..., A] and a free log_std [A] (the plain Actor's layout)."""

    hidden: Sequence[int]
    action_size: int
    parts: tuple[int, int, int]  # widths of state, extrinsics, history in the packed obs
    latent_size: int
    encoder_hidden: Sequence[int]
    history_steps: int
    channels: Sequence[int]
    kernel: int
    activation: str = "elu"
    init_log_std: float = 0.0
    latent: str = "oracle"

    def setup(self):
        self.encoder = MLP(self.encoder_hidden, self.latent_size, self.activation)
        self.adaptation = AdaptationModule(
            self.history_steps, self.latent_size, self.channels, self.kernel, self.activation
        )
        self.policy = MLP(self.hidden, self.action_size, self.activation, out_scale=0.01)
        self.log_std = self.param(
            "log_std", nn.initializers.constant(self.init_log_std), (self.action_size,)
        )

    def split(self, obs: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        s, e, _ = self.parts
        return obs[..., :s], obs[..., s : s + e], obs[..., s + e :]

    def latents(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(z, z_hat) [..., Z] of a packed observation."""
        _, extrinsics, history = self.split(obs)
        return self.encoder(extrinsics), self.adaptation(history)

    def act_on(self, obs: jax.Array, adapted: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Training's actor: mean and log_std on [state, z], or on [state, sg(z_hat)] where
        ``adapted`` (a traced bool: this iteration rolls out on z_hat). The stop-gradient keeps
        RL's loss off phi; mu gets none of it on such an iteration."""
        state, extrinsics, history = self.split(obs)
        z = self.encoder(extrinsics)
        z_hat = jax.lax.stop_gradient(self.adaptation(history))
        return self._act(state, jnp.where(adapted, z_hat, z))

    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        state, extrinsics, history = self.split(obs)
        if self.is_initializing():
            self.latents(obs)  # create mu's and phi's parameters whichever latent acts
        z = self.encoder(extrinsics) if self.latent == "oracle" else self.adaptation(history)
        return self._act(state, z)

    def _act(self, state: jax.Array, latent: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The Gaussian's mean and log_std on [state, latent]."""
        return self.policy(jnp.concatenate([state, latent], axis=-1)), self.log_std


def make_actor(cfg, parts: tuple[int, int, int], action_size: int, latent: str = "oracle"):
    """The ROA actor of a config (``cfg.roa.enabled``) for an env's observation parts."""
    if latent not in LATENTS:
        raise ValueError(f"latent must be one of {LATENTS}, got {latent!r}")
    n, r = cfg.network, cfg.roa
    return AdaptiveActor(
        hidden=n.actor_hidden,
        action_size=action_size,
        parts=tuple(int(p) for p in parts),
        latent_size=r.latent_size,
        encoder_hidden=r.encoder_hidden,
        history_steps=int(cfg.env["proprio_history_length"]),
        channels=r.adaptation_channels,
        kernel=r.adaptation_kernel,
        activation=n.activation,
        init_log_std=n.init_log_std,
        latent=latent,
    )


def regularizer_weight(cfg, opt_state, start_updates: float, ramp_updates: float) -> jax.Array:
    """lambda after the optimizer's update count: 0 until ``start_updates``, then a linear ramp
    over ``ramp_updates`` to roa.regularizer_weight (at once if 0)."""
    past = optax.tree_utils.tree_get(opt_state, "count") - start_updates
    if ramp_updates > 0:
        share = jnp.clip(past / ramp_updates, 0.0, 1.0)
    else:
        share = (past >= 0).astype(jnp.float32)
    return cfg.roa.regularizer_weight * share


def adapted_rollout(cfg, opt_state, updates_per_iteration: int) -> jax.Array:
    """Whether this iteration rolls out on z_hat (bool []): every roa.adapted_rollout_every-th,
    the iteration counted from the optimizer's updates (the first is iteration k - 1)."""
    every = cfg.roa.adapted_rollout_every
    if every == 0:
        return jnp.zeros((), bool)
    iteration = optax.tree_utils.tree_get(opt_state, "count") // updates_per_iteration
    return (iteration + 1) % every == 0


def with_adaptation_step(steps: dict, updates: dict, learning_rate: float) -> dict:
    """The trainer's parameter ``steps`` with phi's taken at its own ``learning_rate`` (times
    the optimizer's ``updates``), the rest as they were."""
    actor = steps["actor"]["params"]
    phi = jax.tree.map(lambda u: -learning_rate * u, updates["actor"]["params"]["adaptation"])
    return {**steps, "actor": {**steps["actor"], "params": {**actor, "adaptation": phi}}}


def make_loss(cfg, actor: AdaptiveActor, updates_per_env_step: float) -> Callable:
    """(params, obs [N, n] normalised, opt_state) -> (loss, metrics): mu's regularizer and
    phi's regression, with their stop-gradients. ``params`` is the trainer's {"actor",
    "critic"}; the critic gets zero gradients. ``updates_per_env_step``: optimizer updates
    per env step of training (epochs x minibatches / batch), to schedule lambda in env steps."""
    budget = cfg.train.total_steps * updates_per_env_step  # optimizer updates
    start, ramp = cfg.roa.regularizer_start * budget, cfg.roa.regularizer_ramp * budget

    def loss(params, obs, opt_state):
        lam = regularizer_weight(cfg, opt_state, start, ramp)
        z, z_hat = actor.apply(params["actor"], obs, method=AdaptiveActor.latents)
        regularizer = jnp.mean(jnp.sum(jnp.square(z - jax.lax.stop_gradient(z_hat)), -1))
        adaptation = jnp.mean(jnp.sum(jnp.square(jax.lax.stop_gradient(z) - z_hat), -1))
        total = lam * regularizer + cfg.roa.adaptation_weight * adaptation
        metrics = {
            "loss/roa": total,
            "loss/latent_error": jnp.mean(jnp.linalg.norm(z - z_hat, axis=-1)),
            "loss/latent_norm": jnp.mean(jnp.linalg.norm(z, axis=-1)),
            # how far z varies about its minibatch mean: latent_error below it = phi reads
            # the dynamics from the history, beyond z's average
            "loss/latent_spread": jnp.mean(jnp.linalg.norm(z - jnp.mean(z, axis=0), axis=-1)),
            "train/roa_lambda": lam,
        }
        return total, metrics

    return loss
