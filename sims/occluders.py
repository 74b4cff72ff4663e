"""Occlusion geometry of upright objects seen from a pinhole camera, without rendering.

A sufficient test that one object hides another completely (:func:`occludes`), from convex
image outlines of boxes (exact) and cylinders (inscribed or circumscribed rim polygons). A mesh has an outer outline
only (its collision hull's vertices): the image of a non-convex model may have dents and holes inside its hull's.
"""

from __future__ import annotations

import math

import numpy as np

from jaxrecon.polygons import convex_hull_2d
from sims.instances import CameraSpec, ObjectSpec, footprint_polygon
from sims.scene import camera_axes

#: Object 0's image outline must lie this far inside object 1's, pixels. Covers rasterisation at the
#: outlines' edges and MuJoCo's tessellated cylinders (28 slices: within 0.7 % of the radius).
HIDDEN_MARGIN_PX = 0.5
#: Vertices of the polygons that approximate a cylinder's rims in the occlusion check.
_RIM_VERTICES = 48


def _object_points(obj: ObjectSpec, outer: bool) -> np.ndarray:
    """(k, 3) points whose convex hull approximates the object, in the shelf frame, metres.

    Boxes: the 8 corners (exact). Cylinders: regular polygons at both rims, inscribed
    (``outer=False``, hull inside the cylinder) or circumscribed (``outer=True``, hull around it). Meshes: the
    collision hull's vertices (``outer=True`` only; ValueError for ``outer=False``).
    """
    p = np.asarray(obj.position, dtype=float)
    if obj.shape == "mesh":
        if not outer:
            raise ValueError(f"a mesh ({obj.mesh}) has no inner outline: its image may have holes inside its hull's")
        c, s = math.cos(obj.yaw), math.sin(obj.yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return obj.mesh_shape().hull_vertices @ R.T + p
    h = obj.half_height
    if obj.shape == "box":
        hx, hy = obj.size[0] / 2, obj.size[1] / 2
        c, s = math.cos(obj.yaw), math.sin(obj.yaw)
        local = np.array([[sx * hx, sy * hy] for sx in (-1, 1) for sy in (-1, 1)])
        xy = local @ np.array([[c, s], [-s, c]]) + p[:2]
    else:
        r = obj.radius / math.cos(math.pi / _RIM_VERTICES) if outer else obj.radius
        a = np.arange(_RIM_VERTICES) * (2 * math.pi / _RIM_VERTICES)
        xy = p[:2] + r * np.stack([np.cos(a), np.sin(a)], axis=1)
    k = len(xy)
    return np.vstack([np.c_[xy, np.full(k, p[2] - h)], np.c_[xy, np.full(k, p[2] + h)]])


def image_outline(obj: ObjectSpec, camera: CameraSpec, *, outer: bool) -> np.ndarray:
    """Convex outline (k, 2) of an object's image, counter-clockwise, in normalised image
    coordinates (tangent of the angle off the optical axis, right and up).

    ``outer=True`` gives an outline that contains the true one, ``outer=False`` one inside it (boxes and cylinders
    only).
    """
    right, up, forward = camera_axes(camera)
    rel = _object_points(obj, outer) - np.asarray(camera.position, dtype=float)
    z = rel @ forward
    if np.any(z <= 0):
        raise ValueError("object reaches behind the camera")
    return convex_hull_2d(np.stack([rel @ right / z, rel @ up / z], axis=1))


def inside_with_margin(points: np.ndarray, hull: np.ndarray, margin: float) -> bool:
    """Whether every point of ``points`` (k, 2) lies inside the CCW convex polygon ``hull`` (m, 2), at least
    ``margin`` (in the points' units) from its edges' lines."""
    edges = np.roll(hull, -1, axis=0) - hull
    lengths = np.linalg.norm(edges, axis=1)
    rel = points[:, None, :] - hull[None, :, :]
    cross = edges[None, :, 0] * rel[..., 1] - edges[None, :, 1] * rel[..., 0]
    return bool(np.all(cross >= margin * lengths[None, :]))


def extent_along(obj: ObjectSpec, direction: np.ndarray) -> tuple[float, float]:
    """(min, max) of the footprint projected onto a unit floor direction, metres."""
    if obj.shape in ("box", "mesh"):
        proj = footprint_polygon(obj) @ direction
        return float(proj.min()), float(proj.max())
    c = float(np.dot(obj.position[:2], direction))
    return c - obj.radius, c + obj.radius


def occludes(front: ObjectSpec, back: ObjectSpec, camera: CameraSpec, margin_px: float = HIDDEN_MARGIN_PX) -> bool:
    """Whether ``front`` hides ``back`` completely from the camera (a sufficient test).

    True when a vertical plane, perpendicular to the floor direction from the camera to the
    front object's centre, separates the two footprints with the camera on the front side, and
    the back object's (outer) image outline lies at least ``margin_px`` pixels inside the front
    object's (inner) outline. Every camera ray that reaches the back object then meets the front
    object first.
    """
    cam_xy = np.asarray(camera.position[:2], dtype=float)
    d = np.asarray(front.position[:2], dtype=float) - cam_xy
    norm = float(np.linalg.norm(d))
    if norm < 1e-9:
        return False
    d /= norm
    if extent_along(front, d)[1] >= extent_along(back, d)[0]:
        return False
    pixel = 2 * math.tan(math.radians(camera.fovy_deg) / 2) / camera.height
    return inside_with_margin(
        image_outline(back, camera, outer=True), image_outline(front, camera, outer=False), margin_px * pixel
    )
