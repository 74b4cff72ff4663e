"""Ground-truth geometry of objects: which points lie inside an object at a pose, and points on its surface."""

from __future__ import annotations

import numpy as np

from sims.instances import ObjectSpec


def points_inside(obj: ObjectSpec, T_world_obj: np.ndarray, points_world: np.ndarray, pad_m: float = 0.0) -> np.ndarray:
    """Whether each point lies inside the object (grown by ``pad_m``; negative shrinks it).

    Args:
      obj: the object's shape (its position and yaw are ignored: ``T_world_obj`` places it).
      T_world_obj: (4, 4) pose of the object's centre (bounding-box centre) in the world frame.
      points_world: (..., 3) points in the world frame, metres.
      pad_m: grow the shape by this distance, metres (an L-infinity pad for boxes, radial and
        vertical for cylinders, along every facet's normal for meshes).

    A mesh's occupancy is its collision hull (:class:`sims.meshes.MeshShape`), the shape the world collides with.

    Returns:
      (...,) bool.
    """
    T = np.asarray(T_world_obj, dtype=np.float64)
    p = np.asarray(points_world, dtype=np.float64)
    local = (p - T[:3, 3]) @ T[:3, :3]
    if obj.shape == "box":
        half = np.asarray(obj.size) / 2 + pad_m
        return np.all(np.abs(local) <= half, axis=-1)
    if obj.shape == "cylinder":
        radial = np.hypot(local[..., 0], local[..., 1]) <= obj.radius + pad_m
        return radial & (np.abs(local[..., 2]) <= obj.height / 2 + pad_m)
    if obj.shape == "mesh":
        return obj.mesh_shape().contains(local, pad_m)
    raise NotImplementedError(f"no ground-truth occupancy for shape {obj.shape!r}")


def _cells(length_m: float, spacing_m: float) -> np.ndarray:
    """Centres of the ``ceil(length / spacing)`` equal cells of ``[-length / 2, length / 2]`` (at least one)."""
    n = max(int(np.ceil(length_m / spacing_m - 1e-9)), 1)
    return (np.arange(n) + 0.5) * (length_m / n) - length_m / 2


def _box_surface(size: np.ndarray, spacing_m: float) -> np.ndarray:
    """(N, 3) centres of equal cells (edges at most ``spacing_m``) on the six faces of a box centred at 0."""
    out = []
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        cu, cv = np.meshgrid(_cells(size[u], spacing_m), _cells(size[v], spacing_m), indexing="ij")
        for sign in (-1.0, 1.0):
            face = np.empty((cu.size, 3))
            face[:, axis], face[:, u], face[:, v] = sign * size[axis] / 2, cu.ravel(), cv.ravel()
            out.append(face)
    return np.concatenate(out)


def _cylinder_surface(radius: float, height: float, spacing_m: float) -> np.ndarray:
    """(N, 3) points on a cylinder centred at 0 (axis z): its side on equal (arc, z) cells, its two caps on the
    square lattice of ``spacing_m`` cells whose centres lie in the disk (the centre alone for a tiny disk)."""
    n_arc = max(int(np.ceil(2 * np.pi * radius / spacing_m - 1e-9)), 3)
    angle, z = np.meshgrid((np.arange(n_arc) + 0.5) * (2 * np.pi / n_arc), _cells(height, spacing_m), indexing="ij")
    side = np.stack([radius * np.cos(angle.ravel()), radius * np.sin(angle.ravel()), z.ravel()], axis=-1)
    c = _cells(2 * radius, spacing_m)
    cx, cy = (a.ravel() for a in np.meshgrid(c, c, indexing="ij"))
    keep = np.hypot(cx, cy) <= radius
    disk = np.stack([cx[keep], cy[keep]], axis=-1) if keep.any() else np.zeros((1, 2))
    caps = [np.c_[disk, np.full(len(disk), sign * height / 2)] for sign in (-1.0, 1.0)]
    return np.concatenate([side, *caps])


def model_points_inside(obj: ObjectSpec, T_world_obj: np.ndarray, points_world: np.ndarray) -> np.ndarray:
    """Whether each point lies inside the object itself, (...,) bool: :func:`points_inside` for boxes and
    cylinders; for a mesh, its model's own solid (:meth:`sims.meshes.MeshShape.solid_contains`, what the camera
    sees: a mug's inside is outside it) rather than its collision hull."""
    if obj.shape != "mesh":
        return points_inside(obj, T_world_obj, points_world)
    T = np.asarray(T_world_obj, dtype=np.float64)
    local = (np.asarray(points_world, dtype=np.float64) - T[:3, 3]) @ T[:3, :3]
    return obj.mesh_shape().solid_contains(local)


def surface_points(obj: ObjectSpec, T_world_obj: np.ndarray, spacing_m: float = 0.002) -> np.ndarray:
    """Points on the object's surface, about one per ``spacing_m``^2 of its area, spread evenly over it.

    Args:
      obj: the object's shape (its position and yaw are ignored: ``T_world_obj`` places it).
      T_world_obj: (4, 4) pose of the object's centre (bounding-box centre) in the world frame.
      spacing_m: the samples' spacing, metres (> 0).

    A box's six faces and a cylinder's side and both caps are covered by regular cells at most ``spacing_m``
    across (their centres: area-uniform samples); a mesh's points are its own (visual) surface's area-weighted
    random samples, :meth:`sims.meshes.MeshShape.surface_samples` (seed 0).

    Returns:
      (N, 3) float64 world-frame points, metres.
    """
    if not spacing_m > 0:
        raise ValueError(f"spacing_m: must be positive, got {spacing_m}")
    if obj.shape == "box":
        local = _box_surface(np.asarray(obj.size, np.float64), spacing_m)
    elif obj.shape == "cylinder":
        local = _cylinder_surface(float(obj.radius), float(obj.height), spacing_m)
    elif obj.shape == "mesh":
        local = obj.mesh_shape().surface_samples(spacing_m)
    else:
        raise NotImplementedError(f"no surface samples for shape {obj.shape!r}")
    T = np.asarray(T_world_obj, dtype=np.float64)
    return local @ T[:3, :3].T + T[:3, 3]
