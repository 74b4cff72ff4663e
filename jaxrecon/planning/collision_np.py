"""The single-configuration float64 numpy path of the belief checker (``BeliefCollisionChecker.is_free_fast``).

It decides the same tests as the batched JAX ``check`` (see :mod:`jaxrecon.planning.collision`), each made
more conservative by ``FAST_SLACK_M`` (10 um, far above float32's rounding at shelf scale) so that it never
calls free what ``check`` calls colliding. Metres throughout; voxel indices are continuous centre indices as
in :func:`distance.lower_bound`.

Each distance-field test runs in up to four stages, each a lower bound of the next:

1. For every sample the nearest voxel centre ``c`` (within half a voxel per axis of the sample when the
   sample is inside the grid): ``D(c) >= clear + FAST_SLACK_M + v (sqrt(3) / 2 + 1e-3)`` proves
   ``lower_bound >= clear + FAST_SLACK_M`` (``check`` takes the best of 8 centres, ``c`` among them).
2. For the samples stage 1 leaves: the exact nearest-centre bound ``D(c) - v |u - c|``.
3. For those stage 2 leaves: the exact 8-centre bound of :func:`distance.lower_bound` (float64).
4. For those stage 3 leaves (robot samples): the exact distance to the marked cubes (:class:`ExactCubes`), as
   ``check`` refines the kernel's bound.

The held object's voxels against the shelf boxes and the robot's segments are first tested as one
bounding sphere (distances to boxes and segments are 1-Lipschitz), then voxel by voxel.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxrecon.env import ShapeError
from jaxrecon.planning import distance

#: Extra clearance of ``is_free_fast`` over ``check``, metres.
FAST_SLACK_M = 1e-5
#: Stage 1's bound on the distance from a sample to its nearest voxel centre, voxels (sqrt(3) / 2 plus a hair).
_NEAREST_VOXELS = math.sqrt(3) / 2 + 1e-3


@dataclasses.dataclass(frozen=True)
class NpField:
    """A :class:`distance.DistanceField` in float64 numpy.

    Attributes:
      flat: (X * Y * Z,) distances from the voxel centres, metres.
      origin: (3,) the padded grid's origin, metres.
      voxel_m: voxel edge, metres.
      shape: (3,) int, the padded grid's shape.
    """

    flat: np.ndarray
    origin: np.ndarray
    voxel_m: float
    shape: np.ndarray

    @classmethod
    def of(cls, field: distance.DistanceField) -> NpField:
        g = field.grid
        return cls(
            np.asarray(field.dist_m, np.float64).reshape(-1),
            np.asarray(g.origin_m, np.float64),
            float(g.voxel_m),
            np.asarray(g.shape, np.int64),
        )

    @property
    def strides(self) -> np.ndarray:
        """(3,) int, the flat index step per axis."""
        return np.array([self.shape[1] * self.shape[2], self.shape[2], 1], np.int64)

    def nearest_lin(self, w: np.ndarray) -> np.ndarray:
        """(N,) flat index of the nearest voxel centre (clamped into the grid) of points ``w`` (N, 3) given as
        ``(p - origin) / voxel_m``."""
        idx = np.clip(w, 0.0, self.shape - 0.5).astype(np.int64)
        return idx @ self.strides

    def lower_bound(self, pts: np.ndarray, nearest: bool = False) -> np.ndarray:
        """(N,) :func:`distance.lower_bound` for points (N, 3), metres; its 'inside' box grown by a hair, so
        that it never returns +inf where the float32 JAX version is finite. ``nearest``: the bound from the
        nearest of the 8 centres only (cheaper, never larger)."""
        shape, v = self.shape, self.voxel_m
        us = (pts - self.origin) / v - 0.5  # (N, 3) continuous centre indices
        inside = np.all((us >= -0.5 - 1e-4) & (us <= shape - 0.5 + 1e-4), axis=1)
        strides = self.strides.astype(np.float64)
        if nearest:
            c = np.clip(np.floor(us + 0.5), 0, shape - 1)
            lin = (c @ strides).astype(np.int64)
            return np.where(inside, self.flat[lin] - v * np.sqrt(np.sum((us - c) ** 2, axis=1)), np.inf)
        ids = np.floor(us)[:, :, None] + (0.0, 1.0)  # (N, 3, 2) the two centres around each coordinate
        np.clip(ids, 0, (shape - 1)[:, None], out=ids)
        sq = (us[:, :, None] - ids) ** 2
        lin = ids * strides[:, None]
        L = lin[:, 0, :, None, None] + lin[:, 1, None, :, None] + lin[:, 2, None, None, :]  # (N, 2, 2, 2)
        S = sq[:, 0, :, None, None] + sq[:, 1, None, :, None] + sq[:, 2, None, None, :]
        best = np.max((self.flat[L.astype(np.int64)] - v * np.sqrt(S)).reshape(len(pts), 8), axis=1)
        return np.where(inside, best, np.inf)

    def any_closer(self, pts: np.ndarray, clear: np.ndarray, exact: ExactCubes | None = None) -> bool:
        """Whether any point (N, 3) may be closer than ``clear`` (N,) in ``check``: stages 2 and 3 (with the
        slack) of the module docs, then (with ``exact``, the field's own cubes) stage 4 for the points left."""
        near = self.lower_bound(pts, nearest=True) - FAST_SLACK_M < clear
        if not np.any(near):
            return False
        bound = self.lower_bound(pts[near])
        unsure = bound - FAST_SLACK_M < clear[near]
        if exact is None or not unsure.any():
            return bool(unsure.any())
        p, c = pts[near][unsure], clear[near][unsure]
        return exact.any_closer(p, c + FAST_SLACK_M, order=np.argsort(bound[unsure] - c))


class ExactCubes:
    """Exact distance tests from points to the union of the voxel cubes marked in a bool mask (stage 4 of the
    module docs): the set a :class:`distance.DistanceField` bounds from below, so a point this calls farther than
    a clearance is truly that far from every marked cube (float64; the cubes are closed).

    Args:
      mask: (X, Y, Z) bool, the marked voxels of the grid (unpadded).
      origin: (3,) the grid's low corner, metres; ``voxel_m``: its voxel edge, metres.
      boxes: optional ((X, Y, Z, 3) lows, highs), metres: a marked cube stands for the box ``[low, high]`` instead
        of itself (``obstacle_boxes.cube_boxes``: the part of the cube its obstacles may fill; an empty box, low
        above high, holds nothing). The field's cubes must contain the boxes for its bound to stay a lower one.
    """

    def __init__(self, mask: np.ndarray, origin, voxel_m: float, boxes=None):
        self.mask = np.asarray(mask, bool)
        if self.mask.ndim != 3:
            raise ShapeError(f"mask: expected an (X, Y, Z) bool array, got shape {self.mask.shape}")
        self.origin = np.asarray(origin, np.float64).reshape(3)
        self.voxel_m = float(voxel_m)
        self._hi = np.asarray(self.mask.shape) - 1
        self._box_lo = self._box_hi = None
        if boxes is not None:
            lo, hi = (np.asarray(a, np.float64) for a in boxes)
            if lo.shape != self.mask.shape + (3,) or hi.shape != lo.shape:
                raise ShapeError(f"boxes: expected two {self.mask.shape + (3,)} arrays, got {lo.shape}, {hi.shape}")
            self._box_lo, self._box_hi = lo, hi

    def closer(self, p: np.ndarray, clear: float) -> bool:
        """Whether a marked cube lies at a distance below ``clear`` (metres) from the point ``p`` (3,) metres."""
        v = self.voxel_m
        lo = np.maximum(np.floor((p - clear - self.origin) / v).astype(np.int64), 0)
        hi = np.minimum(np.floor((p + clear - self.origin) / v).astype(np.int64), self._hi)
        if np.any(hi < lo):
            return False
        sub = self.mask[lo[0] : hi[0] + 1, lo[1] : hi[1] + 1, lo[2] : hi[2] + 1]
        if not sub.any():
            return False
        if self._box_lo is not None:  # per-cube boxes: the gap to each marked cube's box, axis by axis
            block = (slice(lo[0], hi[0] + 1), slice(lo[1], hi[1] + 1), slice(lo[2], hi[2] + 1))
            b_lo, b_hi = self._box_lo[block][sub], self._box_hi[block][sub]
            gap = np.maximum(np.maximum(b_lo - p, p - b_hi), 0.0)
            return bool(np.any(np.sum(gap * gap, axis=1) < clear * clear))
        g2 = []
        for a in range(3):  # per-axis gap from p to each cube, squared (the distance to a box is separable)
            c = self.origin[a] + (np.arange(lo[a], hi[a] + 1) + 0.5) * v
            g = np.maximum(np.abs(p[a] - c) - 0.5 * v, 0.0)
            g2.append(g * g)
        d2 = g2[0][:, None, None] + g2[1][None, :, None] + g2[2][None, None, :]
        return bool(np.any(sub & (d2 < clear * clear)))

    def any_closer(self, pts: np.ndarray, clear: np.ndarray, order=None) -> bool:
        """Whether any point (N, 3) lies closer than its ``clear`` (N,) to a marked cube (tested in ``order``,
        default as given; the first hit ends the test)."""
        for k in range(len(pts)) if order is None else order:
            if self.closer(pts[k], float(clear[k])):
                return True
        return False

    def hits(self, pts: np.ndarray, clear: np.ndarray) -> np.ndarray:
        """(N,) bool: each point (N, 3) lies closer than its ``clear`` (N,) to a marked cube."""
        return np.array([self.closer(pts[k], float(clear[k])) for k in range(len(pts))], bool)


#: The held object's voxels are grouped in blocks of this many field voxels per axis (:class:`HeldObject`).
HELD_BLOCK = 4


def held_field_cap_m(clear: float, voxel_m: float, block: int = HELD_BLOCK) -> float:
    """The cap (metres) from which the held object's field loses no test: the 8-centre bound of ``check``
    (``D(c) - |p - c|`` with ``|p - c|`` up to the cell diagonal ``sqrt(3) v``) and :class:`HeldObject`'s block
    test (``D(g) - |c - g| < clear + slack + 2 v sqrt(3)/2 + radius``, a block's radius at most its diagonal
    ``sqrt(3) block v``) see the same values below it as with an uncapped field. (A capped field's values are
    still lower bounds: a smaller cap is never unsafe, only coarser.)

    Args:
      clear: the held voxels' clearance, metres.
      voxel_m: the field's voxel edge, metres.
      block: the block edge, voxels.
    """
    v = float(voxel_m)
    return float(clear) + FAST_SLACK_M + v * (3 * _NEAREST_VOXELS + math.sqrt(3) * (block + 1)) + 1e-4


class RobotSamples:
    """The robot's capsule samples against two distance fields on one grid, one configuration at a time.

    Args:
      fields: the fields of the samples outside and inside the cup zone (same grid).
      geom_ids: (G,) MuJoCo ids of the robot geoms; ``ngeom``: the model's geom count.
      samples: for the samples outside and inside the cup zone, (z (S,) offset along the geom's local z
        axis in metres, geom (S,) index into ``geom_ids``, clear (S,) the clearance in metres).
      exact: optional (full, zone) :class:`ExactCubes` of the two fields' cubes: stage 4 for the samples that
        stage 3 leaves (as ``check`` does).
      tcp_points: optional (points (C, 3) in the tcp frame, metres; clearances (C,), metres): samples rigid with
        the tcp (the cup), checked with the cup zone's field.
    """

    def __init__(
        self, fields: tuple[NpField, NpField], geom_ids: np.ndarray, ngeom: int, samples, exact=None, tcp_points=None
    ):
        full, zone = fields
        self.exact = (None, None) if exact is None else tuple(exact)
        self.tcp_points = None if tcp_points is None else tuple(np.asarray(a, np.float64) for a in tcp_points)
        if full.origin.tolist() != zone.origin.tolist() or full.shape.tolist() != zone.shape.tolist():
            raise ShapeError("fields: the full and cup-zone fields must share one grid")
        self.fields = fields
        v = full.voxel_m
        z = np.concatenate([np.asarray(s[0], np.float64) for s in samples])
        geom = np.concatenate([np.asarray(s[1], np.int64) for s in samples])
        self.clear = np.concatenate([np.asarray(s[2], np.float64) for s in samples])
        self.which = np.concatenate([np.full(len(s[0]), k) for k, s in enumerate(samples)])
        n = len(z)
        # (p - origin) / v = S_pos @ geom_xpos + S_axis @ z-axes - origin / v, one row per sample.
        self._s_pos = np.zeros((n, ngeom))
        self._s_pos[np.arange(n), geom_ids[geom]] = 1.0 / v
        self._s_axis = np.zeros((n, ngeom))
        self._s_axis[np.arange(n), geom_ids[geom]] = z / v
        self._offset = full.origin / v
        self._flat = np.concatenate([full.flat, zone.flat])
        self._lin_offset = np.where(self.which == 0, 0, len(full.flat))
        self._thr = self.clear + FAST_SLACK_M + v * _NEAREST_VOXELS
        self._strides = full.strides
        self._shape_hi = full.shape - 0.5

    def hits(self, geom_xpos: np.ndarray, geom_xmat: np.ndarray, T_tcp: np.ndarray | None = None) -> bool:
        """Whether ``check`` may find a belief hit, from MuJoCo's ``geom_xpos`` (ngeom, 3) and ``geom_xmat``
        (ngeom, 9) of the configuration (and its tcp pose (4, 4), needed with ``tcp_points``)."""
        if self.tcp_points is not None:
            if T_tcp is None:
                raise ShapeError("T_tcp: required with tcp_points")
            pts, clear = self.tcp_points
            zone = self.fields[1]
            if zone.any_closer(pts @ T_tcp[:3, :3].T + T_tcp[:3, 3], clear, self.exact[1]):
                return True
        w = self._s_pos @ geom_xpos
        w += self._s_axis @ geom_xmat[:, 2::3]
        w -= self._offset
        idx = np.clip(w, 0.0, self._shape_hi).astype(np.int64)
        unsure = self._flat[idx @ self._strides + self._lin_offset] < self._thr  # not cleared by stage 1
        if not unsure.any():
            return False
        v = self.fields[0].voxel_m
        for k, field in enumerate(self.fields):
            sel = unsure & (self.which == k)
            if sel.any() and field.any_closer(w[sel] * v + field.origin, self.clear[sel], self.exact[k]):
                return True
        return False


def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) distance from points ``p`` (N, 3) to segments ``a``-``b`` (M, 3 each), metres (the float64 twin
    of ``distance.segment_distance``)."""
    ab = b - a
    d = p[:, None, :] - a[None]  # (N, M, 3)
    t = np.clip(np.sum(d * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-12), 0.0, 1.0)
    return np.sqrt(np.sum((d - t[..., None] * ab) ** 2, axis=-1))


def box_distance(p: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N, K) distance from points ``p`` (N, 3) to axis-aligned boxes (K, 2, 3) (lo, hi corners), metres."""
    gap = np.maximum(np.maximum(boxes[None, :, 0] - p[:, None], p[:, None] - boxes[None, :, 1]), 0.0)
    return np.sqrt(np.sum(gap * gap, axis=-1))


class HeldObject:
    """The held object's voxels against the shelf boxes, a distance field and the robot segments, one
    configuration at a time (``collision._held_hits`` in float64, with ``FAST_SLACK_M``).

    The segments rigid with the tcp (``rigid``) keep their place relative to the held voxels: they are
    tested once here (``rigid_hit``). The voxels are grouped in blocks of ``block`` voxels per axis, each
    block a bounding sphere, tested first; only the voxels of the blocks that may be too close are tested.

    Args:
      pts_tcp: (N, 3) the held object's conservative voxel centres in the tcp frame, metres.
      clear: their clearance (half the voxel diagonal plus the margin), metres.
      field: the obstacles' field (its cap at least ``clear`` plus a voxel).
      boxes: (K, 2, 3) the shelf boxes' lo, hi corners, metres.
      seg_r: (G,) radius of each robot segment, metres (-inf: never checked, the cup).
      rigid: (G,) bool, the segments fixed in the tcp frame; ``seg_tcp``: (2, G, 3) their ends in the tcp
        frame, metres (read for the rigid segments only).
      cap_m: the field's cap, metres.
      exact: optional :class:`ExactCubes` of the field's cubes: stage 4 for the voxels stage 3 leaves.
    """

    def __init__(
        self,
        pts_tcp: np.ndarray,
        clear: float,
        field: NpField,
        boxes: np.ndarray,
        seg_r: np.ndarray,
        rigid: np.ndarray,
        seg_tcp: np.ndarray,
        cap_m: float,
        block: int = HELD_BLOCK,
        exact: ExactCubes | None = None,
    ):
        self.exact = exact
        pts = np.asarray(pts_tcp, np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ShapeError(f"pts_tcp: expected shape (N, 3), got {pts.shape}")
        seg_r, rigid = np.asarray(seg_r, np.float64), np.asarray(rigid, bool)
        if rigid.shape != seg_r.shape or np.shape(seg_tcp) != (2, len(seg_r), 3):
            raise ShapeError(f"rigid, seg_tcp: expected shapes ({len(seg_r)},), (2, {len(seg_r)}, 3)")
        self.clear, self.field = float(clear), field
        self.boxes = np.asarray(boxes, np.float64).reshape(-1, 2, 3)
        checked = np.isfinite(seg_r)
        self.seg_sel = np.flatnonzero(checked & ~rigid)
        self.seg_r = seg_r[self.seg_sel]
        fixed = np.flatnonzero(checked & rigid)
        self.rigid_hit = bool(
            len(pts)
            and len(fixed)
            and np.any(
                segment_distance(pts, seg_tcp[0, fixed], seg_tcp[1, fixed]) - FAST_SLACK_M < seg_r[fixed] + self.clear
            )
        )
        v = field.voxel_m
        # Blocks: the voxels sorted by block; the block of each voxel, each block's centre and radius.
        _, inv = np.unique(np.floor(pts / (block * v)), axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        order = np.argsort(inv, kind="stable")
        self.pts_tcp, self.block_of = pts[order], inv[order]
        nb = int(inv.max()) + 1 if len(pts) else 0
        counts = np.bincount(self.block_of, minlength=nb)
        self.centres = np.stack([np.bincount(self.block_of, self.pts_tcp[:, k], nb) for k in range(3)], 1)
        self.centres /= np.maximum(counts, 1)[:, None]
        self.radii = np.zeros(nb)
        np.maximum.at(self.radii, self.block_of, np.linalg.norm(self.pts_tcp - self.centres[self.block_of], axis=1))
        self._thr = self.clear + FAST_SLACK_M + v * _NEAREST_VOXELS
        # A block is clear of the field's set if D(g) - |c - g| >= clear + slack + radius + 2 v sqrt(3)/2 at the
        # centre g nearest (in the grid) to its centre c: every voxel's nearest centre then keeps the bound.
        self._block_thr = self.clear + FAST_SLACK_M + 2 * v * _NEAREST_VOXELS + self.radii
        self._blocks_vs_field = cap_m - v * _NEAREST_VOXELS >= self._thr

    def hits(self, T_tcp: np.ndarray, seg_a: np.ndarray, seg_b: np.ndarray) -> bool:
        """Whether ``check`` may find a held hit, given the tcp pose (4, 4) and the robot segments (G, 3 each)
        of the configuration (world frame, metres)."""
        if len(self.pts_tcp) == 0:
            return False
        if self.rigid_hit:
            return True
        R, t = T_tcp[:3, :3], T_tcp[:3, 3]
        c = self.centres @ R.T + t
        gate = self.radii + self.clear + FAST_SLACK_M  # (blocks,) a block's clearance
        near_box = box_distance(c, self.boxes) < gate[:, None]
        a, b = seg_a[self.seg_sel], seg_b[self.seg_sel]
        near_seg = segment_distance(c, a, b) < gate[:, None] + self.seg_r
        f = self.field
        w = (c - f.origin) / f.voxel_m
        lin = f.nearest_lin(w)
        g = (np.clip(w, 0.0, f.shape - 0.5).astype(np.int64) + 0.5) * f.voxel_m + f.origin  # those centres
        r = self.radii[:, None] / f.voxel_m + 1e-3  # a block wholly beyond the padded grid meets nothing there
        near_field = ~np.any((w + r < 0) | (w - r > f.shape), axis=1)
        if self._blocks_vs_field:
            near_field &= f.flat[lin] - np.linalg.norm(c - g, axis=1) < self._block_thr
        near_any = near_box.any(1) | near_seg.any(1) | near_field
        if not near_any.any():
            return False
        sel = near_any[self.block_of]
        p = self.pts_tcp[sel] @ R.T + t
        boxes = near_box.any(0)
        if boxes.any() and np.any(box_distance(p, self.boxes[boxes]) - FAST_SLACK_M < self.clear):
            return True
        segs = near_seg.any(0)
        if segs.any():
            d = segment_distance(p, a[segs], b[segs]) - FAST_SLACK_M
            if np.any(d < self.seg_r[segs] + self.clear):
                return True
        p = p[near_field[self.block_of[sel]]]
        unsure = f.flat[f.nearest_lin((p - f.origin) / f.voxel_m)] < self._thr
        return bool(unsure.any() and f.any_closer(p[unsure], np.full(int(unsure.sum()), self.clear), self.exact))
