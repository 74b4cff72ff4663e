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

What the planner can check is that the assumption is consistent with what was seen: the observed footprints
(:mod:`jaxrecon.perception.footprint`: convex hulls of back-projected surface points, each inside its object's
true top-down projection) of the lifted object and of every other object must not overlap
(:func:`lift_sweep_problem`).

A check of the lifted voxels against the other objects' *plausible* volumes (the space each might still fill)
cannot tell a stacked object from its own over-approximation, and this module does not make one. Partly seen
objects' plausible volumes take in the occluded interior of their neighbours, and the voxel cubes of an
object's columns reach up to a voxel past its true faces. Such a check refused lifts of objects that
stood clear of every neighbour by centimetres (5-2-9: a box 1.7 cm from its nearest neighbours).
"""

from __future__ import annotations

import numpy as np

from jaxrecon.perception import footprint as observed
from jaxrecon.perception.belief import Belief
from jaxrecon.polygons import convex_hull_2d, convex_polygons_overlap

#: Observed footprints may overlap by this much before the check calls it stacking, metres (the kept points
#: are exact to float32 back-projection, about 1e-5 m; a placed object's belief pose is the robot's at the
#: detach).
OVERLAP_TOL_M = 1e-3


def footprint(belief: Belief, slot: int) -> np.ndarray:
    """(K, 2) world xy of ``slot``'s observed footprint (the convex hull of its kept surface points,
    :func:`jaxrecon.perception.footprint.points_world`), counter-clockwise; the grid must be upright."""
    return convex_hull_2d(observed.points_world(belief.models, slot))


def lift_sweep_problem(belief: Belief, slot: int, lift_m: float) -> str:
    """Why lifting (or lowering) ``slot`` at its belief pose by ``lift_m`` straight along world z is not
    covered by the no-stacking assumption (see the module docs), or "".

    Refused when the grid is not upright (the line would change the top-down projection), when the object has
    no observed footprint, or when another object's observed footprint overlaps its own (by more than
    ``OVERLAP_TOL_M``): what was seen contradicts the assumption.
    """
    del lift_m  # the assumption holds for any height; the shelf above is the held check's
    T = np.asarray(belief.models.T_world_grid[slot], np.float64)
    if not np.allclose(T[:3, 2], [0, 0, 1], atol=1e-3):  # within 0.06 degrees (IK leaves a hair of tilt)
        return "the grid is not upright"
    mine = footprint(belief, slot)
    if len(mine) < 3:
        return "no observed footprint"
    over = []
    for j in np.flatnonzero(np.asarray(belief.models.label) >= 0):
        if j != slot and convex_polygons_overlap(mine, footprint(belief, int(j)), OVERLAP_TOL_M):
            over.append(int(j))
    if over:
        return f"the observed footprints of objects {over} overlap that of object {slot} (objects do not stack)"
    return ""
