"""Image randomization of the ray camera: looks drawn per env, in JAX, off by default.

``ImageRandomization`` (``camera.randomization_ranges``) holds the ranges; all zero: off. Each draw
of a quantity is a magnitude uniform in ``band`` x its range (band (0, 1): up to the
range), with a random sign where it has one:
  - lights: each directional light's direction tilted by up to ``light_angle_deg`` about
    a random axis (the headlight stays on the camera axis); each light's diffuse and
    specular scaled by 1 +- ``light_intensity`` and per channel by 1 +- ``light_colour``;
    the ambient (the model's and the lights') by 1 +- ``ambient``;
  - colours: the floor's, the trees' and the body's (every other visible geom but the
    ball) scaled per class and channel by 1 +- ``colour``; the ball's hue turned by up to
    ``ball_hue_deg``, its saturation and value scaled by 1 +- ``ball_saturation``,
    ``ball_value``, so it stays red within +-``BALL_HUE_BAND`` deg of hue; a gain on what is
    already 1 (a full colour channel, the ball's saturation and value) only lowers it,
    since an upward one would clip back to the model's own;
  - textures (the floor's checker): scaled by 1 +- ``texture_scale`` (both axes) and
    shifted by up to ``texture_offset`` (texture periods, per axis; a shift wraps each period,
    and a checker is the same shifted by half a period on both axes, so the training range
    keeps well inside a quarter period and the held-out one outside it);
  - the camera: its mount moved by up to ``mount_m`` per axis and turned by up to
    ``mount_deg`` about a random axis; its field of view changed by +-``fov_deg``;
  - the sensor: exposure 1 +- ``exposure``, Gaussian noise of std up to ``noise`` (of full
    scale, new in every frame), gamma 1 +- ``gamma``.

``ImageRandomizer(camera, ranges, mj_model).draw(key, n)`` gives a batch of
``ray_inputs.Looks`` ([n] leading axes), jittable: a new draw is new arrays, never a new
compile. A quantity whose range is 0 stays None in the Looks, so the camera reads the
model's own: zero ranges give today's frames bit for bit. Draw at reset and keep the
draw for the episode (``redraw``).

The ranges and their named sets (``TRAINING``, ``VISUAL_SHIFT``) are in
``camera.randomization_ranges``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from pentapede import model
from pentapede.camera.randomization_ranges import ImageRandomization
from pentapede.camera.ray_camera import RayCamera
from pentapede.camera.ray_inputs import Looks
from pentapede.camera.settings import HAND_CAMERA, render_model

# Geom classes whose colours are drawn apart (the rest of the visible geoms: the body).
CLASSES = ("body", "floor", "trees", "ball")


def make_randomizer(
    mj_model: mujoco.MjModel,
    height: int,
    width: int,
    ranges: ImageRandomization,
    camera: str = HAND_CAMERA,
) -> ImageRandomizer:
    """A randomizer of ``camera`` drawn ``height`` x ``width`` as the GL renderer sets the
    model up (``settings.render_model``), with room for ``ranges``' mount; its
    ``camera`` is the ``RayCamera`` to draw with."""
    setup = render_model(mj_model, width, height)
    ray_camera = RayCamera(setup, height, width, camera, near_margin=ranges.near_margin())
    return ImageRandomizer(ray_camera, ranges, mj_model)


class ImageRandomizer:
    """``draw(key, n) -> Looks`` ([n] leading axes) of ``camera`` (a ``RayCamera`` of
    ``mj_model``) within ``ranges``; ``redraw(key, looks, new)`` draws again where ``new``."""

    def __init__(self, camera: RayCamera, ranges: ImageRandomization, mj_model: mujoco.MjModel):
        if camera.near_margin < ranges.near_margin() - 1e-9:
            raise ValueError(
                f"ImageRandomizer: the camera's near_margin {camera.near_margin} m is below "
                f"the mount's reach {ranges.near_margin():.4f} m; build the RayCamera with "
                "near_margin=ranges.near_margin()"
            )
        self.camera, self.ranges = camera, ranges
        self._nominal = jax.tree.map(jnp.asarray, camera.nominal_looks())
        names = {model.FLOOR_GEOM: "floor", model.BALL: "ball"}
        names.update({tree: "trees" for tree in model.TREE_BODIES})
        self._classes = np.array(
            [CLASSES.index(names.get(mj_model.geom(int(g)).name, "body")) for g in camera.geom_ids]
        )
        self._ball = self._classes == CLASSES.index("ball")
        self._tilted = camera.light_directional & ~camera.light_headlight
        self._textured = camera.textured
        self._tan = math.tan(math.radians(float(mj_model.cam_fovy[camera.camera_id])) / 2)

    def draw(self, key: jax.Array, n: int) -> Looks:
        """``n`` envs' looks (see the module)."""
        return jax.vmap(self._one)(jax.random.split(key, n))

    def redraw(self, key: jax.Array, looks: Looks, new: jax.Array) -> Looks:
        """``looks`` [B] with a fresh draw where ``new`` [B] (an env starting an episode)."""
        fresh = self.draw(key, new.shape[0])
        pick = lambda a, b: jnp.where(new.reshape(-1, *([1] * (a.ndim - 1))), a, b)  # noqa: E731
        return jax.tree.map(pick, fresh, looks)

    def _signed(self, key, shape, scale):
        """Magnitudes uniform in band x ``scale``, with a random sign."""
        lo, hi = self.ranges.band
        key_mag, key_sign = jax.random.split(key)
        magnitude = jax.random.uniform(key_mag, shape, minval=lo, maxval=hi) * scale
        return jnp.where(jax.random.bernoulli(key_sign, 0.5, shape), magnitude, -magnitude)

    def _magnitude(self, key, shape, scale):
        lo, hi = self.ranges.band
        return jax.random.uniform(key, shape, minval=lo, maxval=hi) * scale

    def _one(self, key) -> Looks:
        r, nominal = self.ranges, self._nominal
        keys = iter(jax.random.split(key, 32))  # more than the draws below
        out = {}
        ambient = 1.0
        if r.ambient:
            ambient = 1.0 + self._signed(next(keys), (), r.ambient)
            if not self.camera.light_directional.all():  # the directional lights' ambient
                out["light_ambient"] = nominal.light_ambient * ambient  # is in ``base``
        if r.colour or r.ball_hue_deg or r.ball_saturation or r.ball_value or r.ambient:
            rgb = nominal.rgb
            if r.colour:
                gains = 1.0 + self._signed(next(keys), (len(CLASSES), 3), r.colour)
                gains = _downward_at_one(gains[self._classes], rgb)
                rgb = jnp.where(self._ball[:, None], rgb, jnp.clip(rgb * gains, 0, 1))
            if r.ball_hue_deg or r.ball_saturation or r.ball_value:
                h, s, v = _rgb_to_hsv(rgb)
                turn = self._signed(next(keys), (), r.ball_hue_deg / 360.0)
                sat = _downward_at_one(1.0 + self._signed(next(keys), (), r.ball_saturation), s)
                val = _downward_at_one(1.0 + self._signed(next(keys), (), r.ball_value), v)
                ball = _hsv_to_rgb(
                    (h + turn) % 1.0, jnp.clip(s * sat, 0, 1), jnp.clip(v * val, 0, 1)
                )
                rgb = jnp.where(self._ball[:, None], ball, rgb)
            out["rgb"] = rgb
            out["base"] = jnp.asarray(self.camera.ambient) * ambient * rgb
        if r.texture_scale or r.texture_offset:
            texture = nominal.texture
            if r.texture_scale:
                gain = 1.0 + self._signed(next(keys), (), r.texture_scale)
                texture = texture.at[:, 0:2].multiply(jnp.where(self._textured[:, None], gain, 1.0))
            if r.texture_offset:
                shift = self._signed(next(keys), (2,), r.texture_offset)
                texture = texture.at[:, 2:4].add(jnp.where(self._textured[:, None], shift, 0.0))
            out["texture"] = texture
        if r.light_angle_deg and self._tilted.any():
            angle = jnp.radians(self._magnitude(next(keys), self._tilted.shape, r.light_angle_deg))
            axis = jax.random.normal(next(keys), (*self._tilted.shape, 3))
            tilted = jax.vmap(_turn)(nominal.light_dir, axis, angle)
            out["light_dir"] = jnp.where(self._tilted[:, None], tilted, nominal.light_dir)
        if r.light_intensity or r.light_colour:
            gain = jnp.ones_like(nominal.light_diffuse)
            if r.light_intensity:
                gain = gain * (
                    1.0 + self._signed(next(keys), (gain.shape[0], 1), r.light_intensity)
                )
            if r.light_colour:
                gain = gain * (1.0 + self._signed(next(keys), gain.shape, r.light_colour))
            out["light_diffuse"] = nominal.light_diffuse * gain
            out["light_specular"] = nominal.light_specular * gain
        if r.mount_m:
            out["mount_pos"] = self._signed(next(keys), (3,), r.mount_m)
        if r.mount_deg:
            angle = jnp.radians(self._magnitude(next(keys), (), r.mount_deg))
            axis = jax.random.normal(next(keys), (3,))
            out["mount_rot"] = _rotation(axis, angle)
        if r.fov_deg:
            fovy = 2 * jnp.arctan(self._tan) + jnp.radians(self._signed(next(keys), (), r.fov_deg))
            out["ray_scale"] = jnp.tan(fovy / 2) / self._tan
        if r.exposure:
            out["exposure"] = 1.0 + self._signed(next(keys), (), r.exposure)
        if r.noise:
            out["noise"] = self._magnitude(next(keys), (), r.noise)
        if r.gamma:
            out["gamma"] = 1.0 + self._signed(next(keys), (), r.gamma)
        return Looks(**out)


def _downward_at_one(gain, nominal):
    """``gain`` (1 +- x) turned into 1 - |x| where ``nominal`` is already 1 (a full colour
    channel, the ball's saturation and value): an upward gain there only clips back to the
    nominal, so half of the draws would change nothing, in training and held out alike."""
    return jnp.where(nominal >= 1.0, 1.0 - jnp.abs(gain - 1.0), gain)


def _rotation(axis, angle) -> jax.Array:
    """Rotation matrix [3, 3] of ``angle`` (rad) about ``axis`` [3] (Rodrigues)."""
    k = axis / jnp.maximum(jnp.linalg.norm(axis), 1e-12)
    cross = jnp.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return jnp.eye(3) + jnp.sin(angle) * cross + (1 - jnp.cos(angle)) * cross @ cross


def _turn(direction, axis, angle) -> jax.Array:
    """``direction`` [3] tilted by ``angle`` about ``axis`` made perpendicular to it."""
    unit = direction / jnp.maximum(jnp.linalg.norm(direction), 1e-12)
    perpendicular = axis - jnp.dot(axis, unit) * unit
    return _rotation(perpendicular, angle) @ direction


def _rgb_to_hsv(rgb):
    """(hue in [0, 1), saturation, value) [...] of colours [..., 3] in [0, 1]."""
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    v = jnp.max(rgb, -1)
    c = v - jnp.min(rgb, -1)
    safe = jnp.where(c > 0, c, 1.0)
    h = jnp.where(
        v == r, ((g - b) / safe) % 6, jnp.where(v == g, (b - r) / safe + 2, (r - g) / safe + 4)
    )
    h = jnp.where(c > 0, h / 6.0, 0.0)
    s = jnp.where(v > 0, c / jnp.where(v > 0, v, 1.0), 0.0)
    return h, s, v


def _hsv_to_rgb(h, s, v):
    """Colours [..., 3] of hue in [0, 1), saturation and value [...]."""
    k = (jnp.array([5.0, 3.0, 1.0]) + 6.0 * h[..., None]) % 6.0
    return v[..., None] - (v * s)[..., None] * jnp.clip(jnp.minimum(k, 4.0 - k), 0.0, 1.0)
