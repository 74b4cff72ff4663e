"""Balls covering robot geometry for the belief checker: a cylinder (the suction cup) as balls, so that its check
reaches little beyond its flat faces (a capsule's end caps reach a radius beyond them)."""

from __future__ import annotations

import functools
import math

import numpy as np

#: The cup's covering balls: radius of each relative to the cup's (disc cover) and axial layers at most that apart.
CUP_RINGS = ((0.0, 1), (0.4, 6), (0.84, 12))


def cylinder_cover(radius_m: float, half_length_m: float) -> tuple[np.ndarray, float]:
    """See :func:`_cylinder_cover` (computed once per size; the caller gets its own copy of the centres)."""
    pts, r = _cylinder_cover(float(radius_m), float(half_length_m))
    return pts.copy(), r


@functools.lru_cache(maxsize=8)
def _cylinder_cover(radius_m: float, half_length_m: float) -> tuple[np.ndarray, float]:
    """Balls covering a cylinder (axis z, centred at the origin): ((S, 3) centres, metres; their radius, metres).

    The disc is covered by discs at the ring radii :data:`CUP_RINGS` (fractions of ``radius_m``, with the given
    counts); their covering radius ``a`` is measured on a polar grid of the disc (rim included) plus the grid's
    own spacing. The layers along z, ``s`` apart with ``s <= a``, end at both faces; each ball has radius
    ``sqrt(a^2 + (s / 2)^2)``. Every point of the cylinder lies in a ball; the balls reach about ``a`` beyond the
    faces (a capsule of the cylinder reaches ``radius_m``)."""
    R, h = float(radius_m), float(half_length_m)
    if not R > 0 or not h >= 0:
        raise ValueError(f"radius_m, half_length_m: need > 0 and >= 0, got {radius_m}, {half_length_m}")
    centres = np.array(
        [
            (
                f * R * math.cos(2 * math.pi * (i + 0.5 * (k % 2)) / n),
                f * R * math.sin(2 * math.pi * (i + 0.5 * (k % 2)) / n),
            )
            for k, (f, n) in enumerate(CUP_RINGS)
            for i in range(n)
        ]
    )
    step = R / 200
    rr, tt = np.meshgrid(np.linspace(0.0, R, 201), np.linspace(0.0, 2 * math.pi, 1257, endpoint=False))
    test = np.stack([rr * np.cos(tt), rr * np.sin(tt)], -1).reshape(-1, 2)
    a = float(np.sqrt(((test[:, None] - centres[None]) ** 2).sum(-1)).min(1).max()) + step
    n_z = max(2, math.ceil(2 * h / a) + 1)  # layers at most a apart: half gaps at most a / 2
    zs = np.linspace(-h, h, n_z)
    half_gap = h / (n_z - 1)
    pts = np.array([(x, y, z) for z in zs for x, y in centres])
    return pts, math.sqrt(a * a + half_gap * half_gap)
