"""A picture of the reconstructed objects: the belief's object models beside the true objects.

Each object slot's model is drawn as the voxels of its plausible volume (:func:`volumes.plausible_volumes`: the
conservative volume, occupied or never observed, cut to the shelf and, for revealed objects, to the sweep of
their observed surface) in the world frame; the true objects (from the world's ground truth, at their final
poses) are drawn as outlines. Three panels: a 3-D view of the models' surface voxels, the view from above and
the view from the camera's side (orthographic projections). Slot ``i`` models object ``i``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from experiments.pictures import PALETTE
from jaxrecon.perception import order, volumes
from sims.instances import footprint_polygon

STATUS_NAMES = {order.HIDDEN: "hidden", order.PARTIAL: "partial", order.REVEALED: "revealed",
                order.RECONSTRUCTED: "reconstructed"}  # fmt: skip


def slot_points(belief, mask: np.ndarray, slot: int) -> np.ndarray:
    """(N, 3) world-frame centres of the voxels of ``mask`` (X, Y, Z) on ``slot``'s object grid, metres."""
    grid = belief.models.grid
    T = np.asarray(belief.models.T_world_grid[slot], np.float64)
    local = grid.centres_np()[np.asarray(mask, bool)]
    return local @ T[:3, :3].T + T[:3, 3]


def surface(mask: np.ndarray) -> np.ndarray:
    """(X, Y, Z) bool: the voxels of ``mask`` with at least one of their six neighbours outside it."""
    m = np.pad(np.asarray(mask, bool), 1)
    inner = m[1:-1, 1:-1, 1:-1]
    full = np.ones_like(inner)
    for axis in range(3):
        for shift in (-1, 1):
            full &= np.roll(m, shift, axis)[1:-1, 1:-1, 1:-1]
    return inner & ~full


def object_models(belief) -> list[dict]:
    """Every active slot's model: ``slot``, ``status`` (a name), ``points`` (N, 3) world-frame voxel centres of
    its plausible volume, ``surface`` (M, 3) those on its surface, ``volume_m3``."""
    masks = volumes.plausible_volumes(belief)
    codes = np.asarray(order.status_codes(belief.status))
    labels = np.asarray(belief.models.label)
    voxel_m3 = belief.models.grid.voxel_m**3
    out = []
    for s in np.flatnonzero(labels >= 0):
        s = int(s)
        out.append(
            {
                "slot": s,
                "status": STATUS_NAMES.get(int(codes[s]), str(int(codes[s]))),
                "points": slot_points(belief, masks[s], s),
                "surface": slot_points(belief, surface(masks[s]), s),
                "volume_m3": float(np.count_nonzero(masks[s])) * voxel_m3,
            }
        )
    return out


def true_volume_m3(obj) -> float | None:
    """The volume of an object spec, m^3 (a mesh's is its model's own solid's, :meth:`MeshShape.solid_volume_m3`)."""
    if obj.shape == "box":
        return float(np.prod(obj.size))
    if obj.shape == "cylinder":
        return math.pi * obj.radius**2 * obj.height
    return obj.mesh_shape().solid_volume_m3


def footprint(obj, n: int = 48) -> np.ndarray | None:
    """(M, 2) closed outline of an object's footprint in the world's (x, y), metres (a mesh's: its hull's)."""
    x, y = obj.position[0], obj.position[1]
    if obj.shape == "cylinder":
        a = np.linspace(0, 2 * math.pi, n + 1)
        return np.column_stack([x + obj.radius * np.cos(a), y + obj.radius * np.sin(a)])
    if obj.shape == "box":
        hx, hy = obj.size[0] / 2, obj.size[1] / 2
        corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy], [-hx, -hy]])
        c, s = math.cos(obj.yaw), math.sin(obj.yaw)
        return corners @ np.array([[c, s], [-s, c]]) + [x, y]
    ring = footprint_polygon(obj)
    return np.vstack([ring, ring[:1]])


def _colour(slot: int) -> tuple[float, float, float]:
    return tuple(float(c) / 255 for c in PALETTE[slot % len(PALETTE)])


def _wireframe(ax, obj, colour) -> None:
    """The true object's outline in a 3-D axes: footprint at its bottom and top, and four vertical edges."""
    ring = footprint(obj)
    if ring is None:
        return
    z0, z1 = obj.position[2] - obj.half_height, obj.position[2] + obj.half_height
    for z in (z0, z1):
        ax.plot(ring[:, 0], ring[:, 1], np.full(len(ring), z), color=colour, linewidth=1.0)
    for k in np.linspace(0, len(ring) - 1, 5)[:-1].astype(int):
        ax.plot([ring[k, 0]] * 2, [ring[k, 1]] * 2, [z0, z1], color=colour, linewidth=1.0)


def _box_edges(lo, hi) -> list[tuple[np.ndarray, np.ndarray]]:
    """The 12 edges of an axis-aligned box as (start, end) points."""
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    return [(corners[i], corners[j]) for i in range(8) for j in range(i + 1, 8)
            if np.count_nonzero(corners[i] != corners[j]) == 1]  # fmt: skip


def save_reconstruction_picture(belief, true_objects, path: str | Path, title: str = "") -> Path:
    """Draw the belief's object models beside ``true_objects`` (object specs at their final poses, e.g.
    ``world.truth.objects()``) and write the picture to ``path`` (PNG). Returns the path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    models = object_models(belief)
    ws = belief.config.workspace
    lo, hi = np.asarray(ws.origin_m), np.asarray(ws.high_m)
    fig = Figure(figsize=(15, 5.0), dpi=110)
    FigureCanvasAgg(fig)
    spec = fig.add_gridspec(1, 3, width_ratios=(1.5, 1, 1))
    ax3 = fig.add_subplot(spec[0], projection="3d")
    top = fig.add_subplot(spec[1])
    front = fig.add_subplot(spec[2])
    for a, b in _box_edges(lo, hi):
        ax3.plot(*zip(a, b), color="0.6", linewidth=0.6)
    handles = []
    for m in models:
        s, colour = m["slot"], _colour(m["slot"])
        p, shell = m["points"], m["surface"]
        if len(shell):
            ax3.scatter(shell[:, 0], shell[:, 1], shell[:, 2], s=3, color=colour, alpha=0.5, depthshade=False)
        if len(p):
            top.scatter(p[:, 1], p[:, 0], s=4, marker="s", color=colour, alpha=0.15, linewidths=0)
            front.scatter(p[:, 1], p[:, 2], s=4, marker="s", color=colour, alpha=0.15, linewidths=0)
        true_m3 = true_volume_m3(true_objects[s]) if s < len(true_objects) else None
        true_text = f", true {true_m3 * 1e6:.0f}" if true_m3 is not None else ""
        label = f"{s}: {m['status']}, model {m['volume_m3'] * 1e6:.0f} cm³{true_text}"
        handles.append(Line2D([], [], marker="s", linestyle="", color=colour, label=label))
    for i, obj in enumerate(true_objects):
        colour = _colour(i)
        _wireframe(ax3, obj, "black")
        ring = footprint(obj)
        if ring is not None:
            top.plot(ring[:, 1], ring[:, 0], color="black", linewidth=1.0)
            top.text(obj.position[1], obj.position[0], str(i), ha="center", va="center", fontsize=8, color=colour)
            z0, z1 = obj.position[2] - obj.half_height, obj.position[2] + obj.half_height
            y0, y1 = ring[:, 1].min(), ring[:, 1].max()
            front.plot([y0, y1, y1, y0, y0], [z0, z0, z1, z1, z0], color="black", linewidth=1.0)
    handles.append(Line2D([], [], color="black", label="true objects (final poses)"))
    ax3.set_xlim(lo[0], hi[0]), ax3.set_ylim(lo[1], hi[1]), ax3.set_zlim(lo[2], hi[2])
    ax3.set_box_aspect(tuple(hi - lo), zoom=1.35)
    ax3.view_init(elev=35, azim=-155)
    ax3.zaxis.set_rotate_label(False)
    ax3.set_xlabel("x (m)"), ax3.set_ylabel("y (m)"), ax3.set_zlabel("z (m)")
    ax3.set_title("models' surface voxels (3-D)")
    for ax, vlo, vhi, name in ((top, lo[0], hi[0], "x (m, into the shelf)"), (front, lo[2], hi[2], "z (m)")):
        ax.set_xlim(hi[1], lo[1])  # +y on the left, as the camera sees it
        ax.set_ylim(vlo, vhi)
        ax.set_aspect("equal")
        ax.set_xlabel("y (m)")
        ax.set_ylabel(name)
        ax.grid(True, linewidth=0.3)
    top.set_title("from above (camera at the bottom)")
    front.set_title("from the front")
    fig.legend(handles=handles, loc="lower center", ncol=min(4, len(handles)), fontsize=8, frameon=False)
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.08 + 0.03 * (len(handles) // 4), 1, 0.95))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path
