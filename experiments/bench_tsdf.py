"""Benchmark: per-object TSDF fusion of one observation, ours beside Open3D.

Ours fuses an 11-object paper instance's render into 11 object grids (40^3 voxels of 6 mm,
axis-aligned, centred on each object) in one call: :func:`jaxrecon.perception.tsdf.fuse`, with
its input checks and host-to-device copies. The peer, Open3D's ``UniformTSDFVolume``, gets 11
volumes of the same size, resolution, truncation and placement and integrates, one after the
other, the same masked depth (per object: depth where ``seg == label``, else 0) as an
``open3d.geometry.Image``; its timed loop includes building those images from (depth, seg), the
work ours does inside its one call. Ours does more per voxel besides: it also carves empty space
in front of other surfaces, which Open3D's masked integration never visits.

Extra fields: ``ours_kernel_ms`` (the jitted kernel on device arrays, no checks),
``ours_fusion_emitters_off_ms`` (the same kernel compiled with
``{"xla_cpu_use_fusion_emitters": False}``: the measurement behind compiling it with XLA's
defaults) and ``peer_integrate_only_ms`` (Open3D's ``integrate`` calls alone, images prebuilt).

Each time is the lowest of ``ROUNDS`` medians of ``repeats`` calls, the contenders' rounds
interleaved: on a shared 2-core machine a neighbour's load drifts and stalls both.

``python -m experiments.bench_tsdf [INSTANCES] [--repeats N]`` prints the JSON.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Callable

import numpy as np

from experiments.bench import entry, median_ms

PEER = "open3d UniformTSDFVolume (loop over 11 objects)"
INSTANCE = "11-2-1"
GOAL_RATIO = 2.0
ROUNDS = 3


def _times_ms(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Per callable, the lowest of ``ROUNDS`` medians of ``repeats`` calls (rounds interleaved), ms."""
    best = {name: float("inf") for name in fns}
    for _ in range(ROUNDS):
        for name, fn in fns.items():
            best[name] = min(best[name], median_ms(fn, repeats))
    return best


def _scene(instances_path: Path):
    """The observation of the 11-object instance and its objects' true centres (world frame, m)."""
    from sims.instances import load_instances
    from sims.world import World

    instances = load_instances(instances_path)
    names = instances.names()
    name = INSTANCE if INSTANCE in names else next(n for n in names if instances.get(n).n_objects == 11)
    with World(instances.get(name), instances.shelf, instances.camera) as world:
        obs = world.observe()
        centres = world.truth.object_poses()[:, :3, 3]
    return name, obs, centres


def _open3d_peer(obs, models, labels: np.ndarray):
    """Two callables for the peer (full loop, integrate only) over volumes matching ``models``.

    Raises:
      ImportError, OSError: Open3D is not installed or cannot load.
    """
    import open3d as o3d

    integration = o3d.pipelines.integration
    grid = models.grid
    intr = obs.camera.intrinsics
    intrinsic = o3d.camera.PinholeCameraIntrinsic(intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy)
    extrinsic = np.linalg.inv(obs.camera.T_world_cam)  # world -> camera
    T_world_grid = np.asarray(models.T_world_grid, np.float64)
    volumes = [
        integration.UniformTSDFVolume(
            grid.shape[0] * grid.voxel_m,
            grid.shape[0],
            models.trunc_m,
            integration.TSDFVolumeColorType.NoColor,
            T_world_grid[b, :3, 3] + np.asarray(grid.origin_m),  # axis-aligned grids: the low corner
        )
        for b in range(len(labels))
    ]
    color = o3d.geometry.Image(np.zeros((intr.height, intr.width, 3), np.uint8))

    def rgbd(label: int):
        depth = np.where(obs.seg == label, obs.depth_m, 0.0).astype(np.float32)
        return o3d.geometry.RGBDImage.create_from_color_and_depth(
            color, o3d.geometry.Image(depth), depth_scale=1.0, depth_trunc=intr.far_m, convert_rgb_to_intensity=False
        )

    def full() -> None:
        for volume, label in zip(volumes, labels):
            volume.integrate(rgbd(int(label)), intrinsic, extrinsic)

    images = [rgbd(int(label)) for label in labels]

    def integrate_only() -> None:
        for volume, image in zip(volumes, images):
            volume.integrate(image, intrinsic, extrinsic)

    return full, integrate_only


def bench_tsdf(instances_path: Path, repeats: int = 20) -> dict:
    """Fuse one 320 x 320 observation into 11 object grids: ours (one call) beside Open3D (a loop).

    Returns:
      ``{"tsdf_fusion_11": {"ours_ms", "peer", "peer_ms", "ratio", ...}}``; when Open3D cannot be
      imported, ``peer_ms`` and ``ratio`` are None and ``error`` says why.
    """
    import jax
    import jax.numpy as jnp

    from jaxrecon.camera import Camera
    from jaxrecon.perception import tsdf

    name, obs, centres = _scene(Path(instances_path))
    labels = np.arange(len(centres))
    models = tsdf.init_models(len(labels))
    for b, label in enumerate(labels):
        T_world_grid = np.eye(4)
        T_world_grid[:3, 3] = centres[label]
        models = tsdf.activate(models, b, int(label), T_world_grid)
    camera = Camera.from_info(obs.camera)
    depth, seg = jnp.asarray(obs.depth_m), jnp.asarray(obs.seg)
    emitters_off = jax.jit(tsdf.fuse_models, compiler_options={"xla_cpu_use_fusion_emitters": False})
    fns = {
        "ours": lambda: jax.block_until_ready(tsdf.fuse(models, camera, obs.depth_m, obs.seg)),
        "kernel": lambda: jax.block_until_ready(tsdf.fuse_jit(models, camera, depth, seg)),
        "off": lambda: jax.block_until_ready(emitters_off(models, camera, depth, seg)),
    }
    error = None
    try:
        fns["peer"], fns["peer_only"] = _open3d_peer(obs, models, labels)
    except (ImportError, OSError) as e:  # OSError: a shared library it needs (libusb-1.0) is missing
        error = f"open3d cannot be imported ({e}); install the 'bench' extra"
    t = _times_ms(fns, repeats)
    grid = models.grid
    info = dict(
        instance=name,
        objects=len(labels),
        grid=f"{len(labels)} x {'x'.join(map(str, grid.shape))} voxels of {grid.voxel_m * 1e3:g} mm",
        trunc_m=models.trunc_m,
        image=f"{camera.width}x{camera.height}",
        ours_kernel_ms=round(t["kernel"], 4),
        ours_fusion_emitters_off_ms=round(t["off"], 4),
        goal_ratio=GOAL_RATIO,
    )
    if error is not None:
        result = {"ours_ms": round(t["ours"], 4), "peer": PEER, "peer_ms": None, "ratio": None, "error": error}
        return {"tsdf_fusion_11": {**result, **info}}
    only = round(t["peer_only"], 4)
    return {"tsdf_fusion_11": entry(t["ours"], PEER, t["peer"], peer_integrate_only_ms=only, **info)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default = Path(__file__).resolve().parents[1].parent / "shared" / "benchmarks" / "paper_instances.json"
    parser.add_argument("instances", nargs="?", default=default, type=Path)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args(argv)
    print(json.dumps(bench_tsdf(args.instances, args.repeats), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
