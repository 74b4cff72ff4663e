"""The convexity cut: where an object's top-down projection cannot reach, given what was seen.

ASSUMPTION (the paper's, section 2 and its appendix on the ODG): objects are upright cylinders or prisms
standing on the shelf floor, they do not stack, and two objects collide iff their top-down projections
intersect. Then an object's top-down projection ``F`` is convex, and every column over ``F`` is the object's
from the floor up to its top. What the belief has seen constrains ``F``:

* ``F`` contains the object's observed footprint ``H`` (:mod:`jaxrecon.perception.footprint`: the convex hull of
  back-projected surface points of the object);
* ``F`` holds no point observed free below the object's top (a free point in a column over ``F`` would lie in
  the object), and no point of another object's observed footprint (the projections do not overlap); with a
  scene gap ``g`` (``PerceptionConfig.min_gap_m``, ASSUMPTION: objects that never moved stand at least ``g``
  apart, as the benchmark's scenes are laid out), no point within ``g`` of one either.

So if a disk ``D`` known to hold a point outside ``F`` lies inside ``conv(H + {p})``, then ``p`` is not in ``F``
(``conv(H + {p})`` would lie in ``F``). A workspace voxel centre labelled observed free is within
``PerceptionConfig.free_lateral_m`` of a point its pixel's line of sight saw free (the voxel is labelled at
the nearest pixel), so the disk of that radius about it is such a ``D``; another object's footprint point is one
with a radius of float rounding. The set of ``p`` with ``D`` inside ``conv(H + {p})`` is convex (an intersection
of cones, one per point of ``D``), so a grid column whose four corners all lie in it for one ``D`` holds no part
of the object, at any height. :func:`excluded_columns` finds those columns; ``volumes.plausible_volumes`` clears
them from the volumes of objects that were never moved (the free labels of the workspace are from every frame
since the start, so they bound an object only where it has always stood).

:func:`disk_in_apex_hull` is the kernel, for many apexes and disks at once (jitted, fixed shapes);
:func:`excluded_columns` gathers its inputs from a belief (numpy).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxrecon.env import CameraInfo
from jaxrecon.perception import footprint as observed
from jaxrecon.perception.grid import VoxelGrid
from jaxrecon.perception.tsdf import ObjectModels
from jaxrecon.polygons import convex_hull_2d

#: Radius of the disk about another object's footprint point, metres (the points are float32 back-projections).
POINT_RADIUS_M = 1e-4
#: Vertices of the polygon inscribed in a gap's disk (:func:`_inside_others`): it lies inside the disk, so the
#: region it gives is inside the true one (within 2 % of the gap of it at 16).
GAP_POLYGON_VERTICES = 16
#: Margin of every containment test, metres (on the side of keeping a column).
EPS_M = 1e-7
#: Float32 rounding of the highest seen surface point's height, metres.
SEEN_TOP_TOL_M = 1e-4
#: Radius of the disk about a free voxel centre's exact free point (:func:`free_points`), metres. ASSUMPTION: a
#: pixel's depth is that of the first surface its centre's line of sight meets, to within this much sideways
#: (renderers draw curved faces as polygons: a 5.5 cm cylinder of 28 slices lies within 0.35 mm of its polygon).
FREE_POINT_RADIUS_M = 1e-3
#: A voxel centre projecting within this many pixels of a pixel's border gets no exact free point: its label,
#: computed in float32, may be the neighbouring pixel's.
PIXEL_BORDER_PX = 0.01


def camera_key(camera: CameraInfo) -> tuple[float, ...]:
    """A hashable key of a static camera: (width, height, fx, fy, cx, cy, the 16 entries of ``T_world_cam``)."""
    k = camera.intrinsics
    T = np.asarray(camera.T_world_cam, np.float64).reshape(-1)
    return (float(k.width), float(k.height), float(k.fx), float(k.fy), float(k.cx), float(k.cy), *map(float, T))


@functools.lru_cache(maxsize=4)
def free_points(workspace: VoxelGrid, camera: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Where each workspace voxel centre's free label was seen: ((X, Y, Z, 3) float64 world points, metres;
    (X, Y, Z) bool, certain), for the static camera ``camera`` (:func:`camera_key`).

    A centre is labelled at its nearest pixel (``jaxrecon.camera.pixel_of``), and labelled free when that pixel's
    depth lies beyond the centre's camera z (:mod:`occlusion`): the pixel's line of sight (through its centre)
    meets no surface before that z, so its point at that camera z is free. That point is returned; it is
    certain when the centre projects more than ``PIXEL_BORDER_PX`` from a pixel border (no float32 rounding can
    then change the pixel). Cached per workspace and camera (read-only arrays)."""
    w, h, fx, fy, cx, cy = camera[:6]
    T_world_cam = np.asarray(camera[6:], np.float64).reshape(4, 4)
    T = np.linalg.inv(T_world_cam)
    p = workspace.centres_np() @ T[:3, :3].T + T[:3, 3]
    z = p[..., 2]
    safe = np.where(np.abs(z) > 1e-9, z, 1e-9)
    u, v = fx * p[..., 0] / safe + cx, fy * p[..., 1] / safe + cy
    uc, vc = np.floor(u + 0.5), np.floor(v + 0.5)
    border = np.minimum(np.abs(u + 0.5 - np.round(u + 0.5)), np.abs(v + 0.5 - np.round(v + 0.5)))
    certain = (z > 0) & (border > PIXEL_BORDER_PX) & (uc >= 0) & (uc < w) & (vc >= 0) & (vc < h)
    ray = np.stack([(uc - cx) / fx * z, (vc - cy) / fy * z, z], axis=-1)
    world = ray @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    world.flags.writeable = False
    certain.flags.writeable = False
    return world, certain


def top_lower_bound_m(models: ObjectModels, slot: int, trunc_m: float, free_lateral_m: float) -> float:
    """World z (metres) that ``slot``'s object's top is known to reach, for an upright grid with an observed voxel:
    the higher of its highest seen surface point (``footprint.seen_top_world``, less float rounding) and its highest
    optimistic voxel centre less ``2 * trunc_m + free_lateral_m`` (such a voxel lies within the truncation along
    camera z, at most 1.74 times that along a ray of a 90 degree field of view, behind a surface point of the
    object seen at its pixel, and within ``free_lateral_m`` of that pixel's line of sight)."""
    g = models.grid
    T = np.asarray(models.T_world_grid, np.float64)[slot]
    opt = np.asarray((models.weight[slot] > 0) & (models.tsdf[slot] <= 0))
    top_voxel = T[2, 3] + g.origin_m[2] + (np.flatnonzero(opt.any(axis=(0, 1))).max() + 0.5) * g.voxel_m
    return max(observed.seen_top_world(models, slot) - SEEN_TOP_TOL_M, top_voxel - 2 * trunc_m - free_lateral_m)


@jax.jit
def disk_in_apex_hull(normals, offsets, vertices, apex_xy, centre_xy, radius_m) -> jax.Array:
    """Whether each disk lies inside the convex hull of a polygon and each apex.

    Args:
      normals: (K, 2) unit outward edge normals of a convex polygon ``H``; padded rows are (0, 0).
      offsets: (K,) ``H``'s support value along each normal (a vertex's dot product); padded rows +inf.
      vertices: (K, 2) ``H``'s vertices (at least 2 distinct; padded rows repeat one).
      apex_xy: (N, 2) apexes ``p``; centre_xy: (M, 2) disk centres; radius_m: (M,) disk radii (metres).

    Returns:
      (N, M) bool: the disk ``m`` lies inside ``conv(H + {p_n})`` with ``EPS_M`` to spare; False for an apex on
      or inside ``H`` (the hull is then ``H``, which holds no disk in use). Exact: the constraints are the
      support inequalities along every edge normal of ``H`` and the two tangent lines from the apex, which
      include every edge normal of the hull.
    """
    s = apex_xy @ normals.T  # (N, K) the apex along each normal
    support = jnp.maximum(offsets[None], s)  # the hull's support along H's normals
    outside = jnp.any(s > offsets[None] + EPS_M, axis=1)  # (N,)
    q = centre_xy @ normals.T + radius_m[:, None]  # (M, K) the disks' support along H's normals
    inside = jnp.ones((apex_xy.shape[0], centre_xy.shape[0]), bool)
    for k in range(normals.shape[0]):
        inside &= q[None, :, k] <= support[:, None, k] - EPS_M
    # The two tangent lines from the apex: the vertices at the extreme angles seen from it, about the direction
    # to the vertices' mean (inside H, so every vertex is within a half-turn of it for an apex outside H).
    mid = jnp.mean(vertices, axis=0)
    d0 = mid[None] - apex_xy  # (N, 2)
    dv = vertices[None] - apex_xy[:, None]  # (N, K, 2)
    cross = d0[:, None, 0] * dv[..., 1] - d0[:, None, 1] * dv[..., 0]
    dot = d0[:, None, 0] * dv[..., 0] + d0[:, None, 1] * dv[..., 1]
    ang = jnp.arctan2(cross, dot)
    for pick, sign in ((jnp.argmax(ang, axis=1), 1.0), (jnp.argmin(ang, axis=1), -1.0)):
        d = vertices[pick] - apex_xy  # (N, 2) along the tangent line
        n = sign * jnp.stack([-d[:, 1], d[:, 0]], axis=1)  # outward: left of d for the ccw-most vertex
        n = n / jnp.maximum(jnp.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        line = jnp.sum(n * apex_xy, axis=1)  # (N,)
        inside &= (centre_xy @ n.T).T + radius_m[None] <= line[:, None] - EPS_M
    return inside & outside[:, None]


def hull_constraints(hull: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(normals (k, 2), offsets (k,), vertices (k, 2)) of a counter-clockwise convex polygon (2 to k vertices; 2:
    a segment, with both sides' normals), padded to ``k`` rows as :func:`disk_in_apex_hull` takes them."""
    hull = np.asarray(hull, np.float64).reshape(-1, 2)
    n_v = len(hull)
    if not 2 <= n_v <= k:
        raise ValueError(f"hull: expected 2 to {k} vertices, got {n_v}")
    edge = np.roll(hull, -1, axis=0) - hull
    length = np.linalg.norm(edge, axis=1)
    if np.any(length <= 0):
        raise ValueError("hull: repeated vertex")
    normals = np.zeros((k, 2))
    normals[:n_v] = np.stack([edge[:, 1], -edge[:, 0]], axis=1) / length[:, None]  # right of a ccw edge
    offsets = np.full(k, np.inf)
    offsets[:n_v] = np.sum(normals[:n_v] * hull, axis=1)
    vertices = np.concatenate([hull, np.repeat(hull[:1], k - n_v, axis=0)])
    return normals, offsets, vertices


def _bucket(n: int) -> int:
    """The padded size for ``n`` disks or apexes (powers of two from 64: few compilations)."""
    return max(64, 1 << max(0, n - 1).bit_length())


def excluded_columns(
    models: ObjectModels,
    slot: int,
    free: np.ndarray | None,
    workspace: VoxelGrid,
    free_lateral_m: float,
    trunc_m: float,
    columns: np.ndarray | None = None,
    edge_only: bool = True,
    use_others: bool = True,
    rays: tuple[np.ndarray, np.ndarray] | None = None,
    gaps_m: np.ndarray | None = None,
    use_free: bool = True,
) -> np.ndarray:
    """(X, Y) bool: the columns of ``slot``'s grid that hold no part of its object (module docs), for an upright
    grid of a slot that never moved; all False when nothing can be said (fewer than 2 footprint points, no
    observed voxel, a tilted grid).

    Args:
      models: the object models (footprints, grid poses, TSDFs).
      slot: the slot.
      free: (Xw, Yw, Zw) bool, the workspace voxels observed free (in any frame; ``~belief.net_occluded``), for a
        slot that never moved; or None: the slot's own grid voxels observed free (``weight > 0``, ``tsdf > 0``:
        some observation saw the voxel in front of a surface), which ride with the object (:func:`own_free_xy`).
      workspace: the workspace grid (world frame).
      free_lateral_m: the free labels' lateral slack (``PerceptionConfig.free_lateral_m``), metres.
      trunc_m: the TSDF truncation distance, metres.
      columns: optional (X, Y) bool, the only columns to look at (e.g. those with volume left); others False.
      edge_only: use only the workspace columns (with a free voxel low enough) on the edge of that free set (a
        4-neighbour without one); the disks inside it rarely add a column and cost the most.
      use_others: also the other objects' footprints (their relative poses must be the true ones).
      rays: optional :func:`free_points` of the camera that labelled ``free`` (with ``free`` only): a free centre
        with a certain pixel is replaced by its exact free point, a disk of ``FREE_POINT_RADIUS_M``.
      gaps_m: optional (n_slots,) per other slot, metres: how far apart its top-down projection and this one's
        are known to stand (ASSUMPTION of the scene, ``PerceptionConfig.min_gap_m``; only for pairs whose
        relative pose is the scene's, i.e. neither moved); None: 0 (disjoint only).
      use_free: use the free points (``free``, or the slot's own free voxels); False: only the other objects'
        footprints (with ``use_others``), for objects that need not fill their columns (not prisms).

    Free centres below :func:`top_lower_bound_m` less ``free_lateral_m`` count (the point their pixel saw free is
    within that of them, so below the object's top); with ``rays``, exact free points below that bound less
    ``FREE_POINT_RADIUS_M``.
    """
    g = models.grid
    X, Y = g.shape[0], g.shape[1]
    none = np.zeros((X, Y), bool)
    T = np.asarray(models.T_world_grid, np.float64)[slot]
    if not np.allclose(T[:3, 2], [0, 0, 1], atol=1e-6):
        return none
    hull = convex_hull_2d(observed.points_world(models, slot))
    if len(hull) < 2:
        return none
    opt = np.asarray((models.weight[slot] > 0) & (models.tsdf[slot] <= 0))
    if not opt.any():
        return none
    z_max = top_lower_bound_m(models, slot, trunc_m, free_lateral_m) - free_lateral_m
    # The grid's corners in the world, and its xy box (disks outside it cannot lie in a hull of its points).
    cx = g.origin_m[0] + np.arange(X + 1) * g.voxel_m
    cy = g.origin_m[1] + np.arange(Y + 1) * g.voxel_m
    local = np.stack(np.meshgrid(cx, cy, indexing="ij"), axis=-1).reshape(-1, 2)
    corners = local @ T[:2, :2].T + T[:2, 3]
    lo, hi = corners.min(axis=0) - free_lateral_m, corners.max(axis=0) + free_lateral_m
    if not use_free:
        xy, r_xy = np.zeros((0, 2)), free_lateral_m
    elif free is None:
        xy, r_xy = own_free_xy(models, slot, z_max, trunc_m, free_lateral_m, edge_only), free_lateral_m
    else:
        toward = hull.mean(axis=0)
        xy, r_xy = _free_disks(np.asarray(free), workspace, z_max, free_lateral_m, edge_only, rays, toward)
    keep = np.all((xy >= lo) & (xy <= hi), axis=1)
    disks = [xy[keep]]
    radii = [np.broadcast_to(r_xy, (len(xy),))[keep]]
    others = _other_footprints(models, slot, gaps_m) if use_others else []
    for pts, _ in others:
        pts = pts[np.all((pts >= lo) & (pts <= hi), axis=1)]
        disks.append(pts)
        radii.append(np.full(len(pts), POINT_RADIUS_M))
    # Only the corners of the columns asked for (padded to a bucket: few compilations).
    want = np.ones((X, Y), bool) if columns is None else np.asarray(columns, bool)
    used = np.zeros((X + 1, Y + 1), bool)
    for dx in (0, 1):
        for dy in (0, 1):
            used[dx : X + dx, dy : Y + dy] |= want
    flat = np.flatnonzero(used.reshape(-1))
    if len(flat) == 0:
        return none
    regions = _inside_others(others, hull, corners[flat], lo, hi)  # (corner, region)
    inside = np.zeros(((X + 1) * (Y + 1), regions.shape[1]), bool)
    inside[flat] = regions
    out = _columns_of(inside.reshape(X + 1, Y + 1, -1))
    centres, radius = np.concatenate(disks), np.concatenate(radii)
    if len(centres) == 0:
        return want & out
    m = _bucket(len(centres))
    pad = m - len(centres)
    centres = np.concatenate([centres, np.repeat(centres[:1], pad, axis=0)])
    radius = np.concatenate([radius, np.full(pad, np.inf)])  # an infinite disk lies in no hull
    apex = corners[np.concatenate([flat, np.repeat(flat[:1], _bucket(len(flat)) - len(flat))])]
    normals, offsets, vertices = hull_constraints(hull, observed.N_DIRECTIONS)
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731 (numpy into the jitted kernel: no eager conversion)
    got = np.asarray(disk_in_apex_hull(f32(normals), f32(offsets), f32(vertices), f32(apex), f32(centres), f32(radius)))
    inside = np.zeros(((X + 1) * (Y + 1), m), bool)
    inside[flat] = got[: len(flat)]
    return want & (out | _columns_of(inside.reshape(X + 1, Y + 1, m)))


def _free_disks(
    free: np.ndarray, workspace: VoxelGrid, z_max: float, free_lateral_m: float, edge_only: bool, rays, toward
) -> tuple[np.ndarray, np.ndarray]:
    """((N, 2) world xy, (N,) radii, metres) of the disks the workspace's free voxels give :func:`excluded_columns`:
    without ``rays``, one per column with a free centre at most ``z_max`` high, about the column's centre, radius
    ``free_lateral_m``; with ``rays`` (:func:`free_points`), per column, the exact free point nearest to ``toward``
    (world xy, metres: the observed footprint's centre, where a disk is likeliest to fall inside a hull) of its
    voxels with a certain pixel whose point lies at most ``z_max + free_lateral_m - FREE_POINT_RADIUS_M`` high (the
    top's lower bound less the radius), radius ``FREE_POINT_RADIUS_M``, and for the columns without one a disk as
    before. (Any subset of the disks gives a sound cut; one per column keeps the kernel's size.) ``edge_only``:
    only the columns with a usable voxel on the edge of that set of columns."""
    wo, wv = np.asarray(workspace.origin_m), workspace.voxel_m
    low = wo[2] + (np.arange(workspace.shape[2]) + 0.5) * wv <= z_max  # (Zw,) centres low enough
    if rays is None:
        cols = free[:, :, low].any(axis=2)  # (Xw, Yw): a free centre low enough in the column
        xy = wo[:2] + (np.argwhere(_edge(cols) if edge_only else cols) + 0.5) * wv
        return xy, np.full(len(xy), free_lateral_m)
    pts, certain = rays
    exact = free & certain & (pts[..., 2] <= z_max + free_lateral_m - FREE_POINT_RADIUS_M)
    loose = free & ~certain & low[None, None, :]
    cols = exact.any(axis=2) | loose.any(axis=2)
    use = _edge(cols) if edge_only else cols
    sel = exact & use[:, :, None]
    ij, k = np.nonzero(sel.reshape(-1, sel.shape[2]))  # (column, layer) of each usable exact point
    cand = pts.reshape(-1, sel.shape[2], 3)[ij, k, :2]
    order = np.lexsort((np.sum((cand - np.asarray(toward)) ** 2, axis=1), ij))  # by column, nearest first
    first = order[np.r_[True, ij[order][1:] != ij[order][:-1]]] if len(order) else order
    exact_xy = cand[first]
    has_exact = np.zeros(cols.size, bool)
    has_exact[ij] = True
    loose_xy = wo[:2] + (np.argwhere(loose.any(axis=2) & use & ~has_exact.reshape(cols.shape)) + 0.5) * wv
    radii = np.concatenate([np.full(len(exact_xy), FREE_POINT_RADIUS_M), np.full(len(loose_xy), free_lateral_m)])
    return np.concatenate([exact_xy, loose_xy]), radii


def _edge(cols: np.ndarray) -> np.ndarray:
    """(X, Y) bool: the marked cells of ``cols`` with an unmarked (or off-grid) 4-neighbour."""
    pad = np.pad(cols, 1)
    return cols & ~(pad[:-2, 1:-1] & pad[2:, 1:-1] & pad[1:-1, :-2] & pad[1:-1, 2:])


def own_free_xy(
    models: ObjectModels, slot: int, z_max: float, trunc_m: float, free_lateral_m: float, edge_only: bool = True
) -> np.ndarray:
    """(N, 2) world xy of the columns of ``slot``'s (upright) grid with a voxel observed free between the object's
    bottom and ``z_max`` (world z, metres), each the centre of a disk of radius ``free_lateral_m`` that holds a
    point outside the object's projection.

    A voxel with ``weight > 0`` and ``tsdf > 0`` had an observation with ``sdf > 0`` (the running average of
    non-positive ones is not positive): the ray through its nearest pixel passed, at the voxel's camera z, a free
    point within the lateral slack of its centre, in the grid frame (the grid rides with the object; objects are
    rigid). ASSUMPTION: objects are seen no farther from the camera than the workspace's farthest point (they
    stand in the shelf or are held in front of it), so the slack is at most ``free_lateral_m``. The bottom: the
    object's lowest optimistic voxel centre lies within ``2 * trunc_m + free_lateral_m`` of a point of the object
    (:func:`top_lower_bound_m`), so the bottom is at most that high; free centres at least ``free_lateral_m`` above
    it and below ``z_max`` count. Frame-free: it holds while the object is carried."""
    g = models.grid
    T = np.asarray(models.T_world_grid, np.float64)[slot]
    weight, tsdf = np.asarray(models.weight)[slot], np.asarray(models.tsdf)[slot]
    opt = (weight > 0) & (tsdf <= 0)
    z = T[2, 3] + g.origin_m[2] + (np.arange(g.shape[2]) + 0.5) * g.voxel_m  # upright: world z of each layer
    layers = np.flatnonzero(opt.any(axis=(0, 1)))
    if len(layers) == 0:
        return np.zeros((0, 2))
    bottom_max = z[layers.min()] + 2 * trunc_m + free_lateral_m
    band = (z >= bottom_max + free_lateral_m) & (z <= z_max)
    cols = ((weight > 0) & (tsdf > 0))[:, :, band].any(axis=2)
    ij = np.argwhere(_edge(cols) if edge_only else cols)
    local = np.asarray(g.origin_m[:2]) + (ij + 0.5) * g.voxel_m
    return local @ T[:2, :2].T + T[:2, 3]


def _columns_of(inside: np.ndarray) -> np.ndarray:
    """(X, Y) bool: the columns whose four corners are all inside one region, from (X + 1, Y + 1, R) bool."""
    return np.any(inside[:-1, :-1] & inside[1:, :-1] & inside[:-1, 1:] & inside[1:, 1:], axis=-1)


#: The scales ``s`` of :func:`_inside_others`' regions ``(1 + s) K - s H``.
SCALES = (0.0, 0.125, 0.25, 0.5, 1.0, 2.0, 4.0)


def _other_footprints(models: ObjectModels, slot: int, gaps_m=None) -> list[tuple[np.ndarray, float]]:
    """(kept footprint points (world xy, (M, 2)), gap to ``slot`` (metres: ``gaps_m[k]``, or 0 without
    ``gaps_m``)) of every other active slot ``k`` with an upright grid."""
    T = np.asarray(models.T_world_grid, np.float64)
    return [
        (observed.points_world(models, int(k)), 0.0 if gaps_m is None else float(gaps_m[k]))
        for k in np.flatnonzero(np.asarray(models.label) >= 0)
        if k != slot and np.allclose(T[k, :3, 2], [0, 0, 1], atol=1e-6)
    ]


def gap_polygon(radius_m: float) -> np.ndarray:
    """(GAP_POLYGON_VERTICES, 2) a counter-clockwise regular polygon inscribed in the disk of ``radius_m`` about
    the origin (metres): every point of it lies in the disk."""
    t = 2 * np.pi * np.arange(GAP_POLYGON_VERTICES) / GAP_POLYGON_VERTICES
    return radius_m * np.stack([np.cos(t), np.sin(t)], axis=1)


def _inside_others(others: list[tuple[np.ndarray, float]], hull: np.ndarray, corners: np.ndarray, lo, hi) -> np.ndarray:
    """(C, R) bool: the corners (C, 2), world xy, inside each region (R of them) that another object's observed
    footprint ``K`` (the hull of one of ``others``' point sets) keeps the object out of: for ``s >= 0``, a point
    ``p`` inside ``(1 + s) K - s H`` is ``(1 + s) x - s h`` with ``x`` in ``K`` and ``h`` in ``H``, so ``x`` lies
    on the segment from ``p`` to ``h``, in ``conv(H + {p})``; were ``p`` in the object's projection, so would ``x``
    be, inside the other's. With the pair's gap ``g`` (each of ``others`` is (points, g), metres) ``K`` becomes
    ``K + P``, ``P`` the polygon inscribed in the disk of ``g`` less twice the points' rounding
    (:func:`gap_polygon`): its points lie nearer than ``g`` to the other object, so the object's projection holds
    none. That region is convex: a column whose four corners lie inside it (by ``POINT_RADIUS_M``) for one ``s``
    and one ``K`` is excluded (``s = 0``: inside ``K``, or ``K + P``). For corners and ``H`` in the box
    ``lo``..``hi``, ``x`` is too, so footprints outside it (grown by the gap) are skipped.
    :func:`excluded_columns` needs the four corners of a column in one region, so each region has its column."""
    regions = []
    for pts, gap_m in others:
        r = max(gap_m - 2 * POINT_RADIUS_M, 0.0)
        other = convex_hull_2d(pts)
        if len(other) < (1 if r > 0 else 3) or np.any(other.max(axis=0) + r < lo) or np.any(other.min(axis=0) - r > hi):
            continue
        # The region's edge normals are K's, P's and -H's (a Minkowski sum of convex polygons); its support along
        # n is (1 + s) (h_K(n) + h_P(n)) + s h_-H(n). Along every such normal the corner must lie inside.
        grown = [gap_polygon(r)] if r > 0 else []
        normal = np.concatenate([_edge_normals(p) for p in [other, -hull, *grown] if len(p) >= 2])
        h_k, h_minus_h = (other @ normal.T).max(axis=0), (-hull @ normal.T).max(axis=0)
        if grown:
            h_k = h_k + (grown[0] @ normal.T).max(axis=0)
        along = corners @ normal.T  # (C, A)
        for s in SCALES:
            regions.append(np.all(along <= (1 + s) * h_k + s * h_minus_h - POINT_RADIUS_M, axis=-1))
    return np.stack(regions, axis=-1) if regions else np.zeros((len(corners), 1), bool)


def _edge_normals(polygon: np.ndarray) -> np.ndarray:
    """(K, 2) unit outward normals of a counter-clockwise convex polygon's edges (2 vertices: both sides)."""
    edge = np.roll(polygon, -1, axis=0) - polygon
    edge = edge[np.linalg.norm(edge, axis=1) > 0]
    return np.stack([edge[:, 1], -edge[:, 0]], axis=1) / np.linalg.norm(edge, axis=1, keepdims=True)


def lateral_slack_m(intrinsics, T_world_cam: np.ndarray, low_m, high_m) -> float:
    """The lateral slack of a free label (metres): a voxel centre is labelled at its nearest pixel, whose line of
    sight passes within half a pixel in u and v of it, at the same camera z; at most ``0.5 z sqrt(1/fx^2 +
    1/fy^2)`` with z the largest camera z of a corner of the box ``low_m``..``high_m`` (world, metres)."""
    lo, hi = np.asarray(low_m, np.float64), np.asarray(high_m, np.float64)
    corners = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])])
    T = np.linalg.inv(np.asarray(T_world_cam, np.float64))
    z = float((corners @ T[:3, :3].T + T[:3, 3])[:, 2].max())
    return 0.5 * max(z, 0.0) * math.sqrt(1 / intrinsics.fx**2 + 1 / intrinsics.fy**2)
