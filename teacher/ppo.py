"""The PPO training iteration: rollout, GAE, epochs x minibatches, as one jitted,
buffer-donating, data-parallel function.

Data parallelism: `shard_map` over a 1-D mesh of devices (axis "d"), those of every
process in a multi-process run (teacher/distributed.py). The env state is split along
its batch axis (each device steps num_envs / D envs, D over all processes); params,
optimiser state, normalisers, the adaptive lr and the key are replicated. Gradients,
KL, normaliser moments and metrics are averaged across devices with `lax.pmean`/`psum`,
so every device applies the same update. With one device this is plain PPO.
"""

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from teacher import acting, roa
from teacher.config import Config, ConfigError
from teacher.gae import compute_gae
from teacher.losses import LossSettings, ppo_loss
from teacher.networks import Actor, Critic
from teacher.normalizer import RunningStats, init_stats, normalize, update_stats
from teacher.schedules import adapt_learning_rate

AXIS = "d"


@struct.dataclass
class TrainingState:
    """Everything the update changes. Replicated across devices.

    params: {"actor": ..., "critic": ...}; opt_state: optax state of the chain;
    obs_stats: {"actor": RunningStats [n], "critic": RunningStats [m]};
    value_stats: RunningStats [H] of the value targets; lr: [] adaptive learning rate;
    key: PRNGKey (uint32 [2]) of rollouts and minibatch shuffles.
    """

    params: Any
    opt_state: Any
    obs_stats: dict[str, RunningStats]
    value_stats: RunningStats
    lr: jax.Array
    key: jax.Array


class EnvSpec(NamedTuple):
    """What the trainer needs to know of an env (static)."""

    obs_size: int
    critic_obs_size: int
    action_size: int
    active_mask: np.ndarray  # [A] float32
    leg_mask: np.ndarray  # [A] float32, active leg dims
    arm_mask: np.ndarray  # [A] float32, active arm dims
    obs_parts: tuple[int, ...] = ()  # widths of the "+"-joined parts of train.obs_key


def env_spec(env: Any, cfg: Config) -> EnvSpec:
    """Read sizes and action groups from a pentapede env."""
    sizes = env.observation_sizes
    for name in ("obs_key", "critic_obs_key"):
        key = getattr(cfg.train, name)
        if not set(key.split("+")) <= set(sizes):
            raise ConfigError(
                f"train.{name}={key}: must be an observation of this env, one of "
                f"{', '.join(sorted(sizes))} (or several joined by +)"
            )
    parts = tuple(int(sizes[k]) for k in cfg.train.obs_key.split("+"))
    a = int(env.action_size)
    active = np.asarray(env.action_mask, np.float32).reshape(a)
    leg = np.zeros(a, np.float32)
    leg[np.asarray(env.action_groups["leg"])] = 1.0
    arm = np.zeros(a, np.float32)
    arm[np.asarray(env.action_groups["arm"])] = 1.0
    return EnvSpec(
        obs_size=sum(parts),
        critic_obs_size=sum(int(sizes[k]) for k in cfg.train.critic_obs_key.split("+")),
        action_size=a,
        active_mask=active,
        leg_mask=leg * active,
        arm_mask=arm * active,
        obs_parts=parts,
    )


def num_value_heads(cfg: Config) -> int:
    return 2 if cfg.ppo.advantage_mixing else 1


def make_networks(cfg: Config, spec: EnvSpec, latent: str = "oracle") -> tuple[Actor, Critic]:
    """The actor (ROA's, teacher/roa.py, acting on ``latent``, with roa.enabled) and critic."""
    n = cfg.network
    if cfg.roa.enabled:
        actor = roa.make_actor(cfg, spec.obs_parts, spec.action_size, latent)
    else:
        actor = Actor(n.actor_hidden, spec.action_size, n.activation, n.init_log_std)
    critic = Critic(n.critic_hidden, num_value_heads(cfg), n.activation)
    return actor, critic


def make_optimizer(cfg: Config) -> optax.GradientTransformation:
    """Global-norm clip then Adam's scaling; the (adaptive) lr is applied outside."""
    return optax.chain(optax.clip_by_global_norm(cfg.ppo.max_grad_norm), optax.scale_by_adam())


def init_training_state(cfg: Config, spec: EnvSpec, key: jax.Array) -> TrainingState:
    """Fresh networks, optimiser, normalisers and lr from `key`."""
    actor, critic = make_networks(cfg, spec)
    key, k_actor, k_critic = jax.random.split(key, 3)
    params = {
        "actor": actor.init(k_actor, jnp.zeros((1, spec.obs_size))),
        "critic": critic.init(k_critic, jnp.zeros((1, spec.critic_obs_size))),
    }
    return TrainingState(
        params=params,
        opt_state=make_optimizer(cfg).init(params),
        obs_stats={
            "actor": init_stats(spec.obs_size),
            "critic": init_stats(spec.critic_obs_size),
        },
        value_stats=init_stats(num_value_heads(cfg)),
        lr=jnp.asarray(cfg.ppo.learning_rate, jnp.float32),
        key=key,
    )


def make_mesh(num_devices: int) -> Mesh:
    """The first `num_devices` of jax.devices(); with several processes, all of them."""
    devices = jax.devices()
    if num_devices > len(devices):
        raise ValueError(f"train.num_devices={num_devices} but only {len(devices)} are visible")
    if jax.process_count() > 1 and num_devices != len(devices):
        raise ValueError(
            f"train.num_devices={num_devices}: with {jax.process_count()} processes all "
            f"{len(devices)} devices take part (leave it at 0; restrict with CUDA_VISIBLE_DEVICES)"
        )
    return Mesh(np.asarray(devices[:num_devices]), (AXIS,))


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Put a host/device pytree on every device of `mesh` (the epoch's input layout)."""
    return jax.device_put(_strong(tree), NamedSharding(mesh, P()))


def _strong(tree: Any) -> Any:
    """Drop weak types so a state fed back into the epoch does not trigger a recompile."""
    return jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.asarray(x).dtype), tree)


def make_reset_fn(vec: Any, mesh: Mesh) -> Callable[[jax.Array], Any]:
    """jitted key -> env state [num_envs, ...], sharded over devices (each its own key);
    the first episodes' lengths are staggered (``VecEnv.reset``)."""

    def reset(key):
        key = jax.random.fold_in(key, jax.lax.axis_index(AXIS))
        return _strong(vec.reset(key, stagger=True))

    return jax.jit(
        jax.shard_map(reset, mesh=mesh, in_specs=P(), out_specs=P(AXIS), check_vma=False),
        out_shardings=env_sharding(mesh),
    )


def env_sharding(mesh: Mesh) -> NamedSharding:
    """The env state's layout, pinned on every output: left to itself XLA replicates the
    empty [B, 0] leaves, so a resumed state (placed with this) would compile anew."""
    return NamedSharding(mesh, P(AXIS))


def _global_mean(x: jax.Array) -> jax.Array:
    return jax.lax.pmean(jnp.mean(x), AXIS)


def _explained_variance(values: jax.Array, targets: jax.Array) -> jax.Array:
    """1 - Var[targets - values] / Var[targets] over all devices; [T, B, H] -> [H]."""
    axes = (0, 1)

    def gvar(x):
        m = jax.lax.pmean(jnp.mean(x, axes), AXIS)
        return jax.lax.pmean(jnp.mean(jnp.square(x - m), axes), AXIS)

    return 1.0 - gvar(targets - values) / (gvar(targets) + 1e-8)


def _floor_log_std(params: Any, floor: float) -> Any:
    """``params`` with the actor's log std raised to at least ``floor``."""
    actor = params["actor"]["params"]
    actor = {**actor, "log_std": jnp.maximum(actor["log_std"], floor)}
    return {**params, "actor": {**params["actor"], "params": actor}}


def _rollout_metrics(data: dict[str, Any]) -> dict[str, jax.Array]:
    """Per-step means of the env metrics; episode/* averaged over done steps."""
    done = data["done"]
    n_done = jax.lax.psum(jnp.sum(done), AXIS)
    out = {
        "train/episodes": n_done,
        "train/reward": _global_mean(data["reward"]),
        "train/reward_leg": _global_mean(data["reward_leg"]),
        "train/reward_arm": _global_mean(data["reward_arm"]),
        "train/truncations": jax.lax.psum(jnp.sum(data["truncation"]), AXIS),
    }
    for name, value in data["metrics"].items():
        if name.startswith("episode/"):
            total = jax.lax.psum(jnp.sum(value * done), AXIS)
            out[f"train/{name}"] = total / jnp.maximum(n_done, 1.0)
        elif name.startswith("reward/"):
            out[name] = _global_mean(value)
        elif name == "reward_clipped":  # 0/1 per step: its mean is the share
            out["reward/clip_share"] = _global_mean(value)
        else:
            out[f"train/{name}"] = _global_mean(value)
    return out


def make_epoch_fn(
    cfg: Config, spec: EnvSpec, vec: Any, num_dev: int
) -> Callable[[TrainingState, Any, jax.Array, jax.Array], tuple[TrainingState, Any, dict]]:
    """The iteration of one device, (training_state, env_state [B / D, ...], beta,
    penalty_weight) -> same + metrics, unjitted: it must run inside a shard_map over axis
    AXIS of `num_dev` devices. Pure, so runs can be vmapped over it (teacher/population.py).
    beta: the advantage-mixing weight; penalty_weight: the env's penalty scale in [0, 1]
    (the ramp of train.penalty_ramp_steps), set on every env before the rollout."""
    p, t = cfg.ppo, cfg.train
    actor, critic = make_networks(cfg, spec)
    optimizer = make_optimizer(cfg)
    active = jnp.asarray(spec.active_mask)
    settings = LossSettings(
        clip_eps=p.clip_eps,
        clip_value=p.clip_value,
        value_loss_coef=p.value_loss_coef,
        entropy_coef=p.entropy_coef,
        bounds_loss_coef=p.bounds_loss_coef,
        normalize_advantage=p.normalize_advantage,
        advantage_mixing=p.advantage_mixing,
        active_mask=tuple(float(x) for x in spec.active_mask),
        leg_mask=tuple(float(x) for x in spec.leg_mask),
        arm_mask=tuple(float(x) for x in spec.arm_mask),
    )
    local_batch = (t.num_envs // num_dev) * t.horizon
    local_mb = p.minibatch_size // num_dev
    num_mb = local_batch // local_mb
    roa_loss = None  # mu's and phi's losses (teacher/roa.py), beside PPO's
    if cfg.roa.enabled:
        roa_loss = roa.make_loss(cfg, actor, p.num_epochs * num_mb / (t.num_envs * t.horizon))

    def norm_obs(stats, x):
        return acting.normalise_obs(stats, x, p.normalize_obs, p.obs_clip)

    def values_of(params, stats, value_stats, critic_obs):
        v = critic.apply(params["critic"], norm_obs(stats, critic_obs))
        return v * jnp.sqrt(value_stats.var + 1e-8) + value_stats.mean if p.normalize_value else v

    def epoch(ts: TrainingState, env_state, beta, penalty_weight):
        weight = jnp.broadcast_to(penalty_weight, env_state.info["penalty_weight"].shape)
        env_state = env_state.replace(info={**env_state.info, "penalty_weight": weight})
        key, key_rollout, key_sgd = jax.random.split(ts.key, 3)
        dev = jax.lax.axis_index(AXIS)
        key_rollout = jax.random.fold_in(key_rollout, dev)
        key_sgd = jax.random.fold_in(key_sgd, dev)

        actor_apply, adapted = actor.apply, None
        if cfg.roa.enabled:  # every roa.adapted_rollout_every-th iteration acts on z_hat
            adapted = roa.adapted_rollout(cfg, ts.opt_state, p.num_epochs * num_mb)
            # z_hat from phi as it acted in the rollout: the minibatches' phi moves (its own
            # loss), and PPO's ratios must not see that drift
            phi = ts.params["actor"]["params"]["adaptation"]

            def actor_apply(params, obs):
                params = {**params, "params": {**params["params"], "adaptation": phi}}
                return actor.apply(params, obs, adapted, method=roa.AdaptiveActor.act_on)

        env_state, data = acting.rollout(
            vec.step,
            actor_apply,
            ts.params["actor"],
            ts.obs_stats["actor"],
            env_state,
            key_rollout,
            t.horizon,
            t.obs_key,
            t.critic_obs_key,
            active,
            p.normalize_obs,
            p.obs_clip,
        )
        env_state = _strong(env_state)
        metrics = _rollout_metrics(data)
        if adapted is not None:
            metrics["train/adapted_rollout"] = adapted.astype(jnp.float32)

        obs_stats = ts.obs_stats
        if p.normalize_obs:
            obs_stats = {
                "actor": update_stats(obs_stats["actor"], data["obs"], AXIS),
                "critic": update_stats(obs_stats["critic"], data["critic_obs"], AXIS),
            }

        # GAE in reward units. Observations are normalised with the statistics the rollout
        # acted with (ts.obs_stats), so the update's first ratios are exactly 1; the
        # updated statistics take over from the next iteration.
        values = values_of(ts.params, ts.obs_stats["critic"], ts.value_stats, data["critic_obs"])
        next_values = values_of(
            ts.params, ts.obs_stats["critic"], ts.value_stats, data["final_critic_obs"]
        )
        if p.advantage_mixing:
            rewards = jnp.stack([data["reward_leg"], data["reward_arm"]], axis=-1)
        else:
            rewards = data["reward"][..., None]
        terminations = data["done"] * (1.0 - data["truncation"])
        advantages, targets = compute_gae(
            rewards, values, next_values, terminations, data["done"], p.gamma, p.gae_lambda
        )
        ev = _explained_variance(values, targets)

        value_stats = ts.value_stats
        if p.normalize_value:
            value_stats = update_stats(value_stats, targets, AXIS)
            targets = normalize(value_stats, targets, jnp.inf)
            values = normalize(value_stats, values, jnp.inf)

        batch = {
            "obs": norm_obs(ts.obs_stats["actor"], data["obs"]),
            "critic_obs": norm_obs(ts.obs_stats["critic"], data["critic_obs"]),
            "action": data["action"],
            "logp": data["logp"],
            "mean": data["mean"],
            "advantages": advantages,
            "targets": targets,
            "values": values,
        }
        batch = jax.tree.map(lambda x: x.reshape((local_batch,) + x.shape[2:]), batch)
        old_log_std = ts.params["actor"]["params"]["log_std"]

        def minibatch_step(carry, mb):
            params, opt_state, lr = carry
            grad_fn = jax.value_and_grad(ppo_loss, has_aux=True)
            (_, m), grads = grad_fn(
                params, mb, old_log_std, beta, actor_apply, critic.apply, settings
            )
            if roa_loss is not None:
                grad_roa = jax.value_and_grad(roa_loss, has_aux=True)
                (_, m_roa), g_roa = grad_roa(params, mb["obs"], opt_state)
                grads, m = jax.tree.map(jnp.add, grads, g_roa), {**m, **m_roa}
            grads = jax.lax.pmean(grads, AXIS)
            m = jax.lax.pmean(m, AXIS)
            if p.lr_schedule == "adaptive":
                lr = adapt_learning_rate(
                    lr, m["loss/kl"], p.desired_kl, p.lr_factor, p.lr_min, p.lr_max
                )
            updates, opt_state = optimizer.update(grads, opt_state, params)
            m["loss/grad_norm"] = optax.tree.norm(grads)
            steps = jax.tree.map(lambda u: -lr * u, updates)
            if cfg.roa.enabled and cfg.roa.adaptation_learning_rate > 0:  # phi's own rate
                steps = roa.with_adaptation_step(steps, updates, cfg.roa.adaptation_learning_rate)
            params = optax.apply_updates(params, steps)
            if p.min_log_std is not None:
                params = _floor_log_std(params, p.min_log_std)
            return (params, opt_state, lr), m

        def sgd_epoch(carry, epoch_key):
            perm = jax.random.permutation(epoch_key, local_batch)
            shuffled = jax.tree.map(
                lambda x: x[perm].reshape((num_mb, local_mb) + x.shape[1:]), batch
            )
            return jax.lax.scan(minibatch_step, carry, shuffled)

        (params, opt_state, lr), loss_metrics = jax.lax.scan(
            sgd_epoch,
            (ts.params, ts.opt_state, ts.lr),
            jax.random.split(key_sgd, p.num_epochs),
        )
        metrics.update(jax.tree.map(jnp.mean, loss_metrics))
        for h, name in enumerate(["leg", "arm"] if p.advantage_mixing else ["all"]):
            suffix = "" if name == "all" else f"_{name}"
            metrics[f"loss/explained_variance{suffix}"] = ev[h]
        metrics["train/learning_rate"] = lr
        metrics["train/beta"] = beta
        metrics["train/log_std"] = jnp.sum(params["actor"]["params"]["log_std"] * active) / jnp.sum(
            active
        )
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(params)]))
        metrics["train/params_finite"] = finite.astype(jnp.float32)
        new_ts = TrainingState(
            params=params,
            opt_state=opt_state,
            obs_stats=obs_stats,
            value_stats=value_stats,
            lr=lr,
            key=key,
        )
        return new_ts, env_state, metrics

    return epoch


def make_training_epoch(
    cfg: Config, spec: EnvSpec, vec: Any, mesh: Mesh
) -> Callable[[TrainingState, Any, jax.Array, jax.Array], tuple[TrainingState, Any, dict]]:
    """Build the jitted iteration (training_state, env_state, beta, penalty_weight) -> same
    + metrics.

    Both states are donated. `beta` is the advantage-mixing weight of this iteration,
    `penalty_weight` the penalties' (make_epoch_fn).
    """
    epoch = make_epoch_fn(cfg, spec, vec, mesh.devices.size)
    sharded = jax.shard_map(
        epoch,
        mesh=mesh,
        in_specs=(P(), P(AXIS), P(), P()),
        out_specs=(P(), P(AXIS), P()),
        check_vma=False,  # env outputs mix device-varying and constant leaves
    )
    replicated = NamedSharding(mesh, P())
    return jax.jit(
        sharded, donate_argnums=(0, 1), out_shardings=(replicated, env_sharding(mesh), replicated)
    )
