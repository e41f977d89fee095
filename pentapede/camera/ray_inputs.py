"""What a ray-camera frame is drawn from: the poses of an ``mjx.Data`` and the per-env looks.

``Poses`` are the few ``Data`` fields a frame depends on; ``Looks`` replace what the camera
reads from the model (colours, lights, mount, field of view, sensor), drawn per env by
``camera.randomization``. Both are pytrees, batched with a leading [B] axis.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np


class Poses(NamedTuple):
    """The fields of ``mjx.Data`` a frame depends on (world frame, m); a pytree.

    ``geom_xpos`` [ngeom, 3], ``geom_xmat`` [ngeom, 3, 3] (columns: geom axes),
    ``cam_xpos`` [ncam, 3], ``cam_xmat`` [ncam, 3, 3], ``mocap_pos`` [nmocap, 3],
    ``mocap_quat`` [nmocap, 4] (w x y z), ``xpos`` [nbody, 3], ``xmat`` [nbody, 3, 3].
    Batched poses carry a leading [B] axis on every field.
    """

    geom_xpos: jax.Array
    geom_xmat: jax.Array
    cam_xpos: jax.Array
    cam_xmat: jax.Array
    mocap_pos: jax.Array
    mocap_quat: jax.Array
    xpos: jax.Array
    xmat: jax.Array


class Looks(NamedTuple):
    """Per-env replacements of what the camera reads from the model, for image randomization
    (``camera.randomization`` draws them). A field left None keeps the model's.
    One env's fields as below; a batch's with a leading [B] axis.

    ``rgb`` [G, 3] the visible geoms' colour (what the lights' diffuse terms multiply) and
    ``base`` [G, 3] their emission + ambient colour (G: ``RayCamera.geom_ids``);
    ``texture`` [G, 4] texture scale (2) and offset (2) of each geom (as ``texrepeat``
    scales and offsets it); ``light_dir`` [L, 3] each light's direction (in the frame
    ``RayCamera`` stores it), ``light_diffuse``, ``light_specular``, ``light_ambient``
    [L, 3] its colours (L: the headlight, then the model's lights); ``mount_pos`` [3] (m)
    and ``mount_rot`` [3, 3] the camera moved in its own frame (columns: the moved axes);
    ``ray_scale`` [] tan(fovy' / 2) / tan(fovy / 2) of another field of view; and the
    sensor's ``exposure`` [] (a gain), ``noise`` [] (Gaussian std, of full scale; needs a
    key per frame) and ``gamma`` [] (out = in ** (1 / gamma)).
    """

    rgb: jax.Array | None = None
    base: jax.Array | None = None
    texture: jax.Array | None = None
    light_dir: jax.Array | None = None
    light_diffuse: jax.Array | None = None
    light_specular: jax.Array | None = None
    light_ambient: jax.Array | None = None
    mount_pos: jax.Array | None = None
    mount_rot: jax.Array | None = None
    ray_scale: jax.Array | None = None
    exposure: jax.Array | None = None
    noise: jax.Array | None = None
    gamma: jax.Array | None = None


def poses_of(data) -> Poses:
    """:class:`Poses` of an ``mjx.Data``, a ``State`` (its ``.data``) or a ``mujoco.MjData``.

    MjData arrays are copied (float32) and reshaped to MJX's layout.
    """
    data = getattr(data, "data", data)
    if isinstance(data, mujoco.MjData):
        f32 = np.float32
        return Poses(
            np.array(data.geom_xpos, f32),
            np.array(data.geom_xmat, f32).reshape(-1, 3, 3),
            np.array(data.cam_xpos, f32),
            np.array(data.cam_xmat, f32).reshape(-1, 3, 3),
            np.array(data.mocap_pos, f32),
            np.array(data.mocap_quat, f32),
            np.array(data.xpos, f32),
            np.array(data.xmat, f32).reshape(-1, 3, 3),
        )
    poses = Poses(*(getattr(data, name) for name in Poses._fields))
    # mjx.Data keeps its rotations as [n, 3, 3]; a flat [n, 9] (a C layout) is reshaped.
    return poses._replace(
        geom_xmat=_mat3(poses.geom_xmat), cam_xmat=_mat3(poses.cam_xmat), xmat=_mat3(poses.xmat)
    )


def stack_poses(poses: list[Poses]) -> Poses:
    """Stack single-env :class:`Poses` into a batch ([B] leading axis), as numpy."""
    return Poses(*(np.stack(field) for field in zip(*poses, strict=True)))


def as_jax(poses: Poses) -> Poses:
    """``poses`` with every field a ``jax.Array``."""
    return Poses(*(jnp.asarray(x) for x in poses))


def _mat3(x):
    """Rotations [..., 3, 3] from [..., 3, 3] or flat [..., 9]."""
    return x.reshape(*x.shape[:-1], 3, 3) if x.shape[-1] == 9 else x


def or_default(value, default):
    """``value``, or ``default`` where a ``Looks`` field is None."""
    return default if value is None else value


def ray_scale(looks: Looks | None):
    """The [3] scale of the rays' (x, y, z) for ``looks``' field of view, or None."""
    if looks is None or looks.ray_scale is None:
        return None
    s = jnp.asarray(looks.ray_scale, jnp.float32)
    return jnp.stack([s, s, jnp.ones_like(s)], -1)


def scaled(rays, scale):
    """Constant rays (numpy [..., 3]) times ``scale`` [3], or as they are when it is None."""
    return jnp.asarray(rays) if scale is None else jnp.asarray(rays) * scale
