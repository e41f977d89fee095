"""What the ray camera reads from an ``MjModel`` once, at construction: its scene.

``build_scene`` returns a :class:`Scene`: the visible geoms sorted by type with their
colour and texture tables (:class:`Geoms`), the lights as ``mjv_makeLights`` lists them
(:class:`Lights`), the pixel rays (:class:`Lens`) and the screen tiles geoms are culled
for (:class:`Tiles`). All numpy, constants of every traced frame; no code knows the robot.
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

from pentapede.camera import ray_textures
from pentapede.camera.ray_primitives import PLANE, TYPE_NAMES, TYPES, aabb_np

# Tile-culled types and the most of each tested per tile by default (planes: always all).
DEFAULT_MAX_PER_TILE = {"sphere": 3, "capsule": 8, "ellipsoid": 4, "box": 4}

# Columns of Scene.look: rgb, base colour (emission + ambient), specular,
# shininess, texture row (-1: none), texture scale (2) and offset (2), type, size (3).
LOOK_BASE, LOOK_SPEC, LOOK_SHINE, LOOK_TEX, LOOK_TEXSCALE = 3, 6, 7, 8, 9
LOOK_KIND, LOOK_SIZE = 13, 14
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)  # MuJoCo's "no rgba given"


@dataclasses.dataclass(frozen=True, eq=False)
class Geoms:
    """The geoms MuJoCo's default renderer shows, sorted by type (``TYPES``): G of them."""

    ids: np.ndarray  # int32 [G]: visible list -> model geom id
    types: np.ndarray  # int32 [G]: mjtGeom
    slices: dict[int, slice]  # type -> its slice of the list (types present only)
    present: tuple[int, ...]  # the types present, in ``TYPES`` order
    bits: int  # low bits of a sort key holding a visible-list index
    size: np.ndarray  # float32 [G, 3]: MuJoCo sizes
    mocap_slots: np.ndarray  # int32 [M]: visible-list slots of geoms on mocap bodies
    mocap_ids: np.ndarray  # int32 [M]: their mocap ids
    mocap_pos: np.ndarray  # float32 [M, 3]: their offset in the body
    mocap_mat: np.ndarray  # float32 [M, 3, 3]: and rotation in it
    rgba: np.ndarray  # float32 [G, 4]: the geom's or its material's
    emission: np.ndarray  # float32 [G]
    specular: np.ndarray  # float32 [G]
    shininess: np.ndarray  # float32 [G]: as the GL exponent (128 x the material's)
    textures: ray_textures.Textures  # the 2D textures used
    texrow: np.ndarray  # int32 [G]: row of ``textures`` (-1: none)
    texscale: np.ndarray  # float32 [G, 4]: texture scale (2) and offset (2)
    dropped: list[int]  # model geoms welded to the camera and never past its near plane

    @property
    def textured(self) -> np.ndarray:
        """bool [G]: which visible geoms carry a 2D texture."""
        return self.texrow >= 0


@dataclasses.dataclass(frozen=True, eq=False)
class Lights:
    """The headlight (if on), then the model's active directional and spot lights: L."""

    body: np.ndarray  # int32 [L]: -2 the camera (headlight), -1 fixed in the world, else a body
    pos: np.ndarray  # float32 [L, 3]: in the frame ``body`` says
    dir: np.ndarray  # float32 [L, 3]: likewise
    directional: np.ndarray  # bool [L] (else a spot light)
    ambient: np.ndarray  # float32 [L, 3]
    diffuse: np.ndarray  # float32 [L, 3]
    specular: np.ndarray  # float32 [L, 3]
    att: np.ndarray  # float32 [L, 3]: attenuation (constant, linear, quadratic)
    cos_cut: np.ndarray  # float32 [L]: cos(cutoff), -1: none
    exp: np.ndarray  # float32 [L]: spot exponent
    global_ambient: float  # initLights: 0.3, only without lights


@dataclasses.dataclass(frozen=True, eq=False)
class Lens:
    """The image: size, field of view, clip planes (m) and one ray per pixel."""

    height: int
    width: int
    tan_x: float  # tan of half the horizontal field of view
    tan_y: float  # and of the vertical one (the model's fovy)
    near: float  # m, as mjv_cameraFrustum
    far: float  # m
    rays: np.ndarray  # float32 [H*W, 3]: pixel centres at z = -1, row-major from the top-left
    step_x: np.ndarray  # float32 [3]: one pixel's step to the right, at z = -1
    step_y: np.ndarray  # float32 [3]: and downwards


@dataclasses.dataclass(frozen=True, eq=False)
class Tiles:
    """Square screen tiles (the whole image if the side does not divide it): T of Pt px."""

    size: tuple[int, int]  # (rows, columns) px of a tile
    count: int  # T
    rays: np.ndarray  # float32 [T, Pt, 3]
    c0: np.ndarray  # float32 [T]: first and last pixel-centre columns and rows
    r0: np.ndarray
    c1: np.ndarray
    r1: np.ndarray
    max_per_tile: dict[int, int]  # type -> geoms tested per tile (the culled types only)


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """Everything a frame needs from the model (see the module)."""

    camera_id: int
    geoms: Geoms
    lights: Lights
    lens: Lens
    tiles: Tiles
    look: np.ndarray  # float32 [G, 17]: one row per geom (columns: LOOK_*), gathered per pixel
    ambient: np.ndarray  # float32 [G, 3]: base colour / rgb (emission + ambient)


def find_camera(m: mujoco.MjModel, camera: str) -> int:
    """The id of perspective camera ``camera`` (fovy, no sensor size); ValueError otherwise."""
    cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cam < 0:
        names = [m.camera(i).name for i in range(m.ncam)]
        raise ValueError(f"RayCamera: the model has no camera {camera!r}; it has {names}")
    if int(m.cam_projection[cam]) != int(mujoco.mjtProjection.mjPROJ_PERSPECTIVE):
        raise ValueError(f"RayCamera: camera {camera!r} is not a perspective camera")
    if m.cam_sensorsize[cam][1] > 0:
        raise ValueError(f"RayCamera: camera {camera!r} has a sensor size; only fovy is read")
    return cam


def build_scene(
    m: mujoco.MjModel,
    camera_id: int,
    height: int,
    width: int,
    tile: int,
    max_per_tile: dict[str, int],
    near_margin: float,
) -> Scene:
    """The scene of camera ``camera_id`` drawn ``height`` x ``width`` (see ``RayCamera``)."""
    lens = build_lens(m, camera_id, height, width)
    data = mujoco.MjData(m)
    mujoco.mj_kinematics(m, data)
    mujoco.mj_camlight(m, data)
    geoms = build_geoms(m, data, camera_id, lens.near, near_margin)
    lights = build_lights(m, data)
    ambient, look = _look_table(geoms, lights)
    tiles = build_tiles(lens, geoms, tile, max_per_tile)
    return Scene(camera_id, geoms, lights, lens, tiles, look, ambient)


def build_geoms(
    m: mujoco.MjModel, data: mujoco.MjData, camera_id: int, near: float, near_margin: float
) -> Geoms:
    """Visible geoms sorted by type, and their static colour and texture tables (``data``:
    the model's pose at qpos0, for the geoms welded to the camera)."""
    option = mujoco.MjvOption()
    group_on = np.asarray(option.geomgroup, bool)
    cam_body = int(m.cam_bodyid[camera_id])
    cam_pos = data.cam_xpos[camera_id]
    cam_mat = data.cam_xmat[camera_id].reshape(3, 3)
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
    dropped = []  # welded to the camera and never past its near plane
    for g in range(m.ngeom):
        group = int(m.geom_group[g])
        if not (0 <= group < len(group_on) and group_on[group]) or rgba[g, 3] <= 0:
            continue
        kind = int(m.geom_type[g])
        if kind not in TYPES:
            name = m.geom(g).name or f"#{g}"
            raise ValueError(
                f"RayCamera: visible geom {name} has type "
                f"{mujoco.mjtGeom(kind).name}; only planes, spheres, capsules, "
                "ellipsoids and boxes are drawn (hide it in group 3 or change its type)"
            )
        body = int(m.geom_bodyid[g])
        if kind != PLANE and m.body_weldid[body] == m.body_weldid[cam_body] and body != 0:
            # Rigid with the camera: its camera-frame pose never changes.
            c = (data.geom_xpos[g] - cam_pos) @ cam_mat
            rot = cam_mat.T @ data.geom_xmat[g].reshape(3, 3)
            lo, _ = aabb_np(kind, c, rot, m.geom_size[g])
            if -lo[2] + near_margin < near:  # its far point: before the near plane
                dropped.append(g)
                continue
        visible.append(g)
    order = sorted(visible, key=lambda g: (TYPES.index(int(m.geom_type[g])), g))
    types = np.array([int(m.geom_type[g]) for g in order], np.int32)
    slices = {}
    for kind in TYPES:
        (idx,) = np.nonzero(types == kind)
        if idx.size:
            slices[kind] = slice(int(idx[0]), int(idx[-1]) + 1)

    # Mocap geoms: placed from mocap_pos / mocap_quat and their offset in the body.
    mocap = np.array([int(m.body_mocapid[m.geom_bodyid[g]]) for g in order], np.int32)
    mocap_slots = np.nonzero(mocap >= 0)[0].astype(np.int32)
    local_pos = np.array(m.geom_pos[order], np.float32).reshape(-1, 3)
    local_mat = np.zeros((len(order), 9))
    for i, g in enumerate(order):
        mujoco.mju_quat2Mat(local_mat[i], m.geom_quat[g])

    used = sorted({int(texid[g]) for g in order if texid[g] >= 0})
    textures, row_of = ray_textures.build(m, used)
    return Geoms(
        ids=np.array(order, np.int32),
        types=types,
        slices=slices,
        present=tuple(k for k in TYPES if k in slices),
        bits=max(1, int(np.ceil(np.log2(len(order) + 1)))),
        size=np.array(m.geom_size[order], np.float32).reshape(-1, 3),
        mocap_slots=mocap_slots,
        mocap_ids=mocap[mocap_slots],
        mocap_pos=local_pos[mocap_slots],
        mocap_mat=local_mat.reshape(-1, 3, 3).astype(np.float32)[mocap_slots],
        rgba=rgba[order],
        emission=emission[order],
        specular=specular[order],
        shininess=128.0 * shininess[order],
        textures=textures,
        texrow=np.array([row_of.get(int(texid[g]), -1) for g in order], np.int32),
        texscale=ray_textures.mapping(m, order, texid),
        dropped=dropped,
    )


def build_lights(m: mujoco.MjModel, data: mujoco.MjData) -> Lights:
    """The scene's lights as ``mjv_makeLights`` lists them: the headlight, then the
    model's active directional and spot lights (point and image lights: not drawn by
    the classic renderer either). ``data``: the model's pose at qpos0."""
    rows = []  # directional, ambient (3), diffuse (3), specular (3), attenuation (3),
    # cos(cutoff) (-1: none), spot exponent
    light_body, light_pos, light_dir = [], [], []
    head = m.vis.headlight
    if head.active:
        rows.append((1.0, *head.ambient, *head.diffuse, *head.specular, 1.0, 0.0, 0.0, -1.0, 0.0))
        light_body.append(-2)  # the camera: along its forward axis
        light_pos.append(np.zeros(3))
        light_dir.append(np.array([0.0, 0.0, -1.0]))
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
            light_body.append(-1)
            light_pos.append(np.array(data.light_xpos[i]))
            light_dir.append(np.array(data.light_xdir[i]))
        else:  # rigid on a moving body: its pose in that body's frame
            light_body.append(body)
            light_pos.append(np.array(m.light_pos[i]))
            light_dir.append(np.array(m.light_dir[i]))
    table = np.array(rows, np.float32).reshape(-1, 15)
    return Lights(
        body=np.array(light_body, np.int32),
        pos=np.array(light_pos, np.float32).reshape(-1, 3),
        dir=np.array(light_dir, np.float32).reshape(-1, 3),
        directional=table[:, 0] > 0,
        ambient=table[:, 1:4],
        diffuse=table[:, 4:7],
        specular=table[:, 7:10],
        att=table[:, 10:13],
        cos_cut=table[:, 13],
        exp=table[:, 14],
        global_ambient=0.0 if rows else 0.3,  # initLights: only without lights
    )


def _look_table(geoms: Geoms, lights: Lights) -> tuple[np.ndarray, np.ndarray]:
    """(ambient [G, 3], look [G, 17]): each geom's base colour over its rgb, and its static
    row (columns: LOOK_*), gathered once per pixel."""
    rgb = geoms.rgba[:, :3]
    ambient = lights.global_ambient + geoms.emission[:, None]
    ambient = ambient + lights.ambient[lights.directional].sum(0)
    look = np.concatenate(
        [
            rgb,
            ambient * rgb,  # emission + global and directional-light ambient
            geoms.specular[:, None],
            geoms.shininess[:, None],
            geoms.texrow[:, None],
            geoms.texscale,
            geoms.types[:, None],
            geoms.size,
        ],
        -1,
    ).astype(np.float32)
    return np.broadcast_to(ambient, rgb.shape).astype(np.float32), look


def build_lens(m: mujoco.MjModel, camera_id: int, height: int, width: int) -> Lens:
    """Pixel-centre rays in the camera frame, row-major from the top-left: [H*W, 3]."""
    tan_y = math.tan(math.radians(float(m.cam_fovy[camera_id])) / 2)
    tan_x = tan_y * width / height  # MuJoCo matches the viewport's aspect
    x = tan_x * (2 * (np.arange(width) + 0.5) / width - 1)
    y = tan_y * (1 - 2 * (np.arange(height) + 0.5) / height)
    xx, yy = np.meshgrid(x, y)
    return Lens(
        height=height,
        width=width,
        tan_x=tan_x,
        tan_y=tan_y,
        near=float(m.vis.map.znear * m.stat.extent),  # m, as mjv_cameraFrustum
        far=float(m.vis.map.zfar * m.stat.extent),
        rays=np.stack([xx, yy, -np.ones_like(xx)], -1).reshape(-1, 3).astype(np.float32),
        # One pixel step in the camera frame (for texture footprints)
        step_x=np.array([2 * tan_x / width, 0.0, 0.0], np.float32),
        step_y=np.array([0.0, -2 * tan_y / height, 0.0], np.float32),
    )


def build_tiles(lens: Lens, geoms: Geoms, tile: int, max_per_tile: dict[str, int]) -> Tiles:
    """Tiles of ``tile`` px a side (the whole image unless it divides both sides), and the
    types culled in them: those with more geoms than ``max_per_tile`` allows a tile."""
    h, w = lens.height, lens.width
    if tile < 1 or h % tile or w % tile:
        tile_h, tile_w = h, w
    else:
        tile_h = tile_w = tile
    ty, tx = h // tile_h, w // tile_w
    count = ty * tx
    rays = lens.rays.reshape(ty, tile_h, tx, tile_w, 3).transpose(0, 2, 1, 3, 4)
    # Each tile's pixel-centre range, in pixel units: columns [c0, c1], rows [r0, r1].
    r0, c0 = np.meshgrid(np.arange(ty) * tile_h, np.arange(tx) * tile_w, indexing="ij")
    c0 = c0.reshape(-1).astype(np.float32)
    r0 = r0.reshape(-1).astype(np.float32)
    unknown = set(max_per_tile) - {"sphere", "capsule", "ellipsoid", "box"}
    if unknown:
        raise ValueError(f"RayCamera: max_per_tile has unknown geom types {sorted(unknown)}")
    culled = {}
    for kind, sl in geoms.slices.items():
        limit = max_per_tile.get(TYPE_NAMES[kind], DEFAULT_MAX_PER_TILE.get(TYPE_NAMES[kind]))
        if kind != PLANE and limit is not None and sl.stop - sl.start > limit:
            culled[kind] = int(limit)
    return Tiles(
        size=(tile_h, tile_w),
        count=count,
        rays=rays.reshape(count, tile_h * tile_w, 3),
        c0=c0,
        r0=r0,
        c1=c0 + tile_w - 1,
        r1=r0 + tile_h - 1,
        max_per_tile=culled,
    )
