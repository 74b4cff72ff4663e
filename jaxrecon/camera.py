"""Camera projection: a pinhole camera as a pytree, and the projection kernel.

Conventions are those of :mod:`jaxrecon.env`: OpenCV camera frame (x right, y down, z forward),
``T_cam_world`` maps world points into the camera frame, pixel ``(u, v)`` = (column, row) with
integer values at pixel centres, depth = camera z in metres.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxrecon.env import CameraInfo, ShapeError


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera.

    Attributes:
      K: (3, 3) float32 intrinsic matrix.
      T_cam_world: (4, 4) float32 transform from the world frame to the camera frame.
      width, height: image size in pixels (static).
      near_m, far_m: valid depth range in metres (static).
    """

    K: jax.Array
    T_cam_world: jax.Array
    width: int = dataclasses.field(metadata=dict(static=True))
    height: int = dataclasses.field(metadata=dict(static=True))
    near_m: float = dataclasses.field(default=0.01, metadata=dict(static=True))
    far_m: float = dataclasses.field(default=10.0, metadata=dict(static=True))

    @staticmethod
    def from_info(info: CameraInfo) -> "Camera":
        """The camera of an observation (``Observation.camera`` or ``Environment.camera``)."""
        intr = info.intrinsics
        T = np.asarray(info.T_world_cam, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ShapeError(f"T_world_cam: expected a finite (4, 4) transform, got shape {T.shape}")
        return Camera(
            K=jnp.asarray(intr.K, dtype=jnp.float32),
            T_cam_world=jnp.asarray(np.linalg.inv(T), dtype=jnp.float32),
            width=int(intr.width),
            height=int(intr.height),
            near_m=float(intr.near_m),
            far_m=float(intr.far_m),
        )

    @property
    def image_shape(self) -> tuple[int, int]:
        """(H, W)."""
        return (self.height, self.width)


def backproject(depth_m: jax.Array, camera: Camera) -> jax.Array:
    """(H, W, 3) world points of every pixel (meaningless where depth is 0), metres."""
    H, W = depth_m.shape
    v, u = jnp.meshgrid(jnp.arange(H, dtype=jnp.float32), jnp.arange(W, dtype=jnp.float32), indexing="ij")
    return backproject_pixels(u, v, depth_m, camera)


def backproject_pixels(u: jax.Array, v: jax.Array, depth_m: jax.Array, camera: Camera) -> jax.Array:
    """(..., 3) world points of pixels at columns ``u`` and rows ``v`` (float, any equal shapes) with camera-z
    depths ``depth_m``, metres."""
    K = camera.K
    p_cam = jnp.stack([(u - K[0, 2]) / K[0, 0] * depth_m, (v - K[1, 2]) / K[1, 1] * depth_m, depth_m], axis=-1)
    R, t = camera.T_cam_world[:3, :3], camera.T_cam_world[:3, 3]
    return (p_cam - t) @ R  # R^T (p_cam - t) for every pixel


def project(points_world: jax.Array, camera: Camera) -> tuple[jax.Array, jax.Array]:
    """Project world points into the image.

    Args:
      points_world: (..., 3) points in the world frame, metres.
      camera: the camera.

    Returns:
      uv: (..., 2) pixel coordinates (column, row), integer values at pixel centres.
      z: (...,) camera-z depth in metres (<= 0 for points behind the camera).
    """
    R, t = camera.T_cam_world[:3, :3], camera.T_cam_world[:3, 3]
    p = points_world @ R.T + t
    z = p[..., 2]
    safe_z = jnp.where(jnp.abs(z) > 1e-9, z, 1e-9)
    u = camera.K[0, 0] * p[..., 0] / safe_z + camera.K[0, 2]
    v = camera.K[1, 1] * p[..., 1] / safe_z + camera.K[1, 2]
    return jnp.stack([u, v], axis=-1), z


def pixel_of(uv: jax.Array, camera: Camera) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The pixel containing each projected point.

    Args:
      uv: (..., 2) pixel coordinates from :func:`project`.

    Returns:
      row, col: (...,) int32 indices, clipped into the image.
      inside: (...,) bool, whether the point falls inside the image.
    """
    col = jnp.floor(uv[..., 0] + 0.5).astype(jnp.int32)
    row = jnp.floor(uv[..., 1] + 0.5).astype(jnp.int32)
    inside = (col >= 0) & (col < camera.width) & (row >= 0) & (row < camera.height)
    return jnp.clip(row, 0, camera.height - 1), jnp.clip(col, 0, camera.width - 1), inside


def check_images(depth_m, seg, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Validate a depth and a segmentation image against a camera, outside jit.

    Raises:
      ShapeError: naming the argument whose shape, dtype or values are wrong.

    Returns:
      depth_m as float32 and seg as int32 numpy arrays.
    """
    depth = np.asarray(depth_m)
    labels = np.asarray(seg)
    if depth.shape != camera.image_shape:
        raise ShapeError(f"depth_m: expected shape {camera.image_shape} (the camera's H, W), got {depth.shape}")
    if labels.shape != camera.image_shape:
        raise ShapeError(f"seg: expected shape {camera.image_shape} (the camera's H, W), got {labels.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise ShapeError(f"depth_m: expected a floating-point image, got dtype {depth.dtype}")
    if not np.issubdtype(labels.dtype, np.integer):
        raise ShapeError(f"seg: expected an integer label image, got dtype {labels.dtype}")
    if np.isnan(depth).any():
        raise ShapeError("depth_m: contains NaN (mark pixels without a return with 0)")
    if (depth < 0).any():
        raise ShapeError(f"depth_m: contains negative depth (min {float(depth.min()):.4g} m)")
    if np.isinf(depth).any():
        raise ShapeError("depth_m: contains inf (mark pixels without a return with 0)")
    return depth.astype(np.float32, copy=False), labels.astype(np.int32, copy=False)
