"""The ray camera checked against MuJoCo's OpenGL renderer, on posed random states.

``GLReference`` draws a camera's colour and segmentation (geom id per pixel) with
``mujoco.Renderer`` under the project's render flags (``camera.settings``: no
shadows, reflections, skybox, fog, haze or multisampling). ``random_states`` poses
the robot at random (arm joints, heading), scatters the trees, and puts the ball in
or near the camera's view, a tree across its line of sight in half of the states.
``compare`` renders both ways and returns per-state pixel agreement, colour
difference and whether the ball's visible pixels agree with the env's ``alpha``.
``red_mask`` finds the ball in a frame of either renderer by its colour alone.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from pentapede import geometry, model
from pentapede.camera import settings
from pentapede.camera.ray_camera import SKY, RayCamera
from pentapede.camera.ray_inputs import poses_of
from pentapede.camera.settings import HAND_CAMERA


def red_mask(frames: np.ndarray) -> np.ndarray:
    """Pixels of the red ball: [..., H, W, 3] uint8 -> [..., H, W] bool.

    Red dominates both other channels by a wide margin; shading changes the
    brightness, not that ratio, so the test holds on the lit and the dark side.
    """
    f = frames.astype(np.int16)
    r, g, b = f[..., 0], f[..., 1], f[..., 2]
    return (r >= 60) & (r > 2 * g + 20) & (r > 2 * b + 20)


class GLReference:
    """MuJoCo's renderer for camera ``camera``: ``rgb(d)`` uint8 [H, W, 3] and
    ``segment(d)`` int32 [H, W] (geom id, -1 elsewhere) of a posed ``MjData``."""

    def __init__(self, mj_model, height: int, width: int, camera: str = HAND_CAMERA):
        self.renderer = mujoco.Renderer(mj_model, height, width)
        for flag in settings.FLAGS_OFF:
            self.renderer.scene.flags[flag] = False
        self.camera = camera

    def rgb(self, d: mujoco.MjData) -> np.ndarray:
        self.renderer.disable_segmentation_rendering()
        self.renderer.update_scene(d, camera=self.camera)
        return self.renderer.render().copy()

    def segment(self, d: mujoco.MjData) -> np.ndarray:
        self.renderer.enable_segmentation_rendering()
        self.renderer.update_scene(d, camera=self.camera)
        seg = self.renderer.render()
        is_geom = seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
        return np.where(is_geom, seg[..., 0], SKY).astype(np.int32)

    def close(self) -> None:
        self.renderer.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def pose(m: mujoco.MjModel, d: mujoco.MjData, qpos, mocap_pos) -> mujoco.MjData:
    """Set ``qpos`` and ``mocap_pos`` into ``d`` and place bodies, cameras and lights."""
    d.qpos[:] = qpos
    d.mocap_pos[:] = mocap_pos
    mujoco.mj_kinematics(m, d)
    mujoco.mj_camlight(m, d)
    return d


def random_direction(rng, axis, max_angle):
    """A unit vector at an angle uniform in [0, max_angle] from ``axis`` (random azimuth),
    and that angle."""
    theta = rng.uniform(0.0, max_angle)
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    phi = rng.uniform(0.0, 2 * math.pi)
    return math.cos(theta) * axis + math.sin(theta) * (math.cos(phi) * u + math.sin(phi) * v), theta


def random_states(m: mujoco.MjModel, rng: np.random.Generator, n: int, camera=HAND_CAMERA):
    """``n`` random (qpos [nq], mocap_pos [nmocap, 3]) of the Pentapede model.

    The robot stands at ``home`` with a random heading and random arm joints (within
    their ranges); the trees lie uniform in +-4 m; the ball is 0.6-2.5 m from the camera
    within 75 deg of its axis (at least 0.4 m above the floor); in every other state
    tree 0 stands across the camera-ball line.
    """
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.keyframe(model.HOME_KEY).id)
    home_qpos, home_mocap = d.qpos.copy(), d.mocap_pos.copy()
    cam = m.camera(camera).id
    ball = int(m.body_mocapid[m.body(model.BALL).id])
    trees = [int(m.body_mocapid[m.body(b).id]) for b in model.TREE_BODIES]
    arm = model.qpos_indices(m, model.ARM_JOINTS)
    arm_range = m.jnt_range[[m.joint(j).id for j in model.ARM_JOINTS]]
    root = m.jnt_qposadr[m.body("base").jntadr[0]]  # the free joint: x y z, then w x y z
    states = []
    while len(states) < n:
        qpos, mocap = home_qpos.copy(), home_mocap.copy()
        yaw = rng.uniform(-math.pi, math.pi)
        qpos[root + 3 : root + 7] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        qpos[arm] = rng.uniform(arm_range[:, 0], arm_range[:, 1])
        for k in trees:
            mocap[k, :2] = rng.uniform(-4.0, 4.0, 2)
        pose(m, d, qpos, mocap)
        eye = d.cam_xpos[cam].copy()
        axis = -d.cam_xmat[cam].reshape(3, 3)[:, 2]
        direction, _ = random_direction(rng, axis, math.radians(75))
        target = eye + rng.uniform(0.6, 2.5) * direction
        if target[2] < 0.4:
            continue
        if len(states) % 2:
            point = eye + rng.uniform(0.35, 0.65) * (target - eye)
            mocap[trees[0], :2] = point[:2] + rng.uniform(-0.05, 0.05, 2)
        mocap[ball] = target
        states.append((qpos, mocap))
    return states


def _ball_view(env):
    """Jitted (alpha, camera position, axis) from camera pose and mocap arrays."""

    def view(cam_xpos, cam_xmat, mocap_pos):
        data = _Fields(cam_xpos=cam_xpos, cam_xmat=cam_xmat, mocap_pos=mocap_pos)
        cam_pos, axis, _, alpha, _ = env.ball_view(data)
        return alpha, cam_pos, axis

    return jax.jit(view)


class _Fields:
    def __init__(self, **fields):
        self.__dict__.update(fields)


VISIBLE_GROUPS = np.asarray(mujoco.MjvOption().geomgroup, np.uint8)  # what the renderers draw
ANGLE_TOLERANCE = math.radians(1.0)  # float and tessellation slack of the geometric verdicts


def ball_agrees(env, d: mujoco.MjData, ball_pixels: int, alpha: float, aspect: float = 1.0) -> str:
    """How the ball's visible pixel count in a frame fits ``alpha`` (eq. 1 + occlusion).

    Returns "in" (alpha 1, ball seen), "out" (alpha 0, none seen), or the reason they
    differ where the geometry explains it:
      - "self": alpha 1, no ball pixel, and the robot's own body (a visible geom) lies on
        the camera-ball line: eq. 1 does not model the robot;
      - "tree": alpha 1, no ball pixel, a trunk on the line of sight (occlusion off);
      - "partial": alpha 0 from the occlusion rule (the centre is in the cone), ball seen
        past a trunk: the rule counts any overlap with a trunk as hidden;
      - "inside": alpha 0 from the occlusion rule, seen from a camera inside a trunk or
        within the near plane (1 cm) of its surface: a geom cut by the near plane is drawn
        see-through (back faces culled), by MuJoCo's renderer as by the ray camera;
      - "rim": alpha 0, the centre outside the cone by at most the ball's angular radius
        (+1 deg): eq. 1 tests the centre only;
      - "corner": alpha 0, the centre further outside the cone but the ball on the square
        frame, whose corners reach beyond the cone (49.9 deg off axis at 80 deg fovy);
    and "disagree" for anything else. Occlusion is tested before the rim and the corner.
    ``aspect``: the frame's width / height.
    """
    m = env.mj_model
    cam = m.camera(HAND_CAMERA).id
    eye = d.cam_xpos[cam]
    cam_mat = d.cam_xmat[cam].reshape(3, 3)
    axis = -cam_mat[:, 2]
    ball_body = m.body(model.BALL).id
    ball = d.xpos[ball_body]
    dist = float(np.linalg.norm(ball - eye))
    theta = math.acos(np.clip(np.dot(axis, (ball - eye) / dist), -1, 1))
    margin = math.asin(min(1.0, model.BALL_RADIUS / dist))
    half = math.radians(env.config.fov_deg) / 2
    in_cone = math.cos(theta) >= math.cos(half)
    if alpha == 1.0:
        if ball_pixels > 0:
            return "in"
        hit = _first_hit(m, d, eye, ball)
        if hit >= 0 and m.body_rootid[m.geom_bodyid[hit]] == m.body_rootid[m.body("base").id]:
            return "self"
        if hit >= 0 and m.geom(hit).name.startswith("tree_") and not env.config.occlusion:
            return "tree"
        return "disagree"
    if ball_pixels == 0:
        return "out"
    if in_cone:  # alpha 0 although the centre is in the cone: the occlusion rule hid it
        if not (env.config.obstacles and env.config.occlusion):
            return "disagree"
        lo, hi = env._tree_axis
        tree_pos = d.mocap_pos[[m.body_mocapid[m.body(b).id] for b in model.TREE_BODIES]]
        bottom, top = jnp.asarray(tree_pos + lo), jnp.asarray(tree_pos + hi)
        eye_j = jnp.asarray(eye)[None]
        reach = env._tree_radius + settings.NEAR_M
        if float(jnp.min(geometry.segment_distance(eye_j, eye_j, bottom, top))) < reach:
            return "inside"  # a trunk cut by the near plane: renderers see through it
        gap = geometry.segment_distance(eye_j, jnp.asarray(ball)[None], bottom, top)
        # The line of sight passes a tree axis within r_tree +- r_ball: part of the ball
        # shows past the trunk, and the env's rule (conservative) calls it hidden.
        if abs(float(jnp.min(gap)) - env._tree_radius) <= model.BALL_RADIUS + 0.01:
            return "partial"
        return "disagree"
    if theta <= half + margin + ANGLE_TOLERANCE:
        return "rim"
    local = cam_mat.T @ (ball - eye)  # camera frame: x right, y up, looking along -z
    if local[2] < 0:
        tan_y = math.tan(math.radians(float(m.cam_fovy[cam])) / 2)
        # the ball's radius on the image plane (at depth 1), stretched off axis, + 1 deg
        reach = model.BALL_RADIUS / (-local[2] * math.cos(theta)) + ANGLE_TOLERANCE
        u, v = abs(local[0]) / -local[2], abs(local[1]) / -local[2]
        if u <= tan_y * aspect + reach and v <= tan_y + reach:
            return "corner"
    return "disagree"


def _first_hit(m: mujoco.MjModel, d: mujoco.MjData, eye, ball) -> int:
    """Geom id of the first visible geom (groups 0-2) on the segment eye -> ball, or -1."""
    geomid = np.zeros(1, np.int32)
    dist = mujoco.mj_ray(m, d, eye, ball - eye, VISIBLE_GROUPS, 1, -1, geomid)
    return int(geomid[0]) if 0 <= dist <= 1.0 else -1


def compare(env, camera: RayCamera, states, gl: GLReference | None = None) -> dict:
    """Ray camera against MuJoCo's renderer on ``states`` ((qpos, mocap_pos) pairs).

    ``camera`` must be built on ``settings.render_model(env.mj_model, ...)`` (or a
    model with the same clip planes) for the pictures to match. Returns per-state arrays:
    ``agreement`` (fraction of pixels with the same geom id), ``colour_diff`` (mean
    |RGB difference| over all pixels, 0-255), ``ball`` (``ball_agrees``'s verdict),
    ``ball_pixels`` and ``gl_ball_pixels`` (the ball's pixel count in each segmentation),
    ``ball_distance`` (m, camera to ball centre) and ``alpha``; and the summary
    ``agreement_mean``, ``agreement_min``, ``colour_diff_mean``, ``ball_counts``.
    """
    m = env.mj_model
    ref_m = settings.render_model(m, camera.width, camera.height)
    d = mujoco.MjData(ref_m)
    own = gl is None
    gl = gl or GLReference(ref_m, camera.height, camera.width)
    seg_fn = jax.jit(camera.segment)
    rgb_fn = jax.jit(camera.render)
    view = _ball_view(env)
    ball_geom = m.geom(model.BALL).id
    cam = m.camera(HAND_CAMERA).id
    agreement, colour, verdicts = [], [], []
    per_state = {"ball_pixels": [], "gl_ball_pixels": [], "ball_distance": [], "alpha": []}
    try:
        for qpos, mocap in states:
            pose(ref_m, d, qpos, mocap)
            poses = poses_of(d)
            seg = np.asarray(seg_fn(poses))
            rgb = np.asarray(rgb_fn(poses))
            gl_seg = gl.segment(d)
            agreement.append(float(np.mean(seg == gl_seg)))
            colour.append(float(np.mean(np.abs(rgb.astype(np.int16) - gl.rgb(d)))))
            alpha = float(view(d.cam_xpos, d.cam_xmat.reshape(-1, 3, 3), d.mocap_pos)[0])
            pixels = int(np.sum(seg == ball_geom))
            verdicts.append(ball_agrees(env, d, pixels, alpha, camera.width / camera.height))
            per_state["ball_pixels"].append(pixels)
            per_state["gl_ball_pixels"].append(int(np.sum(gl_seg == ball_geom)))
            ball = d.xpos[m.body(model.BALL).id]
            per_state["ball_distance"].append(float(np.linalg.norm(ball - d.cam_xpos[cam])))
            per_state["alpha"].append(alpha)
    finally:
        if own:
            gl.close()
    kinds, counts = np.unique(verdicts, return_counts=True)
    return {
        "agreement": np.array(agreement),
        "colour_diff": np.array(colour),
        "ball": verdicts,
        **{k: np.array(v) for k, v in per_state.items()},
        "agreement_mean": float(np.mean(agreement)),
        "agreement_min": float(np.min(agreement)),
        "colour_diff_mean": float(np.mean(colour)),
        "ball_counts": {str(k): int(c) for k, c in zip(kinds, counts, strict=True)},
    }
