"""Benchmark planning: home -> pre-grasp motion queries (OMPL RRTConnect, simplification, dense re-check)
and IK validation of a batch of shelf targets, beside the paper's reported per-call times (not measured).

Queries: on a few instances, after one perceive, for every revealed object whose pre-grasp pose (tcp
5 cm in front of its conservative front face, tool horizontal into the shelf) has a free IK solution,
``MotionPlanner.plan(q_home, q_pregrasp)`` with several seeds (the pre-grasp: of the free IK solutions
from 8 seed sets, the one nearest home). IK: 100 tcp poses on the shelf's front
region, batched ``RobotKinematics.ik`` plus one batched collision check of the solutions.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np

from experiments.bench import entry, median_ms

R_INTO_SHELF = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
INSTANCES = ("5-1-1", "8-1-1", "11-1-1")


def pregrasp_targets(belief, standoff_m: float = 0.05) -> list[tuple[int, np.ndarray]]:
    """(slot, (4, 4) tcp pose) ``standoff_m`` in front of each revealed object's conservative front face."""
    from jaxrecon.perception import volumes

    cons = np.asarray(volumes.conservative_in_shelf(belief))
    opt = np.asarray(volumes.optimistic(belief.models))
    g = belief.models.grid
    out = []
    for s in np.flatnonzero(np.asarray(belief.status.revealed)):
        T = np.asarray(belief.models.T_world_grid[s], np.float64)
        world = g.centres_np() @ T[:3, :3].T + T[:3, 3]
        if not cons[s].any():
            continue
        front = world[cons[s]][:, 0].min() - g.voxel_m / 2
        face = world[opt[s] & (world[..., 0] < front + 0.02)]
        if len(face) == 0:
            continue
        P = np.eye(4)
        P[:3, :3], P[:3, 3] = R_INTO_SHELF, [front - standoff_m, face[:, 1].mean(), face[:, 2].mean()]
        out.append((int(s), P))
    return out


def bench_planning(instances_path: Path, repeats: int = 20) -> dict:
    """{"motion_query": ..., "ik_pose_generation": ...}; see the module docs."""
    from jaxrecon.perception.belief import PerceptionConfig, init_belief
    from jaxrecon.perception.update import perceive
    from jaxrecon.planning.collision import BeliefCollisionChecker
    from jaxrecon.planning.kinematics import RobotKinematics
    from jaxrecon.planning.motion import MotionPlanner
    from sims.instances import load_instances
    from sims.world import World

    instances = load_instances(instances_path)
    names = [n for n in INSTANCES if n in instances.names()] or instances.names()[:1]
    times, statuses, phases, ik_ms, ik_ok = [], [], {"plan": [], "simplify": [], "recheck": []}, [], []
    seeds_per_goal = max(1, repeats // 5)
    for name in names:
        with World(instances.get(name), instances.shelf, instances.camera) as world:
            belief = perceive(init_belief(PerceptionConfig.for_shelf(world.shelf)), world.observe())
            checker = BeliefCollisionChecker(world.robot, world.shelf).update(belief)
            kin = RobotKinematics(world.robot)
            planner = MotionPlanner(world.robot, checker, kin)
            q_home = world.robot.q_home
            goals = []
            for _, P in pregrasp_targets(belief):
                # Several seed sets: of the free solutions, the one nearest home (as tests/test_motion.py does).
                sols = [kin.ik(P[None], q_seed=q_home, restarts=20, rng_seed=k) for k in range(8)]
                qs = np.array([r.q[0] for r in sols if r.ok[0]])
                if len(qs):
                    qs = qs[checker.check(qs).free]
                if len(qs):
                    goals.append(qs[np.argmin(np.abs(qs - q_home).max(axis=1))])
            if goals:
                planner.plan(q_home, goals[0], seed=10_000)  # warm up the check kernels' batch sizes
            for q_goal in goals:
                for seed in range(seeds_per_goal):
                    t0 = time.perf_counter()
                    r = planner.plan(q_home, q_goal, time_limit_s=2.0, seed=seed)
                    times.append(time.perf_counter() - t0)
                    statuses.append(r.status)
                    for k in phases:
                        phases[k].append(r.timings_s[k])
            rng = np.random.default_rng(0)
            T = np.tile(np.eye(4), (100, 1, 1))
            T[:, :3, :3] = R_INTO_SHELF
            T[:, :3, 3] = np.stack(
                [rng.uniform(-0.05, 0.2, 100), rng.uniform(-0.35, 0.35, 100), rng.uniform(0.04, 0.2, 100)], 1
            )

            def ik_batch():
                r = kin.ik(T, q_seed=q_home)
                free = np.zeros(len(T), bool)
                free[r.ok] = checker.check(r.q[r.ok]).free if r.ok.any() else free[r.ok]
                ik_ok.append((float(r.ok.mean()), float(free.mean())))  # (IK accepted, and collision-free)

            ik_ms.append(median_ms(ik_batch, repeats=max(9, repeats // 2), warmup=2))  # noisy on 2 cores
    ok = [s == "ok" for s in statuses]
    ours = 1e3 * statistics.median(times) if times else float("nan")
    return {
        "motion_query": entry(
            ours,
            "paper (reported, MoveIt), not measured",
            860.0,
            queries=len(times),
            instances=list(names),
            success_rate=round(float(np.mean(ok)), 3) if ok else 0.0,
            statuses={s: statuses.count(s) for s in sorted(set(statuses))},
            p90_ms=round(1e3 * float(np.percentile(times, 90)), 2) if times else None,
            phases_median_ms={k: round(1e3 * statistics.median(v), 2) for k, v in phases.items() if v},
        ),
        "ik_pose_generation": entry(
            statistics.median(ik_ms),
            "paper (reported), not measured",
            780.0,
            batch=100,
            valid_fraction=round(float(np.mean([v for _, v in ik_ok])), 3) if ik_ok else 0.0,
            ik_ok_fraction=round(float(np.mean([o for o, _ in ik_ok])), 3) if ik_ok else 0.0,
            note="batched IK (seed + 10 restarts) and one batched belief collision check",
        ),
    }


if __name__ == "__main__":
    import json
    import sys

    path = (
        Path(sys.argv[1])
        if len(sys.argv) > 1
        else Path(__file__).resolve().parents[2] / "shared/benchmarks/paper_instances.json"
    )
    print(json.dumps(bench_planning(path), indent=2))
