"""Pure-math tests of the PPO pieces: GAE, the loss, advantage mixing, the normaliser,
schedules. No env needed."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from teacher import gaussian, presets, trainer
from teacher.gae import compute_gae
from teacher.losses import LossSettings, clipped_surrogate, mix_advantages, ppo_loss
from teacher.normalizer import RunningStats, init_stats, normalize, rebase, update_stats
from teacher.overrides import apply_overrides
from teacher.schedules import adapt_learning_rate, mixing_beta, penalty_weight


def gae_reference(rewards, values, next_values, terms, dones, gamma, lam):
    """Plain Python loop over [T, B]."""
    T, B = rewards.shape
    adv = np.zeros((T, B))
    for b in range(B):
        running = 0.0
        for t in reversed(range(T)):
            delta = rewards[t, b] + gamma * (1 - terms[t, b]) * next_values[t, b] - values[t, b]
            running = delta + gamma * lam * (1 - dones[t, b]) * running
            adv[t, b] = running
    return adv, adv + values


def test_gae_matches_loop_with_truncation_and_termination():
    rng = np.random.default_rng(0)
    T, B = 13, 5
    rewards = rng.normal(size=(T, B))
    values = rng.normal(size=(T, B))
    dones = (rng.random((T, B)) < 0.25).astype(np.float64)
    truncs = dones * (rng.random((T, B)) < 0.5)
    terms = dones * (1 - truncs)
    # next_values: V(final_obs) differs from the next row's value where the episode ended.
    next_values = np.concatenate([values[1:], rng.normal(size=(1, B))], 0)
    next_values = np.where(dones > 0, rng.normal(size=(T, B)), next_values)
    assert terms.sum() > 0 and truncs.sum() > 0
    adv, targets = compute_gae(
        *(jnp.asarray(x, jnp.float32) for x in (rewards, values, next_values, terms, dones)),
        0.99,
        0.95,
    )
    ref_adv, ref_targets = gae_reference(rewards, values, next_values, terms, dones, 0.99, 0.95)
    np.testing.assert_allclose(adv, ref_adv, atol=1e-5)
    np.testing.assert_allclose(targets, ref_targets, atol=1e-5)


def test_gae_bootstraps_on_truncation_not_termination():
    # One step, reward 1, V(s) = 0, V(final_obs) = 10, gamma 0.9.
    # truncation: A = 1 + 0.9 * 10 - 0 = 10; termination: A = 1.
    r = jnp.ones((1, 2))
    v = jnp.zeros((1, 2))
    nv = jnp.full((1, 2), 10.0)
    dones = jnp.ones((1, 2))
    terms = jnp.array([[0.0, 1.0]])
    adv, _ = compute_gae(r, v, nv, terms, dones, 0.9, 0.95)
    np.testing.assert_allclose(adv, [[10.0, 1.0]], rtol=1e-6)


def test_gae_two_heads_broadcast_masks():
    rng = np.random.default_rng(1)
    T, B = 6, 3
    r, v, nv = (rng.normal(size=(T, B, 2)).astype(np.float32) for _ in range(3))
    dones = (rng.random((T, B)) < 0.3).astype(np.float32)
    terms = dones * (rng.random((T, B)) < 0.5)
    adv, _ = compute_gae(r, v, nv, terms, dones, 0.99, 0.95)
    for h in range(2):
        ref, _ = gae_reference(r[..., h], v[..., h], nv[..., h], terms, dones, 0.99, 0.95)
        np.testing.assert_allclose(adv[..., h], ref, atol=1e-5)


def _settings(**kw):
    base = dict(
        clip_eps=0.2,
        clip_value=True,
        value_loss_coef=2.0,
        entropy_coef=0.01,
        bounds_loss_coef=0.0,
        normalize_advantage=False,
        advantage_mixing=False,
        active_mask=(1.0,),
        leg_mask=(1.0,),
        arm_mask=(0.0,),
    )
    base.update(kw)
    return LossSettings(**base)


def _fixed_actor(actor_params, obs):
    """Stub network: the same mean for every sample [N, A], state-free log-std [A]."""
    mean = actor_params["mean"]
    return jnp.broadcast_to(mean, obs.shape[:1] + mean.shape), actor_params["log_std"]


def _fixed_critic(critic_params, obs):
    """Stub critic: per-sample values [N, H] straight from the params."""
    return critic_params["v"]


def test_ppo_loss_hand_computed():
    # One action dim; behaviour N(0, 1); new policy N(0.5, 1).
    # sample 1: a = +1, A = +1: log r = -0.5*0.5^2 + 0.5*1^2 = 0.375, r = 1.455 -> clipped 1.2,
    #           loss = -min(1.455, 1.2) = -1.2
    # sample 2: a = -1, A = -1: log r = -0.5*1.5^2 + 0.5 = -0.625, r = 0.535;
    #           min(-0.535, -0.8) = -0.8, loss = +0.8
    # policy loss = mean(-1.2, 0.8) = -0.2; both ratios outside [0.8, 1.2]: clipfrac 1.
    # values: new [0.5, 0], old [0, 0], targets [1, -1], clip 0.2 -> v_clip [0.2, 0]
    #   err = max(0.25, 0.64) = 0.64 and max(1, 1) = 1; value loss = 0.5 * 0.82 = 0.41
    # entropy = 0.5 + 0.5 log(2 pi) = 1.418939
    # total = -0.2 + 2 * 0.41 - 0.01 * 1.418939 = 0.6058106
    # KL(N(0,1) || N(0.5,1)) = 0.5^2 / 2 = 0.125
    params = {
        "actor": {"mean": jnp.array([0.5]), "log_std": jnp.array([0.0])},
        "critic": {"v": jnp.array([[0.5], [0.0]])},
    }
    action = jnp.array([[1.0], [-1.0]])
    batch = {
        "obs": jnp.zeros((2, 3)),
        "critic_obs": jnp.zeros((2, 3)),
        "action": action,
        "logp": gaussian.log_prob_per_dim(jnp.zeros((2, 1)), jnp.zeros(1), action),
        "mean": jnp.zeros((2, 1)),
        "advantages": jnp.array([[1.0], [-1.0]]),
        "targets": jnp.array([[1.0], [-1.0]]),
        "values": jnp.zeros((2, 1)),
    }
    total, m = ppo_loss(params, batch, jnp.zeros(1), 0.0, _fixed_actor, _fixed_critic, _settings())
    assert m["loss/policy"] == pytest.approx(-0.2, abs=1e-6)
    assert m["loss/value"] == pytest.approx(0.41, abs=1e-6)
    assert m["loss/entropy"] == pytest.approx(0.5 + 0.5 * math.log(2 * math.pi), abs=1e-6)
    assert m["loss/clipfrac"] == pytest.approx(1.0)
    assert m["loss/kl"] == pytest.approx(0.125, abs=1e-6)
    assert total == pytest.approx(0.6058106, abs=1e-5)
    # approx_kl = mean((r - 1) - log r) = ((1.45499 - 1 - 0.375) + (0.53526 - 1 + 0.625)) / 2
    expected = ((math.exp(0.375) - 1 - 0.375) + (math.exp(-0.625) - 1 + 0.625)) / 2
    assert m["loss/approx_kl"] == pytest.approx(expected, abs=1e-5)


def test_clipped_surrogate_values():
    r = jnp.array([0.5, 1.0, 1.5, 0.5, 1.5])
    a = jnp.array([1.0, 1.0, 1.0, -1.0, -1.0])
    # -min(r A, clip(r) A): 0.5 -> -0.5; 1 -> -1; 1.5 -> -1.2; (0.5, -1) -> 0.8; (1.5, -1) -> 1.5
    np.testing.assert_allclose(clipped_surrogate(r, a, 0.2), [-0.5, -1.0, -1.2, 0.8, 1.5])


def _mixing_case(beta, adv):
    """Two dims: 0 = leg, 1 = arm. Returns (loss, grads)."""
    s = _settings(
        advantage_mixing=True,
        clip_value=False,
        entropy_coef=0.0,
        value_loss_coef=0.0,
        active_mask=(1.0, 1.0),
        leg_mask=(1.0, 0.0),
        arm_mask=(0.0, 1.0),
    )
    params = {
        "actor": {"mean": jnp.array([0.05, -0.05]), "log_std": jnp.zeros(2)},
        "critic": {"v": jnp.zeros((3, 2))},
    }
    action = jnp.array([[0.3, -0.2], [-0.4, 0.1], [0.2, 0.5]])
    batch = {
        "obs": jnp.zeros((3, 1)),
        "critic_obs": jnp.zeros((3, 1)),
        "action": action,
        "logp": gaussian.log_prob_per_dim(jnp.zeros((3, 2)), jnp.zeros(2), action),
        "mean": jnp.zeros((3, 2)),
        "advantages": adv,
        "targets": jnp.zeros((3, 2)),
        "values": jnp.zeros((3, 2)),
    }

    def f(p):
        return ppo_loss(p, batch, jnp.zeros(2), beta, _fixed_actor, _fixed_critic, s)

    (loss, m), g = jax.value_and_grad(f, has_aux=True)(params)
    lr_dims = (
        gaussian.log_prob_per_dim(params["actor"]["mean"], jnp.zeros(2), action) - batch["logp"]
    )
    return loss, g, jnp.exp(lr_dims[:, 0]), jnp.exp(lr_dims[:, 1])


def test_advantage_mixing_beta_zero_and_one():
    adv = jnp.array([[1.0, -0.5], [-2.0, 0.3], [0.5, 1.0]])  # [:, 0] leg, [:, 1] arm
    a_leg, a_arm = adv[:, 0], adv[:, 1]

    loss0, g0, r_leg, r_arm = _mixing_case(0.0, adv)
    expect0 = jnp.mean(clipped_surrogate(r_leg, a_leg, 0.2)) + jnp.mean(
        clipped_surrogate(r_arm, a_arm, 0.2)
    )
    assert loss0 == pytest.approx(float(expect0), abs=1e-6)

    loss1, g1, _, _ = _mixing_case(1.0, adv)
    both = a_leg + a_arm
    expect1 = jnp.mean(clipped_surrogate(r_leg, both, 0.2)) + jnp.mean(
        clipped_surrogate(r_arm, both, 0.2)
    )
    assert loss1 == pytest.approx(float(expect1), abs=1e-6)

    # beta 0: the arm's gradient does not see the leg advantage and vice versa.
    _, g0b, _, _ = _mixing_case(0.0, adv.at[:, 0].multiply(3.0))
    arm_grad = g0["actor"]["mean"][1]
    np.testing.assert_allclose(g0b["actor"]["mean"][1], arm_grad, atol=1e-7)
    assert abs(float(g0b["actor"]["mean"][0] - g0["actor"]["mean"][0])) > 1e-4
    # beta 1: it does.
    _, g1b, _, _ = _mixing_case(1.0, adv.at[:, 0].multiply(3.0))
    assert abs(float(g1b["actor"]["mean"][1] - g1["actor"]["mean"][1])) > 1e-4


def test_mix_advantages_formula():
    adv = jnp.array([[2.0, 1.0]])
    leg, arm = mix_advantages(adv, 0.5)
    assert float(leg[0]) == pytest.approx(2.5) and float(arm[0]) == pytest.approx(2.0)


def test_action_mask_excludes_inactive_dims():
    # Fixed camera: dim 1 (arm) inactive. Its action/mean must not change loss or entropy.
    s = _settings(active_mask=(1.0, 0.0), leg_mask=(1.0, 0.0), arm_mask=(0.0, 0.0))
    params = {
        "actor": {"mean": jnp.array([0.1, 0.0]), "log_std": jnp.array([0.0, 0.7])},
        "critic": {"v": jnp.zeros((2, 1))},
    }

    def loss_with(arm_action, arm_mean):
        p = jax.tree.map(lambda x: x, params)
        p["actor"]["mean"] = p["actor"]["mean"].at[1].set(arm_mean)
        action = jnp.array([[0.4, arm_action], [-0.3, arm_action]])
        batch = {
            "obs": jnp.zeros((2, 1)),
            "critic_obs": jnp.zeros((2, 1)),
            "action": action,
            "logp": gaussian.log_prob_per_dim(jnp.zeros((2, 2)), jnp.zeros(2), action),
            "mean": jnp.zeros((2, 2)),
            "advantages": jnp.array([[1.0], [0.5]]),
            "targets": jnp.zeros((2, 1)),
            "values": jnp.zeros((2, 1)),
        }
        return ppo_loss(p, batch, jnp.zeros(2), 0.0, _fixed_actor, _fixed_critic, s)

    l1, m1 = loss_with(0.0, 0.0)
    l2, m2 = loss_with(0.9, -0.5)
    assert float(l1) == pytest.approx(float(l2), abs=1e-6)
    assert float(m1["loss/entropy"]) == pytest.approx(0.5 + 0.5 * math.log(2 * math.pi), abs=1e-6)


def test_normalizer_matches_numpy():
    rng = np.random.default_rng(3)
    batches = [rng.normal(loc=3.0, scale=2.0, size=(n, 4)) for n in (7, 50, 1, 300)]
    stats = init_stats(4)
    for b in batches:
        stats = update_stats(stats, jnp.asarray(b, jnp.float32))
    allx = np.concatenate(batches)
    np.testing.assert_allclose(stats.mean, allx.mean(0), rtol=1e-4)
    np.testing.assert_allclose(stats.var, allx.var(0), rtol=1e-3)
    assert float(stats.count) == len(allx)
    y = normalize(stats, jnp.asarray(allx, jnp.float32), 5.0)
    np.testing.assert_allclose(np.mean(y, 0), 0.0, atol=1e-3)
    np.testing.assert_allclose(np.std(y, 0), 1.0, atol=1e-3)
    big = normalize(stats, jnp.full((1, 4), 1e6), 5.0)
    np.testing.assert_allclose(big, 5.0)


def test_normalizer_time_batch_axes():
    x = jnp.arange(24.0).reshape(2, 3, 4)  # [T, B, n]
    stats = update_stats(init_stats(4), x)
    np.testing.assert_allclose(stats.mean, np.asarray(x).reshape(-1, 4).mean(0), rtol=1e-6)


def test_adaptive_learning_rate_rule():
    lr = jnp.float32(1e-3)
    target = 0.008
    assert float(adapt_learning_rate(lr, 0.02, target, 1.5, 1e-6, 1e-2)) == pytest.approx(
        1e-3 / 1.5
    )
    assert float(adapt_learning_rate(lr, 0.001, target, 1.5, 1e-6, 1e-2)) == pytest.approx(1.5e-3)
    assert float(adapt_learning_rate(lr, 0.008, target, 1.5, 1e-6, 1e-2)) == pytest.approx(1e-3)
    assert float(adapt_learning_rate(jnp.float32(9e-3), 0.0, target, 1.5, 1e-6, 1e-2)) == (
        pytest.approx(1e-2)
    )


def test_mixing_beta_ramp():
    assert mixing_beta(0, 100, 0.5) == 0.0
    assert mixing_beta(25, 100, 0.5) == pytest.approx(0.5)
    assert mixing_beta(80, 100, 0.5) == 1.0
    assert mixing_beta(0, 100, 0.0) == 1.0


def test_gaussian_kl_and_entropy():
    # KL(N(0, 1) || N(1, e^2)) = log(e) + (1 + 1) / (2 e^2) - 0.5 = 0.5 + 1 / e^2
    kl = gaussian.kl_per_dim(jnp.zeros(1), jnp.zeros(1), jnp.ones(1), jnp.ones(1))
    assert float(kl[0]) == pytest.approx(0.5 + math.exp(-2.0), abs=1e-6)
    assert float(gaussian.entropy_per_dim(jnp.zeros(1))[0]) == pytest.approx(1.4189385, abs=1e-6)


def test_penalty_ramp_schedule():
    """Teacher v2: no penalties in phase 1, then 0 -> 1 over 40 M steps from the switch
    (wherever it happened); a run with phase-1 penalties ramps from step 0."""
    cfg = presets.teacher_v2_config()  # phase 1: 60 M steps, ramp 40 M
    assert cfg.train.penalty_ramp_steps == 40_000_000 and not cfg.train.phase1_penalties

    def weight(steps, phase, start=None):
        counters = {"env_steps": steps, "phase": phase}
        if start is not None:
            counters["phase2_start"] = start
        return penalty_weight(cfg, counters)

    assert weight(10_000_000, 1) == 0.0  # phase 1's env has no penalty terms at all
    assert weight(60_000_000, 2) == 0.0
    assert weight(70_000_000, 2) == pytest.approx(0.25)
    assert weight(100_000_000, 2) == 1.0 and weight(250_000_000, 2) == 1.0
    assert weight(70_000_000, 2, start=65_000_000) == pytest.approx(0.125)  # a reward switch
    early = apply_overrides(cfg, ["train.phase1_penalties=true"])
    assert penalty_weight(early, {"env_steps": 20_000_000, "phase": 1}) == 0.5
    none = apply_overrides(cfg, ["train.penalty_ramp_steps=0"])
    assert penalty_weight(none, {"env_steps": 60_000_000, "phase": 2}) == 1.0


def test_value_statistics_rebased_at_the_switch():
    """60 M samples of phase 1's returns weigh as one rollout: the next phase's first
    rollout then moves the mean halfway to its own, not by 1 part in 300."""

    old = RunningStats(mean=jnp.zeros(1), var=jnp.ones(1), count=jnp.float32(60e6))
    rebased = rebase(old, 196_608)
    assert float(rebased.count) == 196_608 and float(rebased.mean[0]) == 0.0
    batch = jnp.full((196_608, 1), 10.0)
    assert float(update_stats(rebased, batch).mean[0]) == pytest.approx(5.0)
    assert float(update_stats(old, batch).mean[0]) < 0.04


def test_out_of_time_counts_the_compiles_ahead():
    """A 9-minute chunk 500 s in, 2 s iterations: one more plain iteration fits; one that
    first compiles phase 2 (the first iteration took 60 s) or a first evaluation does not."""
    times = [60.0, 2.0, 2.0, 2.0]
    assert not trainer.out_of_time(9, times, 500.0, 1.0)
    assert trainer.out_of_time(9, times, 500.0, 1.0, extra_s=times[0])
    cfg = presets.teacher_config()  # 1,000-step episodes, horizon 24
    guess = trainer.eval_seconds_guess(cfg, times, None)
    assert guess == pytest.approx(60.0 + 1000 * 2.0 / 24)
    assert trainer.eval_seconds_guess(cfg, times, 7.5) == 7.5
    assert trainer.eval_seconds_guess(cfg, times[:1], None) == 60.0  # only a compile so far
    assert trainer.out_of_time(9, times, 500.0, 1.0, extra_s=guess)
