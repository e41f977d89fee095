"""Reward terms, each a small named function of the step's signals.

The task terms are the report's eq. 2 or eq. 3 (``EnvConfig.reward``). The penalties are
those legged_gym and Isaac Lab use for a gait a robot can run; each is on when its scale
(an ``EnvConfig`` field, see ``PENALTIES``) is > 0, so the report's rewards stay exactly as
they were. Every term is logged as ``reward/<name>`` and feeds one advantage-mixing stream:
the arm gets the direction term and its own hits, the legs the rest.

The signals (a dict of arrays for one env): ``alpha``; ``b_d``, ``c_d`` [3] (unit vectors
camera->ball and camera axis); ``ball_xy``, ``base_xy`` [2] (m); ``last_xy`` (m, their
distance a step before); ``tree_clearance`` (m, nearest trunk to the base or a shank);
``tree_touch``, ``arm_hit`` (0/1, any substep); ``action``, ``prev_action`` [18]; ``leg_power`` (W);
``leg_speed`` [12] (|rad/s|); ``gravity`` [3] (base frame); ``base_height`` (m);
``failed`` (0/1: the step ends the episode as a failure).

``penalty_weight`` (a traced scalar in [0, 1], the env state's ``info``) scales every
penalty: the trainer ramps the penalties in after phase 1 with it; evaluation uses 1.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from pentapede.config import EnvConfig


def direction_eq2(s, cfg: EnvConfig) -> jax.Array:
    """alpha / (1 + |b_d - c_d|^2): 1 with the ball centred, 0 out of view."""
    return s["alpha"] / (1.0 + jnp.sum((s["b_d"] - s["c_d"]) ** 2))


def position_eq2(s, cfg: EnvConfig) -> jax.Array:
    """alpha / (1 + |b_p - r_p|^2), XY distance in m."""
    return s["alpha"] / (1.0 + jnp.sum((s["ball_xy"] - s["base_xy"]) ** 2))


def direction_eq3(s, cfg: EnvConfig) -> jax.Array:
    """exp(-|b_d - c_d|^2 / a); eq. 3 carries no alpha."""
    return jnp.exp(-jnp.sum((s["b_d"] - s["c_d"]) ** 2) / cfg.eq3_a)


def position_eq3(s, cfg: EnvConfig) -> jax.Array:
    """exp(-|b_p - r_p|^2 / b); eq. 3 carries no alpha."""
    return jnp.exp(-jnp.sum((s["ball_xy"] - s["base_xy"]) ** 2) / cfg.eq3_b)


def approach(s, cfg: EnvConfig) -> jax.Array:
    """How fast the base closed in on the ball over the step (XY), m/s: the difference of the
    potential -distance / ctrl_dt, so an episode's sum is the net distance closed (no cycle
    of steps pays) and a metre pays alike at 3 m and at 0.5 m, where eq. 2's position term
    pulls 0.12 and 0.9 per m. Not gated by alpha: with the ball out of view it still pays
    a turn towards it, and a gate would pay walking back out of view and forth in it."""
    return (s["last_xy"] - jnp.linalg.norm(s["ball_xy"] - s["base_xy"])) / cfg.ctrl_dt


def tree_contact(s, cfg: EnvConfig) -> jax.Array:
    """1 if any robot part touched a tree in any substep."""
    return s["tree_touch"]


def tree_proximity(s, cfg: EnvConfig) -> jax.Array:
    """1 - clearance / ``tree_margin`` (clipped to [0, 1]) for the nearest trunk to the base
    or a shank: a warning that grows over the last ``tree_margin`` before a contact, which
    alone (an episode's end under ``tree_contact_ends_episode``) teaches nothing until it
    happens."""
    return jnp.clip(1.0 - s["tree_clearance"] / cfg.tree_margin, 0.0, 1.0)


def arm_hit(s, cfg: EnvConfig) -> jax.Array:
    """1 if the arm or the camera overlapped a tree, the floor, the trunk or a leg."""
    return s["arm_hit"]


def action_rate(s, cfg: EnvConfig) -> jax.Array:
    """|a_t - a_{t-1}|^2 over the 18 joints (actions in [-1, 1])."""
    return jnp.sum((s["action"] - s["prev_action"]) ** 2)


def power(s, cfg: EnvConfig) -> jax.Array:
    """The legs' mechanical power sum |torque * speed|, W (mean over the substeps)."""
    return s["leg_power"]


def joint_speed(s, cfg: EnvConfig) -> jax.Array:
    """Sum over the leg joints of the speed above ``soft_joint_speed``, each capped at
    ``joint_speed_cap``, rad/s."""
    excess = jnp.clip(s["leg_speed"] - cfg.soft_joint_speed, 0.0, cfg.joint_speed_cap)
    return jnp.sum(excess)


def alive(s, cfg: EnvConfig) -> jax.Array:
    """1 on a step that does not end the episode as a failure."""
    return 1.0 - s["failed"]


def orientation(s, cfg: EnvConfig) -> jax.Array:
    """|projected gravity_xy|^2: sin^2 of the base's tilt from upright."""
    return jnp.sum(s["gravity"][:2] ** 2)


def base_height(s, cfg: EnvConfig) -> jax.Array:
    """(base height - target)^2, m^2."""
    return (s["base_height"] - cfg.base_height_target) ** 2


TASK_TERMS = {
    "eq2": (direction_eq2, position_eq2),
    "eq3": (direction_eq3, position_eq3),
}

# name -> (function, EnvConfig scale field, stream). The reward adds -scale * function.
PENALTIES = {
    "tree_contact": (tree_contact, "tree_contact_scale", "leg"),
    "tree_proximity": (tree_proximity, "tree_proximity_scale", "leg"),
    "arm_hit": (arm_hit, "arm_hit_scale", "arm"),
    "action_rate": (action_rate, "action_rate_scale", "leg"),
    "power": (power, "power_scale", "leg"),
    "joint_speed": (joint_speed, "joint_speed_scale", "leg"),
    "orientation": (orientation, "orientation_scale", "leg"),
    "base_height": (base_height, "base_height_scale", "leg"),
}
STREAMS = {
    "direction": "arm",
    "position": "leg",
    "approach": "leg",
    "alive": "leg",
    **{k: v[2] for k, v in PENALTIES.items()},
}


def term_names(cfg: EnvConfig) -> list[str]:
    """The terms this config's reward has, in order."""
    return list(scales(cfg))


# EnvConfig fields that the terms read besides their scales: with ``scales``, what a return
# counts (``pentapede.robustness.reward_recipe``); a field a term starts to read goes here
RECIPE_FIELDS = ("reward", "only_positive_rewards", "eq3_a", "eq3_b", "ctrl_dt", "tree_margin",
                 "base_height_target", "soft_joint_speed", "joint_speed_cap")  # fmt: skip


def scales(cfg: EnvConfig) -> dict[str, float]:
    """Each term's scale, in ``term_names`` order: a term is there when its scale is > 0
    (the task's two always). The env keeps these in its state (``info["reward_scales"]``),
    so that runs of one program can differ in them (``teacher/population.py``)."""
    s_dir, s_pos = cfg.scales
    out = {"direction": s_dir, "position": s_pos}
    if cfg.approach_scale > 0:
        out["approach"] = cfg.approach_scale
    if cfg.alive_scale > 0:
        out["alive"] = cfg.alive_scale
    for name, (_, scale, _) in PENALTIES.items():
        if getattr(cfg, scale) > 0:
            out[name] = getattr(cfg, scale)
    return out


def reward_terms(
    cfg: EnvConfig, signals: dict, penalty_weight=1.0, scales_of_terms: dict | None = None
) -> dict[str, jax.Array]:
    """Scaled reward terms: dict name -> scalar. Their sum is the reward before clipping;
    each penalty is also scaled by ``penalty_weight``. ``scales_of_terms``: the scales, as
    the env state holds them (default: ``scales(cfg)``); its names are the terms."""
    s = scales(cfg) if scales_of_terms is None else scales_of_terms
    direction_fn, position_fn = TASK_TERMS[cfg.reward]
    terms = {
        "direction": s["direction"] * direction_fn(signals, cfg),
        "position": s["position"] * position_fn(signals, cfg),
    }
    if "approach" in s:
        terms["approach"] = s["approach"] * approach(signals, cfg)
    if "alive" in s:
        terms["alive"] = s["alive"] * alive(signals, cfg)
    for name, (fn, _, _) in PENALTIES.items():
        if name in s:
            terms[name] = -s[name] * penalty_weight * fn(signals, cfg)
    return terms


def combine(cfg: EnvConfig, terms: dict[str, jax.Array]):
    """(reward, leg stream, arm stream, clipped) from the scaled terms.

    With ``only_positive_rewards`` each is clipped at 0 (the reward from the sum of all
    terms, each stream from its own), so the reward is not simply leg + arm there.
    ``clipped`` is 1.0 where the clip zeroed a negative sum: a step whose penalties then
    pass no gradient (the share the trainer logs as ``reward/clip_share``).
    """
    leg = sum(v for k, v in terms.items() if STREAMS[k] == "leg")
    arm = sum(v for k, v in terms.items() if STREAMS[k] == "arm")
    reward = leg + arm
    if cfg.only_positive_rewards:
        clipped = (reward < 0).astype(jnp.float32)
        return jnp.maximum(reward, 0.0), jnp.maximum(leg, 0.0), jnp.maximum(arm, 0.0), clipped
    return reward, leg, arm, jnp.zeros_like(reward)
