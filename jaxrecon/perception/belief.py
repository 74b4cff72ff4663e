"""The robot's belief about the shelf: configuration and state pytree.

The belief holds the workspace's net occlusion (every voxel never observed free), the occluding
object of each voxel in the latest frame, one TSDF model per object slot, each object's status
(hidden / partially revealed / fully revealed / reconstructed) and the latest frame's image cues.
Object slot ``i`` models segmentation label ``i``; ``n_max`` bounds the number of objects.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxrecon.env import CameraInfo, ShapeError, ShelfGeometry
from jaxrecon.perception import convexity, history, occlusion, order, tsdf
from jaxrecon.perception.grid import VoxelGrid


@dataclasses.dataclass(frozen=True)
class PerceptionConfig:
    """Static settings of perception (hashable; a static field of the belief).

    Attributes:
      workspace: the workspace grid in the world (shelf) frame; 1 cm voxels over the interior by default.
      n_max: number of object slots (the most objects the belief can hold).
      object_grid: the shared per-object TSDF grid, centred on its frame (see :mod:`tsdf`).
      trunc_m: TSDF truncation distance, metres.
      max_weight: cap of the TSDF fusion weight.
      free_margin_m: a voxel is observed free only this far in front of the observed surface, metres.
      depth_eps_m: depth margin of the image-cue occlusion order, metres.
      floor_z_m: height of the shelf floor's top, metres (objects stand on it).
      front_margin_m: a new object's grid starts this far in front of (and keeps this margin ahead
        of) its nearest visible point along +x, metres; room for a front part still hidden.
      side_margin_m: margin kept between an object's visible points and its grid's other faces, metres.
      free_lateral_m: a voxel centre labelled observed free lies within this distance of a point its pixel's
        line of sight saw free, metres (:func:`convexity.lateral_slack_m`: half a pixel's diagonal at the
        workspace's farthest camera z). The convexity cut (:mod:`convexity`) rests on it; :func:`perceive`
        refuses a frame whose camera's pixels are coarser. The default, 1 cm, covers pixels up to 1.4 cm wide
        there; ``for_shelf(..., camera=)`` computes it for a camera (5.2 mm for the paper's 320 x 320, 90 degree
        camera).
      free_camera: the static camera whose pixels label free space (:func:`convexity.camera_key`), or None. With
        it the convexity cut uses each free voxel centre's exact free point on its pixel's line of sight
        (:func:`convexity.free_points`) instead of a disk of ``free_lateral_m``, and :func:`perceive` refuses
        frames from another camera. ``for_shelf(..., camera=)`` sets it.
      min_gap_m: ASSUMPTION of the scene: objects the robot never moved stand at least this far apart (their
        top-down projections), metres. The convexity cut (:mod:`convexity`) then keeps a partly seen object's
        volume this far from the others' observed footprints. The default, 1 cm, is the benchmark's: the
        paper's 90 instances keep at least 1.04 cm, the scene generator 1.5 cm. 0: objects only do not overlap.
      prism_objects: ASSUMPTION of the scene: every object is an upright prism or cylinder (the paper's boxes and
        cylinders), so every column over its top-down projection holds it from the floor to its top. The
        convexity cut (:mod:`convexity`) then also uses space observed free (a point seen free below an object's
        top lies outside its projection), and a reconstructed object's own free voxels. False for general
        shapes (meshes such as YCB models: a bottle's neck, a ball's bulge): the cut keeps only what the other
        objects' footprints and ``min_gap_m`` exclude (their projections are disjoint from this one's).
      image_shape: (H, W) of the static camera's images, or None. With it the belief keeps a pixel history of the
        frames (:mod:`history`) and also calls an object revealed when the frames together show where it ends (an
        object hidden by two others at once, each taken out in turn); None: one frame must show it
        (:mod:`order`). ``for_shelf(..., camera=)`` sets it.
    """

    workspace: VoxelGrid
    n_max: int = 16
    object_grid: VoxelGrid = dataclasses.field(default_factory=tsdf.object_grid)
    trunc_m: float = tsdf.DEFAULT_TRUNC_VOXELS * tsdf.DEFAULT_VOXEL_M
    max_weight: float = tsdf.DEFAULT_MAX_WEIGHT
    free_margin_m: float = 0.5 * 3**0.5 * 0.01
    depth_eps_m: float = order.DEPTH_EPS_M
    floor_z_m: float = 0.0
    front_margin_m: float = 0.05
    side_margin_m: float = 0.012
    free_lateral_m: float = 0.01
    free_camera: tuple[float, ...] | None = None
    min_gap_m: float = 0.01
    prism_objects: bool = True
    image_shape: tuple[int, int] | None = None

    @property
    def fine_workspace(self) -> VoxelGrid:
        """The workspace grid halved: the same box in voxels of half the edge (8 per workspace voxel; fine voxel
        ``(2i + a, 2j + b, 2k + c)`` lies in workspace voxel ``(i, j, k)`` for a, b, c in {0, 1}), on which
        :attr:`Belief.net_occluded_fine` records free space."""
        ws = self.workspace
        return VoxelGrid(ws.origin_m, ws.voxel_m / 2, tuple(2 * n for n in ws.shape))

    @staticmethod
    def for_shelf(
        shelf: ShelfGeometry, voxel_m: float = 0.01, camera: CameraInfo | None = None, **overrides
    ) -> "PerceptionConfig":
        """The default configuration for a shelf: a workspace grid of ``voxel_m`` voxels over its interior;
        with ``camera``, the free labels' lateral slack of that camera (else the default, 1 cm)."""
        workspace = VoxelGrid.covering(shelf.interior_low, shelf.interior_high, voxel_m)
        settings = dict(
            free_margin_m=occlusion.default_free_margin_m(workspace), floor_z_m=float(shelf.interior_low[2])
        )
        if camera is not None:
            settings["free_lateral_m"] = convexity.lateral_slack_m(
                camera.intrinsics, camera.T_world_cam, workspace.origin_m, workspace.high_m
            )
            settings["free_camera"] = convexity.camera_key(camera)
            settings["image_shape"] = (int(camera.intrinsics.height), int(camera.intrinsics.width))
        settings.update(overrides)
        return PerceptionConfig(workspace=workspace, **settings)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Belief:
    """Everything perception knows (a pytree; ``config`` is static).

    Attributes:
      net_occluded: (X, Y, Z) bool workspace voxels never observed free (occupied or occluded).
      net_occluded_fine: (2X, 2Y, 2Z) bool voxels of :attr:`PerceptionConfig.fine_workspace` never observed free
        (with half ``free_margin_m``: by default half their diagonal). A workspace voxel never observed free whole
        can still have been seen free in parts: the thin space in front of a curved face, whose voxels' centres lie
        within the free margin of the surface. Only the sweep checks read it (:mod:`jaxrecon.planning.sweep`), and
        only inside ``net_occluded`` (a fine voxel counts as free when it or its workspace voxel was seen free).
      occluder: (X, Y, Z) int32 object whose surface each voxel lay behind in the latest frame, else -1.
      models: per-object TSDF models (slot i models label i).
      status: per-object statuses (seen, revealed, reconstructed, pixels).
      moved: (n_max,) bool, the object has been carried: its grid pose follows the robot, no more recentring.
      in_front: (n_max, n_max) int32 latest frame's "i in front of j at adjacent pixels" counts.
      flags: latest frame's uncertainty flags per object.
      history: what the frames so far showed per pixel (:class:`history.PixelHistory`; (H, W) =
        ``config.image_shape``, or (0, 0) without it).
      frames: () int32 number of observations fused.
      config: static settings.
    """

    net_occluded: jax.Array
    net_occluded_fine: jax.Array
    occluder: jax.Array
    models: tsdf.ObjectModels
    status: order.ObjectStatus
    moved: jax.Array
    in_front: jax.Array
    flags: order.UncertaintyFlags
    history: history.PixelHistory
    frames: jax.Array
    config: PerceptionConfig = dataclasses.field(metadata=dict(static=True))


def init_belief(config: PerceptionConfig) -> Belief:
    """The belief before any observation: everything occluded, no object known."""
    n = config.n_max
    false = jnp.zeros(n, dtype=bool)
    return Belief(
        net_occluded=occlusion.initial_net_occlusion(config.workspace),
        net_occluded_fine=occlusion.initial_net_occlusion(config.fine_workspace),
        occluder=jnp.full(config.workspace.shape, occlusion.NO_OCCLUDER, jnp.int32),
        models=tsdf.init_models(n, config.object_grid, config.trunc_m, config.max_weight),
        status=order.ObjectStatus.empty(n),
        moved=false,
        in_front=jnp.zeros((n, n), jnp.int32),
        flags=order.UncertaintyFlags(robot=false, no_return=false, border=false, shelf=false, tie=false),
        history=history.PixelHistory.empty(n, config.image_shape or (0, 0)),
        frames=jnp.zeros((), jnp.int32),
        config=config,
    )


def with_unobserved(belief: Belief, mask_ws) -> Belief:
    """``belief`` with the workspace voxels of ``mask_ws`` ((X, Y, Z) bool) never observed free, on both records
    (:attr:`Belief.net_occluded` and, whole, their fine voxels in :attr:`Belief.net_occluded_fine`): a what-if
    belief, e.g. to test what a check does with space hidden there.

    Raises:
      ShapeError: ``mask_ws`` is not a bool mask of the workspace's shape.
    """
    mask = jnp.asarray(mask_ws)
    if mask.shape != belief.config.workspace.shape or mask.dtype != jnp.bool_:
        raise ShapeError(
            f"mask_ws: expected a bool mask of shape {belief.config.workspace.shape}, got {mask.dtype} {mask.shape}"
        )
    fine = jnp.repeat(jnp.repeat(jnp.repeat(mask, 2, 0), 2, 1), 2, 2)
    return dataclasses.replace(
        belief, net_occluded=belief.net_occluded | mask, net_occluded_fine=belief.net_occluded_fine | fine
    )
