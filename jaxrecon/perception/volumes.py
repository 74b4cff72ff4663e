"""Object volumes and occlusion spaces from the belief.

* Conservative volume of an object: the voxels of its grid that are occupied or never observed
  (``weight == 0`` or ``tsdf <= 0``): whatever the robot has not seen to be empty.
* Optimistic volume: the voxels observed on or just behind its surface (``weight > 0`` and
  ``tsdf <= 0``).
* Direct occlusion space of an object (paper section 4): the workspace voxels never observed free
  that lie behind the object's own pixels in the latest frame.
* Remaining occluded volume: the workspace voxels never observed free, less those inside the
  conservative volumes of reconstructed objects (their insides are known, not hidden).

Object volumes live on the object grids; :func:`in_workspace` (:mod:`jaxrecon.perception.resample`) resamples
them onto the workspace grid so that a workspace voxel is marked if its cube may meet a marked object voxel.
"""

from __future__ import annotations

import dataclasses
import math
import weakref

import jax
import jax.numpy as jnp
import numpy as np

from jaxrecon.perception import convexity, memo, order
from jaxrecon.perception.belief import Belief
from jaxrecon.perception.resample import ALIGNED_TOL, COVER_SLACK_M, in_workspace  # noqa: F401 (public here)
from jaxrecon.perception.tsdf import ObjectModels


@jax.jit
def conservative(models: ObjectModels) -> jax.Array:
    """(B, X, Y, Z) bool: occupied or never observed, on active slots' grids."""
    active = (models.label >= 0)[:, None, None, None]
    return active & ((models.weight == 0) | (models.tsdf <= 0))


@jax.jit
def conservative_in_shelf(belief: Belief) -> jax.Array:
    """(B, X, Y, Z) bool: :func:`conservative`, cut to the workspace (the shelf interior) for the objects
    that were never moved: an object standing where it was first seen lies inside the shelf."""
    models, ws = belief.models, belief.config.workspace
    centres = models.grid.centres()
    R, t = models.T_world_grid[:, :3, :3], models.T_world_grid[:, :3, 3]
    world = jnp.einsum("bij,xyzj->bxyzi", R, centres) + t[:, None, None, None, :]
    lo = jnp.asarray(ws.origin_m, jnp.float32) - 0.5 * models.grid.voxel_m
    hi = jnp.asarray(ws.high_m, jnp.float32) + 0.5 * models.grid.voxel_m
    inside = jnp.all((world >= lo) & (world <= hi), axis=-1)
    return conservative(models) & (inside | belief.moved[:, None, None, None])


@jax.jit
def optimistic(models: ObjectModels) -> jax.Array:
    """(B, X, Y, Z) bool: observed on or behind the surface, on active slots' grids."""
    active = (models.label >= 0)[:, None, None, None]
    return active & (models.weight > 0) & (models.tsdf <= 0)


@jax.jit
def direct_occlusion(belief: Belief) -> jax.Array:
    """(n_max, X, Y, Z) bool: each object's direct occlusion space, net-occluded workspace voxels
    behind its pixels in the latest frame."""
    slots = jnp.arange(belief.config.n_max, dtype=jnp.int32)[:, None, None, None]
    return belief.net_occluded[None] & (belief.occluder[None] == slots)


@jax.jit
def direct_occlusion_m3(belief: Belief) -> jax.Array:
    """(n_max,) float32 volume of each object's direct occlusion space, cubic metres."""
    n = belief.config.n_max
    slot = jnp.where(belief.net_occluded & (belief.occluder >= 0), belief.occluder, n).ravel()
    counts = jnp.zeros(n + 1, jnp.int32).at[slot].add(1)[:n]
    return counts.astype(jnp.float32) * jnp.float32(belief.config.workspace.voxel_volume_m3)


@jax.jit
def remaining_occluded(belief: Belief) -> jax.Array:
    """(X, Y, Z) bool: never observed free, and not inside a reconstructed object's conservative volume."""
    known = in_workspace(belief.models, conservative_in_shelf(belief), belief.config.workspace, exact=False)
    known = jnp.any(known & belief.status.reconstructed[:, None, None, None], axis=0)
    return belief.net_occluded & ~known


def remaining_occluded_m3(belief: Belief) -> float:
    """The workspace's remaining occluded volume, cubic metres."""
    n = int(jnp.count_nonzero(remaining_occluded(belief)))
    return n * belief.config.workspace.voxel_volume_m3


def floor_cleared(net_occluded, min_height_m: float, voxel_m: float):
    """(X, Y, Z) bool: ``net_occluded`` with its floor band cleared where the space above it was seen free.

    ASSUMPTION (a planning prior, not an observation): every object stands on the floor with vertical sides
    near it (upright boxes and cylinders) and is taller than ``min_height_m`` plus one voxel. Then an object in
    a column's floor band (the voxels wholly below ``min_height_m``) also fills that column's voxel just above
    the band, so where that voxel is not net-occluded the band holds no object. It removes the thin layer of
    floor-level voxels that one view at a grazing angle never observes free. ``min_height_m`` 0 changes nothing.

    Args:
      net_occluded: (X, Y, Z) bool workspace mask, never observed free; z index 0 on the floor.
      min_height_m: height of the band, metres (whole voxels, rounded down).
      voxel_m: the workspace voxel edge, metres.

    Returns a jax array for a traced ``net_occluded``, else a numpy array (eager jax ops cost more than the work).
    """
    xp = jnp if isinstance(net_occluded, jax.core.Tracer) else np
    net = xp.asarray(net_occluded)
    k = int(math.floor(min_height_m / voxel_m + 1e-9))
    if k <= 0 or k >= net.shape[2]:
        return net
    seen_above = ~net[:, :, k]
    band = xp.arange(net.shape[2]) < k
    return net & ~(band[None, None, :] & seen_above[:, :, None])


def hideable_occluded(belief: Belief, floor_band_m: float = 0.0, shell_m: float = 0.01) -> jax.Array:
    """(X, Y, Z) bool: the remaining occlusion (:func:`remaining_occluded`) that could still hide an object.

    Removed from it: the floor band under space seen free (:func:`floor_cleared`, an assumption) and a shell of
    ``shell_m`` along the workspace's six faces (floor, walls, top board, opening). Voxels next to a surface are
    often never observed free (depth at a grazing angle), but an object at least ``2 * shell_m`` thick that
    reached into the shell would also fill unseen voxels outside it: an empty result means no object is hidden.
    """
    ws = belief.config.workspace
    net = floor_cleared(belief.net_occluded, floor_band_m, ws.voxel_m)
    rem = remaining_occluded(dataclasses.replace(belief, net_occluded=net))
    k = max(0, int(math.ceil(shell_m / ws.voxel_m - 1e-9)))
    if k == 0:
        return rem
    X, Y, Z = rem.shape
    inner = jnp.zeros(rem.shape, bool).at[k : X - k, k : Y - k, k : Z - k].set(True)
    return rem & inner


def hideable_occluded_m3(belief: Belief, floor_band_m: float = 0.0, shell_m: float = 0.01) -> float:
    """Volume of :func:`hideable_occluded`, m^3."""
    v = belief.config.workspace.voxel_m
    return float(jnp.count_nonzero(hideable_occluded(belief, floor_band_m, shell_m))) * v**3


def hideable_parts_m3(belief: Belief, floor_band_m: float = 0.0, shell_m: float = 0.01) -> np.ndarray:
    """(K,) float64 volumes of the connected parts of :func:`hideable_occluded` (26-connected voxels), largest
    first, m^3 (empty: nothing hidden). An object's interior (the voxels wholly inside it, never observed free) is
    connected, so it lies in one part: no part larger than a volume means no object of a larger interior is
    hidden, however much occlusion is left in all."""
    from scipy import ndimage

    mask = np.asarray(hideable_occluded(belief, floor_band_m, shell_m))
    labels, n = ndimage.label(mask, structure=np.ones((3, 3, 3), bool))
    counts = np.bincount(labels.ravel(), minlength=n + 1)[1:]
    return np.sort(counts)[::-1].astype(np.float64) * belief.config.workspace.voxel_m**3


@jax.jit
def surface_evidence(models: ObjectModels) -> jax.Array:
    """(B, X, Y, Z) bool: observed voxels within one truncation distance of an observed surface (``tsdf < 1``),
    on active slots' grids: the optimistic voxels and the positive band in front of the surface. With a one-voxel
    truncation a surface can show only as that band (a voxel centre a hair in front of it), never as
    ``tsdf <= 0``."""
    active = (models.label >= 0)[:, None, None, None]
    return active & (models.weight > 0) & (models.tsdf < 1.0)


def behind_observed(belief: Belief, slot: int, evidence: np.ndarray | None = None) -> np.ndarray:
    """(X, Y, Z) bool grid mask of where ``slot``'s object can be under the paper's extraction condition.

    ASSUMPTION (the paper's appendix: objects are convex and lie in the sweep of their visible surface along
    -x): every point of the object has an observed surface point of it in front, along -x. So a grid voxel can
    hold part of the object only if its (y, z) row (grown by one voxel in y and z) holds observed surface
    evidence (:func:`surface_evidence`) at or in front of it, with one voxel of slack at the front. The cut
    removes the unseen voxels of the object's grid that only other objects' shadows hide (its grid is wider
    than the object).

    The mask lives in the grid frame, which is world-aligned when the slot is created (grid x is the world's x
    of the first view) and moves rigidly with the object; observations only add evidence. So the mask stays
    valid after the object is moved or turned.

    ``evidence``: optional (B, X, Y, Z) bool ``surface_evidence(belief.models)`` already computed (e.g. once for
    every slot of one belief); computed here if None."""
    if evidence is None:
        evidence = np.asarray(surface_evidence(belief.models))
    near = evidence[slot]
    return np.arange(near.shape[0])[:, None, None] >= _front_index(near, slack=1)[None]


def _front_index(evidence: np.ndarray, slack: int) -> np.ndarray:
    """(Y, Z) int: per grid row, ``slack`` voxels in front of its first ``evidence`` voxel (rows grown by one in y
    and z); X for rows without evidence."""
    grown = evidence.copy()
    for axis in (1, 2):
        grown |= np.roll(evidence, 1, axis) | np.roll(evidence, -1, axis)  # wrap-around only adds (keeps more)
    return np.where(grown.any(axis=0), np.argmax(grown, axis=0) - slack, evidence.shape[0])


def observed_front_index(belief: Belief, slot: int) -> np.ndarray | None:
    """(Y, Z) int grid x index of each row's observed front (X: none), or None when the slot's grid is not
    axis-aligned with the world: the first voxel of surface evidence (:func:`surface_evidence`) in the row's
    column (the rows of its y at every height, grown by one row in y). Behind its low face, a point of the row
    that is object has object all the way to it.

    ASSUMPTION (the paper's, as :mod:`convexity`): objects are upright prisms or cylinders, so the object's
    front at a given y is the same at every height, and evidence seen at one height bounds the front of every
    row of that column. One view shows a flank at a grazing angle only at some heights (a pixel there covers
    about a voxel), and a row left without a front would count the object's own space in front of itself."""
    T = np.asarray(belief.models.T_world_grid, np.float64)[slot]
    if not np.allclose(T[:3, :3], np.eye(3), atol=1e-6):
        return None
    return column_front_index(np.asarray(surface_evidence(belief.models))[slot])


def column_front_index(evidence: np.ndarray) -> np.ndarray:
    """(Y, Z) int: per grid row (y, z), the first x index at which ``evidence`` (X, Y, Z bool) holds in rows
    y - 1, y, y + 1 at any height (no wrap-around at the grid's edges); X where none does. Equal for every z."""
    cols = evidence.any(axis=2)  # (X, Y)
    grown = cols.copy()
    grown[:, 1:] |= cols[:, :-1]
    grown[:, :-1] |= cols[:, 1:]
    first = np.where(grown.any(axis=0), np.argmax(grown, axis=0), evidence.shape[0])  # (Y,)
    return np.repeat(first[:, None], evidence.shape[2], axis=1)


#: How many recent results :func:`plausible_volumes` and :func:`plausible_in_workspace` keep each (an
#: (n_max, X, Y, Z) bool array each, 1 MB by default).
PLAUSIBLE_CACHE_SIZE = 2


def _cache_key(belief: Belief) -> tuple[int, ...] | None:
    """The ids of the belief's leaves, or None (not cacheable) if one is not an immutable concrete jax array
    (e.g. a numpy array, which could be changed in place, or a tracer)."""
    leaves = jax.tree_util.tree_leaves(belief)
    if not all(isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer) for x in leaves):
        return None
    return tuple(map(id, leaves))


class _IdentityCache:
    """The latest results of a function of one belief, matched by identity (see :func:`plausible_volumes`).

    Entries are (weak reference to the belief, ids of its leaves, read-only result), most recent last."""

    def __init__(self):
        self._entries: list[tuple[weakref.ref, tuple[int, ...], np.ndarray]] = []

    def get(self, belief: Belief, compute) -> np.ndarray:
        """A fresh writable copy of ``compute(belief)``, from the cache when ``belief`` is a cached object."""
        key = _cache_key(belief)
        if key is not None:
            for ref, ids, value in self._entries:
                if ref() is belief and ids == key:
                    return value.copy()
        value = np.asarray(compute(belief))
        if key is not None and PLAUSIBLE_CACHE_SIZE > 0:
            cached = value.copy()
            cached.flags.writeable = False
            live = [e for e in self._entries if e[0]() is not None]  # drop the entries of gone beliefs
            live.append((weakref.ref(belief), key, cached))
            self._entries[:] = live[-PLAUSIBLE_CACHE_SIZE:]
        return value

    def __len__(self) -> int:
        return len(self._entries)


_plausible_cache = _IdentityCache()
_plausible_ws_cache = {True: _IdentityCache(), False: _IdentityCache()}


def plausible_volumes(belief: Belief) -> np.ndarray:
    """(n_max, X, Y, Z) grid masks: each revealed or reconstructed object's conservative volume (in the shelf)
    cut to :func:`behind_observed` (moved or not: the cut lives in the grid frame); the others' (partly seen)
    conservative volumes less the voxels another object was observed to fill (:func:`_minus_observed_others`).

    Cached by identity (the planner asks for the same belief many times): a call with the very same belief
    object (``is``) as one of the last :data:`PLAUSIBLE_CACHE_SIZE` calls returns a copy of that result. A belief
    is frozen and its jax-array leaves are immutable, so its volumes cannot change; beliefs with another kind of
    leaf (numpy arrays) are not cached. The cache holds beliefs by weak reference and matches only a live
    reference to the same object with the same leaves, so a new belief never gets an old result (even at a
    recycled ``id``) and at most :data:`PLAUSIBLE_CACHE_SIZE` results are kept. Every call returns a fresh,
    writable array that the caller may change freely."""
    return _plausible_cache.get(belief, _plausible_volumes)


def plausible_in_workspace(belief: Belief, exact: bool = True) -> np.ndarray:
    """(n_max, Xw, Yw, Zw) bool: :func:`plausible_volumes` resampled onto the workspace so as to cover it
    (:func:`in_workspace` with ``cover=True`` and ``exact``); slots without a volume are all False. Cached by
    identity as :func:`plausible_volumes` is; every call returns a fresh writable array."""
    exact = bool(exact)
    return _plausible_ws_cache[exact].get(belief, lambda b: _plausible_in_workspace(b, exact))


def _plausible_in_workspace(belief: Belief, exact: bool = True) -> np.ndarray:
    """:func:`plausible_in_workspace` computed afresh."""
    return cover_slots(belief, plausible_volumes(belief), exact)


#: How many slots' workspace covers :func:`cover_slots` keeps (72 KB each for the default workspace).
COVER_CACHE_SIZE = 128
_cover_cache = memo.ContentCache(COVER_CACHE_SIZE)


def cover_slots(belief: Belief, masks, exact: bool = True) -> np.ndarray:
    """(n_max, Xw, Yw, Zw) bool: grid ``masks`` (n_max, X, Y, Z) resampled onto the workspace so as to cover them
    (:func:`in_workspace` with ``cover=True`` and ``exact``); only the slots with a marked voxel are resampled
    (one compilation per count of such slots), the others all False. A slot's cover depends only on its mask and
    grid pose: the last :data:`COVER_CACHE_SIZE` are kept by content (:class:`memo.ContentCache`), and only the
    slots not found there are resampled."""
    cons = np.asarray(masks)
    ws = belief.config.workspace
    out = np.zeros((len(cons),) + ws.shape, bool)
    used = np.flatnonzero(cons.reshape(len(cons), -1).any(axis=1))
    if not len(used):
        return out
    m = belief.models
    T = np.asarray(m.T_world_grid)  # numpy: no eager gather
    keys, todo = {}, []
    for s in map(int, used):
        keys[s] = (m.grid, ws, bool(exact), memo.digest(cons[s], T[s]))
        if keys[s] in _cover_cache:
            out[s] = _cover_cache.get(keys[s], None)
        else:
            todo.append(s)
    if todo:
        sub = dataclasses.replace(m, T_world_grid=T[todo])
        out[todo] = np.asarray(in_workspace(sub, jnp.asarray(cons[todo]), ws, cover=True, exact=exact))
        for s in todo:
            _cover_cache.put(keys[s], out[s].copy())
    return out


def _plausible_volumes(belief: Belief) -> np.ndarray:
    """:func:`plausible_volumes` computed afresh."""
    cons = np.array(conservative_in_shelf(belief))
    codes = np.asarray(order.status_codes(belief.status))
    evidence = np.asarray(surface_evidence(belief.models))  # once for every slot
    for s in np.flatnonzero(codes >= order.REVEALED):
        cons[s] &= behind_observed(belief, int(s), evidence)
    active = np.asarray(belief.models.label) >= 0
    claimed = None
    for s in np.flatnonzero(active & (codes < order.REVEALED)):
        if claimed is None and cons[s].any():  # once, and only if a partly seen slot has voxels to clear
            claimed = _claimed(belief.models, evidence)
        if claimed is not None:
            _minus_observed_others(belief, cons, int(s), claimed)
    convexity_cut(belief, cons)
    return cons


def convexity_cut(belief: Belief, cons: np.ndarray) -> None:
    """Clear (in place) from ``cons`` (n_max, X, Y, Z) the grid columns that their object cannot reach
    (:func:`convexity.excluded_columns`; ASSUMPTION: upright convex objects on the floor that do not stack, the
    paper's; and ``PerceptionConfig.min_gap_m`` between never-moved pairs): for never-moved, unreconstructed slots
    from the workspace's free space; for reconstructed slots
    (moved or not) from their own grids' free voxels, whose never-observed back (sensing seldom shows the face
    away from the tool) would otherwise stay in the volume to the grid's edge. The own-grid cut is a fact about the
    object's shape in its grid frame (objects are rigid; the grid's z is their upright axis), so a carried grid,
    tilted within the IK's tolerance, is cut as if upright, without the other objects' footprints (whose poses
    relative to it then mean nothing). With ``PerceptionConfig.prism_objects`` False (general shapes), only the
    other objects' footprints cut never-moved slots, and reconstructed slots are not cut. Each slot's cut is kept
    by the content of every input it depends on (the last :data:`CUT_CACHE_SIZE`, :class:`memo.ContentCache`):
    most slots' inputs do not change between beliefs."""
    active = np.asarray(belief.models.label) >= 0
    codes = np.asarray(order.status_codes(belief.status))
    weight = np.asarray(belief.models.weight)
    fixed = active & ~np.asarray(belief.moved) & (codes < order.RECONSTRUCTED)
    # The own-grid cut rests on prisms (free voxels of an object's own grid lie outside its projection).
    own = active & (codes == order.RECONSTRUCTED) & belief.config.prism_objects
    todo = [int(s) for s in np.flatnonzero(fixed | own) if cons[s].any() and (fixed[s] or (weight[s] == 0).any())]
    if not todo:
        return
    cfg = belief.config
    free = ~np.asarray(belief.net_occluded)
    rays = None if cfg.free_camera is None else convexity.free_points(cfg.workspace, cfg.free_camera)
    if not cfg.prism_objects:  # general shapes: observed free space says nothing of a projection's extent
        free, rays = None, None
    models = jax.tree.map(np.asarray, belief.models)  # numpy leaves: many small reads below
    still = ~np.asarray(belief.moved)
    for s in todo:
        gaps = np.where(still & still[s], cfg.min_gap_m, 0.0)  # the scene's gap holds between never-moved pairs
        unseen = cons[s] & (weight[s] == 0) if own[s] else cons[s]  # a reconstructed slot: only its unseen part
        cols = unseen.any(axis=2)
        if not cols.any():
            continue
        m_s, upright = models, np.allclose(models.T_world_grid[s, :3, 2], [0, 0, 1], atol=1e-6)
        if own[s] and not upright:  # held, tilted within the IK's tolerance: the grid frame, upright, alone
            T = np.array(models.T_world_grid)
            T[s, :3, :3] = np.eye(3)
            m_s = dataclasses.replace(models, T_world_grid=T)
        w_s, t_s = m_s.weight[s], m_s.tsdf[s]
        key = (cfg, s, bool(own[s]), bool(upright), memo.digest(
            (w_s > 0) & (t_s <= 0), (w_s > 0) & (t_s > 0), m_s.T_world_grid, m_s.footprint_xy, m_s.footprint_h,
            m_s.label, m_s.seen_top_z[s], cols, np.zeros(0) if own[s] or free is None else free, gaps,
        ))  # every input of excluded_columns  # fmt: skip
        cut = _cut_cache.get(key, lambda: convexity.excluded_columns(
            m_s, s, None if own[s] else free, cfg.workspace, cfg.free_lateral_m, cfg.trunc_m, cols,
            use_others=upright, rays=None if own[s] else rays, gaps_m=gaps, use_free=cfg.prism_objects,
        ))  # fmt: skip
        cons[s] &= ~cut[:, :, None]


#: How many slots' convexity cuts :func:`convexity_cut` keeps by content (an (X, Y) bool array each).
CUT_CACHE_SIZE = 256
_cut_cache = memo.ContentCache(CUT_CACHE_SIZE)


#: Grid voxels behind a row's first surface evidence that :func:`_claimed` gives to its object: with a one-voxel
#: truncation the evidence lies at most a voxel in front of the surface, so these reach 6-12 mm into the object.
FRONT_CLAIM_VOXELS = 2


def _claimed(models: ObjectModels, evidence: np.ndarray | None = None) -> np.ndarray:
    """(B, X, Y, Z) bool: the voxels each slot was observed to fill: its optimistic voxels and, per grid row
    along x, the first surface-evidence voxel (:func:`surface_evidence`) and the :data:`FRONT_CLAIM_VOXELS`
    behind it. ASSUMPTION: objects are at least 2 cm deep (the benchmark's are at least 3 cm).
    ``evidence``: optional (B, X, Y, Z) bool ``surface_evidence(models)`` already computed."""
    opt = np.asarray(optimistic(models))
    ev = np.asarray(surface_evidence(models)) if evidence is None else evidence
    first = np.where(ev.any(axis=1), np.argmax(ev, axis=1), -10 * ev.shape[1])  # (B, Y, Z)
    x = np.arange(ev.shape[1])[None, :, None, None]
    return opt | ((x >= first[:, None]) & (x <= first[:, None] + FRONT_CLAIM_VOXELS))


def _minus_observed_others(belief: Belief, cons: np.ndarray, slot: int, claimed: np.ndarray | None = None) -> None:
    """Clear (in place) the voxels of ``cons[slot]`` whose centres fall in voxels another active slot was observed
    to fill (:func:`_claimed`). ASSUMPTION: objects do not overlap, and observed voxels lie within about one voxel
    of their object (:mod:`tsdf`; the benchmark's objects stand at least 1 cm apart). A partly seen object's
    never-observed grid otherwise spans the objects in front of it that hide it. ``claimed``: optional (B, X, Y, Z)
    bool ``_claimed(belief.models)`` already computed (it depends on the models only)."""
    m = belief.models
    g = m.grid
    ids = np.argwhere(cons[slot])
    if len(ids) == 0:
        return
    T = np.asarray(m.T_world_grid, np.float64)[slot]
    pts = (np.asarray(g.origin_m) + (ids + 0.5) * g.voxel_m) @ T[:3, :3].T + T[:3, 3]
    opt = _claimed(m) if claimed is None else claimed
    for k in np.flatnonzero(np.asarray(m.label) >= 0):
        if k == slot or not opt[k].any():
            continue
        Tk = np.asarray(m.T_world_grid, np.float64)[k]
        idx = np.floor(((pts - Tk[:3, 3]) @ Tk[:3, :3] - np.asarray(g.origin_m)) / g.voxel_m).astype(int)
        inside = np.all((idx >= 0) & (idx < np.asarray(g.shape)), axis=1)
        hit = np.zeros(len(pts), bool)
        j = idx[inside]
        hit[inside] = opt[k][j[:, 0], j[:, 1], j[:, 2]]
        cons[slot][tuple(ids[hit].T)] = False
