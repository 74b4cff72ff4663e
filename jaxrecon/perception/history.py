"""Revealing an object over several frames of the static camera.

:mod:`order` calls an object fully revealed when one frame shows it with nothing in front of it and no uncertainty
flag. An object hidden by two others at once is never so revealed when each of them is taken out alone (a peek):
every frame shows one of them in front. This module keeps, per pixel, what the frames so far showed, and calls
an object revealed when the union of its pixels over those frames is bounded all round by evidence that it ends
there.

The object must not have moved since (only reconstructed objects move, so one that is not yet revealed has
stood still; a moved slot's history is dropped), and the camera is static, so its image silhouette is fixed.
Let ``U`` be the pixels that showed it (with a return), at depth ``d(p)``. For each pixel ``q`` outside ``U`` and
4-adjacent to ``p`` in ``U``, some frame must have shown at ``q`` a surface (another object or the shelf) clearly
behind it, deeper than ``d(p)`` by more than the depth margin, or the shelf's floor (which hides nothing standing
on it). Had the object covered ``q``, every frame would have shown there something nearer than the object (it
never showed itself there), so nothing deeper: the object ends at ``U``'s boundary. That is the one-frame rule's
own argument (an adjacent pixel clearly behind is not the object hidden), with the evidence gathered over frames;
the image border, robot pixels, pixels with no return and depth ties give no evidence, as they raise flags there.
Like that rule it assumes an object's silhouette is connected.

Shapes: ``depth_m`` (H, W) float camera z in metres (0: no return); ``seg`` (H, W) int labels as in :mod:`order`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxrecon.env import SEG_SHELF, ShapeError
from jaxrecon.perception.order import DEPTH_EPS_M, _neighbours


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PixelHistory:
    """What the frames so far showed at each pixel (a pytree).

    Attributes:
      seen_depth_m: (n_max, H, W) float32, the largest depth at which each pixel showed each object (0: never).
      behind_m: (H, W) float32, the largest depth seen at each pixel on another object or the shelf, ``inf`` where
        it showed the shelf floor's support surface, 0 where nothing (robot, no return, background).
    """

    seen_depth_m: jax.Array
    behind_m: jax.Array

    @staticmethod
    def empty(n_max: int, image_shape: tuple[int, int]) -> "PixelHistory":
        """No frame yet, for ``n_max`` slots and (H, W) images."""
        H, W = (int(v) for v in image_shape)
        if H < 0 or W < 0:
            raise ShapeError(f"image_shape: expected (H, W) >= 0, got {image_shape}")
        return PixelHistory(jnp.zeros((int(n_max), H, W), jnp.float32), jnp.zeros((H, W), jnp.float32))

    @property
    def image_shape(self) -> tuple[int, int]:
        return tuple(self.behind_m.shape)


@jax.jit
def _update(history: PixelHistory, depth, seg, support, moved) -> PixelHistory:
    n = history.seen_depth_m.shape[0]
    depth = depth.astype(jnp.float32)
    ret = depth > 0
    mine = (seg[None] == jnp.arange(n, dtype=seg.dtype)[:, None, None]) & ret[None]
    seen = jnp.maximum(history.seen_depth_m, jnp.where(mine, depth[None], 0.0))
    seen = jnp.where(moved[:, None, None], 0.0, seen)
    surface = ((seg >= 0) | (seg == SEG_SHELF)) & ret
    now = jnp.where(support, jnp.inf, jnp.where(surface, depth, 0.0))
    return PixelHistory(seen_depth_m=seen, behind_m=jnp.maximum(history.behind_m, now))


@jax.jit(static_argnames=("depth_eps_m",))
def _clear(history: PixelHistory, depth_eps_m: float) -> jax.Array:
    seen = history.seen_depth_m  # (n, H, W)
    inside = seen > 0
    nb_inside = jax.vmap(lambda m: _neighbours(m, False), out_axes=1)(inside)  # (4, n, H, W); outside: not it ...
    nb_behind = _neighbours(history.behind_m, 0.0)[:, None]  # (4, 1, H, W); ... and no evidence there
    open_edge = inside[None] & ~nb_inside & ~(nb_behind > seen[None] + depth_eps_m)
    return inside.any(axis=(1, 2)) & ~open_edge.any(axis=(0, 2, 3))


def update(history: PixelHistory, depth_m, seg, support, moved) -> PixelHistory:
    """The history after one frame (pure). ``support``: (H, W) bool shelf-floor pixels (``order.support_mask``);
    ``moved``: (n_max,) bool slots carried by the robot so far (their pixels are forgotten)."""
    _check(history, depth_m, seg, support, moved)
    return _update(history, jnp.asarray(depth_m), jnp.asarray(seg), jnp.asarray(support), jnp.asarray(moved))


def clear_over_frames(history: PixelHistory, depth_eps_m: float = DEPTH_EPS_M) -> jax.Array:
    """(n_max,) bool: the object showed pixels and every 4-neighbour of their union outside it showed, in some
    frame, a surface deeper than the object there by more than ``depth_eps_m`` metres, or the shelf floor (see
    the module docs)."""
    if not (isinstance(depth_eps_m, (int, float, np.floating)) and np.isfinite(depth_eps_m) and depth_eps_m >= 0):
        raise ShapeError(f"depth_eps_m: expected a finite margin >= 0 in metres, got {depth_eps_m!r}")
    return _clear(history, depth_eps_m=float(depth_eps_m))


def _check(history: PixelHistory, depth_m, seg, support, moved) -> None:
    shape = history.image_shape
    for name, x in (("depth_m", depth_m), ("seg", seg), ("support", support)):
        if np.shape(x) != shape:
            raise ShapeError(f"{name}: expected shape {shape} (the history's H, W), got {np.shape(x)}")
    n = history.seen_depth_m.shape[0]
    if np.shape(moved) != (n,):
        raise ShapeError(f"moved: expected shape ({n},), got {np.shape(moved)}")
