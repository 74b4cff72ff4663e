"""The paper's extraction condition, checked against the belief for objects that need not be prisms.

The paper's appendix (Lemma 4) moves an object safely by its visible surface alone when the object lies in the
sweep of that surface along the extraction direction (``X`` inside ``Clearance(F, -d)``: every part of the object
has a visible surface point of it in front, along -x) and is convex. The belief builds on it: a revealed object's
volume keeps only the grid rows (y, z) that hold observed surface evidence in front
(:func:`jaxrecon.perception.volumes.behind_observed`). For upright prisms and cylinders seen from the camera the
condition holds by shape (``PerceptionConfig.prism_objects``). A general shape can break it where the object hides
part of itself: under an overhang, behind a spout, inside a handle turned away. There the object may extend into
rows that the cut gave up, and its sweep would not be the one checked.

:func:`suspect_voxels` looks for that before an object that never moved is first picked: space the object
could fill (never observed free, or observed occupied, in its grid) inside its own observed footprint (the hull of
its back-projected surface points, which lies inside its top-down projection), above the floor band and below the
highest point seen of it, in rows with no surface evidence in front. Under the condition such space holds no part
of the object, yet nothing showed it free (under a cup's rim on its far flank, say); the object may violate the
condition there. The planner does not move it on a volume that may not hold it: the pick keeps that space in the
object's volume and the extraction check sweeps it too (:func:`possible_hidden`), so the object is moved only if
that sweep is safe as well; a refusal then says the object may violate the condition (:func:`condition_note`).
"""

from __future__ import annotations

import math

import numpy as np

from jaxrecon.perception import footprint as observed
from jaxrecon.perception import volumes
from jaxrecon.perception.belief import Belief
from jaxrecon.polygons import convex_hull_2d


def suspect_voxels(belief: Belief, slot: int, floor_band_m: float) -> np.ndarray:
    """(X, Y, Z) bool, ``slot``'s grid voxels that break the extraction condition's evidence (module docs): not
    observed free (``volumes.conservative``), their centres inside the observed footprint's hull shrunk by half a
    voxel and between ``floor_band_m`` (plus a voxel) and the highest point seen less a voxel above the floor, in
    rows (y, z) without surface evidence at or in front of them (``volumes.behind_observed``'s complement). All
    False for a grid that is not upright or has fewer than 3 footprint points."""
    m, cfg = belief.models, belief.config
    g = m.grid
    none = np.zeros(g.shape, bool)
    T = np.asarray(m.T_world_grid, np.float64)[slot]
    pts = observed.points_world(m, slot)
    if len(pts) < 3 or not np.allclose(T[:3, 2], [0, 0, 1], atol=1e-3):
        return none
    hull = convex_hull_2d(pts)
    if len(hull) < 3:
        return none
    c = g.centres_np() @ T[:3, :3].T + T[:3, 3]  # (X, Y, Z, 3) world centres
    # Inside the hull by at least half a voxel: the centre's column lies in the object's projection there.
    e = np.roll(hull, -1, axis=0) - hull
    n = np.stack([e[:, 1], -e[:, 0]], 1) / np.linalg.norm(e, axis=1, keepdims=True)  # outward (CCW hull)
    off = np.einsum("kd,kd->k", n, hull)
    xy = c[:, :, 0, :2].reshape(-1, 2)
    in_hull = np.all(xy @ n.T <= off - g.voxel_m / 2, axis=1).reshape(g.shape[:2])
    top = observed.seen_top_world(m, slot)
    if not math.isfinite(top):
        return none
    z = c[0, 0, :, 2]
    band = (z >= cfg.floor_z_m + floor_band_m + g.voxel_m) & (z <= top - g.voxel_m)
    cons = (np.asarray(m.weight[slot]) == 0) | (np.asarray(m.tsdf[slot]) <= 0)  # volumes.conservative, this slot
    behind = volumes.behind_observed(belief, slot)
    return cons & ~behind & in_hull[:, :, None] & band[None, None, :]


def possible_hidden(belief: Belief, slot: int, floor_band_m: float = 0.01) -> np.ndarray:
    """(X, Y, Z) bool: the space ``slot``'s object may fill though the extraction condition's evidence does not
    show it (:func:`suspect_voxels`), for an object that never moved in a belief without the prism prior
    (``PerceptionConfig.prism_objects`` False); all False otherwise (a prism's rows are covered by its front by
    shape; a moved object was reconstructed from every side its sensing showed). The pick keeps this space in the
    held volume (:func:`jaxrecon.planning.primitives.mark_outside_empty` does not clear it) and the extraction
    check sweeps it (:func:`jaxrecon.planning.primitives.extraction_hits`), so an object that violates the
    condition there is moved only if that sweep is safe too. ``floor_band_m``: the planner's floor band."""
    if belief.config.prism_objects or bool(np.asarray(belief.moved)[slot]):
        return np.zeros(belief.models.grid.shape, bool)
    return suspect_voxels(belief, slot, floor_band_m)


def condition_note(belief: Belief, slot: int, floor_band_m: float = 0.01) -> str:
    """ "" or a note that ``slot`` may violate the extraction condition (:func:`possible_hidden` is not empty), for
    a refusal's reason."""
    k = int(np.count_nonzero(possible_hidden(belief, slot, floor_band_m)))
    if k == 0:
        return ""
    return (
        f"object {slot} may violate the extraction condition ({k} voxels inside its observed footprint, in rows with"
        " no visible surface in front, never seen free, are swept as part of it)"
    )
