"""The physics of one control period: the substeps under the motors' clamped PD loop, and
what the poses they reach touch (trees, the arm's hits), as ``PentapedeEnv.step`` needs it."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from pentapede import actuators
from pentapede.collisions import GeometricContacts
from pentapede.quiet_mjx import mjx

# What a control period reports of its substeps.
SIMULATION_SIGNALS = (
    "tree_contacts", "tree_touch", "arm_hit", "leg_power", "leg_saturation", "tree_clearance"
)  # fmt: skip
FAR = 10.0  # m: tree_clearance where no trunk is near (or there are no trees)


class ControlPeriod:
    """``simulate(data, targets, dynamics, prev_targets)``: one control period of ``substeps``
    physics steps on ``mjx_model`` (the env's static parts, built once in its ``__init__``).

    ``randomization`` (``pentapede.dynamics_randomization``, or None) maps one env's draws to
    its model and motors; ``arm_home`` [6] (rad), where given, welds the arm at home
    (``fixed_camera``).
    """

    def __init__(
        self,
        mjx_model: mjx.Model,
        motors: actuators.Motors,
        substeps: int,
        tree_geoms: np.ndarray,
        collisions: GeometricContacts,
        randomization=None,
        arm_home: jax.Array | None = None,
    ):
        self.mjx_model = mjx_model
        self.motors = motors
        self.substeps = substeps
        self.tree_geoms = tree_geoms
        self.collisions = collisions
        self.randomization = randomization
        self.arm_home = arm_home

    def __call__(
        self,
        data: mjx.Data,
        targets: jax.Array,
        dynamics: dict | None = None,
        prev_targets: jax.Array | None = None,
    ) -> tuple[mjx.Data, dict]:
        """Run the substeps of one control period towards joint ``targets`` [18] (rad).

        With ``dynamics`` (one env's draws, ``pentapede.dynamics_randomization``) the physics
        runs on that env's model and motors, and ``prev_targets`` [18] hold for the first
        ``dynamics["action_delay"]`` substeps.

        Before each substep the motors' clamped PD torque (``pentapede.actuators``) is set
        from that substep's joint state. Every pose the period reaches is tested for
        contacts once: ``mjx.step`` finds the contacts of the pose it starts from, so the
        readings of substeps 1.. test the poses after substeps 0..n-2, and the final pose
        gets its own kinematics and collision pass. (Substep 0's starting pose was the
        last period's final pose, tested then; an episode's first is the home stand, clear
        of every tree.) Returns the data with fresh kinematics (the final pose) and the
        period's ``SIMULATION_SIGNALS``: tree_contacts (most touching robot-tree contact
        pairs in a pose), tree_touch and arm_hit (1.0 if any pose had one), leg_power (W)
        and leg_saturation (share of leg joints at the torque bound), means over the
        substeps, and tree_clearance (m, the least distance between a trunk and the base
        or a shank in any pose; ``FAR`` without a tree pair).
        """
        m, motors, n = self.mjx_model, self.motors, self.substeps
        if dynamics is not None:
            m = self.randomization.model(m, dynamics)
            motors = self.randomization.motors(motors, dynamics)

        def hits(d, acc, tested):
            """``acc`` updated with the contacts and pass-throughs of ``d``'s pose."""
            contact = d._impl.contact
            tree_pair = jnp.isin(contact.geom, self.tree_geoms).any(-1)
            touching = (contact.dist < 0) & tree_pair
            tree_contacts = tested * jnp.sum(touching).astype(jnp.float32)
            arm_hit, tree_touch = self.collisions(d)
            tree_touch = tested * (tree_touch | (tree_contacts > 0))
            # MJX gives every pair's distance, touching or not (as C MuJoCo's
            # mj_geomDistance does): the nearest trunk to the base or a shank
            clearance = jnp.min(jnp.where(tree_pair, contact.dist, FAR))
            clearance = jnp.where(tested > 0, clearance, FAR)
            return {
                **acc,
                "tree_contacts": jnp.maximum(acc["tree_contacts"], tree_contacts),
                "tree_touch": jnp.maximum(acc["tree_touch"], tree_touch),
                "arm_hit": jnp.maximum(acc["arm_hit"], tested * arm_hit),
                "tree_clearance": jnp.minimum(acc["tree_clearance"], clearance),
            }

        def substep(i, carry):
            d, acc = carry
            qd = d.qvel[6:24]
            aim = targets
            if dynamics is not None:
                aim = jnp.where(i < dynamics["action_delay"], prev_targets, targets)
            torque, saturated = actuators.pd_torque(motors, aim, d.qpos[7:25], qd)
            d = mjx.step(m, d.replace(ctrl=torque))
            if self.arm_home is not None:  # the arm welded at home: its joints frozen
                d = d.replace(
                    qpos=d.qpos.at[19:25].set(self.arm_home),
                    qvel=d.qvel.at[18:24].set(0.0),
                )
            acc = hits(d, acc, (i > 0).astype(jnp.float32))
            acc["leg_power"] = acc["leg_power"] + jnp.sum(jnp.abs(torque[:12] * qd[:12])) / n
            acc["leg_saturation"] = acc["leg_saturation"] + jnp.mean(saturated[:12]) / n
            return d, acc

        acc = {k: jnp.zeros(()) for k in SIMULATION_SIGNALS}
        acc["tree_clearance"] = jnp.full((), FAR)
        data, acc = jax.lax.fori_loop(0, n, substep, (data, acc))
        data = mjx.collision(m, mjx.kinematics(m, data))
        acc = hits(data, acc, jnp.ones(()))
        data = mjx.camlight(m, data)
        return data, acc
