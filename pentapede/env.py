"""The ball-tracking task as a pure, jittable MJX env: ``reset(key)`` and ``step(state, action)``.

One env per call; ``pentapede.vec_env.VecEnv`` batches and auto-resets. Static work
(ids, scales, the start state) is done once in ``__init__``; everything that changes
within an episode lives in ``State.info``.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from pentapede import actuators, geometry, model, rewards
from pentapede import dynamics_randomization as dr
from pentapede.collisions import GeometricContacts
from pentapede.config import EnvConfig, make_config
from pentapede.control_period import FAR, SIMULATION_SIGNALS, ControlPeriod
from pentapede.observations import (
    BALL_SIZE,
    PRIVILEGED_BLOCKS,
    PRIVILEGED_SIZE,
    PROPRIO,
    WITHOUT_LINVEL,
)
from pentapede.quiet_mjx import mjx

# Every key of a reset, and of a step, is one index of one split of its parent. JAX's
# threefry gives split(k, n)[i] == fold_in(k, i) for every n, so a longer split keeps the
# first keys as they were (the default env's draws did not move when the sim-to-real keys
# came) and no key can meet another, as a fold_in "salt" would meet a split index.
RESET_KEYS = ("rng", "ball", "target", "trees", "dynamics", "noise")
STEP_KEYS = ("rng", "target", "noise", "push")

# Action scale per joint: legs to [-pi/2, pi/2]; arm per SPEC.md.
LEG_SCALE = math.pi / 2
ARM_SCALE = (math.pi, 1.0, 1.0, math.pi, 1.0, 1.0)


@struct.dataclass
class State:
    """One env's state. ``obs``, ``metrics`` and ``info`` are dicts of arrays."""

    data: mjx.Data
    obs: dict
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict


def _strong(tree):
    """Strip weak types (``mjx.put_data`` leaves some) so a fed-back state does not recompile."""
    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), tree)


class PentapedeEnv:
    """ANYmal C + WidowX-250s tracking a red ball among trees (SPEC.md)."""

    def __init__(self, config: EnvConfig):
        self.config = config
        self.mj_model = model.load_model(obstacles=config.obstacles)
        # This process's own device: in a multi-process run jax.devices()[0] (MJX's
        # default) belongs to process 0.
        self.device = jax.local_devices()[0]
        self.mjx_model = mjx.put_model(self.mj_model, device=self.device)
        m = self.mj_model

        substeps = config.ctrl_dt / m.opt.timestep
        if abs(substeps - round(substeps)) > 1e-6:
            raise ValueError(
                f"EnvConfig: ctrl_dt {config.ctrl_dt} s is not a multiple of the model's "
                f"timestep {m.opt.timestep} s"
            )
        self.substeps = int(round(substeps))

        def body(name):
            return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)

        def geom(name):
            return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)

        self._base = body("base")
        self._cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, model.CAMERA)
        self._ball_mocap = int(m.body_mocapid[body("ball")])
        tree_bodies = [body(f"tree_{i}") for i in range(model.NUM_TREES)]
        self._tree_mocap = np.array([m.body_mocapid[b] for b in tree_bodies])
        self._tree_geoms = np.array([geom(f"tree_{i}") for i in range(model.NUM_TREES)])
        self._fall_geoms = np.array([geom(g) for g in model.FALL_GEOMS])
        self._fall_half, self._fall_radius = model.fall_shapes(m, self._fall_geoms)

        # Tree capsule axis relative to its body (vertical): for the line-of-sight test.
        g0 = self._tree_geoms[0]
        half = m.geom_size[g0][1]
        centre = m.geom_pos[g0]
        self._tree_axis = (
            centre - np.array([0.0, 0.0, half]),
            centre + np.array([0.0, 0.0, half]),
        )
        self._tree_radius = float(m.geom_size[g0][0])

        joint_qpos = [m.jnt_qposadr[m.joint(j).id] for j in model.JOINTS]
        joint_dof = [m.jnt_dofadr[m.joint(j).id] for j in model.JOINTS]
        if joint_qpos != list(range(7, 25)) or joint_dof != list(range(6, 24)):
            raise ValueError("pentapede.xml: joints must follow the free joint in JOINTS order")
        actuated = [m.actuator_trnid[i][0] for i in range(m.nu)]
        if actuated != [m.joint(j).id for j in model.JOINTS]:
            raise ValueError("pentapede.xml: actuators must drive JOINTS in order")
        self.motors = actuators.from_model(m)
        self.collisions = GeometricContacts(m, obstacles=config.obstacles)

        self.home_targets = jnp.asarray(model.home_targets(m), dtype=jnp.float32)
        self._action_scale = jnp.asarray((LEG_SCALE,) * 12 + ARM_SCALE, dtype=jnp.float32)
        self.action_size = m.nu
        self.action_groups = {"leg": np.arange(12), "arm": np.arange(12, 18)}
        mask = np.ones(self.action_size, np.float32)
        if config.fixed_camera:
            mask[12:] = 0.0
        self.action_mask = mask

        data = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, data, m.keyframe(model.HOME_KEY).id)
        mujoco.mj_forward(m, data)
        self._init_data = _strong(mjx.put_data(m, data, device=self.device))
        # The floor plane for ground_clearance: a point of it and its normal (world-fixed).
        floor = geom(model.FLOOR_GEOM)
        if m.geom_type[floor] != mujoco.mjtGeom.mjGEOM_PLANE or m.geom_bodyid[floor] != 0:
            raise ValueError("pentapede.xml: the floor must be a plane fixed in the world")
        self._floor_origin = np.array(data.geom_xpos[floor])
        self._floor_normal = np.array(data.geom_xmat[floor].reshape(3, 3)[:, 2])
        self._parked_mocap = jnp.asarray(data.mocap_pos, dtype=jnp.float32)
        self._cos_half_fov = math.cos(math.radians(config.fov_deg) / 2)
        self._cos_max_tilt = math.cos(math.radians(config.max_tilt_deg))

        self.observation_sizes = {
            "privileged": PRIVILEGED_SIZE,
            "state": PRIVILEGED_SIZE - BALL_SIZE,
        }
        if config.history_length > 1:
            self.observation_sizes["privileged_history"] = PRIVILEGED_SIZE * config.history_length
        # Sim-to-real (pentapede.dynamics_randomization): None without randomized dynamics.
        self.randomization = None
        if config.randomize_dynamics:
            self.randomization = dr.DynamicsRandomization.from_model(config, m, self.substeps)
            self.observation_sizes["extrinsics"] = self.randomization.extrinsics_size
        # simulate(data, targets, dynamics, prev_targets): one control period's physics
        self.simulate = ControlPeriod(
            self.mjx_model,
            self.motors,
            self.substeps,
            self._tree_geoms,
            self.collisions,
            self.randomization,
            self.home_targets[12:] if config.fixed_camera else None,
        )
        self._noise_scales = dr.noise_scales(PRIVILEGED_BLOCKS)
        # the critic's privileged observation, without the noise (the actor's and phi's alone)
        self._exact = config.observation_noise > 0 or config.randomize_dynamics
        if self._exact:
            self.observation_sizes["privileged_exact"] = PRIVILEGED_SIZE
        if config.proprio_history_length > 0:
            self.observation_sizes["proprio_history"] = PROPRIO.size * config.proprio_history_length
            self.observation_sizes["privileged_without_linvel"] = WITHOUT_LINVEL.size

    # ------------------------------------------------------------------ reset
    def reset(self, key: jax.Array) -> State:
        """A fresh episode: the robot at ``home``, a new ball, target and forest."""
        cfg = self.config
        key, key_ball, key_target, key_trees, key_dynamics, key_noise = jax.random.split(
            key, len(RESET_KEYS)
        )
        ball = geometry.sample_ball_position(key_ball, cfg.arena_half, cfg.ball_z_range)
        target = self._draw_target(key_target, ball)
        mocap = self._parked_mocap.at[self._ball_mocap].set(ball)
        if cfg.obstacles:
            trees_xy = geometry.sample_trees(
                key_trees, model.NUM_TREES, cfg.arena_half, cfg.tree_spacing, cfg.tree_clearance
            )
            mocap = mocap.at[self._tree_mocap, :2].set(trees_xy)
        data = self._init_data.replace(mocap_pos=mocap)

        prev_action = jnp.zeros(self.action_size)
        obs, aux = self._observe(data, prev_action)
        dynamics = None
        if self.randomization is not None:
            dynamics = self.randomization.draw(key_dynamics)
        obs = self._sim_to_real_obs(obs, key_noise, dynamics)
        info = {
            "rng": key,
            "step": jnp.zeros((), jnp.int32),
            "ball_target": target,
            "prev_action": prev_action,
            "episode_return": jnp.zeros(()),
            "truncation": jnp.zeros(()),
            "reward_leg": jnp.zeros(()),
            "reward_arm": jnp.zeros(()),
            "final_obs": obs,
            "penalty_weight": jnp.ones(()),  # the trainer's penalty ramp sets it (rewards.py)
            # each term's scale, in the state so that one program serves runs that differ
            # in them (teacher/population.py sets them; VecEnv keeps them at a reset)
            "reward_scales": {
                k: jnp.asarray(v, jnp.float32) for k, v in rewards.scales(cfg).items()
            },
        }
        if dynamics is not None:
            info["dynamics"] = dynamics
        if cfg.history_length > 1:
            info["history"] = jnp.tile(obs["privileged"], (cfg.history_length, 1))
            obs = {**obs, "privileged_history": info["history"].reshape(-1)}
            info["final_obs"] = obs
        zero = jnp.zeros(())
        terms = {k: zero for k in rewards.term_names(cfg)}
        far = jnp.full((), FAR, jnp.float32)  # not weakly typed: the step's type, one program
        sim = {k: zero for k in SIMULATION_SIGNALS} | {"tree_clearance": far}
        metrics = self._metrics(aux, terms, sim, prev_action, prev_action, zero, zero, zero)
        metrics["reward_clipped"] = zero
        metrics["episode/return"] = zero
        metrics["episode/length"] = zero
        return State(data, obs, zero, zero, metrics, info)

    # ------------------------------------------------------------------- step
    def joint_targets(self, action: jax.Array) -> jax.Array:
        """Joint targets [18] (rad) of a clipped, masked action: scaled, offset from home in
        ``offset`` mode, the arm held at home with ``fixed_camera``."""
        targets = action * self._action_scale
        if self.config.action_mode == "offset":
            targets = targets + self.home_targets
        if self.config.fixed_camera:
            targets = targets.at[12:].set(self.home_targets[12:])
        return targets

    def step(self, state: State, action: jax.Array) -> State:
        """Apply ``action`` [18] for ``ctrl_dt``, move the ball, observe and score."""
        cfg = self.config
        action = jnp.clip(action, -1.0, 1.0) * self.action_mask
        key, key_target, key_noise, key_push = jax.random.split(state.info["rng"], len(STEP_KEYS))
        dynamics = state.info.get("dynamics")
        # what the motors were holding: at an episode's first step the stand (the reset's
        # prev_action 0 is the stand only in offset mode; in absolute mode it is 0 rad)
        first = state.info["step"] == 0
        prev_targets = jnp.where(
            first, self.home_targets, self.joint_targets(state.info["prev_action"])
        )
        data, sim = self.simulate(state.data, self.joint_targets(action), dynamics, prev_targets)
        if dynamics is not None and self.randomization.pushes:
            data = self.randomization.push(data, dynamics, state.info["step"] + 1, key_push)

        # Exploded physics: restart this env's robot from `home`; the episode ends.
        qpos, qvel = data.qpos, data.qvel
        exploded = ~(jnp.all(jnp.isfinite(qpos)) & jnp.all(jnp.isfinite(qvel)))
        exploded = exploded | jnp.any(jnp.abs(qvel) > cfg.max_joint_speed)
        data = data.where(exploded, self._init_data.replace(mocap_pos=data.mocap_pos))
        sim = {k: jnp.where(exploded, 0.0, v) for k, v in sim.items()}

        data, target = self._move_ball(data, state.info["ball_target"], key_target)

        obs, aux = self._observe(data, action)
        obs = self._sim_to_real_obs(obs, key_noise, dynamics, state.obs)
        ground_hit = jnp.any(self.ground_clearance(data) < 0)
        tipped = aux["up_z"] < self._cos_max_tilt
        fell = (ground_hit | tipped) & ~exploded
        failed = fell | exploded
        if cfg.arm_hit_ends_episode:
            failed = failed | (sim["arm_hit"] > 0)
        if cfg.tree_contact_ends_episode:
            failed = failed | (sim["tree_touch"] > 0)

        where = self.layout(state.data)  # the last step's pose: how far the ball was
        signals = {
            **aux,
            "last_xy": jnp.linalg.norm(where["ball"][:2] - where["base"][:2]),
            "tree_clearance": sim["tree_clearance"],
            "tree_touch": sim["tree_touch"],
            "arm_hit": sim["arm_hit"],
            "action": action,
            "prev_action": state.info["prev_action"],
            "leg_power": sim["leg_power"],
            "leg_speed": jnp.abs(data.qvel[6:18]),
            "failed": failed.astype(jnp.float32),
        }
        terms = rewards.reward_terms(
            cfg, signals, state.info["penalty_weight"], state.info["reward_scales"]
        )
        terms = {k: jnp.where(exploded, 0.0, v) for k, v in terms.items()}
        reward, reward_leg, reward_arm, clipped = rewards.combine(cfg, terms)

        step = state.info["step"] + 1
        truncated = (step >= cfg.episode_steps) & ~failed
        done = (failed | truncated).astype(jnp.float32)

        info = {
            **state.info,
            "rng": key,
            "step": step,
            "ball_target": target,
            "prev_action": action,
            "episode_return": state.info["episode_return"] + reward,
            "truncation": truncated.astype(jnp.float32),
            "reward_leg": reward_leg,
            "reward_arm": reward_arm,
        }
        if cfg.history_length > 1:
            history = jnp.concatenate([obs["privileged"][None], state.info["history"][:-1]])
            info["history"] = history
            obs = {**obs, "privileged_history": history.reshape(-1)}
        info["final_obs"] = obs

        metrics = self._metrics(
            aux,
            terms,
            sim,
            action,
            state.info["prev_action"],
            fell.astype(jnp.float32),
            exploded.astype(jnp.float32),
            jnp.max(jnp.abs(data.qvel[6:18])),
        )
        metrics["reward_clipped"] = clipped
        metrics["episode/return"] = info["episode_return"]
        metrics["episode/length"] = step.astype(jnp.float32)
        return State(data, obs, reward, done, metrics, info)

    # ---------------------------------------------------------------- helpers
    def _sim_to_real_obs(self, obs: dict, key: jax.Array, dynamics, previous=None) -> dict:
        """``obs`` with what the sim-to-real fields add, each only where the config asks:
        observation noise on the proprioceptive blocks (``privileged_exact`` keeps the
        exact values for the critic, with randomized dynamics or noise),
        ``extrinsics`` (the normalised draws)
        and, with a history, ``proprio_history`` [L * 60] (the noisy proprioception, newest
        first; ``previous``: the last step's obs, None at a reset) and
        ``privileged_without_linvel`` [97] (the noisy privileged values but the base's linear
        velocity)."""
        cfg = self.config
        obs = dict(obs)
        if self._exact:
            obs["privileged_exact"] = obs["privileged"]
        if cfg.observation_noise > 0:
            privileged = dr.add_noise(
                key, obs["privileged"], self._noise_scales, cfg.observation_noise
            )
            obs.update(privileged=privileged, state=privileged[BALL_SIZE:])
        if dynamics is not None:
            obs["extrinsics"] = self.randomization.extrinsics(dynamics)
        if cfg.proprio_history_length > 0:
            now = obs["privileged"][PROPRIO]
            if previous is None:
                history = jnp.tile(now, cfg.proprio_history_length)
            else:
                history = jnp.concatenate([now, previous["proprio_history"][: -now.size]])
            obs["proprio_history"] = history
            obs["privileged_without_linvel"] = obs["privileged"][WITHOUT_LINVEL]
        return obs

    def _draw_target(self, key, ball):
        cfg = self.config
        target = geometry.sample_ball_position(key, cfg.arena_half, cfg.ball_z_range)
        return geometry.clip_target(ball, target, cfg.max_target_distance)

    def _move_ball(self, data, target, key):
        """Advance the ball one control period towards its target; draw a new one on arrival."""
        cfg = self.config
        if not cfg.moving_ball or cfg.ball_speed == 0:
            return data, target
        ball = data.mocap_pos[self._ball_mocap]
        ball, arrived = geometry.move_towards(ball, target, cfg.ball_speed * cfg.ctrl_dt)
        target = jnp.where(arrived, self._draw_target(key, ball), target)
        mocap = data.mocap_pos.at[self._ball_mocap].set(ball)
        return data.replace(mocap_pos=mocap), target

    def ball_view(self, data: mjx.Data):
        """Camera position, axis, ball and alpha (occlusion included) from ``data``."""
        cfg = self.config
        cam_pos = data.cam_xpos[self._cam]
        c_d = -data.cam_xmat[self._cam].reshape(3, 3)[:, 2]  # a camera looks along its -z
        ball = data.mocap_pos[self._ball_mocap]
        alpha, b_d = geometry.in_cone(cam_pos, c_d, ball, self._cos_half_fov)
        if cfg.occlusion and cfg.obstacles:
            alpha = alpha * (1.0 - self.ball_hidden(data).astype(jnp.float32))
        return cam_pos, c_d, ball, alpha, b_d

    def ball_hidden(self, data: mjx.Data) -> jax.Array:
        """Whether a trunk cuts the line from the camera to the ball (any part of the ball):
        what ``occlusion`` hides, whether or not the config turns it on."""
        trees = data.mocap_pos[self._tree_mocap]
        return geometry.line_of_sight_blocked(
            data.cam_xpos[self._cam],
            data.mocap_pos[self._ball_mocap],
            trees + self._tree_axis[0],
            trees + self._tree_axis[1],
            self._tree_radius + model.BALL_RADIUS,
        )

    def layout(self, data: mjx.Data) -> dict:
        """Where the scene stands in ``data``, world frame, m: ``base`` [3], ``ball`` [3],
        ``trees`` [10, 3] (the foot of each trunk; parked far away without obstacles)."""
        return {
            "base": data.xpos[self._base],
            "ball": data.mocap_pos[self._ball_mocap],
            "trees": data.mocap_pos[self._tree_mocap],
        }

    def ground_clearance(self, data: mjx.Data) -> jax.Array:
        """Height of the lowest point of the base box and of each thigh above the floor: [5] m.

        Below 0 = a fall (``model.FALL_GEOMS`` touch the ground): what a floor pair's contact
        distance < 0 would say, from ``data``'s poses (after ``simulate``: the step's end).
        """
        g = self._fall_geoms
        return geometry.lowest_above_plane(
            data.geom_xpos[g],
            data.geom_xmat[g].reshape(-1, 3, 3),
            self._fall_half,
            self._fall_radius,
            self._floor_normal,
            self._floor_origin,
        )

    def _observe(self, data: mjx.Data, prev_action: jax.Array):
        """Observation dict and the geometry the reward needs."""
        cfg = self.config
        base_pos = data.xpos[self._base]
        rot = data.xmat[self._base].reshape(3, 3)  # base -> world
        cam_pos, c_d, ball, alpha, b_d = self.ball_view(data)

        def to_base(v):
            return v @ rot  # = rot.T @ v for [..., 3]

        gravity = to_base(jnp.array([0.0, 0.0, -1.0]))
        if cfg.obstacles:
            trees = to_base(data.mocap_pos[self._tree_mocap] - base_pos).reshape(-1)
        else:
            trees = jnp.zeros(3 * model.NUM_TREES)
        privileged = jnp.concatenate(
            [
                alpha[None],
                alpha * to_base(ball - cam_pos),
                alpha * to_base(ball - base_pos),
                trees,
                prev_action,
                to_base(data.qvel[0:3]),  # free joint: linear velocity is in the world frame
                data.qvel[3:6],  # angular velocity is already in the base frame
                gravity,
                data.qpos[7:25],
                data.qvel[6:24],
            ]
        )
        obs = {"privileged": privileged, "state": privileged[BALL_SIZE:]}
        aux = {
            "alpha": alpha,
            "b_d": b_d,
            "c_d": c_d,
            "ball_xy": ball[:2],
            "base_xy": base_pos[:2],
            "base_height": base_pos[2],
            "gravity": gravity,
            "up_z": rot[2, 2],
        }
        return obs, aux

    def _metrics(self, aux, terms, sim, action, prev_action, fell, exploded, leg_speed_max):
        cos = jnp.clip(jnp.dot(aux["b_d"], aux["c_d"]), -1.0, 1.0)
        metrics = {f"reward/{k}": v for k, v in terms.items()}
        metrics.update(
            in_view=aux["alpha"],
            xy_distance=jnp.linalg.norm(aux["ball_xy"] - aux["base_xy"]),
            direction_error=jnp.arccos(cos),  # rad between camera axis and ball
            tree_contacts=sim["tree_contacts"],
            tree_contact=sim["tree_touch"],
            tree_clearance=sim["tree_clearance"],
            arm_hit=sim["arm_hit"],
            leg_power=sim["leg_power"],
            leg_saturation=sim["leg_saturation"],
            joint_speed_max=leg_speed_max,  # rad/s, fastest leg joint after the step
            action_rate=jnp.sum((action - prev_action) ** 2),
            fell=fell,
            nan_reset=exploded,
        )
        return metrics


def make_env(**overrides) -> PentapedeEnv:
    """The task with ``EnvConfig`` field overrides, e.g. ``make_env(obstacles=False)``."""
    return PentapedeEnv(make_config(**overrides))


def config_dict(env: PentapedeEnv) -> dict:
    """The env's resolved config as a JSON-able dict."""
    return dataclasses.asdict(env.config)
