"""Locate and load the Pentapede MJCF (ANYmal C + WidowX-250s + hand camera).

qpos layout: [0:7] free joint of `base` (x y z qw qx qy qz), [7:19] `LEG_JOINTS`,
[19:25] `ARM_JOINTS`. qvel: [0:6] free joint, [6:18] legs, [18:24] arm.
Actuators are torque motors in `JOINTS` order, driven by `pentapede.actuators` (a PD loop
clamped to each motor's torque-speed line); keyframe `home` is the stand.
"""

import math
from pathlib import Path

import mujoco
import numpy as np

from pentapede.camera.settings import HAND_CAMERA

MODEL_PATH = Path(__file__).resolve().parent.parent / "assets" / "pentapede.xml"

LEGS = ("LF", "RF", "LH", "RH")
LEG_JOINTS = tuple(f"{leg}_{j}" for leg in LEGS for j in ("HAA", "HFE", "KFE"))
ARM_JOINTS = (
    "waist",
    "shoulder",
    "elbow",
    "forearm_roll",
    "wrist_angle",
    "wrist_rotate",
)
JOINTS = LEG_JOINTS + ARM_JOINTS

BASE_GEOM = "base"  # the trunk box
BASE_TREE_GEOM = "base_tree"  # invisible capsule around the base box, for the tree pairs only
FLOOR_GEOM = "floor"  # a plane; its only pairs are with the feet
FOOT_GEOMS = tuple(f"{leg}_foot" for leg in LEGS)
HIP_GEOMS = tuple(f"{leg}_hip" for leg in LEGS)
THIGH_GEOMS = tuple(f"{leg}_thigh" for leg in LEGS)
KNEE_GEOMS = tuple(f"{leg}_knee" for leg in LEGS)
SHANK_GEOMS = tuple(f"{leg}_shank" for leg in LEGS)
# Every capsule of the legs (the feet lie inside the shanks).
LEG_GEOMS = HIP_GEOMS + THIGH_GEOMS + KNEE_GEOMS + SHANK_GEOMS
# The arm and the hand camera's housing: no contact pairs; the env tests them against the
# trees, the floor, the trunk box and the legs from their poses (pentapede.collisions).
ARM_GEOMS = (
    "upper_arm",
    "upper_forearm",
    "lower_forearm",
    "wrist",
    "gripper",
    "left_finger",
    "right_finger",
    "camera",
)
# The robot falls when one of these dips below the floor (SPEC: "base or thighs touch the
# ground"). They have no floor pairs: the env finds it from their poses.
FALL_GEOMS = (BASE_GEOM, *THIGH_GEOMS)

NUM_TREES = 10
TREE_RADIUS = 0.2  # m
TREE_HEIGHT = 1.5  # m, top of the capsule above the floor; tree bodies sit at z = 0
TREE_BODIES = tuple(f"tree_{i}" for i in range(NUM_TREES))  # geoms share the names
BALL = "ball"  # mocap body and its geom
BALL_RADIUS = 0.1  # m

CAMERA = HAND_CAMERA  # looks along its local -z, i.e. the gripper's +x
CAMERA_FOVY = 80.0  # deg
HOME_KEY = "home"

# HFE/KFE have no joint limits; their targets are clipped to +-PITCH_CTRL_LIMIT, which
# covers what the env can command: +-pi/2 (absolute actions) plus the home pose (offset
# actions, |home| <= pi/4).
PITCH_CTRL_LIMIT = math.pi / 2 + 0.8  # rad


def qpos_indices(m: mujoco.MjModel, joints=JOINTS) -> np.ndarray:
    """The qpos addresses (``jnt_qposadr``) of the named 1-DoF joints, in the order given."""
    return np.array([m.jnt_qposadr[m.joint(j).id] for j in joints], np.int64)


def home_targets(m: mujoco.MjModel) -> np.ndarray:
    """The 18 joint targets of the `home` stand, rad (the joint part of its qpos)."""
    return np.array(m.keyframe(HOME_KEY).qpos[qpos_indices(m)])


def load_model(obstacles: bool = True) -> mujoco.MjModel:
    """Compile the model; with obstacles=False drop the tree contact pairs.

    The tree bodies stay (so indices don't change), but MJX no longer pays for
    their collisions.
    """
    spec = mujoco.MjSpec.from_file(str(MODEL_PATH))
    if not obstacles:
        for pair in list(spec.pairs):
            if pair.name.startswith("tree_"):
                spec.delete(pair)
    return spec.compile()


def fall_shapes(m: mujoco.MjModel, geoms: np.ndarray):
    """Half extents [G, 3] and radii [G] of boxes and capsules for ``lowest_above_plane``."""
    size = m.geom_size[geoms]
    types = m.geom_type[geoms]
    box, capsule = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CAPSULE
    if not np.isin(types, (box, capsule)).all():
        raise ValueError("pentapede.xml: the fall geoms must be boxes or capsules")
    is_box = types == box
    segment = np.zeros_like(size)
    segment[:, 2] = size[:, 1]  # a capsule's half-length runs along its local z
    half = np.where(is_box[:, None], size, segment)
    radius = np.where(is_box, 0.0, size[:, 0])
    return half, radius
