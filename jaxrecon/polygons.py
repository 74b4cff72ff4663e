"""Convex polygons in the plane: hulls and overlap (numpy, float64)."""

from __future__ import annotations

import numpy as np


def convex_hull_2d(points: np.ndarray) -> np.ndarray:
    """(K, 2) vertices of the convex hull of (N, 2) points, counter-clockwise, no repeated vertex (Andrew's
    monotone chain). Fewer than 3 distinct points, or collinear points, give the 1 or 2 extreme points."""
    pts = np.unique(np.asarray(points, np.float64).reshape(-1, 2), axis=0)  # sorted by x, then y
    if len(pts) < 3:
        return pts

    def chain(seq):
        out: list = []
        for p in seq:
            while len(out) >= 2:
                (ax, ay), (bx, by) = out[-2], out[-1]
                if (bx - ax) * (p[1] - ay) - (by - ay) * (p[0] - ax) > 0:
                    break
                out.pop()
            out.append(p)
        return out

    lower, upper = chain(pts), chain(pts[::-1])
    return np.array(lower[:-1] + upper[:-1])


def convex_polygons_overlap(a: np.ndarray, b: np.ndarray, tol_m: float = 0.0) -> bool:
    """Whether convex polygons ``a`` (K, 2) and ``b`` (L, 2) (vertices in order; 1 or 2 vertices: a point or a
    segment) overlap by more than ``tol_m`` metres: their penetration depth (the least shift that separates
    them, the minimum over the separating-axis candidates: each edge normal of both, and the x and y axes)
    exceeds ``tol_m``. Touching polygons do not overlap."""
    a, b = np.asarray(a, np.float64).reshape(-1, 2), np.asarray(b, np.float64).reshape(-1, 2)
    if len(a) == 0 or len(b) == 0:
        return False
    axes = [np.eye(2)]
    for poly in (a, b):
        if len(poly) >= 2:
            edge = np.roll(poly, -1, axis=0) - poly
            edge = edge[np.linalg.norm(edge, axis=1) > 0]
            axes.append(np.stack([-edge[:, 1], edge[:, 0]], axis=1) / np.linalg.norm(edge, axis=1, keepdims=True))
    n = np.concatenate(axes)
    pa, pb = a @ n.T, b @ n.T  # (K, A), (L, A)
    depth = np.minimum(pa.max(0) - pb.min(0), pb.max(0) - pa.min(0))  # (A,) shift along each axis to separate
    return bool(depth.min() > tol_m)
