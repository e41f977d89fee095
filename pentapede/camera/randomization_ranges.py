"""The ray camera's image randomization: its ranges, and the named sets of them.

``ImageRandomization`` holds the ranges (a frozen dataclass; all zero: off); what each
quantity does, and how ``camera.randomization`` draws it per env, is said there.
``TRAINING`` are the ranges student v2 trains on; ``VISUAL_SHIFT`` draws every quantity
outside them (band 1-1.5 x), a held-out set for evaluation only. Plain data: a config can
check a preset's name without importing JAX.
"""

from __future__ import annotations

import dataclasses
import math

from pentapede.config import requirement

BALL_HUE_BAND = 15.0  # deg: the ball's hue stays within this of its own (red) in every set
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
    """The ball's saturation gain: 1 - up to this (the ball is at full saturation)."""
    ball_value: float = 0.0
    """The ball's value (brightness) gain: 1 - up to this (the ball is at full value)."""
    texture_scale: float = 0.0
    """Gain of textures' repeat: 1 +- this."""
    texture_offset: float = 0.0
    """Shift of textures, periods per axis: +- this. A shift wraps every period and the
    checker repeats at half a period on both axes: below 0.2, band (1, 1.5) stays apart."""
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
        need(
            self.texture_offset * hi <= 0.25,
            "texture_offset x band must be <= 0.25 periods (the checker repeats at half of one)",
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
    texture_offset=0.15,  # x 1.5 + 0.5 (the checker's symmetry) stays outside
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
