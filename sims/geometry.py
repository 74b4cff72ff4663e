"""Ground-truth occupancy of objects: which points lie inside an object at a pose."""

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
