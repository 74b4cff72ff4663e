"""Tight boxes of the objects' volumes inside the workspace cubes that cover them (the checker's exact stage).

The belief checker's obstacle fields live on the workspace grid (1 cm cubes). An object's plausible volume
(object-grid voxels, 6 mm, at the grid's pose) marks every workspace cube it may meet
(``volumes.in_workspace(cover=True)``), so a voxel reaching half a millimetre into a cube marks all of it, and a
robot sample 9 mm from that cube can be 15 mm from the object's voxels. The fields stay on the cubes (their
distances bound the true ones from below); the exact stage (:class:`collision_np.ExactCubes`) decides the samples
near a cube by a box inside it that still holds every point of the object voxels there:

* for each object voxel, its axis-aligned bounding box in the world (a turned grid's cube: half-extent
  ``h * sum_k |R_ak|`` per world axis ``a``), grown by the cover's float slack;
* per workspace cube, the union over the included objects' voxels of those boxes clipped to the cube (a box:
  lowest lows, highest highs);
* cubes never observed free stand for the bounding box of their fine voxels never observed free
  (``Belief.net_occluded_fine``, :func:`hidden_boxes`); without the fine record they stay whole.

Every point of an included object voxel lies in its bounding box, and the part inside a cube lies in the clipped
box, so the exact distance to the boxes is never more than the distance to the object voxels it stands for.
"""

from __future__ import annotations

import itertools

import numpy as np

from jaxrecon.perception import memo
from jaxrecon.perception.grid import VoxelGrid
from jaxrecon.perception.tsdf import ObjectModels
from jaxrecon.perception.volumes import COVER_SLACK_M
from jaxrecon.planning import collision_np
from jaxrecon.planning.sweep import CHILDREN


def slot_boxes(models: ObjectModels, mask: np.ndarray, slot: int, workspace: VoxelGrid):
    """The clipped bounding boxes of ``slot``'s marked voxels (``mask`` (X, Y, Z) on its object grid, at its belief
    pose) in the workspace cubes they reach, one union box per cube: (distinct flat cube indices (M,) int64, lows
    (M, 3), highs (M, 3)), metres."""
    g = models.grid
    T = np.asarray(models.T_world_grid, np.float64)[slot]
    idx = np.argwhere(np.asarray(mask, bool))
    if len(idx) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    centres = (np.asarray(g.origin_m) + (idx + 0.5) * g.voxel_m) @ T[:3, :3].T + T[:3, 3]
    half = 0.5 * g.voxel_m * np.abs(T[:3, :3]).sum(axis=1) + COVER_SLACK_M  # (3,) world half-extent of a voxel
    lo, hi = centres - half, centres + half
    wo, wv, shape = np.asarray(workspace.origin_m), workspace.voxel_m, np.asarray(workspace.shape)
    i_lo = np.floor((lo - wo) / wv).astype(np.int64)
    i_hi = np.floor((hi - wo) / wv).astype(np.int64)
    span = int((i_hi - i_lo).max())
    flat, lows, highs = [], [], []
    for off in itertools.product(range(span + 1), repeat=3):
        ijk = i_lo + np.asarray(off)
        ok = np.all((ijk <= i_hi) & (ijk >= 0) & (ijk < shape), axis=1)
        if not ok.any():
            continue
        ijk = ijk[ok]
        cube_lo = wo + ijk * wv
        flat.append(np.ravel_multi_index(ijk.T, tuple(shape)))
        lows.append(np.maximum(lo[ok], cube_lo))
        highs.append(np.minimum(hi[ok], cube_lo + wv))
    flat, lows, highs = np.concatenate(flat), np.concatenate(lows), np.concatenate(highs)
    order = np.argsort(flat, kind="stable")
    cubes, first = np.unique(flat[order], return_index=True)  # one box per cube: the union of its voxels' boxes
    return cubes, np.minimum.reduceat(lows[order], first), np.maximum.reduceat(highs[order], first)


def hidden_boxes(hidden: np.ndarray, hidden_fine: np.ndarray, workspace: VoxelGrid):
    """The boxes of never-observed-free cubes: per cube of ``hidden`` ((X, Y, Z) bool) with a fine voxel in
    ``hidden_fine`` ((2X, 2Y, 2Z) bool, the fine voxels never observed free: ``sweep.fine_hidden``), the bounding box
    of those fine voxels (the whole cube when all 8 are); a cube none of whose fine voxels is hidden has none (it was
    seen free in parts that cover it). (distinct flat cube indices (M,) int64, lows (M, 3), highs (M, 3)), metres,
    as :func:`slot_boxes`."""
    cubes = np.argwhere(np.asarray(hidden, bool))  # (K, 3): only the hidden cubes' 8 fine voxels are read
    kids = 2 * cubes[:, None, :] + CHILDREN[None]  # (K, 8, 3)
    f = np.asarray(hidden_fine, bool)[kids[..., 0], kids[..., 1], kids[..., 2]]  # (K, 8)
    has = f.any(axis=1)
    cubes, f = cubes[has], f[has]
    # Per axis, whether a hidden fine voxel lies in the cube's lower half (offset 0) or upper half (offset 1).
    low = np.stack([np.where(f[:, CHILDREN[:, a] == 0].any(axis=1), 0.0, 0.5) for a in range(3)], axis=1)
    high = np.stack([np.where(f[:, CHILDREN[:, a] == 1].any(axis=1), 1.0, 0.5) for a in range(3)], axis=1)
    v = workspace.voxel_m
    cube_lo = np.asarray(workspace.origin_m) + cubes * v
    flat = np.ravel_multi_index(cubes.T, workspace.shape).astype(np.int64)
    return flat, cube_lo + low * v, cube_lo + high * v


def cube_boxes(parts, whole: np.ndarray, workspace: VoxelGrid) -> tuple[np.ndarray, np.ndarray]:
    """Per workspace cube, the box that stands for it in the exact stage: ((X, Y, Z, 3) lows, highs), metres.

    Args:
      parts: the included objects' :func:`slot_boxes` results; a cube's box is the union of theirs in it.
      whole: (X, Y, Z) bool cubes kept whole (other obstacles there).
    Cubes with neither get an empty box (lows +inf, highs -inf).
    """
    n = int(np.prod(workspace.shape))
    lo, hi = np.full((n, 3), np.inf), np.full((n, 3), -np.inf)
    for flat, lows, highs in parts:
        np.minimum.at(lo, flat, lows)
        np.maximum.at(hi, flat, highs)
    w = np.flatnonzero(np.asarray(whole, bool).reshape(-1))
    cube_lo = (
        np.asarray(workspace.origin_m) + np.stack(np.unravel_index(w, workspace.shape), axis=1) * workspace.voxel_m
    )
    lo[w], hi[w] = cube_lo, cube_lo + workspace.voxel_m
    return lo.reshape(*workspace.shape, 3), hi.reshape(*workspace.shape, 3)


class ObjectBoxes:
    """:func:`slot_boxes` by content (a slot's mask and grid pose; the last ``size`` kept), and the checker's exact
    stages built from them."""

    def __init__(self, workspace: VoxelGrid, size: int = 64):
        self.workspace = workspace
        self._cache = memo.ContentCache(size)

    def parts(self, models: ObjectModels, masks: np.ndarray, slots) -> list:
        T = np.asarray(models.T_world_grid, np.float64)
        out = []
        for s in slots:
            key = memo.digest(masks[int(s)], T[int(s)])
            out.append(self._cache.get(key, lambda s=int(s): slot_boxes(models, masks[s], s, self.workspace)))
        return out

    def exact(self, mask: np.ndarray, hidden: np.ndarray, hidden_fine, models: ObjectModels, masks: np.ndarray, slots):
        """:class:`collision_np.ExactCubes` of the obstacle ``mask`` (X, Y, Z): its cubes in ``hidden`` (never
        observed free) by the boxes of their fine voxels in ``hidden_fine`` ((2X, 2Y, 2Z) bool; None: whole,
        :func:`hidden_boxes`), and by the boxes of the objects ``slots`` (``masks`` (n_max, X, Y, Z) their
        object-grid volumes); a cube in both, by the union of its boxes."""
        ws = self.workspace
        hidden = np.asarray(hidden) & np.asarray(mask)
        parts = self.parts(models, masks, slots)
        if hidden_fine is None:
            boxes = cube_boxes(parts, hidden, ws)
        else:
            boxes = cube_boxes([*parts, hidden_boxes(hidden, hidden_fine, ws)], np.zeros(ws.shape, bool), ws)
        return collision_np.ExactCubes(mask, ws.origin_m, ws.voxel_m, boxes)
