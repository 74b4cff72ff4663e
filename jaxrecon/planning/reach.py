"""Which placements of an object its way in reaches (paper section 5's placement sampling, the reachability part).

A placement (reference point on a floor-map cell, at one of the yaws) is free when the object's footprint there
meets no blocked cell of the collision map (:func:`jaxrecon.planning.placement.collision_map`), and reachable
when the footprint, pushed straight along +x from in front of the opening, meets none on the way either; when
no placement is reachable at the object's lift, it may be carried in higher, over lower objects
(:func:`carry_heights`). The placement search of :mod:`jaxrecon.planning.rearrange` samples from these sets;
every motion it then plans is checked densely like any other. ``cfg`` is a ``rearrange.RearrangeConfig`` (its
yaws, clearances and lift).

The region a placed object must keep out of (``avoid``: the next target's sweep volume, vision cone and volume) is
cut to the part the object can meet where it stands (:func:`meetable`): an object stands on the floor and reaches
no higher than its top, so the voxels of ``avoid`` wholly above its top plus ``clearance_m`` do not block its
placement. Everything else (other objects' volumes, never-observed-free space, ``obstacles``, the walls) still
blocks whole columns.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from jaxrecon.perception import volumes
from jaxrecon.perception.belief import Belief
from jaxrecon.planning import placement
from jaxrecon.planning.grasping import cons_in_shelf
from jaxrecon.planning.primitives import slot_points


def reachable_placements(
    belief: Belief, slot: int, avoid: np.ndarray, cfg, floor_band_m: float = 0.0,
    carry_m: float | None = None, obstacles: np.ndarray | None = None,
) -> np.ndarray:  # fmt: skip
    """(K, X, Y) bool: the free placements (reference point on map cell (i, j) at ``cfg.yaws[k]``) of ``slot``
    whose footprint, pushed along -x out of the shelf, meets no blocked cell on the way.

    The collision map blocks every other object's conservative volume, never-observed-free space, ``obstacles``
    (optional (X, Y, Z) workspace mask of further occupied space) and the wall margins, grown by
    ``clearance_m``. The final footprint must also keep out of ``avoid`` ((X, Y, Z) workspace mask: where the
    placed object must not stay, such as the next target's sweep and vision cone; only its part that the object
    can meet standing there blocks, :func:`meetable`), which the push may cross: it
    is space the map already holds free or blocked, and the object only passes through. Cells in front of the
    opening count as free for the push; the final footprint must lie on the floor. ``floor_band_m``: the
    assumption of :func:`volumes.floor_cleared` (the planner's ``floor_band_m``).

    ``carry_m`` (metres above the rest): the push is made that high (:attr:`grasping.PlaceGoal.T_carry`), so on
    the way only what reaches above the carried object's bottom, less ``clearance_m``, blocks it (the same map
    over those layers only); the placement's own cells stay free floor to top. None: at the rest's height, every
    layer blocks (the object is carried at its lift, a hair above the rest)."""
    return first_reachable(belief, slot, avoid, cfg, floor_band_m, [carry_m], obstacles)[0]


def first_reachable(
    belief: Belief, slot: int, avoid: np.ndarray, cfg, floor_band_m: float, carries,
    obstacles: np.ndarray | None = None,
) -> tuple[np.ndarray, float | None]:  # fmt: skip
    """(free (K, X, Y), its carry): :func:`reachable_placements` at each of ``carries`` (None or metres) in
    order, the first with a reachable placement (else all False and None). The full map, the kernels and the
    free placements are computed once; only the push's lane changes with the carry."""
    ws = belief.config.workspace
    belief = dataclasses.replace(
        belief, net_occluded=jnp.asarray(volumes.floor_cleared(belief.net_occluded, floor_band_m, ws.voxel_m))
    )
    occupied = None if obstacles is None else jnp.asarray(obstacles)

    def cmap_above(above_m: float, extra=occupied) -> np.ndarray:
        return np.asarray(
            placement.collision_map(
                belief, int(slot), extra, wall_margin_m=cfg.wall_margin_m, clearance_m=cfg.clearance_m,
                above_m=above_m,
            )
        )  # fmt: skip

    avoid = meetable(belief, int(slot), avoid, cfg.clearance_m)
    stay_out = jnp.asarray(avoid) if occupied is None else jnp.stack([jnp.asarray(avoid), occupied])
    cmap = cmap_above(0.0, stay_out)  # where the object may stay; its push may cross ``avoid``
    kernels = placement.footprints(
        belief.models, int(slot), jnp.asarray(cfg.yaws), cell_m=ws.voxel_m, masks=volumes.plausible_volumes(belief)
    )
    c = (kernels.shape[1] - 1) // 2
    on_floor = np.asarray(placement.free_placements(cmap, kernels))
    bottom_m = None
    free, carry = np.zeros_like(on_floor), None
    for carry in carries:
        if not on_floor.any():  # no free placement at all: no carry helps
            break
        if carry is None:
            lane = cmap_above(0.0)
        else:
            if bottom_m is None:
                bottom_m = float(slot_points(belief, slot, cons_in_shelf(belief, slot))[:, 2].min()) - ws.voxel_m / 2
            lane = cmap_above(max(0.0, bottom_m + carry - cfg.clearance_m - ws.origin_m[2]))
        # 2c + 1 free rows in front of the opening; the push starts at ext row c, the first whose kernel lies
        # wholly in ext (free_placements counts cells beyond the map as blocked); map row 0 is ext row 2c + 1.
        ext = np.vstack([np.zeros((2 * c + 1, lane.shape[1]), bool), lane])
        swept = np.logical_and.accumulate(np.asarray(placement.free_placements(ext, kernels))[:, c:], axis=1)
        free = on_floor & swept[:, c + 1 :]
        if free.any():
            return free, carry
    return free, None


def placement_priority(belief: Belief, slot: int, free, cfg) -> jnp.ndarray:
    """(K, X, Y) int32 draw priority of ``slot``'s ``free`` (K, X, Y) placements (``cfg.packing_cells`` = r > 0):
    first those whose footprint keeps out of every other object's lane (the floor in front of its volume, toward the
    opening, in the columns it stands in: where a placed object would stand in its extraction sweep), then, among
    equal ones, the most enclosed from behind and the sides (:func:`placement.contact_scores`, below (2r+1)^2)."""
    ws = belief.config.workspace
    r = int(cfg.packing_cells)
    kernels = placement.footprints(
        belief.models, int(slot), jnp.asarray(cfg.yaws), cell_m=ws.voxel_m, masks=volumes.plausible_volumes(belief)
    )
    cons_ws = np.asarray(volumes.in_workspace(belief.models, volumes.conservative_in_shelf(belief), ws, cover=True))
    others = (np.asarray(belief.models.label) >= 0) & (np.arange(cons_ws.shape[0]) != int(slot))
    standing = cons_ws[others].any(axis=(0, 3))  # (X, Y) floor cells under another object
    lanes = np.flip(np.logical_or.accumulate(np.flip(standing, 0), axis=0), 0)  # at or in front of one, per column
    clear = placement.free_placements(jnp.asarray(lanes), kernels)
    return placement.contact_scores(jnp.asarray(free), r) + (2 * r + 1) ** 2 * clear.astype(jnp.int32)


def carry_heights(belief: Belief, slot: int, cfg) -> list[float]:
    """The carry heights of ``cfg.carry_m`` (metres above the rest) at which ``slot``'s volume, lifted, keeps
    ``clearance_m`` below the workspace's top (the shelf's ceiling), lowest first."""
    top, ceiling = top_m(belief, slot), belief.config.workspace.high_m[2]
    return sorted(h for h in cfg.carry_m if h > cfg.lift_m and top + h + cfg.clearance_m <= ceiling)


def top_m(belief: Belief, slot: int) -> float:
    """The highest point of ``slot``'s conservative volume cut to the shelf (its voxels' tops), world z, metres."""
    return float(slot_points(belief, slot, cons_in_shelf(belief, slot))[:, 2].max()) + belief.models.grid.voxel_m / 2


def meetable(belief: Belief, slot: int, mask: np.ndarray, clearance_m: float) -> np.ndarray:
    """(X, Y, Z) bool: the voxels of ``mask`` ((X, Y, Z) workspace mask) that ``slot``, standing on the floor at its
    height, can come near: those whose bottom lies below its top (:func:`top_m`) plus ``clearance_m`` metres. The
    object is set down upright at the height it first stood at (``placement.placed_pose``), its current one up to
    a set-down's error (about a millimetre, well inside ``clearance_m``), so it reaches no higher anywhere it is
    placed; a layer only partly below counts whole."""
    ws = belief.config.workspace
    bottoms = ws.origin_m[2] + np.arange(ws.shape[2]) * ws.voxel_m  # (Z,) voxel layer bottoms, metres
    return np.asarray(mask) & (bottoms < top_m(belief, slot) + clearance_m)[None, None, :]
