"""Observed footprints: what each object's top-down projection is known to contain.

Per object slot, of all the back-projected pixels of its mask seen so far, the one farthest along each of K
directions of its grid's xy plane is kept (its xy in the grid frame, and how far it reaches: its support
value). Kept in the grid frame, the points ride with the object when it is carried.

Every pixel of an object's mask with a depth return is a point on its surface: the sim's depth is exact,
and segmentation and depth come from one rasterisation. The convex hull of the kept points (the *observed
footprint*, the hull of :func:`points_world`) therefore lies inside the object's top-down projection
wherever that projection is convex (the paper's cylinders and prisms). It is the hull of every point seen, up to the
directions between the K kept ones: a circle of radius r loses at most r (1 - cos(pi / K)), 0.2 mm for
r = 4 cm and K = 32.

``xy`` (B, K, 2) float32 and ``h`` (B, K) float32 are fields of :class:`tsdf.ObjectModels` (``footprint_xy``,
``footprint_h``); ``h`` is -inf where a slot has seen no point. So is ``seen_top_z`` (B,), the grid-frame z
of the highest point seen (:func:`fuse_top`): an object's top is at least that high. The kernels here are pure
and traceable.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxrecon.camera import Camera, backproject_pixels

#: Number of directions kept per slot.
N_DIRECTIONS = 32
#: :func:`fuse` ranks pixels by their projection rounded to this step, metres, over +-_KEY_HALF steps (+-0.41 m
#: from the grid's origin), with the index of the pixel among those looked at in the key's low _INDEX_BITS bits.
_KEY_STEP_M = 1e-4
_KEY_HALF = 1 << 12
_INDEX_BITS = 17
#: :func:`fuse` looks at most this many object pixels of a frame (the first in raster order). The paper's
#: scenes show 1-2 thousand (11 objects: 2,142); a held object in a sensing view about a thousand
#: (estimated). Pixels past it are left out, which keeps every kept point a surface point.
MAX_PIXELS = 4096
assert MAX_PIXELS < 1 << _INDEX_BITS


def directions(k: int = N_DIRECTIONS) -> np.ndarray:
    """(k, 2) float32 unit vectors at angles 2 pi i / k in the grid's xy plane."""
    a = 2 * math.pi * np.arange(k) / k
    return np.stack([np.cos(a), np.sin(a)], axis=1).astype(np.float32)


def empty(n_slots: int, k: int = N_DIRECTIONS) -> tuple[jax.Array, jax.Array]:
    """(xy (n_slots, k, 2) zeros, h (n_slots, k) -inf): no point seen."""
    return jnp.zeros((n_slots, k, 2), jnp.float32), jnp.full((n_slots, k), -jnp.inf, jnp.float32)


def _slot_pixels(B: int, T_world_grid, label, camera: Camera, depth_m, seg) -> tuple[jax.Array, jax.Array]:
    """(slot (m,) int32, B for none; grid-frame point (m, 3)) of the frame's first ``MAX_PIXELS`` object pixels
    with a return, in raster order (m = min(MAX_PIXELS, H W)), back-projected exactly into their slot's grid."""
    lab = seg.reshape(-1)
    valid = (lab >= 0) & (lab < B) & (depth_m.reshape(-1) > 0)
    m = min(MAX_PIXELS, lab.shape[0])
    (pix,) = jnp.nonzero(valid, size=m, fill_value=0)  # the first m object pixels in raster order
    ok = valid[pix] & (jnp.arange(m) < jnp.count_nonzero(valid))
    W = depth_m.shape[1]
    u, v = (pix % W).astype(jnp.float32), (pix // W).astype(jnp.float32)
    pts = backproject_pixels(u, v, depth_m.reshape(-1)[pix], camera)
    slot_of_label = (
        jnp.full((B + 1,), B, jnp.int32)
        .at[jnp.where(label >= 0, label, B)]
        .set(jnp.arange(B, dtype=jnp.int32), mode="drop")
    )  # label -> slot (B: none)
    s = jnp.where(ok, slot_of_label[jnp.clip(lab[pix], 0, B)], B)
    T = T_world_grid[jnp.minimum(s, B - 1)]  # (m, 4, 4)
    return s, jnp.einsum("nji,nj->ni", T[:, :3, :3], pts - T[:, :3, 3])  # R^T (p - t): grid-frame points


def fuse(xy, h, T_world_grid, label, camera: Camera, depth_m, seg) -> tuple[jax.Array, jax.Array]:
    """The footprints with one frame's pixels added (pure, traceable; no input checks).

    Args:
      xy: (B, K, 2) float32 kept points, grid-frame metres; h: (B, K) float32 their support values.
      T_world_grid: (B, 4, 4) slot grid poses (at this frame); label: (B,) int32 slot labels (-1 unused).
      camera: the frame's camera; depth_m: (H, W) camera z, metres (0: no return); seg: (H, W) int32 labels.

    Returns:
      (xy, h) updated: per slot and direction, the farther of the kept point and this frame's farthest pixel of
      the slot's label (pixels of other labels, without a return, or of unused slots change nothing).
    """
    B, K = h.shape
    s, local3 = _slot_pixels(B, T_world_grid, label, camera, depth_m, seg)
    m = s.shape[0]
    local = local3[:, :2]
    proj = local @ jnp.asarray(directions(K)).T  # (m, K)
    # One segment_max finds each (slot, direction)'s farthest pixel: the key is the projection rounded to
    # _KEY_STEP_M in its high bits and the pixel index in its low bits. The pixel kept is within _KEY_STEP_M of
    # the farthest; its point is kept exactly.
    q = jnp.clip(jnp.round(proj / _KEY_STEP_M), -_KEY_HALF, _KEY_HALF - 1).astype(jnp.int32) + _KEY_HALF
    key = (q << _INDEX_BITS) | jnp.arange(m, dtype=jnp.int32)[:, None]
    best = jax.ops.segment_max(key, s, num_segments=B + 1)[:B]  # (B, K); int32 min where no pixel
    found = best >= 0
    new_xy = local[best & ((1 << _INDEX_BITS) - 1)]  # (B, K, 2)
    new_h = jnp.einsum("bkj,kj->bk", new_xy, jnp.asarray(directions(K)))
    better = found & (new_h > h)
    return jnp.where(better[..., None], new_xy, xy), jnp.where(better, new_h, h)


def fuse_top(top_z, T_world_grid, label, camera: Camera, depth_m, seg) -> jax.Array:
    """(B,) float32 ``top_z`` (grid-frame z of each slot's highest seen surface point, -inf: none) with one frame's
    pixels added: the same pixels as :func:`fuse` (the first ``MAX_PIXELS`` object pixels with a return, in raster
    order), back-projected exactly. Pure, traceable; no input checks."""
    B = top_z.shape[0]
    s, local3 = _slot_pixels(B, T_world_grid, label, camera, depth_m, seg)
    best = jax.ops.segment_max(jnp.where(s < B, local3[:, 2], -jnp.inf), s, num_segments=B + 1)[:B]
    return jnp.maximum(top_z, best)


def seen_top_world(models, slot: int) -> float:
    """World z of ``slot``'s highest seen surface point (metres; -inf if none), for an upright grid."""
    T = np.asarray(models.T_world_grid, np.float64)[slot]
    return float(T[2, 3] + np.asarray(models.seen_top_z, np.float64)[slot])


def shift(xy, h, offset_xy) -> tuple[jax.Array, jax.Array]:
    """The kept points of slots whose grid frame moved by ``offset_xy`` (..., 2) metres along its own x and y
    (:func:`tsdf.recentre`): the same world points in the new frame."""
    offset = jnp.asarray(offset_xy, jnp.float32)
    dh = offset @ jnp.asarray(directions(h.shape[-1])).T
    return xy - offset[..., None, :], h - dh


def points(models, slot: int) -> np.ndarray:
    """(M, 2) float64 grid-frame xy of ``slot``'s kept points (M <= K; none if nothing was seen)."""
    h = np.asarray(models.footprint_h)[slot]
    return np.asarray(models.footprint_xy, np.float64)[slot][np.isfinite(h)]


def points_world(models, slot: int) -> np.ndarray:
    """(M, 2) world xy of ``slot``'s kept points, for an upright grid (its z axis along world z)."""
    T = np.asarray(models.T_world_grid, np.float64)[slot]
    return points(models, slot) @ T[:2, :2].T + T[:2, 3]


def front_x(xy, ys) -> np.ndarray:
    """(N,) float64 the front (least x) of the convex hull of the points ``xy`` (M, 2) on each line y = ``ys``
    (N,), metres; +inf where the hull does not reach that y. Exact: the hull's front on a line is where some
    segment between two of the points crosses it (every such segment lies in the hull)."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    ys = np.asarray(ys, np.float64).reshape(-1)
    out = np.full(len(ys), np.inf)
    if len(xy) == 0:
        return out
    p, q = xy[:, None, :], xy[None, :, :]  # every pair (M, M)
    lo, hi = np.minimum(p[..., 1], q[..., 1]), np.maximum(p[..., 1], q[..., 1])
    dy = q[..., 1] - p[..., 1]
    for n, y in enumerate(ys):
        on = (lo <= y) & (y <= hi)
        if not on.any():
            continue
        t = np.where(dy != 0, (y - p[..., 1]) / np.where(dy != 0, dy, 1.0), 0.0)
        x = p[..., 0] + t * (q[..., 0] - p[..., 0])
        x = np.where(dy != 0, x, np.minimum(p[..., 0], q[..., 0]))
        out[n] = x[on].min()
    return out


def span_front_x(xy, y_lo: float, y_hi: float) -> float:
    """The front (least x) of the convex hull of the points ``xy`` (M, 2) over the lines ``y_lo <= y <= y_hi``,
    metres: where something spanning those y and moving along +x first meets the hull. Exact: the hull's front is
    piecewise linear in y, so its least value on the span is at the span's ends or at a point inside it
    (:func:`front_x`). The hull's front-most point where the hull does not reach the span."""
    pts = np.asarray(xy, np.float64).reshape(-1, 2)
    inside = pts[(pts[:, 1] >= y_lo) & (pts[:, 1] <= y_hi), 1]
    fx = front_x(pts, np.concatenate([[y_lo, 0.5 * (y_lo + y_hi), y_hi], inside]))
    fx = fx[np.isfinite(fx)]
    return float(fx.min()) if len(fx) else float(pts[:, 0].min())


def behind_front(models, slot: int, grid, above_m: float) -> np.ndarray:
    """(X, Y, Z) bool cubes of ``grid`` (the workspace) wholly behind ``slot``'s observed front: for every y of the
    cube, the hull of its kept points (:func:`points_world`) reaches that y at an x at or before the cube's low x
    face, and the cube lies between ``above_m`` over the grid's floor and the highest surface point seen
    (:func:`seen_top_world`). All False for a grid that is not upright or with fewer than 3 points.

    ASSUMPTION (the paper's): objects are upright prisms that do not stack. The object then fills its footprint
    from the floor to at least its seen top, and its footprint holds the hull; so between any point of such a
    cube and the space in front of the object's front lies the object itself. Nothing in front of the object
    (the suction cup at its face) can reach the cube without passing through it, even if another object is there
    (the object may be thinner than it looks). ``above_m``: while the object is lifted by up to that much, the
    cubes above it are still behind it."""
    X, Y, Z = grid.shape
    out = np.zeros((X, Y, Z), bool)
    T = np.asarray(models.T_world_grid, np.float64)[slot]
    pts = points_world(models, slot)
    if len(pts) < 3 or not np.allclose(T[:3, 2], [0, 0, 1], atol=1e-3):
        return out
    v, o = grid.voxel_m, np.asarray(grid.origin_m, np.float64)
    edges_y = o[1] + np.arange(Y + 1) * v
    fx = front_x(pts, edges_y)
    col_front = np.maximum(fx[:-1], fx[1:])  # (Y,) the front is convex in y: its largest on a cube is at an end
    x_low = o[0] + np.arange(X) * v
    z_low = o[2] + np.arange(Z) * v
    rows = (z_low >= o[2] + above_m - 1e-9) & (z_low + v <= seen_top_world(models, slot) + 1e-9)
    out[:] = (x_low[:, None] >= col_front[None, :])[:, :, None] & rows[None, None, :]
    return out
