"""Benchmark suite ``perception``: the occlusion and TSDF kernels beside their peers, and a whole
perception step (render depth + segmentation, then fuse the frame into the belief).

The whole step has no peer implementation here: it is reported beside the paper's per-call
perception time (0.18 s, section 7.2), marked as a reported figure, not a measurement.
"""

from __future__ import annotations

from pathlib import Path

import jax

from experiments.bench import entry, median_ms
from experiments.bench_occlusion import bench_occlusion
from experiments.bench_tsdf import bench_tsdf

PAPER_PERCEPTION_MS = 180.0


def bench_step(instances_path: Path, repeats: int = 50, instance: str = "11-2-1") -> dict:
    """Median time of ``perceive(belief, world.observe())`` on an 11-object instance, warm belief."""
    from jaxrecon.perception.belief import PerceptionConfig, init_belief
    from jaxrecon.perception.update import perceive
    from sims.instances import load_instances
    from sims.world import World

    instances = load_instances(instances_path)
    name = instance if instance in instances.names() else instances.names()[-1]
    with World(instances.get(name), instances.shelf, instances.camera) as world:
        belief = perceive(init_belief(PerceptionConfig.for_shelf(world.shelf)), world.observe())

        def step():
            nonlocal belief
            belief = perceive(belief, world.observe())
            jax.block_until_ready(belief)

        ours = median_ms(step, repeats)
    return {
        "perception_step": entry(
            ours,
            "paper, reported (section 7.2), not measured",
            PAPER_PERCEPTION_MS,
            instance=name,
            includes="render depth + segmentation, occlusion, image cues, statuses, TSDF fusion of all objects",
            goal_ms=20.0,
        )
    }


def bench_perception(instances_path: Path, repeats: int = 50) -> dict:
    """All perception entries."""
    out = {}
    out.update(bench_occlusion(instances_path, repeats=repeats))
    out.update(bench_tsdf(instances_path, repeats=max(10, repeats // 2)))
    out.update(bench_step(instances_path, repeats=repeats))
    return out
