"""Benchmark ``info_gain``: 1024 candidate sensing poses of a held object scored at once, beside a numpy
loop over the poses (numpy z-buffer by ``np.minimum.at``), and the XLA decision for this kernel.

The model is a real one: the first visible object of an instance, perceived from the start frame and
once while held where it stands. XLA decision: the batch kernel jitted with
``compiler_options={"xla_cpu_use_fusion_emitters": False}`` beside the default, per kernel (never
through ``XLA_FLAGS``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench import entry, median_ms

SENSING_CENTRE = (-0.25, 0.0, 0.16)


def numpy_info_gain(tsdf, weight, grid, camera, poses, downsample: int = 2, tol_voxels: float = 1.0) -> np.ndarray:
    """(M,) the peer: a numpy loop over poses on the conservative voxels (float32, like the kernel)."""
    tsdf, weight = np.asarray(tsdf), np.asarray(weight)
    cons = ((weight == 0) | (tsdf <= 0)).ravel()
    unseen = (weight == 0).ravel()[cons]
    c = grid.centres_np().reshape(-1, 3)[cons].astype(np.float32)
    K, T_cw = np.asarray(camera.K), np.asarray(camera.T_cam_world)
    f, hd, wd = downsample, -(-camera.height // downsample), -(-camera.width // downsample)
    tol = np.float32(tol_voxels * grid.voxel_m)
    out = np.empty(len(poses), np.int64)
    for m, T in enumerate(np.asarray(poses, np.float32)):
        R = T_cw[:3, :3] @ T[:3, :3]
        p = c @ R.T + (T_cw[:3, :3] @ T[:3, 3] + T_cw[:3, 3])
        z = p[:, 2]
        col = np.floor(K[0, 0] * p[:, 0] / z + K[0, 2] + 0.5).astype(np.int32)
        row = np.floor(K[1, 1] * p[:, 1] / z + K[1, 2] + 0.5).astype(np.int32)
        ok = (col >= 0) & (col < camera.width) & (row >= 0) & (row < camera.height) & (z >= camera.near_m)
        pix = (row[ok] // f) * wd + col[ok] // f
        zbuf = np.full(hd * wd, np.inf, np.float32)
        np.minimum.at(zbuf, pix, z[ok])
        out[m] = np.count_nonzero(unseen[ok] & (z[ok] <= zbuf[pix] + tol))
    return out


def held_model(instances_path: Path, instance: str = "5-1-1"):
    """(tsdf, weight, grid, camera, T_world_grid) of a real held object's model."""
    from jaxrecon.camera import Camera
    from jaxrecon.perception.belief import PerceptionConfig, init_belief
    from jaxrecon.perception.update import perceive
    from sims.instances import load_instances
    from sims.world import World

    instances = load_instances(instances_path)
    name = instance if instance in instances.names() else instances.names()[0]
    with World(instances.get(name), instances.shelf, instances.camera) as world:
        belief = perceive(init_belief(PerceptionConfig.for_shelf(world.shelf)), world.observe())
        slot = int(np.flatnonzero(np.asarray(belief.models.label) >= 0)[0])
        T = np.asarray(belief.models.T_world_grid[slot])
        belief = perceive(belief, dataclasses.replace(world.observe(), held_object=slot), T_world_grid_held=T)
        camera = Camera.from_info(world.camera)
    m = belief.models
    return m.tsdf[slot], m.weight[slot], m.grid, camera, T


def bench_infogain(instances_path: Path, repeats: int = 20, n_poses: int = 1024) -> dict:
    """The ``info_gain_1024`` entry: ours (default XLA) beside the numpy loop, with the XLA decision."""
    from jaxrecon.planning.infogain import capacity_for, info_gain_batch, sample_sensing_poses

    tsdf, weight, grid, camera, T = held_model(instances_path)
    poses = sample_sensing_poses(jax.random.key(0), n_poses, T, jnp.asarray(SENSING_CENTRE))
    cap = capacity_for(tsdf, weight)

    def ours(**kw):
        return lambda: jax.block_until_ready(info_gain_batch(tsdf, weight, grid, camera, poses, capacity=cap, **kw))

    want = numpy_info_gain(tsdf, weight, grid, camera, poses)
    got = np.asarray(ours()())
    timings = {
        "default": median_ms(ours(), repeats, warmup=2),
        "no_fusion_emitters": median_ms(ours(compiler_options={"xla_cpu_use_fusion_emitters": False}), repeats, 2),
        "vmap_8_per_step": median_ms(ours(batch_size=8), max(3, repeats // 4), 2),
    }
    peer_poses = poses[:64]  # the loop is linear in the poses: time 64, scale to n_poses
    peer = median_ms(lambda: numpy_info_gain(tsdf, weight, grid, camera, peer_poses), 3, 1) * n_poses / 64
    best = min(("default", "no_fusion_emitters"), key=timings.get)
    return {
        f"info_gain_{n_poses}": entry(
            timings["default"],
            "numpy loop (scaled from 64 poses)",
            peer,
            goal_ms=100.0,
            conservative_voxels=int(np.count_nonzero((np.asarray(weight) == 0) | (np.asarray(tsdf) <= 0))),
            capacity=cap,
            zbuffer=f"{-(-camera.width // 2)}x{-(-camera.height // 2)} (downsample 2)",
            mismatches_vs_peer=int(np.count_nonzero(got != want)),
            xla_fusion_emitters_off_ms=round(timings["no_fusion_emitters"], 4),
            lax_map_vmap8_ms=round(timings["vmap_8_per_step"], 4),
            xla_decision=f"{best} (faster of default / xla_cpu_use_fusion_emitters=False)",
        )
    }


if __name__ == "__main__":
    import json

    paper = Path(__file__).resolve().parents[2] / "shared" / "benchmarks" / "paper_instances.json"
    print(json.dumps(bench_infogain(paper), indent=1))
