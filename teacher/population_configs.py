"""What the members of a population may differ in, and the config they train on together.

Members of one population differ only in `train.seed`, `network.init_log_std` and the
reward scales (`SCALE_FIELDS`): `check_population` refuses any other difference, the shared
env holds each scale at its largest over the members (`shared_config`), and each member's
own scales reach it through its env state (`member_scales`). teacher/population.py trains
them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp

from pentapede import rewards
from pentapede.config import PENALTY_SCALES
from pentapede.config import make_config as make_env_config
from teacher import config as config_lib

# The env fields that only scale a reward term: members may differ in them, since the env
# state holds each term's scale (info["reward_scales"]) and one program serves them all.
SCALE_FIELDS = ("s_dir", "s_pos", "alive_scale", "approach_scale", *PENALTY_SCALES)


def _scales(env: dict) -> dict[str, float]:
    """The scale fields of an env section, s_dir and s_pos with their reward's defaults."""
    s_dir, s_pos = make_env_config(**env).scales
    out = {k: float(env.get(k, 0.0)) for k in SCALE_FIELDS[2:]}
    return {"s_dir": s_dir, "s_pos": s_pos, **out}


def without_seed(cfg: config_lib.Config) -> config_lib.Config:
    """`cfg` with train.seed zeroed: what runs of one cell share (their envs act alike)."""
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, seed=0))


def without_variation(cfg: config_lib.Config) -> config_lib.Config:
    """`cfg` less what members of one population may differ in: train.seed,
    network.init_log_std (only the initial params) and the reward scales."""
    env = {k: v for k, v in cfg.env.items() if k not in SCALE_FIELDS}
    return dataclasses.replace(
        without_seed(cfg), env=env, network=dataclasses.replace(cfg.network, init_log_std=0.0)
    )


def shared_config(cfgs: Sequence[config_lib.Config]) -> config_lib.Config:
    """The config the population's programs are built from: the members' own, with each
    reward scale at its largest over them (so every member's terms are in the one env; a
    member's own scales reach it through its env state)."""
    scales = [_scales(c.env) for c in cfgs]
    top = {k: max(s[k] for s in scales) for k in SCALE_FIELDS}
    env = {**cfgs[0].env, **{k: v for k, v in top.items() if v != scales[0][k]}}
    return dataclasses.replace(cfgs[0], env=env)


def member_scales(cfgs: Sequence[config_lib.Config], phase: int) -> dict[str, jax.Array]:
    """Each term of the shared env's reward -> the members' scales [K] in ``phase`` (0 for a
    term a member does not have): what the env state's info["reward_scales"] holds."""
    shared = make_env_config(**config_lib.phase_env_overrides(shared_config(cfgs), phase))
    own = [
        rewards.scales(make_env_config(**config_lib.phase_env_overrides(c, phase))) for c in cfgs
    ]
    return {
        name: jnp.asarray([s.get(name, 0.0) for s in own], jnp.float32)
        for name in rewards.term_names(shared)
    }


def check_population(cfgs: Sequence[config_lib.Config]) -> None:
    """ConfigError unless `cfgs` can train together: distinct members of one config but for
    their seeds, initial action std and reward scales, phases switched on the budget, no
    periodic evaluation, one process."""
    if not cfgs:
        raise config_lib.ConfigError("a population needs at least one config")
    runs = [config_lib.to_json(c) for c in cfgs]
    if len(set(runs)) != len(runs):
        seeds = [c.train.seed for c in cfgs]
        raise config_lib.ConfigError(
            f"population members must be distinct (seeds {seeds}): two would run the same"
        )
    shared = without_variation(cfgs[0])
    for c in cfgs[1:]:
        if without_variation(c) != shared:
            raise config_lib.ConfigError(
                "population members must differ only in train.seed, network.init_log_std and "
                f"the reward scales (env.{', env.'.join(SCALE_FIELDS)}); seed {c.train.seed} "
                f"differs from seed {cfgs[0].train.seed} elsewhere"
            )
    if len(cfgs) == 1:
        return
    t = cfgs[0].train
    if t.phase1_reward is not None:
        raise config_lib.ConfigError(
            "a population switches phases on the budget only: train.phase1_reward must be None"
        )
    if t.eval_every:
        raise config_lib.ConfigError(
            "a population does no periodic evaluation: set train.eval_every=0"
        )
    if jax.process_count() > 1:
        raise config_lib.ConfigError("a population of several runs needs one process")
