"""rearrange(i) in the sims World: a reconstructed box in front of a taller, partly hidden box is its blocker; it is
moved to a sampled placement clear of the target's sweep volume and vision cone, with zero ground-truth
collisions, after which the target has no blocker and is fully revealed."""

from __future__ import annotations

import contextlib
import dataclasses

import numpy as np
import pytest

from jaxrecon.perception import order
from jaxrecon.perception.grid import VoxelGrid
from jaxrecon.planning.primitives import Planner, rearrange, reconstruct, slot_points
from jaxrecon.planning.reach import meetable, reachable_placements, top_m
from jaxrecon.planning.rearrange import RearrangeConfig, blockers, sweep_and_cone
from sims.geometry import points_inside
from sims.instances import Instance, ObjectSpec
from sims.world import World

FRONT = ObjectSpec("box", (0.06, 0.0, 0.046), 0.0, size=(0.05, 0.05, 0.09))  # slot 0: the blocker
BEHIND = ObjectSpec("box", (0.26, 0.03, 0.076), 0.0, size=(0.06, 0.06, 0.15))  # slot 1: the target


@pytest.fixture(scope="module")
def scene(paper):
    instance = Instance(name="blocker", n_objects=2, level=1, objects=(FRONT, BEHIND))
    world = World(instance, paper.shelf, paper.camera)
    ctx = Planner.create(world, seed=1, time_limit_s=3.0)
    yield world, ctx
    world.close()


ONE_BOX = ObjectSpec("box", (0.06, 0.0, 0.061), 0.0, size=(0.05, 0.05, 0.12))  # alone on the shelf


@contextlib.contextmanager
def one_box(paper):
    """(world, planner, slot) of :data:`ONE_BOX` alone on the shelf, marked reconstructed in the belief."""
    instance = Instance(name="one-box", n_objects=1, level=1, objects=(ONE_BOX,))
    with World(instance, paper.shelf, paper.camera) as world:
        ctx = Planner.create(world, seed=0)
        j = int(np.flatnonzero(np.asarray(ctx.belief.models.label) >= 0)[0])
        ctx.belief = dataclasses.replace(ctx.belief, status=order.mark_reconstructed(ctx.belief.status, j))
        yield world, ctx, j


def codes(ctx) -> np.ndarray:
    return np.asarray(order.status_codes(ctx.belief.status))


def test_a_partly_hidden_target_is_refused_until_its_blocker_is_reconstructed(scene):
    world, ctx = scene
    assert codes(ctx)[0] == order.REVEALED and codes(ctx)[1] == order.PARTIAL
    r = rearrange(ctx, 1)
    assert r.status == "refused" and "[0]" in r.reason and "not reconstructed" in r.reason, r.reason
    assert world.audit.motions == 0


def test_an_object_only_in_the_tool_corridor_blocks_only_when_it_can_be_moved(scene, monkeypatch):
    """An object whose volume meets the target's tool corridor but not its sweep is a blocker when reconstructed
    (it is moved away) and is left where it is otherwise (``corridor_left``: the pick's checker decides)."""
    from jaxrecon.planning import rearrange as R

    world, ctx = scene
    b = ctx.belief
    assert codes(ctx)[0] == order.REVEALED and codes(ctx)[1] == order.PARTIAL
    assert blockers(b, ctx.env.camera, 0) == ([], blockers(b, ctx.env.camera, 0)[1])  # nothing before
    real = R._corridor_obstacles

    def corridor_meets_1(belief, i, cons_ws, lift_m, corridor_m):
        out = np.zeros_like(real(belief, i, cons_ws, lift_m, corridor_m))
        out[1] = cons_ws[1]  # as if all of object 1 were in the corridor
        return out

    monkeypatch.setattr(R, "_corridor_obstacles", corridor_meets_1)
    hit, details = blockers(b, ctx.env.camera, 0)
    assert hit == [] and details["corridor_left"] == [1]
    real_codes = order.status_codes(b.status)
    as_if = np.where(np.arange(len(real_codes)) == 1, order.RECONSTRUCTED, real_codes)
    monkeypatch.setattr(order, "status_codes", lambda status: as_if)  # as if object 1 were reconstructed
    hit, details = blockers(b, ctx.env.camera, 0)
    assert hit == [1] and details["corridor_left"] == []


def test_reachable_placements_avoid_the_region_and_can_be_pushed_in_from_the_front(scene):
    from jaxrecon.perception import volumes
    from jaxrecon.planning import placement

    _, ctx = scene
    b = ctx.belief
    sweep, cone = sweep_and_cone(b, ctx.env.camera, 1)
    cfg = RearrangeConfig()
    free = reachable_placements(b, 0, sweep | cone, cfg, ctx.floor_band_m)
    assert free.shape == (len(cfg.yaws), *b.config.workspace.shape[:2])
    assert 0 < free.sum() < free.size
    # Reference: the kernel at the placement covers no blocked cell of the map with the avoided region, and placed
    # at every cell from the front row up to the placement none of the map without it (the push may cross the
    # region, which is free space to pass through); off-map cells count as blocked except in front of the opening.
    cleared = dataclasses.replace(
        b, net_occluded=volumes.floor_cleared(b.net_occluded, ctx.floor_band_m, b.config.workspace.voxel_m)
    )
    kw = dict(wall_margin_m=cfg.wall_margin_m, clearance_m=cfg.clearance_m)
    region = meetable(b, 0, sweep | cone, cfg.clearance_m)  # the part of the region object 0 can meet
    cmap = np.asarray(placement.collision_map(cleared, 0, region, **kw))
    lane = np.asarray(placement.collision_map(cleared, 0, None, **kw))
    kernels = np.asarray(placement.footprints(b.models, 0, np.asarray(cfg.yaws), masks=volumes.plausible_volumes(b)))
    c = (kernels.shape[1] - 1) // 2
    X, Y = cmap.shape

    def covers_blocked(m, k, i, j, final):
        for a, bb in zip(*np.nonzero(kernels[k])):
            p, q = i + a - c, j + bb - c
            if not 0 <= q < Y or p >= X or (p < 0 and final) or (p >= 0 and m[p, q]):
                return True
        return False

    rng = np.random.default_rng(0)
    cells = np.argwhere(free)
    for k, i, j in cells[rng.choice(len(cells), size=min(25, len(cells)), replace=False)]:
        assert not covers_blocked(cmap, k, i, j, True)
        assert not any(covers_blocked(lane, k, i2, j, False) for i2 in range(-c - 1, i))
    # No free placement puts the reference point on a column of the avoided region (of the part it can meet).
    assert not np.any(free & region.any(axis=2)[None])
    # A slab across part of the opening: avoided, the push may cross it; as an obstacle, it blocks the push too,
    # so fewer placements (those behind it are lost), each one of the others.
    slab = np.zeros_like(sweep)
    slab[:4, 30:50] = True
    crossed = reachable_placements(b, 0, slab, cfg, ctx.floor_band_m)
    blocked = reachable_placements(b, 0, np.zeros_like(slab), cfg, ctx.floor_band_m, obstacles=slab)
    assert blocked.sum() < crossed.sum() and not (blocked & ~crossed).any()
    slab_map = np.asarray(placement.collision_map(cleared, 0, slab, **kw))
    lost = np.argwhere(crossed & ~blocked)
    for k, i, j in lost[rng.choice(len(lost), size=min(10, len(lost)), replace=False)]:  # each: its push meets it
        assert any(covers_blocked(slab_map, k, i2, j, False) for i2 in range(-c - 1, i))


def test_only_the_part_of_the_avoided_region_an_object_can_meet_blocks_its_placement(scene):
    """A placed object stands on the floor and reaches no higher than its top: a region over the whole floor wholly
    above its top plus the clearance blocks none of its placements (the same as nothing avoided), while the layer
    just below that height blocks every one; as an obstacle (space that is not free) the high region still blocks
    every column."""
    _, ctx = scene
    b = ctx.belief
    cfg = RearrangeConfig()
    ws = b.config.workspace
    bottoms = ws.origin_m[2] + np.arange(ws.shape[2]) * ws.voxel_m  # (Z,) layer bottoms, metres
    limit = top_m(b, 0) + cfg.clearance_m
    assert 0.09 < top_m(b, 0) < 0.12  # the 9 cm box's top, with the volume's slack
    none = np.zeros(ws.shape, bool)
    free = reachable_placements(b, 0, none, cfg, ctx.floor_band_m)
    assert free.any()
    above = np.broadcast_to(bottoms >= limit, ws.shape).copy()
    assert above.any() and not meetable(b, 0, above, cfg.clearance_m).any()
    np.testing.assert_array_equal(reachable_placements(b, 0, above, cfg, ctx.floor_band_m), free)
    just_below = np.broadcast_to(bottoms == bottoms[bottoms < limit].max(), ws.shape).copy()
    np.testing.assert_array_equal(meetable(b, 0, just_below, cfg.clearance_m), just_below)
    assert not reachable_placements(b, 0, just_below, cfg, ctx.floor_band_m).any()
    assert not reachable_placements(b, 0, none, cfg, ctx.floor_band_m, obstacles=above).any()


def _cons(b):
    from jaxrecon.perception import volumes

    return volumes.conservative_in_shelf(b)


def test_rearrange_moves_the_reconstructed_blocker_safely(scene):
    world, ctx = scene
    r0 = reconstruct(ctx, 0)
    assert r0.status == "ok", r0.reason
    assert world.audit.collisions == []
    start = world.truth.object_poses()[0].copy()
    target = world.truth.object_poses()[1].copy()
    grid_before = np.asarray(ctx.belief.models.T_world_grid[0], np.float64)
    hit, _ = blockers(ctx.belief, ctx.env.camera, 1)
    assert hit == [0]
    r = rearrange(ctx, 1)
    assert world.audit.collisions == []
    assert world.held is None
    assert r.status == "ok", r.reason
    assert list(r.details["moved"]) == [0]
    now = world.truth.object_poses()
    assert np.linalg.norm(now[0][:2, 3] - start[:2, 3]) > 0.03  # the blocker moved
    np.testing.assert_allclose(now[1], target, atol=1e-9)  # the target did not
    # The belief moved the blocker's model with it: the true box sits in its grid as before (within IK error).
    rel_before = np.linalg.inv(grid_before) @ start
    rel_after = np.linalg.inv(np.asarray(ctx.belief.models.T_world_grid[0], np.float64)) @ now[0]
    np.testing.assert_allclose(rel_after, rel_before, atol=3e-3)
    # The blocker's true box now lies outside the target's sweep and vision cone (the workspace voxels).
    b = ctx.belief
    sweep, cone = sweep_and_cone(b, ctx.env.camera, 1)
    ws = b.config.workspace
    centres = ws.centres_np()[sweep | cone]
    inside = points_inside(world.instance.objects[0], now[0], centres, pad_m=ws.voxel_m / 2)
    assert not inside.any()
    assert blockers(b, ctx.env.camera, 1)[0] == []
    assert codes(ctx)[1] == order.REVEALED


def test_the_vision_cone_is_the_space_on_lines_of_sight_to_seen_voxels():
    """Against the definition on a hand-made camera: a voxel is in the cone iff it lies nearer than a seen voxel
    on that voxel's line of sight (up to the splat of the seen voxel's projected half-diagonal)."""
    from jaxrecon.env import CameraInfo, CameraIntrinsics
    from jaxrecon.planning.rearrange import vision_cone

    # Camera at the origin looking along world +x (OpenCV: z forward = world x, x right = world -y, y down = -z).
    T_world_cam = np.eye(4)
    T_world_cam[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    intr = CameraIntrinsics(width=64, height=64, fx=64.0, fy=64.0, cx=31.5, cy=31.5, near_m=0.01, far_m=5.0)
    camera = CameraInfo(intrinsics=intr, T_world_cam=T_world_cam)
    voxel = 0.01
    axes = [np.arange(40) * voxel + 0.5 + voxel / 2, (np.arange(20) - 10) * voxel + voxel / 2]
    centres = np.stack(np.meshgrid(axes[0], axes[1], axes[1], indexing="ij"), -1)  # x 0.5-0.9, y and z +-0.1
    seen = np.zeros(centres.shape[:3], bool)
    seen[30, 12, 12] = True  # one seen voxel at x = 0.805
    cone = vision_cone(centres, voxel, seen, camera)
    target = centres[30, 12, 12]
    # The segment from the camera to the seen voxel: every voxel it passes through (sampled) is in the cone.
    for t in np.linspace(0.7, 0.98, 15):
        p = target * t
        idx = tuple(np.floor((p - centres[0, 0, 0] + voxel / 2) / voxel).astype(int))
        assert cone[idx], (t, idx)
    assert not cone[30:].any()  # nothing at or behind the seen voxel's depth
    # Far from the line of sight (more than the splat and a voxel away, in angle), nothing.
    dirs = centres / np.linalg.norm(centres, axis=-1, keepdims=True)
    off = np.degrees(np.arccos(np.clip(dirs @ (target / np.linalg.norm(target)), -1, 1)))
    assert not cone[off > 3.0].any()
    assert cone.sum() < 0.05 * cone.size


def test_the_tool_corridor_is_the_voxels_near_the_tools_lines():
    """Against brute force: a voxel cube is in the corridor iff it comes within the radius of the tcp's lines
    (along x from in front of the shelf to the face point, at heights from the face's up to the lift's) and
    reaches less than ``TOOL_BEHIND_M`` behind the face's plane."""
    from jaxrecon.planning.rearrange import TOOL_BEHIND_M, tool_corridor

    grid = VoxelGrid((0.0, -0.1, 0.0), 0.01, (20, 20, 15))
    face, lift, radius = np.array([0.123, 0.004, 0.061]), 0.02, 0.025
    got = tool_corridor(grid.centres_np(), grid.voxel_m, face, lift, radius)
    xs, zs = np.arange(-0.05, face[0] + 1e-9, 5e-4), np.arange(face[2], face[2] + lift + 1e-9, 5e-4)
    pts = np.stack(np.meshgrid(xs, [face[1]], zs, indexing="ij"), -1).reshape(-1, 3)
    c = grid.centres_np().reshape(-1, 3)
    gap = np.maximum(np.abs(c[:, None] - pts[None]) - grid.voxel_m / 2, 0)
    true = np.sqrt((gap**2).sum(-1)).min(1).reshape(grid.shape)
    behind = (c[:, 0] - grid.voxel_m / 2 - face[0]).reshape(grid.shape)  # how far the cube reaches past the face
    sure = (np.abs(true - radius) > 1e-3) & (np.abs(behind - TOOL_BEHIND_M) > 1e-3)  # the brute force samples
    want = (true < radius) & (behind < TOOL_BEHIND_M)
    assert got[sure].sum() > 50 and np.array_equal(got[sure], want[sure])
    assert (want & (behind > 0)).any()  # the cubes just behind the face's plane are in it
    assert not got[face[0] + TOOL_BEHIND_M + 0.005 <= grid.centres_np()[..., 0]].any()  # nothing farther behind


def test_a_refused_lowering_retracts_out_of_the_shelf_and_puts_the_object_back(paper, monkeypatch):
    """When the lowering at a placement is refused after the insertion (here: its lift check refuses once), the
    robot backs out along the insertion before anything else, so the recovery plans from outside the shelf: the
    object goes back where it stood, with zero ground-truth collisions and the cup empty."""
    from jaxrecon.planning import grasping
    from jaxrecon.planning.rearrange import move_object, plan_placement

    with one_box(paper) as (world, ctx, j):
        cfg = RearrangeConfig()
        goal, why = plan_placement(ctx, j, np.zeros(ctx.belief.config.workspace.shape, bool), cfg)
        assert goal is not None, why
        calls = []
        check = grasping.lift_sweep_problem

        def refuse_once_when_placing(belief, slot, lift_m, slide_m=0.0):
            calls.append(slot)
            return "refused for the test" if len(calls) == 2 else check(belief, slot, lift_m, slide_m)  # 1: the pick's

        monkeypatch.setattr(grasping, "lift_sweep_problem", refuse_once_when_placing)
        why = move_object(ctx, j, goal, cfg)
        assert "refused for the test" in why and "retracted out of the shelf" in why and "object put back" in why
        assert len(calls) == 3  # the pick, the refused lowering, the put-back's lowering
        assert world.audit.collisions == []
        assert world.held is None and ctx.held_slot is None
        assert np.allclose(world.truth.object_poses()[0][:3, 3], ONE_BOX.position, atol=2e-3)  # where it stood


def test_a_placement_deeper_in_the_objects_own_lane_is_validated_and_made(paper):
    """A placement straight behind where the object stands: the placement's retreat ends with the tool where the
    object stands now, which is empty once it is picked. ``placement_end`` checks the family on the shelf after the
    placement, so it finds one (on the shelf as it is now, every end configuration would meet the box); the move
    executes with zero ground-truth collisions and sets the box down there."""
    from jaxrecon.planning.grasping import place_poses, placement_end
    from jaxrecon.planning.primitives import grasp_point, tcp_pose
    from jaxrecon.planning.rearrange import move_object

    instance = Instance(name="one-box", n_objects=1, level=1, objects=(ONE_BOX,))
    with World(instance, paper.shelf, paper.camera) as world:
        ctx = Planner.create(world, seed=0, time_limit_s=10.0)  # RRT out of a deep place: slack for a loaded machine
        j = int(np.flatnonzero(np.asarray(ctx.belief.models.label) >= 0)[0])
        r = reconstruct(ctx, j)  # its place is seen empty while it is out
        assert r.status == "ok", r.reason
        cfg = RearrangeConfig()
        b = ctx.belief
        T_grid = np.asarray(b.models.T_world_grid, np.float64)[j]
        T_tcp_grid = np.linalg.inv(tcp_pose(grasp_point(b, j) - [cfg.standoff_m, 0, 0])) @ T_grid
        deep = (float(T_grid[0, 3]) + 0.14, float(T_grid[1, 3]), 0.0)
        goal = place_poses(b, j, ctx.placed_pose(j, deep), T_tcp_grid, cfg, None)
        assert goal.T_retreat[0, 3] > ONE_BOX.position[0] - 0.025  # the retreat ends where the box stands now
        q_end = placement_end(ctx, j, goal, cfg.goal_seeds)
        assert q_end is not None
        ctx.checker.update(b)
        assert not np.asarray(ctx.checker.check(q_end[None]).free)[0]  # with the box where it stands now
        why = move_object(ctx, j, dataclasses.replace(goal, q_end=q_end), cfg)
        assert why == "", why
        assert world.audit.collisions == [] and world.held is None
        np.testing.assert_allclose(world.truth.object_poses()[0][:2, 3], np.asarray(ONE_BOX.position[:2]) + [0.14, 0.0],
                                   atol=3e-3)  # fmt: skip


def test_a_low_wall_across_the_shelf_is_passed_over_at_the_lowest_carry_height_that_clears_it(paper):
    """With a (pretend) 6 cm wall across the whole opening, no placement is reachable
    at the lift; carried higher, the push lane only meets what reaches above the carried bottom. The placement
    plan takes the lowest of ``carry_m`` that clears the wall (8 cm: its bottom less the 1 cm clearance above the
    wall's top layer), every reachable placement's push is clear in that lane's map (a reference walk), and the
    move executes the carry with zero ground-truth collisions, the object set down where planned."""
    from jaxrecon.perception import volumes
    from jaxrecon.planning import placement
    from jaxrecon.planning.reach import carry_heights
    from jaxrecon.planning.rearrange import move_object, plan_placement

    with one_box(paper) as (world, ctx, j):
        b = ctx.belief
        ws = b.config.workspace
        wall = np.zeros(ws.shape, bool)
        wall[:3, :, :6] = True  # rows 0-2 (x < 3 cm), every column, 0-6 cm high
        cfg = RearrangeConfig()
        none = np.zeros_like(wall)
        assert not reachable_placements(b, j, none, cfg, ctx.floor_band_m, obstacles=wall).any()
        assert carry_heights(b, j, cfg) == list(cfg.carry_m)  # 12 cm + 14 cm + 1 cm fits under the 30 cm ceiling
        low = [
            h
            for h in (0.04, 0.06)
            if reachable_placements(b, j, none, cfg, ctx.floor_band_m, carry_m=h, obstacles=wall).any()
        ]
        assert low == []
        free = reachable_placements(b, j, none, cfg, ctx.floor_band_m, carry_m=0.08, obstacles=wall)
        assert free.any()
        # Reference walk: the final kernel clears the full map, every kernel on the way in clears the lane's map.
        cleared = dataclasses.replace(
            b, net_occluded=volumes.floor_cleared(b.net_occluded, ctx.floor_band_m, ws.voxel_m)
        )
        kw = dict(wall_margin_m=cfg.wall_margin_m, clearance_m=cfg.clearance_m)
        cmap = np.asarray(placement.collision_map(cleared, j, wall, **kw))
        bottom = float(slot_points(b, j, _cons(b)[j])[:, 2].min()) - ws.voxel_m / 2  # the held volume's bottom
        lane = np.asarray(placement.collision_map(cleared, j, wall, above_m=bottom + 0.08 - cfg.clearance_m, **kw))
        assert not lane[:3, 10:30].any() and cmap[:3].all()  # the wall's top layer (5-6 cm) is below the lane's
        kernels = np.asarray(
            placement.footprints(b.models, j, np.asarray(cfg.yaws), masks=volumes.plausible_volumes(b))
        )
        c = (kernels.shape[1] - 1) // 2
        X, Y = cmap.shape

        def covers(m, k, i, jj, final):
            for a, bb in zip(*np.nonzero(kernels[k])):
                p, q = i + a - c, jj + bb - c
                if not 0 <= q < Y or p >= X or (p < 0 and final) or (p >= 0 and m[p, q]):
                    return True
            return False

        cells = np.argwhere(free)
        for k, i, jj in cells[np.random.default_rng(0).choice(len(cells), size=min(15, len(cells)), replace=False)]:
            assert not covers(cmap, k, i, jj, True)
            assert not any(covers(lane, k, i2, jj, False) for i2 in range(-c - 1, i))
        goal, why = plan_placement(ctx, j, none, cfg, obstacles=wall)
        assert goal is not None, why
        assert goal.carry_m == 0.08 and goal.T_carry is not None
        np.testing.assert_allclose(goal.T_carry[2, 3] - goal.T_rest[2, 3], 0.08)
        np.testing.assert_allclose(goal.T_out[2, 3], goal.T_carry[2, 3])
        before = world.truth.object_poses()[0]
        z0 = before[2, 3]
        expected = goal.T_world_grid @ np.linalg.inv(np.asarray(b.models.T_world_grid[j], np.float64)) @ before
        why = move_object(ctx, j, goal, cfg)
        assert why == "", why
        assert world.audit.collisions == [] and world.held is None
        now = world.truth.object_poses()[0]
        np.testing.assert_allclose(now[:3, 3], expected[:3, 3], atol=3e-3)  # where planned, within IK error
        assert abs(now[2, 3] - z0) < 2e-3  # set down on the floor


def _box_bottom(spec: ObjectSpec, T_true: np.ndarray) -> float:
    """The true box's lowest corner height, metres."""
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * np.asarray(spec.size)
    return float((0.5 * corners @ T_true[2, :3] + T_true[2, 3]).min())


def test_an_object_set_down_high_is_set_down_at_its_first_height_next_time(paper):
    """Each set-down carries the IK's small error (up to 1 mm) into the object's belief pose, and turning that pose
    about the vertical keeps it: over many moves such errors add up to a corner pressed into the floor. Here one
    placement is made 1.5 mm high on purpose (the box floats that much when released); the next placement, turned
    by a yaw, is planned upright at the height the box first stood at, and the box rests there again."""
    from jaxrecon.planning.rearrange import move_object, plan_placement

    with one_box(paper) as (world, ctx, j):
        cfg = RearrangeConfig()
        avoid = np.zeros(ctx.belief.config.workspace.shape, bool)
        z0 = float(ctx.belief.models.T_world_grid[j, 2, 3])
        bottom0 = _box_bottom(ONE_BOX, world.truth.object_poses()[0])
        goal, why = plan_placement(ctx, j, avoid, cfg)
        assert goal is not None, why
        high = goal.T_world_grid.copy()
        high[2, 3] += 0.0015
        assert move_object(ctx, j, dataclasses.replace(goal, T_world_grid=high), cfg) == ""
        assert _box_bottom(ONE_BOX, world.truth.object_poses()[0]) - bottom0 > 1e-3  # really set down high
        assert float(ctx.belief.models.T_world_grid[j, 2, 3]) - z0 > 1e-3  # and the belief knows it
        assert ctx.rest_z_m[j] == pytest.approx(z0)
        goal2, why = plan_placement(ctx, j, avoid, cfg)
        assert goal2 is not None, why
        np.testing.assert_allclose(goal2.T_world_grid[2, :3], [0, 0, 1], atol=1e-9)  # planned upright
        assert goal2.T_world_grid[2, 3] == pytest.approx(z0)  # at the first height
        assert move_object(ctx, j, goal2, cfg) == ""
        assert abs(_box_bottom(ONE_BOX, world.truth.object_poses()[0]) - bottom0) < 5e-4
        assert world.audit.collisions == []


def test_a_lowering_that_would_end_below_the_planned_rest_is_refused_and_the_robot_backs_out(paper):
    """The executed set-down is compared with the planned rest before lowering: a goal whose grid pose is 2 mm
    above where its tcp poses put the object (as an IK error of 2 mm would) is refused, the robot retracts out of
    the shelf still holding the object, and the put-back sets it down where it stood, with zero ground-truth
    collisions."""
    from jaxrecon.planning.grasping import pick, place, place_poses, put_back, set_down_drop
    from jaxrecon.planning.rearrange import plan_placement

    with one_box(paper) as (world, ctx, j):
        cfg = RearrangeConfig()
        goal, why = plan_placement(ctx, j, np.zeros(ctx.belief.config.workspace.shape, bool), cfg)
        assert goal is not None, why
        T = goal.T_world_grid
        raised = T.copy()
        raised[2, 3] += 0.002
        assert set_down_drop(ctx.belief, j, raised, T) == pytest.approx(0.002, abs=1e-9)
        assert set_down_drop(ctx.belief, j, T, T) == pytest.approx(0.0, abs=1e-12)
        p, why = pick(ctx, j, cfg)
        assert p is not None, why
        real = place_poses(ctx.belief, j, T, ctx.T_tcp_grid, cfg)
        why = place(ctx, dataclasses.replace(real, T_world_grid=raised, q_end=goal.q_end), cfg)
        assert "below the planned rest" in why and "retracted out of the shelf" in why, why
        assert ctx.held_slot == j and world.held == 0
        assert put_back(ctx, p, cfg) == ""
        assert world.held is None
        assert world.audit.collisions == []
        assert np.allclose(world.truth.object_poses()[0][:3, 3], ONE_BOX.position, atol=2e-3)


def test_a_cone_only_blocker_with_no_placement_is_left_where_it_is(paper, monkeypatch):
    """A reconstructed object that meets only the target's vision cone (not its sweep or corridor) and has no
    placement is kept in place (``cone_kept``): rearrange is "ok" and nothing moves. The same object in the sweep,
    or with ``keep_cone_blockers`` off, fails with the placement's reason. ``blockers`` names a reconstructed
    object in the cone only as ``cone_only``, and one in the sweep not."""
    from jaxrecon.planning import rearrange as R

    instance = Instance(name="blocker", n_objects=2, level=1, objects=(FRONT, BEHIND))
    with World(instance, paper.shelf, paper.camera) as world:
        ctx = Planner.create(world, seed=1, time_limit_s=3.0)
        a = 0
        ctx.belief = dataclasses.replace(ctx.belief, status=order.mark_reconstructed(ctx.belief.status, a))
        b = ctx.belief
        cons = R._centre_sampled(b)
        none = np.zeros(b.config.workspace.shape, bool)
        monkeypatch.setattr(R, "_corridor_obstacles", lambda belief, i, cons_ws, lift_m, corridor_m: 0 * cons_ws)
        monkeypatch.setattr(R, "extraction_hits", lambda *args: ([], 0, ""))
        monkeypatch.setattr(R, "sweep_and_cone", lambda *args, **kw: (none, cons[a]))  # a in the cone only
        hit, details = blockers(b, ctx.env.camera, 1)
        assert hit == [a] and details["cone_only"] == [a]
        monkeypatch.setattr(R, "plan_placement", lambda *args, **kw: (None, "no placement for the test"))
        n = world.audit.motions
        r = rearrange(ctx, 1)
        assert r.status == "ok" and r.details["cone_kept"] == [a] and r.details["moved"] == {}, r.reason
        assert f"keeps objects [{a}]" in r.reason and world.audit.motions == n
        r = R.rearrange(ctx, 1, dataclasses.replace(RearrangeConfig(), keep_cone_blockers=False))
        assert r.status == "failed" and "no placement for the test" in r.reason, r.reason
        monkeypatch.setattr(R, "sweep_and_cone", lambda *args, **kw: (cons[a], none))  # a in the sweep
        hit, details = blockers(b, ctx.env.camera, 1)
        assert hit == [a] and details["cone_only"] == []
        r = rearrange(ctx, 1)
        assert r.status == "failed" and "no placement for the test" in r.reason and r.details["cone_kept"] == []
        assert world.audit.motions == n and world.audit.collisions == []
