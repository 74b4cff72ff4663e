"""What a straight sweep of an object's voxels meets: other objects' volumes and never-observed-free space.

The extraction check (``primitives.extraction_hits``) and the lift check (``stacking.lift_sweep_problem``) sweep a
slot's grid voxels (cubes of the object grid's edge, world metres) and ask which other objects' volumes and which
never-observed-free workspace voxels the swept cubes overlap. Overlap tests are exact for axis-aligned cubes, up to
a hair (1e-3 of a half voxel) so that float32 poses do not make touching cubes overlap.

Never-observed-free space is refined on the belief's fine record (``Belief.net_occluded_fine``, voxels of half the
workspace edge): a workspace voxel met by the sweep counts as hidden only if the sweep meets one of its fine voxels
that was never observed free either. The thin space in front of a curved face (a ball's equator, a can's side seen
at a grazing angle) lies within the workspace free margin of the surface, so its workspace voxels are never labelled
free whole, while their halves nearer the camera are. Both records hold only what some frame saw free (nothing is
inferred), and a fine voxel is only consulted inside a never-observed-free workspace voxel, so the refinement can
only clear space that was observed free at the finer scale.
"""

from __future__ import annotations

import math

import numpy as np

from jaxrecon.perception import volumes
from jaxrecon.perception.belief import Belief

#: The 8 children of a workspace voxel on the fine grid, as index offsets (a, b, c) in {0, 1}^3.
CHILDREN = np.array(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij")).reshape(3, 8).T
#: Corner signs of a cube (8, 3) and the 3 x 3 x 3 lattice spanned by them (27, 3).
_CORNERS = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, 8).T
_LATTICE = np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij")).reshape(3, 27).T


def slot_points(belief: Belief, slot: int, mask: np.ndarray, T_world_grid=None) -> np.ndarray:
    """(N, 3) world centres of a slot's marked grid voxels (at ``T_world_grid``, default its belief pose)."""
    T = np.asarray(belief.models.T_world_grid, np.float64)[slot] if T_world_grid is None else T_world_grid
    T = np.asarray(T, np.float64)
    return belief.models.grid.centres_np()[np.asarray(mask)] @ T[:3, :3].T + T[:3, 3]


def ws_lookup(belief: Belief, mask_ws: np.ndarray, pts: np.ndarray, fine: bool = False) -> np.ndarray:
    """(N,) bool: the workspace voxel (``fine``: the fine grid's voxel) of each world point (N, 3) is marked in
    ``mask_ws`` (X, Y, Z) (or (2X, 2Y, 2Z)); points outside the workspace: False."""
    g = belief.config.fine_workspace if fine else belief.config.workspace
    idx = np.floor((pts - np.asarray(g.origin_m)) / g.voxel_m).astype(int)
    inside = np.all((idx >= 0) & (idx < np.asarray(g.shape)), axis=1)
    out = np.zeros(len(pts), bool)
    i = idx[inside]
    out[inside] = np.asarray(mask_ws)[i[:, 0], i[:, 1], i[:, 2]]
    return out


def grid_lookup(belief: Belief, slot: int, mask: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(N,) bool: the ``slot`` grid voxel holding each world point (N, 3) is marked in ``mask`` (outside: False)."""
    g = belief.models.grid
    T = np.asarray(belief.models.T_world_grid, np.float64)[slot]
    local = (pts - T[:3, 3]) @ T[:3, :3]
    idx = np.floor((local - np.asarray(g.origin_m)) / g.voxel_m).astype(int)
    inside = np.all((idx >= 0) & (idx < np.asarray(g.shape)), axis=1)
    out = np.zeros(len(pts), bool)
    k = idx[inside]
    out[inside] = np.asarray(mask)[k[:, 0], k[:, 1], k[:, 2]]
    return out


def meets_cubes(belief: Belief, slot: int, mask: np.ndarray, corners: np.ndarray) -> bool:
    """Whether any cube, given by its 8 corners (M, 8, 3) world metres, has a corner in a ``mask`` voxel of
    ``slot``'s grid (cubes outside the grid's bounds are skipped first)."""
    g = belief.models.grid
    T = np.asarray(belief.models.T_world_grid, np.float64)[slot]
    lo = np.asarray(g.origin_m)
    hi = lo + np.asarray(g.shape) * g.voxel_m
    local_c = (corners.mean(axis=1) - T[:3, 3]) @ T[:3, :3]
    near = np.all((local_c > lo - g.voxel_m) & (local_c < hi + g.voxel_m), axis=1)
    if not near.any():
        return False
    return bool(grid_lookup(belief, slot, mask, corners[near].reshape(-1, 3)).any())


def fine_hidden(belief: Belief, net_ws: np.ndarray, floor_band_m: float = 0.0) -> np.ndarray:
    """(2X, 2Y, 2Z) bool: the fine voxels never observed free (``Belief.net_occluded_fine``, its floor band
    cleared as :func:`volumes.floor_cleared` with ``floor_band_m``) inside a voxel of ``net_ws`` (X, Y, Z), the
    workspace voxels the caller counts as never observed free."""
    fg = belief.config.fine_workspace
    fine = np.asarray(volumes.floor_cleared(np.asarray(belief.net_occluded_fine), floor_band_m, fg.voxel_m))
    up = np.asarray(net_ws, bool).repeat(2, 0).repeat(2, 1).repeat(2, 2)
    return fine & up


def hidden_cubes(belief: Belief, net_ws: np.ndarray, corners: np.ndarray, floor_band_m: float = 0.0) -> np.ndarray:
    """(M,) bool: the cubes (corners (M, 8, 3), world metres, a hair inside) that meet never-observed-free space:
    a voxel of ``net_ws`` (X, Y, Z; never observed free, as the caller counts it: e.g. without the swept object's
    own rest volume), refined on the fine record (module docs; :func:`fine_hidden` with ``floor_band_m``).

    A cube meets a workspace voxel iff one of its corners lies in it (the cube is no larger than the voxel). Cubes
    that do are looked up again on the fine grid at the 3 x 3 x 3 lattice their corners span: with a lattice step
    (half the cube's edge) no longer than a fine voxel's edge, a fine voxel the cube overlaps holds a lattice point
    (up to the hair)."""
    corners = np.asarray(corners, np.float64)
    m = len(corners)
    coarse = ws_lookup(belief, net_ws, corners.reshape(-1, 3)).reshape(m, 8).any(axis=1)
    if not coarse.any():
        return coarse
    centre = corners[coarse].mean(axis=1)  # (K, 3)
    half = np.abs(corners[coarse] - centre[:, None]).max(axis=(1, 2))  # (K,) the cubes' half edges, a hair in
    if half.max() > belief.config.fine_workspace.voxel_m:  # a lattice step too long for the fine grid: stay coarse
        return coarse
    pts = centre[:, None, :] + half[:, None, None] * _LATTICE[None]
    fine = fine_hidden(belief, net_ws, floor_band_m)
    out = coarse.copy()
    out[coarse] = ws_lookup(belief, fine, pts.reshape(-1, 3), fine=True).reshape(-1, 27).any(axis=1)
    return out


def hits_by_rows(belief: Belief, slot: int, lift_m: float, vols, net, front, floor_band_m: float = 0.0):
    """(objects met, never-observed-free workspace voxels met, "") by the pull of a grid aligned with the world,
    by rows: the pulled cubes of a grid row (y, z) of the lifted volume that leave the row's own space form one
    box, x below ``U = max_k min(front_x + v, x_k)`` (``x_k`` the row's voxel centres, ``front_x`` the low face of
    its front voxel; the pull starts half a voxel out and continues past the opening), as wide and high as the
    row's voxels. An obstacle cube (another object's plausible voxel ``vols[j]``, or a never-observed-free workspace
    voxel of ``net``) is met when it overlaps a box; a met workspace voxel counts when the boxes also meet one of
    its fine voxels never observed free (:func:`fine_hidden`, ``floor_band_m``)."""
    m, ws = belief.models, belief.config.workspace
    g = m.grid
    v, h = g.voxel_m, g.voxel_m / 2
    T = np.asarray(m.T_world_grid, np.float64)[slot]
    o = np.asarray(g.origin_m) + T[:3, 3]  # the grid's low corner in the world
    ids = np.argwhere(vols[slot])
    x_k = o[0] + (ids[:, 0] + 0.5) * v
    fx = np.where(front[ids[:, 1], ids[:, 2]] < g.shape[0], o[0] + front[ids[:, 1], ids[:, 2]] * v, np.inf)
    upper = np.full(g.shape[1:], -np.inf)
    np.maximum.at(upper, (ids[:, 1], ids[:, 2]), np.minimum(fx + v, x_k))
    y0, z0 = o[1], o[2] + lift_m  # row (iy, iz) spans y0 + [iy, iy + 1] v, z0 + [iz, iz + 1] v

    def meets(centres: np.ndarray, half_c: float) -> np.ndarray:
        """(N,) bool: the cubes (centres (N, 3), half side ``half_c``) that overlap some row's box."""
        reach = h + half_c - 1e-3 * h  # a hair inside, as the cube corners of the other path
        out = np.zeros(len(centres), bool)
        span = int(math.ceil(reach / v)) + 1
        cy = np.floor((centres[:, 1] - y0) / v).astype(int)
        cz = np.floor((centres[:, 2] - z0) / v).astype(int)
        for dy in range(-span, span + 1):
            for dz in range(-span, span + 1):
                iy, iz = cy + dy, cz + dz
                ok = (iy >= 0) & (iy < g.shape[1]) & (iz >= 0) & (iz < g.shape[2])
                ok &= np.abs(centres[:, 1] - (y0 + (iy + 0.5) * v)) < reach
                ok &= np.abs(centres[:, 2] - (z0 + (iz + 0.5) * v)) < reach
                u = np.where(ok, upper[np.clip(iy, 0, g.shape[1] - 1), np.clip(iz, 0, g.shape[2] - 1)], -np.inf)
                out |= centres[:, 0] - half_c + 1e-3 * h < u
        return out

    active = np.flatnonzero(np.asarray(m.label) >= 0)
    hit = [int(j) for j in active if j != slot and meets(slot_points(belief, int(j), vols[j]), h).any()]
    met = meets(ws.centres_np()[net], ws.voxel_m / 2)
    if not met.any():
        return hit, 0, ""
    fg = belief.config.fine_workspace
    idx = np.argwhere(net)[met][:, None, :] * 2 + CHILDREN[None]  # (K, 8, 3) the met voxels' fine voxels
    fine = fine_hidden(belief, net, floor_band_m)[idx[..., 0], idx[..., 1], idx[..., 2]]
    centres = np.asarray(fg.origin_m) + (idx + 0.5) * fg.voxel_m
    fine_met = meets(centres.reshape(-1, 3), fg.voxel_m / 2).reshape(-1, 8)
    return hit, int((fine & fine_met).any(axis=1).sum()), ""


def hits_by_cubes(belief: Belief, slot: int, lift_m: float, vols, net, floor_band_m: float = 0.0):
    """(objects met, swept cubes meeting never-observed-free space, "") cube by cube (any grid pose): the lifted
    volume's voxels swept as cubes in steps of half a voxel along -x until out of the shelf, each looked up at its
    8 corners (no own-space exemption), never-observed-free space refined as :func:`hidden_cubes`."""
    m = belief.models
    v = m.grid.voxel_m
    half = v / 2
    pts = slot_points(belief, slot, vols[slot])
    pulls = np.arange(half, float(pts[:, 0].max() + half) + half, half)
    if len(pulls) == 0:  # already out of the shelf
        return [], 0, ""
    lifted = pts + [0.0, 0.0, lift_m]
    swept = np.concatenate([lifted - [dx, 0.0, 0.0] for dx in pulls])  # (M, 3) centres of the pulled cubes
    corners = swept[:, None, :] + half * _CORNERS[None] * (1 - 1e-3)  # corners a hair inside (float32 poses)
    active = np.flatnonzero(np.asarray(m.label) >= 0)
    hit = [int(j) for j in active if j != slot and meets_cubes(belief, int(j), vols[j], corners)]
    return hit, int(hidden_cubes(belief, net, corners, floor_band_m).sum()), ""
