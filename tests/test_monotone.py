"""Algorithm 2 (jaxrecon.algorithms.monotone) on the paper's instance 5-1-1: every object reconstructed, no hidden
space left, zero ground-truth collisions; and the pieces it relies on (receding shelf boxes)."""

from __future__ import annotations

import time

import jax.numpy as jnp
import numpy as np

from jaxrecon.algorithms import TIMING_KEYS, get
from jaxrecon.perception import volumes
from jaxrecon.planning.grasping import receding_boxes
from jaxrecon.planning.primitives import Planner
from sims.world import World


def test_receding_boxes_are_those_a_lift_and_a_pull_cannot_approach():
    boxes = np.array(
        [
            [[0.0, -0.4, -0.02], [0.3, 0.4, 0.0]],  # floor, below
            [[0.3, -0.4, 0.0], [0.32, 0.4, 0.3]],  # back wall, behind, full height
            [[0.0, -0.4, 0.3], [0.3, 0.4, 0.32]],  # top board: the lift approaches it
            [[0.0, 0.4, 0.0], [0.3, 0.42, 0.3]],  # side wall, beside
            [[0.15, -0.1, 0.0], [0.2, 0.1, 0.05]],  # a low block behind: its gaps only grow too
            [[-0.1, -0.1, 0.0], [-0.05, 0.1, 0.3]],  # in front: the pull approaches it
            [[0.1, -0.1, 0.1], [0.2, 0.1, 0.2]],  # above the volume's bottom: the lift approaches it
        ]
    )
    lo, hi = np.array([0.05, -0.05, 0.0]), np.array([0.12, 0.05, 0.09])
    assert receding_boxes(boxes, lo, hi, 0.02) == (0, 1, 3, 4)
    # Brute force: the distance from the volume's corners to each box along the lift then the pull.
    corners = np.array(np.meshgrid(*zip(lo, hi), indexing="ij")).reshape(3, -1).T
    path = [corners + [0, 0, dz] for dz in np.linspace(0, 0.02, 5)] + [
        corners + [-dx, 0, 0.02] for dx in np.linspace(0, 0.2, 21)
    ]
    for k, (blo, bhi) in enumerate(boxes):
        gaps = [np.linalg.norm(np.maximum(np.maximum(blo - p, p - bhi), 0), axis=1) for p in path]
        receding = all(np.all(b >= a - 1e-12) for a, b in zip(gaps, gaps[1:]))
        assert receding == (k in (0, 1, 3, 4)), k


def _outside(belief, slot: int, mask: np.ndarray, pts: np.ndarray) -> int:
    """How many world points (N, 3) fall outside ``mask`` on ``slot``'s grid (or outside the grid)."""
    g = belief.models.grid
    T = np.asarray(belief.models.T_world_grid[slot], np.float64)
    idx = np.floor(((pts - T[:3, 3]) @ T[:3, :3] - np.asarray(g.origin_m)) / g.voxel_m).astype(int)
    inside = np.all((idx >= 0) & (idx < np.asarray(g.shape)), axis=1)
    k = idx[inside]
    return int(np.count_nonzero(~inside) + np.count_nonzero(~mask[k[:, 0], k[:, 1], k[:, 2]]))


def test_ours_reconstructs_every_object_of_5_1_1_without_collisions(paper):
    """Also: after every action, each object the belief knows lies inside its plausible volume (the one the
    checker and the sweeps use) up to the checker's 5 mm margin (the TSDF's surface voxels are decided at their
    centres, so up to about half a voxel of surface can read as free)."""
    lines: list[str] = []
    misses: list[tuple] = []
    with World(paper.get("5-1-1"), paper.shelf, paper.camera) as world:
        ctx = Planner.create(world, seed=0)

        def log(line: str) -> None:
            lines.append(line)
            b = ctx.belief
            vols = volumes.plausible_volumes(b)
            for oid in range(world.instance.n_objects):
                slots = np.flatnonzero(np.asarray(b.models.label) == oid)
                if len(slots):
                    n = _outside(b, int(slots[0]), vols[slots[0]], world.truth.interior_points(oid, 0.005))
                    if n:
                        misses.append((line, oid, n))

        t0 = time.perf_counter()
        r = get("ours")(world, seed=0, deadline_s=t0 + paper.timeout_for(world.instance), log=log, ctx=ctx)
        assert world.audit.collisions == []
        assert world.held is None
    assert misses == []
    assert r.success, (r.failure_reason, lines)
    assert r.n_reconstructed == 5 and r.remaining_occluded_m3 == 0.0
    assert r.actions >= 5 and set(r.timings_s) == set(TIMING_KEYS) and set(r.calls) == set(TIMING_KEYS)
    assert sum(line.startswith("reconstruct(") and ": ok" in line for line in lines) == 5


def test_a_failure_streak_with_occlusion_left_tries_a_reveal_move_before_failing(paper, monkeypatch):
    """When every queued candidate has failed its tries but occluded space is left, a reveal move is tried first
    (it may shrink the hidden objects' volumes and open floor): one that moves something starts a new streak, one
    that moves nothing ends the run as before."""
    from jaxrecon.algorithms import monotone
    from jaxrecon.planning.primitives import PrimitiveResult
    from sims.instances import Instance, ObjectSpec

    front = ObjectSpec("box", (0.06, 0.0, 0.046), 0.0, size=(0.05, 0.05, 0.09))
    behind = ObjectSpec("box", (0.26, 0.03, 0.076), 0.0, size=(0.06, 0.06, 0.15))  # partly hidden behind it
    calls = []

    def failing_rearrange(ctx, i, cfg=None):
        calls.append("rearrange")
        return PrimitiveResult("failed", "no room", ctx.belief, {"total": 0.0})

    def reveal(ctx, tally, say):
        calls.append("reveal")
        return calls.count("reveal") == 1  # the first moves something, the second nothing

    monkeypatch.setattr(monotone, "rearrange", failing_rearrange)
    monkeypatch.setattr(monotone, "_reveal", reveal)
    monkeypatch.setattr(monotone, "STUCK_MOVES", 2)
    instance = Instance(name="streak", n_objects=2, level=1, objects=(front, behind))
    with World(instance, paper.shelf, paper.camera) as world:
        ctx = Planner.create(world, seed=0)
        assert not monotone._nothing_hidden(ctx)
        r = monotone.run(world, seed=0, ctx=ctx)
    streak = ["rearrange"] * monotone.ATTEMPTS  # one revealed candidate, the front box
    assert calls == streak + ["reveal"] + streak + ["reveal"]
    assert not r.success and r.failure_reason.startswith("every remaining candidate failed"), r.failure_reason


def test_nothing_is_hidden_when_no_connected_part_of_the_occlusion_could_hold_an_object(paper):
    """Occlusion left as two slivers (16 and 6 voxels, 22 cm^3 in all: more than ``HIDDEN_TOL_M3``, but no part can
    hold the interior of the smallest object) counts as nothing hidden; the same slivers touching at a corner (one
    26-connected part of 22), or one 2 x 2 x 7 block (28), do not. The parts match a flood fill."""
    import dataclasses
    import types

    from jaxrecon.algorithms import monotone
    from jaxrecon.perception import PerceptionConfig, init_belief

    with World(paper.instances[0], paper.shelf, paper.camera) as world:
        belief = init_belief(PerceptionConfig.for_shelf(world.shelf))
    ws = belief.config.workspace

    def ctx_with(*boxes):
        mask = np.zeros(ws.shape, bool)
        for lo, hi in boxes:
            mask[tuple(slice(a, b) for a, b in zip(lo, hi))] = True
        b = dataclasses.replace(belief, net_occluded=jnp.asarray(mask))
        return types.SimpleNamespace(belief=b, floor_band_m=0.0), mask

    slivers = [((20, 61, 1), (22, 62, 9)), ((10, 19, 1), (13, 21, 2))]  # 2 x 1 x 8 and 3 x 2 x 1 voxels
    ctx, mask = ctx_with(*slivers)
    parts = volumes.hideable_parts_m3(ctx.belief)
    np.testing.assert_allclose(parts * 1e6, [16, 6])
    assert volumes.hideable_occluded_m3(ctx.belief) > monotone.HIDDEN_TOL_M3
    assert monotone._nothing_hidden(ctx)
    touching, _ = ctx_with(((20, 61, 1), (22, 62, 9)), ((22, 62, 9), (25, 64, 10)))  # corner to corner
    np.testing.assert_allclose(volumes.hideable_parts_m3(touching.belief) * 1e6, [22])
    assert not monotone._nothing_hidden(touching)
    block, _ = ctx_with(((12, 30, 3), (14, 32, 10)))
    assert not monotone._nothing_hidden(block)
    empty, _ = ctx_with()
    assert len(volumes.hideable_parts_m3(empty.belief)) == 0 and monotone._nothing_hidden(empty)
    # Flood fill oracle (26-neighbours) on the slivers.
    left, sizes = set(map(tuple, np.argwhere(mask))), []
    while left:
        stack, size = [left.pop()], 0
        while stack:
            v = stack.pop()
            size += 1
            for d in np.ndindex(3, 3, 3):
                w = tuple(np.add(v, d) - 1)
                if w in left:
                    left.remove(w)
                    stack.append(w)
        sizes.append(size)
    np.testing.assert_allclose(parts * 1e6, sorted(sizes, reverse=True))
