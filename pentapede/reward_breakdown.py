"""What a policy's reward is made of: per-term means, shares and the clip, by situation.

legged_gym and Isaac Lab users read a reward this way before they train on it: which term
dominates, where the clip of ``only_positive_rewards`` zeroes the step (so that no penalty
passes a gradient there), and whether that differs with the ball out of view, or near and
far. ``breakdown`` runs any batched policy ``act_fn(state) -> action [B, 18]`` in a
``VecEnv`` (auto-reset, so every step counts) and bins its steps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from pentapede import rewards
from pentapede.env import PentapedeEnv
from pentapede.vec_env import VecEnv

NEAR_TRUNK = 0.3  # m: a base or shank this close to a trunk is "near a trunk"


def _in_view(lo: float, hi: float):
    return lambda d: (d["in_view"] > 0.5) & (d["xy_distance"] >= lo) & (d["xy_distance"] < hi)


# name -> the steps it holds, from the rollout's [T, B] arrays: the situations the table splits
# by (1.5-2.5 m: "at 2 m", where eq. 2 pays 0.4 and a walking gait's penalties must be less;
# near a trunk: within NEAR_TRUNK of a contact, where a tree ends the episode).
BINS = {
    "all": lambda d: np.ones_like(d["in_view"], bool),
    "out of view": lambda d: d["in_view"] <= 0.5,
    "in view, < 1 m": _in_view(0.0, 1.0),
    "in view, 1-1.5 m": _in_view(1.0, 1.5),
    "in view, 1.5-2.5 m": _in_view(1.5, 2.5),
    "in view, > 2.5 m": _in_view(2.5, np.inf),
    "near a trunk": lambda d: d["tree_clearance"] < NEAR_TRUNK,
}


def rollout_terms(env: PentapedeEnv, act_fn, num_envs: int, steps: int, seed: int) -> dict:
    """[T, B] arrays of every reward term, the clip flag, in_view, xy_distance and
    tree_clearance, from ``steps`` policy steps.

    ``act_fn(state, key) -> action [B, 18]``: the key lets a policy add its own noise.
    """
    vec = VecEnv(env, num_envs)
    names = rewards.term_names(env.config)

    @jax.jit
    def run(key):
        key, key_reset = jax.random.split(key)
        state = vec.reset(key_reset)

        def one(state, step_key):
            state = vec.step(state, act_fn(state, step_key))
            m = state.metrics
            out = {name: m[f"reward/{name}"] for name in names}
            out.update(
                clipped=m["reward_clipped"],
                in_view=m["in_view"],
                xy_distance=m["xy_distance"],
                tree_clearance=m["tree_clearance"],
                reward=state.reward,
            )
            return state, out

        _, data = jax.lax.scan(one, state, jax.random.split(key, steps))
        return data

    return {k: np.asarray(v, np.float64) for k, v in run(jax.random.PRNGKey(seed)).items()}


def summarize(data: dict, names: list[str]) -> dict:
    """Per bin: steps, share of all steps, each term's mean and its share of the summed
    magnitudes of the term means, the clip share, and the reward after the clip."""
    total = data["in_view"].size
    out = {}
    for bin_name, select in BINS.items():
        mask = select(data)
        n = int(mask.sum())
        if n == 0:
            out[bin_name] = {"steps": 0, "share_of_steps": 0.0}
            continue
        means = {name: float(data[name][mask].mean()) for name in names}
        magnitude = sum(abs(v) for v in means.values()) or 1.0
        out[bin_name] = {
            "steps": n,
            "share_of_steps": n / total,
            "terms": means,
            "term_shares": {name: abs(v) / magnitude for name, v in means.items()},
            "penalties": float(sum(v for k, v in means.items() if k in rewards.PENALTIES)),
            "clip_share": float(data["clipped"][mask].mean()),
            "reward": float(data["reward"][mask].mean()),
        }
    return out


def breakdown(env: PentapedeEnv, act_fn, num_envs: int, steps: int, seed: int) -> dict:
    """The table of ``summarize`` for ``act_fn`` on ``env``, with the env's term names."""
    names = rewards.term_names(env.config)
    table = summarize(rollout_terms(env, act_fn, num_envs, steps, seed), names)
    return {"terms": names, "bins": table}


def noisy(act_fn, log_std: float | None):
    """``act_fn(state)`` made ``(state, key) -> action`` with Gaussian noise of std
    ``exp(log_std)`` on every action dimension (None: no noise), as a PPO rollout samples."""

    def act(state, key):
        action = act_fn(state)
        if log_std is None:
            return action
        return action + jnp.exp(log_std) * jax.random.normal(key, action.shape)

    return act


def format_table(result: dict) -> str:
    """The breakdown as a markdown table: a row per term, a column per bin."""
    bins = [b for b, row in result["bins"].items() if row["steps"] > 0]
    rows = result["bins"]
    head = "| | " + " | ".join(f"{b} ({rows[b]['share_of_steps']:.0%})" for b in bins) + " |"
    lines = [head, "|---" * (len(bins) + 1) + "|"]
    for name in result["terms"]:
        cells = [
            f"{rows[b]['terms'][name]:+.3f} ({rows[b]['term_shares'][name]:.0%})" for b in bins
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines.append("| penalties | " + " | ".join(f"{rows[b]['penalties']:+.3f}" for b in bins) + " |")
    lines.append(
        "| reward after clip | " + " | ".join(f"{rows[b]['reward']:+.3f}" for b in bins) + " |"
    )
    lines.append(
        "| **share of steps clipped** | "
        + " | ".join(f"**{rows[b]['clip_share']:.0%}**" for b in bins)
        + " |"
    )
    return "\n".join(lines)
