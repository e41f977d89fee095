"""Eq. 2, eq. 3 and each penalty on hand-computed cases."""

import math

import jax.numpy as jnp
import pytest

from pentapede import rewards
from pentapede.config import PENALTY_SCALES, make_config


def signals(**changes):
    """A step's signals: ball centred 1 m ahead (b_d = c_d), base 0.5 m from it in XY."""
    base = {
        "alpha": jnp.float32(1.0),
        "b_d": jnp.array([1.0, 0.0, 0.0]),
        "c_d": jnp.array([1.0, 0.0, 0.0]),
        "ball_xy": jnp.array([0.5, 0.0]),
        "base_xy": jnp.array([0.0, 0.0]),
        "last_xy": jnp.float32(0.5),  # the ball as far a step before: no closing in
        "tree_clearance": jnp.float32(10.0),
        "tree_touch": jnp.float32(0.0),
        "arm_hit": jnp.float32(0.0),
        "action": jnp.zeros(18),
        "prev_action": jnp.zeros(18),
        "leg_power": jnp.float32(0.0),
        "leg_speed": jnp.zeros(12),
        "gravity": jnp.array([0.0, 0.0, -1.0]),
        "base_height": jnp.float32(0.52),
        "failed": jnp.float32(0.0),
    }
    return {**base, **changes}


def test_eq2_hand_cases():
    cfg = make_config(reward="eq2")  # s_dir 0.005, s_pos 2
    terms = rewards.reward_terms(cfg, signals())
    assert float(terms["direction"]) == pytest.approx(0.005)  # centred: 1 / (1 + 0)
    assert float(terms["position"]) == pytest.approx(2.0 / 1.25)  # 2 / (1 + 0.5^2)
    # The camera 90 deg off the ball: |b_d - c_d|^2 = 2; out of view (alpha 0) pays nothing.
    side = signals(c_d=jnp.array([0.0, 1.0, 0.0]))
    assert float(rewards.reward_terms(cfg, side)["direction"]) == pytest.approx(0.005 / 3)
    hidden = rewards.reward_terms(cfg, signals(alpha=jnp.float32(0.0)))
    assert float(hidden["direction"]) == 0.0 and float(hidden["position"]) == 0.0


def test_eq3_hand_cases():
    cfg = make_config(reward="eq3")  # a 0.5, b 0.1, s_dir 1, s_pos 5
    terms = rewards.reward_terms(cfg, signals())
    assert float(terms["direction"]) == pytest.approx(1.0)
    assert float(terms["position"]) == pytest.approx(5 * math.exp(-0.25 / 0.1), rel=1e-5)
    side = rewards.reward_terms(cfg, signals(c_d=jnp.array([0.0, 1.0, 0.0])))
    assert float(side["direction"]) == pytest.approx(math.exp(-2 / 0.5), rel=1e-5)
    # Eq. 3 carries no alpha: out of view still pays.
    hidden = rewards.reward_terms(cfg, signals(alpha=jnp.float32(0.0)))
    assert float(hidden["direction"]) == pytest.approx(1.0)


def test_report_rewards_have_no_penalty_terms():
    for reward in ("eq2", "eq3"):
        cfg = make_config(reward=reward)
        assert rewards.term_names(cfg) == ["direction", "position"]


CASES = {
    # term: (scale field, scale, the signals that trigger it, its hand-computed magnitude)
    "tree_contact": ("tree_contact_scale", 2.0, {"tree_touch": jnp.float32(1.0)}, 1.0),
    # 0.1 m from a trunk with a 0.3 m margin: 1 - 0.1 / 0.3
    "tree_proximity": ("tree_proximity_scale", 2.0, {"tree_clearance": jnp.float32(0.1)}, 2 / 3),
    "arm_hit": ("arm_hit_scale", 2.0, {"arm_hit": jnp.float32(1.0)}, 1.0),
    "action_rate": (
        "action_rate_scale",
        0.01,
        {"action": jnp.zeros(18).at[0].set(0.5).at[17].set(-0.5)},
        0.5,  # 0.25 + 0.25
    ),
    "power": ("power_scale", 1e-4, {"leg_power": jnp.float32(500.0)}, 500.0),
    "joint_speed": (
        "joint_speed_scale",
        0.5,
        {"leg_speed": jnp.zeros(12).at[0].set(7.75).at[1].set(6.0)},
        1.0,  # (7.75 - 6.75) + 0 (6.0 is under the soft limit)
    ),
    "orientation": (
        "orientation_scale",
        2.0,
        {"gravity": jnp.array([math.sin(0.2), 0.0, -math.cos(0.2)])},
        math.sin(0.2) ** 2,
    ),
    "base_height": ("base_height_scale", 10.0, {"base_height": jnp.float32(0.42)}, 0.01),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_each_penalty_sign_and_scale(name):
    field, scale, trigger, magnitude = CASES[name]
    assert field in PENALTY_SCALES
    cfg = make_config(**{field: scale}, only_positive_rewards=False)
    assert name in rewards.term_names(cfg)
    quiet = rewards.reward_terms(cfg, signals())
    assert float(quiet[name]) == pytest.approx(0.0, abs=1e-6)  # nothing to charge
    terms = rewards.reward_terms(cfg, signals(**trigger))
    assert float(terms[name]) == pytest.approx(-scale * magnitude, rel=1e-5)
    stream = rewards.STREAMS[name]
    reward, leg, arm, _ = rewards.combine(cfg, terms)
    assert float({"leg": leg, "arm": arm}[stream]) == pytest.approx(
        sum(float(v) for k, v in terms.items() if rewards.STREAMS[k] == stream)
    )
    assert float(reward) == pytest.approx(float(leg + arm))


def test_only_positive_rewards_clips_at_zero():
    """A tree contact charged 5 against 1.6 of position reward: the step pays 0, not -3.4."""
    cfg = make_config(tree_contact_scale=5.0)
    terms = rewards.reward_terms(cfg, signals(tree_touch=jnp.float32(1.0)))
    reward, leg, arm, clipped = rewards.combine(cfg, terms)
    assert float(reward) == 0.0 and float(leg) == 0.0 and float(clipped) == 1.0
    assert float(arm) == pytest.approx(0.005)  # the direction term, its own stream
    unclipped = make_config(tree_contact_scale=5.0, only_positive_rewards=False)
    reward, _, _, clipped = rewards.combine(unclipped, terms)
    assert float(reward) == pytest.approx(2.0 / 1.25 + 0.005 - 5.0) and float(clipped) == 0.0
    # the same contact charged 1: 1.605 - 1 > 0 is not clipped
    mild = make_config(tree_contact_scale=1.0)
    terms = rewards.reward_terms(mild, signals(tree_touch=jnp.float32(1.0)))
    assert float(rewards.combine(mild, terms)[3]) == 0.0


def test_joint_speed_excess_is_capped_per_joint():
    """legged_gym's dof_vel_limits: each joint's excess over the soft limit counts up to the
    cap. Soft limit 6.75, cap 1: 7.0 -> 0.25, 20.0 -> 1 (not 13.25), 6.0 -> 0."""
    speed = jnp.zeros(12).at[0].set(7.0).at[1].set(20.0).at[2].set(6.0)
    cfg = make_config(joint_speed_scale=0.2)
    assert float(rewards.joint_speed(signals(leg_speed=speed), cfg)) == pytest.approx(1.25)
    wide = make_config(joint_speed_scale=0.2, joint_speed_cap=100.0)
    assert float(rewards.joint_speed(signals(leg_speed=speed), wide)) == pytest.approx(13.5)
    with pytest.raises(ValueError, match="joint_speed_cap"):
        make_config(joint_speed_cap=0.0)


def test_alive_pays_until_a_failure_and_keeps_penalties_unclipped_out_of_view():
    """Out of view eq. 2 pays nothing: a 0.3 penalty is clipped to 0 (no gradient) unless
    the alive term pays for it; the failing step gets no alive pay."""
    out_of_view = signals(alpha=jnp.float32(0.0), leg_power=jnp.float32(3000.0))
    bare = make_config(power_scale=1e-4)
    assert "alive" not in rewards.term_names(bare)
    assert float(rewards.combine(bare, rewards.reward_terms(bare, out_of_view))[3]) == 1.0
    cfg = make_config(power_scale=1e-4, alive_scale=1.0)
    assert rewards.term_names(cfg)[:3] == ["direction", "position", "alive"]
    terms = rewards.reward_terms(cfg, out_of_view)
    reward, leg, _, clipped = rewards.combine(cfg, terms)
    assert float(terms["alive"]) == 1.0 and rewards.STREAMS["alive"] == "leg"
    assert float(reward) == pytest.approx(0.7) and float(leg) == pytest.approx(0.7)
    assert float(clipped) == 0.0
    failing = rewards.reward_terms(cfg, {**out_of_view, "failed": jnp.float32(1.0)})
    assert float(failing["alive"]) == 0.0


def test_penalty_weight_scales_every_penalty_and_nothing_else():
    cfg = make_config(power_scale=1e-4, action_rate_scale=0.01, alive_scale=0.5)
    s = signals(leg_power=jnp.float32(500.0), action=jnp.ones(18) * 0.5)
    full = rewards.reward_terms(cfg, s)
    half = rewards.reward_terms(cfg, s, penalty_weight=0.5)
    for name in full:
        ratio = 0.5 if name in rewards.PENALTIES else 1.0
        assert float(half[name]) == pytest.approx(ratio * float(full[name]))
    assert float(full["power"]) == pytest.approx(-0.05)


def test_tree_proximity_grows_over_the_margin_and_stays_within_one():
    cfg = make_config(tree_proximity_scale=1.0, tree_margin=0.4, only_positive_rewards=False)
    for clearance, want in ((1.0, 0.0), (0.4, 0.0), (0.3, 0.25), (0.0, 1.0), (-0.05, 1.0)):
        terms = rewards.reward_terms(cfg, signals(tree_clearance=jnp.float32(clearance)))
        assert float(terms["tree_proximity"]) == pytest.approx(-want, abs=1e-6), clearance


def test_approach_pays_the_closing_speed_and_telescopes():
    """0.02 m closed in a 0.02 s step is 1 m/s; walking away charges the same; the steps of
    a path sum to the net distance closed over ctrl_dt, whatever the path (no cycle pays)."""
    cfg = make_config(approach_scale=0.5, only_positive_rewards=False)
    assert rewards.term_names(cfg)[:3] == ["direction", "position", "approach"]
    assert rewards.STREAMS["approach"] == "leg"
    closer = rewards.reward_terms(cfg, signals(last_xy=jnp.float32(0.52)))
    assert float(closer["approach"]) == pytest.approx(0.5 * 1.0, rel=1e-4)
    away = rewards.reward_terms(cfg, signals(last_xy=jnp.float32(0.48)))
    assert float(away["approach"]) == pytest.approx(-0.5, rel=1e-4)
    # out of view it still pays (no gate that a walk back out of view could farm)
    hidden = rewards.reward_terms(cfg, signals(alpha=jnp.float32(0.0), last_xy=jnp.float32(0.52)))
    assert float(hidden["approach"]) == pytest.approx(0.5, rel=1e-4)
    path = [2.0, 1.7, 1.9, 1.2, 1.5, 0.5]  # XY distances of a wandering approach
    total = 0.0
    for before, now in zip(path, path[1:], strict=False):
        step = signals(last_xy=jnp.float32(before), ball_xy=jnp.array([now, 0.0]))
        total += float(rewards.reward_terms(cfg, step)["approach"])
    assert total == pytest.approx(0.5 * (path[0] - path[-1]) / cfg.ctrl_dt, rel=1e-4)


def test_scales_are_the_terms_and_their_config_values():
    cfg = make_config(approach_scale=0.25, alive_scale=0.5, power_scale=1e-4, s_pos=3.0)
    assert rewards.scales(cfg) == {
        "direction": 0.005, "position": 3.0, "approach": 0.25, "alive": 0.5, "power": 1e-4,
    }  # fmt: skip
    assert rewards.term_names(cfg) == list(rewards.scales(cfg))
    # a scale held as the env state holds it gives the same terms as the config's
    held = {k: jnp.float32(v) for k, v in rewards.scales(cfg).items()}
    step = signals(last_xy=jnp.float32(0.6), leg_power=jnp.float32(300.0))
    a = rewards.reward_terms(cfg, step)
    b = rewards.reward_terms(cfg, step, 1.0, held)
    assert {k: float(v) for k, v in a.items()} == {k: float(v) for k, v in b.items()}
