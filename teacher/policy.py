"""Load a trained teacher from its run directory alone: `load_policy(DIR)`, or with its env
checked: `load_with_env(DIR, overrides)`."""

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from teacher import acting, checkpoint, ppo
from teacher import config as config_lib
from teacher.normalizer import init_stats


@dataclasses.dataclass(frozen=True)
class TeacherPolicy:
    """A deterministic teacher: `policy_fn(obs_dict) -> action [B, 18]` (jitted).

    env_overrides rebuild the env it was trained on (the phase of its checkpoint) with
    `make_env()`; obs_key is the observation it reads. `apply_fn(params, obs_stats, obs)`
    is the same policy with its arrays as arguments (unjitted), for callers that jit it once
    for many policies of the same shapes.
    """

    policy_fn: Callable[[dict[str, jax.Array]], jax.Array]
    config: config_lib.Config
    env_overrides: dict[str, Any]
    obs_key: str
    meta: dict
    params: Any
    counters: dict
    obs_stats: Any = None
    apply_fn: Callable[[Any, Any, dict[str, jax.Array]], jax.Array] | None = None
    latent: str = "oracle"  # an ROA teacher's latent (teacher/roa.py): oracle or adapted

    @property
    def matmul_precision(self) -> str:
        """JAX's float32 matmul precision it was trained at (train.matmul_precision): the
        physics its episodes run in wherever it is evaluated."""
        return self.config.train.matmul_precision

    def make_env(self, **extra: Any) -> Any:
        """pentapede.make_env with this policy's overrides (plus `extra`)."""
        import pentapede

        return pentapede.make_env(**{**self.env_overrides, **extra})

    def check_env(self, env: Any) -> None:
        """Raise CheckpointMismatchError if `env` is not one this policy can drive."""
        try:
            spec = ppo.env_spec(env, self.config)
        except ValueError as e:
            raise checkpoint.CheckpointMismatchError(f"teacher does not fit the env: {e}") from None
        current = checkpoint.make_meta(self.config, env, spec)
        checkpoint.check_compatible(
            self.meta, current, f"of teacher (iteration {self.counters['iteration']})"
        )

    def __call__(self, obs: dict[str, jax.Array]) -> jax.Array:
        return self.policy_fn(obs)


def load_policy(
    directory: str | Path, env: Any | None = None, latent: str = "oracle"
) -> TeacherPolicy:
    """Rebuild the teacher of a run directory; with `env`, also check that it fits that env.

    ``latent`` (an ROA teacher's, teacher/roa.py): ``oracle`` acts on the encoder's z of the
    extrinsics, ``adapted`` on the adaptation module's estimate from the proprioception
    history (what a robot can run); a teacher without ROA takes ``oracle`` only."""
    from teacher.config import phase_env_overrides

    ckpt = checkpoint.load_checkpoint(directory)
    cfg, meta = ckpt.config, ckpt.meta
    if latent != "oracle" and not cfg.roa.enabled:
        raise ValueError(
            f"latent {latent!r}: {directory} was trained without ROA (roa.enabled=false); "
            "it acts on its observation alone (leave latent at oracle)"
        )
    spec = ppo.EnvSpec(
        obs_size=int(meta["obs_size"]),
        critic_obs_size=int(meta["critic_obs_size"]),
        action_size=int(meta["action_size"]),
        active_mask=np.asarray(meta["action_mask"], np.float32),
        leg_mask=np.zeros(int(meta["action_size"]), np.float32),
        arm_mask=np.zeros(int(meta["action_size"]), np.float32),
        obs_parts=tuple(meta.get("obs_parts", ())),
    )
    actor, _ = ppo.make_networks(cfg, spec, latent)
    template = {
        "params": {
            "actor": jax.eval_shape(
                lambda: actor.init(jax.random.PRNGKey(0), jnp.zeros((1, spec.obs_size)))
            )
        },
        "obs_stats": {"actor": init_stats(spec.obs_size)},
    }
    template = jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), template)
    saved = {
        "params": {"actor": ckpt.training_state["params"]["actor"]},
        "obs_stats": {"actor": ckpt.training_state["obs_stats"]["actor"]},
    }
    loaded = checkpoint.restore_into(template, saved, "policy", ckpt.directory)
    params, stats = loaded["params"]["actor"], loaded["obs_stats"]["actor"]
    mask = jnp.asarray(spec.active_mask)
    obs_key = cfg.train.obs_key

    def apply_fn(params: Any, stats: Any, obs: dict[str, jax.Array]) -> jax.Array:
        return acting.deterministic_action(
            actor.apply,
            params,
            stats,
            acting.observation(obs, obs_key),
            mask,
            cfg.ppo.normalize_obs,
            cfg.ppo.obs_clip,
        )

    @jax.jit
    def policy_fn(obs: dict[str, jax.Array]) -> jax.Array:
        return apply_fn(params, stats, obs)

    policy = TeacherPolicy(
        policy_fn=policy_fn,
        config=cfg,
        env_overrides=phase_env_overrides(cfg, ckpt.counters["phase"]),
        obs_key=obs_key,
        meta=meta,
        params=params,
        counters=ckpt.counters,
        obs_stats=stats,
        apply_fn=apply_fn,
        latent=latent,
    )
    if env is not None:
        policy.check_env(env)
    return policy


def load_with_env(
    directory: str | Path | None, overrides: dict[str, Any], base: dict[str, Any] | None = None
) -> tuple[TeacherPolicy | None, Any]:
    """(teacher, env): the teacher of a run directory (None for ``directory`` None) and
    pentapede.make_env of its own overrides, then ``base``, then ``overrides``, checked to fit
    it. ``overrides`` are validated before anything loads (a bad value: ValueError)."""
    import pentapede
    from pentapede.config import make_config

    make_config(**overrides)
    teacher = None if directory is None else load_policy(directory)
    own = {} if teacher is None else teacher.env_overrides
    env = pentapede.make_env(**{**own, **(base or {}), **overrides})
    if teacher is not None:
        teacher.check_env(env)
    return teacher, env
