"""Randomized dynamics for sim-to-real: per-env draws at reset, applied inside the jitted step.

Each env draws its own dynamics at every reset (``EnvConfig``'s ranges, uniform) and keeps
them in ``state.info["dynamics"]`` for the episode. Every step builds that env's
``mjx.Model`` from the shared one and the draws (``model``); under ``VecEnv``'s ``vmap`` the
changed fields become per-env, as MuJoCo Playground's ``domain_randomize`` makes them
through ``in_axes``, but drawn anew at each reset and without a recompilation or a host
loop. What is drawn:

  ground_friction   the foot-floor pairs' sliding friction (both tangent directions)
  base_payload      kg added to the base at its centre of mass; base_com_shift moves that
                    centre (m, per axis)
  link_mass_scale   a factor per robot body on its mass and inertia
  kp/kd/torque      factors on every motor's gains and torque (peak, limit and ctrlrange:
                    MuJoCo clamps ctrl to the latter)
  armature_scale    a factor on the 18 joints' armature
  hand_payload      kg added to the gripper link at its centre of mass
  action_delay      whole physics substeps before a new action's targets reach the motors
  push_speed        the size of the base-velocity kicks every ``push_interval_seconds``

The draws, normalised by fixed spreads (``SPREADS``, not by the ranges, so one value means
the same thing in every config), are ``obs["extrinsics"]``: privileged, for an encoder and
a critic, never for a deployed policy. Bodies' ``invweight0`` (constraint regularisation)
and ``subtreemass`` keep their nominal values, as in Playground; the com and the mass
matrix are recomputed from the masses at every step.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from pentapede import actuators, model
from pentapede.config import EnvConfig
from pentapede.quiet_mjx import mjx

HAND_BODY = "gripper_link"  # where the hand payload goes

# Normalisation of each draw in obs["extrinsics"]: (value - nominal) / spread.
SPREADS = {
    "ground_friction": 0.6,
    "base_payload": 10.0,  # kg
    "base_com_shift": 0.05,  # m
    "link_mass_scale": 0.1,
    "kp_scale": 0.2,
    "kd_scale": 0.2,
    "torque_scale": 0.15,
    "armature_scale": 0.2,
    "hand_payload": 0.3,  # kg
    "action_delay": 0.02,  # s
    "push_speed": 1.0,  # m/s
}
SCALARS = ("kp_scale", "kd_scale", "torque_scale", "armature_scale")

# legged_gym's noise scales in SI units (noise_scales x obs_scales undone), per privileged
# block; uniform in +- scale x EnvConfig.observation_noise.
NOISE_SCALES = {
    "base_linvel": 0.1,  # m/s
    "base_angvel": 0.2,  # rad/s
    "gravity": 0.05,
    "joint_pos": 0.01,  # rad
    "joint_vel": 1.5,  # rad/s
}


def noise_scales(blocks: tuple[tuple[str, int], ...]) -> np.ndarray:
    """The per-value noise scale [sum of widths] of the observation ``blocks`` (0 elsewhere)."""
    return np.concatenate([np.full(w, NOISE_SCALES.get(name, 0.0)) for name, w in blocks])


def add_noise(key: jax.Array, obs: jax.Array, scales: np.ndarray, level: float) -> jax.Array:
    """``obs`` [n] plus uniform noise in +- ``level * scales`` (legged_gym's rule)."""
    return obs + level * scales * jax.random.uniform(key, obs.shape, minval=-1.0, maxval=1.0)


@dataclasses.dataclass(frozen=True)
class DynamicsRandomization:
    """The ids and nominal values an env needs to draw and apply its dynamics (static)."""

    config: EnvConfig
    substep_s: float  # the model's timestep
    nominal_friction: float
    floor_pairs: np.ndarray  # the foot-floor contact pairs
    robot_bodies: np.ndarray  # bodies under the base (world, ball and trees excluded)
    base: int
    hand: int
    delay_substeps: tuple[int, int]  # the action_delay range in whole substeps
    push_interval: int  # control steps between kicks

    @classmethod
    def from_model(cls, config: EnvConfig, m: mujoco.MjModel, substeps: int):
        base = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "base")
        floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, model.FLOOR_GEOM)
        pairs = np.flatnonzero((m.pair_geom1 == floor) | (m.pair_geom2 == floor))
        if pairs.size == 0 or not np.allclose(m.pair_friction[pairs, :2], m.pair_friction[0, 0]):
            raise ValueError("pentapede.xml: the floor's pairs must share one sliding friction")
        lo, hi = (t / m.opt.timestep for t in config.action_delay)
        delay = (int(np.ceil(lo - 1e-6)), int(np.floor(hi + 1e-6)))
        if delay[0] > delay[1]:
            raise ValueError(
                f"EnvConfig: action_delay {config.action_delay} holds no whole substep of "
                f"{m.opt.timestep} s"
            )
        interval = int(round(config.push_interval_seconds / config.ctrl_dt))
        return cls(
            config=config,
            substep_s=float(m.opt.timestep),
            nominal_friction=float(m.pair_friction[pairs[0], 0]),
            floor_pairs=pairs,
            robot_bodies=np.flatnonzero(m.body_rootid == base),
            base=base,
            hand=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, HAND_BODY),
            delay_substeps=(min(delay[0], substeps), min(delay[1], substeps)),
            push_interval=max(interval, 1),
        )

    # ------------------------------------------------------------------ draws
    def ranges(self) -> dict[str, tuple[float, float]]:
        """Each draw's (low, high), the friction's None filled with the model's value."""
        cfg = self.config
        friction = cfg.ground_friction or (self.nominal_friction,) * 2
        out = {"ground_friction": tuple(friction)}
        for name in ("base_payload", "link_mass_scale", *SCALARS, "hand_payload", "push_speed"):
            out[name] = tuple(getattr(cfg, name))
        return out

    def draw(self, key: jax.Array) -> dict[str, jax.Array]:
        """One env's dynamics, uniform in the config's ranges (``action_delay`` in substeps)."""
        ranges = self.ranges()
        names = (*ranges, "base_com_shift", "action_delay")
        keys = dict(zip(names, jax.random.split(key, len(names)), strict=True))
        shapes = {"link_mass_scale": (self.robot_bodies.size,)}
        out = {
            name: jax.random.uniform(keys[name], shapes.get(name, ()), minval=lo, maxval=hi)
            for name, (lo, hi) in ranges.items()
        }
        shift = self.config.base_com_shift
        out["base_com_shift"] = jax.random.uniform(
            keys["base_com_shift"], (3,), minval=-shift, maxval=shift
        )
        lo, hi = self.delay_substeps
        out["action_delay"] = jax.random.randint(keys["action_delay"], (), lo, hi + 1)
        return out

    def nominal(self) -> dict[str, jax.Array]:
        """The model's own dynamics, in the layout of ``draw`` (a robustness cell's start)."""
        ones = {name: jnp.ones(()) for name in SCALARS}
        return {
            "ground_friction": jnp.asarray(self.nominal_friction, jnp.float32),  # strong-typed
            "base_payload": jnp.zeros(()),
            "link_mass_scale": jnp.ones(self.robot_bodies.size),
            **ones,
            "hand_payload": jnp.zeros(()),
            "push_speed": jnp.zeros(()),
            "base_com_shift": jnp.zeros(3),
            "action_delay": jnp.zeros((), jnp.int32),
        }

    def extrinsics(self, dyn: dict[str, jax.Array]) -> jax.Array:
        """The draws normalised by ``SPREADS``: [size] (0 at the model's own dynamics)."""
        nominal = self.nominal()
        values = {**dyn, "action_delay": dyn["action_delay"] * self.substep_s}
        nominal["action_delay"] = jnp.zeros(())
        return jnp.concatenate(
            [jnp.ravel((values[k] - nominal[k]) / SPREADS[k]) for k in self.extrinsics_layout()]
        ).astype(jnp.float32)

    def extrinsics_layout(self) -> dict[str, int]:
        """Name -> width of each block of ``obs["extrinsics"]``, in order."""
        widths = {"base_com_shift": 3, "link_mass_scale": self.robot_bodies.size}
        return {name: widths.get(name, 1) for name in SPREADS}

    @property
    def extrinsics_size(self) -> int:
        return sum(self.extrinsics_layout().values())

    # ------------------------------------------------------------ the physics
    def model(self, m: mjx.Model, dyn: dict[str, jax.Array]) -> mjx.Model:
        """The shared model with one env's draws (per-env fields under ``vmap``)."""
        bodies, dofs = self.robot_bodies, np.arange(6, m.nv)
        scale = dyn["link_mass_scale"]
        mass = m.body_mass.at[bodies].multiply(scale)
        mass = mass.at[self.base].add(dyn["base_payload"]).at[self.hand].add(dyn["hand_payload"])
        inertia = m.body_inertia.at[bodies].multiply(scale[:, None])
        friction = m.pair_friction.at[self.floor_pairs, :2].set(dyn["ground_friction"])
        return m.replace(
            body_mass=mass,
            body_inertia=inertia,
            body_ipos=m.body_ipos.at[self.base].add(dyn["base_com_shift"]),
            pair_friction=friction,
            dof_armature=m.dof_armature.at[dofs].multiply(dyn["armature_scale"]),
            actuator_ctrlrange=m.actuator_ctrlrange * dyn["torque_scale"],
        )

    @staticmethod
    def motors(motors: actuators.Motors, dyn: dict[str, jax.Array]) -> actuators.Motors:
        """The motors with one env's gain and torque factors."""
        torque = dyn["torque_scale"]
        return dataclasses.replace(
            motors,
            kp=motors.kp * dyn["kp_scale"],
            kd=motors.kd * dyn["kd_scale"],
            peak=motors.peak * torque,
            limit=motors.limit * torque,
        )

    @property
    def pushes(self) -> bool:
        """Whether any env can be kicked (the push code is traced only then)."""
        return self.config.push_speed[1] > 0

    def push(self, data: mjx.Data, dyn: dict, step: jax.Array, key: jax.Array) -> mjx.Data:
        """Kick the base's horizontal velocity by ``push_speed`` in a random direction when
        ``step`` (the control step just simulated, from 1) is a multiple of the interval."""
        angle = jax.random.uniform(key, (), maxval=2 * jnp.pi)
        kick = dyn["push_speed"] * jnp.stack([jnp.cos(angle), jnp.sin(angle)])
        due = (step % self.push_interval) == 0
        return data.replace(qvel=data.qvel.at[0:2].add(jnp.where(due, kick, 0.0)))


def fix_dynamics(state, randomization: DynamicsRandomization, dyn: dict):
    """A (batched) first ``state`` with its dynamics replaced by ``dyn`` (same layout, [B, ...]
    leaves): ``info["dynamics"]`` and ``obs["extrinsics"]`` (also in ``final_obs``). For
    evaluations on chosen dynamics (``scripts/robustness.py``)."""
    extrinsics = jax.vmap(randomization.extrinsics)(dyn)
    obs = {**state.obs, "extrinsics": extrinsics}
    final = {**state.info["final_obs"], "extrinsics": extrinsics}
    return state.replace(obs=obs, info={**state.info, "dynamics": dyn, "final_obs": final})
