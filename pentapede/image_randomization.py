"""Image randomization of the ray camera: looks drawn per env, in JAX, off by default.

``ImageRandomization`` holds the ranges (a frozen dataclass; all zero: off). Each draw
of a quantity is a magnitude uniform in ``band`` x its range (band (0, 1): up to the
range), with a random sign where it has one:
  - lights: each directional light's direction tilted by up to ``light_angle_deg`` about
    a random axis (the headlight stays on the camera axis); each light's diffuse and
    specular scaled by 1 +- ``light_intensity`` and per channel by 1 +- ``light_colour``;
    the ambient (the model's and the lights') by 1 +- ``ambient``;
  - colours: the floor's, the trees' and the body's (every other visible geom but the
    ball) scaled per class and channel by 1 +- ``colour``; the ball's hue turned by up to
    ``ball_hue_deg``, its saturation and value scaled by 1 +- ``ball_saturation``,
    ``ball_value``, so it stays red within +-``BALL_HUE_BAND`` deg of hue;
  - textures (the floor's checker): scaled by 1 +- ``texture_scale`` (both axes) and
    shifted by up to ``texture_offset`` (texture periods, per axis);
  - the camera: its mount moved by up to ``mount_m`` per axis and turned by up to
    ``mount_deg`` about a random axis; its field of view changed by +-``fov_deg``;
  - the sensor: exposure 1 +- ``exposure``, Gaussian noise of std up to ``noise`` (of full
    scale, new in every frame), gamma 1 +- ``gamma``.

``ImageRandomizer(camera, ranges, mj_model).draw(key, n)`` gives a batch of
``raycam.Looks`` ([n] leading axes), jittable: a new draw is new arrays, never a new
compile. A quantity whose range is 0 stays None in the Looks, so the camera reads the
model's own: zero ranges give today's frames bit for bit. Draw at reset and keep the
draw for the episode (``redraw``).

``TRAINING`` are the ranges student v2 trains on; ``VISUAL_SHIFT`` draws every quantity
outside them (band 1-1.5 x), a held-out set for evaluation only.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from pentapede import model
from pentapede.camera_setup import render_model
from pentapede.config import requirement
from pentapede.raycam import HAND_CAMERA, Looks, RayCamera

BALL_HUE_BAND = 15.0  # deg: the ball's hue stays within this of its own (red) in every set
# Geom classes whose colours are drawn apart (the rest of the visible geoms: the body).
CLASSES = ("body", "floor", "trees", "ball")
WELDED_REACH_M = 0.15  # the farthest a geom welded to the camera lies from it (the hand), m


@dataclasses.dataclass(frozen=True)
class ImageRandomization:
    """Ranges of the ray camera's per-env looks (see the module); 0 leaves a quantity alone."""

    light_angle_deg: float = 0.0
    """Directional lights: tilt of the direction, deg."""
    light_intensity: float = 0.0
    """Each light's diffuse and specular gain: 1 +- this."""
    light_colour: float = 0.0
    """Each light's per-channel gain: 1 +- this."""
    ambient: float = 0.0
    """Gain of every ambient term: 1 +- this."""
    colour: float = 0.0
    """Per-channel gain of the floor's, the trees' and the body's colours: 1 +- this."""
    ball_hue_deg: float = 0.0
    """The ball's hue turned by up to this, deg (at most BALL_HUE_BAND x band)."""
    ball_saturation: float = 0.0
    """The ball's saturation gain: 1 +- this (clipped to 1)."""
    ball_value: float = 0.0
    """The ball's value (brightness) gain: 1 +- this (clipped to 1)."""
    texture_scale: float = 0.0
    """Gain of textures' repeat: 1 +- this."""
    texture_offset: float = 0.0
    """Shift of textures, periods per axis: +- this."""
    mount_m: float = 0.0
    """Camera mount offset per axis of the camera's frame, m: +- this."""
    mount_deg: float = 0.0
    """Camera mount rotation about a random axis, deg: up to this."""
    fov_deg: float = 0.0
    """Vertical field of view, deg: the model's +- this."""
    noise: float = 0.0
    """Sensor noise std (of full scale, drawn per frame): up to this."""
    exposure: float = 0.0
    """Exposure gain: 1 +- this."""
    gamma: float = 0.0
    """Gamma: 1 +- this (out = in ** (1 / gamma))."""
    band: tuple[float, float] = (0.0, 1.0)
    """Each magnitude is uniform in [band[0], band[1]] x its range: (0, 1) up to the range,
    (1, 1.5) outside it (the visual-shift set)."""

    def __post_init__(self):
        need = requirement("ImageRandomization")
        lo, hi = self.band
        need(0 <= lo <= hi, f"band must be 0 <= low <= high, got {self.band}")
        for f in dataclasses.fields(self):
            if f.name != "band":
                value = getattr(self, f.name)
                need(value >= 0, f"{f.name} must be >= 0, got {value}")
        for name in ("light_intensity", "light_colour", "ambient", "colour", "ball_saturation"):
            need(getattr(self, name) * hi < 1, f"{name} x band must stay below 1 (a gain > 0)")
        for name in ("ball_value", "texture_scale", "exposure", "gamma"):
            need(getattr(self, name) * hi < 1, f"{name} x band must stay below 1 (a gain > 0)")
        need(
            self.ball_hue_deg * hi <= BALL_HUE_BAND,
            f"ball_hue_deg x band must be <= {BALL_HUE_BAND} deg (the ball stays red)",
        )
        need(self.fov_deg * hi < 30, f"fov_deg x band must be < 30 deg, got {self.fov_deg}")
        need(self.mount_deg * hi <= 10, f"mount_deg x band must be <= 10 deg, got {self.mount_deg}")
        need(self.mount_m * hi <= 0.05, f"mount_m x band must be <= 0.05 m, got {self.mount_m}")

    @property
    def enabled(self) -> bool:
        return any(getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "band")

    def near_margin(self) -> float:
        """m: how far the mount may move a point welded to the camera along its axis (what
        ``RayCamera(near_margin=...)`` must allow for)."""
        hi = self.band[1]
        turn = math.sin(math.radians(self.mount_deg * hi)) * WELDED_REACH_M
        return math.sqrt(3) * self.mount_m * hi + turn


NONE = ImageRandomization()
TRAINING = ImageRandomization(
    light_angle_deg=30.0,
    light_intensity=0.3,
    light_colour=0.1,
    ambient=0.4,
    colour=0.25,
    ball_hue_deg=10.0,
    ball_saturation=0.2,
    ball_value=0.3,
    texture_scale=0.3,
    texture_offset=0.5,
    mount_m=0.01,
    mount_deg=2.0,
    fov_deg=2.0,
    noise=0.02,
    exposure=0.3,
    gamma=0.2,
)
VISUAL_SHIFT = dataclasses.replace(TRAINING, band=(1.0, 1.5))
PRESETS = {"none": NONE, "training": TRAINING, "visual-shift": VISUAL_SHIFT}


def preset(name: str) -> ImageRandomization:
    """The ranges of a preset name (``PRESETS``); ValueError naming the choices."""
    if name not in PRESETS:
        raise ValueError(f"image randomization {name!r} is not one of {sorted(PRESETS)}")
    return PRESETS[name]


def check_choice(need, name: str, on_raycam: bool, give: str) -> None:
    """A config's check of its ``randomization`` field with ``need(ok, message)``: a preset
    name, and "none" unless the frames are the ray camera's (``give``: what makes them so)."""
    need(name in PRESETS, f"randomization must be one of {sorted(PRESETS)}, got {name!r}")
    need(name == "none" or on_raycam, f"image randomization is the ray camera's: give {give}")


def make_randomizer(
    mj_model: mujoco.MjModel,
    height: int,
    width: int,
    ranges: ImageRandomization,
    camera: str = HAND_CAMERA,
) -> ImageRandomizer:
    """A randomizer of ``camera`` drawn ``height`` x ``width`` as the GL renderer sets the
    model up (``camera_setup.render_model``), with room for ``ranges``' mount; its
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
            out["light_ambient"] = nominal.light_ambient * ambient
        if r.colour or r.ball_hue_deg or r.ball_saturation or r.ball_value or r.ambient:
            rgb = nominal.rgb
            if r.colour:
                gains = 1.0 + self._signed(next(keys), (len(CLASSES), 3), r.colour)
                rgb = jnp.where(
                    self._ball[:, None], rgb, jnp.clip(rgb * gains[self._classes], 0, 1)
                )
            if r.ball_hue_deg or r.ball_saturation or r.ball_value:
                h, s, v = _rgb_to_hsv(rgb)
                turn = self._signed(next(keys), (), r.ball_hue_deg / 360.0)
                sat = 1.0 + self._signed(next(keys), (), r.ball_saturation)
                val = 1.0 + self._signed(next(keys), (), r.ball_value)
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
