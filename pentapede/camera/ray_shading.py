"""Colour as MuJoCo's classic renderer lights it, evaluated per pixel; then the sensor.

Fixed-function OpenGL: emission, and for the headlight and every directional or spot light
an ambient, a diffuse and a specular term of the geom's colour; times its 2D texture
(``ray_textures``); a plane seen from behind at ``PLANE_BACK_ALPHA``; the background black.
A ``Looks`` replaces the model's colours, lights and sensor (exposure, noise, gamma).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from pentapede.camera import ray_textures
from pentapede.camera.ray_inputs import Looks, Poses, as_jax, or_default, ray_scale, scaled
from pentapede.camera.ray_primitives import EPS, PLANE, dot, normals
from pentapede.camera.ray_scene import (
    LOOK_BASE,
    LOOK_KIND,
    LOOK_SHINE,
    LOOK_SIZE,
    LOOK_SPEC,
    LOOK_TEX,
    LOOK_TEXSCALE,
    Lights,
    Scene,
)
from pentapede.camera.ray_trace import MISS, unpack

PLANE_BACK_ALPHA = 0.3  # MuJoCo draws a plane seen from behind with 0.3 x its alpha


def shade(
    scene: Scene,
    poses: Poses,
    key: jax.Array,
    c,
    m,
    looks: Looks | None = None,
    noise_key=None,
    specular: bool = True,
) -> jax.Array:
    """uint8 [H*W, 3] colours of the pixels whose nearest hits are ``key`` [H*W]
    (``c`` [G, 3], ``m`` [G, 3, 3]: the geoms in the camera frame; ``looks``: one env's;
    ``noise_key``: this frame's, for ``looks.noise``; ``specular``: add the lights'
    specular term)."""
    geoms, lights = scene.geoms, scene.lights
    looks = looks or Looks()
    idx, t = unpack(key, geoms.bits)
    hit = key != MISS
    t = jnp.where(hit, t, 1.0)
    scale = ray_scale(looks)
    d = scaled(scene.lens.rays, scale)
    p = t[:, None] * d  # hit points, camera frame
    look = jnp.asarray(scene.look)
    for column, value in ((0, looks.rgb), (LOOK_BASE, looks.base)):
        if value is not None:
            look = look.at[:, column : column + 3].set(value)
    if looks.texture is not None:
        look = look.at[:, LOOK_TEXSCALE : LOOK_TEXSCALE + 4].set(looks.texture)
    look = look[idx]  # one gather of the per-geom tables: [P, 17]
    frame = jnp.concatenate([c, m.reshape(-1, 9)], -1)[idx]  # and of the poses: [P, 12]
    rgb, kind = look[:, 0:3], look[:, LOOK_KIND]
    cg, mg = frame[:, 0:3], frame[:, 3:12].reshape(-1, 3, 3)
    n = normals(geoms.present, kind, p, cg, mg, look[:, LOOK_SIZE : LOOK_SIZE + 3])
    # A plane seen from behind: lit with its front normal (no two-sided lighting in
    # MuJoCo's renderer) and drawn at PLANE_BACK_ALPHA over the black background.
    facing = (kind != PLANE) | (dot(n, d) < 0)
    view = -d / jnp.linalg.norm(d, axis=-1, keepdims=True)

    light_pos, light_dir = lights_camera_frame(lights, scene.camera_id, poses, looks.light_dir)
    diffuse = or_default(looks.light_diffuse, lights.diffuse)
    spec = or_default(looks.light_specular, lights.specular)
    light_ambient = or_default(looks.light_ambient, lights.ambient)
    # emission + global ambient + the directional lights' ambient: a per-geom constant
    colour = look[:, LOOK_BASE : LOOK_BASE + 3]
    for i in range(lights.pos.shape[0]):
        if lights.directional[i]:
            to_light = -light_dir[i]
            gain = None
            ambient = 0.0  # folded into the base colour
        else:
            offset = light_pos[i] - p
            dist = jnp.linalg.norm(offset, axis=-1)
            to_light = offset / jnp.maximum(dist, EPS)[:, None]
            a0, a1, a2 = lights.att[i]
            gain = 1.0 / (a0 + a1 * dist + a2 * dist * dist)
            cos_spot = -dot(to_light, light_dir[i])
            spot = jnp.where(
                cos_spot >= lights.cos_cut[i],
                jnp.maximum(cos_spot, 0.0) ** lights.exp[i],
                0.0,
            )
            gain = (gain * spot)[:, None]
            ambient = jnp.asarray(light_ambient[i]) * rgb
        n_l = dot(n, to_light)
        term = ambient + jnp.maximum(n_l, 0.0)[:, None] * diffuse[i] * rgb
        if specular:
            half = to_light + view
            half = half / jnp.maximum(jnp.linalg.norm(half, axis=-1, keepdims=True), EPS)
            n_h = jnp.maximum(dot(n, half), 0.0)
            highlight = jnp.where(n_l > 0, n_h ** look[:, LOOK_SHINE], 0.0)
            highlight = highlight * look[:, LOOK_SPEC]
            term = term + highlight[:, None] * spec[i]
        colour = colour + (term if gain is None else gain * term)
    colour = jnp.clip(colour, 0.0, 1.0)
    if geoms.textured.any():
        steps = (scaled(scene.lens.step_x, scale), scaled(scene.lens.step_y, scale))
        row = look[:, LOOK_TEX].astype(jnp.int32)
        k = look[:, LOOK_TEXSCALE : LOOK_TEXSCALE + 2]
        shift = look[:, LOOK_TEXSCALE + 2 : LOOK_TEXSCALE + 4]
        colour = colour * ray_textures.sample(
            geoms.textures, row, k, shift, t, p, d, n, cg, mg, steps
        )
    back = jnp.where(facing, 1.0, PLANE_BACK_ALPHA)
    colour = jnp.where(hit, back, 0.0)[:, None] * colour  # the background: black
    colour = sensor(colour, looks, noise_key)
    return jnp.round(colour * 255.0).astype(jnp.uint8)


def lights_camera_frame(lights: Lights, camera_id: int, poses: Poses, light_dir=None):
    """Light positions and directions [L, 3] in the camera frame (``light_dir``: other
    directions, as ``Looks.light_dir``)."""
    poses = as_jax(poses)
    cam_mat, cam_pos = poses.cam_xmat[camera_id], poses.cam_xpos[camera_id]
    body = lights.body
    pos = jnp.asarray(lights.pos)
    direction = jnp.asarray(or_default(light_dir, lights.dir))
    moving = np.nonzero(body >= 0)[0]
    if moving.size:
        xmat = poses.xmat[body[moving]]
        pos = pos.at[moving].set(
            poses.xpos[body[moving]] + jnp.einsum("lij,lj->li", xmat, pos[moving])
        )
        direction = direction.at[moving].set(jnp.einsum("lij,lj->li", xmat, direction[moving]))
    pos_c = (pos - cam_pos) @ cam_mat
    dir_c = direction @ cam_mat
    head = body == -2  # already in the camera frame
    pos_c = jnp.where(head[:, None], pos, pos_c)
    dir_c = jnp.where(head[:, None], direction, dir_c)
    dir_c = dir_c / jnp.maximum(jnp.linalg.norm(dir_c, axis=-1, keepdims=True), EPS)
    return pos_c, dir_c


def sensor(colour: jax.Array, looks: Looks, key) -> jax.Array:
    """Linear colours [P, 3] in [0, 1] through ``looks``' exposure, noise and gamma."""
    if looks.exposure is None and looks.noise is None and looks.gamma is None:
        return colour
    if looks.exposure is not None:
        colour = colour * looks.exposure
    if looks.noise is not None:
        if key is None:
            raise ValueError("RayCamera: sensor noise (Looks.noise) needs a key per frame")
        colour = colour + looks.noise * jax.random.normal(key, colour.shape)
    colour = jnp.clip(colour, 0.0, 1.0)
    if looks.gamma is not None:
        colour = colour ** (1.0 / looks.gamma)
    return colour
