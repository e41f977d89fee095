"""Each pixel's nearest hit, as one integer sort key: over every geom, or culled per tile.

A key is the hit's depth bits with the geom's visible-list index in its low bits, so the
nearest hit of a pixel is one integer ``min`` over a type's tests, which XLA fuses with
them into one kernel. ``trace_dense`` tests every visible geom; ``trace_tiled`` bins the
geoms into screen tiles (the projection of their camera-frame bounding boxes) and tests
only the ``max_per_tile`` nearest of each culled type in each tile.

``params``: per type, the ray-test constants of its geoms (``ray_primitives.derived``);
``c`` [G, 3] and ``m`` [G, 3, 3] the geoms' camera-frame centres and rotations; ``scale``
[3] or None, the rays' scale for another field of view (``ray_inputs.ray_scale``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from pentapede.camera.ray_inputs import scaled
from pentapede.camera.ray_primitives import HIT, aabb
from pentapede.camera.ray_scene import Scene

MISS = np.int32(np.iinfo(np.int32).max)  # key of a ray that hits nothing


def pack(t: jax.Array, index, bits: int) -> jax.Array:
    """Sort keys: the depth's float bits with its low ``bits`` bits replaced by ``index``.

    Positive floats order as their int32 bits, so the min key is the nearest hit (to a
    relative 2**(bits - 23)); misses get ``MISS``.
    """
    mask = (1 << bits) - 1
    key = (jax.lax.bitcast_convert_type(t, jnp.int32) & ~mask) | index
    return jnp.where(jnp.isfinite(t), key, MISS)


def unpack(key: jax.Array, bits: int):
    """(index [...] int32, depth [...] float32 or inf) of sort keys."""
    mask = (1 << bits) - 1
    depth = jax.lax.bitcast_convert_type(key & ~mask, jnp.float32)
    hit = key != MISS
    return jnp.where(hit, key & mask, 0), jnp.where(hit, depth, jnp.inf)


def nearest_keys(scene: Scene, d, dd, kind: int, g, index, valid=True, unroll=True) -> jax.Array:
    """Min sort key over the geoms ``g`` [..., K, n] of type ``kind`` (visible-list ``index``
    [..., K]; ``valid`` [..., K] masks empty slots) for rays ``d`` [..., 1, 3] of squared
    lengths ``dd`` [..., 1]; hits outside the clip planes do not count.

    ``unroll``: a chain of minimums over the K slots (one elementwise kernel; twice as fast
    on the CPU), else one reduction over the K axis.
    """
    near, far, bits = scene.lens.near, scene.lens.far, scene.geoms.bits
    if not unroll:
        t = HIT[kind](d, dd, g)
        t = jnp.where(valid & (t >= near) & (t <= far), t, jnp.inf)
        return jnp.min(pack(t, index, bits), axis=-1)
    k = g.shape[-2]
    index = jnp.broadcast_to(index, (*index.shape[:-1], k))
    valid = jnp.broadcast_to(valid, index.shape)
    key = None
    for j in range(k):
        t = HIT[kind](d[..., 0, :], dd[..., 0], g[..., j, :])
        t = jnp.where(valid[..., j] & (t >= near) & (t <= far), t, jnp.inf)
        kj = pack(t, index[..., j], bits)
        key = kj if key is None else jnp.minimum(key, kj)
    return key


def trace_dense(scene: Scene, params, scale=None, unroll=True) -> jax.Array:
    """Sort keys [H*W] testing every visible geom."""
    rays = scene.lens.rays
    d = scaled(rays, scale)[:, None, :]
    dd = jnp.sum(d * d, -1)
    key = jnp.full(rays.shape[0], MISS)
    for kind, sl in scene.geoms.slices.items():
        index = jnp.arange(sl.start, sl.stop, dtype=jnp.int32)
        key = jnp.minimum(
            key, nearest_keys(scene, d, dd, kind, params[kind][None], index, unroll=unroll)
        )
    return key


def screen_rects(scene: Scene, c, m, scale=None):
    """Pixel-centre ranges (columns c0..c1, rows r0..r1) the visible geoms can cover,
    and their nearest depth: each [G]; empty (c0 > c1) when out of the depth range."""
    lens = scene.lens
    tan_x, tan_y, near = lens.tan_x, lens.tan_y, lens.near
    if scale is not None:
        tan_x, tan_y = tan_x * scale[0], tan_y * scale[1]
    lo, hi = aabb(scene.geoms.types, c, m, jnp.asarray(scene.geoms.size))
    z_far = -lo[:, 2]  # depths of the box's far and near faces
    z_near = jnp.maximum(-hi[:, 2], near)
    live = (z_far >= near) & (z_near <= lens.far)
    z_near = jnp.where(live, z_near, 1.0)
    z_far = jnp.maximum(z_far, z_near)
    # min / max of x / z over the box (z > 0): at its corners
    u_lo = jnp.minimum(lo[:, 0] / z_near, lo[:, 0] / z_far)
    u_hi = jnp.maximum(hi[:, 0] / z_near, hi[:, 0] / z_far)
    v_lo = jnp.minimum(lo[:, 1] / z_near, lo[:, 1] / z_far)
    v_hi = jnp.maximum(hi[:, 1] / z_near, hi[:, 1] / z_far)
    half_w, half_h = lens.width / 2, lens.height / 2
    margin = 0.05  # px: float error at a tile's edge must not drop a geom
    col0 = (u_lo / tan_x + 1) * half_w - 0.5 - margin
    col1 = (u_hi / tan_x + 1) * half_w - 0.5 + margin
    row0 = (1 - v_hi / tan_y) * half_h - 0.5 - margin
    row1 = (1 - v_lo / tan_y) * half_h - 0.5 + margin
    col0 = jnp.where(live, col0, jnp.inf)
    return col0, col1, row0, row1, z_near


def trace_tiled(scene: Scene, params, c, m, scale=None, unroll=True):
    """Sort keys [H*W] testing, per tile and type, the nearest geoms whose screen box
    meets the tile; and whether some tile held more than ``max_per_tile``."""
    tiles = scene.tiles
    col0, col1, row0, row1, z_near = screen_rects(scene, c, m, scale)
    overlap = (
        (col0[None] <= tiles.c1[:, None])
        & (col1[None] >= tiles.c0[:, None])
        & (row0[None] <= tiles.r1[:, None])
        & (row1[None] >= tiles.r0[:, None])
    )  # [T, G]
    d = scaled(tiles.rays, scale)[:, :, None, :]  # [T, Pt, 1, 3]
    dd = jnp.sum(d * d, -1)
    key = jnp.full(tiles.rays.shape[:2], MISS)
    overflow = jnp.zeros((), bool)
    for kind, sl in scene.geoms.slices.items():
        g = params[kind]
        if kind in tiles.max_per_tile:
            k = tiles.max_per_tile[kind]
            hits = overlap[:, sl]
            overflow |= jnp.any(jnp.sum(hits, -1) > k)
            score = jnp.where(hits, -z_near[sl][None], -jnp.inf)
            top, idx = jax.lax.top_k(score, k)  # [T, k]: the nearest k in each tile
            index = (idx + sl.start).astype(jnp.int32)[:, None, :]
            valid = jnp.isfinite(top)[:, None, :]
            key = jnp.minimum(
                key, nearest_keys(scene, d, dd, kind, g[idx][:, None], index, valid, unroll)
            )
        else:
            index = jnp.arange(sl.start, sl.stop, dtype=jnp.int32)
            key = jnp.minimum(
                key, nearest_keys(scene, d, dd, kind, g[None, None], index, unroll=unroll)
            )
    (tile_h, tile_w), lens = tiles.size, scene.lens
    ty, tx = lens.height // tile_h, lens.width // tile_w
    key = key.reshape(ty, tx, tile_h, tile_w).transpose(0, 2, 1, 3)
    return key.reshape(-1), overflow
