"""Distance fields over voxel grids: exact distance from voxel centres to the nearest marked voxel cube.

The field is built by a separable min-plus transform (one brute-force pass per axis over a bounded
range of offsets), exact up to a cap. Per axis the distance from the centre of voxel ``i`` to the
cube of voxel ``j`` is ``max(0, |i - j| - 1/2)`` voxels; the squared Euclidean distance from a point
to a box is the sum of these per-axis squares, hence separable. Values beyond ``cap_m`` are clipped
to ``cap_m``, which keeps every value a lower bound of the true distance.

A lower bound at any point ``p`` follows from the distance being 1-Lipschitz: for any voxel
centre ``c``, ``dist(p) >= D(c) - |p - c|``; :func:`lower_bound` takes the best of the 8 centres
around ``p``. The grid is padded with unmarked voxels so that points beyond the padded grid lie at
least ``pad`` voxels from every marked voxel.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxrecon.perception import memo
from jaxrecon.perception.grid import VoxelGrid


def padded(grid: VoxelGrid, pad: int) -> VoxelGrid:
    """``grid`` grown by ``pad`` voxels on every side."""
    return VoxelGrid(
        tuple(o - pad * grid.voxel_m for o in grid.origin_m), grid.voxel_m, tuple(n + 2 * pad for n in grid.shape)
    )


def _pass(f: jax.Array, axis: int, k: int) -> jax.Array:
    """min over offsets |d| <= k of f shifted by d along ``axis`` plus the per-axis cost (voxel units)."""
    n = f.shape[axis]
    pad = [(k, k) if a == axis else (0, 0) for a in range(3)]
    fp = jnp.pad(f, pad, constant_values=jnp.inf)
    out = f
    for d in range(1, k + 1):
        cost = jnp.float32((d - 0.5) ** 2)
        out = jnp.minimum(out, jax.lax.slice_in_dim(fp, k - d, k - d + n, axis=axis) + cost)
        out = jnp.minimum(out, jax.lax.slice_in_dim(fp, k + d, k + d + n, axis=axis) + cost)
    return out


@jax.jit(static_argnames=("cap_voxels",))
def cube_distance(mask: jax.Array, cap_voxels: float) -> jax.Array:
    """(X, Y, Z) float32 distance in voxels from each voxel centre to the nearest marked voxel cube
    (0 inside marked voxels), exact up to ``cap_voxels`` and clipped to it."""
    k = int(math.ceil(cap_voxels + 0.5))
    f = jnp.where(mask, 0.0, jnp.inf).astype(jnp.float32)
    for axis in range(3):
        f = _pass(f, axis, k)
    return jnp.minimum(jnp.sqrt(f), jnp.float32(cap_voxels))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DistanceField:
    """Lower bounds of the distance to a set of voxel cubes.

    Attributes:
      dist_m: (X, Y, Z) float32 distance from each voxel centre to the set, metres (capped).
      grid: the (padded) grid of ``dist_m`` (static).
    """

    dist_m: jax.Array
    grid: VoxelGrid = dataclasses.field(metadata=dict(static=True))


def build(mask, grid: VoxelGrid, pad: int, cap_m: float) -> DistanceField:
    """The field of the cubes marked in ``mask`` (on ``grid``), on ``grid`` padded by ``pad`` voxels.

    Points beyond the padded grid are treated as at least ``pad * voxel_m`` away: choose ``pad`` and
    ``cap_m`` at least as large as the biggest clearance queried (plus the voxel diagonal for cap_m).
    """
    m = jnp.pad(jnp.asarray(mask, bool), [(pad, pad)] * 3)
    d = cube_distance(m, cap_voxels=float(cap_m / grid.voxel_m))
    return DistanceField(d * jnp.float32(grid.voxel_m), padded(grid, pad))


@jax.jit
def lower_bound(field: DistanceField, points: jax.Array) -> jax.Array:
    """(...,) float32 lower bound of the distance from each point (..., 3) to the set, metres;
    +inf beyond the padded grid. (Per-coordinate arithmetic: XLA CPU is ~15x slower on (..., 3) arrays.)"""
    g = field.grid
    v, shape = g.voxel_m, g.shape
    us = [(points[..., k] - g.origin_m[k]) / v - 0.5 for k in range(3)]  # continuous centre indices
    bases = [jnp.floor(u) for u in us]
    flat = field.dist_m.reshape(-1)
    best = None
    for corner in np.ndindex(2, 2, 2):
        ids = [jnp.clip(b + k, 0, n - 1) for b, k, n in zip(bases, corner, shape)]
        lin = (ids[0] * (shape[1] * shape[2]) + ids[1] * shape[2] + ids[2]).astype(jnp.int32)
        sq = sum((u - i) ** 2 for u, i in zip(us, ids))
        d = flat.at[lin].get(mode="promise_in_bounds") - jnp.float32(v) * jnp.sqrt(sq)
        best = d if best is None else jnp.maximum(best, d)
    inside = (us[0] >= -0.5) & (us[0] <= shape[0] - 0.5)
    for k in (1, 2):
        inside = inside & (us[k] >= -0.5) & (us[k] <= shape[k] - 0.5)
    return jnp.where(inside, best, jnp.inf)


class FieldCache:
    """The last ``size`` fields built (:func:`build`), found again by content (a :class:`memo.ContentCache`).

    A field is a deterministic function of the mask's values, the grid, the pad and the cap, and is immutable,
    so a build with a mask equal (shape and every value) to a cached one's, on the same grid, pad and cap,
    returns the cached field itself. A planner rebuilds its obstacle fields for every belief, and successive
    beliefs often leave a mask unchanged (e.g. while the robot senses an object it holds outside the shelf).
    Masks are matched by :func:`memo.digest`. Least recently used first out.

    Args:
      size: how many fields to keep (0: none, every build is fresh). A field of the default workspace at half its
        voxel takes about 6 MB, plus its numpy copy if :meth:`derived` made one.
    """

    def __init__(self, size: int = 8):
        self._cache = memo.ContentCache(size)

    @property
    def hits(self) -> int:
        return self._cache.hits

    @property
    def misses(self) -> int:
        return self._cache.misses

    def build(self, mask, grid: VoxelGrid, pad: int, cap_m: float) -> DistanceField:
        """:func:`build` of ``mask`` (X, Y, Z) bool, or the cached field of an equal mask."""
        mask = np.asarray(mask, bool)
        key = (memo.digest(mask), grid, int(pad), float(cap_m))
        return self._cache.get(key, lambda: (build(mask, grid, pad, cap_m), {}))[0]

    def derived(self, field: DistanceField, name: str, compute):
        """``compute(field)``, kept with ``field`` under ``name`` while the field is cached (e.g. its numpy
        copy); computed afresh for a field this cache does not hold."""
        for f, extra in self._cache.values():
            if f is field:
                if name not in extra:
                    extra[name] = compute(field)
                return extra[name]
        return compute(field)

    def __len__(self) -> int:
        return len(self._cache)


def segment_distance(p, a, b):
    """Distance from points p to segments a-b, each a list of 3 broadcastable coordinate arrays (jnp)."""
    ab = [bk - ak for ak, bk in zip(a, b)]
    t = sum((pk - ak) * dk for pk, ak, dk in zip(p, a, ab)) / jnp.maximum(sum(dk * dk for dk in ab), 1e-12)
    t = jnp.clip(t, 0.0, 1.0)
    return jnp.sqrt(sum((pk - ak - t * dk) ** 2 for pk, ak, dk in zip(p, a, ab)))
