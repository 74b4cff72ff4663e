"""Workspace voxel occlusion from one depth + segmentation image, and net occlusion over time.

After the paper (sections 4 and 6): the occlusion of object ``i`` at time ``t`` is the set of
points behind its pixels, ``O_i = {x : phi(x) in phi(X_i), d(x) >= depth(phi(x))}``, and the net
occlusion up to ``t`` is the intersection of the per-frame occlusion over all observations.

Each voxel of a :class:`~jaxrecon.perception.grid.VoxelGrid` (world = shelf frame, metres) is
labelled by its centre, projected with the :class:`~jaxrecon.camera.Camera` (OpenCV frame, depth =
camera z in metres, 0 = no return). A voxel is *observed free* iff its centre

* projects inside the image and lies in front of the camera (``z > camera.near_m``),
* falls on a pixel with a return (``depth > 0``) that does not show the robot (robot pixels never
  update anything: the robot is filtered out, as in the paper), and
* lies in front of that pixel's surface by at least the margin: ``z < depth - free_margin_m``.

Everything else is *occupied-or-occluded* (unobserved, outside the view, behind a surface, on a
robot pixel or a pixel without a return). ``occluder`` names the object (seg label >= 0) whose
surface the voxel lies behind (or within the margin of), else -1.

The default margin is half a voxel diagonal, ``sqrt(3) / 2 * voxel_m``: the camera z of any point
of a cube differs from the camera z of its centre by at most that much, so every point of a voxel
called free is nearer than the depth seen at its centre's pixel (its other points may project onto
neighbouring pixels: labels are exact to about one voxel at silhouettes).

The kernel is written for one voxel (:func:`voxel_labels`, batched by broadcasting), applied one
x-slice of the grid at a time with voxel centres generated inside jit, and vmaps over images.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxrecon.camera import Camera, check_images, pixel_of
from jaxrecon.env import SEG_ROBOT, ShapeError
from jaxrecon.perception.grid import VoxelGrid

#: ``occluder`` value of voxels not behind any object's surface.
NO_OCCLUDER = -1
#: The default free margin as a fraction of the voxel edge: half the voxel diagonal.
FREE_MARGIN_VOXELS = 0.5 * math.sqrt(3.0)
#: Per-kernel XLA option measured against the default by experiments/bench_occlusion.py.
FUSION_EMITTERS_OFF: dict[str, bool] = {"xla_cpu_use_fusion_emitters": False}
#: XLA options :data:`occlusion_now` is compiled with: none. With ``FUSION_EMITTERS_OFF`` the kernel
#: plus net update measured ~1.6x slower on the project's 2-core CPU (0.77 vs 0.48 ms at 72k voxels,
#: 1.17 vs 0.75 ms at 133k; experiments/bench_occlusion.py), so the default fusion emitters stay on.
COMPILER_OPTIONS: dict[str, bool] = {}


def default_free_margin_m(grid: VoxelGrid) -> float:
    """The default ``free_margin_m`` of a grid: half its voxel diagonal, metres."""
    return FREE_MARGIN_VOXELS * grid.voxel_m


def _project(points_world: jax.Array, camera: Camera) -> tuple[jax.Array, jax.Array]:
    """:func:`jaxrecon.camera.project`, written out elementwise.

    XLA on CPU lowers the (N, 3) x (3, 3) matmul of ``project`` to a dot that costs ~10x the rest
    of this kernel; the elementwise form fuses with the voxel centres' generation.
    """
    T, K = camera.T_cam_world, camera.K
    x, y, z = points_world[..., 0], points_world[..., 1], points_world[..., 2]
    p = [T[r, 0] * x + T[r, 1] * y + T[r, 2] * z + T[r, 3] for r in range(3)]
    safe_z = jnp.where(jnp.abs(p[2]) > 1e-9, p[2], 1e-9)
    u = K[0, 0] * p[0] / safe_z + K[0, 2]
    v = K[1, 1] * p[1] / safe_z + K[1, 2]
    return jnp.stack([u, v], axis=-1), p[2]


def voxel_labels(
    centre: jax.Array, camera: Camera, depth_m: jax.Array, seg: jax.Array, free_margin_m: jax.Array | float
) -> tuple[jax.Array, jax.Array]:
    """Label one voxel (or any batch of them, by broadcasting) from one image.

    Args:
      centre: (..., 3) voxel centres in the world frame, metres.
      camera: the camera of the image.
      depth_m: (H, W) float32 camera z in metres, 0 where there is no return.
      seg: (H, W) int32 segmentation labels (object ids >= 0, or SEG_ROBOT, SEG_SHELF, SEG_BACKGROUND).
      free_margin_m: a voxel is free only if its centre lies this far in front of the surface, metres.

    Returns:
      occluded: (...,) bool, True unless the voxel is observed free.
      occluder: (...,) int32 label of the object whose surface the voxel lies behind, else -1.
    """
    uv, z = _project(centre, camera)
    row, col, inside = pixel_of(uv, camera)
    pixel = row * camera.width + col  # one flat gather is ~10% faster than depth_m[row, col] on XLA CPU
    d = depth_m.reshape(-1)[pixel]
    s = seg.reshape(-1)[pixel]
    seen = inside & (z > camera.near_m) & (d > 0) & (s != SEG_ROBOT)
    in_front = z < d - free_margin_m
    occluder = jnp.where(seen & ~in_front & (s >= 0), s, NO_OCCLUDER).astype(jnp.int32)
    return ~(seen & in_front), occluder


def _check_static_shapes(grid: VoxelGrid, camera: Camera, depth_m, seg) -> None:
    if not isinstance(grid, VoxelGrid):
        raise ShapeError(f"grid: expected a VoxelGrid, got {type(grid).__name__}")
    for name, image in (("depth_m", depth_m), ("seg", seg)):
        if tuple(jnp.shape(image)) != camera.image_shape:
            raise ShapeError(
                f"{name}: expected shape {camera.image_shape} (the camera's H, W), got {tuple(jnp.shape(image))}"
            )


def _occlusion_now(
    grid: VoxelGrid, camera: Camera, depth_m: jax.Array, seg: jax.Array, free_margin_m: jax.Array | float | None = None
) -> tuple[jax.Array, jax.Array]:
    """Occlusion of every voxel of a grid from one depth + segmentation image (jitted kernel).

    No value checks (use :func:`occlusion_from_images` for untrusted input); image shapes are
    checked against the camera when tracing.

    Args:
      grid: the workspace grid in the world (shelf) frame; static.
      camera: the camera of the image (OpenCV frame).
      depth_m: (H, W) float camera z in metres, 0 where there is no return.
      seg: (H, W) int segmentation labels (object ids >= 0, SEG_ROBOT, SEG_SHELF, SEG_BACKGROUND).
      free_margin_m: metres; default (None) half the voxel diagonal, :func:`default_free_margin_m`.

    Returns:
      occluded: (X, Y, Z) bool, True where the voxel is not observed free (occupied or occluded).
      occluder: (X, Y, Z) int32 object id whose surface the voxel lies behind, else -1.
    """
    _check_static_shapes(grid, camera, depth_m, seg)
    margin = jnp.asarray(default_free_margin_m(grid) if free_margin_m is None else free_margin_m, jnp.float32)
    depth = jnp.asarray(depth_m, jnp.float32)
    labels = jnp.asarray(seg, jnp.int32)
    ys, zs = (
        o + (jnp.arange(n, dtype=jnp.float32) + 0.5) * grid.voxel_m for o, n in zip(grid.origin_m[1:], grid.shape[1:])
    )

    def x_slice(i: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Labels of the (Y, Z) voxels of x-slice i (float32), centres generated here."""
        x = grid.origin_m[0] + (i + 0.5) * grid.voxel_m
        centres = jnp.stack(jnp.broadcast_arrays(x, ys[:, None], zs[None, :]), axis=-1)
        return voxel_labels(centres, camera, depth, labels, margin)

    # One x-slice per step: each step's arrays stay small enough that XLA CPU neither splits them
    # across threads (a costly handoff on 2-core VMs) nor spills them from cache. Measured 1.3x
    # (72k voxels) and 2.1x (133k) faster than labelling the whole grid in one broadcast.
    return jax.lax.map(x_slice, jnp.arange(grid.shape[0], dtype=jnp.float32))


def make_occlusion_now(compiler_options: dict | None = None):
    """:func:`occlusion_now` jitted with the given per-kernel XLA options (for measurements)."""
    return jax.jit(_occlusion_now, static_argnames=("grid",), compiler_options=compiler_options or None)


occlusion_now = make_occlusion_now(COMPILER_OPTIONS)


@jax.jit
def update_net_occlusion(net_occluded: jax.Array, occluded_now: jax.Array) -> jax.Array:
    """Net occlusion after one more frame: the intersection ``net_occluded & occluded_now``.

    Args:
      net_occluded, occluded_now: (X, Y, Z) bool masks of the same grid.

    Returns:
      (X, Y, Z) bool: voxels never observed free so far.
    """
    return jnp.logical_and(net_occluded, occluded_now)


def initial_net_occlusion(grid: VoxelGrid) -> jax.Array:
    """The net occlusion before any observation: (X, Y, Z) bool, all True."""
    return jnp.ones(grid.shape, dtype=jnp.bool_)


def occluded_volume_m3(mask: jax.Array, grid: VoxelGrid) -> jax.Array:
    """Volume of the True voxels of an (X, Y, Z) mask of ``grid``, cubic metres (float32 scalar)."""
    if tuple(jnp.shape(mask)) != grid.shape:
        raise ShapeError(f"mask: expected shape {grid.shape} (the grid's X, Y, Z), got {tuple(jnp.shape(mask))}")
    return jnp.count_nonzero(mask).astype(jnp.float32) * jnp.float32(grid.voxel_volume_m3)


def occlusion_from_images(
    grid: VoxelGrid, camera: Camera, depth_m, seg, free_margin_m: float | None = None
) -> tuple[jax.Array, jax.Array]:
    """Validate one depth + segmentation image outside jit, then run :func:`occlusion_now`.

    Args:
      grid: the workspace grid in the world (shelf) frame.
      camera: the camera of the image (e.g. ``Camera.from_info(obs.camera)``).
      depth_m: (H, W) floating camera z in metres, finite and >= 0 (0 = no return).
      seg: (H, W) integer segmentation labels.
      free_margin_m: finite metres >= 0; default half the voxel diagonal.

    Raises:
      ShapeError: naming the argument with the wrong shape, dtype or values.

    Returns:
      occluded: (X, Y, Z) bool, True where not observed free.
      occluder: (X, Y, Z) int32 object id whose surface the voxel lies behind, else -1.
    """
    if not isinstance(grid, VoxelGrid):
        raise ShapeError(f"grid: expected a VoxelGrid, got {type(grid).__name__}")
    if not isinstance(camera, Camera):
        raise ShapeError(f"camera: expected a jaxrecon.camera.Camera, got {type(camera).__name__}")
    depth, labels = check_images(depth_m, seg, camera)
    if free_margin_m is not None:
        margin = np.asarray(free_margin_m)
        if margin.shape != () or not np.isfinite(margin) or margin < 0:
            raise ShapeError(f"free_margin_m: expected a finite scalar >= 0 metres, got {free_margin_m!r}")
        free_margin_m = float(margin)
    return occlusion_now(grid, camera, depth, labels, free_margin_m)
