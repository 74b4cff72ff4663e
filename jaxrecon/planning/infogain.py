"""Information gain of sensing poses for a held object (paper section 5, Fig. 3).

The robot holds an object whose TSDF model (:mod:`jaxrecon.perception.tsdf`) is partly unobserved and
turns it in front of the camera at a few waypoints. A candidate waypoint is a pose ``T_world_grid`` of
the object's grid frame; its *info gain* is the number of the object's **unseen** voxels
(conservative and ``weight == 0``: never observed, still possibly occupied) the camera would see with
the object at that pose.

Visibility is decided by a point z-buffer over the object's conservative voxels (``weight == 0`` or
``tsdf <= 0``): every conservative voxel centre is projected into the image (OpenCV camera frame,
camera-z depth in metres), each pixel keeps the minimum depth, and an unseen voxel counts if it lies
inside the image, at least ``near_m`` in front of the camera, and its depth is ``<= zbuf + tol_m`` at
its pixel (``tol_m`` about one voxel: the voxel is the first conservative voxel along its ray).
Observed-empty voxels (``weight > 0``, ``tsdf > 0``) do not occlude; other objects and the robot are
ignored (a shared pixel mask ``blocked`` can drop pixels the robot covers).

``downsample`` (f) bins the z-buffer into f x f pixel blocks. Voxel centres are points: where a voxel
(6 mm) spans more than a pixel, the nearest layer's centres leave holes in a full-resolution z-buffer
and voxels behind it leak through (over-counting). Blocks at least as wide as a voxel's footprint
close the holes; larger blocks hide voxels at grazing angles behind a nearer voxel of the same block
(under-counting) and coarsen the silhouette. With the paper's camera (320 px, 90 deg) a pixel covers
about 3.4 mm at the sensing distance (0.55 m), so f = 2 (6.9 mm blocks) is the default.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import lax

from jaxrecon.camera import Camera
from jaxrecon.perception.grid import VoxelGrid

#: Default z-buffer binning (pixels per block edge), see the module docstring.
DEFAULT_DOWNSAMPLE = 2
#: Default depth tolerance of the z-buffer test, in voxels.
DEFAULT_TOL_VOXELS = 1.0


def axis_centres(grid: VoxelGrid) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(X,), (Y,), (Z,) float32 voxel-centre coordinates along each axis of the grid frame, metres."""
    return tuple(o + (jnp.arange(n, dtype=jnp.float32) + 0.5) * grid.voxel_m for o, n in zip(grid.origin_m, grid.shape))


def _mul3(A: jax.Array, B: jax.Array) -> jax.Array:
    """(3, 3) @ (3, k) as explicit sums of products (a fixed float32 evaluation order, unlike a dot)."""
    return (A[:, 0:1] * B[0:1, :] + A[:, 1:2] * B[1:2, :]) + A[:, 2:3] * B[2:3, :]


def cam_from_grid(camera: Camera, T_world_grid: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Rotation (3, 3) and translation (3,) of the grid frame in the camera frame (float32)."""
    T = T_world_grid.astype(jnp.float32)
    R_cw, t_cw = camera.T_cam_world[:3, :3], camera.T_cam_world[:3, 3]
    R = _mul3(R_cw, T[:3, :3])
    t = _mul3(R_cw, T[:3, 3:4])[:, 0] + t_cw
    return R, t


def _score(
    c: jax.Array, cons: jax.Array, unseen: jax.Array, camera: Camera, T_world_grid: jax.Array, blocked, f: int, tol_m
) -> jax.Array:
    """Info gain of one pose from (3, N) grid-frame points ``c`` with (N,) bool masks; () int32."""
    R, t = cam_from_grid(camera, T_world_grid)
    x, y, z = (((c[0] * R[i, 0] + c[1] * R[i, 1]) + c[2] * R[i, 2]) + t[i] for i in range(3))
    safe_z = jnp.where(jnp.abs(z) > 1e-9, z, 1e-9)
    u = camera.K[0, 0] * x / safe_z + camera.K[0, 2]
    v = camera.K[1, 1] * y / safe_z + camera.K[1, 2]
    col = jnp.floor(u + 0.5).astype(jnp.int32)
    row = jnp.floor(v + 0.5).astype(jnp.int32)
    ok = cons & (col >= 0) & (col < camera.width) & (row >= 0) & (row < camera.height) & (z >= camera.near_m)
    hd, wd = -(-camera.height // f), -(-camera.width // f)
    rc, cc = jnp.clip(row, 0, camera.height - 1), jnp.clip(col, 0, camera.width - 1)
    pix = jnp.where(ok, lax.div(rc, f) * wd + lax.div(cc, f), hd * wd)  # invalid points go to a spare slot
    # Scatter-min of the depth's bits: valid depths are positive, where int32 order is float order
    # (measured faster than a float scatter-min on CPU).
    zbits = (
        jnp.full((hd * wd + 1,), jnp.iinfo(jnp.int32).max, jnp.int32)
        .at[pix]
        .min(lax.bitcast_convert_type(z, jnp.int32))
    )
    seen = ok & unseen & (z <= lax.bitcast_convert_type(zbits, jnp.float32)[pix] + tol_m)
    if blocked is not None:
        seen = seen & ~blocked.reshape(-1)[rc * camera.width + cc]
    return jnp.count_nonzero(seen).astype(jnp.int32)


def _masks(tsdf: jax.Array, weight: jax.Array) -> tuple[jax.Array, jax.Array]:
    cons = (weight == 0) | (tsdf <= 0)
    return cons, weight == 0


def _check(tsdf, weight, grid: VoxelGrid, downsample: int) -> None:
    if tuple(jnp.shape(tsdf)) != grid.shape or tuple(jnp.shape(weight)) != grid.shape:
        raise ValueError(
            f"tsdf, weight: expected the grid's shape {grid.shape}, got {jnp.shape(tsdf)}, {jnp.shape(weight)}"
        )
    if int(downsample) < 1:
        raise ValueError(f"downsample: must be >= 1, got {downsample}")


def info_gain(
    tsdf: jax.Array,
    weight: jax.Array,
    grid: VoxelGrid,
    camera: Camera,
    T_world_grid: jax.Array,
    downsample: int = DEFAULT_DOWNSAMPLE,
    tol_voxels: float = DEFAULT_TOL_VOXELS,
    blocked: jax.Array | None = None,
) -> jax.Array:
    """Number of unseen voxels of one object the camera would see with its grid at ``T_world_grid``.

    Args:
      tsdf, weight: (X, Y, Z) float32 model of one slot (``ObjectModels.tsdf[slot]``, ``.weight[slot]``).
      grid: the object grid (static).
      camera: the camera.
      T_world_grid: (4, 4) candidate pose of the grid frame in the world.
      downsample: z-buffer block edge in pixels (static; see the module docstring).
      tol_voxels: depth tolerance of the visibility test, in voxels (static).
      blocked: optional (H, W) bool, pixels whose voxels do not count (e.g. the robot's mask).

    Returns:
      () int32 count of visible unseen voxels (times ``grid.voxel_volume_m3`` for cubic metres).
    """
    _check(tsdf, weight, grid, downsample)
    return _info_gain(
        tsdf, weight, camera, jnp.asarray(T_world_grid), blocked, grid, int(downsample), float(tol_voxels)
    )


@jax.jit(static_argnames=("grid", "f", "tol_voxels"))
def _info_gain(tsdf, weight, camera, T_world_grid, blocked, grid: VoxelGrid, f: int, tol_voxels: float) -> jax.Array:
    ax, ay, az = axis_centres(grid)
    c = jnp.stack(jnp.meshgrid(ax, ay, az, indexing="ij")).reshape(3, -1)
    cons, unseen = _masks(tsdf, weight)
    tol_m = jnp.float32(tol_voxels * grid.voxel_m)
    return _score(c, cons.reshape(-1), unseen.reshape(-1), camera, T_world_grid, blocked, f, tol_m)


@jax.jit
def _conservative_count(tsdf: jax.Array, weight: jax.Array) -> jax.Array:
    return jnp.count_nonzero(_masks(tsdf, weight)[0])


def capacity_for(tsdf, weight, bucket: int = 1024) -> int:
    """Static capacity for :func:`info_gain_batch`: the conservative-voxel count rounded up to ``bucket`` times a
    power of two, at most the grid's voxel count (host-side). Each capacity compiles the batch kernel once, so
    geometric buckets bound the compilations of a process (7 for the default 40^3 grid) at the price of at most
    twice the slots (the kernel's cost is about linear in them); the result does not depend on the capacity."""
    n = int(_conservative_count(jnp.asarray(tsdf), jnp.asarray(weight)))
    cap = int(bucket)
    while cap < n:
        cap *= 2
    return max(min(cap, int(math.prod(jnp.shape(tsdf)))), n)


def info_gain_batch(
    tsdf: jax.Array,
    weight: jax.Array,
    grid: VoxelGrid,
    camera: Camera,
    poses: jax.Array,
    downsample: int = DEFAULT_DOWNSAMPLE,
    tol_voxels: float = DEFAULT_TOL_VOXELS,
    blocked: jax.Array | None = None,
    capacity: int | None = None,
    batch_size: int | None = None,
    compiler_options: dict | None = None,
) -> jax.Array:
    """:func:`info_gain` of M candidate poses, (M, 4, 4) -> (M,) int32.

    Only the conservative voxels take part, so they are compacted once into ``capacity`` slots (static;
    default :func:`capacity_for`, which reads the data on the host: pass it explicitly when tracing).
    A capacity below the conservative count drops voxels and is refused when it can be checked. Poses
    are scored one after another by ``jax.lax.map`` (``batch_size`` poses vmapped per step; measured
    fastest with None: see ``experiments/bench_infogain.py``). ``compiler_options`` go to XLA for this
    kernel only (e.g. ``{"xla_cpu_use_fusion_emitters": False}``).
    """
    _check(tsdf, weight, grid, downsample)
    if jnp.ndim(poses) != 3 or jnp.shape(poses)[1:] != (4, 4):
        raise ValueError(f"poses: expected shape (M, 4, 4), got {jnp.shape(poses)}")
    if capacity is None:
        capacity = capacity_for(tsdf, weight)
    elif not isinstance(tsdf, jax.core.Tracer) and capacity < int(_conservative_count(tsdf, weight)):
        raise ValueError(f"capacity: {capacity} is below the conservative-voxel count")
    opts = tuple(sorted((compiler_options or {}).items()))
    fn = _batch_fn(grid, int(downsample), float(tol_voxels), int(capacity), batch_size, opts)
    return fn(tsdf, weight, camera, jnp.asarray(poses, jnp.float32), blocked)


_CACHE: dict = {}


def _batch_fn(grid: VoxelGrid, f: int, tol_voxels: float, capacity: int, batch_size: int | None, opts: tuple):
    """The jitted batch kernel for one static configuration (cached: one compilation each)."""
    key = (grid, f, tol_voxels, capacity, batch_size, opts)
    if key in _CACHE:
        return _CACHE[key]

    def run(tsdf, weight, camera, poses, blocked):
        ax, ay, az = axis_centres(grid)
        c = jnp.stack(jnp.meshgrid(ax, ay, az, indexing="ij")).reshape(3, -1)
        cons, unseen = _masks(tsdf, weight)
        (idx,) = jnp.nonzero(cons.reshape(-1), size=capacity, fill_value=grid.n_voxels)
        c = c.at[:, idx].get(mode="fill", fill_value=0.0)
        valid = idx < grid.n_voxels
        seen = unseen.reshape(-1).at[idx].get(mode="fill", fill_value=False) & valid
        tol_m = jnp.float32(tol_voxels * grid.voxel_m)
        return jax.lax.map(lambda T: _score(c, valid, seen, camera, T, blocked, f, tol_m), poses, batch_size=batch_size)

    jitted = jax.jit(run)
    if opts:
        jitted = jax.jit(run, compiler_options=dict(opts))
    _CACHE[key] = jitted
    return jitted


def _rot(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """(3, 3) rotation by ``angle`` (rad) about the unit ``axis`` (3,) (Rodrigues)."""
    x, y, z = axis
    Kx = jnp.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return jnp.eye(3) + jnp.sin(angle) * Kx + (1.0 - jnp.cos(angle)) * (Kx @ Kx)


def sample_sensing_poses(
    key: jax.Array,
    n: int,
    T_world_grid_now: jax.Array,
    centre_m,
    max_tilt_rad: float = math.pi / 4,
    jitter_m: float = 0.02,
) -> jax.Array:
    """``n`` candidate grid poses for sensing a held object, (n, 4, 4) float32, world frame.

    Each candidate turns the current orientation about the world z axis by a yaw uniform in
    [0, 2 pi), then tilts it about a random horizontal axis by an angle uniform in
    [-max_tilt_rad, max_tilt_rad] (so an upright object stays within ``max_tilt_rad`` of upright), and
    puts the grid's centre (its frame's origin, for :func:`~jaxrecon.perception.tsdf.object_grid`) at
    ``centre_m`` (3,) plus a uniform offset in [-jitter_m, jitter_m]^3 (metres). ``centre_m`` should
    lie in front of the camera, e.g. (-0.25, 0, 0.16) in the shelf frame for the paper's camera.
    The held object's pose is then ``T_world_grid @ inv(T_object_grid)``.

    The sampling runs as one jitted kernel (``n`` static: one compilation per candidate count).
    """
    return _sample_sensing_poses(
        key,
        jnp.asarray(T_world_grid_now, jnp.float32),
        jnp.asarray(centre_m, jnp.float32),
        jnp.float32(max_tilt_rad),
        jnp.float32(jitter_m),
        n=int(n),
    )


@jax.jit(static_argnames=("n",))
def _sample_sensing_poses(key, T_world_grid_now, centre_m, max_tilt_rad, jitter_m, n: int) -> jax.Array:
    k_yaw, k_dir, k_tilt, k_pos = jax.random.split(key, 4)
    yaw = jax.random.uniform(k_yaw, (n,), minval=0.0, maxval=2 * math.pi)
    phi = jax.random.uniform(k_dir, (n,), minval=0.0, maxval=2 * math.pi)
    tilt = jax.random.uniform(k_tilt, (n,), minval=-max_tilt_rad, maxval=max_tilt_rad)
    offset = jax.random.uniform(k_pos, (n, 3), minval=-jitter_m, maxval=jitter_m)
    z_axis = jnp.array([0.0, 0.0, 1.0])
    horiz = jnp.stack([jnp.cos(phi), jnp.sin(phi), jnp.zeros_like(phi)], axis=-1)
    R_now = T_world_grid_now[:3, :3]
    R = jax.vmap(lambda a, t, y: _rot(a, t) @ _rot(z_axis, y) @ R_now)(horiz, tilt, yaw)
    T = jnp.tile(jnp.eye(4, dtype=jnp.float32), (n, 1, 1))
    T = T.at[:, :3, :3].set(R).at[:, :3, 3].set(centre_m + offset)
    return T
