"""2D textures as the ray camera samples them: MuJoCo's object-linear mapping, mip levels
as ``glGenerateMipmap`` builds them (sRGB textures made linear first), and trilinear
filtering like ``GL_LINEAR_MIPMAP_LINEAR`` with ``GL_REPEAT`` wrapping.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from pentapede.camera.ray_primitives import PLANE, dot, visual_size


class Textures(NamedTuple):
    """2D textures with their mip levels, flattened: texels [N, 12] in [0, 1] (each
    texel's RGB, then its right, lower and lower-right neighbours'); per texture and
    level, offset / width / height [ntex, L] (int32) and levels [ntex]."""

    texels: np.ndarray
    offset: np.ndarray
    width: np.ndarray
    height: np.ndarray
    levels: np.ndarray


QUAD = ((0, 0), (0, 1), (1, 0), (1, 1))  # (row, column) offsets of a bilinear sample's texels


def mip_levels(image: np.ndarray) -> list[np.ndarray]:
    """``glGenerateMipmap``'s pyramid of a [h, w, 3] image: 2 x 2 box filter to 1 x 1."""
    levels = [image]
    while max(image.shape[:2]) > 1:
        h, w = image.shape[:2]
        h2, w2 = max(1, h // 2), max(1, w // 2)
        ys, xs = (2 if h > 1 else 1), (2 if w > 1 else 1)
        image = image[: h2 * ys, : w2 * xs].reshape(h2, ys, w2, xs, 3).mean(axis=(1, 3))
        levels.append(image)
    return levels


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] -> linear ones."""
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def build(m: mujoco.MjModel, used: list[int]) -> tuple[Textures, dict[int, int]]:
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
            image = srgb_to_linear(image)
        levels = mip_levels(image)
        offs, ws, hs = [], [], []
        for level in levels:
            offs.append(offset)
            hs.append(level.shape[0])
            ws.append(level.shape[1])
            # Each texel with its right, lower and lower-right neighbours (GL_REPEAT),
            # so that a bilinear sample is one gather.
            quad = [np.roll(level, (-dy, -dx), (0, 1)) for dy, dx in QUAD]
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
    out = Textures(
        texels,
        pad(tables["offset"]),
        pad(tables["width"]),
        pad(tables["height"]),
        np.array(n_levels or [1], np.int32),
    )
    return out, {tex: i for i, tex in enumerate(rows)}


def mapping(m: mujoco.MjModel, geoms, texid) -> np.ndarray:
    """Texture scale (2) and offset (2) [G, 4] of model ``geoms`` [G] (``texid``: each model
    geom's 2D texture, -1 for none; its rows stay 0).

    Object-linear, as MuJoCo's renderer maps 2D textures (planes checked against it):
    S = 0.5 k0 x + s0, T = -0.5 k1 y + t0, with x, y in the geom frame (m),
    k = texrepeat (/ the visual size where not texuniform), and the origin at the corner
    (-size0, +size1) of a finite plane, else (s0, t0) = (-0.5, -0.5).
    """
    scale = np.zeros((len(geoms), 4), np.float32)
    for i, g in enumerate(geoms):
        if texid[g] < 0:
            continue
        mat = int(m.geom_matid[g])
        size = visual_size(int(m.geom_type[g]), m.geom_size[g])
        k = np.array(m.mat_texrepeat[mat], np.float64)
        for axis in range(2):
            if not m.mat_texuniform[mat] and size[axis] > 0:
                k[axis] /= size[axis]
        offset = [-0.5, -0.5]
        if int(m.geom_type[g]) == PLANE:
            offset = [0.5 * k[a] * size[a] if size[a] > 0 else -0.5 for a in range(2)]
        scale[i] = [*k, *offset]
    return scale


def sample(tex: Textures, row, k, offset, t, p, d, n, cg, mg, steps) -> jax.Array:
    """Texture colour [P, 3] (1 for untextured geoms), trilinear over the mip levels.

    Per pixel: texture ``row`` [P] (-1: none), scale ``k`` [P, 2] and ``offset`` [P, 2],
    depth ``t`` [P], hit point ``p`` [P, 3], ray ``d`` [P, 3] and normal ``n`` [P, 3]
    (camera frame), the geom's centre ``cg`` [P, 3] and rotation ``mg`` [P, 3, 3];
    ``steps``: one pixel's step along x and along y in the camera frame ([3] each).
    """
    textured = row >= 0
    row = jnp.maximum(row, 0)
    rel = p - cg
    ex, ey = mg[:, :, 0], mg[:, :, 1]
    s = 0.5 * k[:, 0] * dot(rel, ex) + offset[:, 0]
    u = -0.5 * k[:, 1] * dot(rel, ey) + offset[:, 1]
    # Footprint of one pixel on the surface (its tangent plane), in texture units.
    nd = dot(n, d)
    nd = jnp.where(jnp.abs(nd) < 1e-6, -1e-6, nd)
    width0 = jnp.asarray(tex.width)[row, 0].astype(jnp.float32)
    height0 = jnp.asarray(tex.height)[row, 0].astype(jnp.float32)
    rho = jnp.zeros_like(t)
    for step in steps:
        dp = t[:, None] * (step - d * (dot(n, step) / nd)[:, None])
        ds = 0.5 * k[:, 0] * dot(dp, ex) * width0
        du = 0.5 * k[:, 1] * dot(dp, ey) * height0
        rho = jnp.maximum(rho, jnp.sqrt(ds * ds + du * du))
    top = (jnp.asarray(tex.levels)[row] - 1).astype(jnp.float32)
    lod = jnp.clip(jnp.log2(jnp.maximum(rho, 1e-6)), 0.0, top)
    level0 = jnp.floor(lod).astype(jnp.int32)
    level1 = jnp.minimum(level0 + 1, top.astype(jnp.int32))
    frac = (lod - level0)[:, None]
    colour = (1 - frac) * bilinear(tex, row, level0, s, u) + frac * bilinear(tex, row, level1, s, u)
    return jnp.where(textured[:, None], colour, 1.0)


def bilinear(tex: Textures, row, level, s, u) -> jax.Array:
    """GL_LINEAR sample [P, 3] of texture ``row`` at ``level``, GL_REPEAT wrapping."""
    offset = jnp.asarray(tex.offset)[row, level]
    w = jnp.asarray(tex.width)[row, level]
    h = jnp.asarray(tex.height)[row, level]
    x = s * w - 0.5
    y = u * h - 0.5
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0 = jnp.mod(x0.astype(jnp.int32), w)
    y0 = jnp.mod(y0.astype(jnp.int32), h)
    quad = jnp.asarray(tex.texels)[offset + y0 * w + x0]  # [P, 12]: QUAD's texels
    top = (1 - fx) * quad[:, 0:3] + fx * quad[:, 3:6]
    bottom = (1 - fx) * quad[:, 6:9] + fx * quad[:, 9:12]
    return (1 - fy) * top + fy * bottom
