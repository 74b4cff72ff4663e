"""Pictures of observations: depth and segmentation images as PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from jaxrecon.env import SEG_BACKGROUND, SEG_ROBOT, SEG_SHELF, Observation

#: Colours of object labels 0..; special labels have their own.
PALETTE = np.array(
    [
        [230, 85, 13],
        [49, 130, 189],
        [253, 174, 107],
        [117, 107, 177],
        [116, 196, 118],
        [158, 202, 225],
        [222, 45, 38],
        [247, 104, 161],
        [65, 171, 93],
        [140, 86, 75],
        [188, 189, 220],
        [255, 237, 111],
        [102, 194, 165],
        [231, 138, 195],
        [166, 216, 84],
    ],
    dtype=np.uint8,
)
SPECIAL_COLOURS = {SEG_BACKGROUND: (0, 0, 0), SEG_ROBOT: (235, 235, 235), SEG_SHELF: (120, 96, 72)}


def depth_picture(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) depth in metres -> (H, W) uint8 grey image: near is bright, no return is black."""
    valid = depth_m > 0
    out = np.zeros(depth_m.shape, dtype=np.uint8)
    if valid.any():
        lo, hi = float(depth_m[valid].min()), float(depth_m[valid].max())
        scale = (hi - depth_m[valid]) / max(hi - lo, 1e-9)
        out[valid] = (40 + 215 * scale).astype(np.uint8)
    return out


def segmentation_picture(seg: np.ndarray) -> np.ndarray:
    """(H, W) labels -> (H, W, 3) uint8 colours (objects from PALETTE, robot white, shelf brown)."""
    out = np.zeros((*seg.shape, 3), dtype=np.uint8)
    objects = seg >= 0
    out[objects] = PALETTE[seg[objects] % len(PALETTE)]
    for label, colour in SPECIAL_COLOURS.items():
        out[seg == label] = colour
    return out


def save_observation(obs: Observation, out_dir: Path, stem: str = "camera") -> dict[str, Path]:
    """Write ``{stem}_rgb.png`` (if present), ``{stem}_depth.png``, ``{stem}_seg.png`` and the raw
    arrays in ``{stem}.npz`` (depth_m, seg, rgb). Returns the paths written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {}
    if obs.rgb is not None:
        paths["rgb"] = out_dir / f"{stem}_rgb.png"
        Image.fromarray(obs.rgb).save(paths["rgb"])
    paths["depth"] = out_dir / f"{stem}_depth.png"
    Image.fromarray(depth_picture(obs.depth_m)).save(paths["depth"])
    paths["seg"] = out_dir / f"{stem}_seg.png"
    Image.fromarray(segmentation_picture(obs.seg)).save(paths["seg"])
    paths["arrays"] = out_dir / f"{stem}.npz"
    arrays = {
        "depth_m": obs.depth_m,
        "seg": obs.seg,
        "q": obs.q,
        "K": obs.camera.intrinsics.K,
        "T_world_cam": obs.camera.T_world_cam,
    }
    if obs.rgb is not None:
        arrays["rgb"] = obs.rgb
    np.savez_compressed(paths["arrays"], **arrays)
    return paths
