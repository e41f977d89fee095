"""Teacher PPO configuration: the frozen dataclasses, their checks and their JSON.

A config is built fresh by a preset's function (teacher/presets.py) and changed only by
dotted overrides (teacher/overrides.py), each a new config; nothing is mutated after
construction. `validate` refuses any value the trainer cannot use, naming the field; the
`env` section holds overrides for `pentapede.make_env` (EnvConfig field names) and is
checked against the env's own config dataclass. `to_json` / `from_json` write and read the
resolved config kept beside every checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from collections.abc import Callable, Mapping
from typing import Any

ACTIVATIONS = ("elu", "tanh", "relu", "swish")  # teacher/networks.py's


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    actor_hidden: tuple[int, ...] = (256, 128, 64)
    """Hidden layer widths of the actor MLP."""
    critic_hidden: tuple[int, ...] = (256, 128, 64)
    """Hidden layer widths of the critic MLP (a separate network, no shared trunk)."""
    activation: str = "elu"
    """Hidden activation: one of elu, tanh, relu, swish."""
    init_log_std: float = 0.0
    """Initial state-independent log standard deviation of the Gaussian policy."""


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    learning_rate: float = 3e-4
    """Initial Adam learning rate (the adaptive schedule moves it from here)."""
    lr_schedule: str = "adaptive"
    """'adaptive' (rl_games/rsl_rl KL-driven) or 'fixed'."""
    desired_kl: float = 0.008
    """Target KL(old || new) per minibatch for the adaptive schedule."""
    lr_factor: float = 1.5
    """Adaptive schedule: lr /= factor when kl > 2 * target, lr *= factor when kl < target / 2."""
    lr_min: float = 1e-6
    """Lower clamp of the adaptive learning rate."""
    lr_max: float = 1e-2
    """Upper clamp of the adaptive learning rate."""
    gamma: float = 0.99
    """Discount per policy step (50 Hz)."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clip_eps: float = 0.2
    """PPO ratio clip range."""
    clip_value: bool = True
    """Clip the value update around the rollout's value (rl_games clip_value)."""
    value_loss_coef: float = 2.0
    """Weight of the value loss 0.5 * (V - R)^2 (rl_games critic_coef 2 for ANYmal)."""
    bounds_loss_coef: float = 0.001
    """Penalty on action means outside [-1.1, 1.1] (rl_games bounds loss), as the env clips."""
    entropy_coef: float = 0.0
    """Weight of the entropy bonus."""
    max_grad_norm: float = 1.0
    """Global gradient-norm clip (optax.clip_by_global_norm)."""
    num_epochs: int = 5
    """Passes over each rollout."""
    minibatch_size: int = 8192
    """Samples (env steps) per minibatch, over all devices together."""
    normalize_advantage: bool = True
    """Normalise advantages per minibatch (each stream separately under mixing)."""
    normalize_obs: bool = True
    """Running mean/variance normalisation of the actor and critic observations."""
    obs_clip: float = 5.0
    """Clip normalised observations to [-obs_clip, obs_clip]."""
    normalize_value: bool = True
    """Critic predicts normalised returns; running return statistics de-normalise them."""
    advantage_mixing: bool = False
    """Fu et al. (DWBC) advantage mixing: leg and arm reward streams, two value heads."""
    mix_ramp_fraction: float = 0.5
    """Share of train.total_steps over which the mixing beta ramps linearly 0 -> 1."""
    min_log_std: float | None = None
    """Floor of the actor's log std, kept after every update (None = none): the penalties
    charge exploration noise, and without a floor they can collapse it."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    num_envs: int = 2048
    """Parallel environments over all devices of all processes (num_envs / D per device)."""
    horizon: int = 24
    """Policy steps per env per iteration (rollout length)."""
    total_steps: int = 100_000_000
    """Env steps to train for (all phases together)."""
    seed: int = 0
    """Seed of everything: network init, env resets, action noise, minibatch shuffles."""
    obs_key: str = "privileged"
    """Actor observation key in state.obs (e.g. privileged_history for the memory variant)."""
    critic_obs_key: str = "privileged"
    """Critic observation key (may see more than the actor)."""
    phase1_steps: int = 0
    """Env steps on a stationary ball before switching to the moving ball; 0 = one phase."""
    phase1_penalties: bool = True
    """Phase 1 keeps the env's penalty terms; False zeroes their scales there (terminations
    stay), so the first gait is learnt on the task reward alone and phase 2 refines it."""
    phase1_reward: float | None = None
    """Also switch once the mean per-step reward over the last phase_window iterations reaches
    this (None = budget only)."""
    phase_window: int = 20
    """Iterations averaged for the phase1_reward test."""
    penalty_ramp_steps: int = 0
    """Env steps over which the penalties ramp in linearly from 0 to their full scales,
    from the switch to phase 2 when phase 1 has none (train.phase1_penalties false), else
    from the start; 0 = at full weight at once. Evaluation always charges them in full."""
    init_from_lr: float | None = 1e-5
    """Starting learning rate of an --init-from run (None = ppo.learning_rate): its Adam
    moments start at zero, so its first steps are as large as the lr, which for a trained
    policy is far too much (the adaptive rule raises a low start by up to lr_factor per
    minibatch while the KL allows)."""
    checkpoint_every: int = 50
    """Iterations between checkpoints (also written at the end and on --max-minutes)."""
    save_env_state: str = "final"
    """When to save the VecEnv state (its integration state, 2.4 kB per env): 'final' (at a
    stop: the end, --max-minutes, max_iterations; resuming from there is exact), 'always'
    (also every checkpoint), 'never'. A resume without a matching env state restarts the
    envs."""
    eval_every: int = 0
    """Iterations between deterministic evaluations (eval/ metrics); 0 = none."""
    eval_envs: int = 1024
    """Episodes per evaluation, over all devices: each run whole, once, from a fresh reset,
    with pentapede.evaluation's metrics (so they average every episode, not the failures)."""
    num_devices: int = 0
    """Data-parallel devices (0 = all of jax.devices(); a subset only in a single process)."""
    matmul_precision: str = "highest"
    """JAX's float32 matmul precision for every program of the run, physics and networks:
    'highest' is float32; 'default' is TF32 on an Ampere or later GPU (a 10-bit mantissa),
    whose physics fell more (docs/BENCHMARKS.md, "The GPU's float32 matmuls"); a CPU computes
    float32 at each. A saved config from before this field ran at 'default'."""


@dataclasses.dataclass(frozen=True)
class RoaConfig:
    """Regularized Online Adaptation (Fu et al. 2022; teacher/roa.py). With it the actor reads
    train.obs_key = STATE+extrinsics+proprio_history and acts on [STATE, z]: in training z is
    an encoder mu of the extrinsics, on a robot an adaptation module phi's estimate from the
    proprioception history."""

    enabled: bool = False
    """Train mu and phi with the policy (one stage, as in the paper)."""
    latent_size: int = 8
    """Width of z."""
    encoder_hidden: tuple[int, ...] = (64, 32)
    """Hidden widths of the encoder mu (an MLP of obs["extrinsics"])."""
    adaptation_channels: tuple[int, ...] = (32, 32)
    """Channels of phi's 1-D convolutions over time (stride 2), after a per-step embedding."""
    adaptation_kernel: int = 4
    """Kernel length of phi's convolutions, steps."""
    regularizer_weight: float = 0.1
    """lambda's final value, on |z - sg(z_hat)|^2 (pulls mu towards what phi can tell; DWBC's
    ``priv_reg_coef_schedual = [0, 0.1, 3000, 7000]`` ends at 0.1)."""
    regularizer_start: float = 0.3
    """Share of train.total_steps with lambda at 0 (DWBC: its first 3000 iterations), so that
    mu spreads z over the dynamics and phi learns to read them before the pull begins."""
    regularizer_ramp: float = 0.4
    """Share of train.total_steps over which lambda then ramps linearly to its final value
    (DWBC: iterations 3000 to 7000; 0: at once). Both shares of whatever budget the run has,
    counted by the optimizer's updates, so a resumed run goes on where it stopped."""
    adapted_rollout_every: int = 20
    """Every k-th iteration rolls out on z_hat (DWBC's ``dagger_update_freq = 20``): the policy
    acts on [state, sg(z_hat)] and PPO updates it there, and phi regresses z on the states
    the adapted policy itself visits; 0: every rollout on z."""
    adaptation_weight: float = 1.0
    """Weight of phi's loss |sg(z) - z_hat|^2."""
    adaptation_learning_rate: float = 1e-3
    """phi's own step size (Adam's update times this), as DWBC trains phi with an optimizer
    of its own: phi's regression does not slow when PPO's adaptive rate falls for the
    policy's KL. 0: PPO's rate."""


# An ROA teacher's observation keys (teacher/presets.py's with_roa; validate names the
# actor's). The actor's, which teacher/roa.py splits: its state has no base linear velocity
# (no robot sensor measures it; phi's history leaves it out too)
ROA_ACTOR_OBS = "privileged_without_linvel+extrinsics+proprio_history"
# the critic sees everything, exactly: the observation noise is the actor's and phi's alone
# (legged_gym's asymmetric critic), its bootstrap on final_obs included
ROA_CRITIC_OBS = "privileged_exact+extrinsics"


@dataclasses.dataclass(frozen=True)
class Config:
    preset: str = "custom"
    """Name of the preset this config started from."""
    env: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Overrides passed to pentapede.make_env (EnvConfig field names)."""
    network: NetworkConfig = dataclasses.field(default_factory=NetworkConfig)
    """Actor and critic networks."""
    ppo: PPOConfig = dataclasses.field(default_factory=PPOConfig)
    """PPO loss and optimiser."""
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    """Rollout sizes, budget, phases, checkpoints."""
    roa: RoaConfig = dataclasses.field(default_factory=RoaConfig)
    """Regularized Online Adaptation (off unless the preset or roa.enabled turns it on)."""


class ConfigError(ValueError):
    """A bad override key or value, or an inconsistent config."""


def validate(cfg: Config, num_devices: int = 1) -> None:
    """Raise ConfigError, naming the field, its value and what is allowed, for any value the
    trainer cannot use; the env section is built into its EnvConfig (no MJX work), so a bad
    env value is refused when the config is read, not when the env is made."""

    def need(ok: bool, name: str, rule: str) -> None:
        if not ok:
            section, field = name.split(".")
            value = getattr(getattr(cfg, section), field)
            raise ConfigError(f"{name}={show(value)}: must {rule}")

    n, p, t = cfg.network, cfg.ppo, cfg.train
    for section in ("network", "ppo", "train", "roa"):  # inf or nan: an overflow, or NaNs later
        for f in dataclasses.fields(getattr(cfg, section)):
            value = getattr(getattr(cfg, section), f.name)
            if isinstance(value, float):
                need(math.isfinite(value), f"{section}.{f.name}", "be finite")
    for name in ("actor_hidden", "critic_hidden"):
        widths = getattr(n, name)
        need(len(widths) > 0 and min(widths) > 0, f"network.{name}", "have widths >= 1, e.g. 64,64")
    need(n.activation in ACTIVATIONS, "network.activation", f"be one of {', '.join(ACTIVATIONS)}")
    need(math.isfinite(n.init_log_std), "network.init_log_std", "be finite")
    need(p.learning_rate > 0, "ppo.learning_rate", "be > 0")
    need(p.lr_schedule in ("adaptive", "fixed"), "ppo.lr_schedule", "be 'adaptive' or 'fixed'")
    need(p.desired_kl > 0, "ppo.desired_kl", "be > 0")
    need(p.lr_factor > 1, "ppo.lr_factor", "be > 1")
    need(0 < p.lr_min <= p.lr_max, "ppo.lr_min", f"be in (0, ppo.lr_max={p.lr_max}]")
    need(0 < p.gamma <= 1, "ppo.gamma", "be in (0, 1]")
    need(0 <= p.gae_lambda <= 1, "ppo.gae_lambda", "be in [0, 1]")
    need(p.clip_eps > 0, "ppo.clip_eps", "be > 0")
    for name in ("value_loss_coef", "bounds_loss_coef", "entropy_coef"):
        need(getattr(p, name) >= 0, f"ppo.{name}", "be >= 0")
    need(p.max_grad_norm > 0, "ppo.max_grad_norm", "be > 0")
    need(p.num_epochs >= 1, "ppo.num_epochs", "be >= 1")
    need(p.obs_clip > 0, "ppo.obs_clip", "be > 0")
    need(0.0 <= p.mix_ramp_fraction <= 1.0, "ppo.mix_ramp_fraction", "be in [0, 1]")
    need(t.num_envs >= 1, "train.num_envs", "be >= 1")
    need(t.horizon >= 1, "train.horizon", "be >= 1")
    need(t.total_steps >= 1, "train.total_steps", "be >= 1")
    need(t.num_envs % num_devices == 0, "train.num_envs", f"be a multiple of {num_devices} devices")
    batch = t.num_envs * t.horizon
    need(
        p.minibatch_size >= 1 and batch % p.minibatch_size == 0,
        "ppo.minibatch_size",
        f"divide the rollout train.num_envs * train.horizon = {batch}",
    )
    need(
        p.minibatch_size % num_devices == 0, "ppo.minibatch_size", f"be a multiple of {num_devices}"
    )
    need(t.seed >= 0, "train.seed", "be >= 0")
    need(t.phase1_steps >= 0, "train.phase1_steps", "be >= 0")
    need(
        t.phase1_reward is None or math.isfinite(t.phase1_reward),
        "train.phase1_reward",
        "be finite or none",
    )
    need(t.phase_window >= 1, "train.phase_window", "be >= 1")
    need(t.checkpoint_every >= 1, "train.checkpoint_every", "be >= 1")
    need(
        t.save_env_state in ("final", "always", "never"),
        "train.save_env_state",
        "be 'final', 'always' or 'never'",
    )
    need(t.eval_every >= 0, "train.eval_every", "be >= 0 (0: no evaluation)")
    need(t.eval_envs >= 1, "train.eval_envs", "be >= 1")
    need(
        t.eval_envs % num_devices == 0, "train.eval_envs", f"be a multiple of {num_devices} devices"
    )
    need(t.penalty_ramp_steps >= 0, "train.penalty_ramp_steps", "be >= 0 (0: no ramp)")
    need(t.init_from_lr is None or t.init_from_lr > 0, "train.init_from_lr", "be > 0 or none")
    need(
        p.min_log_std is None or math.isfinite(p.min_log_std),
        "ppo.min_log_std",
        "be finite or none",
    )
    need(t.num_devices >= 0, "train.num_devices", "be >= 0 (0: all)")
    from pentapede.matmul_precision import MATMUL_PRECISIONS

    need(
        t.matmul_precision in MATMUL_PRECISIONS,
        "train.matmul_precision",
        f"be one of {', '.join(MATMUL_PRECISIONS)}",
    )
    _validate_roa(cfg, need)
    for name in ("obs_key", "critic_obs_key"):
        need(bool(getattr(t, name)), f"train.{name}", "be an observation key, e.g. privileged")
    # cfg.env is phase 2's env; phase 1's differs only where no EnvConfig check refuses
    # (phase_env_overrides): one check serves both.
    from pentapede.config import make_config as make_env_config

    try:
        make_env_config(**cfg.env)
    except (ValueError, TypeError) as e:
        raise ConfigError(str(e)) from None


def _validate_roa(cfg: Config, need: Callable[[bool, str, str], None]) -> None:
    """The roa section's checks (and the observation keys it needs)."""
    r = cfg.roa
    need(r.latent_size >= 1, "roa.latent_size", "be >= 1")
    for name in ("encoder_hidden", "adaptation_channels"):
        widths = getattr(r, name)
        need(len(widths) > 0 and min(widths) > 0, f"roa.{name}", "have widths >= 1, e.g. 32,32")
    need(r.adaptation_kernel >= 1, "roa.adaptation_kernel", "be >= 1")
    for name in ("regularizer_weight", "adaptation_weight"):
        need(getattr(r, name) >= 0, f"roa.{name}", "be >= 0")
    need(r.adaptation_learning_rate >= 0, "roa.adaptation_learning_rate", "be >= 0 (0: PPO's)")
    for name in ("regularizer_start", "regularizer_ramp"):
        need(0 <= getattr(r, name) <= 1, f"roa.{name}", "be a share of the budget in [0, 1]")
    need(r.adapted_rollout_every >= 0, "roa.adapted_rollout_every", "be >= 0 (0: never)")
    if not r.enabled:
        return
    parts = cfg.train.obs_key.split("+")
    need(
        len(parts) == 3 and parts[1:] == ["extrinsics", "proprio_history"],
        "train.obs_key",
        "be STATE+extrinsics+proprio_history with roa.enabled, e.g. " + ROA_ACTOR_OBS,
    )
    steps = cfg.env.get("proprio_history_length", 0)
    need(steps > 0, "roa.enabled", "have env.proprio_history_length > 0 (phi's input)")
    length = steps
    for _ in r.adaptation_channels:
        length = (length - r.adaptation_kernel) // 2 + 1
    need(
        length >= 1,
        "roa.adaptation_kernel",
        f"leave phi's convolutions at least one step of the {steps}-step history",
    )
    need(cfg.env.get("randomize_dynamics", False), "roa.enabled", "have env.randomize_dynamics")


def show(value: Any) -> str:
    """A config value as it is written on the command line (tuples as 64,64)."""
    if isinstance(value, tuple):
        return ",".join(str(v) for v in value)
    return str(value).lower() if isinstance(value, bool) or value is None else str(value)


def to_dict(cfg: Config) -> dict[str, Any]:
    """JSON-able dict of the resolved config (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def to_json(cfg: Config) -> str:
    return json.dumps(to_dict(cfg), indent=2, sort_keys=True)


# Fields that older saved configs hold and this version no longer has: dropped on load.
RETIRED = {"TrainConfig": {"eval_steps"}}


def _build(cls: type, data: Mapping[str, Any]) -> Any:
    data = {k: v for k, v in data.items() if k not in RETIRED.get(cls.__name__, ())}
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        value = data[f.name]
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            value = _build(hint, value)
        elif typing.get_origin(hint) is tuple and value is not None:
            value = tuple(value)
        elif hint is float and value is not None:
            value = float(value)
        kwargs[f.name] = value
    unknown = set(data) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ConfigError(f"unknown {cls.__name__} keys in saved config: {sorted(unknown)}")
    return cls(**kwargs)


# roa's lambda schedule was in env steps until issue 27 made it shares of the budget: an older
# saved config's steps are read as the shares of its own train.total_steps they were, and
# what that version did not do (a pause before the ramp, z_hat rollouts, phi's own rate) off
RENAMED_ROA = {"regularizer_start_steps": "regularizer_start",
               "regularizer_ramp_steps": "regularizer_ramp"}  # fmt: skip
OLD_ROA_DEFAULTS = {"regularizer_start": 0.0, "adapted_rollout_every": 0,
                    "adaptation_learning_rate": 0.0}  # fmt: skip
# a saved train section from before train.matmul_precision ran at JAX's default (TF32 on a GPU)
OLD_TRAIN_DEFAULTS = {"matmul_precision": "default"}


def from_dict(data: Mapping[str, Any]) -> Config:
    """Inverse of `to_dict` (an older config's renamed fields read as they were meant)."""
    roa = dict(data.get("roa", {}))
    if any(old in roa for old in RENAMED_ROA):
        total = data.get("train", {}).get("total_steps") or TrainConfig().total_steps
        for old, new in RENAMED_ROA.items():
            if old in roa:
                roa[new] = min(roa.pop(old) / total, 1.0)
        roa = {**OLD_ROA_DEFAULTS, **roa}
        data = {**data, "roa": roa}
    if "train" in data:
        data = {**data, "train": {**OLD_TRAIN_DEFAULTS, **data["train"]}}
    return _build(Config, data)


def from_json(text: str) -> Config:
    return from_dict(json.loads(text))


def phase_env_overrides(cfg: Config, phase: int) -> dict[str, Any]:
    """make_env overrides of a phase: phase 1 holds the ball still (and drops the penalties
    unless train.phase1_penalties), phase 2 is cfg.env."""
    from pentapede.config import PENALTY_SCALES

    env = dict(cfg.env)
    if phase == 1:
        env["moving_ball"] = False
        if not cfg.train.phase1_penalties:
            env.update({name: 0.0 for name in PENALTY_SCALES})
    return env


def iterations(cfg: Config) -> int:
    """Training iterations needed to reach train.total_steps."""
    return math.ceil(cfg.train.total_steps / (cfg.train.num_envs * cfg.train.horizon))
