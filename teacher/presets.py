"""The teacher's named recipes: each preset a function that builds its Config fresh.

`smoke_config` (a CPU check of the pipeline), `paper_config` (the original's rl_games
PPO), `fast_config` (tuned for one H100), `teacher_v2_config`, `teacher_config` (teacher
v3), `teacher_roa_config` (the teacher on randomized dynamics, with ROA: `with_roa`) and
`smoke_roa_config` (ROA at a CPU size: tests/test_roa.py, benchmarks/bench_roa_cpu.py);
`make_config` looks one up by name in PRESETS and applies dotted overrides. The env terms
of each recipe (TEACHER_ENV, TEACHER_V3_ENV, ROA_ENV) are EnvConfig fields.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

from teacher.config import (
    ROA_ACTOR_OBS,
    ROA_CRITIC_OBS,
    Config,
    ConfigError,
    NetworkConfig,
    PPOConfig,
    RoaConfig,
    TrainConfig,
)
from teacher.overrides import apply_overrides


def paper_config() -> Config:
    """The original's rl_games ANYmal-style PPO (2048 envs, horizon 24, minibatch 8192)."""
    return Config(
        preset="paper",
        network=NetworkConfig(),
        ppo=PPOConfig(),
        train=TrainConfig(
            num_envs=2048,
            horizon=24,
            total_steps=100_000_000,
            phase1_steps=73_728_000,  # 1500 iterations x 2048 x 24, as the report's 1500 epochs
            eval_every=200,
        ),
    )


def fast_config() -> Config:
    """Tuned for one H100: 8192 envs, horizon 24, four 49152-step minibatches, lr 1e-3."""
    return Config(
        preset="fast",
        network=NetworkConfig(),
        ppo=PPOConfig(
            learning_rate=1e-3,
            minibatch_size=49_152,
            num_epochs=4,
            desired_kl=0.01,
        ),
        train=TrainConfig(
            num_envs=8192,
            horizon=24,
            total_steps=200_000_000,
            phase1_steps=100_000_000,
            checkpoint_every=25,
            eval_every=200,
        ),
    )


# Teacher v2's reward and safety terms (EnvConfig fields; docs/BENCHMARKS.md says why each).
TEACHER_ENV = {
    "action_mode": "offset",
    "alive_scale": 0.5,
    "tree_contact_scale": 1.0,
    "tree_contact_ends_episode": True,
    "arm_hit_scale": 1.0,
    "arm_hit_ends_episode": True,
    "action_rate_scale": 0.01,
    "power_scale": 5e-5,
    "joint_speed_scale": 0.1,
    "orientation_scale": 1.0,
    "base_height_scale": 5.0,
}


def teacher_v2_config() -> Config:
    """Teacher v2 (trained on an H200: ../shared/gpu-runs/teacher-v2): `fast`'s PPO on one
    H100, offset actions, a small initial action noise (std e^-1.5: under the DC motors'
    clamp e^-1 made the stand fall about once per 100 steps) with a floor (e^-2.5), eq. 2
    with an alive term and legged_gym-style penalties (contacts, action rate, power, capped
    joint speed, base orientation and height), tree contacts and arm hits ending the
    episode. Phase 1 (a still ball) learns on the task and alive terms alone; the penalties
    then ramp in over 40 M steps, and the return statistics are re-based at the switch."""
    fast = fast_config()
    return Config(
        preset="teacher-v2",
        env=dict(TEACHER_ENV),
        network=NetworkConfig(init_log_std=-1.5),
        ppo=dataclasses.replace(fast.ppo, min_log_std=-2.5),
        train=dataclasses.replace(
            fast.train,
            total_steps=300_000_000,
            phase1_steps=60_000_000,
            phase1_penalties=False,
            penalty_ramp_steps=40_000_000,
            eval_every=250,
        ),
    )


# Teacher v3's additions to v2's terms, each answering a row of the diagnosis of v2's run
# (docs/BENCHMARKS.md, "Why teacher v2 stays away from the ball").
TEACHER_V3_ENV = {
    **TEACHER_ENV,
    # "timeout, far": v2 had come within 0.22 m, then walked at 0.14-0.24 m/s from 1-3 m
    # away while the ball left at 0.5 m/s; eq. 2 pulls 0.12 per m at 3 m. This pays each
    # m/s of closing in alike at every distance.
    "approach_scale": 0.5,
    # "tree": 53 % of v2's episodes ended on a trunk (with the ball 0.31 m from it and the
    # trunk between in 74 %), and a contact teaches nothing before it ends the episode.
    # This warns over the last 0.3 m.
    "tree_proximity_scale": 1.0,
}


def teacher_config() -> Config:
    """Teacher v3, the `teacher` preset: v2 (`teacher_v2_config`) with an approach term and
    a tree-proximity penalty (TEACHER_V3_ENV), and a phase 1 of 20 M steps (v2's 60 M learnt
    to look, and with the approach term the approach comes early too), the penalties then
    ramped in over 20 M."""
    v2 = teacher_v2_config()
    return dataclasses.replace(
        v2,
        preset="teacher",
        env=dict(TEACHER_V3_ENV),
        train=dataclasses.replace(v2.train, phase1_steps=20_000_000, penalty_ramp_steps=20_000_000),
    )


# teacher-roa's randomized dynamics (EnvConfig fields, pentapede/dynamics_randomization.py):
# the ranges of the issue "Sim-to-real", legged_gym's observation noise, and phi's history.
ROA_ENV = {
    "randomize_dynamics": True,
    "ground_friction": (0.3, 1.25),
    "base_payload": (0.0, 10.0),
    "base_com_shift": 0.05,
    "link_mass_scale": (0.9, 1.1),
    "kp_scale": (0.8, 1.2),
    "kd_scale": (0.8, 1.2),
    "torque_scale": (0.85, 1.1),
    "armature_scale": (0.8, 1.2),
    "hand_payload": (0.0, 0.3),
    "action_delay": (0.0, 0.02),
    "push_speed": (0.0, 1.0),
    "push_interval_seconds": 5.0,
    "observation_noise": 1.0,
    "proprio_history_length": 32,
}


def with_roa(base: Config, preset: str) -> Config:
    """``base`` plus the randomized dynamics (ROA_ENV) and ROA: its reward recipe, PPO and
    budget unchanged. lambda follows DWBC's schedule in shares of the budget (RoaConfig's
    defaults): 0 for the first 30 %, then up to 0.1 at 70 % (DWBC: 0 to iteration 3000, 0.1
    from 7000)."""
    return dataclasses.replace(
        base,
        preset=preset,
        env={**base.env, **ROA_ENV},
        train=dataclasses.replace(base.train, obs_key=ROA_ACTOR_OBS, critic_obs_key=ROA_CRITIC_OBS),
        roa=RoaConfig(enabled=True),
    )


def teacher_roa_config() -> Config:
    """teacher-roa: the teacher's whole recipe (whatever ``teacher_config`` holds) on
    randomized dynamics, with Regularized Online Adaptation."""
    return with_roa(teacher_config(), "teacher-roa")


def smoke_config() -> Config:
    """CPU check of the whole pipeline in a few minutes: 128 envs, 40 iterations.

    The easiest variant that still learns visibly in 80k steps: no trees, a still ball,
    eq. 3's dense direction reward, joint targets as offsets from the home pose and a
    small initial action noise.
    """
    return Config(
        preset="smoke",
        env={"obstacles": False, "moving_ball": False, "reward": "eq3", "action_mode": "offset"},
        network=NetworkConfig(actor_hidden=(64, 64), critic_hidden=(64, 64), init_log_std=-1.5),
        # desired_kl 0.03: the default 0.008 holds the lr near 2e-4 after the first update
        # (KL 0.16 as the obs statistics settle), and 40 iterations then barely move the
        # policy (reward/step +0 % and +7 % over 40 iterations, two runs); 0.03 gave +20 %
        # and +70 % (seeds 0 and 1, last 16 iterations against the first 8).
        ppo=PPOConfig(learning_rate=1e-3, minibatch_size=1024, num_epochs=4, desired_kl=0.03),
        train=TrainConfig(
            num_envs=128,
            horizon=16,
            total_steps=128 * 16 * 40,
            checkpoint_every=10,
        ),
    )


# ROA at a tiny size: 16 envs x 8 steps, an 8-step history, and only the dynamics that 8
# noise-free steps of standing reveal (friction and kp: an offline fit of phi to the
# extrinsics reads them with R^2 0.5 and 0.3, the others near 0; kp over a wider range,
# 0.5-1.5, so that its tracking error shows), so that phi has something to learn in a few
# minutes of CPU.
SMOKE_ROA = (
    "env.proprio_history_length=8",
    "roa.latent_size=4",
    "roa.encoder_hidden=16",
    "roa.adaptation_channels=16,16",
    "roa.adaptation_kernel=2",
    "train.num_envs=16",
    "train.horizon=8",
    "ppo.minibatch_size=64",
    "network.actor_hidden=32,32",
    "network.critic_hidden=32,32",
    "train.checkpoint_every=1000",
    "env.observation_noise=0",
    "env.base_payload=0,0",
    "env.base_com_shift=0",
    "env.link_mass_scale=1,1",
    "env.kp_scale=0.5,1.5",
    "env.kd_scale=1,1",
    "env.torque_scale=1,1",
    "env.armature_scale=1,1",
    "env.hand_payload=0,0",
    "env.action_delay=0,0",
    "env.push_speed=0,0",
    f"train.total_steps={16 * 8 * 80}",  # 80 iterations
    "train.eval_every=40",  # the in-training evaluation, oracle and adapted: 0, 40 and 79
    "train.eval_envs=8",
)


def smoke_roa_config() -> Config:
    """smoke-roa: the smoke preset with ROA at a CPU size (SMOKE_ROA), teacher-roa's
    schedule (lambda 0 to 30 % of the budget, 0.1 from 70 %; every 20th rollout on z_hat)
    on its own budget of 80 iterations."""
    return apply_overrides(with_roa(smoke_config(), "smoke-roa"), SMOKE_ROA)


PRESETS: dict[str, Callable[[], Config]] = {
    "smoke": smoke_config,
    "paper": paper_config,
    "fast": fast_config,
    "teacher": teacher_config,
    "teacher-v2": teacher_v2_config,
    "teacher-roa": teacher_roa_config,
    "smoke-roa": smoke_roa_config,
}


def make_config(preset: str = "smoke", overrides: Sequence[str] = ()) -> Config:
    """Preset by name plus dotted `section.field=value` overrides."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    return apply_overrides(PRESETS[preset](), overrides)
