"""Contacts found from the geoms' poses, for the robot's parts that have no contact pairs.

The arm and the hand camera's housing (``model.ARM_GEOMS``) collide with nothing in the
physics: MJX would pay constraint rows for every candidate pair, every substep. Instead
they are tested here against the trees, the floor, the trunk box and the leg capsules,
and the leg capsules without tree pairs (hips, thighs, knees) and the trunk box against
the trees (their physical tree pairs are the shanks' and the trunk capsule's, which miss
the box's corners). Every test is the exact distance between two primitives (capsule or
sphere = a segment and a radius; the box; the floor plane), so a pass-through is found
where C MuJoCo would report a contact of those geoms with dist < 0 (tests/test_collisions.py
checks it on a model with the pairs added).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from pentapede import geometry, model
from pentapede.quiet_mjx import mjx

# The leg capsules that meet the trees only here (the shanks have tree pairs).
LEG_TREE_GEOMS = model.HIP_GEOMS + model.THIGH_GEOMS + model.KNEE_GEOMS


def _ids(m: mujoco.MjModel, names) -> np.ndarray:
    return np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names])


def _segment_shapes(m: mujoco.MjModel, ids: np.ndarray):
    """Half-lengths [G] and radii [G] of capsules and spheres (a sphere: length 0)."""
    capsule, sphere = mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_SPHERE
    types = m.geom_type[ids]
    if not np.isin(types, (capsule, sphere)).all():
        bad = [m.geom(i).name for i in ids[~np.isin(types, (capsule, sphere))]]
        raise ValueError(f"pentapede.xml: geoms {bad} must be capsules or spheres")
    half = np.where(types == capsule, m.geom_size[ids, 1], 0.0)
    return half, m.geom_size[ids, 0].copy()


def segments(data: mjx.Data, ids: np.ndarray, half: np.ndarray) -> tuple[jax.Array, jax.Array]:
    """World end points [G, 3] and [G, 3] of capsule axes (a capsule runs along its local z)."""
    centre = data.geom_xpos[ids]
    axis = data.geom_xmat[ids].reshape(-1, 3, 3)[:, :, 2]
    return centre - half[:, None] * axis, centre + half[:, None] * axis


def capsule_gaps(a, b) -> jax.Array:
    """Signed gaps [A, B] between two sets of capsules ``(p0, p1, radius)``, m (< 0: overlap)."""
    (a0, a1, ra), (b0, b1, rb) = a, b
    dist = geometry.segment_distance(a0[:, None], a1[:, None], b0[None], b1[None])
    return dist - ra[:, None] - rb[None]


class GeometricContacts:
    """Exact pass-through tests of the parts without contact pairs (see the module doc)."""

    def __init__(self, m: mujoco.MjModel, obstacles: bool = True):
        self.obstacles = obstacles
        self.arm = _ids(m, model.ARM_GEOMS)
        self.arm_half, self.arm_radius = _segment_shapes(m, self.arm)
        self.legs = _ids(m, model.LEG_GEOMS)
        self.leg_half, self.leg_radius = _segment_shapes(m, self.legs)
        self.leg_tree = _ids(m, LEG_TREE_GEOMS)
        self.leg_tree_half, self.leg_tree_radius = _segment_shapes(m, self.leg_tree)
        self.trees = _ids(m, model.TREE_BODIES)
        self.tree_half, self.tree_radius = _segment_shapes(m, self.trees)
        self.trunk = int(_ids(m, [model.BASE_GEOM])[0])
        if m.geom_type[self.trunk] != mujoco.mjtGeom.mjGEOM_BOX:
            raise ValueError("pentapede.xml: the trunk geom must be a box")
        self.trunk_half = m.geom_size[self.trunk].copy()
        floor = int(_ids(m, [model.FLOOR_GEOM])[0])
        if m.geom_type[floor] != mujoco.mjtGeom.mjGEOM_PLANE or m.geom_bodyid[floor] != 0:
            raise ValueError("pentapede.xml: the floor must be a plane fixed in the world")
        d = mujoco.MjData(m)
        mujoco.mj_kinematics(m, d)
        self.floor_origin = np.array(d.geom_xpos[floor])
        self.floor_normal = np.array(d.geom_xmat[floor].reshape(3, 3)[:, 2])

    def gaps(self, data: mjx.Data) -> dict[str, jax.Array]:
        """Signed gaps (m, < 0 where two geoms overlap) of every tested pair.

        Keys: ``arm_floor`` [A], ``arm_trunk`` [A], ``arm_legs`` [A, L], and with obstacles
        ``arm_trees`` [A, T], ``legs_trees`` [12, T], ``trunk_trees`` [T]; A, L, T in the
        order of ``model.ARM_GEOMS``, ``model.LEG_GEOMS``, ``model.TREE_BODIES``.
        """
        a0, a1 = segments(data, self.arm, self.arm_half)
        arm = (a0, a1, self.arm_radius)
        # A capsule's lowest point is one of its end points, less the radius.
        height = jnp.minimum(a0 @ self.floor_normal, a1 @ self.floor_normal)
        legs = (*segments(data, self.legs, self.leg_half), self.leg_radius)
        out = {
            "arm_floor": height - self.floor_origin @ self.floor_normal - self.arm_radius,
            "arm_legs": capsule_gaps(arm, legs),
        }
        # The arm in the trunk box's frame.
        centre = data.geom_xpos[self.trunk]
        rot = data.geom_xmat[self.trunk].reshape(3, 3)
        local = (jnp.stack([a0, a1], 1) - centre) @ rot  # [A, 2, 3]
        out["arm_trunk"] = (
            jax.vmap(geometry.segment_box_distance, (0, 0, None))(
                local[:, 0], local[:, 1], self.trunk_half
            )
            - self.arm_radius
        )
        if self.obstacles:
            t0, t1 = segments(data, self.trees, self.tree_half)
            trees = (t0, t1, self.tree_radius)
            out["arm_trees"] = capsule_gaps(arm, trees)
            leg_tree = (*segments(data, self.leg_tree, self.leg_tree_half), self.leg_tree_radius)
            out["legs_trees"] = capsule_gaps(leg_tree, trees)
            tree_local = (jnp.stack([t0, t1], 1) - centre) @ rot
            out["trunk_trees"] = (
                jax.vmap(geometry.segment_box_distance, (0, 0, None))(
                    tree_local[:, 0], tree_local[:, 1], self.trunk_half
                )
                - self.tree_radius
            )
        return out

    def __call__(self, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
        """(arm_hit, tree_touch): whether the arm or camera overlaps anything, and whether a
        part without tree pairs (the arm, hips, thighs, knees, the trunk box) overlaps a tree."""
        g = self.gaps(data)
        arm_hit = (
            jnp.any(g["arm_floor"] < 0) | jnp.any(g["arm_trunk"] < 0) | jnp.any(g["arm_legs"] < 0)
        )
        if not self.obstacles:
            return arm_hit, jnp.zeros((), bool)
        arm_tree = jnp.any(g["arm_trees"] < 0)
        tree_touch = arm_tree | jnp.any(g["legs_trees"] < 0) | jnp.any(g["trunk_trees"] < 0)
        return arm_hit | arm_tree, tree_touch
