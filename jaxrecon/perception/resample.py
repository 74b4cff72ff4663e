"""Resampling object-grid masks onto the workspace grid (:func:`in_workspace`).

With ``cover=True`` a workspace voxel is marked when its cube may meet a marked object voxel's cube, so that every
point of a marked object voxel lies in a marked workspace voxel (conservative volumes as obstacles):

* grids (nearly) aligned with the world: exact cube overlap, separably (:func:`_cover_aligned`);
* turned or tilted grids: overlap with each marked voxel's world-axis-aligned bounding box (:func:`_cover_turned`,
  a superset of the true overlap and a voxel tighter per side than dilation);
* poses or masks that are tracers (inside jit), or ``exact=False``: dilation by the worst case of any rotation and
  sampling at the workspace centres (:func:`_in_workspace`), about a voxel wider on every side.

With ``cover=False``, plain nearest-voxel sampling at the workspace centres.
"""

from __future__ import annotations

import functools
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxrecon.perception.grid import VoxelGrid
from jaxrecon.perception.tsdf import ObjectModels


def _dilate(mask: jax.Array, radius: int) -> jax.Array:
    """(X, Y, Z) bool mask dilated by a (2r+1)^3 cube (separably: one axis at a time)."""
    for axis in range(3):
        n = mask.shape[axis]
        padded = jnp.pad(mask, [(radius, radius) if a == axis else (0, 0) for a in range(3)])
        out = mask
        for k in range(2 * radius + 1):
            out = out | jax.lax.slice_in_dim(padded, k, k + n, axis=axis)
        mask = out
    return mask


def _sample_one(mask: jax.Array, T_world_grid: jax.Array, grid: VoxelGrid, workspace: VoxelGrid) -> jax.Array:
    """Nearest-voxel lookup of one object mask at every workspace voxel centre."""
    centres = workspace.centres()
    R, t = T_world_grid[:3, :3], T_world_grid[:3, 3]
    local = (centres - t) @ R  # R^T (p - t): workspace centres in the grid frame
    idx, inside = grid.index_of(local)
    idx = jnp.clip(idx, 0, jnp.asarray(grid.shape) - 1)
    return inside & mask[idx[..., 0], idx[..., 1], idx[..., 2]]


#: A grid whose rotation differs from the identity by at most this (Frobenius norm of ``R - I``) is resampled
#: by exact cube overlap (:func:`_cover_aligned`), its tilt absorbed in a slack; others by their voxels' bounding
#: boxes (:func:`_cover_turned`).
ALIGNED_TOL = 1e-2
#: Slack of the exact cube-overlap test for float rounding, metres.
COVER_SLACK_M = 1e-5


def in_workspace(
    models: ObjectModels, masks: jax.Array, workspace: VoxelGrid, cover: bool = True, exact: bool = True
) -> jax.Array:
    """Resample object-grid masks onto the workspace grid.

    Args:
      models: the object models (their poses and grid).
      masks: (B, X, Y, Z) bool masks on the object grids (e.g. :func:`conservative`).
      workspace: the workspace grid (static).
      cover: if True, mark every workspace voxel whose cube may meet a marked object voxel's cube (for
        conservative volumes); if False, plain nearest-voxel sampling.
      exact: (with ``cover``) if False, every grid is dilated as a turned one is (a wider cover, about a
        voxel more on every side). Obstacles take the exact cover; an object's own space exempted from a check
        (its never-observed-free surface band) takes the wide one, as it always had.

    Covering is exact for grids (nearly) aligned with the world: a workspace voxel is marked iff its cube,
    grown by ``COVER_SLACK_M`` plus the most a point of the grid moves under the grid's tilt
    (``|R - I|_F`` times the grid's farthest corner from its frame's origin), overlaps a marked voxel's cube
    (:func:`_cover_aligned`). A turned grid's voxel stands for its world bounding box (:func:`_cover_turned`).
    Poses or masks that are tracers are dilated by the worst case of any rotation and sampled at the workspace
    centres (:func:`_in_workspace`). Either way every point of a marked object voxel lies in a marked workspace
    voxel.

    Returns:
      (B, Xw, Yw, Zw) bool.
    """
    T = models.T_world_grid
    if not cover or not exact or isinstance(T, jax.core.Tracer) or isinstance(masks, jax.core.Tracer):
        return _in_workspace(models.grid, T, jnp.asarray(masks, bool), workspace, bool(cover))
    masks = jnp.asarray(masks, bool)
    Tn = np.asarray(T, np.float64)
    dev = np.linalg.norm(Tn[:, :3, :3] - np.eye(3), axis=(1, 2))
    aligned = dev <= ALIGNED_TOL
    g = models.grid
    corners = np.asarray(g.origin_m) + np.array(np.meshgrid(*[[0.0, n * g.voxel_m] for n in g.shape])).reshape(3, -1).T
    slack = COVER_SLACK_M + dev * float(np.linalg.norm(corners, axis=1).max())
    overlap = _cover_aligned(
        g, jnp.asarray(Tn[:, :3, 3], jnp.float32), masks, jnp.asarray(slack, jnp.float32), workspace
    )
    if aligned.all():
        return overlap
    out = np.array(overlap)
    host = np.asarray(masks)
    for b in np.flatnonzero(~aligned):
        out[b] = _cover_turned(g, Tn[b], host[b], workspace)
    return jnp.asarray(out)


def _cover_turned(grid: VoxelGrid, T_world_grid: np.ndarray, mask: np.ndarray, workspace: VoxelGrid) -> np.ndarray:
    """(Xw, Yw, Zw) bool: the workspace voxels whose cube overlaps (closed, within ``COVER_SLACK_M``) the world
    bounding box of a marked voxel of ``mask`` (X, Y, Z) on ``grid`` at pose ``T_world_grid`` (4, 4): a voxel of
    side ``v`` turned by ``R`` spans ``v/2 * sum_j |R_ij|`` about its centre along world axis ``i``. A superset of
    the cubes the turned voxels meet; on the host, over the marked voxels only."""
    out = np.zeros(workspace.shape, bool)
    idx = np.argwhere(np.asarray(mask, bool))
    if not len(idx):
        return out
    T = np.asarray(T_world_grid, np.float64)
    centres = (np.asarray(grid.origin_m) + (idx + 0.5) * grid.voxel_m) @ T[:3, :3].T + T[:3, 3]
    half = 0.5 * grid.voxel_m * np.abs(T[:3, :3]).sum(axis=1) + COVER_SLACK_M
    wo, wv, shape = np.asarray(workspace.origin_m), workspace.voxel_m, np.asarray(workspace.shape)
    # Workspace voxel k spans [wo + k wv, wo + (k + 1) wv]: it meets [lo, hi] iff (lo - wo)/wv - 1 <= k <= (hi - wo)/wv.
    i_lo = np.maximum(np.ceil((centres - half - wo) / wv - 1.0), 0).astype(np.int64)
    i_hi = np.minimum(np.floor((centres + half - wo) / wv), shape - 1).astype(np.int64)
    keep = np.all(i_hi >= i_lo, axis=1)
    i_lo, i_hi = i_lo[keep], i_hi[keep]
    if not len(i_lo):
        return out
    span = int((i_hi - i_lo).max())
    for off in itertools.product(range(span + 1), repeat=3):
        ijk = i_lo + np.asarray(off)
        ok = np.all(ijk <= i_hi, axis=1)
        out[ijk[ok, 0], ijk[ok, 1], ijk[ok, 2]] = True
    return out


@functools.partial(jax.jit, static_argnames=("grid", "workspace"))
def _cover_aligned(grid: VoxelGrid, t_world_grid, masks, slack_m, workspace: VoxelGrid) -> jax.Array:
    """(B, Xw, Yw, Zw) bool: per slot, the workspace voxels whose cube grown by ``slack_m`` (B,) overlaps (closed)
    a marked cube of the grid placed at ``t_world_grid`` (B, 3) without rotation. Separable: the marked grid
    voxels overlapping a workspace voxel form a box of grid indices, so one prefix-sum range test per axis."""

    def one(mask, t, e):
        out = mask
        for axis in range(3):
            og = jnp.float32(grid.origin_m[axis]) + t[axis]
            vg, vw = jnp.float32(grid.voxel_m), jnp.float32(workspace.voxel_m)
            i = jnp.arange(workspace.shape[axis], dtype=jnp.float32)
            a = jnp.float32(workspace.origin_m[axis]) + i * vw - e  # the grown workspace cube [a, b]
            b = a + vw + 2 * e
            lo = jnp.clip(jnp.ceil((a - og) / vg - 1.0), 0, grid.shape[axis]).astype(jnp.int32)
            hi = jnp.clip(jnp.floor((b - og) / vg), -1, grid.shape[axis] - 1).astype(jnp.int32)
            n = out.shape[axis]
            cum = jnp.cumsum(out.astype(jnp.int32), axis=axis)
            cum = jnp.concatenate([jnp.zeros_like(jax.lax.slice_in_dim(cum, 0, 1, axis=axis)), cum], axis=axis)
            count = jnp.take(cum, jnp.clip(hi + 1, 0, n), axis=axis) - jnp.take(cum, jnp.clip(lo, 0, n), axis=axis)
            shape = [1, 1, 1]
            shape[axis] = -1
            out = (count > 0) & (hi >= lo).reshape(shape)
        return out

    return jax.vmap(one)(masks, t_world_grid, slack_m)


@functools.partial(jax.jit, static_argnames=("grid", "workspace", "cover"))
def _in_workspace(grid: VoxelGrid, T_world_grid, masks, workspace: VoxelGrid, cover: bool) -> jax.Array:
    r = math.ceil((0.5 * math.sqrt(3) * (workspace.voxel_m + grid.voxel_m)) / grid.voxel_m - 0.5) if cover else 0
    # Dilate into a grid padded by r voxels: workspace voxels just outside the object grid may meet it too.
    padded_grid = VoxelGrid(
        tuple(o - r * grid.voxel_m for o in grid.origin_m), grid.voxel_m, tuple(n + 2 * r for n in grid.shape)
    )
    padded = jnp.pad(masks, [(0, 0)] + [(r, r)] * 3)
    dilated = jax.vmap(lambda m: _dilate(m, r))(padded)
    return jax.vmap(lambda m, T: _sample_one(m, T, padded_grid, workspace))(dilated, T_world_grid)
