"""The hand camera as both renderers set it up: one model copy, one set of render flags.

MuJoCo's OpenGL renderer (``camera.gl_renderer``) and the JAX ray camera
(``camera.ray_camera``) draw the same picture only from the same model: ``render_model``
is that model (clip planes fixed in metres, no multisampling, an offscreen buffer large
enough), and ``FLAGS_OFF`` the scene flags the GL renderer turns off (the ray camera
draws none of those effects). ``camera.crosscheck`` checks one against the other.

Imports mujoco alone: a GL render worker loads this file by its path (``camera.gl_frames``).
"""

from __future__ import annotations

import pickle

import mujoco

HAND_CAMERA = "hand_camera"  # the student's eye-in-hand view (80 deg)
TRACK_CAMERA = "track"  # the third-person view that follows the base, for videos
NEAR_M, FAR_M = 0.01, 100.0  # clip planes, m

# Render flags that cost much and add nothing to a 64x64 student image.
FLAGS_OFF = (
    mujoco.mjtRndFlag.mjRND_SHADOW,
    mujoco.mjtRndFlag.mjRND_REFLECTION,
    mujoco.mjtRndFlag.mjRND_SKYBOX,
    mujoco.mjtRndFlag.mjRND_FOG,
    mujoco.mjtRndFlag.mjRND_HAZE,
)


def render_model(model: mujoco.MjModel, width: int, height: int) -> mujoco.MjModel:
    """A copy of ``model`` set up for cheap offscreen frames of at least ``width x height``."""
    model = pickle.loads(pickle.dumps(model))
    model.vis.quality.offsamples = 0  # no multisampling
    # MuJoCo scales the clip planes by the model's extent, which far-parked mocap bodies
    # inflate; an arm's-length near plane would then cut a tree right in front of the lens.
    extent = max(model.stat.extent, 1e-6)
    model.vis.map.znear = NEAR_M / extent
    model.vis.map.zfar = FAR_M / extent
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    return model
