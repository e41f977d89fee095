"""Reward terms, each a small named function of the task's geometry.

Eq. 2 and eq. 3 of the report. Every term is logged as ``reward/<name>`` and belongs
to one stream for advantage mixing: the arm gets the direction term, the legs the
position term (and the optional tree-contact penalty).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from pentapede.config import EnvConfig

# Which advantage-mixing stream each term feeds.
STREAMS = {"direction": "arm", "position": "leg", "tree_contact": "leg"}


def direction_eq2(alpha, b_d, c_d, cfg: EnvConfig) -> jax.Array:
    """alpha / (1 + |b_d - c_d|^2): 1 with the ball centred, 0 out of view."""
    return alpha / (1.0 + jnp.sum((b_d - c_d) ** 2))


def position_eq2(alpha, ball_xy, base_xy, cfg: EnvConfig) -> jax.Array:
    """alpha / (1 + |b_p - r_p|^2), XY distance in m."""
    return alpha / (1.0 + jnp.sum((ball_xy - base_xy) ** 2))


def direction_eq3(alpha, b_d, c_d, cfg: EnvConfig) -> jax.Array:
    """exp(-|b_d - c_d|^2 / a); eq. 3 carries no alpha."""
    return jnp.exp(-jnp.sum((b_d - c_d) ** 2) / cfg.eq3_a)


def position_eq3(alpha, ball_xy, base_xy, cfg: EnvConfig) -> jax.Array:
    """exp(-|b_p - r_p|^2 / b); eq. 3 carries no alpha."""
    return jnp.exp(-jnp.sum((ball_xy - base_xy) ** 2) / cfg.eq3_b)


TERMS = {
    "eq2": (direction_eq2, position_eq2),
    "eq3": (direction_eq3, position_eq3),
}


def reward_terms(cfg: EnvConfig, alpha, b_d, c_d, ball_xy, base_xy, tree_contacts):
    """Scaled reward terms: dict name -> scalar. Their sum is the reward."""
    direction_fn, position_fn = TERMS[cfg.reward]
    s_dir, s_pos = cfg.scales
    terms = {
        "direction": s_dir * direction_fn(alpha, b_d, c_d, cfg),
        "position": s_pos * position_fn(alpha, ball_xy, base_xy, cfg),
    }
    if cfg.tree_contact_scale > 0:
        terms["tree_contact"] = -cfg.tree_contact_scale * tree_contacts
    return terms


def split_streams(terms: dict[str, jax.Array]) -> tuple[jax.Array, jax.Array]:
    """(leg, arm) reward streams from the scaled terms."""
    leg = sum(v for k, v in terms.items() if STREAMS[k] == "leg")
    arm = sum(v for k, v in terms.items() if STREAMS[k] == "arm")
    return leg, arm
