"""The lift of a grasped object, and the paper's no-stacking assumption it rests on.

After attaching, the planner lifts the object ``lift_m`` (2 cm) straight up before pulling it out, and lowers
it the same way before detaching. The object's top-down projection does not change on such a line, so the
line sweeps only the columns over the object's own footprint. The paper assumes (section 2, "This Work", and
its appendix on the ODG) that objects are cylinders or prisms standing on the shelf floor, that they do not
stack, and that two objects collide iff their top-down projections intersect. Under that assumption no other
object, seen or hidden, is in those columns, and the vertical lift cannot meet one. The line's two ends are
checked besides, and for an object taller than the lift they cover every pose between them. At a pick, the
lifted volume is the first position of the extraction sweep (``primitives.extraction_problem``); at a new
placement, the rest pose is checked by ``primitives.rest_problem`` and the lifted pose by the held check. The
shelf above is checked by the held check at the lifted pose, and the robot along the whole line (against
everything).

The planner checks the assumption against what was seen: the observed footprints
(:mod:`jaxrecon.perception.footprint`: convex hulls of back-projected surface points, each inside its object's
true top-down projection) of the lifted object and of every other object must not overlap. It also keeps the
conservative check of the swept space itself (:func:`lift_sweep_problem`): the voxel cubes over the held
(plausible) volume's columns' tops must meet no other object's plausible volume and no never-observed-free
space. That check refuses some lifts the assumption makes safe (partly seen neighbours' plausible volumes take in
the occluded band around their surfaces), but it checks the held object's motion against the belief, which
safety asks of every motion.

One view seldom shows free the thin strip over an object's back top edge (its voxels straddle the edge, and the
cubes over the last observed column reach past it). When that refuses the lift, the pick slides the object along
-x at rest height first (``grasping.GraspConfig.slides_m``) and lifts it there: the slide is the start of an
extraction at no lift (``primitives.extraction_problem`` with ``lift_m=0``), and :func:`lift_sweep_problem` with
``slide_m`` checks the lift over the slid object's columns, which no longer reach the strip.
"""

from __future__ import annotations

import math

import numpy as np

from jaxrecon.perception import convexity, volumes
from jaxrecon.perception import footprint as observed
from jaxrecon.perception.belief import Belief
from jaxrecon.planning import primitives, sweep
from jaxrecon.polygons import convex_hull_2d, convex_polygons_overlap

#: Observed footprints may overlap by this much before the check calls it stacking, metres (the kept points
#: are exact to float32 back-projection, about 1e-5 m; a placed object's belief pose is the robot's at the
#: detach).
OVERLAP_TOL_M = 1e-3


def footprint(belief: Belief, slot: int) -> np.ndarray:
    """(K, 2) world xy of ``slot``'s observed footprint (the convex hull of its kept surface points,
    :func:`jaxrecon.perception.footprint.points_world`), counter-clockwise; the grid must be upright."""
    return convex_hull_2d(observed.points_world(belief.models, slot))


def lift_sweep_problem(belief: Belief, slot: int, lift_m: float, slide_m: float = 0.0) -> str:
    """Why lifting (or lowering) ``slot`` at its belief pose by ``lift_m`` straight along world z would move it
    into unsafe space, or "". ``slide_m`` (metres, at least 0): the lift (lowering) happens after sliding the
    object that far along -x at rest height (before sliding it back): the same check with the swept cubes and
    the footprint moved by ``slide_m`` along -x; the exemption of the object's own volume stays at the rest pose,
    where the object came from (the slide itself is an extraction at no lift, ``primitives.extraction_problem``).

    Refused when the grid is not upright (the line would change the top-down projection), when another object's
    observed footprint overlaps this one's (by more than ``OVERLAP_TOL_M``: what was seen contradicts the
    no-stacking assumption), or when the space the lift sweeps is not known free.

    ASSUMPTION (the paper's): the object is an upright prism or cylinder, so a column it stands in holds it from the
    floor to its flat top ``h`` and the lift sweeps only the space from ``h`` up by ``lift_m`` over its columns.
    ``h`` lies between ``h_lo`` (:func:`convexity.top_lower_bound_m`: the highest surface point seen of the object,
    or what its observed voxels say) and ``h_hi``, the top of the object's plausible volume
    (:func:`volumes.plausible_volumes`, the held volume the checker carries: pass the belief with the grasp-time
    cuts). Over every grid column of the observed volume, the voxels from the higher of the column's plausible top
    and ``h_lo`` up to ``h_hi`` plus ``lift_m`` (whole voxels), as whole cubes (their 8 corners), must not overlap
    any other object's plausible volume (looked up in its own grid, as ``primitives.extraction_problem`` does) nor
    never-observed-free workspace voxels other than this object's own volume. Below the column's plausible top is
    the held volume itself; below ``h_lo``, where an observed column's voxel centres were seen free (a silhouette's
    sliver), is the object itself or nothing it moves.
    """
    if not slide_m >= 0.0:
        raise ValueError(f"slide_m: must be at least 0, got {slide_m}")
    T = np.asarray(belief.models.T_world_grid, np.float64)[slot]
    if not np.allclose(T[:3, 2], [0, 0, 1], atol=1e-3):  # within 0.06 degrees (IK leaves a hair of tilt)
        return "the grid is not upright"
    slide = np.array([slide_m, 0.0, 0.0])
    mine = footprint(belief, slot) - slide[:2]  # (K, 2), K >= 0
    over = []
    for j in np.flatnonzero(np.asarray(belief.models.label) >= 0):
        if j != slot and len(mine) >= 3 and convex_polygons_overlap(mine, footprint(belief, int(j)), OVERLAP_TOL_M):
            over.append(int(j))
    if over:
        return f"the observed footprints of objects {over} overlap that of object {slot} (objects do not stack)"
    vols = volumes.plausible_volumes(belief)
    opt = np.asarray(volumes.optimistic(belief.models))[slot]
    held = vols[slot] | opt
    g, cfg = belief.models.grid, belief.config
    if not opt.any():
        return "no observed volume"
    top = np.where(held.any(axis=2), held.shape[2] - 1 - np.argmax(held[:, :, ::-1], axis=2), -1)  # (X, Y)
    h_lo = convexity.top_lower_bound_m(belief.models, slot, cfg.trunc_m, cfg.free_lateral_m)
    k_lo = int(np.floor((h_lo - T[2, 3] - g.origin_m[2]) / g.voxel_m))  # the layer holding h_lo
    k_hi = int(top.max()) + math.ceil(lift_m / g.voxel_m - 1e-9)
    cols = np.argwhere(opt.any(axis=2))
    first = np.maximum(top[cols[:, 0], cols[:, 1]] + 1, k_lo)
    ext = np.concatenate([np.c_[cols[first <= k], np.full((first <= k).sum(), k)] for k in range(k_lo, k_hi + 1)])
    local = np.asarray(g.origin_m) + (ext + 0.5) * g.voxel_m
    pts = local @ T[:3, :3].T + T[:3, 3] - slide
    half = g.voxel_m / 2 * (1 - 1e-3)  # corners a hair inside (float32 poses)
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, 8).T
    corners = pts[:, None, :] + half * signs[None]
    active = np.flatnonzero(np.asarray(belief.models.label) >= 0)
    hit = [int(j) for j in active if j != slot and sweep.meets_cubes(belief, int(j), vols[j], corners)]
    if hit:
        return f"the voxels swept by the lift of object {slot} meet objects {hit}"
    net = np.asarray(belief.net_occluded) & ~primitives.workspace_cons(belief, exact=False)[slot]
    hidden = sweep.hidden_cubes(belief, net, corners)
    if hidden.any():
        return f"{int(hidden.sum())} of {len(pts)} voxels swept by the lift meet never-observed-free space"
    return ""
