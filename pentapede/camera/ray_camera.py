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

The jobs are modules of ``pentapede.camera``: ``ray_scene`` reads the model,
``ray_primitives`` the ray tests, ``ray_trace`` the nearest hits, ``ray_shading`` and
``ray_textures`` the colours; this module is the API over them. Checked against
``mjx.ray`` (distances and geom ids) and against MuJoCo's OpenGL segmentation
(``camera.crosscheck``, ``benchmarks/check_raycam.py``, ``tests/test_raycam.py``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from pentapede.camera import ray_shading, ray_trace
from pentapede.camera.ray_inputs import Looks, Poses, as_jax, poses_of, ray_scale
from pentapede.camera.ray_primitives import derived, quat_to_mat
from pentapede.camera.ray_scene import (
    DEFAULT_MAX_PER_TILE,
    LOOK_BASE,
    Scene,
    build_scene,
    find_camera,
)
from pentapede.camera.settings import HAND_CAMERA

SKY = -1  # segment() value where no geom is hit


class RayCamera:
    """Camera ``camera`` of ``mj_model`` drawn by ray casting, ``height`` x ``width`` px.

    Methods for one env (``vmap`` them for a batch): ``segment(data)`` -> int32
    [H, W] geom ids (``SKY`` = -1 where nothing is hit), ``depth(data)`` -> float32
    [H, W] m along the camera axis (``inf`` for sky), ``render(data)`` -> uint8
    [H, W, 3]. ``render_batch`` / ``segment_batch`` take batched data ([B] axis).
    ``looks`` (every method): a ``ray_inputs.Looks`` of one env (of a batch: [B] leading
    axes), None for the model's; ``key``: the frame's PRNG key (a batch's: [B, 2]), for
    the sensor noise of ``looks``.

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
        if height < 1 or width < 1:
            raise ValueError(f"RayCamera: height and width must be >= 1, got {height}x{width}")
        cam = find_camera(mj_model, camera)
        self.height, self.width, self.camera_id = height, width, cam
        self.specular, self.unroll, self.near_margin = specular, unroll, near_margin
        self.chunk = chunk or max(1, (1 << 22) // (height * width))
        self.scene: Scene = build_scene(
            mj_model, cam, height, width, tile, max_per_tile or DEFAULT_MAX_PER_TILE, near_margin
        )
        lens, geoms, tiles = self.scene.lens, self.scene.geoms, self.scene.tiles
        self.near, self.far = lens.near, lens.far  # m
        self.tan_x, self.tan_y = lens.tan_x, lens.tan_y
        self.geom_ids = geoms.ids  # visible list -> model geom id
        self.dropped = geoms.dropped  # welded to the camera and never past its near plane
        self.bits = geoms.bits
        self.has_texture = bool(geoms.textured.any())
        self.ambient = self.scene.ambient  # [G, 3]: base colour / rgb
        self.tile, self.num_tiles = tiles.size, tiles.count
        self.max_per_tile = tiles.max_per_tile  # culled type -> geoms tested per tile

    @property
    def light_directional(self) -> np.ndarray:
        """bool [L]: which of ``Looks``' lights are directional (else spot lights)."""
        return self.scene.lights.directional.copy()

    @property
    def light_headlight(self) -> np.ndarray:
        """bool [L]: which of ``Looks``' lights is the headlight (fixed to the camera)."""
        return self.scene.lights.body == -2

    @property
    def textured(self) -> np.ndarray:
        """bool [G]: which visible geoms carry a 2D texture."""
        return self.scene.geoms.textured

    def nominal_looks(self) -> Looks:
        """The model's own looks, every field filled (numpy, one env): a draw of zero ranges."""
        f32 = np.float32
        look, lights = self.scene.look, self.scene.lights
        return Looks(
            rgb=look[:, 0:3].copy(),
            base=look[:, LOOK_BASE : LOOK_BASE + 3].copy(),
            texture=self.scene.geoms.texscale.copy(),
            light_dir=lights.dir.copy(),
            light_diffuse=lights.diffuse.copy(),
            light_specular=lights.specular.copy(),
            light_ambient=lights.ambient.copy(),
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
        poses = as_jax(poses)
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
        """Camera-frame centres [G, 3] and rotations [G, 3, 3] of the visible geoms."""
        poses, geoms = as_jax(poses), self.scene.geoms
        pos = poses.geom_xpos[geoms.ids]
        mat = poses.geom_xmat[geoms.ids]
        if geoms.mocap_slots.size:
            rot = quat_to_mat(poses.mocap_quat[geoms.mocap_ids])
            mpos = poses.mocap_pos[geoms.mocap_ids] + jnp.einsum("gij,gj->gi", rot, geoms.mocap_pos)
            pos = pos.at[geoms.mocap_slots].set(mpos)
            mat = mat.at[geoms.mocap_slots].set(rot @ geoms.mocap_mat)
        cam_pos = poses.cam_xpos[self.camera_id]
        cam_mat = poses.cam_xmat[self.camera_id]
        c = (pos - cam_pos) @ cam_mat  # = cam_mat^T (pos - cam_pos), row by row
        m = jnp.einsum("ji,gjk->gik", cam_mat, mat)
        return c, m

    def _params(self, poses: Poses):
        """Per type: the derived ray-test constants [G_type, n] (materialised once a frame)."""
        c, m = self._camera_frame(poses)
        size = jnp.asarray(self.scene.geoms.size)
        out = {k: derived(k, c[sl], m[sl], size[sl]) for k, sl in self.scene.geoms.slices.items()}
        return jax.lax.optimization_barrier(out), (c, m)

    def _frame_keys(self, data, looks: Looks | None):
        poses = self._mount(poses_of(data), looks)
        params, (c, m) = self._params(poses)
        key = ray_trace.trace_dense(self.scene, params, ray_scale(looks), self.unroll)
        return poses, key, c, m

    def _shade(self, poses, key, c, m, looks=None, noise_key=None):
        return ray_shading.shade(self.scene, poses, key, c, m, looks, noise_key, self.specular)

    def _segment_of(self, key):
        idx, _ = ray_trace.unpack(key, self.bits)
        gid = jnp.where(key != ray_trace.MISS, jnp.asarray(self.geom_ids)[idx], SKY)
        return gid.reshape(self.height, self.width)

    # ---------------------------------------------------------------- one env
    def segment(self, data, looks: Looks | None = None) -> jax.Array:
        """Geom id of each pixel: int32 [H, W], ``SKY`` (-1) where nothing is hit."""
        _, key, _, _ = self._frame_keys(data, looks)
        return self._segment_of(key)

    def depth(self, data, looks: Looks | None = None) -> jax.Array:
        """Depth of each pixel's hit along the camera axis: float32 [H, W], m (inf: sky)."""
        _, key, _, _ = self._frame_keys(data, looks)
        return ray_trace.unpack(key, self.bits)[1].reshape(self.height, self.width)

    def render(self, data, looks: Looks | None = None, key=None) -> jax.Array:
        """The picture: uint8 [H, W, 3] RGB."""
        poses, keys, c, m = self._frame_keys(data, looks)
        return self._shade(poses, keys, c, m, looks, key).reshape(self.height, self.width, 3)

    # ---------------------------------------------------------------- batches
    def _batch_keys(self, poses: Poses, looks: Looks | None):
        """Sort keys [B, H*W] of a chunk of (mounted) poses, tile-culled unless a tile
        overflows."""
        params, (c, m) = jax.vmap(self._params)(poses)
        scale = ray_scale(looks)  # [B, 3] or None
        dense = lambda: jax.vmap(  # noqa: E731
            lambda p, s: ray_trace.trace_dense(self.scene, p, s, self.unroll)
        )(params, scale)
        if not self.max_per_tile:
            return dense(), c, m, jnp.zeros((), bool)
        key, overflow = jax.vmap(
            lambda p, c_, m_, s: ray_trace.trace_tiled(self.scene, p, c_, m_, s, self.unroll)
        )(params, c, m, scale)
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
            poses = jax.vmap(self._mount)(as_jax(poses), looks)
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
