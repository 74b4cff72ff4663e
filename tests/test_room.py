"""Making room and keeping lanes in ``rearrange``: ``make_room`` moves another reconstructed object (or the first of a
chain in its way) out of the way of a blocker with no placement, and a blocker is placed out of the sweeps of the
blockers still to move; each in the sims World with zero ground-truth collisions."""

from __future__ import annotations

import contextlib
import dataclasses

import jax
import numpy as np

from jaxrecon.perception import volumes
from jaxrecon.planning import placement
from jaxrecon.planning import rearrange as R
from jaxrecon.planning.primitives import Planner, reconstruct, set_grid_pose, workspace_cons
from jaxrecon.planning.reach import reachable_placements
from jaxrecon.planning.rearrange import RearrangeConfig
from sims.instances import Instance, ObjectSpec
from sims.world import World

BOX = (0.06, 0.06, 0.09)  # metres


@contextlib.contextmanager
def reconstructed_boxes(paper, name: str, objects, order_y):
    """(world, planner, slots) of upright boxes ``objects`` ((x, y, size) each, metres, standing on the floor), every
    one reconstructed in the order of ``order_y`` (each the y of one box, metres); ``slots`` in that order."""
    specs = tuple(ObjectSpec("box", (x, y, size[2] / 2 + 0.001), 0.0, size=size) for x, y, size in objects)
    instance = Instance(name=name, n_objects=len(specs), level=1, objects=specs)
    with World(instance, paper.shelf, paper.camera) as world:
        ctx = Planner.create(world, seed=0)
        slots = np.flatnonzero(np.asarray(ctx.belief.models.label) >= 0)
        y = np.asarray(ctx.belief.models.T_world_grid)[slots, 1, 3]
        chosen = tuple(int(slots[np.argmin(np.abs(y - want))]) for want in order_y)
        for s in chosen:
            r = reconstruct(ctx, s)
            assert r.status == "ok", r.reason
        yield world, ctx, chosen


def test_a_blocker_is_placed_out_of_the_sweeps_of_the_blockers_still_to_move(paper):
    """Two reconstructed boxes; J may stay in a strip around K, where it fits only in front of K (in K's lane), or in
    a pocket at the side wall: J's placement out of K's lane (``_out_of_lanes``, uniform draws) keeps its volume out
    of K's sweep volume, though most of its free placements lie in that lane; with no other blocker, or the option
    off, there is no such tier (None)."""
    objects = ((0.20, 0.0, BOX), (0.06, -0.20, BOX))
    with reconstructed_boxes(paper, "lanes", objects, order_y=(-0.20, 0.0)) as (world, ctx, (j, k)):
        ws = ctx.belief.config.workspace
        cfg = RearrangeConfig(packing_cells=0)  # uniform draws: the lanes are this tier's alone
        avoid = np.ones(ws.shape, bool)
        avoid[:, 29:53] = False  # a 24 cm strip around K (y from -0.11 to 0.13 m): J fits there only in front of K
        avoid[19:, 69:] = False  # and a pocket in the back corner (x from 0.19 m, y from 0.29 m)
        lane = R.sweep_volume(ctx.belief, k, cfg.lift_m)
        free = reachable_placements(ctx.belief, j, avoid, cfg)
        kernels = placement.footprints(
            ctx.belief.models, j, cfg.yaws, cell_m=ws.voxel_m, masks=volumes.plausible_volumes(ctx.belief)
        )
        in_lane = int((free & ~np.asarray(placement.free_placements(lane.any(axis=2), kernels))).sum())
        assert 3 * in_lane > 2 * free.sum(), f"{in_lane} of {int(free.sum())} meet K's lane: too few to test"
        for seed in range(4):
            ctx.rng, ctx.key = np.random.default_rng(seed), jax.random.key(seed)
            goal = R._out_of_lanes(ctx, j, [k], avoid, cfg)
            assert goal is not None
            placed = workspace_cons(set_grid_pose(ctx.belief, j, goal.T_world_grid))[j]
            assert placed.any() and not (placed & lane).any() and not (placed & avoid).any()
        assert R._out_of_lanes(ctx, j, [], avoid, cfg) is None
        assert R._out_of_lanes(ctx, j, [k], avoid, dataclasses.replace(cfg, keep_out_of_lanes=False)) is None
        assert world.audit.motions > 0 and world.audit.collisions == []


def test_make_room_moves_another_object_out_of_the_way_of_a_blocker_with_no_placement(paper):
    """Two reconstructed boxes; the placement must keep out of everything but a 12 cm strip, where box K stands at
    the front: blocker J has no placement (no carry here), and has some with K gone. ``make_room`` moves K deeper
    into the strip, out of the lane of J's front-most placement, with zero ground-truth collisions; then J has a
    placement."""
    objects = ((0.05, 0.25, BOX), (0.05, -0.20, BOX))
    with reconstructed_boxes(paper, "room", objects, order_y=(0.25, -0.20)) as (world, ctx, (k, j)):
        ws = ctx.belief.config.workspace
        strip = slice(59, 71)  # y from 0.19 to 0.31 m
        avoid = np.ones(ws.shape, bool)
        avoid[:, strip] = False
        cfg = RearrangeConfig(carry_m=())
        goal, why = R.plan_placement(ctx, j, avoid, cfg)
        assert goal is None and why.startswith(f"no free placement of object {j}")
        k_before = world.truth.object_poses()[0].copy()
        moved = {}
        room, why = R.make_room(ctx, j, avoid, moved, cfg)
        assert (room, why) == (k, "")
        assert list(moved) == [k]
        assert world.audit.collisions == [] and world.held is None
        k_now = world.truth.object_poses()[0]
        assert k_now[0, 3] > k_before[0, 3] + 0.05  # deeper in the strip
        assert 0.19 < k_now[1, 3] < 0.31
        goal, why = R.plan_placement(ctx, j, avoid, cfg)
        assert goal is not None, why
        assert 0.19 < goal.T_world_grid[1, 3] < 0.31


def test_make_room_moves_the_first_of_a_chain_in_the_way_of_the_object_it_would_move(paper, monkeypatch):
    """Three reconstructed boxes; the placement must keep out of everything but a 16 cm strip, where box K stands at
    the front, and a 15 cm pocket around box M. The large blocker J fits neither with K there, and fits the strip with
    K gone. Told that M stands in the way of K (``_blocking_chain(K) = [K, M]``), ``make_room`` moves M, not K, within
    the pocket and out of K's sweep, with zero ground-truth collisions, and leaves K where it stood (the caller's next
    round moves K)."""
    objects = ((0.05, 0.25, BOX), (0.07, -0.20, (0.10, 0.10, 0.09)), (0.06, 0.02, BOX))
    with reconstructed_boxes(paper, "chain", objects, order_y=(0.25, -0.20, 0.02)) as (world, ctx, (k, j, m)):
        ws = ctx.belief.config.workspace
        avoid = np.ones(ws.shape, bool)
        avoid[:, 59:75] = False  # the strip, y from 0.19 to 0.35 m
        avoid[:, 35:50] = False  # the pocket, y from -0.05 to 0.10 m
        cfg = RearrangeConfig(carry_m=())
        assert R.plan_placement(ctx, j, avoid, cfg)[0] is None
        real = R._blocking_chain
        monkeypatch.setattr(
            R, "_blocking_chain", lambda c, a, b, mv, cf: ([k, m], "") if a == k else real(c, a, b, mv, cf)
        )
        lane = R.sweep_volume(ctx.belief, k, cfg.lift_m)
        before = world.truth.object_poses()
        moved = {}
        room, why = R.make_room(ctx, j, avoid, moved, cfg)
        assert room == m, why
        assert list(moved) == [m]
        assert world.audit.collisions == [] and world.held is None
        now = world.truth.object_poses()
        np.testing.assert_allclose(now[0], before[0], atol=1e-6)  # K has not moved
        assert -0.05 < now[2][1, 3] < 0.10  # M stays in the pocket ...
        assert np.linalg.norm(now[2][:2, 3] - before[2][:2, 3]) > 0.01  # ... somewhere else
        assert not (workspace_cons(ctx.belief)[m] & lane).any()  # out of K's sweep
