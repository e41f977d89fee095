"""A batch of envs that resets each one as its episode ends.

Episodes are re-drawn from each env's own key (new ball, target and forest), so no
two episodes of an env share a layout. The reset is cheap: the robot always starts
from the same precomputed ``home`` data, so no physics runs for it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from pentapede.env import PentapedeEnv, State


class VecEnv:
    """``num_envs`` copies of ``env``; ``reset`` and ``step`` are pure and jittable."""

    def __init__(self, env: PentapedeEnv, num_envs: int):
        if num_envs < 1:
            raise ValueError(f"VecEnv: num_envs must be >= 1, got {num_envs}")
        self.env = env
        self.num_envs = num_envs
        self._reset = jax.vmap(env.reset)
        self._step = jax.vmap(env.step)

    def reset(self, key: jax.Array, stagger: bool = False) -> State:
        """Batched first states, [num_envs, ...].

        ``stagger``: each env's first episode starts at a uniformly drawn step of the
        time limit (so it is cut short), as legged_gym does; otherwise every env of a
        training batch truncates at the same step, every episode. Later episodes are
        whole. Evaluation leaves it off.
        """
        state = self._reset(jax.random.split(key, self.num_envs))
        if not stagger:
            return state
        limit = self.env.config.episode_steps
        key_step = jax.random.fold_in(key, self.num_envs)
        step = jax.random.randint(key_step, (self.num_envs,), 0, limit, dtype=jnp.int32)
        return state.replace(info={**state.info, "step": step})

    def step(self, state: State, action: jax.Array) -> State:
        """Step every env with ``action`` [B, 18]; envs whose episode ended start a new one.

        ``reward``, ``done``, ``metrics`` and ``info["final_obs"]`` are those of the step
        just taken; ``obs``, ``data`` and the rest of ``info`` are the new episode's
        where ``done``.
        """
        nxt = self._step(state, action)
        keys = jax.vmap(jax.random.split)(nxt.info["rng"])
        fresh = self._reset(keys[:, 0])
        nxt = nxt.replace(info={**nxt.info, "rng": keys[:, 1]})
        done = nxt.done.astype(bool)

        def pick(new, old):
            return jnp.where(done.reshape(done.shape + (1,) * (old.ndim - 1)), new, old)

        # penalty_weight and reward_scales are the trainer's, not the episode's: a new
        # episode keeps them.
        keep = {
            "final_obs", "truncation", "reward_leg", "reward_arm", "episode_return",
            "penalty_weight", "reward_scales",
        }  # fmt: skip
        info = {
            k: (v if k in keep else jax.tree.map(pick, fresh.info[k], v))
            for k, v in nxt.info.items()
        }
        # The finished episode's return stays readable in metrics; the new one starts at 0.
        info["episode_return"] = jnp.where(done, 0.0, nxt.info["episode_return"])
        return nxt.replace(
            data=jax.tree.map(pick, fresh.data, nxt.data),
            obs=jax.tree.map(pick, fresh.obs, nxt.obs),
            info=info,
        )


# What a later step reads of a state's mjx.Data: mjx.step recomputes every other field
# (kinematics, contacts, constraints, ...) from these before anything reads it, and the
# env applies no external forces (qfrc_applied, xfrc_applied stay zero).
INTEGRATION_FIELDS = (
    "time", "qpos", "qvel", "act", "ctrl", "qacc_warmstart", "mocap_pos", "mocap_quat"
)  # fmt: skip


def integration_state(state: State) -> State:
    """``state`` with ``data`` cut to :data:`INTEGRATION_FIELDS` (a dict), without the last
    step's metrics (no step reads them) and the reward scales (the run's config, not its
    state): what a resumed run needs to step on exactly (about 5% of the whole state)."""
    info = {k: v for k, v in state.info.items() if k != "reward_scales"}
    data = {f: getattr(state.data, f) for f in INTEGRATION_FIELDS}
    return state.replace(data=data, info=info, metrics={})


def from_integration_state(saved: State, like: State) -> State:
    """A full state from :func:`integration_state`'s ``saved``; its other data fields, its
    metrics and its reward scales come from ``like`` (any state of the same batch and run,
    e.g. a fresh reset); the data fields are stale until the next step recomputes them:
    step it before reading them (render, contacts)."""
    info = {**saved.info, "reward_scales": like.info["reward_scales"]}
    data = like.data.replace(**saved.data)
    return saved.replace(data=data, info=info, metrics=like.metrics)
