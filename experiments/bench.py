"""Benchmarks: ours beside a peer, in one process, medians of repeated runs.

``jaxrecon bench [world|perception|planning|all] --json`` prints one JSON object
``{"<kernel>": {"ours_ms": ..., "peer": "<name>", "peer_ms": ..., "ratio": peer_ms / ours_ms}, ...}``.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path
from typing import Callable

import numpy as np


def median_ms(fn: Callable[[], object], repeats: int = 50, warmup: int = 5) -> float:
    """Median wall time of ``fn()`` in milliseconds after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def entry(ours_ms: float, peer: str, peer_ms: float, **extra) -> dict:
    return {
        "ours_ms": round(ours_ms, 4),
        "peer": peer,
        "peer_ms": round(peer_ms, 4),
        "ratio": round(peer_ms / ours_ms, 3),
        **extra,
    }


def bench_world(instances_path: Path, repeats: int = 50) -> dict:
    """Depth + segmentation at the instance file's resolution: our one-pass renderer beside
    ``mujoco.Renderer`` rendering depth and segmentation in two passes."""
    import mujoco

    from sims.instances import load_instances
    from sims.render import geom_labels
    from sims.scene import CAMERA_NAME
    from sims.world import World

    instances = load_instances(instances_path)
    world = World(instances.get(instances.names()[0]), instances.shelf, instances.camera)
    w, h = instances.camera.width, instances.camera.height
    peer = mujoco.Renderer(world.model, height=h, width=w)
    labels = geom_labels(world.model)

    def peer_observe():
        peer.update_scene(world.data, camera=CAMERA_NAME)
        peer.enable_depth_rendering()
        depth = peer.render()
        peer.disable_depth_rendering()
        peer.enable_segmentation_rendering()
        raw = peer.render()
        peer.disable_segmentation_rendering()
        ids = raw[..., 0]
        seg = np.where((raw[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)) & (ids >= 0), labels[np.maximum(ids, 0)], -1)
        return depth, seg

    try:
        ours = median_ms(lambda: world.observe(), repeats)
        theirs = median_ms(peer_observe, repeats)
    finally:
        peer.close()
        world.close()
    return {
        "observe_depth_seg": entry(
            ours, "mujoco.Renderer (depth and segmentation passes)", theirs, image=f"{w}x{h}", goal_ms=10.0
        )
    }


def bench_perception(instances_path: Path, repeats: int = 50) -> dict:
    """The perception suite (imported here: its modules import this one's timing helpers)."""
    from experiments.bench_perception import bench_perception as run_perception

    return run_perception(instances_path, repeats=repeats)


def bench_planning(instances_path: Path, repeats: int = 20) -> dict:
    """The planning suite: info-gain scoring of 1024 sensing poses beside a numpy loop; motion queries
    and IK-validated pose generation beside the paper's reported per-call times."""
    from experiments.bench_infogain import bench_infogain
    from experiments.bench_planning import bench_planning as run_planning

    return {**bench_infogain(instances_path, repeats=repeats), **run_planning(instances_path, repeats=repeats)}


SUITES = {"world": bench_world, "perception": bench_perception, "planning": bench_planning}


def run(suite: str, instances_path: Path, repeats: int = 50) -> dict:
    """Run one suite (or ``all``) and return the merged results."""
    names = list(SUITES) if suite == "all" else [suite]
    out: dict = {}
    for name in names:
        if name not in SUITES:
            raise KeyError(f"unknown benchmark suite {name!r} (have: {', '.join(SUITES)}, all)")
        out.update(SUITES[name](instances_path, repeats=repeats))
    return out
