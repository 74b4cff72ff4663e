"""Reconstruction accuracy against the ground truth: each object's model at the end of a trial beside the true object.

Slot ``i`` of the belief models object ``i`` (segmentation label ``i``). Per object, with the true object at its
final pose (``world.truth.object_poses()``):

* **voxel IoU** (:func:`voxel_ious`): on a :data:`LATTICE_M` lattice of world points (anchored at the world's
  origin) over the union of the true object's axis-aligned bounds and its model's, the intersection over union of
  the true occupancy (:func:`sims.geometry.model_points_inside`: a mesh's own solid, not its hull) and the model's.
  ``iou`` takes the reconstruction as the TSDF's inside (:func:`tsdf_occupancy`: where the eight voxels around a
  point were all observed, the trilinear TSDF below zero; elsewhere the plausible volume); ``iou_volume`` takes the
  plausible volume alone (:func:`jaxrecon.perception.volumes.plausible_volumes`, the planner's conservative model:
  a point is in it when the 6 mm grid voxel that holds it, through ``inv(T_world_grid)``, is);
* **Chamfer distance** (:func:`chamfer`) between the model's TSDF surface (:func:`zero_crossings`: the vertex set
  marching cubes would give, mapped to the world) and the true surface (:func:`sims.geometry.surface_points`
  at :data:`SURFACE_SPACING_M`: a mesh's own visual surface): ``accuracy_m`` is the mean distance from a TSDF
  point to its nearest true point, ``completeness_m`` from a true point to its nearest TSDF point, and
  ``chamfer_m`` their mean.

:func:`object_accuracy` gives one dict per object (:data:`ACCURACY_KEYS`); an object without a slot has no model
(``status``, ``iou``, ``volume_m3`` None) and one without TSDF surface no distances (None). Plain numpy and scipy
outside jit: about 0.1 s for 11 objects once the belief's plausible volumes are known (the algorithm's last
success check computes them; they are cached per belief).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from experiments.reconstruction import STATUS_NAMES, true_volume_m3
from jaxrecon.perception import order, volumes
from jaxrecon.perception.grid import VoxelGrid
from sims.geometry import model_points_inside, surface_points

#: Spacing of the IoU's lattice of world points, metres.
LATTICE_M = 0.005
#: Spacing of the samples of the true surface, metres.
SURFACE_SPACING_M = 0.002
#: The keys of one object's accuracy record, in order.
ACCURACY_KEYS = ("object", "shape", "mesh", "status", "iou", "iou_volume", "chamfer_m", "accuracy_m",
                 "completeness_m", "volume_m3", "true_volume_m3")  # fmt: skip


class AccuracyError(ValueError):
    """A belief and a world that do not fit together (more objects than slots is fine: those have no model)."""


# ----------------------------------------------------------------------------- geometry


def box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(8, 3) corners of the axis-aligned box ``[lo, hi]``."""
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])], np.float64)


def _transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    T = np.asarray(T, np.float64)
    return np.asarray(points, np.float64) @ T[:3, :3].T + T[:3, 3]


def object_half_extents(obj) -> np.ndarray:
    """(3,) half extents of an object's bounding box in its own frame (centred on it), metres."""
    if obj.shape == "box":
        return np.asarray(obj.size, np.float64) / 2
    if obj.shape == "cylinder":
        return np.array([obj.radius, obj.radius, obj.height / 2], np.float64)
    if obj.shape == "mesh":
        return np.asarray(obj.mesh_shape().extents, np.float64) / 2
    raise NotImplementedError(f"no bounds for shape {obj.shape!r}")


def object_bounds(obj, T_world_obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-frame axis-aligned bounds (low (3,), high (3,)) of an object at ``T_world_obj`` (4, 4), metres."""
    h = object_half_extents(obj)
    corners = _transform(T_world_obj, box_corners(-h, h))
    return corners.min(0), corners.max(0)


def mask_bounds(mask: np.ndarray, grid: VoxelGrid, T_world_grid: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """World-frame axis-aligned bounds (low (3,), high (3,)) of the voxels of ``mask`` (X, Y, Z) on ``grid`` posed
    by ``T_world_grid`` (4, 4), metres: those of the index box that holds them; None for an empty mask."""
    idx = np.argwhere(np.asarray(mask, bool))
    if not len(idx):
        return None
    origin = np.asarray(grid.origin_m, np.float64)
    lo, hi = origin + idx.min(0) * grid.voxel_m, origin + (idx.max(0) + 1) * grid.voxel_m
    corners = _transform(T_world_grid, box_corners(lo, hi))
    return corners.min(0), corners.max(0)


def lattice(lo: np.ndarray, hi: np.ndarray, step_m: float = LATTICE_M) -> np.ndarray:
    """(N, 3) world points ``(k + 1/2) * step_m`` (integer k per axis) inside the box ``[lo, hi]``, metres: the
    centres of a lattice's cells anchored at the world's origin (the cells meeting the box, at least one per axis)."""
    axes = []
    for a, b in zip(np.asarray(lo, np.float64), np.asarray(hi, np.float64)):
        k = np.arange(math.floor(a / step_m), max(math.ceil(b / step_m), math.floor(a / step_m) + 1))
        axes.append((k + 0.5) * step_m)
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def in_mask(points_world: np.ndarray, mask: np.ndarray, grid: VoxelGrid, T_world_grid: np.ndarray) -> np.ndarray:
    """(N,) bool: the grid voxel holding each world point (N, 3) is in ``mask`` (X, Y, Z) (False off the grid)."""
    T = np.asarray(T_world_grid, np.float64)
    local = (np.asarray(points_world, np.float64) - T[:3, 3]) @ T[:3, :3]  # inv(T) for a rigid pose
    idx = np.floor((local - np.asarray(grid.origin_m)) / grid.voxel_m).astype(np.int64)
    inside = np.all((idx >= 0) & (idx < np.asarray(grid.shape)), axis=-1)
    out = np.zeros(len(idx), bool)
    out[inside] = np.asarray(mask, bool)[tuple(idx[inside].T)]
    return out


def tsdf_occupancy(
    points_world: np.ndarray, tsdf: np.ndarray, weight: np.ndarray, mask: np.ndarray, grid: VoxelGrid, T_world_grid
) -> np.ndarray:
    """(N,) bool: the reconstruction's inside at world points (N, 3): where the eight grid voxel centres around a
    point (its trilinear cell) were all observed (``weight > 0``), the trilinear interpolation of ``tsdf`` is
    below zero (the zero level set's inside, to sub-voxel precision); elsewhere (next to never-observed voxels,
    off the grid's centres) the voxel holding it is in ``mask`` (X, Y, Z), the plausible volume."""
    T = np.asarray(T_world_grid, np.float64)
    local = (np.asarray(points_world, np.float64) - T[:3, 3]) @ T[:3, :3]
    u = (local - np.asarray(grid.origin_m)) / grid.voxel_m - 0.5  # in voxel-centre units
    base = np.floor(u).astype(np.int64)
    frac = u - base
    shape = np.asarray(grid.shape)
    d, seen = np.asarray(tsdf, np.float64), np.asarray(weight) > 0
    inside_cell = np.all((base >= 0) & (base + 1 < shape), axis=1)
    value = np.zeros(len(u))
    observed = inside_cell.copy()
    b = np.clip(base, 0, shape - 2)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                idx = (b[:, 0] + dx, b[:, 1] + dy, b[:, 2] + dz)
                w = np.where(dx, frac[:, 0], 1 - frac[:, 0]) * np.where(dy, frac[:, 1], 1 - frac[:, 1])
                w = w * np.where(dz, frac[:, 2], 1 - frac[:, 2])
                value += w * d[idx]
                observed &= seen[idx]
    return np.where(observed, value < 0, in_mask(points_world, mask, grid, T_world_grid))


def voxel_ious(
    obj,
    T_world_obj: np.ndarray,
    mask: np.ndarray,
    grid: VoxelGrid,
    T_world_grid: np.ndarray,
    step_m: float = LATTICE_M,
    tsdf: np.ndarray | None = None,
    weight: np.ndarray | None = None,
) -> tuple[float, float | None]:
    """(IoU of the mask, IoU of the TSDF's inside or None): the true object ``obj`` at ``T_world_obj`` (4, 4)
    against the grid mask (X, Y, Z) on ``grid`` posed by ``T_world_grid`` (4, 4) and, with ``tsdf`` and ``weight``
    (X, Y, Z), against :func:`tsdf_occupancy` (the mask where unobserved), both counted on one ``step_m``
    :func:`lattice` over the union of the object's and the mask's bounds; in [0, 1]."""
    lo, hi = object_bounds(obj, T_world_obj)
    box = mask_bounds(mask, grid, T_world_grid)
    if box is not None:
        lo, hi = np.minimum(lo, box[0]), np.maximum(hi, box[1])
    p = lattice(lo, hi, step_m)
    truth = model_points_inside(obj, T_world_obj, p)

    def iou(model: np.ndarray) -> float:
        union = np.count_nonzero(truth | model)
        return float(np.count_nonzero(truth & model)) / union if union else 0.0

    of_mask = iou(in_mask(p, mask, grid, T_world_grid))
    if tsdf is None:
        return of_mask, None
    return of_mask, iou(tsdf_occupancy(p, tsdf, weight, mask, grid, T_world_grid))


def voxel_iou(
    obj,
    T_world_obj: np.ndarray,
    mask: np.ndarray,
    grid: VoxelGrid,
    T_world_grid: np.ndarray,
    step_m: float = LATTICE_M,
    tsdf: np.ndarray | None = None,
    weight: np.ndarray | None = None,
) -> float:
    """The one IoU of :func:`voxel_ious`: the TSDF's inside's with ``tsdf`` and ``weight``, else the mask's."""
    of_mask, of_tsdf = voxel_ious(obj, T_world_obj, mask, grid, T_world_grid, step_m, tsdf, weight)
    return of_mask if of_tsdf is None else of_tsdf


def zero_crossings(tsdf: np.ndarray, weight: np.ndarray, grid: VoxelGrid) -> np.ndarray:
    """The zero level set's vertices of a TSDF grid: marching cubes' vertex set, without its triangles.

    On every edge between two neighbouring voxel centres (along x, y or z) whose voxels are both observed
    (``weight > 0``) and lie on opposite sides (one ``tsdf < 0``, the other ``>= 0``), the point where the linear
    interpolation of ``tsdf`` crosses zero.

    Args:
      tsdf: (X, Y, Z) signed distances (any unit: only the ratio along an edge matters).
      weight: (X, Y, Z) fusion weights; 0 = never observed.
      grid: the grid (voxel centres in its frame).

    Returns:
      (N, 3) float64 grid-frame points, metres.
    """
    d = np.asarray(tsdf, np.float64)
    seen = np.asarray(weight) > 0
    if d.shape != tuple(grid.shape) or seen.shape != d.shape:
        raise AccuracyError(f"tsdf {d.shape} and weight {seen.shape} must have the grid's shape {grid.shape}")
    negative = d < 0
    origin = np.asarray(grid.origin_m, np.float64)
    out = [np.zeros((0, 3))]
    for axis in range(3):
        low = tuple(slice(0, -1) if a == axis else slice(None) for a in range(3))
        high = tuple(slice(1, None) if a == axis else slice(None) for a in range(3))
        edge = seen[low] & seen[high] & (negative[low] != negative[high])
        d0, d1 = d[low][edge], d[high][edge]
        p = origin + (np.argwhere(edge) + 0.5) * grid.voxel_m
        p[:, axis] += d0 / (d0 - d1) * grid.voxel_m
        out.append(p)
    return np.concatenate(out)


def chamfer(model_points: np.ndarray, true_points: np.ndarray) -> dict[str, float] | None:
    """``{chamfer_m, accuracy_m, completeness_m}`` of two point sets (N, 3) and (M, 3), metres: the mean distance
    from a model point to its nearest true point (accuracy), from a true point to its nearest model point
    (completeness) and the mean of the two (Chamfer). None when either set is empty."""
    a, b = np.asarray(model_points, np.float64), np.asarray(true_points, np.float64)
    if not len(a) or not len(b):
        return None
    accuracy = float(np.mean(cKDTree(b).query(a)[0]))
    completeness = float(np.mean(cKDTree(a).query(b)[0]))
    return {"chamfer_m": 0.5 * (accuracy + completeness), "accuracy_m": accuracy, "completeness_m": completeness}


# ----------------------------------------------------------------------------- per object


def _rounded(value: float | None, digits: int) -> float | None:
    return None if value is None else round(float(value), digits)


def object_accuracy(belief, world) -> list[dict]:
    """Every object's model against the true object at its final pose (see the module docs).

    Args:
      belief: the final :class:`jaxrecon.perception.Belief`.
      world: the :class:`sims.world.World` it was made in (still open: its ground truth is read).

    Returns:
      One dict per object of ``world.instance`` (:data:`ACCURACY_KEYS`): ``object`` (index), ``shape``, ``mesh``
      (its reference or None), ``status`` (a name of ``experiments.reconstruction.STATUS_NAMES``; None: no slot),
      ``iou``, ``iou_volume``, ``chamfer_m``, ``accuracy_m``, ``completeness_m`` (metres; None: no TSDF surface),
      ``volume_m3`` (the plausible volume's) and ``true_volume_m3``.
    """
    objects = world.instance.objects
    poses = world.truth.object_poses()
    models = belief.models
    grid = models.grid
    labels = np.asarray(models.label)
    masks = volumes.plausible_volumes(belief)
    codes = np.asarray(order.status_codes(belief.status))
    tsdf, weight = np.asarray(models.tsdf), np.asarray(models.weight)
    T_world_grid = np.asarray(models.T_world_grid, np.float64)
    if len(poses) != len(objects):
        raise AccuracyError(f"{len(poses)} object poses for {len(objects)} objects")
    out = []
    for i, obj in enumerate(objects):
        row = dict.fromkeys(ACCURACY_KEYS)
        row.update(object=i, shape=obj.shape, mesh=obj.mesh if obj.shape == "mesh" else None)
        row["true_volume_m3"] = _rounded(true_volume_m3(obj), 9)  # a mesh's: its own solid, as the IoU's truth
        out.append(row)
        if i >= len(labels) or labels[i] < 0:
            continue
        row["status"] = STATUS_NAMES.get(int(codes[i]), str(int(codes[i])))
        row["volume_m3"] = _rounded(np.count_nonzero(masks[i]) * grid.voxel_volume_m3, 9)
        of_mask, of_tsdf = voxel_ious(obj, poses[i], masks[i], grid, T_world_grid[i], tsdf=tsdf[i], weight=weight[i])
        row["iou"], row["iou_volume"] = _rounded(of_tsdf, 4), _rounded(of_mask, 4)
        vertices = _transform(T_world_grid[i], zero_crossings(tsdf[i], weight[i], grid))
        distances = chamfer(vertices, surface_points(obj, poses[i], SURFACE_SPACING_M))
        if distances is not None:
            row.update({k: _rounded(v, 6) for k, v in distances.items()})
    return out
