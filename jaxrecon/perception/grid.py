"""Axis-aligned voxel grids: static metadata, voxel centres generated inside jit."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class VoxelGrid:
    """A regular grid of cubic voxels, hashable (pass it as a static argument).

    Attributes:
      origin_m: (x, y, z) of the grid's low corner in its frame, metres.
      voxel_m: edge length of a voxel, metres.
      shape: (X, Y, Z) number of voxels per axis.
    """

    origin_m: tuple[float, float, float]
    voxel_m: float
    shape: tuple[int, int, int]

    def __post_init__(self):
        if not self.voxel_m > 0:
            raise ValueError(f"voxel_m: must be positive, got {self.voxel_m}")
        if len(self.shape) != 3 or min(self.shape) < 1:
            raise ValueError(f"shape: expected three positive sizes, got {self.shape}")

    @staticmethod
    def covering(low_m, high_m, voxel_m: float) -> "VoxelGrid":
        """The grid of ``voxel_m`` voxels whose low corner is ``low_m`` and that covers ``high_m``."""
        low = np.asarray(low_m, dtype=np.float64)
        high = np.asarray(high_m, dtype=np.float64)
        if low.shape != (3,) or high.shape != (3,) or np.any(high <= low):
            raise ValueError(f"low_m, high_m: need two (3,) corners with high > low, got {low}, {high}")
        shape = tuple(int(math.ceil((h - lo) / voxel_m - 1e-6)) for lo, h in zip(low, high))
        return VoxelGrid(tuple(float(v) for v in low), float(voxel_m), shape)

    @property
    def n_voxels(self) -> int:
        return self.shape[0] * self.shape[1] * self.shape[2]

    @property
    def voxel_volume_m3(self) -> float:
        return self.voxel_m**3

    @property
    def high_m(self) -> tuple[float, float, float]:
        return tuple(o + n * self.voxel_m for o, n in zip(self.origin_m, self.shape))

    def centres(self) -> jax.Array:
        """(X, Y, Z, 3) float32 voxel centres, metres. Cheap inside jit (built from iota)."""
        axes = [o + (jnp.arange(n, dtype=jnp.float32) + 0.5) * self.voxel_m for o, n in zip(self.origin_m, self.shape)]
        return jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1)

    def centres_np(self) -> np.ndarray:
        """(X, Y, Z, 3) float64 voxel centres (numpy, for references and tests)."""
        axes = [o + (np.arange(n) + 0.5) * self.voxel_m for o, n in zip(self.origin_m, self.shape)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)

    def index_of(self, points_m: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(..., 3) int32 voxel index of each point and (...,) bool whether it lies in the grid."""
        idx = jnp.floor((points_m - jnp.asarray(self.origin_m, dtype=points_m.dtype)) / self.voxel_m).astype(jnp.int32)
        inside = jnp.all((idx >= 0) & (idx < jnp.asarray(self.shape)), axis=-1)
        return idx, inside
