"""The task's configuration: a frozen dataclass, validated on construction.

Figures follow ``SPEC.md`` (the report's eq. 1-3); every field is a variant the
report compares or one of its future-work items.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Callable

REWARDS = ("eq2", "eq3")
ACTION_MODES = ("absolute", "offset")

# The penalty scales (each a reward term of pentapede.rewards when > 0).
PENALTY_SCALES = (
    "tree_contact_scale",
    "tree_proximity_scale",
    "arm_hit_scale",
    "action_rate_scale",
    "power_scale",
    "joint_speed_scale",
    "orientation_scale",
    "base_height_scale",
)

# Per-reward defaults of (s_dir, s_pos) from the report.
REWARD_SCALES = {"eq2": (0.005, 2.0), "eq3": (1.0, 5.0)}


def requirement(owner: str) -> Callable[[bool, str], None]:
    """A config's check: ``need(ok, message)`` raises ``ValueError("owner: message")`` unless ok."""

    def need(ok: bool, message: str) -> None:
        if not ok:
            raise ValueError(f"{owner}: {message}")

    return need


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Everything that defines one variant of the ball-tracking task."""

    obstacles: bool = True
    """Place the 10 trees (re-drawn at each reset); False removes them and their contacts."""
    moving_ball: bool = True
    """Move the ball towards random targets; False keeps it still (the report's phase 1)."""
    ball_speed: float = 0.5
    """Ball speed towards its target, m/s."""
    fixed_camera: bool = False
    """Lock the arm at its home pose (camera looking ahead); only the legs act."""
    occlusion: bool = False
    """A tree between the camera and the ball hides it (alpha = 0). Beyond the report."""
    reward: str = "eq2"
    """``eq2`` (the report's default) or ``eq3`` (its obstacle-free runs)."""
    s_dir: float | None = None
    """Scale of the camera-direction term; None takes the reward's default (0.005 / 1)."""
    s_pos: float | None = None
    """Scale of the XY-position term; None takes the reward's default (2 / 5)."""
    eq3_a: float = 0.5
    """Eq. 3's direction width ``a``."""
    eq3_b: float = 0.1
    """Eq. 3's position width ``b``, m^2."""
    tree_contact_scale: float = 0.0
    """Penalty per step in which any robot part touches a tree in any substep."""
    tree_proximity_scale: float = 0.0
    """Penalty per step of ``1 - clearance / tree_margin`` for the trunk nearest the base or
    a shank (0 beyond the margin, 1 at contact): a gradient before the contact."""
    tree_margin: float = 0.3
    """Clearance from a trunk under which ``tree_proximity_scale`` charges, m."""
    approach_scale: float = 0.0
    """Reward per m/s at which the base closes in on the ball (XY) over a step (a potential
    difference: an episode's sum is the net distance closed, times the scale / ctrl_dt)."""
    tree_contact_ends_episode: bool = False
    """A robot-tree contact ends the episode as a failure."""
    arm_hit_scale: float = 0.0
    """Penalty per step in which the arm or camera overlaps a tree, the floor, the trunk or
    a leg (they have no contacts in the physics: pentapede.collisions)."""
    arm_hit_ends_episode: bool = True
    """An arm or camera hit ends the episode as a failure: the real arm could not pass
    through, so what follows would be an impossible state."""
    action_rate_scale: float = 0.0
    """Penalty per unit of |a_t - a_{t-1}|^2 (actions in [-1, 1], summed over 18 joints)."""
    power_scale: float = 0.0
    """Penalty per W of the legs' mechanical power sum |torque * speed| (substep mean)."""
    joint_speed_scale: float = 0.0
    """Penalty per rad/s by which each leg joint exceeds ``soft_joint_speed`` (summed)."""
    joint_speed_cap: float = 1.0
    """Most a leg joint's excess speed counts in ``joint_speed``, rad/s (legged_gym's
    ``dof_vel_limits`` clips at 1): one joint swung fast, by noise or a fall, cannot
    outweigh the task."""
    soft_joint_speed: float = 6.75
    """Leg joint speed above which ``joint_speed_scale`` charges, rad/s (0.9 x ANYdrive's
    7.5 rad/s no-load speed)."""
    orientation_scale: float = 0.0
    """Penalty per unit of |projected gravity_xy|^2 (sin^2 of the base's tilt)."""
    base_height_scale: float = 0.0
    """Penalty per m^2 of (base height - ``base_height_target``)^2."""
    base_height_target: float = 0.52
    """Base height the ``base_height`` term pulls towards, m (the stand settles at 0.54)."""
    alive_scale: float = 0.0
    """Reward per step of an episode that goes on (no failure on that step): with the
    ball out of view the task pays nothing, so without it the penalties there are all
    clipped away and a failure costs nothing."""
    only_positive_rewards: bool = True
    """Clip the step's reward (and each advantage-mixing stream) at 0, as legged_gym does, so
    that penalties never make ending an episode pay. A no-op without penalties."""
    action_mode: str = "absolute"
    """``absolute`` joint targets (the report) or ``offset`` from the home pose."""
    fov_deg: float = 80.0
    """Full cone angle of the camera's field of view, degrees (eq. 1)."""
    arena_half: float = 4.0
    """Ball start/targets and trees are drawn in a square of this half-width around the start, m."""
    ball_z_range: tuple[float, float] = (0.5, 2.0)
    """Ball height range, m."""
    max_target_distance: float = 4.0
    """A new ball target is clipped to at most this far from the ball, m."""
    tree_spacing: float = 1.0
    """Minimum distance between tree centres, m."""
    tree_clearance: float = 1.0
    """Minimum distance of a tree centre from the robot's start, m."""
    ctrl_dt: float = 0.02
    """Policy period, s (50 Hz); the physics runs ``ctrl_dt / timestep`` substeps."""
    episode_seconds: float = 20.0
    """Time limit, s; reaching it truncates (not a failure)."""
    max_tilt_deg: float = 60.0
    """The robot has fallen when its base tilts more than this from upright, degrees."""
    history_length: int = 1
    """Steps of privileged observation stacked in ``obs["privileged_history"]`` (1: none)."""
    max_joint_speed: float = 100.0
    """Any |qvel| above this (rad/s or m/s) counts as exploded physics: the env is reset."""

    # Sim-to-real (pentapede.dynamics_randomization). Each range is (low, high), drawn
    # uniformly per env at every reset and fixed for the episode; the defaults are zero-width
    # at the model's own values.
    randomize_dynamics: bool = False
    """Draw the ranges below per env at each reset, apply them to the physics and write the
    draws, normalised, in obs["extrinsics"]. False: the model's own dynamics, and every
    range must keep its default."""
    ground_friction: tuple[float, float] | None = None
    """Foot-floor sliding friction coefficient; None: the model's own (0.9), fixed."""
    base_payload: tuple[float, float] = (0.0, 0.0)
    """Mass added to the base at its centre of mass, kg."""
    base_com_shift: float = 0.0
    """Largest shift of the base's centre of mass along each axis (uniform in +-), m."""
    link_mass_scale: tuple[float, float] = (1.0, 1.0)
    """Factor on each robot body's mass and inertia, drawn per body."""
    kp_scale: tuple[float, float] = (1.0, 1.0)
    """Factor on every motor's kp (one per env)."""
    kd_scale: tuple[float, float] = (1.0, 1.0)
    """Factor on every motor's kd, which is the joints' damping (they have no passive one)."""
    torque_scale: tuple[float, float] = (1.0, 1.0)
    """Factor on every motor's torque: its peak, its continuous limit and the ctrlrange."""
    armature_scale: tuple[float, float] = (1.0, 1.0)
    """Factor on the 18 joints' armature (reflected rotor inertia)."""
    hand_payload: tuple[float, float] = (0.0, 0.0)
    """Mass added to the gripper link at its centre of mass, kg."""
    action_delay: tuple[float, float] = (0.0, 0.0)
    """Delay before a new action's targets reach the motors, s, drawn in whole physics
    substeps (at most one control period); until then the previous targets hold."""
    push_speed: tuple[float, float] = (0.0, 0.0)
    """Size of the horizontal base-velocity kicks, m/s (one size per episode, a random
    direction per kick)."""
    push_interval_seconds: float = 5.0
    """Time between kicks, s (at 5 s, 10 s, ... of an episode)."""
    observation_noise: float = 0.0
    """Uniform noise on the proprioceptive observations, as a multiple of legged_gym's
    scales (1.0: legged_gym's noise_level 1); the ball and tree blocks stay exact."""
    proprio_history_length: int = 0
    """Steps of proprioception (``pentapede.observations.PROPRIO_BLOCKS``, 60 privileged values:
    previous action, base angular velocity, gravity, joints; not the base's linear velocity,
    which no sensor measures) in obs["proprio_history"], newest first (0: none)."""

    def __post_init__(self):
        need = requirement("EnvConfig")
        for f in dataclasses.fields(self):  # inf or nan would overflow or poison the steps
            value = getattr(self, f.name)
            values = value if isinstance(value, tuple) else (value,)
            finite = all(
                math.isfinite(v) for v in values if isinstance(v, float | int) and v is not None
            )
            need(finite, f"{f.name} must be finite, got {value}")
        need(self.reward in REWARDS, f"reward must be one of {REWARDS}, got {self.reward!r}")
        need(
            self.action_mode in ACTION_MODES,
            f"action_mode must be one of {ACTION_MODES}, got {self.action_mode!r}",
        )
        need(self.ball_speed >= 0, f"ball_speed must be >= 0 m/s, got {self.ball_speed}")
        need(0 < self.fov_deg < 180, f"fov_deg must be in (0, 180), got {self.fov_deg}")
        need(self.arena_half > 0, f"arena_half must be > 0 m, got {self.arena_half}")
        lo, hi = self.ball_z_range
        need(0 <= lo <= hi, f"ball_z_range must be 0 <= low <= high, got {self.ball_z_range}")
        need(
            self.max_target_distance > 0,
            f"max_target_distance must be > 0 m, got {self.max_target_distance}",
        )
        need(self.tree_spacing >= 0, f"tree_spacing must be >= 0 m, got {self.tree_spacing}")
        need(self.tree_clearance >= 0, f"tree_clearance must be >= 0 m, got {self.tree_clearance}")
        # 10 discs of diameter `tree_spacing` must fit comfortably in the arena.
        free_area = (2 * self.arena_half) ** 2 - math.pi * self.tree_clearance**2
        need(
            free_area > 10 * 4 * self.tree_spacing**2,
            f"trees cannot be placed: arena_half {self.arena_half} too small for tree_spacing "
            f"{self.tree_spacing} and tree_clearance {self.tree_clearance}",
        )
        need(self.ctrl_dt > 0, f"ctrl_dt must be > 0 s, got {self.ctrl_dt}")
        need(
            self.episode_seconds >= self.ctrl_dt,
            f"episode_seconds must be >= ctrl_dt ({self.ctrl_dt} s), got {self.episode_seconds}",
        )
        need(
            0 < self.max_tilt_deg <= 180,
            f"max_tilt_deg must be in (0, 180], got {self.max_tilt_deg}",
        )
        need(self.history_length >= 1, f"history_length must be >= 1, got {self.history_length}")
        need(self.max_joint_speed > 0, f"max_joint_speed must be > 0, got {self.max_joint_speed}")
        for name in ("s_dir", "s_pos"):
            value = getattr(self, name)
            need(value is None or value >= 0, f"{name} must be >= 0 or None, got {value}")
        need(self.eq3_a > 0 and self.eq3_b > 0, "eq3_a and eq3_b must be > 0")
        for name in PENALTY_SCALES:
            value = getattr(self, name)
            need(value >= 0, f"{name} must be >= 0 (it is a penalty), got {value}")
        need(self.soft_joint_speed > 0, "soft_joint_speed must be > 0 rad/s")
        need(
            self.joint_speed_cap > 0,
            f"joint_speed_cap must be > 0 rad/s, got {self.joint_speed_cap}",
        )
        need(self.alive_scale >= 0, f"alive_scale must be >= 0, got {self.alive_scale}")
        need(self.approach_scale >= 0, f"approach_scale must be >= 0, got {self.approach_scale}")
        need(self.tree_margin > 0, f"tree_margin must be > 0 m, got {self.tree_margin}")
        need(self.base_height_target > 0, "base_height_target must be > 0 m")
        _check_sim_to_real(self, need)

    @property
    def scales(self) -> tuple[float, float]:
        """(s_dir, s_pos) after filling the reward's defaults."""
        d_dir, d_pos = REWARD_SCALES[self.reward]
        return (
            d_dir if self.s_dir is None else self.s_dir,
            d_pos if self.s_pos is None else self.s_pos,
        )

    @property
    def episode_steps(self) -> int:
        return int(round(self.episode_seconds / self.ctrl_dt))


# The randomized ranges and their defaults (zero-width, the model's own dynamics).
DYNAMICS_RANGES = {
    "ground_friction": None,
    "base_payload": (0.0, 0.0),
    "base_com_shift": 0.0,
    "link_mass_scale": (1.0, 1.0),
    "kp_scale": (1.0, 1.0),
    "kd_scale": (1.0, 1.0),
    "torque_scale": (1.0, 1.0),
    "armature_scale": (1.0, 1.0),
    "hand_payload": (0.0, 0.0),
    "action_delay": (0.0, 0.0),
    "push_speed": (0.0, 0.0),
}


def _check_sim_to_real(cfg: EnvConfig, need: Callable[[bool, str], None]) -> None:
    """The sim-to-real fields' checks (EnvConfig.__post_init__)."""
    changed = [k for k, v in DYNAMICS_RANGES.items() if getattr(cfg, k) != v]
    need(
        cfg.randomize_dynamics or not changed,
        f"{', '.join(changed)} set but randomize_dynamics is false; set it to true",
    )
    for name, default in DYNAMICS_RANGES.items():
        value = getattr(cfg, name)
        if not isinstance(default, tuple) and name != "ground_friction":
            continue
        if value is None:
            continue
        ok = len(value) == 2 and value[0] <= value[1]
        need(ok, f"{name} must be (low, high) with low <= high, got {value}")
        positive = name == "ground_friction" or name.endswith("_scale")
        floor_ok = value[0] > 0 if positive else value[0] >= 0
        need(floor_ok, f"{name} must be {'> 0' if positive else '>= 0'}, got {value}")
    need(cfg.base_com_shift >= 0, f"base_com_shift must be >= 0 m, got {cfg.base_com_shift}")
    need(
        cfg.action_delay[1] <= cfg.ctrl_dt + 1e-9,
        f"action_delay must be at most one control period ({cfg.ctrl_dt} s), got "
        f"{cfg.action_delay}",
    )
    need(
        cfg.push_interval_seconds > 0,
        f"push_interval_seconds must be > 0 s, got {cfg.push_interval_seconds}",
    )
    need(cfg.observation_noise >= 0, f"observation_noise must be >= 0, got {cfg.observation_noise}")
    need(
        cfg.proprio_history_length >= 0,
        f"proprio_history_length must be >= 0, got {cfg.proprio_history_length}",
    )


def parse_overrides(items: list[str]) -> dict:
    """``["obstacles=false", "ball_speed=1"]`` -> ``{"obstacles": False, "ball_speed": 1.0}``.

    Each value is read as its field's type; an unknown name or unreadable value raises
    ValueError naming it.
    """
    types = {f.name: f.type for f in dataclasses.fields(EnvConfig)}
    out = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep:
            raise ValueError(f"env override {item!r} must be NAME=VALUE")
        if name not in types:
            close = difflib.get_close_matches(name, list(types), n=3)
            hint = f"did you mean {', '.join(close)}?" if close else "see pentapede/config.py"
            raise ValueError(f"env override {item!r}: no EnvConfig field {name!r}; {hint}")
        kind, low = types[name], text.strip().lower()
        try:
            if kind == "bool":
                if low not in ("true", "false", "1", "0"):
                    raise ValueError("not a bool")
                out[name] = low in ("true", "1")
            elif kind == "int":
                number = float(text)
                if not number.is_integer():
                    raise ValueError("not a whole number")
                out[name] = int(number)
            elif kind in ("float", "float | None"):
                out[name] = None if low == "none" else float(text)
            elif kind.startswith("tuple"):
                if low == "none" and kind.endswith("None"):
                    out[name] = None
                else:
                    out[name] = tuple(float(x) for x in text.strip("()[] ").split(","))
            else:
                out[name] = text
        except ValueError:
            raise ValueError(f"env override {item!r}: {text!r} is not a {kind}") from None
    return out


def make_config(**overrides) -> EnvConfig:
    """A fresh config with ``overrides``; unknown names are rejected with the valid ones."""
    fields = {f.name for f in dataclasses.fields(EnvConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"EnvConfig: unknown field(s) {unknown}; valid: {sorted(fields)}")
    for name in ("ball_z_range", *DYNAMICS_RANGES):
        if isinstance(overrides.get(name), list):  # from a JSON config
            overrides[name] = tuple(overrides[name])
    return EnvConfig(**overrides)
