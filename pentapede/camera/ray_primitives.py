"""Primitives as the ray camera tests them: ray hits, normals and bounding boxes.

MuJoCo's planes, spheres, capsules, ellipsoids and boxes, each in closed form over all the
geoms of its type at once, in the camera's frame (the camera at the origin; a pixel's ray
is ``(x, y, -1)``, so a hit's parameter is its depth).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
# Traced in this order; the visible geoms are sorted by it, so each type is a slice.
TYPES = (PLANE, SPHERE, CAPSULE, ELLIPSOID, BOX)
TYPE_NAMES = {PLANE: "plane", SPHERE: "sphere", CAPSULE: "capsule"}
TYPE_NAMES.update({ELLIPSOID: "ellipsoid", BOX: "box"})
EPS = 1e-12


def quat_to_mat(q: jax.Array) -> jax.Array:
    """Unit quaternions [..., 4] (w x y z) -> rotation matrices [..., 3, 3]."""
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


def dot(a, b):
    """Dot products over the last axis."""
    return jnp.sum(a * b, axis=-1)


# ----------------------------------------------------------------------- ray tests
# Each takes ray directions ``d`` [..., 1, 3] (camera frame, z = -1, so a hit's
# parameter t is its depth), their squared lengths ``dd`` [..., 1] and per-geom
# parameters [..., K, n] from ``derived``; it returns the entry depth [..., K]
# (inf where the ray misses the geom's front faces). Origin: the camera, at 0.


def _hit_plane(d, dd, g):
    # g: centre (3), normal (3), x axis (3), y axis (3), half sizes (2; 0 = infinite)
    c, n, ex, ey, size = g[..., 0:3], g[..., 3:6], g[..., 6:9], g[..., 9:12], g[..., 12:14]
    nd = dot(n, d)
    t = dot(n, c) / jnp.where(jnp.abs(nd) < EPS, EPS, nd)
    p = t[..., None] * d - c
    inside = (size[..., 0] <= 0) | (jnp.abs(dot(p, ex)) <= size[..., 0])
    inside &= (size[..., 1] <= 0) | (jnp.abs(dot(p, ey)) <= size[..., 1])
    return jnp.where((jnp.abs(nd) >= EPS) & (t > 0) & inside, t, jnp.inf)


def _hit_sphere(d, dd, g):
    # g: centre (3), radius^2 - |c|^2 (1): |t d - c|^2 = r^2
    c, q = g[..., 0:3], g[..., 3]
    b = dot(d, c)
    disc = b * b + dd * q
    t = (b - jnp.sqrt(jnp.maximum(disc, 0.0))) / dd
    return jnp.where((disc >= 0) & (t > 0), t, jnp.inf)


def _hit_capsule(d, dd, g):
    # Entry into the capsule (segment pa -> pb, radius r): the infinite cylinder's entry
    # if it falls between the ends, else the entry into the sphere of the end it passed.
    # g: oa = -pa (3), ba = pb - pa (3), |ba|^2, ba.oa, cylinder c, bottom c, top c.
    oa, ba = g[..., 0:3], g[..., 3:6]
    baba, baoa, c_cyl, c_bot, c_top = g[..., 6], g[..., 7], g[..., 8], g[..., 9], g[..., 10]
    bard = dot(ba, d)
    rdoa = dot(d, oa)
    a = baba * dd - bard * bard
    b = baba * rdoa - baoa * bard
    disc = b * b - a * c_cyl
    t_body = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / jnp.where(a < EPS, EPS, a)
    y = baoa + t_body * bard
    body = (disc >= 0) & (a >= EPS) & (y > 0) & (y < baba)
    bottom = jnp.where(a >= EPS, y <= 0, bard > 0)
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
    dl = jnp.stack([dot(m[..., 3 * i : 3 * i + 3], d) for i in range(3)], -1)
    return g[..., 9:12], dl


def _hit_ellipsoid(d, dd, g):
    # g: M^T rows scaled by 1/size (9), -M^T c / size (3): a unit sphere at the origin
    o, dl = _local_ray(d, g)
    a = dot(dl, dl)
    b = dot(o, dl)
    disc = b * b - a * (dot(o, o) - 1.0)
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / a
    return jnp.where((disc >= 0) & (t > 0), t, jnp.inf)


def _hit_box(d, dd, g):
    # Slabs in the box frame. g: M^T rows (9), -M^T c (3), half sizes (3)
    o, dl = _local_ray(d, g)
    size = g[..., 12:15]
    dl = jnp.where(jnp.abs(dl) < EPS, EPS, dl)
    t1 = (-size - o) / dl
    t2 = (size - o) / dl
    t_near = jnp.max(jnp.minimum(t1, t2), -1)
    t_far = jnp.min(jnp.maximum(t1, t2), -1)
    return jnp.where((t_near <= t_far) & (t_near > 0), t_near, jnp.inf)


HIT = {PLANE: _hit_plane, SPHERE: _hit_sphere, CAPSULE: _hit_capsule}
HIT.update({ELLIPSOID: _hit_ellipsoid, BOX: _hit_box})


def derived(kind: int, c, m, size) -> jax.Array:
    """Per-geom constants of a type's ray test: [G, n] from camera-frame centres c [G, 3],
    rotations m [G, 3, 3] (columns: geom axes) and MuJoCo sizes [G, 3]."""
    if kind == PLANE:
        return jnp.concatenate([c, m[..., 2], m[..., 0], m[..., 1], size[..., :2]], -1)
    if kind == SPHERE:
        return jnp.concatenate([c, (size[..., 0] ** 2 - dot(c, c))[..., None]], -1)
    if kind == CAPSULE:
        r, h = size[..., 0], size[..., 1]
        axis = m[..., 2]
        pa = c - h[..., None] * axis
        oa = -pa
        ba = 2.0 * h[..., None] * axis
        baba = 4.0 * h * h
        baoa = dot(ba, oa)
        oaoa = dot(oa, oa)
        ob = oa - ba
        c_cyl = baba * oaoa - baoa * baoa - r * r * baba
        scalars = [baba, baoa, c_cyl, oaoa - r * r, dot(ob, ob) - r * r]
        return jnp.concatenate([oa, ba, jnp.stack(scalars, -1)], -1)
    mt = jnp.swapaxes(m, -1, -2)  # rows: the geom axes in the camera frame
    o = -jnp.einsum("gij,gj->gi", mt, c)
    if kind == ELLIPSOID:
        inv = 1.0 / size
        return jnp.concatenate([(mt * inv[..., None]).reshape(-1, 9), o * inv], -1)
    return jnp.concatenate([mt.reshape(-1, 9), o, size], -1)


# ------------------------------------------------------ normals and bounding boxes
def normals(present, kind, p, c, m, size) -> jax.Array:
    """Unit outward normals [P, 3] at hit points p [P, 3] of geoms of type ``kind`` [P]
    (centre c [P, 3], rotation m [P, 3, 3], size [P, 3]); only ``present`` types built."""
    rel = p - c
    axis = m[:, :, 2]
    by_type = {PLANE: axis, SPHERE: rel}
    if CAPSULE in present:  # from the nearest point of its segment
        along = jnp.clip(dot(rel, axis), -size[:, 1], size[:, 1])
        by_type[CAPSULE] = rel - along[:, None] * axis
    if ELLIPSOID in present or BOX in present:
        local = jnp.einsum("pji,pj->pi", m, rel)  # in the geom frame
        inv = 1.0 / jnp.maximum(size, EPS)
        if ELLIPSOID in present:  # the gradient of |local / size|^2
            by_type[ELLIPSOID] = jnp.einsum("pij,pj->pi", m, local * inv * inv)
        if BOX in present:  # the face whose slab the point is closest to leaving
            ratio = jnp.abs(local) * inv
            face = jax.nn.one_hot(jnp.argmax(ratio, -1), 3) * jnp.sign(local)
            by_type[BOX] = jnp.einsum("pij,pj->pi", m, face)
    n = by_type[present[-1]]
    for k in present[:-1]:
        n = jnp.where((kind == k)[:, None], by_type[k], n)
    return n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), EPS)


def visual_size(kind: int, size) -> np.ndarray:
    """The size MuJoCo's renderer scales a primitive by (``mjv_initGeom``): [3]."""
    size = np.asarray(size, np.float64)
    if kind == SPHERE:
        return np.array([size[0]] * 3)
    if kind == CAPSULE:
        return np.array([size[0], size[0], size[1]])
    return size


def aabb(types, c, m, size):
    """Camera-frame bounding boxes (lo, hi) [G, 3] of the visible geoms (planes: all space)."""
    abs_m = jnp.abs(m)
    types = jnp.asarray(types)[:, None]
    r = size[:, 0:1]
    capsule = abs_m[:, :, 2] * size[:, 1:2] + r
    box = jnp.einsum("gij,gj->gi", abs_m, size)
    ellipsoid = jnp.sqrt(jnp.einsum("gij,gj->gi", m * m, size * size))
    ext = jnp.select(
        [types == SPHERE, types == CAPSULE, types == ELLIPSOID],
        [jnp.broadcast_to(r, c.shape), capsule, ellipsoid],
        box,
    )
    ext = jnp.where(types == PLANE, jnp.inf, ext)
    return c - ext, c + ext


def aabb_np(kind: int, c, m, size):
    """numpy twin of :func:`aabb` for one geom (construction-time culling)."""
    lo, hi = aabb(np.array([kind]), jnp.asarray(c[None]), jnp.asarray(m[None]), size[None])
    return np.asarray(lo[0]), np.asarray(hi[0])
