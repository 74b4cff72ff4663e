"""Per-object TSDF fusion: every object's grid updated from one observation in one call.

Each object the robot models gets a *slot*: a truncated-signed-distance grid and a weight grid
on a shared static :class:`~jaxrecon.perception.grid.VoxelGrid` (its voxel centres are given in
the slot's *grid frame*), a pose ``T_world_grid`` of that frame in the world, and the
segmentation label the slot models. Poses are free (rigid, not only translations): a grid rides
with its object, so a held object's slot simply gets its pose from the robot's forward
kinematics before each fusion (:func:`set_pose`); the kernel treats it like any other.

Fusion rule, per slot and voxel with world point ``p = T_world_grid @ centre`` projected into
pixel ``(row, col)`` at camera depth ``z`` (all metres, OpenCV camera frame):

* no update if the pixel lies outside the image, ``z < near_m``, the depth is 0 (no return: no
  information), the pixel shows the robot (``SEG_ROBOT``) or the slot is unused (label -1);
* ``sdf = depth[row, col] - z`` (positive: the voxel lies in front of the observed surface);
* pixel of the slot's own label: update if ``sdf >= -trunc_m`` with ``d = clip(sdf / trunc_m, -1, 1)``;
* pixel of anything else with a return (another object, the shelf): update with ``d = +1`` if
  ``sdf > 0`` (the ray passed through the voxel: empty space), else no information;
* update = weighted running average with weight 1 per observation, the weight capped at
  ``max_weight``: ``tsdf <- (tsdf * w + d) / (w + 1)``, ``w <- min(w + 1, max_weight)``.

So ``tsdf`` is normalised to [-1, 1] (positive = empty / in front of the surface) and
``weight == 0`` marks voxels never observed (their ``tsdf`` stays 1).

Defaults, chosen by measurement on the paper's camera (320 px, 90 deg fov; the shelf lies
0.8-1.1 m away, where a pixel covers 5-7 mm) over 16 random single boxes and cylinders:

* 6 mm voxels: about one pixel's footprint. 4 mm voxels (3.4x the voxels) cover the visible
  surface a little better (96.5 % vs 92.6 % of back-projected surface pixels within one voxel of
  an observed voxel with ``tsdf <= 0``); 4 cm objects still span 6-7 voxels.
* 40^3 voxels (24 cm): room for 11 x 11 x 15 cm boxes and YCB objects up to about 22 cm.
* ``trunc_m`` = 1 voxel: behind a silhouette the negative band reaches past the object's back
  edges by up to ``trunc_m``. Observed voxels with ``tsdf <= 0`` lying more than one voxel outside
  the true object, over the 16 scenes: 1 at 1 voxel (worst 1.2 voxels out), 4 at 1.25, 14 at
  1.5, 57 at 2 (worst 2.1). Such voxels would let the optimistic volume claim space the object
  does not fill.
* ``max_weight`` 64: the sim's depth is noise-free, so the cap only bounds how long an old
  observation outweighs a new one.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxrecon.camera import Camera, check_images, pixel_of
from jaxrecon.env import SEG_ROBOT, ShapeError
from jaxrecon.perception import footprint
from jaxrecon.perception.grid import VoxelGrid

#: Default voxel edge of an object grid, metres (about one pixel's footprint at the shelf).
DEFAULT_VOXEL_M = 0.006
#: Default edge length of an object grid, metres (11 x 11 x 15 cm boxes, YCB objects to ~22 cm).
DEFAULT_EXTENT_M = 0.24
#: Default truncation distance, in voxels.
DEFAULT_TRUNC_VOXELS = 1.0
#: Default cap of the fusion weight (observations).
DEFAULT_MAX_WEIGHT = 64.0
#: Label of an unused slot.
UNUSED = -1


def object_grid(voxel_m: float = DEFAULT_VOXEL_M, extent_m: float = DEFAULT_EXTENT_M) -> VoxelGrid:
    """A cubic object grid of ``voxel_m`` voxels covering ``extent_m``, centred on its frame's origin."""
    n = int(math.ceil(extent_m / voxel_m - 1e-6))
    half = n * voxel_m / 2
    return VoxelGrid((-half, -half, -half), float(voxel_m), (n, n, n))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ObjectModels:
    """TSDF models of up to B objects on a shared grid (a pytree; the metadata is static).

    Attributes:
      tsdf: (B, X, Y, Z) float32 truncated signed distance / ``trunc_m``, in [-1, 1];
        positive = in front of the surface (empty), 1 where never observed.
      weight: (B, X, Y, Z) float32 fusion weight; 0 = never observed.
      T_world_grid: (B, 4, 4) float32 pose of each slot's grid frame in the world.
      label: (B,) int32 segmentation id each slot models; -1 = unused (never updated).
      footprint_xy, footprint_h: (B, K, 2) and (B, K) float32, the observed footprint of each slot: its
        farthest back-projected surface point along each of K grid-plane directions, grid-frame metres, and
        its support value (-inf: none seen); see :mod:`jaxrecon.perception.footprint`.
      seen_top_z: (B,) float32 grid-frame z of the highest back-projected surface point seen of each slot
        (-inf: none seen): the object's top is at least that high (:func:`footprint.fuse_top`).
      grid: the shared object grid, voxel centres in the grid frame (static).
      trunc_m: truncation distance, metres (static).
      max_weight: cap of the weight (static).
    """

    tsdf: jax.Array
    weight: jax.Array
    T_world_grid: jax.Array
    label: jax.Array
    footprint_xy: jax.Array
    footprint_h: jax.Array
    seen_top_z: jax.Array
    grid: VoxelGrid = dataclasses.field(metadata=dict(static=True))
    trunc_m: float = dataclasses.field(metadata=dict(static=True))
    max_weight: float = dataclasses.field(default=DEFAULT_MAX_WEIGHT, metadata=dict(static=True))

    @property
    def n_slots(self) -> int:
        return self.label.shape[0]


def init_models(
    n_slots: int,
    grid: VoxelGrid | None = None,
    trunc_m: float | None = None,
    max_weight: float = DEFAULT_MAX_WEIGHT,
) -> ObjectModels:
    """``n_slots`` unused slots (tsdf 1, weight 0, identity poses, label -1).

    Args:
      n_slots: B, the padded number of object slots.
      grid: the shared object grid (default :func:`object_grid`: 6 mm voxels, 40^3, centred).
      trunc_m: truncation distance in metres (default ``DEFAULT_TRUNC_VOXELS`` voxels).
      max_weight: cap of the running-average weight.
    """
    grid = grid or object_grid()
    trunc_m = float(DEFAULT_TRUNC_VOXELS * grid.voxel_m if trunc_m is None else trunc_m)
    if n_slots < 1 or not trunc_m > 0 or not max_weight >= 1:
        raise ValueError(f"need n_slots >= 1, trunc_m > 0, max_weight >= 1; got {n_slots}, {trunc_m}, {max_weight}")
    shape = (int(n_slots), *grid.shape)
    footprint_xy, footprint_h = footprint.empty(int(n_slots))
    return ObjectModels(
        tsdf=jnp.ones(shape, jnp.float32),
        weight=jnp.zeros(shape, jnp.float32),
        T_world_grid=jnp.tile(jnp.eye(4, dtype=jnp.float32), (int(n_slots), 1, 1)),
        label=jnp.full((int(n_slots),), UNUSED, jnp.int32),
        footprint_xy=footprint_xy,
        footprint_h=footprint_h,
        seen_top_z=jnp.full((int(n_slots),), -jnp.inf, jnp.float32),
        grid=grid,
        trunc_m=trunc_m,
        max_weight=float(max_weight),
    )


def _check_pose(T_world_grid) -> None:
    if jnp.shape(T_world_grid) != (4, 4):
        raise ShapeError(f"T_world_grid: expected a (4, 4) transform, got shape {jnp.shape(T_world_grid)}")


def activate(models: ObjectModels, slot, label, T_world_grid) -> ObjectModels:
    """Start modelling segmentation id ``label`` in ``slot`` (contents reset to unobserved).

    Args:
      slot: slot index (int or traced int32).
      label: segmentation id (>= 0), or -1 to free the slot.
      T_world_grid: (4, 4) pose of the slot's grid frame in the world.
    """
    _check_pose(T_world_grid)
    return _activate(models, jnp.asarray(slot, jnp.int32), jnp.asarray(label, jnp.int32), T_world_grid)


@jax.jit
def _activate(models: ObjectModels, slot: jax.Array, label: jax.Array, T_world_grid: jax.Array) -> ObjectModels:
    return dataclasses.replace(
        models,
        tsdf=models.tsdf.at[slot].set(1.0),
        weight=models.weight.at[slot].set(0.0),
        T_world_grid=models.T_world_grid.at[slot].set(jnp.asarray(T_world_grid, jnp.float32)),
        label=models.label.at[slot].set(label),
        footprint_h=models.footprint_h.at[slot].set(-jnp.inf),
        seen_top_z=models.seen_top_z.at[slot].set(-jnp.inf),
    )


def set_pose(models: ObjectModels, slot, T_world_grid) -> ObjectModels:
    """Move ``slot``'s grid rigidly to ``T_world_grid`` (4, 4), keeping its contents (a held object)."""
    _check_pose(T_world_grid)
    T = jnp.asarray(T_world_grid, jnp.float32)
    return dataclasses.replace(models, T_world_grid=models.T_world_grid.at[slot].set(T))


def _shift_axis(a: jax.Array, shift: jax.Array, axis: int, fill: float) -> jax.Array:
    """``out[..., i, ...] = a[..., i + shift, ...]`` along ``axis``, ``fill`` where out of range."""
    n = a.shape[axis]
    idx = jnp.arange(n, dtype=jnp.int32) + shift
    ok = ((idx >= 0) & (idx < n)).reshape([n if k == axis else 1 for k in range(a.ndim)])
    return jnp.where(ok, jnp.take(a, jnp.clip(idx, 0, n - 1), axis=axis), fill)


def shift_slot(tsdf: jax.Array, weight: jax.Array, shift: jax.Array) -> tuple[jax.Array, jax.Array]:
    """One slot's (X, Y, Z) grids moved by ``shift`` (3,) whole voxels: voxel i takes what voxel i + shift
    held; voxels shifted in from outside are unobserved (tsdf 1, weight 0)."""
    for axis in range(3):
        tsdf = _shift_axis(tsdf, shift[axis], axis, 1.0)
        weight = _shift_axis(weight, shift[axis], axis, 0.0)
    return tsdf, weight


def recentre(models: ObjectModels, slot, shift_voxels) -> ObjectModels:
    """Shift ``slot``'s grid by whole voxels, keeping world-space content where it is.

    The grid frame moves by ``shift_voxels * voxel_m`` along its own axes; voxel ``i`` of the new
    grid holds what voxel ``i + shift`` held; voxels newly exposed are unobserved (tsdf 1, weight 0).

    Args:
      slot: slot index (int or traced int32).
      shift_voxels: (3,) int shift along the grid's x, y, z axes, in voxels.
    """
    if jnp.shape(shift_voxels) != (3,):
        raise ShapeError(f"shift_voxels: expected shape (3,), got {jnp.shape(shift_voxels)}")
    return _recentre(models, jnp.asarray(slot, jnp.int32), jnp.asarray(shift_voxels, jnp.int32))


@jax.jit
def _recentre(models: ObjectModels, slot: jax.Array, shift: jax.Array) -> ObjectModels:
    tsdf, weight = shift_slot(models.tsdf[slot], models.weight[slot], shift)
    T = models.T_world_grid[slot]
    offset = shift.astype(jnp.float32) * models.grid.voxel_m
    T = T.at[:3, 3].add(T[:3, :3] @ offset)
    fxy, fh = footprint.shift(models.footprint_xy[slot], models.footprint_h[slot], offset[:2])
    return dataclasses.replace(
        models,
        footprint_xy=models.footprint_xy.at[slot].set(fxy),
        footprint_h=models.footprint_h.at[slot].set(fh),
        seen_top_z=models.seen_top_z.at[slot].add(-offset[2]),
        tsdf=models.tsdf.at[slot].set(tsdf),
        weight=models.weight.at[slot].set(weight),
        T_world_grid=models.T_world_grid.at[slot].set(T),
    )


def _project_grid(grid: VoxelGrid, camera: Camera, T_world_grid: jax.Array):
    """``project(T_world_grid @ centres, camera)`` for every voxel centre of a grid.

    With ``T_world_grid = [R_wg | t_wg]`` and ``T_cam_world = [R_cw | t_cw]``, the camera-frame
    centre of voxel (i, j, k) is ``q + t_cw`` with
    ``q = x_i R[:, 0] + y_j R[:, 1] + (z_k R[:, 2] + R_cw t_wg)`` and ``R = R_cw R_wg``, summed from
    three per-axis tables: on CPU about 4x faster than transforming the dense (X, Y, Z, 3) centres
    by a matrix product (which XLA does not fuse). Keeping ``q`` (tenths of a metre) apart from
    ``t_cw`` also lets :func:`fuse_object` form ``sdf = (depth - t_cw_z) - q_z`` without rounding
    the camera z (about 1 m) first: float32 ``sdf`` to about 2e-8 m instead of 1e-7 m.

    Returns:
      uv: (X, Y, Z, 2) pixel coordinates; z: (X, Y, Z) camera z, metres;
      q_z: (X, Y, Z) and t_z: () with ``z = t_z + q_z``.
    """
    T_wg = T_world_grid.astype(jnp.float32)
    R_cw, t_cw = camera.T_cam_world[:3, :3], camera.T_cam_world[:3, 3]
    R, t_lo = R_cw @ T_wg[:3, :3], R_cw @ T_wg[:3, 3]
    ax, ay, az = (
        o + (jnp.arange(n, dtype=jnp.float32) + 0.5) * grid.voxel_m for o, n in zip(grid.origin_m, grid.shape)
    )
    q = (ax[:, None] * R[:, 0])[:, None, None] + (ay[:, None] * R[:, 1])[None, :, None] + (az[:, None] * R[:, 2] + t_lo)
    p = q + t_cw
    z = p[..., 2]
    safe_z = jnp.where(jnp.abs(z) > 1e-9, z, 1e-9)
    u = camera.K[0, 0] * p[..., 0] / safe_z + camera.K[0, 2]
    v = camera.K[1, 1] * p[..., 1] / safe_z + camera.K[1, 2]
    return jnp.stack([u, v], axis=-1), z, q[..., 2], t_cw[2]


def fuse_object(
    tsdf: jax.Array,
    weight: jax.Array,
    T_world_grid: jax.Array,
    label: jax.Array,
    camera: Camera,
    depth_m: jax.Array,
    seg: jax.Array,
    grid: VoxelGrid,
    trunc_m: float,
    max_weight: float,
) -> tuple[jax.Array, jax.Array]:
    """Fuse one observation into one object's grid (the rule in the module docstring).

    Args:
      tsdf, weight: (X, Y, Z) float32 grids of the object.
      T_world_grid: (4, 4) pose of the grid frame in the world.
      label: () int32 the object's segmentation id (-1: no update).
      camera: the observation's camera.
      depth_m: (H, W) float32 camera-z depth, metres, 0 = no return.
      seg: (H, W) int32 segmentation labels.
      grid, trunc_m, max_weight: static metadata of the models.

    Returns:
      The updated (tsdf, weight), (X, Y, Z) float32 each.
    """
    uv, z, q_z, t_z = _project_grid(grid, camera, T_world_grid)
    row, col, inside = pixel_of(uv, camera)
    # One gather of (depth bits, label) pairs instead of two gathers (about 10% faster); row and col
    # are clipped into the image, so the indices are in bounds.
    depth_bits = lax.bitcast_convert_type(depth_m.astype(jnp.float32), jnp.int32)
    table = jnp.stack([depth_bits.reshape(-1), seg.astype(jnp.int32).reshape(-1)], axis=-1)
    pair = table.at[row * camera.width + col].get(mode="promise_in_bounds")
    d, s = lax.bitcast_convert_type(pair[..., 0], jnp.float32), pair[..., 1]
    seen = inside & (z >= camera.near_m) & (d > 0) & (s != SEG_ROBOT) & (label >= 0)
    sdf = (d - t_z) - q_z  # = d - z without rounding z (about 1 m) first
    own = s == label
    update = seen & jnp.where(own, sdf >= -trunc_m, sdf > 0)
    obs = jnp.where(own, jnp.clip(sdf * (1.0 / trunc_m), -1.0, 1.0), 1.0)
    w1 = weight + 1.0
    new_tsdf = jnp.where(update, (tsdf * weight + obs) / w1, tsdf)
    new_weight = jnp.where(update, jnp.minimum(w1, max_weight), weight)
    return new_tsdf, new_weight


def fuse_models(models: ObjectModels, camera: Camera, depth_m: jax.Array, seg: jax.Array) -> ObjectModels:
    """Fuse one observation into every slot (pure, traceable; no input checks). See :func:`fuse`."""

    def one(tsdf, weight, T, label):
        return fuse_object(tsdf, weight, T, label, camera, depth_m, seg, models.grid, models.trunc_m, models.max_weight)

    tsdf, weight = jax.vmap(one)(models.tsdf, models.weight, models.T_world_grid, models.label)
    return dataclasses.replace(models, tsdf=tsdf, weight=weight)


# Compiled with XLA's defaults: measured on this kernel (11 slots of 40^3 voxels, 320 x 320 images,
# 2-core CPU; experiments/bench_tsdf.py reports both), the default CPU fusion emitters run it about
# 2.7x faster (1.75 ms) than compiler_options={"xla_cpu_use_fusion_emitters": False} (4.8 ms).
@jax.jit
def fuse_jit(models: ObjectModels, camera: Camera, depth_m: jax.Array, seg: jax.Array) -> ObjectModels:
    """Jitted :func:`fuse_models`, for callers whose inputs are already valid (no checks)."""
    return fuse_models(models, camera, depth_m, seg)


def check_models(models: ObjectModels) -> None:
    """Validate the shapes of a models pytree outside jit; :class:`ShapeError` names the field."""
    B = int(np.shape(models.label)[0]) if np.ndim(models.label) == 1 else None
    if B is None:
        raise ShapeError(f"models.label: expected shape (B,), got {np.shape(models.label)}")
    want = (B, *models.grid.shape)
    for name in ("tsdf", "weight"):
        if np.shape(getattr(models, name)) != want:
            raise ShapeError(
                f"models.{name}: expected shape {want} (B and the grid), got {np.shape(getattr(models, name))}"
            )
    if not jnp.issubdtype(jnp.result_type(models.label), jnp.integer):
        raise ShapeError(f"models.label: expected integer labels, got dtype {jnp.result_type(models.label)}")
    if np.shape(models.T_world_grid) != (B, 4, 4):
        raise ShapeError(f"models.T_world_grid: expected shape {(B, 4, 4)}, got {np.shape(models.T_world_grid)}")
    if not np.all(np.isfinite(np.asarray(models.T_world_grid))):
        raise ShapeError("models.T_world_grid: contains non-finite values")
    K = np.shape(models.footprint_h)[-1] if np.ndim(models.footprint_h) == 2 else None
    if np.shape(models.footprint_h) != (B, K) or np.shape(models.footprint_xy) != (B, K, 2):
        raise ShapeError(
            f"models.footprint_xy, footprint_h: expected shapes (B, K, 2) and (B, K) with B = {B}, got "
            f"{np.shape(models.footprint_xy)} and {np.shape(models.footprint_h)}"
        )
    if np.shape(models.seen_top_z) != (B,):
        raise ShapeError(f"models.seen_top_z: expected shape {(B,)}, got {np.shape(models.seen_top_z)}")


def fuse(models: ObjectModels, camera: Camera, depth_m, seg) -> ObjectModels:
    """Fuse one observation into every active slot at once, validating the inputs first.

    Args:
      models: the object models (B slots); unused slots (label -1) are returned unchanged.
      camera: the observation's camera (``Camera.from_info(obs.camera)``).
      depth_m: (H, W) camera-z depth in metres, 0 = no return.
      seg: (H, W) integer labels (object ids >= 0, SEG_ROBOT, SEG_SHELF, SEG_BACKGROUND).

    Raises:
      ShapeError: naming the argument whose shape, dtype or values are wrong.

    Returns:
      The updated models.
    """
    check_models(models)
    depth, labels = check_images(depth_m, seg, camera)
    return fuse_jit(models, camera, jnp.asarray(depth), jnp.asarray(labels))
