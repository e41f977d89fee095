"""A batched camera in JAX: one ray per pixel, no GL, inside the jitted step.

``RayCamera(mj_model, height, width)`` draws a model's camera from the poses in an
``mjx.Data`` (or anything with the fields of :class:`Poses`): ``segment(data)`` gives
the geom id of each pixel (int32 ``[H, W]``, -1 for sky), ``render(data)`` its colour
(uint8 ``[H, W, 3]``), ``depth(data)`` its depth (float32 ``[H, W]``, m along the
camera axis, ``inf`` for sky). All three are for one env and ``vmap``; ``render_batch``
and ``segment_batch`` take a batched ``Data`` ([B] leading axis) and go through it
in chunks, with the geoms culled per image tile.

What it draws, read from the ``MjModel`` at construction (no code knows the robot):
  - geoms MuJoCo's default renderer shows: groups 0-2 (``mjvOption``'s default), rgba
    (or material) alpha above 0; planes, spheres, capsules, ellipsoids and boxes
    (a visible geom of another type raises ``ValueError``);
  - each ray's first front-facing hit at a depth in ``[znear, zfar] * extent``, as
    OpenGL's clipping and back-face culling give it (a geom cut by the near plane is
    seen through, as in MuJoCo's renderer);
  - colour as MuJoCo's classic renderer lights it (fixed-function OpenGL, evaluated
    per pixel rather than per vertex): emission, and for the headlight and every
    directional or spot light an ambient, a diffuse and a specular term, of the geom's
    rgba or its material's; a material's 2D texture (the floor's checker) mapped as
    MuJoCo maps it (``texrepeat``, ``texuniform``; checked on planes, the other
    primitives follow the same object-linear rule) and filtered like
    ``GL_LINEAR_MIPMAP_LINEAR``; a plane seen from behind at 30 % (its alpha there:
    planes are hit from both sides, as MuJoCo draws them, where ``mjx.ray`` takes only
    their front); a partly transparent geom drawn opaque;
  - the background black, as MuJoCo's renderer clears it (no skybox texture is
    drawn: the project's GL renderer turns the skybox off).

Poses: geoms of mocap bodies are placed from ``mocap_pos`` / ``mocap_quat`` (the env
moves the ball and the trees after the physics step), every other geom from
``geom_xpos`` / ``geom_xmat`` and the camera from ``cam_xpos`` / ``cam_xmat``: the
poses the env's ``alpha`` is computed from. After ``mjx.step`` those are the last
substep's kinematics, one physics substep behind ``qpos``.

How it is fast (docs/BENCHMARKS.md): everything is done in the camera's frame, where
each pixel's ray is a constant ``(x, y, -1)`` (its parameter is the depth); geoms
welded to the camera that never reach past the near plane are dropped at
construction; each ray-geom test is a closed form over the geoms of one type, and
the nearest hit is found by one integer ``min`` over (depth bits | geom index) keys,
so XLA fuses a type's tests and their reduction into one kernel; ``render_batch``
bins the geoms into screen tiles (the projection of their camera-frame bounding
boxes) and tests only the ``max_per_tile`` nearest of each type in each tile,
falling back to all geoms for a chunk where a tile holds more.

Checked against ``mjx.ray`` (distances and geom ids) and against MuJoCo's OpenGL
segmentation (``scripts/check_raycam.py``, ``tests/test_raycam.py``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from pentapede.camera_setup import render_model

HAND_CAMERA = "hand_camera"
SKY = -1  # segment() value where no geom is hit
PLANE_BACK_ALPHA = 0.3  # MuJoCo draws a plane seen from behind with 0.3 x its alpha

_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
_SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
_CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
_ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
_BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
# Traced in this order; the visible geoms are sorted by it, so each type is a slice.
_TYPES = (_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _BOX)
_TYPE_NAMES = {_PLANE: "plane", _SPHERE: "sphere", _CAPSULE: "capsule"}
_TYPE_NAMES.update({_ELLIPSOID: "ellipsoid", _BOX: "box"})
# Tile-culled types and the most of each tested per tile by default (planes: always all).
DEFAULT_MAX_PER_TILE = {"sphere": 3, "capsule": 8, "ellipsoid": 4, "box": 4}

# Columns of RayCamera._look: rgb, base colour (emission + ambient), specular,
# shininess, texture row (-1: none), texture scale (2) and offset (2), type, size (3).
_LOOK_BASE, _LOOK_SPEC, _LOOK_SHINE, _LOOK_TEX, _LOOK_TEXSCALE = 3, 6, 7, 8, 9
_LOOK_KIND, _LOOK_SIZE = 13, 14
_MISS = np.int32(np.iinfo(np.int32).max)  # key of a ray that hits nothing
_EPS = 1e-12
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)  # MuJoCo's "no rgba given"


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
    (``pentapede.image_randomization`` draws them). A field left None keeps the model's.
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


def _mat3(x):
    """Rotations [..., 3, 3] from [..., 3, 3] or flat [..., 9]."""
    return x.reshape(*x.shape[:-1], 3, 3) if x.shape[-1] == 9 else x


def _quat_to_mat(q: jax.Array) -> jax.Array:
    """Unit quaternions [..., 4] (w x y z) -> rotation matrices [..., 3, 3]."""
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


def _dot(a, b):
    return jnp.sum(a * b, axis=-1)


# ----------------------------------------------------------------------- ray tests
# Each takes ray directions ``d`` [..., 1, 3] (camera frame, z = -1, so a hit's
# parameter t is its depth), their squared lengths ``dd`` [..., 1] and per-geom
# parameters [..., K, n] from ``_derived``; it returns the entry depth [..., K]
# (inf where the ray misses the geom's front faces). Origin: the camera, at 0.


def _hit_plane(d, dd, g):
    # g: centre (3), normal (3), x axis (3), y axis (3), half sizes (2; 0 = infinite)
    c, n, ex, ey, size = g[..., 0:3], g[..., 3:6], g[..., 6:9], g[..., 9:12], g[..., 12:14]
    nd = _dot(n, d)
    t = _dot(n, c) / jnp.where(jnp.abs(nd) < _EPS, _EPS, nd)
    p = t[..., None] * d - c
    inside = (size[..., 0] <= 0) | (jnp.abs(_dot(p, ex)) <= size[..., 0])
    inside &= (size[..., 1] <= 0) | (jnp.abs(_dot(p, ey)) <= size[..., 1])
    return jnp.where((jnp.abs(nd) >= _EPS) & (t > 0) & inside, t, jnp.inf)


def _hit_sphere(d, dd, g):
    # g: centre (3), radius^2 - |c|^2 (1): |t d - c|^2 = r^2
    c, q = g[..., 0:3], g[..., 3]
    b = _dot(d, c)
    disc = b * b + dd * q
    t = (b - jnp.sqrt(jnp.maximum(disc, 0.0))) / dd
    return jnp.where((disc >= 0) & (t > 0), t, jnp.inf)


def _hit_capsule(d, dd, g):
    # Entry into the capsule (segment pa -> pb, radius r): the infinite cylinder's entry
    # if it falls between the ends, else the entry into the sphere of the end it passed.
    # g: oa = -pa (3), ba = pb - pa (3), |ba|^2, ba.oa, cylinder c, bottom c, top c.
    oa, ba = g[..., 0:3], g[..., 3:6]
    baba, baoa, c_cyl, c_bot, c_top = g[..., 6], g[..., 7], g[..., 8], g[..., 9], g[..., 10]
    bard = _dot(ba, d)
    rdoa = _dot(d, oa)
    a = baba * dd - bard * bard
    b = baba * rdoa - baoa * bard
    disc = b * b - a * c_cyl
    t_body = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / jnp.where(a < _EPS, _EPS, a)
    y = baoa + t_body * bard
    body = (disc >= 0) & (a >= _EPS) & (y > 0) & (y < baba)
    bottom = jnp.where(a >= _EPS, y <= 0, bard > 0)
    b2 = jnp.where(bottom, rdoa, rdoa - bard)
    c2 = jnp.where(bottom, c_bot, c_top)
    disc2 = b2 * b2 - dd * c2
    t_cap = (-b2 - jnp.sqrt(jnp.maximum(disc2, 0.0))) / dd
    t = jnp.where(body, t_body, t_cap)
    hit = jnp.where(body, True, (disc >= 0) & (disc2 >= 0))
    return jnp.where(hit & (t > 0), t, jnp.inf)


def _local_ray(d, g):
    """The ray in a geom's frame: origin o = -M^T c (g[9:12]) and direction M^T d."""
    m = g[..., 0:9]
    dl = jnp.stack([_dot(m[..., 3 * i : 3 * i + 3], d) for i in range(3)], -1)
    return g[..., 9:12], dl


def _hit_ellipsoid(d, dd, g):
    # g: M^T rows scaled by 1/size (9), -M^T c / size (3): a unit sphere at the origin
    o, dl = _local_ray(d, g)
    a = _dot(dl, dl)
    b = _dot(o, dl)
    disc = b * b - a * (_dot(o, o) - 1.0)
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / a
    return jnp.where((disc >= 0) & (t > 0), t, jnp.inf)


def _hit_box(d, dd, g):
    # Slabs in the box frame. g: M^T rows (9), -M^T c (3), half sizes (3)
    o, dl = _local_ray(d, g)
    size = g[..., 12:15]
    dl = jnp.where(jnp.abs(dl) < _EPS, _EPS, dl)
    t1 = (-size - o) / dl
    t2 = (size - o) / dl
    t_near = jnp.max(jnp.minimum(t1, t2), -1)
    t_far = jnp.min(jnp.maximum(t1, t2), -1)
    return jnp.where((t_near <= t_far) & (t_near > 0), t_near, jnp.inf)


_HIT = {_PLANE: _hit_plane, _SPHERE: _hit_sphere, _CAPSULE: _hit_capsule}
_HIT.update({_ELLIPSOID: _hit_ellipsoid, _BOX: _hit_box})


def _derived(kind: int, c, m, size) -> jax.Array:
    """Per-geom constants of a type's ray test: [G, n] from camera-frame centres c [G, 3],
    rotations m [G, 3, 3] (columns: geom axes) and MuJoCo sizes [G, 3]."""
    if kind == _PLANE:
        return jnp.concatenate([c, m[..., 2], m[..., 0], m[..., 1], size[..., :2]], -1)
    if kind == _SPHERE:
        return jnp.concatenate([c, (size[..., 0] ** 2 - _dot(c, c))[..., None]], -1)
    if kind == _CAPSULE:
        r, h = size[..., 0], size[..., 1]
        axis = m[..., 2]
        pa = c - h[..., None] * axis
        oa = -pa
        ba = 2.0 * h[..., None] * axis
        baba = 4.0 * h * h
        baoa = _dot(ba, oa)
        oaoa = _dot(oa, oa)
        ob = oa - ba
        c_cyl = baba * oaoa - baoa * baoa - r * r * baba
        scalars = [baba, baoa, c_cyl, oaoa - r * r, _dot(ob, ob) - r * r]
        return jnp.concatenate([oa, ba, jnp.stack(scalars, -1)], -1)
    mt = jnp.swapaxes(m, -1, -2)  # rows: the geom axes in the camera frame
    o = -jnp.einsum("gij,gj->gi", mt, c)
    if kind == _ELLIPSOID:
        inv = 1.0 / size
        return jnp.concatenate([(mt * inv[..., None]).reshape(-1, 9), o * inv], -1)
    return jnp.concatenate([mt.reshape(-1, 9), o, size], -1)


def _pack(t: jax.Array, index, bits: int) -> jax.Array:
    """Sort keys: the depth's float bits with its low ``bits`` bits replaced by ``index``.

    Positive floats order as their int32 bits, so the min key is the nearest hit (to a
    relative 2**(bits - 23)); misses get ``_MISS``.
    """
    mask = (1 << bits) - 1
    key = (jax.lax.bitcast_convert_type(t, jnp.int32) & ~mask) | index
    return jnp.where(jnp.isfinite(t), key, _MISS)


def _unpack(key: jax.Array, bits: int):
    """(index [...] int32, depth [...] float32 or inf) of sort keys."""
    mask = (1 << bits) - 1
    depth = jax.lax.bitcast_convert_type(key & ~mask, jnp.float32)
    hit = key != _MISS
    return jnp.where(hit, key & mask, 0), jnp.where(hit, depth, jnp.inf)


# ------------------------------------------------------------------------ textures
class _Textures(NamedTuple):
    """2D textures with their mip levels, flattened: texels [N, 12] in [0, 1] (each
    texel's RGB, then its right, lower and lower-right neighbours'); per texture and
    level, offset / width / height [ntex, L] (int32) and levels [ntex]."""

    texels: np.ndarray
    offset: np.ndarray
    width: np.ndarray
    height: np.ndarray
    levels: np.ndarray


_QUAD = ((0, 0), (0, 1), (1, 0), (1, 1))  # (row, column) offsets of a bilinear sample's texels


def _mip_levels(image: np.ndarray) -> list[np.ndarray]:
    """``glGenerateMipmap``'s pyramid of a [h, w, 3] image: 2 x 2 box filter to 1 x 1."""
    levels = [image]
    while max(image.shape[:2]) > 1:
        h, w = image.shape[:2]
        h2, w2 = max(1, h // 2), max(1, w // 2)
        ys, xs = (2 if h > 1 else 1), (2 if w > 1 else 1)
        image = image[: h2 * ys, : w2 * xs].reshape(h2, ys, w2, xs, 3).mean(axis=(1, 3))
        levels.append(image)
    return levels


def _srgb_to_linear(x: np.ndarray) -> np.ndarray:
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def _textures(m: mujoco.MjModel, used: list[int]) -> tuple[_Textures, dict[int, int]]:
    """The 2D textures in ``used`` (texture ids), and texture id -> row of the tables."""
    chunks, rows, offset = [], [], 0
    tables = {"offset": [], "width": [], "height": []}
    n_levels = []
    for tex in used:
        w, h, nc = int(m.tex_width[tex]), int(m.tex_height[tex]), int(m.tex_nchannel[tex])
        adr = int(m.tex_adr[tex])
        raw = m.tex_data[adr : adr + w * h * nc].reshape(h, w, nc)[..., :3]
        image = raw.astype(np.float64) / 255.0
        if int(m.tex_colorspace[tex]) == int(mujoco.mjtColorSpace.mjCOLORSPACE_SRGB):
            image = _srgb_to_linear(image)
        levels = _mip_levels(image)
        offs, ws, hs = [], [], []
        for level in levels:
            offs.append(offset)
            hs.append(level.shape[0])
            ws.append(level.shape[1])
            # Each texel with its right, lower and lower-right neighbours (GL_REPEAT),
            # so that a bilinear sample is one gather.
            quad = [np.roll(level, (-dy, -dx), (0, 1)) for dy, dx in _QUAD]
            chunks.append(np.concatenate(quad, -1).reshape(-1, 12))
            offset += level.shape[0] * level.shape[1]
        tables["offset"].append(offs)
        tables["width"].append(ws)
        tables["height"].append(hs)
        n_levels.append(len(levels))
        rows.append(tex)
    depth = max(n_levels, default=1)

    def pad(rows_):
        return np.array([r + [r[-1]] * (depth - len(r)) for r in rows_] or [[0]], np.int32)

    texels = np.concatenate(chunks).astype(np.float32) if chunks else np.zeros((1, 12), np.float32)
    out = _Textures(
        texels,
        pad(tables["offset"]),
        pad(tables["width"]),
        pad(tables["height"]),
        np.array(n_levels or [1], np.int32),
    )
    return out, {tex: i for i, tex in enumerate(rows)}


# -------------------------------------------------------------------------- camera
class RayCamera:
    """Camera ``camera`` of ``mj_model`` drawn by ray casting, ``height`` x ``width`` px.

    Methods for one env (``vmap`` them for a batch): ``segment(data)`` -> int32
    [H, W] geom ids (``SKY`` = -1 where nothing is hit), ``depth(data)`` -> float32
    [H, W] m along the camera axis (``inf`` for sky), ``render(data)`` -> uint8
    [H, W, 3]. ``render_batch`` / ``segment_batch`` take batched data ([B] axis).

    Args:
      mj_model: the model; geoms, materials, textures, lights, the camera's fovy and
        the clip planes (``vis.map.znear`` / ``zfar`` x ``stat.extent``) are read here.
      height, width: image size, px.
      camera: the camera's name.
      tile: side of the square screen tiles ``render_batch`` culls geoms for, px
        (must divide height and width; else the whole image is one tile).
      max_per_tile: per geom type ("sphere", "capsule", "ellipsoid", "box"), the most
        geoms tested in one tile (the nearest ones); a chunk where a tile holds more
        is drawn with every geom. A type with no more geoms than this is not culled.
      chunk: envs drawn at once by ``render_batch``; by default about 4 M pixels.
      specular: add the lights' specular term (MuJoCo's renderer does).
      unroll: test a type's geoms as a chain of minimums (one elementwise kernel;
        twice as fast on the CPU) rather than as a reduction over them.
      near_margin: m; a geom welded to the camera is dropped only if its farthest point
        stays this much before the near plane (a camera whose mount ``Looks`` move needs
        the distance it may move).
    """

    def __init__(
        self,
        mj_model: mujoco.MjModel,
        height: int = 64,
        width: int = 64,
        camera: str = HAND_CAMERA,
        *,
        tile: int = 8,
        max_per_tile: dict[str, int] | None = None,
        chunk: int | None = None,
        specular: bool = True,
        unroll: bool = True,
        near_margin: float = 0.0,
    ):
        m = mj_model
        if height < 1 or width < 1:
            raise ValueError(f"RayCamera: height and width must be >= 1, got {height}x{width}")
        cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam < 0:
            names = [m.camera(i).name for i in range(m.ncam)]
            raise ValueError(f"RayCamera: the model has no camera {camera!r}; it has {names}")
        if int(m.cam_projection[cam]) != int(mujoco.mjtProjection.mjPROJ_PERSPECTIVE):
            raise ValueError(f"RayCamera: camera {camera!r} is not a perspective camera")
        if m.cam_sensorsize[cam][1] > 0:
            raise ValueError(f"RayCamera: camera {camera!r} has a sensor size; only fovy is read")
        self.height, self.width, self.camera_id = height, width, cam
        self.specular, self.unroll, self.near_margin = specular, unroll, near_margin
        self.near = float(m.vis.map.znear * m.stat.extent)  # m, as mjv_cameraFrustum
        self.far = float(m.vis.map.zfar * m.stat.extent)
        self.tan_y = math.tan(math.radians(float(m.cam_fovy[cam])) / 2)
        self.tan_x = self.tan_y * width / height  # MuJoCo matches the viewport's aspect
        self.chunk = chunk or max(1, (1 << 22) // (height * width))

        data = mujoco.MjData(m)
        mujoco.mj_kinematics(m, data)
        mujoco.mj_camlight(m, data)
        self._build_geoms(m, data)
        self._build_lights(m, data)
        self._build_rays()
        self._build_tiles(tile, max_per_tile or DEFAULT_MAX_PER_TILE)

    # ------------------------------------------------------------------- setup
    def _build_geoms(self, m: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Visible geoms sorted by type, and their static colour and texture tables."""
        option = mujoco.MjvOption()
        group_on = np.asarray(option.geomgroup, bool)
        cam_body = int(m.cam_bodyid[self.camera_id])
        cam_pos = data.cam_xpos[self.camera_id]
        cam_mat = data.cam_xmat[self.camera_id].reshape(3, 3)
        rgba = np.array(m.geom_rgba, np.float32)
        emission = np.zeros(m.ngeom, np.float32)
        specular = np.full(m.ngeom, 0.5, np.float32)  # mjv_initGeom's defaults
        shininess = np.full(m.ngeom, 0.5, np.float32)
        texid = np.full(m.ngeom, -1)
        for g in range(m.ngeom):
            mat = int(m.geom_matid[g])
            if mat >= 0:  # setMaterial: the material's, unless the geom gives its own rgba
                if np.array_equal(rgba[g], _DEFAULT_RGBA):
                    rgba[g] = m.mat_rgba[mat]
                emission[g] = m.mat_emission[mat]
                specular[g] = m.mat_specular[mat]
                shininess[g] = m.mat_shininess[mat]
                tex = int(m.mat_texid[mat, int(mujoco.mjtTextureRole.mjTEXROLE_RGB)])
                if tex >= 0 and int(m.tex_type[tex]) == int(mujoco.mjtTexture.mjTEXTURE_2D):
                    texid[g] = tex
        visible = []
        self.dropped = []  # welded to the camera and never past its near plane
        for g in range(m.ngeom):
            group = int(m.geom_group[g])
            if not (0 <= group < len(group_on) and group_on[group]) or rgba[g, 3] <= 0:
                continue
            kind = int(m.geom_type[g])
            if kind not in _TYPES:
                name = m.geom(g).name or f"#{g}"
                raise ValueError(
                    f"RayCamera: visible geom {name} has type "
                    f"{mujoco.mjtGeom(kind).name}; only planes, spheres, capsules, "
                    "ellipsoids and boxes are drawn (hide it in group 3 or change its type)"
                )
            body = int(m.geom_bodyid[g])
            if kind != _PLANE and m.body_weldid[body] == m.body_weldid[cam_body] and body != 0:
                # Rigid with the camera: its camera-frame pose never changes.
                c = (data.geom_xpos[g] - cam_pos) @ cam_mat
                rot = cam_mat.T @ data.geom_xmat[g].reshape(3, 3)
                lo, _ = _aabb_np(kind, c, rot, m.geom_size[g])
                if -lo[2] + self.near_margin < self.near:  # its far point: before the near plane
                    self.dropped.append(g)
                    continue
            visible.append(g)
        order = sorted(visible, key=lambda g: (_TYPES.index(int(m.geom_type[g])), g))
        self.geom_ids = np.array(order, np.int32)  # visible list -> model geom id
        types = np.array([int(m.geom_type[g]) for g in order], np.int32)
        self._types = types
        self._slices = {}
        for kind in _TYPES:
            (idx,) = np.nonzero(types == kind)
            if idx.size:
                self._slices[kind] = slice(int(idx[0]), int(idx[-1]) + 1)
        self.bits = max(1, int(np.ceil(np.log2(len(order) + 1))))
        self._size = np.array(m.geom_size[order], np.float32).reshape(-1, 3)

        # Mocap geoms: placed from mocap_pos / mocap_quat and their offset in the body.
        mocap = np.array([int(m.body_mocapid[m.geom_bodyid[g]]) for g in order], np.int32)
        self._mocap_slots = np.nonzero(mocap >= 0)[0].astype(np.int32)
        self._mocap_ids = mocap[self._mocap_slots]
        local_pos = np.array(m.geom_pos[order], np.float32).reshape(-1, 3)
        local_mat = np.zeros((len(order), 9))
        for i, g in enumerate(order):
            mujoco.mju_quat2Mat(local_mat[i], m.geom_quat[g])
        self._mocap_pos = local_pos[self._mocap_slots]
        self._mocap_mat = local_mat.reshape(-1, 3, 3).astype(np.float32)[self._mocap_slots]

        self._present = tuple(k for k in _TYPES if k in self._slices)
        self._rgba, self._emission = rgba[order], emission[order]
        self._specular, self._shininess = specular[order], 128.0 * shininess[order]

        # Textures (2D, object-linear, as MuJoCo's renderer maps them; planes checked
        # against it): S = 0.5 k0 x + s0, T = -0.5 k1 y + t0, with x, y in the geom frame
        # (m), k = texrepeat (/ the visual size where not texuniform), and the origin at
        # the corner (-size0, +size1) of a finite plane, else (s0, t0) = (-0.5, -0.5).
        used = sorted({int(texid[g]) for g in order if texid[g] >= 0})
        self._tex, row_of = _textures(m, used)
        self._texrow = np.array([row_of.get(int(texid[g]), -1) for g in order], np.int32)
        scale = np.zeros((len(order), 4), np.float32)
        for i, g in enumerate(order):
            if texid[g] < 0:
                continue
            mat = int(m.geom_matid[g])
            size = _visual_size(int(m.geom_type[g]), m.geom_size[g])
            k = np.array(m.mat_texrepeat[mat], np.float64)
            for axis in range(2):
                if not m.mat_texuniform[mat] and size[axis] > 0:
                    k[axis] /= size[axis]
            offset = [-0.5, -0.5]
            if int(m.geom_type[g]) == _PLANE:
                offset = [0.5 * k[a] * size[a] if size[a] > 0 else -0.5 for a in range(2)]
            scale[i] = [*k, *offset]
        self._texscale = scale
        self.has_texture = bool(used)

    def _build_lights(self, m: mujoco.MjModel, data: mujoco.MjData) -> None:
        """The scene's lights as ``mjv_makeLights`` lists them: the headlight, then the
        model's active directional and spot lights (point and image lights: not drawn by
        the classic renderer either)."""
        rows = []  # directional, ambient (3), diffuse (3), specular (3), attenuation (3),
        # cos(cutoff) (-1: none), spot exponent
        self._light_body, self._light_pos, self._light_dir = [], [], []
        head = m.vis.headlight
        if head.active:
            rows.append(
                (1.0, *head.ambient, *head.diffuse, *head.specular, 1.0, 0.0, 0.0, -1.0, 0.0)
            )
            self._light_body.append(-2)  # the camera: along its forward axis
            self._light_pos.append(np.zeros(3))
            self._light_dir.append(np.array([0.0, 0.0, -1.0]))
        spot = int(mujoco.mjtLightType.mjLIGHT_SPOT)
        directional = int(mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
        fixed = int(mujoco.mjtCamLight.mjCAMLIGHT_FIXED)
        for i in range(m.nlight):
            kind = int(m.light_type[i])
            if not m.light_active[i] or kind not in (spot, directional):
                continue
            cutoff = float(m.light_cutoff[i])
            cos_cut = math.cos(math.radians(cutoff)) if cutoff < 180 else -1.0
            rows.append(
                (
                    float(kind == directional),
                    *m.light_ambient[i],
                    *m.light_diffuse[i],
                    *m.light_specular[i],
                    *m.light_attenuation[i],
                    cos_cut,
                    float(m.light_exponent[i]),
                )
            )
            body = int(m.light_bodyid[i])
            if body == 0 or int(m.light_mode[i]) != fixed:
                # World-fixed, or a tracking mode: the pose at qpos0 (the direction of a
                # tracking light is fixed in the world; its position is taken as fixed too).
                self._light_body.append(-1)
                self._light_pos.append(np.array(data.light_xpos[i]))
                self._light_dir.append(np.array(data.light_xdir[i]))
            else:  # rigid on a moving body: its pose in that body's frame
                self._light_body.append(body)
                self._light_pos.append(np.array(m.light_pos[i]))
                self._light_dir.append(np.array(m.light_dir[i]))
        table = np.array(rows, np.float32).reshape(-1, 15)
        self._light_directional = table[:, 0] > 0
        self._light_ambient = table[:, 1:4]
        self._light_diffuse = table[:, 4:7]
        self._light_specular = table[:, 7:10]
        self._light_att = table[:, 10:13]
        self._light_cos_cut = table[:, 13]
        self._light_exp = table[:, 14]
        self._global_ambient = 0.0 if rows else 0.3  # initLights: only without lights
        self._light_body = np.array(self._light_body, np.int32)
        self._light_pos = np.array(self._light_pos, np.float32).reshape(-1, 3)
        self._light_dir = np.array(self._light_dir, np.float32).reshape(-1, 3)

        # One static row per visible geom, gathered once per pixel (columns: _LOOK_*).
        rgb = self._rgba[:, :3]
        ambient = self._global_ambient + self._emission[:, None]
        ambient = ambient + self._light_ambient[self._light_directional].sum(0)
        self.ambient = np.broadcast_to(ambient, rgb.shape).astype(np.float32)  # base / rgb
        self._look = np.concatenate(
            [
                rgb,
                ambient * rgb,  # emission + global and directional-light ambient
                self._specular[:, None],
                self._shininess[:, None],
                self._texrow[:, None],
                self._texscale,
                self._types[:, None],
                self._size,
            ],
            -1,
        ).astype(np.float32)

    def _build_rays(self) -> None:
        """Pixel-centre rays in the camera frame, row-major from the top-left: [H*W, 3]."""
        h, w = self.height, self.width
        x = self.tan_x * (2 * (np.arange(w) + 0.5) / w - 1)
        y = self.tan_y * (1 - 2 * (np.arange(h) + 0.5) / h)
        xx, yy = np.meshgrid(x, y)
        self._rays = np.stack([xx, yy, -np.ones_like(xx)], -1).reshape(-1, 3).astype(np.float32)
        # One pixel step in the camera frame (for texture footprints)
        self._step_x = np.array([2 * self.tan_x / w, 0.0, 0.0], np.float32)
        self._step_y = np.array([0.0, -2 * self.tan_y / h, 0.0], np.float32)

    def _build_tiles(self, tile: int, max_per_tile: dict[str, int]) -> None:
        h, w = self.height, self.width
        if tile < 1 or h % tile or w % tile:
            tile_h, tile_w = h, w
        else:
            tile_h = tile_w = tile
        self.tile = (tile_h, tile_w)
        ty, tx = h // tile_h, w // tile_w
        self.num_tiles = ty * tx
        rays = self._rays.reshape(ty, tile_h, tx, tile_w, 3).transpose(0, 2, 1, 3, 4)
        self._tile_rays = rays.reshape(self.num_tiles, tile_h * tile_w, 3)
        # Each tile's pixel-centre range, in pixel units: columns [c0, c1], rows [r0, r1].
        r0, c0 = np.meshgrid(np.arange(ty) * tile_h, np.arange(tx) * tile_w, indexing="ij")
        self._tile_c0 = c0.reshape(-1).astype(np.float32)
        self._tile_r0 = r0.reshape(-1).astype(np.float32)
        self._tile_c1 = self._tile_c0 + tile_w - 1
        self._tile_r1 = self._tile_r0 + tile_h - 1
        unknown = set(max_per_tile) - {"sphere", "capsule", "ellipsoid", "box"}
        if unknown:
            raise ValueError(f"RayCamera: max_per_tile has unknown geom types {sorted(unknown)}")
        self.max_per_tile = {}
        for kind, sl in self._slices.items():
            limit = max_per_tile.get(_TYPE_NAMES[kind], DEFAULT_MAX_PER_TILE.get(_TYPE_NAMES[kind]))
            if kind != _PLANE and limit is not None and sl.stop - sl.start > limit:
                self.max_per_tile[kind] = int(limit)

    @property
    def light_directional(self) -> np.ndarray:
        """bool [L]: which of ``Looks``' lights are directional (else spot lights)."""
        return self._light_directional.copy()

    @property
    def light_headlight(self) -> np.ndarray:
        """bool [L]: which of ``Looks``' lights is the headlight (fixed to the camera)."""
        return self._light_body == -2

    @property
    def textured(self) -> np.ndarray:
        """bool [G]: which visible geoms carry a 2D texture."""
        return self._texrow >= 0

    def nominal_looks(self) -> Looks:
        """The model's own looks, every field filled (numpy, one env): a draw of zero ranges."""
        f32 = np.float32
        return Looks(
            rgb=self._look[:, 0:3].copy(),
            base=self._look[:, _LOOK_BASE : _LOOK_BASE + 3].copy(),
            texture=self._texscale.copy(),
            light_dir=self._light_dir.copy(),
            light_diffuse=self._light_diffuse.copy(),
            light_specular=self._light_specular.copy(),
            light_ambient=self._light_ambient.copy(),
            mount_pos=np.zeros(3, f32),
            mount_rot=np.eye(3, dtype=f32),
            ray_scale=f32(1.0),
            exposure=f32(1.0),
            noise=f32(0.0),
            gamma=f32(1.0),
        )

    # --------------------------------------------------------------- per frame
    def _mount(self, poses: Poses, looks: Looks | None) -> Poses:
        """``poses`` with the camera moved by ``looks``' mount (in its own frame)."""
        if looks is None or (looks.mount_pos is None and looks.mount_rot is None):
            return poses
        poses = Poses(*(jnp.asarray(x) for x in poses))
        cam = self.camera_id
        pos, mat = poses.cam_xpos[cam], poses.cam_xmat[cam]
        if looks.mount_pos is not None:
            pos = pos + mat @ looks.mount_pos
        if looks.mount_rot is not None:
            mat = mat @ looks.mount_rot
        return poses._replace(
            cam_xpos=poses.cam_xpos.at[cam].set(pos), cam_xmat=poses.cam_xmat.at[cam].set(mat)
        )

    def _camera_frame(self, poses: Poses):
        """Camera-frame centres [G, 3] and rotations [G, 3, 3] of the visible geoms, the
        camera's world rotation [3, 3] and position [3]."""
        poses = Poses(*(jnp.asarray(x) for x in poses))
        ids = self.geom_ids
        pos = poses.geom_xpos[ids]
        mat = poses.geom_xmat[ids]
        if self._mocap_slots.size:
            rot = _quat_to_mat(poses.mocap_quat[self._mocap_ids])
            mpos = poses.mocap_pos[self._mocap_ids] + jnp.einsum("gij,gj->gi", rot, self._mocap_pos)
            pos = pos.at[self._mocap_slots].set(mpos)
            mat = mat.at[self._mocap_slots].set(rot @ self._mocap_mat)
        cam_pos = poses.cam_xpos[self.camera_id]
        cam_mat = poses.cam_xmat[self.camera_id]
        c = (pos - cam_pos) @ cam_mat  # = cam_mat^T (pos - cam_pos), row by row
        m = jnp.einsum("ji,gjk->gik", cam_mat, mat)
        return c, m, cam_mat, cam_pos

    def _params(self, poses: Poses):
        """Per type: the derived ray-test constants [G_type, n] (materialised once a frame)."""
        c, m, _, _ = self._camera_frame(poses)
        size = jnp.asarray(self._size)
        out = {k: _derived(k, c[sl], m[sl], size[sl]) for k, sl in self._slices.items()}
        return jax.lax.optimization_barrier(out), (c, m)

    def _keys(self, d, dd, kind: int, g, index, valid=True) -> jax.Array:
        """Min sort key over the geoms ``g`` [..., K, n] (visible-list ``index`` [..., K];
        ``valid`` [..., K] masks empty slots)."""
        if not self.unroll:  # one reduction over the K axis
            t = _HIT[kind](d, dd, g)
            t = jnp.where(valid & (t >= self.near) & (t <= self.far), t, jnp.inf)
            return jnp.min(_pack(t, index, self.bits), axis=-1)
        # A chain of minimums over the K slots: one elementwise kernel per type.
        k = g.shape[-2]
        index = jnp.broadcast_to(index, (*index.shape[:-1], k))
        valid = jnp.broadcast_to(valid, index.shape)
        key = None
        for j in range(k):
            t = _HIT[kind](d[..., 0, :], dd[..., 0], g[..., j, :])
            t = jnp.where(valid[..., j] & (t >= self.near) & (t <= self.far), t, jnp.inf)
            kj = _pack(t, index[..., j], self.bits)
            key = kj if key is None else jnp.minimum(key, kj)
        return key

    def _trace_dense(self, params, scale=None) -> jax.Array:
        """Sort keys [H*W] testing every visible geom (rays scaled by ``scale`` [3], if given:
        another field of view)."""
        d = _scaled(self._rays, scale)[:, None, :]
        dd = jnp.sum(d * d, -1)
        key = jnp.full(self._rays.shape[0], _MISS)
        for kind, sl in self._slices.items():
            index = jnp.arange(sl.start, sl.stop, dtype=jnp.int32)
            key = jnp.minimum(key, self._keys(d, dd, kind, params[kind][None], index))
        return key

    def _screen_rects(self, c, m, scale=None):
        """Pixel-centre ranges (columns c0..c1, rows r0..r1) the visible geoms can cover,
        and their nearest depth: each [G]; empty (c0 > c1) when out of the depth range."""
        tan_x, tan_y = self.tan_x, self.tan_y
        if scale is not None:
            tan_x, tan_y = tan_x * scale[0], tan_y * scale[1]
        lo, hi = _aabb(self._types, c, m, jnp.asarray(self._size))
        z_far = -lo[:, 2]  # depths of the box's far and near faces
        z_near = jnp.maximum(-hi[:, 2], self.near)
        live = (z_far >= self.near) & (z_near <= self.far)
        z_near = jnp.where(live, z_near, 1.0)
        z_far = jnp.maximum(z_far, z_near)
        # min / max of x / z over the box (z > 0): at its corners
        u_lo = jnp.minimum(lo[:, 0] / z_near, lo[:, 0] / z_far)
        u_hi = jnp.maximum(hi[:, 0] / z_near, hi[:, 0] / z_far)
        v_lo = jnp.minimum(lo[:, 1] / z_near, lo[:, 1] / z_far)
        v_hi = jnp.maximum(hi[:, 1] / z_near, hi[:, 1] / z_far)
        half_w, half_h = self.width / 2, self.height / 2
        margin = 0.05  # px: float error at a tile's edge must not drop a geom
        col0 = (u_lo / tan_x + 1) * half_w - 0.5 - margin
        col1 = (u_hi / tan_x + 1) * half_w - 0.5 + margin
        row0 = (1 - v_hi / tan_y) * half_h - 0.5 - margin
        row1 = (1 - v_lo / tan_y) * half_h - 0.5 + margin
        col0 = jnp.where(live, col0, jnp.inf)
        return col0, col1, row0, row1, z_near

    def _trace_tiled(self, params, c, m, scale=None):
        """Sort keys [H*W] testing, per tile and type, the nearest geoms whose screen box
        meets the tile; and whether some tile held more than ``max_per_tile``."""
        col0, col1, row0, row1, z_near = self._screen_rects(c, m, scale)
        overlap = (
            (col0[None] <= self._tile_c1[:, None])
            & (col1[None] >= self._tile_c0[:, None])
            & (row0[None] <= self._tile_r1[:, None])
            & (row1[None] >= self._tile_r0[:, None])
        )  # [T, G]
        d = _scaled(self._tile_rays, scale)[:, :, None, :]  # [T, Pt, 1, 3]
        dd = jnp.sum(d * d, -1)
        key = jnp.full(self._tile_rays.shape[:2], _MISS)
        overflow = jnp.zeros((), bool)
        for kind, sl in self._slices.items():
            g = params[kind]
            if kind in self.max_per_tile:
                k = self.max_per_tile[kind]
                hits = overlap[:, sl]
                overflow |= jnp.any(jnp.sum(hits, -1) > k)
                score = jnp.where(hits, -z_near[sl][None], -jnp.inf)
                top, idx = jax.lax.top_k(score, k)  # [T, k]: the nearest k in each tile
                index = (idx + sl.start).astype(jnp.int32)[:, None, :]
                valid = jnp.isfinite(top)[:, None, :]
                key = jnp.minimum(key, self._keys(d, dd, kind, g[idx][:, None], index, valid))
            else:
                index = jnp.arange(sl.start, sl.stop, dtype=jnp.int32)
                key = jnp.minimum(key, self._keys(d, dd, kind, g[None, None], index))
        ty, tx = self.height // self.tile[0], self.width // self.tile[1]
        key = key.reshape(ty, tx, self.tile[0], self.tile[1]).transpose(0, 2, 1, 3)
        return key.reshape(-1), overflow

    def _shade(
        self, poses: Poses, key: jax.Array, c, m, looks: Looks | None = None, noise_key=None
    ) -> jax.Array:
        """uint8 [H*W, 3] colours of the pixels whose nearest hits are ``key`` [H*W]
        (``looks``: one env's; ``noise_key``: this frame's, for ``looks.noise``)."""
        looks = looks or Looks()
        idx, t = _unpack(key, self.bits)
        hit = key != _MISS
        t = jnp.where(hit, t, 1.0)
        scale = _ray_scale(looks)
        d = _scaled(self._rays, scale)
        p = t[:, None] * d  # hit points, camera frame
        look = jnp.asarray(self._look)
        for column, value in ((0, looks.rgb), (_LOOK_BASE, looks.base)):
            if value is not None:
                look = look.at[:, column : column + 3].set(value)
        if looks.texture is not None:
            look = look.at[:, _LOOK_TEXSCALE : _LOOK_TEXSCALE + 4].set(looks.texture)
        look = look[idx]  # one gather of the per-geom tables: [P, 17]
        frame = jnp.concatenate([c, m.reshape(-1, 9)], -1)[idx]  # and of the poses: [P, 12]
        rgb, kind = look[:, 0:3], look[:, _LOOK_KIND]
        cg, mg = frame[:, 0:3], frame[:, 3:12].reshape(-1, 3, 3)
        n = _normals(self._present, kind, p, cg, mg, look[:, _LOOK_SIZE : _LOOK_SIZE + 3])
        # A plane seen from behind: lit with its front normal (no two-sided lighting in
        # MuJoCo's renderer) and drawn at PLANE_BACK_ALPHA over the black background.
        facing = (kind != _PLANE) | (_dot(n, d) < 0)
        view = -d / jnp.linalg.norm(d, axis=-1, keepdims=True)

        light_pos, light_dir = self._lights_camera_frame(poses, looks.light_dir)
        diffuse = _or(looks.light_diffuse, self._light_diffuse)
        specular = _or(looks.light_specular, self._light_specular)
        light_ambient = _or(looks.light_ambient, self._light_ambient)
        # emission + global ambient + the directional lights' ambient: a per-geom constant
        colour = look[:, _LOOK_BASE : _LOOK_BASE + 3]
        for i in range(self._light_pos.shape[0]):
            if self._light_directional[i]:
                to_light = -light_dir[i]
                gain = None
                ambient = 0.0  # folded into the base colour
            else:
                offset = light_pos[i] - p
                dist = jnp.linalg.norm(offset, axis=-1)
                to_light = offset / jnp.maximum(dist, _EPS)[:, None]
                a0, a1, a2 = self._light_att[i]
                gain = 1.0 / (a0 + a1 * dist + a2 * dist * dist)
                cos_spot = -_dot(to_light, light_dir[i])
                spot = jnp.where(
                    cos_spot >= self._light_cos_cut[i],
                    jnp.maximum(cos_spot, 0.0) ** self._light_exp[i],
                    0.0,
                )
                gain = (gain * spot)[:, None]
                ambient = jnp.asarray(light_ambient[i]) * rgb
            n_l = _dot(n, to_light)
            term = ambient + jnp.maximum(n_l, 0.0)[:, None] * diffuse[i] * rgb
            if self.specular:
                half = to_light + view
                half = half / jnp.maximum(jnp.linalg.norm(half, axis=-1, keepdims=True), _EPS)
                n_h = jnp.maximum(_dot(n, half), 0.0)
                highlight = jnp.where(n_l > 0, n_h ** look[:, _LOOK_SHINE], 0.0)
                highlight = highlight * look[:, _LOOK_SPEC]
                term = term + highlight[:, None] * specular[i]
            colour = colour + (term if gain is None else gain * term)
        colour = jnp.clip(colour, 0.0, 1.0)
        if self.has_texture:
            colour = colour * self._texture(look, t, p, d, n, cg, mg, scale)
        back = jnp.where(facing, 1.0, PLANE_BACK_ALPHA)
        colour = jnp.where(hit, back, 0.0)[:, None] * colour  # the background: black
        colour = _sensor(colour, looks, noise_key)
        return jnp.round(colour * 255.0).astype(jnp.uint8)

    def _lights_camera_frame(self, poses: Poses, light_dir=None):
        """Light positions and directions [nlight, 3] in the camera frame (``light_dir``:
        other directions, as ``Looks.light_dir``)."""
        poses = Poses(*(jnp.asarray(x) for x in poses))
        cam_mat, cam_pos = poses.cam_xmat[self.camera_id], poses.cam_xpos[self.camera_id]
        body = self._light_body
        pos = jnp.asarray(self._light_pos)
        direction = jnp.asarray(_or(light_dir, self._light_dir))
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
        dir_c = dir_c / jnp.maximum(jnp.linalg.norm(dir_c, axis=-1, keepdims=True), _EPS)
        return pos_c, dir_c

    def _texture(self, look, t, p, d, n, cg, mg, scale=None) -> jax.Array:
        """Texture colour [P, 3] (1 for untextured geoms), trilinear over the mip levels."""
        tex = self._tex
        row = look[:, _LOOK_TEX].astype(jnp.int32)
        textured = row >= 0
        row = jnp.maximum(row, 0)
        k = look[:, _LOOK_TEXSCALE : _LOOK_TEXSCALE + 2]
        offset = look[:, _LOOK_TEXSCALE + 2 : _LOOK_TEXSCALE + 4]
        rel = p - cg
        ex, ey = mg[:, :, 0], mg[:, :, 1]
        s = 0.5 * k[:, 0] * _dot(rel, ex) + offset[:, 0]
        u = -0.5 * k[:, 1] * _dot(rel, ey) + offset[:, 1]
        # Footprint of one pixel on the surface (its tangent plane), in texture units.
        nd = _dot(n, d)
        nd = jnp.where(jnp.abs(nd) < 1e-6, -1e-6, nd)
        width0 = jnp.asarray(tex.width)[row, 0].astype(jnp.float32)
        height0 = jnp.asarray(tex.height)[row, 0].astype(jnp.float32)
        rho = jnp.zeros_like(t)
        for step in (_scaled(self._step_x, scale), _scaled(self._step_y, scale)):
            dp = t[:, None] * (step - d * (_dot(n, step) / nd)[:, None])
            ds = 0.5 * k[:, 0] * _dot(dp, ex) * width0
            du = 0.5 * k[:, 1] * _dot(dp, ey) * height0
            rho = jnp.maximum(rho, jnp.sqrt(ds * ds + du * du))
        top = (jnp.asarray(tex.levels)[row] - 1).astype(jnp.float32)
        lod = jnp.clip(jnp.log2(jnp.maximum(rho, 1e-6)), 0.0, top)
        level0 = jnp.floor(lod).astype(jnp.int32)
        level1 = jnp.minimum(level0 + 1, top.astype(jnp.int32))
        frac = (lod - level0)[:, None]
        colour = (1 - frac) * self._bilinear(row, level0, s, u) + frac * self._bilinear(
            row, level1, s, u
        )
        return jnp.where(textured[:, None], colour, 1.0)

    def _bilinear(self, row, level, s, u) -> jax.Array:
        """GL_LINEAR sample [P, 3] of texture ``row`` at ``level``, GL_REPEAT wrapping."""
        tex = self._tex
        offset = jnp.asarray(tex.offset)[row, level]
        w = jnp.asarray(tex.width)[row, level]
        h = jnp.asarray(tex.height)[row, level]
        x = s * w - 0.5
        y = u * h - 0.5
        x0, y0 = jnp.floor(x), jnp.floor(y)
        fx, fy = (x - x0)[:, None], (y - y0)[:, None]
        x0 = jnp.mod(x0.astype(jnp.int32), w)
        y0 = jnp.mod(y0.astype(jnp.int32), h)
        quad = jnp.asarray(tex.texels)[offset + y0 * w + x0]  # [P, 12]: _QUAD's texels
        top = (1 - fx) * quad[:, 0:3] + fx * quad[:, 3:6]
        bottom = (1 - fx) * quad[:, 6:9] + fx * quad[:, 9:12]
        return (1 - fy) * top + fy * bottom

    # ---------------------------------------------------------------------- API
    # ``looks``: a ``Looks`` of one env (of a batch: [B] leading axes), None for the model's;
    # ``key``: the frame's PRNG key (a batch's: [B, 2]), for the sensor noise of ``looks``.
    def _frame_keys(self, data, looks: Looks | None):
        poses = self._mount(poses_of(data), looks)
        params, (c, m) = self._params(poses)
        return poses, self._trace_dense(params, _ray_scale(looks)), c, m

    def segment(self, data, looks: Looks | None = None) -> jax.Array:
        """Geom id of each pixel: int32 [H, W], ``SKY`` (-1) where nothing is hit."""
        _, key, _, _ = self._frame_keys(data, looks)
        return self._segment_of(key)

    def depth(self, data, looks: Looks | None = None) -> jax.Array:
        """Depth of each pixel's hit along the camera axis: float32 [H, W], m (inf: sky)."""
        _, key, _, _ = self._frame_keys(data, looks)
        return _unpack(key, self.bits)[1].reshape(self.height, self.width)

    def render(self, data, looks: Looks | None = None, key=None) -> jax.Array:
        """The picture: uint8 [H, W, 3] RGB."""
        poses, keys, c, m = self._frame_keys(data, looks)
        return self._shade(poses, keys, c, m, looks, key).reshape(self.height, self.width, 3)

    def _segment_of(self, key):
        idx, _ = _unpack(key, self.bits)
        gid = jnp.where(key != _MISS, jnp.asarray(self.geom_ids)[idx], SKY)
        return gid.reshape(self.height, self.width)

    def _batch_keys(self, poses: Poses, looks: Looks | None):
        """Sort keys [B, H*W] of a chunk of (mounted) poses, tile-culled unless a tile
        overflows."""
        params, (c, m) = jax.vmap(self._params)(poses)
        scale = _ray_scale(looks)  # [B, 3] or None
        dense = lambda: jax.vmap(self._trace_dense)(params, scale)  # noqa: E731
        if not self.max_per_tile:
            return dense(), c, m, jnp.zeros((), bool)
        key, overflow = jax.vmap(self._trace_tiled)(params, c, m, scale)
        overflow = jnp.any(overflow)
        key = jax.lax.cond(overflow, dense, lambda: key)
        return key, c, m, overflow

    def _chunked(self, data, fn, chunk, per_env=True, looks=None, key=None):
        """``fn(poses, looks, key)`` over chunks of ``chunk`` envs of batched ``data`` (and
        of ``looks`` and ``key``, the camera already mounted; ``lax.map``; the last chunk
        padded with copies of the last env); outputs [B, ...], or [chunks, ...]."""
        poses = poses_of(data)
        n = poses.geom_xpos.shape[0]
        if looks is not None and (looks.mount_pos is not None or looks.mount_rot is not None):
            poses = jax.vmap(self._mount)(Poses(*(jnp.asarray(x) for x in poses)), looks)
        chunk = max(1, min(n, chunk or self.chunk))
        pad = -n % chunk
        tree = (poses, looks, key)
        if pad:
            tree = jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, 0)]), tree)
        split = jax.tree.map(lambda x: x.reshape(-1, chunk, *x.shape[1:]), tree)
        out = jax.lax.map(lambda part: fn(*part), split)
        if not per_env:
            return out
        return jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:])[:n], out)

    def _shade_batch(self, poses, key, c, m, looks, noise_key):
        rgb = jax.vmap(self._shade)(poses, key, c, m, looks, noise_key)
        return rgb.reshape(-1, self.height, self.width, 3)

    def render_batch(
        self,
        data,
        chunk: int | None = None,
        return_overflow: bool = False,
        looks: Looks | None = None,
        key=None,
    ):
        """Frames of batched ``data`` ([B] leading axis): uint8 [B, H, W, 3].

        ``chunk`` envs are drawn at once (default ``self.chunk``); each chunk's geoms
        are culled per tile (see the class). Jit it; the frames stay on the device.
        With ``return_overflow``: (frames, bool [ceil(B / chunk)]), whether each chunk
        fell back to testing every geom (see ``overflow_batch``).
        """

        def fn(poses, looks, key):
            keys, c, m, overflow = self._batch_keys(poses, looks)
            return self._shade_batch(poses, keys, c, m, looks, key), overflow

        frames, overflow = self._chunked(data, fn, chunk, False, looks, key)
        n = poses_of(data).geom_xpos.shape[0]
        frames = frames.reshape(-1, *frames.shape[2:])[:n]
        return (frames, overflow) if return_overflow else frames

    def render_segment_batch(self, data, looks: Looks | None = None, key=None, chunk=None):
        """(frames uint8 [B, H, W, 3], geom ids int32 [B, H, W]) of batched ``data``, from one
        trace: the picture and what each of its pixels shows."""

        def fn(poses, looks, key):
            keys, c, m, _ = self._batch_keys(poses, looks)
            rgb = self._shade_batch(poses, keys, c, m, looks, key)
            return rgb, jax.vmap(self._segment_of)(keys)

        return self._chunked(data, fn, chunk, True, looks, key)

    def segment_batch(self, data, chunk: int | None = None, looks: Looks | None = None):
        """Geom ids of batched ``data``: int32 [B, H, W] (``render_batch``'s culling)."""

        def fn(poses, looks, _):
            keys, _, _, _ = self._batch_keys(poses, looks)
            return jax.vmap(self._segment_of)(keys)

        return self._chunked(data, fn, chunk, True, looks)

    def overflow_batch(self, data, chunk: int | None = None) -> jax.Array:
        """Per chunk of batched ``data``: whether a tile held more geoms of a type than
        ``max_per_tile``, so the chunk was drawn without culling: bool [ceil(B / chunk)]."""
        return self._chunked(data, lambda p, lk, _: self._batch_keys(p, lk)[3], chunk, False)


def _or(value, default):
    return default if value is None else value


def _ray_scale(looks: Looks | None):
    """The [3] scale of the rays' (x, y, z) for ``looks``' field of view, or None."""
    if looks is None or looks.ray_scale is None:
        return None
    s = jnp.asarray(looks.ray_scale, jnp.float32)
    return jnp.stack([s, s, jnp.ones_like(s)], -1)


def _scaled(rays, scale):
    """Constant rays (numpy [..., 3]) times ``scale`` [3], or as they are when it is None."""
    return jnp.asarray(rays) if scale is None else jnp.asarray(rays) * scale


def _sensor(colour: jax.Array, looks: Looks, key) -> jax.Array:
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


class RayRenderer:
    """The ray camera behind ``pentapede.render.CameraRenderer``'s interface.

    ``render(state)`` -> numpy uint8 [B, H, W, 3] for a batched ``State`` or ``mjx.Data``
    ([H, W, 3] for one env's), drawn on the device by a :class:`RayCamera` of the model as
    the GL renderer sets it up (``camera_setup.render_model``: its clip planes); ``camera``
    is that RayCamera, for use inside jitted code. ``close`` has nothing to free.

    ``randomizer`` (a ``pentapede.image_randomization.ImageRandomizer``, whose camera is
    then this one): each env's looks are drawn when its episode starts (a ``State`` whose
    ``info["step"]`` is 0; a bare ``Data``: on the first call) from ``seed``, and kept for
    the episode; the sensor noise is new in every frame. ``render_segment(state)`` gives
    the frames and their geom ids [B, H, W] from one trace, with the same looks.
    """

    def __init__(
        self,
        env,
        width: int = 64,
        height: int = 64,
        camera: str = HAND_CAMERA,
        randomizer=None,
        seed: int = 0,
    ):
        model = getattr(env, "mj_model", env)
        self.width, self.height = width, height
        self.randomizer = randomizer
        if randomizer is None:
            self.camera = RayCamera(render_model(model, width, height), height, width, camera)
        else:
            self.camera = randomizer.camera
            if (self.camera.height, self.camera.width) != (height, width):
                raise ValueError(
                    f"RayRenderer: the randomizer's camera draws {self.camera.height}x"
                    f"{self.camera.width}, not {height}x{width}"
                )
        self._batch = jax.jit(self.camera.render_batch)
        self._single = jax.jit(self.camera.render)
        self._both = jax.jit(self.camera.render_segment_batch)
        if randomizer is not None:
            self._draw = jax.jit(randomizer.draw, static_argnums=1)
            self._redraw = jax.jit(randomizer.redraw)
        self._key = jax.random.PRNGKey(seed)
        self._calls = 0
        self._envs: int | None = None  # the batch the looks were drawn for
        self.looks: Looks | None = None  # the envs' looks of the last frame ([B] axes)

    def render(self, state) -> np.ndarray:
        data = getattr(state, "data", state)
        single = np.ndim(data.geom_xpos) == 2  # one env's [ngeom, 3]
        if self.randomizer is None:
            return np.asarray((self._single if single else self._batch)(data))
        return self.render_segment(state)[0]

    def render_segment(self, state) -> tuple[np.ndarray, np.ndarray]:
        """(frames uint8 [B, H, W, 3], geom ids int32 [B, H, W]; unbatched for one env's)."""
        data = getattr(state, "data", state)
        single = np.ndim(data.geom_xpos) == 2  # one env's [ngeom, 3]
        if single:
            data = jax.tree.map(lambda x: x[None], data)
            state = jax.tree.map(lambda x: x[None], state)
        looks, noise = self._next_looks(state, data.geom_xpos.shape[0])
        frames, seg = map(np.asarray, self._both(data, looks, noise))
        return (frames[0], seg[0]) if single else (frames, seg)

    def _next_looks(self, state, n: int):
        """The looks of this frame ([n] axes; redrawn for envs starting an episode) and its
        noise keys [n, 2] (None without a randomizer)."""
        if self.randomizer is None:
            return None, None
        key = jax.random.fold_in(self._key, self._calls)
        self._calls += 1
        info = getattr(state, "info", None)
        if self._envs != n:
            self.looks, self._envs = self._draw(key, n), n
        elif info is not None:
            self.looks = self._redraw(key, self.looks, jnp.asarray(info["step"]) == 0)
        noise = jax.random.split(jax.random.fold_in(key, 1), n)
        return self.looks, noise

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _normals(present, kind, p, c, m, size) -> jax.Array:
    """Unit outward normals [P, 3] at hit points p [P, 3] of geoms of type ``kind`` [P]
    (centre c [P, 3], rotation m [P, 3, 3], size [P, 3]); only ``present`` types built."""
    rel = p - c
    axis = m[:, :, 2]
    normals = {_PLANE: axis, _SPHERE: rel}
    if _CAPSULE in present:  # from the nearest point of its segment
        along = jnp.clip(_dot(rel, axis), -size[:, 1], size[:, 1])
        normals[_CAPSULE] = rel - along[:, None] * axis
    if _ELLIPSOID in present or _BOX in present:
        local = jnp.einsum("pji,pj->pi", m, rel)  # in the geom frame
        inv = 1.0 / jnp.maximum(size, _EPS)
        if _ELLIPSOID in present:  # the gradient of |local / size|^2
            normals[_ELLIPSOID] = jnp.einsum("pij,pj->pi", m, local * inv * inv)
        if _BOX in present:  # the face whose slab the point is closest to leaving
            ratio = jnp.abs(local) * inv
            face = jax.nn.one_hot(jnp.argmax(ratio, -1), 3) * jnp.sign(local)
            normals[_BOX] = jnp.einsum("pij,pj->pi", m, face)
    n = normals[present[-1]]
    for k in present[:-1]:
        n = jnp.where((kind == k)[:, None], normals[k], n)
    return n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), _EPS)


def _visual_size(kind: int, size) -> np.ndarray:
    """The size MuJoCo's renderer scales a primitive by (``mjv_initGeom``): [3]."""
    size = np.asarray(size, np.float64)
    if kind == _SPHERE:
        return np.array([size[0]] * 3)
    if kind == _CAPSULE:
        return np.array([size[0], size[0], size[1]])
    return size


def _aabb(types, c, m, size):
    """Camera-frame bounding boxes (lo, hi) [G, 3] of the visible geoms (planes: all space)."""
    abs_m = jnp.abs(m)
    types = jnp.asarray(types)[:, None]
    r = size[:, 0:1]
    capsule = abs_m[:, :, 2] * size[:, 1:2] + r
    box = jnp.einsum("gij,gj->gi", abs_m, size)
    ellipsoid = jnp.sqrt(jnp.einsum("gij,gj->gi", m * m, size * size))
    ext = jnp.select(
        [types == _SPHERE, types == _CAPSULE, types == _ELLIPSOID],
        [jnp.broadcast_to(r, c.shape), capsule, ellipsoid],
        box,
    )
    ext = jnp.where(types == _PLANE, jnp.inf, ext)
    return c - ext, c + ext


def _aabb_np(kind: int, c, m, size):
    """numpy twin of :func:`_aabb` for one geom (construction-time culling)."""
    lo, hi = _aabb(np.array([kind]), jnp.asarray(c[None]), jnp.asarray(m[None]), size[None])
    return np.asarray(lo[0]), np.asarray(hi[0])
