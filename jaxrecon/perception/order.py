"""Image-cue occlusion relations, per-object statuses and the occlusion dependency graph (ODG).

After arXiv 2205.11719 (section 5.1, Lemma 1 and the appendix on image cues): where two objects
meet in the image (4-adjacent pixels), the one with the smaller depth is taken to occlude the
other. Objects that nothing is in front of are the ODG's sinks, the ones that may be extracted
next; everything uncertain (the robot, pixels with no return, the image border, the shelf in
front, depth ties) keeps an object from being called fully revealed.

Conventions are those of :mod:`jaxrecon.env`: ``depth_m`` (H, W) float camera-z in metres with 0
for no return; ``seg`` (H, W) int labels, object ids ``0..n_max-1`` or ``SEG_ROBOT``,
``SEG_SHELF``, ``SEG_BACKGROUND``. Object ids index ``n_max`` static slots. The kernels are jitted
on fixed shapes; the public wrappers validate their inputs outside jit and raise
:class:`~jaxrecon.env.ShapeError` naming the argument.
"""

from __future__ import annotations

import dataclasses
import functools
import heapq
from typing import Iterable

import jax
import jax.numpy as jnp
import numpy as np

from jaxrecon.camera import Camera
from jaxrecon.env import SEG_BACKGROUND, SEG_ROBOT, SEG_SHELF, ShapeError

#: Depth margin of "in front", metres. Above the renderer's depth precision (about 1e-5 m at 1 m)
#: and ten times below the smallest depth jump seen where one object occludes another on the 90
#: paper instances (10.9 mm); smaller is more conservative (more pairs are ordered).
DEPTH_EPS_M = 1e-3
#: Shelf pixels at most this far above the floor's top count as its support surface, metres.
SUPPORT_TOL_M = 5e-4
HIDDEN, PARTIAL, REVEALED, RECONSTRUCTED = 0, 1, 2, 3
_OUT = -1000  # label of the padding outside the image
_LABELS = (SEG_BACKGROUND, SEG_ROBOT, SEG_SHELF)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class UncertaintyFlags:
    """Why objects cannot be called fully revealed from one frame; each field (n_max,) bool.

    Attributes:
      robot: the mask is 4-adjacent to a robot pixel.
      no_return: the mask holds or is 4-adjacent to a pixel with no return (depth 0 or background).
      border: the mask touches the image border.
      shelf: a 4-adjacent shelf pixel (not on the floor's support surface) is not clearly behind it.
      tie: a 4-adjacent pixel of another object lies within the depth margin (order undecided).
    """

    robot: jax.Array
    no_return: jax.Array
    border: jax.Array
    shelf: jax.Array
    tie: jax.Array

    def any(self) -> jax.Array:
        """(n_max,) bool: any flag set."""
        return self.robot | self.no_return | self.border | self.shelf | self.tie


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ObjectStatus:
    """What the robot knows about each object slot; each field (n_max,).

    Attributes:
      seen: bool, the object has shown a pixel in some frame.
      revealed: bool, in some frame it showed pixels, nothing in front of it and no uncertainty flag.
      reconstructed: bool, set by :func:`mark_reconstructed`.
      pixels: int32, its visible pixel count in the latest frame.
    """

    seen: jax.Array
    revealed: jax.Array
    reconstructed: jax.Array
    pixels: jax.Array

    @staticmethod
    def empty(n_max: int) -> "ObjectStatus":
        """Nothing seen yet, for ``n_max`` slots."""
        n = _check_n_max(n_max)
        false = jnp.zeros(n, dtype=bool)
        return ObjectStatus(seen=false, revealed=false, reconstructed=false, pixels=jnp.zeros(n, jnp.int32))

    @property
    def n_max(self) -> int:
        return int(self.pixels.shape[0])


class OcclusionCycleError(ValueError):
    """The occlusion graph has a cycle. ``cycle``: slots where each occludes the next (and the last the first)."""

    def __init__(self, cycle: list[int]):
        super().__init__(f"occlusion graph has a cycle: {' -> '.join(map(str, cycle + cycle[:1]))}")
        self.cycle = cycle


def _check_n_max(n_max) -> int:
    if isinstance(n_max, bool) or not isinstance(n_max, (int, np.integer)) or n_max < 1:
        raise ShapeError(f"n_max: expected a positive integer, got {n_max!r}")
    return int(n_max)


def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _check_frame(depth_m, seg, n_max, depth_eps_m) -> tuple[jax.Array, jax.Array, int, float]:
    n = _check_n_max(n_max)
    if not (isinstance(depth_eps_m, (int, float, np.floating)) and np.isfinite(depth_eps_m) and depth_eps_m >= 0):
        raise ShapeError(f"depth_eps_m: expected a finite margin >= 0 in metres, got {depth_eps_m!r}")
    depth, labels = (x if isinstance(x, jax.Array) else np.asarray(x) for x in (depth_m, seg))
    if depth.ndim != 2 or min(depth.shape) < 1:
        raise ShapeError(f"depth_m: expected a non-empty (H, W) image, got shape {depth.shape}")
    if labels.shape != depth.shape:
        raise ShapeError(f"seg: expected shape {depth.shape} (that of depth_m), got {labels.shape}")
    if not jnp.issubdtype(depth.dtype, jnp.floating):
        raise ShapeError(f"depth_m: expected a floating-point image, got dtype {depth.dtype}")
    if not jnp.issubdtype(labels.dtype, jnp.integer):
        raise ShapeError(f"seg: expected an integer label image, got dtype {labels.dtype}")
    if _concrete(depth):
        d = np.asarray(depth)
        if not np.all(np.isfinite(d)) or (d < 0).any():
            raise ShapeError("depth_m: expected finite depths >= 0 (0 marks no return)")
    if _concrete(labels):
        lab = np.asarray(labels)
        if (lab >= n).any():
            raise ShapeError(f"seg: label {int(lab.max())} does not fit n_max = {n} object slots")
        bad = (lab < 0) & ~np.isin(lab, _LABELS)
        if bad.any():
            raise ShapeError(f"seg: unknown negative label {int(lab[bad][0])} (known: {_LABELS})")
    return jnp.asarray(depth, jnp.float32), jnp.asarray(labels, jnp.int32), n, float(depth_eps_m)


def _check_vector(name: str, x, n: int) -> None:
    if tuple(jnp.shape(x)) != (n,):
        raise ShapeError(f"{name}: expected shape ({n},), got {tuple(jnp.shape(x))}")


def _check_cues(status: ObjectStatus, in_front, flags: UncertaintyFlags, pixel_counts=None) -> None:
    n = status.n_max
    if tuple(jnp.shape(in_front)) != (n, n):
        raise ShapeError(f"in_front: expected shape ({n}, {n}) (the status's n_max), got {tuple(jnp.shape(in_front))}")
    if not isinstance(flags, UncertaintyFlags):
        raise ShapeError(f"flags: expected UncertaintyFlags, got {type(flags).__name__}")
    for field in dataclasses.fields(flags):
        _check_vector(f"flags.{field.name}", getattr(flags, field.name), n)
    if pixel_counts is not None:
        _check_vector("pixel_counts", pixel_counts, n)


def _neighbours(x: jax.Array, fill) -> jax.Array:
    """(4, H, W): each pixel's up, down, left and right neighbour in x; ``fill`` outside the image."""
    H, W = x.shape
    p = jnp.pad(x, 1, constant_values=fill)
    return jnp.stack([p[0:H, 1 : W + 1], p[2 : H + 2, 1 : W + 1], p[1 : H + 1, 0:W], p[1 : H + 1, 2 : W + 2]])


def _slot(seg: jax.Array, n_max: int) -> jax.Array:
    """(H, W) object slot of each pixel, ``n_max`` (a spare bin) for non-object pixels."""
    return jnp.where((seg >= 0) & (seg < n_max), seg, n_max)


@functools.partial(jax.jit, static_argnames=("n_max", "depth_eps_m"))
def _relations(depth, seg, n_max: int, depth_eps_m: float) -> jax.Array:
    nl, nd = _neighbours(seg, _OUT), _neighbours(depth, 0.0)
    own, od = seg[None], depth[None]
    hit = (own >= 0) & (own < n_max) & (nl >= 0) & (nl < n_max) & (own != nl) & (od > 0) & (nd > 0)
    hit &= od < nd - depth_eps_m
    idx = jnp.where(hit, own * n_max + nl, 0).ravel()
    counts = jnp.zeros(n_max * n_max, jnp.int32).at[idx].add(hit.ravel().astype(jnp.int32))
    return counts.reshape(n_max, n_max)


@functools.partial(jax.jit, static_argnames=("n_max", "depth_eps_m"))
def _flags(depth, seg, support, n_max: int, depth_eps_m: float) -> UncertaintyFlags:
    nl, nd, ns = _neighbours(seg, _OUT), _neighbours(depth, 0.0), _neighbours(support, False)
    own, od = seg[None], depth[None]
    inside = nl != _OUT
    not_in_front = ~(od < nd - depth_eps_m)  # the object pixel is not clearly nearer than its neighbour
    per_pixel = jnp.stack(
        [
            nl == SEG_ROBOT,
            (inside & ((nd <= 0) | (nl == SEG_BACKGROUND))) | (od <= 0),
            ~inside,
            (nl == SEG_SHELF) & ~ns & (nd > 0) & not_in_front,
            (nl >= 0) & (nl != own) & (nd > 0) & (od > 0) & not_in_front & ~(nd < od - depth_eps_m),
        ]
    ).any(axis=1)  # (5, H, W)
    hits = jax.ops.segment_sum(per_pixel.reshape(5, -1).T.astype(jnp.int32), _slot(seg, n_max).ravel(), n_max + 1)
    f = hits[:n_max] > 0
    return UncertaintyFlags(robot=f[:, 0], no_return=f[:, 1], border=f[:, 2], shelf=f[:, 3], tie=f[:, 4])


@functools.partial(jax.jit, static_argnames=("n_max",))
def _counts(seg, n_max: int) -> jax.Array:
    return jnp.zeros(n_max + 1, jnp.int32).at[_slot(seg, n_max).ravel()].add(1)[:n_max]


@functools.partial(jax.jit, static_argnames=("n_max", "depth_eps_m"))
def _cues(depth, seg, support, n_max: int, depth_eps_m: float):
    return (
        _relations(depth, seg, n_max, depth_eps_m),
        _flags(depth, seg, support, n_max, depth_eps_m),
        _counts(seg, n_max),
    )


def _support_or_none(support, shape) -> jax.Array:
    if support is None:
        return jnp.zeros(shape, dtype=bool)
    s = support if isinstance(support, jax.Array) else np.asarray(support)
    if s.shape != shape or s.dtype != bool:
        raise ShapeError(f"support: expected a bool image of shape {shape}, got {s.dtype} {s.shape}")
    return jnp.asarray(s)


def occlusion_relations(depth_m, seg, n_max: int, depth_eps_m: float = DEPTH_EPS_M) -> jax.Array:
    """Image-cue occlusion relations.

    Returns:
      in_front: (n_max, n_max) int32; ``in_front[i, j]`` is the number of 4-adjacent pixel pairs
      (p, q) with ``seg[p] = i``, ``seg[q] = j``, i != j, both depths > 0 and
      ``depth[p] < depth[q] - depth_eps_m`` (i is in front of j there). The diagonal is 0.
    """
    depth, labels, n, eps = _check_frame(depth_m, seg, n_max, depth_eps_m)
    return _relations(depth, labels, n_max=n, depth_eps_m=eps)


def uncertainty_flags(depth_m, seg, n_max: int, depth_eps_m: float = DEPTH_EPS_M, support=None) -> UncertaintyFlags:
    """Per-object reasons, from one frame, not to call an object fully revealed (see UncertaintyFlags).

    Args:
      support: optional (H, W) bool mask of shelf pixels that cannot occlude anything standing on the
        floor (from :func:`support_mask`); without it every shelf pixel may occlude (conservative).
    """
    depth, labels, n, eps = _check_frame(depth_m, seg, n_max, depth_eps_m)
    return _flags(depth, labels, _support_or_none(support, depth.shape), n_max=n, depth_eps_m=eps)


def pixel_counts(seg, n_max: int) -> jax.Array:
    """(n_max,) int32 visible pixels of each object slot."""
    _, labels, n, _ = _check_frame(jnp.zeros(jnp.shape(seg), jnp.float32), seg, n_max, 0.0)
    return _counts(labels, n_max=n)


def frame_cues(depth_m, seg, n_max: int, depth_eps_m: float = DEPTH_EPS_M, support=None):
    """:func:`occlusion_relations`, :func:`uncertainty_flags` and :func:`pixel_counts` in one call.

    Returns:
      (in_front (n_max, n_max) int32, flags, pixel_counts (n_max,) int32).
    """
    depth, labels, n, eps = _check_frame(depth_m, seg, n_max, depth_eps_m)
    return _cues(depth, labels, _support_or_none(support, depth.shape), n_max=n, depth_eps_m=eps)


@functools.partial(jax.jit, static_argnames=("floor_z_m", "tol_m"))
def _support(depth, seg, K, T_cam_world, floor_z_m: float, tol_m: float) -> jax.Array:
    H, W = depth.shape
    v, u = jnp.meshgrid(jnp.arange(H, dtype=jnp.float32), jnp.arange(W, dtype=jnp.float32), indexing="ij")
    x, y = (u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth
    R, t = T_cam_world[:3, :3], T_cam_world[:3, 3]
    # World height of each pixel: the third component of R^T (p_cam - t), one dot product per pixel.
    z_world = (x - t[0]) * R[0, 2] + (y - t[1]) * R[1, 2] + (depth - t[2]) * R[2, 2]
    camera_above = (-(R.T @ t))[2] > floor_z_m + tol_m
    return (seg == SEG_SHELF) & (depth > 0) & (z_world <= floor_z_m + tol_m) & camera_above


def support_mask(depth_m, seg, camera: Camera, floor_z_m: float = 0.0, tol_m: float = SUPPORT_TOL_M) -> jax.Array:
    """(H, W) bool: shelf pixels at or below the floor's top (world z <= floor_z_m + tol_m).

    Seen from a camera above the floor, whatever lies behind such a pixel is below the floor, so
    it hides no part of an object standing on it: the floor in front of an object's foot is not
    an occluder. ``floor_z_m`` is ``ShelfGeometry.interior_low[2]``, metres.
    """
    depth, labels, _, _ = _check_frame(depth_m, seg, 1 << 30, 0.0)
    if depth.shape != camera.image_shape:
        raise ShapeError(f"depth_m: expected shape {camera.image_shape} (the camera's H, W), got {depth.shape}")
    return _support(depth, labels, camera.K, camera.T_cam_world, floor_z_m=float(floor_z_m), tol_m=float(tol_m))


@jax.jit
def _clear_now(in_front, flags: UncertaintyFlags, counts) -> jax.Array:
    """(n_max,) bool: visible now, no object in front of it at adjacent pixels, no uncertainty flag."""
    return (counts > 0) & ~(in_front > 0).any(axis=0) & ~flags.any()


@jax.jit
def _update(status: ObjectStatus, in_front, flags: UncertaintyFlags, counts) -> ObjectStatus:
    counts = counts.astype(jnp.int32)
    return ObjectStatus(
        seen=status.seen | (counts > 0),
        revealed=status.revealed | _clear_now(in_front, flags, counts),
        reconstructed=status.reconstructed,
        pixels=counts,
    )


def update_status(status: ObjectStatus, in_front, flags: UncertaintyFlags, pixel_counts) -> ObjectStatus:
    """The status after one frame's cues (pure). ``seen`` and ``revealed`` are sticky; ``pixels`` is replaced.

    An object with no pixel in the frame gains nothing, so a never-seen object stays HIDDEN.
    """
    _check_cues(status, in_front, flags, pixel_counts)
    return _update(status, jnp.asarray(in_front), flags, jnp.asarray(pixel_counts))


@jax.jit
def _mark(status: ObjectStatus, slot) -> ObjectStatus:
    return dataclasses.replace(status, reconstructed=status.reconstructed.at[slot].set(True))


def mark_reconstructed(status: ObjectStatus, slot) -> ObjectStatus:
    """The status with ``slot`` reconstructed (pure). Outside jit, the slot must be in range and revealed."""
    if _concrete(slot):
        s = int(slot)
        if not 0 <= s < status.n_max:
            raise ShapeError(f"slot: expected 0 <= slot < {status.n_max}, got {s}")
        if _concrete(status.revealed) and not bool(status.revealed[s]):
            raise ValueError(f"slot: object {s} is not fully revealed, so it cannot have been reconstructed")
    return _mark(status, jnp.asarray(slot, jnp.int32))


@jax.jit
def status_codes(status: ObjectStatus) -> jax.Array:
    """(n_max,) int32: RECONSTRUCTED, else REVEALED, else PARTIAL (seen), else HIDDEN."""
    return jnp.where(
        status.reconstructed,
        RECONSTRUCTED,
        jnp.where(status.revealed, REVEALED, jnp.where(status.seen, PARTIAL, HIDDEN)),
    ).astype(jnp.int32)


@jax.jit
def odg_edges(in_front) -> jax.Array:
    """(n_max, n_max) bool ``occludes[i, j]``: i directly occludes j (the paper's ODG edge (j, i))."""
    return jnp.asarray(in_front) > 0


def extractable(status: ObjectStatus, in_front, flags: UncertaintyFlags) -> jax.Array:
    """(n_max,) bool: the ODG's sinks among the objects visible now (``status.pixels > 0``, so the
    status must be updated with the same frame): fully revealed now, with no object in front
    of them and no uncertainty flag. The objects that may be extracted next."""
    _check_cues(status, in_front, flags)
    return _clear_now(jnp.asarray(in_front), flags, status.pixels)


@jax.jit
def _clear_of_unknown(status: ObjectStatus, in_front, flags: UncertaintyFlags) -> jax.Array:
    unknown_in_front = ((in_front > 0) & ~status.reconstructed[:, None]).any(axis=0)
    return status.revealed & ~status.reconstructed & (status.pixels > 0) & ~unknown_in_front & ~flags.any()


def extractable_past_known(status: ObjectStatus, in_front, flags: UncertaintyFlags) -> jax.Array:
    """(n_max,) bool: :func:`extractable`, or revealed (earlier; the flag is sticky), not reconstructed, visible now
    with no uncertainty flag, and every object in front of it now reconstructed.

    Such an object was once seen whole, so its extent is bounded; it has not moved since (only reconstructed objects
    are moved), and what hides part of it now is known whole. It may be extracted like a sink of the ODG; its
    extraction sweep is checked against the belief as for any other (the objects in front are obstacles there).
    """
    _check_cues(status, in_front, flags)
    return _clear_now(jnp.asarray(in_front), flags, status.pixels) | _clear_of_unknown(
        status, jnp.asarray(in_front), flags
    )


def topological_order(occludes, nodes: Iterable[int] | None = None) -> list[int]:
    """An extraction order of ``nodes`` (default: all slots): every occluder before what it occludes.

    Args:
      occludes: (n, n) bool or counts, ``occludes[i, j]`` nonzero if i occludes j (:func:`odg_edges`).
      nodes: the slots to order (edges to other slots are ignored); ties go to the smaller slot.

    Raises:
      OcclusionCycleError: the graph restricted to ``nodes`` has a cycle (reported in ``.cycle``).
    """
    A = np.asarray(occludes)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ShapeError(f"occludes: expected a square (n, n) matrix, got shape {A.shape}")
    keep = list(range(A.shape[0])) if nodes is None else sorted({int(i) for i in nodes})
    if any(not 0 <= i < A.shape[0] for i in keep):
        raise ShapeError(f"nodes: expected slots in [0, {A.shape[0]}), got {keep}")
    E = (A[np.ix_(keep, keep)] != 0) & ~np.eye(len(keep), dtype=bool)
    indegree = E.sum(axis=0)
    ready = [k for k in range(len(keep)) if indegree[k] == 0]
    heapq.heapify(ready)
    order: list[int] = []
    while ready:
        k = heapq.heappop(ready)
        order.append(k)
        for m in np.flatnonzero(E[k]):
            indegree[m] -= 1
            if indegree[m] == 0:
                heapq.heappush(ready, int(m))
    if len(order) < len(keep):
        # Every node left has an occluder among those left: walk back through occluders until one repeats.
        left = set(range(len(keep))) - set(order)
        walk, k = [], min(left)
        while k not in walk:
            walk.append(k)
            k = next(int(i) for i in np.flatnonzero(E[:, k]) if i in left)
        cycle = walk[walk.index(k) :][::-1]
        raise OcclusionCycleError([keep[c] for c in cycle])
    return [keep[k] for k in order]
