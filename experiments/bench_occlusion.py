"""Benchmark: the workspace occlusion kernel plus the net-occlusion update, ours beside numpy.

Ours is :func:`jaxrecon.perception.occlusion.occlusion_now` followed by
:func:`~jaxrecon.perception.occlusion.update_net_occlusion` (two jitted calls, voxel centres
generated inside jit, results blocked on). The peer is the same computation vectorised in numpy
(float32, voxel centres and camera matrices precomputed once per grid, one matmul, flat gathers).
Both run on a real rendered observation of the first instance in the file, on the default 1 cm
shelf-interior grid (72k voxels) and on a finer grid of ~128k voxels. The jitted kernel is also
timed compiled with ``xla_cpu_use_fusion_emitters=False`` to justify the per-kernel XLA options.

``python -m experiments.bench_occlusion [INSTANCES] [REPEATS]`` prints the JSON.
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

import jax
import numpy as np

from experiments.bench import entry, median_ms

#: Voxel edges of the two grids: the paper's 1 cm workspace, and a finer one of ~128k voxels.
GRIDS_M = {"occlusion_update": 0.01, "occlusion_update_fine": 0.0083}
#: Interleaved rounds of (ours, ours with fusion emitters off, numpy); medians over rounds.
ROUNDS = 5


class NumpyOcclusion:
    """The occlusion + net update of one grid and camera in vectorised numpy (the peer).

    Args:
      centres: (X, Y, Z, 3) voxel centres in the world frame, metres.
      K: (3, 3) intrinsics; T_cam_world: (4, 4) world-to-camera transform (OpenCV frame).
      width, height, near_m: image size in pixels, near plane in metres.
      free_margin_m: a voxel is free only this far in front of the surface, metres.
    """

    def __init__(self, centres, K, T_cam_world, width: int, height: int, near_m: float, free_margin_m: float):
        self.shape = centres.shape[:3]
        self.centres = np.ascontiguousarray(centres.reshape(-1, 3), dtype=np.float32)
        T = np.asarray(T_cam_world, dtype=np.float32)
        self.R_T, self.t = np.ascontiguousarray(T[:3, :3].T), T[:3, 3].copy()
        K = np.asarray(K, dtype=np.float32)
        self.fx, self.fy, self.cx, self.cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        self.width, self.height, self.near = width, height, np.float32(near_m)
        self.margin = np.float32(free_margin_m)

    def __call__(self, net: np.ndarray, depth: np.ndarray, seg: np.ndarray):
        """(net & occluded, occluded, occluder) for one (H, W) depth and seg image."""
        p = self.centres @ self.R_T + self.t
        z = p[:, 2]
        safe_z = np.where(np.abs(z) > 1e-9, z, np.float32(1e-9))
        col = np.floor(self.fx * p[:, 0] / safe_z + self.cx + np.float32(0.5)).astype(np.int32)
        row = np.floor(self.fy * p[:, 1] / safe_z + self.cy + np.float32(0.5)).astype(np.int32)
        inside = (col >= 0) & (col < self.width) & (row >= 0) & (row < self.height) & (z > self.near)
        idx = np.clip(row, 0, self.height - 1) * self.width + np.clip(col, 0, self.width - 1)
        d = depth.ravel()[idx]
        s = seg.ravel()[idx]
        seen = inside & (d > 0) & (s != -2)
        in_front = z < d - self.margin
        occluded = ~(seen & in_front).reshape(self.shape)
        occluder = np.where(seen & ~in_front & (s >= 0), s, -1).astype(np.int32).reshape(self.shape)
        return net & occluded, occluded, occluder


def bench_occlusion(instances_path: Path, repeats: int = 50) -> dict:
    """Median ms of one occlusion + net update, ours (jit) beside vectorised numpy, two grid sizes."""
    import jax.numpy as jnp

    from jaxrecon.camera import Camera
    from jaxrecon.perception import occlusion as occ
    from jaxrecon.perception.grid import VoxelGrid
    from sims.instances import load_instances
    from sims.world import World

    instances = load_instances(instances_path)
    name = instances.names()[0]
    with World(instances.get(name), instances.shelf, instances.camera) as world:
        obs = world.observe()
        low, high = world.shelf.interior_low, world.shelf.interior_high
    camera = Camera.from_info(obs.camera)
    depth, seg = jnp.asarray(obs.depth_m), jnp.asarray(obs.seg)
    flag_off = occ.make_occlusion_now(occ.FUSION_EMITTERS_OFF)
    out: dict = {}
    for key, voxel_m in GRIDS_M.items():
        grid = VoxelGrid.covering(low, high, voxel_m)
        net0 = occ.initial_net_occlusion(grid)
        margin = occ.default_free_margin_m(grid)
        peer = NumpyOcclusion(
            grid.centres_np(), camera.K, camera.T_cam_world, camera.width, camera.height, camera.near_m, margin
        )
        net0_np = np.ones(grid.shape, dtype=bool)

        def ours(kernel=occ.occlusion_now):
            occluded, occluder = kernel(grid, camera, depth, seg)
            return jax.block_until_ready((occ.update_net_occlusion(net0, occluded), occluder))

        def ours_flag_off():
            return ours(flag_off)

        def theirs():
            return peer(net0_np, obs.depth_m, obs.seg)

        mine, reference = ours(), theirs()
        mismatched = int((np.asarray(mine[0]) != reference[0]).sum() + (np.asarray(mine[1]) != reference[2]).sum())
        rounds = [
            (median_ms(ours, repeats), median_ms(ours_flag_off, repeats), median_ms(theirs, repeats))
            for _ in range(ROUNDS)
        ]
        ours_ms, off_ms, peer_ms = (statistics.median(r[i] for r in rounds) for i in range(3))
        out[key] = entry(
            ours_ms,
            "numpy",
            peer_ms,
            voxels=grid.n_voxels,
            grid=f"{grid.shape[0]}x{grid.shape[1]}x{grid.shape[2]} @ {voxel_m * 100:g} cm",
            instance=name,
            image=f"{camera.width}x{camera.height}",
            goal_ratio=3.0,
            fusion_emitters_off_ms=round(off_ms, 4),
            fusion_emitters_off_slowdown=round(off_ms / ours_ms, 3),
            mismatched_labels=mismatched,
        )
    return out


def main(argv: list[str] | None = None) -> int:
    from experiments.cli import default_instances

    args = sys.argv[1:] if argv is None else argv
    path = Path(args[0]) if args else default_instances()
    repeats = int(args[1]) if len(args) > 1 else 50
    print(json.dumps(bench_occlusion(path, repeats=repeats), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
