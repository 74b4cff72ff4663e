"""One perception step: fuse an observation into the belief (one jitted call).

Per frame: the held object's grid takes its pose from the robot; the workspace's occlusion is
labelled and intersected into the net occlusion; image cues give the occlusion order, the
uncertainty flags and the statuses (with a pixel history, :mod:`history`, also over the frames so
far); newly seen objects get a model slot, and the grids of objects still at their first pose grow
(recentre) to keep their visible points inside; then every object model fuses the frame, and its
observed footprint (:mod:`footprint`) the frame's pixels.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxrecon.camera import Camera, backproject, check_images
from jaxrecon.env import Observation, ShapeError
from jaxrecon.perception import convexity, footprint, history, occlusion, order, tsdf
from jaxrecon.perception.belief import Belief, PerceptionConfig

#: Visible bounds are taken from every BOUNDS_STRIDE-th pixel along each image axis (a 4x cheaper
#: scatter); the bounds may then fall short by up to (stride - 1) pixels, about 7 mm at the shelf,
#: which the grid margins (PerceptionConfig.front_margin_m, side_margin_m) cover.
BOUNDS_STRIDE = 2


def visible_bounds(
    depth_m: jax.Array, seg: jax.Array, camera: Camera, n_max: int, stride: int = BOUNDS_STRIDE
) -> tuple[jax.Array, jax.Array]:
    """Axis-aligned world bounds (n_max, 3) low and high of each object's visible points, sampled
    at every ``stride``-th pixel. Objects with no sampled pixel get low = +inf, high = -inf."""
    pts = backproject(depth_m, camera)[::stride, ::stride].reshape(-1, 3)  # XLA slices before computing
    depth = depth_m[::stride, ::stride].reshape(-1)
    labels = seg[::stride, ::stride].reshape(-1)
    slot = jnp.where((labels >= 0) & (labels < n_max) & (depth > 0), labels, n_max)
    lo = jax.ops.segment_min(pts, slot, num_segments=n_max + 1)[:n_max]
    hi = jax.ops.segment_max(pts, slot, num_segments=n_max + 1)[:n_max]
    return lo, hi


def _grid_centre_for(lo: jax.Array, hi: jax.Array, config: PerceptionConfig) -> jax.Array:
    """(n, 3) centre of a new object's grid: front face ``front_margin_m`` ahead of the nearest visible
    point, centred on the visible points across, bottom face just below the floor."""
    half = jnp.asarray(config.object_grid.high_m, jnp.float32)  # the grid is centred on its frame
    x = lo[:, 0] - config.front_margin_m + half[0]
    y = 0.5 * (lo[:, 1] + hi[:, 1])
    z = jnp.full_like(x, config.floor_z_m - config.side_margin_m + half[2])
    return jnp.stack([x, y, z], axis=-1)


def _grow_shift(lo: jax.Array, hi: jax.Array, centre: jax.Array, config: PerceptionConfig) -> jax.Array:
    """(n, 3) int32 whole-voxel shift that brings each grid around its object's visible points.

    A grid moves when its object's visible points come within half a margin of a face (the front
    margin ahead along x, the side margin elsewhere) and then moves far enough to restore the
    whole margin; zero where the points fit, or where they could not fit at all.
    """
    v = config.object_grid.voxel_m
    half = jnp.asarray(config.object_grid.high_m, jnp.float32)
    m_lo = jnp.asarray([config.front_margin_m, config.side_margin_m, config.side_margin_m], jnp.float32)
    m_hi = jnp.full((3,), config.side_margin_m, jnp.float32)
    grid_lo, grid_hi = centre - half, centre + half
    fits = (hi + m_hi) - (lo - m_lo) <= 2 * half
    down = jnp.floor((lo - m_lo - grid_lo) / v)
    up = jnp.ceil((hi + m_hi - grid_hi) / v)
    shift = jnp.where(lo - m_lo / 2 < grid_lo, down, jnp.where(hi + m_hi / 2 > grid_hi, up, 0.0))
    return jnp.where(fits & jnp.isfinite(shift), shift, 0.0).astype(jnp.int32)


def _activate_new(
    models: tsdf.ObjectModels, counts, lo, hi, config: PerceptionConfig, net_occluded=None
) -> tsdf.ObjectModels:
    """Give every newly seen object a slot: its grid placed around its visible points, unobserved except where
    earlier frames saw it empty (:func:`_deep_free`, from their ``net_occluded`` (X, Y, Z) when given; this
    frame is fused next)."""
    n = config.n_max
    # A slot needs visible points for its grid's place: a mask of a few pixels may have none among the sampled
    # pixels (visible_bounds' stride) or none with a depth return. It gets its slot in a later frame.
    placeable = jnp.all(jnp.isfinite(lo), axis=-1) & jnp.all(jnp.isfinite(hi), axis=-1)
    new = (counts > 0) & (models.label < 0) & placeable
    eye = jnp.eye(4, dtype=jnp.float32)
    T_new = jnp.tile(eye, (n, 1, 1)).at[:, :3, 3].set(_grid_centre_for(lo, hi, config))
    T = jnp.where(new[:, None, None], T_new, models.T_world_grid)
    label = jnp.where(new, jnp.arange(n, dtype=jnp.int32), models.label)

    def reset(args):
        tsdf_v, weight = args
        fresh = new[:, None, None, None]
        tsdf_v, weight = jnp.where(fresh, 1.0, tsdf_v), jnp.where(fresh, 0.0, weight)
        if net_occluded is None:
            return tsdf_v, weight
        free = fresh & _deep_free(net_occluded, T, config)
        return tsdf_v, jnp.where(free, 1.0, weight)  # observed empty: tsdf 1 with a weight of one observation

    tsdf_v, weight = jax.lax.cond(jnp.any(new), reset, lambda a: a, (models.tsdf, models.weight))
    footprint_h = jnp.where(new[:, None], -jnp.inf, models.footprint_h)
    top = jnp.where(new, -jnp.inf, models.seen_top_z)
    return dataclasses.replace(
        models, tsdf=tsdf_v, weight=weight, T_world_grid=T, label=label, footprint_h=footprint_h, seen_top_z=top
    )


def _deep_free(net_occluded, T_world_grid, config: PerceptionConfig):
    """(n_max, X, Y, Z) bool: object-grid voxels (grids at ``T_world_grid`` (n_max, 4, 4)) whose centres lie in a
    workspace voxel that was observed free, and so were its 26 neighbours.

    A never-seen object never moved, so it never stood in space observed free; the workspace's free labels are
    exact to about one voxel at silhouettes (:mod:`occlusion`), hence the one-voxel erosion. A new slot's grid
    starts from this instead of all-unobserved: what the frames before its first sight saw empty."""
    ws = config.workspace
    blocked = jnp.asarray(net_occluded, bool)
    for axis in range(3):  # dilate by one voxel along each axis (a 3x3x3 cube), no wrap-around
        n_ax = blocked.shape[axis]
        pad = jnp.pad(blocked, [(1, 1) if a == axis else (0, 0) for a in range(3)], constant_values=True)
        blocked = (
            jax.lax.slice_in_dim(pad, 0, n_ax, axis=axis)
            | jax.lax.slice_in_dim(pad, 1, n_ax + 1, axis=axis)
            | jax.lax.slice_in_dim(pad, 2, n_ax + 2, axis=axis)
        )
    centres = config.object_grid.centres()

    def one(T):
        idx, inside = ws.index_of(centres @ T[:3, :3].T + T[:3, 3])
        idx = jnp.clip(idx, 0, jnp.asarray(ws.shape) - 1)
        return inside & ~blocked[idx[..., 0], idx[..., 1], idx[..., 2]]

    return jax.vmap(one)(T_world_grid)


@jax.jit
def slot_layout(belief: Belief, camera: Camera, depth_m, seg) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Where this frame puts the object grids (pure, jitted).

    Returns:
      lo, hi: (n_max, 3) world bounds of each object's visible points (see :func:`visible_bounds`).
      shift: (n_max, 3) int32 whole-voxel recentring of each grid still at its first pose, so that its
        object's visible points keep the configured margins (0 where nothing moves).
    """
    cfg = belief.config
    models = belief.models
    lo, hi = visible_bounds(depth_m, seg, camera, cfg.n_max)
    visible = jnp.isfinite(lo[:, 0])
    grow = visible & ~belief.moved & (models.label >= 0)
    shift = jnp.where(grow[:, None], _grow_shift(lo, hi, models.T_world_grid[:, :3, 3], cfg), 0)
    return lo, hi, shift


@jax.jit
def recentre_all(models: tsdf.ObjectModels, shift) -> tsdf.ObjectModels:
    """Shift every slot's axis-aligned grid by ``shift`` (n_max, 3) whole voxels, keeping world-space content."""
    tsdf_v, weight = jax.vmap(tsdf.shift_slot)(models.tsdf, models.weight, shift)
    offset = shift.astype(jnp.float32) * models.grid.voxel_m
    T = models.T_world_grid.at[:, :3, 3].add(offset)
    fxy, fh = footprint.shift(models.footprint_xy, models.footprint_h, offset[:, :2])
    top = models.seen_top_z - offset[:, 2]
    return dataclasses.replace(
        models, tsdf=tsdf_v, weight=weight, T_world_grid=T, footprint_xy=fxy, footprint_h=fh, seen_top_z=top
    )


@jax.jit
def perceive_step(belief: Belief, camera: Camera, depth_m, seg, lo, hi, held_slot, T_world_grid_held) -> Belief:
    """Fuse one frame into the belief (pure, jitted; no input checks: see :func:`perceive`).

    Args:
      belief: the belief so far.
      camera: the frame's camera.
      depth_m: (H, W) float32 camera z, metres (0: no return).
      seg: (H, W) int32 labels.
      lo, hi: (n_max, 3) visible bounds of the frame's objects (from :func:`slot_layout`).
      held_slot: () int32 slot of the object held by the robot, -1 if none.
      T_world_grid_held: (4, 4) float32 pose of the held object's grid frame (ignored if none held).
    """
    cfg = belief.config
    models = belief.models
    holding = held_slot >= 0
    slot = jnp.maximum(held_slot, 0)
    T_held = jnp.where(holding, T_world_grid_held.astype(jnp.float32), models.T_world_grid[slot])
    models = dataclasses.replace(models, T_world_grid=models.T_world_grid.at[slot].set(T_held))
    moved = belief.moved | (holding & (jnp.arange(cfg.n_max) == held_slot))

    occluded_now, occluder = occlusion._occlusion_now(cfg.workspace, camera, depth_m, seg, cfg.free_margin_m)
    net = belief.net_occluded & occluded_now
    fine = cfg.fine_workspace
    fine_now, _ = occlusion._occlusion_now(fine, camera, depth_m, seg, cfg.free_margin_m / 2)
    support = order._support(
        depth_m, seg, camera.K, camera.T_cam_world, floor_z_m=cfg.floor_z_m, tol_m=order.SUPPORT_TOL_M
    )
    in_front, flags, counts = order._cues(depth_m, seg, support, n_max=cfg.n_max, depth_eps_m=cfg.depth_eps_m)
    status = order._update(belief.status, in_front, flags, counts)
    pixels = belief.history
    if pixels.image_shape == tuple(depth_m.shape):  # the belief keeps a pixel history (config.image_shape)
        pixels = history._update(pixels, depth_m, seg, support, moved)
        over_frames = history._clear(pixels, depth_eps_m=cfg.depth_eps_m) & ~moved
        status = dataclasses.replace(status, revealed=status.revealed | over_frames)
    models = _activate_new(models, counts, lo, hi, cfg, belief.net_occluded)  # what the frames before saw
    models = tsdf.fuse_models(models, camera, depth_m, seg)
    fxy, fh = footprint.fuse(
        models.footprint_xy, models.footprint_h, models.T_world_grid, models.label, camera, depth_m, seg
    )
    top = footprint.fuse_top(models.seen_top_z, models.T_world_grid, models.label, camera, depth_m, seg)
    models = dataclasses.replace(models, footprint_xy=fxy, footprint_h=fh, seen_top_z=top)
    return dataclasses.replace(
        belief,
        net_occluded=net,
        net_occluded_fine=belief.net_occluded_fine & fine_now,
        occluder=occluder,
        models=models,
        status=status,
        moved=moved,
        in_front=in_front,
        flags=flags,
        history=pixels,
        frames=belief.frames + 1,
    )


class CoarseCameraError(ValueError):
    """A frame's camera labels free space more loosely than the belief assumes (``PerceptionConfig.free_lateral_m``),
    or is not the static camera the belief's exact free points assume (``PerceptionConfig.free_camera``)."""


def perceive(belief: Belief, obs: Observation, T_world_grid_held=None) -> Belief:
    """Fuse an observation into the belief, validating it outside jit.

    Args:
      belief: the belief so far.
      obs: the observation (its ``held_object`` names the held slot, if any).
      T_world_grid_held: (4, 4) pose of the held object's grid frame in the world, from the robot's
        forward kinematics (``T_world_tcp @ T_tcp_grid``, see :func:`grasp_offset`); required
        when ``obs.held_object`` is not None.

    Raises:
      ShapeError: bad images (shape, dtype, NaN or negative depth, size not matching the camera),
        labels beyond ``n_max``, or a missing or malformed held pose.
      CoarseCameraError: the camera's pixels are coarser than ``belief.config.free_lateral_m`` assumes, or the
        camera is not ``belief.config.free_camera`` (build the configuration with
        ``PerceptionConfig.for_shelf(shelf, camera=obs.camera)``).
    """
    camera = Camera.from_info(obs.camera)
    depth, seg = check_images(obs.depth_m, obs.seg, camera)
    ws = belief.config.workspace
    slack = convexity.lateral_slack_m(obs.camera.intrinsics, obs.camera.T_world_cam, ws.origin_m, ws.high_m)
    if slack > belief.config.free_lateral_m + 1e-9:
        raise CoarseCameraError(
            f"camera: a free label may lie {slack * 1e3:.1f} mm from what its pixel saw, more than the belief's "
            f"free_lateral_m = {belief.config.free_lateral_m * 1e3:.1f} mm; build the configuration with "
            "PerceptionConfig.for_shelf(shelf, camera=obs.camera)"
        )
    key = belief.config.free_camera
    if key is not None and not np.allclose(convexity.camera_key(obs.camera), key, rtol=0.0, atol=1e-9):
        raise CoarseCameraError(
            "camera: not the static camera the belief's free points assume (PerceptionConfig.free_camera); build "
            "the configuration with PerceptionConfig.for_shelf(shelf, camera=obs.camera)"
        )
    n_max = belief.config.n_max
    if seg.size and seg.max() >= n_max:
        raise ShapeError(f"seg: label {int(seg.max())} >= n_max = {n_max} object slots")
    if seg.size and seg.min() < -3:
        raise ShapeError(f"seg: unknown label {int(seg.min())}")
    held = -1 if obs.held_object is None else int(obs.held_object)
    T = np.eye(4, dtype=np.float32)
    if held >= 0:
        if not 0 <= held < n_max:
            raise ShapeError(f"obs.held_object: {held} is not a slot (n_max = {n_max})")
        if T_world_grid_held is None:
            raise ShapeError("T_world_grid_held: required while the robot holds an object")
        T = np.asarray(T_world_grid_held, dtype=np.float32)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ShapeError(f"T_world_grid_held: expected a finite (4, 4) pose, got shape {T.shape}")
    depth, seg = jnp.asarray(depth), jnp.asarray(seg)
    if held >= 0:  # a held object's grid follows the robot from now on: never recentre it
        belief = dataclasses.replace(belief, moved=belief.moved.at[held].set(True))
    lo, hi, shift = slot_layout(belief, camera, depth, seg)
    if np.any(np.asarray(shift)):  # rare: an object still partly hidden shows more of itself
        belief = dataclasses.replace(belief, models=recentre_all(belief.models, shift))
    return perceive_step(belief, camera, depth, seg, lo, hi, jnp.int32(held), jnp.asarray(T))


def grasp_offset(belief: Belief, slot: int, T_world_tcp) -> np.ndarray:
    """(4, 4) pose of ``slot``'s grid in the tcp frame at the moment of grasping: afterwards the
    held grid's pose is ``T_world_tcp @ offset``."""
    T_tcp = np.asarray(T_world_tcp, dtype=np.float64)
    if T_tcp.shape != (4, 4):
        raise ShapeError(f"T_world_tcp: expected shape (4, 4), got {T_tcp.shape}")
    return np.linalg.inv(T_tcp) @ np.asarray(belief.models.T_world_grid, dtype=np.float64)[slot]
