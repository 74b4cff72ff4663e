"""A pick that slides its object before the lift (jaxrecon.planning.grasping), in the sims World: unseen space over
the object's back top edge refuses the lift where it stands; the pick slides it 12 mm along -x at rest height,
lifts and pulls it out, and the put-back returns it, all with zero ground-truth collisions. The put-back's lowering
is checked on the belief the pick's lift was checked on."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from jaxrecon.perception import volumes
from jaxrecon.perception.belief import with_unobserved
from jaxrecon.planning.grasping import GraspConfig, pick, put_back
from jaxrecon.planning.primitives import Planner, grasp_point, mark_outside_empty, set_grid_pose, workspace_cons
from jaxrecon.planning.stacking import lift_sweep_problem
from sims.instances import Instance, ObjectSpec
from sims.world import World

FRONT = ObjectSpec("box", (0.06, 0.0, 0.046), 0.0, size=(0.05, 0.05, 0.09))


@pytest.fixture(scope="module")
def scene(paper):
    instance = Instance(name="one-box", n_objects=1, level=1, objects=(FRONT,))
    world = World(instance, paper.shelf, paper.camera)
    ctx = Planner.create(world, seed=0, time_limit_s=3.0)
    yield world, ctx
    world.close()


def _mark_unseen(b, idx: np.ndarray):
    """``b`` with the workspace voxels ``idx`` (N, 3) never observed free."""
    mask = np.zeros(b.config.workspace.shape, bool)
    mask[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return with_unobserved(b, mask)


def _ws_index(b, pts_world: np.ndarray) -> np.ndarray:
    """(N, 3) workspace voxel index of each world point (N, 3)."""
    ws = b.config.workspace
    return np.floor((pts_world - np.asarray(ws.origin_m)) / ws.voxel_m).astype(int)


def _unseen_over_the_back_edge(b):
    """``b`` with the workspace voxels just inside the back face of object 0's last observed column, over its
    plausible top up to the lift, never observed free (the strip a single view leaves over a back top edge)."""
    m, g = b.models, b.models.grid
    T = np.asarray(m.T_world_grid, np.float64)[0]
    opt = np.asarray(volumes.optimistic(m))[0]
    held = np.asarray(volumes.plausible_volumes(b))[0] | opt
    ix, iy = np.flatnonzero(opt.any(axis=(1, 2))), np.flatnonzero(opt.any(axis=(0, 2)))
    x = T[0, 3] + g.origin_m[0] + (ix.max() + 1) * g.voxel_m - 5e-4
    ys = T[1, 3] + g.origin_m[1] + (np.arange(iy.min(), iy.max() + 1) + 0.5) * g.voxel_m
    k_top = int(np.flatnonzero(held.any(axis=(0, 1))).max())
    zs = T[2, 3] + g.origin_m[2] + (k_top + 1.5 + np.arange(4)) * g.voxel_m
    return _mark_unseen(b, _ws_index(b, np.array([(x, y, z) for y in ys for z in zs])))


def test_a_pick_slides_the_object_out_from_under_an_unseen_strip_and_puts_it_back(scene):
    world, ctx = scene
    start = world.truth.object_poses()[0].copy()
    ctx.belief = _unseen_over_the_back_edge(ctx.belief)
    cfg = GraspConfig()
    b_held = mark_outside_empty(ctx.belief, 0, grasp_point(ctx.belief, 0)[0], cfg.assumed_max_depth_m)
    assert "never-observed-free" in lift_sweep_problem(b_held, 0, cfg.lift_m)

    # Without slides the pick is refused before anything moves.
    q0 = world.observe().q.copy()
    p, why = pick(ctx, 0, dataclasses.replace(cfg, slides_m=()))
    assert p is None and why.startswith("lift: ") and "never-observed-free" in why, why
    np.testing.assert_allclose(world.observe().q, q0, atol=1e-9)

    p, why = pick(ctx, 0, cfg)
    assert p is not None, why
    assert p.slide_m == pytest.approx(0.012)
    assert world.held == 0 and world.audit.collisions == []
    # The executed lift: at rest height (1 mm) until the tcp has slid 12 mm, then straight up by the lift.
    tcp = ctx.kin.fk(p.lift)[:, :3, 3]
    assert np.abs(tcp[0, 2] - tcp[tcp[:, 0] > tcp[0, 0] - 0.0119, 2]).max() < 1e-3
    np.testing.assert_allclose(tcp[-1] - tcp[0], [-0.012, 0.0, cfg.lift_m], atol=1e-3)
    assert world.truth.object_poses()[0][0, 3] < 0.0  # out of the shelf (x < 0)

    assert put_back(ctx, p, cfg) == ""
    assert world.held is None and ctx.held_slot is None and world.audit.collisions == []
    now = world.truth.object_poses()[0]
    np.testing.assert_allclose(now[:3, 3], start[:3, 3], atol=3e-3)
    np.testing.assert_allclose(now[:3, :3], start[:3, :3], atol=1e-2)


def test_a_put_back_lowers_on_the_belief_its_lift_was_checked_on(scene):
    """The put-back's lowering is the pick's lift reversed, with nothing but the held object moved since: it is
    checked on the belief the lift was checked on. A later belief that marks the space over the object's rest top
    never observed free (as a held volume shrunk by sensing leaves the object's own former space) refuses that
    sweep, yet the put-back lowers and detaches, with zero ground-truth collisions."""
    world, ctx = scene
    ctx.sense()
    start = world.truth.object_poses()[0].copy()
    cfg = GraspConfig()
    p, why = pick(ctx, 0, cfg)
    assert p is not None, why
    T_rest = ctx.kin.fk(p.q_touch[None])[0] @ ctx.T_tcp_grid
    b_rest = set_grid_pose(ctx.belief, 0, T_rest)
    m, g = b_rest.models, b_rest.models.grid
    opt = np.asarray(volumes.optimistic(m))[0]
    held = np.asarray(volumes.plausible_volumes(b_rest))[0] | opt
    cols = np.argwhere(opt.any(axis=2))
    k_top = int(np.flatnonzero(held.any(axis=(0, 1))).max())
    T = np.asarray(m.T_world_grid, np.float64)[0]
    layers = [np.c_[cols, np.full(len(cols), k)] for k in range(k_top + 1, k_top + 4)]  # within the 2 cm lift
    pts = T[:3, 3] + np.asarray(g.origin_m) + (np.concatenate(layers) + 0.5) * g.voxel_m
    idx = _ws_index(b_rest, pts)
    own = np.asarray(workspace_cons(b_rest, exact=False))[0]  # the held object's own space is exempt anyway
    idx = idx[~own[idx[:, 0], idx[:, 1], idx[:, 2]]]
    assert len(idx) > 0
    ctx.belief = _mark_unseen(ctx.belief, idx)
    later = set_grid_pose(ctx.belief, 0, T_rest)
    assert "never-observed-free" in lift_sweep_problem(later, 0, cfg.lift_m, slide_m=p.slide_m)
    assert lift_sweep_problem(p.lift_belief, 0, cfg.lift_m, slide_m=p.slide_m) == ""

    assert put_back(ctx, p, cfg) == ""
    assert world.held is None and ctx.held_slot is None and world.audit.collisions == []
    now = world.truth.object_poses()[0]
    np.testing.assert_allclose(now[:3, 3], start[:3, 3], atol=3e-3)
