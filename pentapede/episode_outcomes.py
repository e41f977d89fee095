"""How a policy's episodes end, and where: the per-episode breakdown behind a recipe change.

``outcomes`` runs the seeded episodes of ``pentapede.evaluation`` (the same keys, so the
same episodes as ``evaluate``) and records, for each episode, what ended it (a fall, a tree
contact, an arm hit, exploded physics, or the time limit) and the scene at that moment: how
far the base is from the ball and from the nearest trunk, how far the ball is from its
nearest trunk (a ball above a trunk's footprint cannot be reached without touching it), the
ball's height, whether a trunk hides the ball from the camera, and whether one stands
between the base and the ball. Every alive step is also binned by the XY distance to the
ball (how fast the robot closes in from there) and by the base's clearance from the nearest
trunk (how often it touches one there).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from pentapede import geometry, model
from pentapede.env import PentapedeEnv

CAUSES = ("fall", "tree", "arm", "exploded", "timeout")
NEAR_BALL = 0.5  # m: a time-out closer than this (XY) is "near", else "far"
BODY_HALF_WIDTH = 0.35  # m: a trunk this close to the base-ball line stands in the way
DISTANCE_BINS = (0.0, 0.5, 1.0, 2.0, 3.0, np.inf)  # m, XY base-ball
CLEARANCE_BINS = (-np.inf, 0.3, 0.6, 1.0, 2.0, np.inf)  # m, base centre to trunk surface
DISTANCE_RATES = ("closing_speed", "in_view", "tree_contact", "base_speed")
CLEARANCE_RATES = ("tree_contact", "fell", "xy_distance")
FEATURES = (
    "xy_distance",
    "trunk_clearance",
    "ball_trunk_distance",
    "ball_height",
    "ball_hidden",
    "tree_between",
)


def scene_features(env: PentapedeEnv, data) -> dict:
    """One env's scene in ``data``: XY distance base-ball (m), the base centre's XY clearance
    from the nearest trunk's surface (m), the ball's XY distance from the nearest trunk's
    surface (m), the ball's height (m), ``ball_hidden`` and ``tree_between`` (0/1)."""
    where = env.layout(data)
    base, ball, trees = where["base"], where["ball"], where["trees"]
    to_trunk = jnp.linalg.norm(trees[:, :2] - base[:2], axis=-1) - model.TREE_RADIUS
    ball_to_trunk = jnp.linalg.norm(trees[:, :2] - ball[:2], axis=-1) - model.TREE_RADIUS
    foot = trees.at[:, 2].set(0.0)
    between = geometry.line_of_sight_blocked(  # in the plane z = 0.5 m, through each trunk
        base.at[2].set(0.5),
        ball.at[2].set(0.5),
        foot,
        foot.at[:, 2].set(1.0),
        model.TREE_RADIUS + BODY_HALF_WIDTH,
    )
    return {
        "xy_distance": jnp.linalg.norm(ball[:2] - base[:2]),
        "trunk_clearance": jnp.min(to_trunk),
        "ball_trunk_distance": jnp.min(ball_to_trunk),
        "ball_height": ball[2],
        "ball_hidden": env.ball_hidden(data).astype(jnp.float32),
        "tree_between": between.astype(jnp.float32),
    }


def _cause(env: PentapedeEnv, m: dict, truncated) -> jax.Array:
    """Index into CAUSES of what ended a step's episode (where it ended), [B] int."""
    cfg = env.config
    arm = m["arm_hit"] > 0 if cfg.arm_hit_ends_episode else jnp.zeros_like(truncated, bool)
    tree = m["tree_contact"] > 0 if cfg.tree_contact_ends_episode else jnp.zeros_like(arm)
    cause = jnp.full(truncated.shape, CAUSES.index("timeout"))
    cause = jnp.where(tree, CAUSES.index("tree"), cause)
    cause = jnp.where(arm, CAUSES.index("arm"), cause)
    cause = jnp.where(m["fell"] > 0, CAUSES.index("fall"), cause)
    return jnp.where(m["nan_reset"] > 0, CAUSES.index("exploded"), cause)


def _bin(value, edges) -> jax.Array:
    """Bin index of ``value`` [B] in ``edges`` (len(edges) - 1 bins), [B] int."""
    return jnp.clip(jnp.searchsorted(jnp.asarray(edges[1:-1]), value, side="right"), 0)


def _binned(index, weight, values: dict, size: int) -> dict:
    """Per-bin sums [size] of ``weight`` and of ``weight * v`` for each of ``values``."""
    one_hot = jax.nn.one_hot(index, size) * weight[:, None]  # [B, size]
    return {
        "steps": one_hot.sum(0),
        **{k: (one_hot * v[:, None]).sum(0) for k, v in values.items()},
    }


def _empty(names, size: int) -> dict:
    """Zero bin sums [size] of the step count and each of ``names``."""
    return {k: jnp.zeros(size) for k in ("steps", *names)}


def make_outcomes_fn(env: PentapedeEnv, act_fn):
    """jitted keys [B] -> per-episode records and binned step sums of whole episodes;
    ``act_fn(state) -> action [B, 18]`` on the batched state."""
    steps = env.config.episode_steps
    features = jax.vmap(lambda d: scene_features(env, d))
    n_dist, n_clear = len(DISTANCE_BINS) - 1, len(CLEARANCE_BINS) - 1

    def run(keys):
        b = keys.shape[0]
        state = jax.vmap(env.reset)(keys)
        start = features(state.data)
        zeros = jnp.zeros(b)
        carry = {
            "alive": jnp.ones(b),
            "end_step": jnp.full(b, steps, jnp.int32),
            "cause": jnp.full(b, CAUSES.index("timeout"), jnp.int32),
            "end": {k: start[k] for k in FEATURES},
            "min_xy": start["xy_distance"],
            "in_view": zeros,
            "by_distance": _empty(DISTANCE_RATES, n_dist),
            "by_clearance": _empty(CLEARANCE_RATES, n_clear),
        }

        def body(loop, t):
            state, prev, c = loop
            state = jax.vmap(env.step)(state, act_fn(state))
            now = features(state.data)
            alive, m = c["alive"], state.metrics
            ending = alive * state.done
            cause = _cause(env, m, state.info["truncation"] > 0)
            closing = (prev["xy_distance"] - now["xy_distance"]) / env.config.ctrl_dt
            base_speed = jnp.linalg.norm(state.data.qvel[:, :2], axis=-1)
            by_d = _binned(
                _bin(prev["xy_distance"], DISTANCE_BINS),
                alive,
                {
                    "closing_speed": closing,
                    "in_view": m["in_view"],
                    "tree_contact": m["tree_contact"],
                    "base_speed": base_speed,
                },
                n_dist,
            )
            by_c = _binned(
                _bin(prev["trunk_clearance"], CLEARANCE_BINS),
                alive,
                {
                    "tree_contact": m["tree_contact"],
                    "fell": m["fell"],
                    "xy_distance": now["xy_distance"],
                },
                n_clear,
            )
            ends = ending > 0
            c = {
                "alive": alive * (1.0 - state.done),
                "end_step": jnp.where(ends, t + 1, c["end_step"]),
                "cause": jnp.where(ends, cause, c["cause"]),
                "end": {k: jnp.where(ends, now[k], c["end"][k]) for k in FEATURES},
                "min_xy": jnp.where(
                    alive > 0, jnp.minimum(c["min_xy"], now["xy_distance"]), c["min_xy"]
                ),
                "in_view": c["in_view"] + alive * m["in_view"],
                "by_distance": jax.tree.map(jnp.add, c["by_distance"], by_d),
                "by_clearance": jax.tree.map(jnp.add, c["by_clearance"], by_c),
            }
            return (state, now, c), None

        # Every episode ends on a done step: a time-out on its last (truncation).
        (_, _, out), _ = jax.lax.scan(body, (state, start, carry), jnp.arange(steps))
        return out

    return jax.jit(run)


def outcomes(env: PentapedeEnv, act_fn, episodes: int, seed: int) -> dict:
    """The per-episode records (numpy, [N]) of ``evaluate``'s episodes for ``seed``, and the
    binned step sums."""
    if episodes < 1:
        raise ValueError(f"outcomes: episodes must be >= 1, got {episodes}")
    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    out = jax.device_get(make_outcomes_fn(env, act_fn)(keys))
    return jax.tree.map(np.asarray, out)


def _stats(values: np.ndarray) -> dict:
    if values.size == 0:
        return {"median": None, "p25": None, "p75": None}
    p25, median, p75 = np.percentile(values, [25, 50, 75])
    return {"median": float(median), "p25": float(p25), "p75": float(p75)}


def summarize(raw: dict, ctrl_dt: float) -> dict:
    """The table: per ending (the causes, with time-outs split near/far from the ball) its
    share of episodes, when it came and the scene then; and the binned steps' rates."""
    cause = raw["cause"]
    end = raw["end"]
    xy = end["xy_distance"]
    groups = {c: cause == CAUSES.index(c) for c in CAUSES if c != "timeout"}
    timeout = cause == CAUSES.index("timeout")
    groups["timeout, near"] = timeout & (xy < NEAR_BALL)
    groups["timeout, far"] = timeout & (xy >= NEAR_BALL)
    n = cause.size
    endings = {}
    for name, mask in groups.items():
        k = int(mask.sum())
        row = {"episodes": k, "share": k / n}
        if k:
            row["end_s"] = _stats(raw["end_step"][mask] * ctrl_dt)
            for f in ("xy_distance", "trunk_clearance", "ball_trunk_distance", "ball_height"):
                row[f] = _stats(end[f][mask])
            row["ball_hidden"] = float(end["ball_hidden"][mask].mean())
            row["tree_between"] = float(end["tree_between"][mask].mean())
            row["min_xy"] = _stats(raw["min_xy"][mask])
            row["in_view"] = float((raw["in_view"][mask] / raw["end_step"][mask]).mean())
        endings[name] = row

    def rates(binned: dict, edges) -> list[dict]:
        rows = []
        for i in range(len(edges) - 1):
            steps = float(binned["steps"][i])
            row = {"low": float(edges[i]), "high": float(edges[i + 1]), "steps": steps}
            for k, v in binned.items():
                if k != "steps":
                    row[k] = float(v[i] / steps) if steps else None
            rows.append(row)
        total = sum(r["steps"] for r in rows) or 1.0
        for r in rows:
            r["share_of_steps"] = r["steps"] / total
        return rows

    return {
        "episodes": n,
        "endings": endings,
        "by_distance": rates(raw["by_distance"], DISTANCE_BINS),
        "by_clearance": rates(raw["by_clearance"], CLEARANCE_BINS),
    }


def _fmt(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def format_tables(table: dict) -> str:
    """The summary as three markdown tables: endings, steps by distance, by clearance."""
    head = (
        "| ending | share | ends at (s) | XY to ball (m) | base-trunk clearance (m) | "
        "ball-trunk distance (m) | ball height (m) | ball hidden | trunk between | "
        "closest XY (m) | in view |"
    )
    lines = [head, "|---" * 11 + "|"]
    for name, r in table["endings"].items():
        if not r["episodes"]:
            lines.append(f"| {name} | 0 | " + " | ".join("-" * 9) + " |")
            continue
        cells = [
            f"{r['share']:.1%}",
            _fmt(r["end_s"]["median"], ".1f"),
            *(
                f"{_fmt(r[f]['median'], '.2f')} ({_fmt(r[f]['p25'], '.2f')}-"
                f"{_fmt(r[f]['p75'], '.2f')})"
                for f in ("xy_distance", "trunk_clearance", "ball_trunk_distance")
            ),
            _fmt(r["ball_height"]["median"], ".2f"),
            f"{r['ball_hidden']:.0%}",
            f"{r['tree_between']:.0%}",
            _fmt(r["min_xy"]["median"], ".2f"),
            f"{r['in_view']:.2f}",
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "| XY to ball (m) | share of steps | closing speed (m/s) | base speed (m/s) | "
        "in view | tree contact (steps) |",
        "|---" * 6 + "|",
    ]
    for r in table["by_distance"]:
        lines.append(
            f"| {r['low']:g}-{r['high']:g} | {r['share_of_steps']:.1%} | "
            f"{_fmt(r['closing_speed'], '+.3f')} | {_fmt(r['base_speed'], '.2f')} | "
            f"{_fmt(r['in_view'], '.2f')} | {_fmt(r['tree_contact'], '.2%')} |"
        )
    lines += [
        "",
        "| base-trunk clearance (m) | share of steps | tree contact (steps) | "
        "fall (steps) | XY to ball (m) |",
        "|---" * 5 + "|",
    ]
    for r in table["by_clearance"]:
        lines.append(
            f"| {r['low']:g} to {r['high']:g} | {r['share_of_steps']:.1%} | "
            f"{_fmt(r['tree_contact'], '.2%')} | {_fmt(r['fell'], '.2%')} | "
            f"{_fmt(r['xy_distance'], '.2f')} |"
        )
    return "\n".join(lines)
