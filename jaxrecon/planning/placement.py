"""Placement sampling by convolution (paper section 5: "sample viable placements ... by convolution").

A placement puts an object down on the shelf floor at a new position and yaw. The planner builds a
2-D collision map of the floor, rasterises the object's conservative footprint at K yaw angles, and
one batched convolution gives every free placement at once.

Frames, units and index mapping
-------------------------------
* The map is the workspace grid's (x, y) plane (world = shelf frame, metres): map cell (i, j) is the
  column of workspace voxels ``[:, :, i, j]``'s footprint, with centre
  ``origin_m[:2] + (i + 0.5, j + 0.5) * voxel_m``.
* The *reference point* of an object is the (x, y) of its grid frame's origin (``T_world_grid[:3, 3]``,
  the centre of its object grid). A placement ``(x, y, yaw)`` moves the object rigidly: the reference
  point goes to ``(x, y)``, the object turns by ``yaw`` radians about the world z axis through the
  reference point (relative to its current orientation; yaw 0 keeps it), and its height is unchanged:
  ``T_new = [Rz(yaw) R, (x, y, t_z)]`` for ``T_world_grid = [R, t]``; or, given the height it first stood at,
  it is set down upright at that height (see :func:`placed_pose`).
* Kernels are ``(K, 2c+1, 2c+1)``; kernel cell (a, b) covers the floor square centred on the
  reference point plus ``((a - c), (b - c)) * voxel_m``.
* :func:`free_placements` pads the map with blocked cells by c (outside the map = walls, or off the
  floor at the opening) and correlates 'VALID' (no kernel flip): ``free[k, i, j]`` says whether the
  reference point may go to the centre of map cell (i, j) at yaw ``yaws[k]``. Output shape = map shape.

Conservativeness: a map column is blocked if any voxel in it, floor to shelf top, is blocked (simple
and safe: an object standing on the floor spans the column's lower part, and we do not reason about
heights); a kernel cell is on if the axis-aligned box of any projected footprint voxel touches it.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxrecon.env import ShapeError
from jaxrecon.perception import volumes
from jaxrecon.perception.belief import Belief
from jaxrecon.perception.grid import VoxelGrid
from jaxrecon.perception.tsdf import ObjectModels

_EPS_M = 1e-6  # touching counts as overlap (closed intervals), with float slack


def _border_cells(margin_m: float, voxel_m: float) -> int:
    return int(math.ceil(margin_m / voxel_m - 1e-9)) if margin_m > 0 else 0


def _dilate2d(mask: jax.Array, r: int) -> jax.Array:
    """(X, Y) bool mask dilated by a (2r+1)^2 square, separably; outside the map counts as clear."""
    for axis in range(2):
        n = mask.shape[axis]
        padded = jnp.pad(mask, [(r, r) if a == axis else (0, 0) for a in range(2)])
        mask = jnp.any(jnp.stack([jax.lax.slice_in_dim(padded, k, k + n, axis=axis) for k in range(2 * r + 1)]), 0)
    return mask


@jax.jit(static_argnames=("wall_cells", "front_cells", "clearance_cells", "low_layers", "above_layer"))
def _collision_map(
    net_occluded: jax.Array,
    cons_ws: jax.Array,
    exclude_slot: jax.Array,
    extra: jax.Array,
    wall_cells: int,
    front_cells: int,
    clearance_cells: int,
    low_layers: int,
    above_layer: int = 0,
) -> jax.Array:
    X, Y, Z = net_occluded.shape
    others = jnp.arange(cons_ws.shape[0]) != exclude_slot
    occluded = net_occluded & (jnp.arange(Z) >= low_layers)
    blocked3 = occluded | jnp.any(cons_ws & others[:, None, None, None], axis=0) | jnp.any(extra, axis=0)
    blocked = jnp.any(blocked3[:, :, above_layer:], axis=2)  # (X, Y): a column is blocked if any voxel in it is
    if clearance_cells:
        blocked = _dilate2d(blocked, clearance_cells)
    i, j = jnp.arange(X)[:, None], jnp.arange(Y)[None, :]
    walls = (i >= X - wall_cells) | (j < wall_cells) | (j >= Y - wall_cells) | (i < front_cells)
    return blocked | walls


def collision_map(
    belief: Belief,
    exclude_slot: int,
    extra_occupied=None,
    wall_margin_m: float = 0.0,
    front_margin_m: float = 0.0,
    clearance_m: float = 0.0,
    hidden_min_height_m: float = 0.0,
    above_m: float = 0.0,
) -> jax.Array:
    """(X, Y) bool map of the shelf floor on the workspace grid's (x, y): True = blocked column.

    A column is blocked if any of its voxels (floor to shelf top) is net-occluded (never observed
    free), inside any object's conservative volume other than ``exclude_slot``'s (the object being
    placed; pass -1 to keep all), or in ``extra_occupied``. Cells within ``wall_margin_m`` of the back
    and side walls and within ``front_margin_m`` of the opening are blocked too.

    Args:
      belief: the belief (workspace grid, net occlusion, object models).
      exclude_slot: the slot being placed, -1 for none.
      extra_occupied: optional (X, Y, Z) or (M, X, Y, Z) bool workspace masks that must stay clear
        (e.g. the next target's sweep volume and vision cone, the robot's space at its grasp).
      wall_margin_m, front_margin_m: floor border kept clear, metres (rounded up to whole cells).
      clearance_m: obstacles grown by this much (square dilation, whole cells rounded up), metres.
      hidden_min_height_m: net-occluded voxels lying wholly below this height above the workspace floor
        are ignored (default 0: none). Safe when every hidden object reaches at least this height in
        each column it occupies (upright boxes and cylinders at least this tall); it stops a thin
        never-observed-free floor layer (a perception artefact at grazing view) from blocking rows.
      above_m: only voxels reaching above this height over the workspace grid's bottom block a column (default 0: every
        voxel): the map of what blocks an object carried with its bottom that high (less ``clearance_m``, which
        the caller subtracts; the layers are whole voxels, a voxel counting if any part of it is above).

    Raises:
      ShapeError: ``exclude_slot`` not a slot, or ``extra_occupied`` of the wrong shape.
      ValueError: a negative margin.
    """
    ws = belief.config.workspace
    n = belief.config.n_max
    if not (isinstance(exclude_slot, (int, np.integer)) and -1 <= exclude_slot < n):
        raise ShapeError(f"exclude_slot: expected an int slot in [-1, {n}), got {exclude_slot!r}")
    margins = dict(
        wall_margin_m=wall_margin_m,
        front_margin_m=front_margin_m,
        clearance_m=clearance_m,
        hidden_min_height_m=hidden_min_height_m,
        above_m=above_m,
    )
    for name, value in margins.items():
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{name}: expected a finite margin >= 0, got {value}")
    if extra_occupied is None:
        extra = jnp.zeros((1, *ws.shape), bool)
    else:
        extra = jnp.asarray(extra_occupied)
        extra = extra[None] if extra.ndim == 3 else extra
        if extra.ndim != 4 or extra.shape[1:] != ws.shape or extra.dtype != jnp.bool_:
            raise ShapeError(
                f"extra_occupied: expected bool (X, Y, Z) or (M, X, Y, Z) with (X, Y, Z) = {ws.shape}, "
                f"got {extra.dtype} {tuple(extra.shape)}"
            )
    v = ws.voxel_m
    # The object volumes on the workspace grid: separately jitted (compiled once, whatever the margins).
    cons_ws = volumes.in_workspace(belief.models, volumes.conservative_in_shelf(belief), ws, cover=True)
    return _collision_map(
        belief.net_occluded,
        cons_ws,
        jnp.int32(exclude_slot),
        extra,
        _border_cells(wall_margin_m, v),
        _border_cells(front_margin_m, v),
        _border_cells(clearance_m, v),
        int(math.floor(hidden_min_height_m / v + 1e-9)),
        int(math.floor(above_m / v)),  # no epsilon: a layer reaching a hair above counts
    )


def kernel_half_cells(grid: VoxelGrid, cell_m: float) -> int:
    """c such that a (2c+1)^2 kernel of ``cell_m`` cells holds the floor projection of any rotation
    of ``grid`` about its frame's origin (the grid's circumradius)."""
    radius = math.sqrt(sum(max(abs(o), abs(o + n * grid.voxel_m)) ** 2 for o, n in zip(grid.origin_m, grid.shape)))
    return max(0, int(math.ceil(radius / cell_m - 0.5 - 1e-9)))


@jax.jit(static_argnames=("grid", "cell_m"))
def _footprints(
    masks: jax.Array, T_world_grid: jax.Array, slot: jax.Array, yaws: jax.Array, grid: VoxelGrid, cell_m: float
) -> jax.Array:
    mask, T = masks[slot], T_world_grid[slot].astype(jnp.float32)
    c = kernel_half_cells(grid, cell_m)
    nz = grid.shape[2]
    z = jnp.arange(nz)
    col = jnp.any(mask, axis=2)  # (X, Y) grid columns with any marked voxel
    zlo = jnp.min(jnp.where(mask, z, nz), axis=2)
    zhi = jnp.max(jnp.where(mask, z, -1), axis=2)
    centres = grid.centres()[:, :, 0, :]  # (X, Y, 3) at z index 0
    dz = jnp.array([0.0, 0.0, grid.voxel_m], jnp.float32)
    ends = jnp.stack([centres + zlo[..., None] * dz, centres + zhi[..., None] * dz])  # (2, X, Y, 3) grid frame
    ends = jnp.einsum("ij,exyj->exyi", T[:3, :3], ends)[..., :2].reshape(2, -1, 2)  # offsets from the reference
    col = col.reshape(-1)
    cy, sy = jnp.cos(yaws), jnp.sin(yaws)
    Rz = jnp.stack([jnp.stack([cy, -sy], -1), jnp.stack([sy, cy], -1)], -2)  # (K, 2, 2)
    p = jnp.einsum("kij,epj->kepi", Rz, ends)  # (K, 2, P, 2) rotated column end points
    # Half extents of a voxel cube's floor projection along world x, y: 0.5 v sum_j |(Rz R)_ij|.
    half = 0.5 * grid.voxel_m * jnp.sum(jnp.abs(jnp.einsum("kij,jl->kil", Rz, T[:2, :3])), axis=-1)  # (K, 2)
    lo = jnp.min(p, axis=1) - half[:, None, :] - _EPS_M  # (K, P, 2) box of each column's projection
    hi = jnp.max(p, axis=1) + half[:, None, :] + _EPS_M
    off = (jnp.arange(2 * c + 1, dtype=jnp.float32) - c) * cell_m  # kernel cell centres
    touch = (lo[..., None] <= off + 0.5 * cell_m) & (hi[..., None] >= off - 0.5 * cell_m)  # (K, P, 2, 2c+1)
    touch = touch & col[None, :, None, None]
    tx, ty = touch[:, :, 0].astype(jnp.float32), touch[:, :, 1].astype(jnp.float32)
    return jnp.einsum("kpa,kpb->kab", tx, ty) > 0.5


def footprints(models: ObjectModels, slot: int, yaws, cell_m: float = 0.01, masks=None) -> jax.Array:
    """(K, 2c+1, 2c+1) bool conservative footprint kernels of one object at K yaws.

    The slot's object-grid mask (default: its conservative volume, :func:`volumes.conservative`; pass
    ``volumes.conservative_in_shelf(belief)`` to cut an unmoved object's unseen part to the shelf) is
    projected onto the floor at the object's current pose, turned by each yaw about the reference point
    (the grid frame's origin) and rasterised on ``cell_m`` cells centred on it: a cell is on if the
    axis-aligned box of any voxel's projection (exact box of a cube; each grid column's marked span
    taken whole) touches it. c = :func:`kernel_half_cells` holds every rotation of the grid.

    Args:
      models: the object models (poses, grid).
      slot: the object's slot.
      yaws: (K,) yaw angles, radians, relative to the object's current orientation.
      cell_m: kernel cell size, metres: the workspace voxel size (the map's cells).
      masks: optional (B, X, Y, Z) bool object-grid masks replacing the conservative volumes.

    Raises:
      ShapeError: bad slot, yaws or masks.
    """
    n = models.n_slots
    if not (isinstance(slot, (int, np.integer)) and 0 <= slot < n):
        raise ShapeError(f"slot: expected an int in [0, {n}), got {slot!r}")
    yaws = jnp.asarray(yaws, jnp.float32)
    if yaws.ndim != 1 or yaws.shape[0] < 1 or not bool(jnp.all(jnp.isfinite(yaws))):
        raise ShapeError(f"yaws: expected finite (K,) angles with K >= 1, got shape {tuple(yaws.shape)}")
    if not (math.isfinite(cell_m) and cell_m > 0):
        raise ValueError(f"cell_m: expected a positive size, got {cell_m}")
    masks = volumes.conservative(models) if masks is None else jnp.asarray(masks)
    if masks.shape != (n, *models.grid.shape) or masks.dtype != jnp.bool_:
        raise ShapeError(f"masks: expected bool {(n, *models.grid.shape)}, got {masks.dtype} {tuple(masks.shape)}")
    return _footprints(masks, models.T_world_grid, jnp.int32(slot), yaws, models.grid, float(cell_m))


@jax.jit
def _free_placements(cmap: jax.Array, kernels: jax.Array) -> jax.Array:
    cx, cy = (kernels.shape[1] - 1) // 2, (kernels.shape[2] - 1) // 2
    padded = jnp.pad(cmap, ((cx, cx), (cy, cy)), constant_values=True).astype(jnp.float32)
    hits = jax.lax.conv_general_dilated(
        padded[None, None],
        kernels.astype(jnp.float32)[:, None],
        window_strides=(1, 1),
        padding="VALID",
        dimension_numbers=("NCHW", "OIHW", "NCHW"),
        precision=jax.lax.Precision.HIGHEST,
    )[0]  # (K, X, Y) number of blocked cells under each placed kernel (exact small integers)
    return hits < 0.5


def free_placements(cmap, kernels) -> jax.Array:
    """(K, X, Y) bool: ``free[k, i, j]`` iff kernel k with its centre on map cell (i, j) covers no
    blocked cell (cells outside the map count as blocked). One batched correlation, no kernel flip.

    Args:
      cmap: (X, Y) bool collision map (True = blocked), e.g. :func:`collision_map`.
      kernels: (K, kx, ky) bool footprints with odd kx, ky (centre ((kx-1)/2, (ky-1)/2)).
    """
    cmap, kernels = jnp.asarray(cmap), jnp.asarray(kernels)
    if cmap.ndim != 2 or cmap.dtype != jnp.bool_:
        raise ShapeError(f"cmap: expected a bool (X, Y) map, got {cmap.dtype} {tuple(cmap.shape)}")
    if kernels.ndim != 3 or kernels.dtype != jnp.bool_ or kernels.shape[1] % 2 == 0 or kernels.shape[2] % 2 == 0:
        raise ShapeError(f"kernels: expected bool (K, kx, ky) with odd kx, ky, got {kernels.dtype} {kernels.shape}")
    return _free_placements(cmap, kernels)


def placements_to_world(indices, yaws, workspace: VoxelGrid) -> np.ndarray:
    """(N, 3) float64 world placements (x, y, yaw) of (N, 3) int indices (k, i, j) into ``free``."""
    idx = np.asarray(indices, dtype=np.int64).reshape(-1, 3)
    yaws = np.asarray(yaws, dtype=np.float64)
    if idx.size and (idx[:, 0].min() < 0 or idx[:, 0].max() >= len(yaws)):
        raise ShapeError(f"indices: yaw index out of range [0, {len(yaws)})")
    x = workspace.origin_m[0] + (idx[:, 1] + 0.5) * workspace.voxel_m
    y = workspace.origin_m[1] + (idx[:, 2] + 0.5) * workspace.voxel_m
    return np.stack([x, y, yaws[idx[:, 0]]], axis=-1)


@jax.jit(static_argnames=("radius_cells",))
def contact_scores(free: jax.Array, radius_cells: int = 2) -> jax.Array:
    """(K, X, Y) int32: for each cell (i, j) of ``free`` (K, X, Y), the number of cells of the window at and behind it
    (rows i to i + r, toward the back wall; columns j - r to j + r), at the same yaw, that are not free placements
    (cells outside the map count as not free); at most (r + 1)(2r + 1) - 1. A placement against the back or a side
    wall or another object behind or beside it scores high, one in open floor 0; the opening side does not count, so
    that drawing high scores first packs objects from the back and keeps the open floor in front whole."""
    r = int(radius_cells)
    K, X, Y = free.shape
    blocked = jnp.pad(~free, ((0, 0), (r, r), (r, r)), constant_values=True).astype(jnp.int32)
    rows = sum(jax.lax.slice_in_dim(blocked, a, a + X, axis=1) for a in range(r, 2 * r + 1))
    return sum(jax.lax.slice_in_dim(rows, b, b + Y, axis=2) for b in range(2 * r + 1))


@jax.jit(static_argnames=("n",))
def sample_placement_indices(
    free: jax.Array, n: int, rng_key: jax.Array, priority: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """(n, 3) int32 indices (k, i, j) of n distinct placements drawn without replacement from ``free`` (K, X, Y),
    and (n,) bool validity (False rows beyond the free set's size). Uniformly, or with ``priority`` ((K, X, Y)
    integers >= 0, e.g. :func:`contact_scores`) the highest priority first, uniformly among equal ones."""
    u = jax.random.uniform(rng_key, (free.size,))
    if priority is not None:
        u = u + jnp.maximum(priority, 0).reshape(-1).astype(jnp.float32)
    scores = jnp.where(free.reshape(-1), u, -1.0)
    top, flat = jax.lax.top_k(scores, min(n, free.size))
    idx = jnp.stack(jnp.unravel_index(flat, free.shape), axis=-1).astype(jnp.int32)
    return idx, top >= 0.0


def sample_placements(free, n: int, rng_key, yaws, workspace: VoxelGrid, priority=None) -> np.ndarray:
    """(m, 3) world placements (x, y, yaw), m = min(n, number free), without replacement: uniformly, or with
    ``priority`` the highest first (:func:`sample_placement_indices`).

    Args:
      free: (K, X, Y) bool from :func:`free_placements`; yaws: its (K,) yaws; workspace: its grid.
      n: how many to draw; rng_key: a JAX PRNG key.
      priority: optional (K, X, Y) integers >= 0 (e.g. :func:`contact_scores`).
    """
    free = jnp.asarray(free)
    if free.ndim != 3 or free.dtype != jnp.bool_ or free.shape[1:] != workspace.shape[:2]:
        raise ShapeError(f"free: expected bool (K, {workspace.shape[0]}, {workspace.shape[1]}), got {free.shape}")
    if np.shape(yaws) != (free.shape[0],):
        raise ShapeError(f"yaws: expected shape ({free.shape[0]},), got {np.shape(yaws)}")
    if priority is not None and np.shape(priority) != free.shape:
        raise ShapeError(f"priority: expected shape {tuple(free.shape)}, got {np.shape(priority)}")
    if not (isinstance(n, (int, np.integer)) and n >= 0):
        raise ValueError(f"n: expected an int >= 0, got {n!r}")
    if n == 0:
        return np.zeros((0, 3))
    pri = None if priority is None else jnp.asarray(priority, jnp.int32)
    idx, valid = sample_placement_indices(free, int(n), rng_key, pri)
    return placements_to_world(np.asarray(idx)[np.asarray(valid)], yaws, workspace)


def placed_pose(T_world_grid, placement, rest_z_m: float | None = None) -> np.ndarray:
    """(4, 4) grid pose after a placement (x, y, yaw).

    ``rest_z_m`` None: ``[Rz(yaw) R, (x, y, t_z)]`` (turned about the vertical; every point keeps its height).
    ``rest_z_m`` given (the grid origin's height when the object stood upright on the floor, metres): upright,
    ``[Rz(yaw + heading(R)), (x, y, rest_z_m)]``, where ``heading(R)`` is the yaw of the grid's x axis. An
    object moved several times carries each set-down's small IK error (up to 1 degree, 1 mm) in its pose;
    setting it down upright at its first height keeps that error from accumulating, so that its lowest point
    stays on the floor (see ``grasping.place``, which checks the executed set-down against this pose).
    """
    T = np.asarray(T_world_grid, dtype=np.float64)
    x, y, yaw = (float(v) for v in np.asarray(placement, dtype=np.float64).reshape(3))
    out = T.copy()
    if rest_z_m is None:
        out[:3, :3] = _rot_z(yaw) @ T[:3, :3]
    else:
        out[:3, :3] = _rot_z(yaw + math.atan2(T[1, 0], T[0, 0]))
        out[2, 3] = float(rest_z_m)
    out[:2, 3] = (x, y)
    return out


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
