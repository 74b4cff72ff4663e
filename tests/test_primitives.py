"""Primitives in the sims World on a 3-box scene: refuse a partly hidden target; rearrange's blockers and its
refusal for an unreconstructed blocker; and reconstruct(0) end to end with zero ground-truth collisions."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from jaxrecon.perception import order
from jaxrecon.perception.belief import with_unobserved
from jaxrecon.planning.primitives import Planner, ReconstructConfig, rearrange, reconstruct
from sims.instances import Instance, ObjectSpec
from sims.world import World

# Object 1 stands behind object 2 (partly hidden); object 0 stands alone in front, nothing within its grid's reach.
FRONT = ObjectSpec("box", (0.06, 0.0, 0.046), 0.0, size=(0.05, 0.05, 0.09))
BEHIND = ObjectSpec("box", (0.23, 0.22, 0.061), 0.0, size=(0.06, 0.06, 0.12))
SIDE = ObjectSpec("box", (0.07, 0.22, 0.046), 0.0, size=(0.05, 0.05, 0.09))


@pytest.fixture(scope="module")
def scene(paper):
    instance = Instance(name="three-boxes", n_objects=3, level=1, objects=(FRONT, BEHIND, SIDE))
    world = World(instance, paper.shelf, paper.camera)
    ctx = Planner.create(world, seed=0, time_limit_s=3.0)
    yield world, ctx
    world.close()


def codes(ctx) -> np.ndarray:
    return np.asarray(order.status_codes(ctx.belief.status))


def test_refuses_a_partly_hidden_target(scene):
    world, ctx = scene
    assert codes(ctx)[1] != order.REVEALED
    r = reconstruct(ctx, 1)
    assert r.status == "refused" and "not fully revealed" in r.reason, r.reason
    assert r.motions == 0 and world.audit.motions == 0


def test_rearrange_refuses_when_a_blocker_is_not_reconstructed(scene):
    world, ctx = scene
    r = rearrange(ctx, 1)
    assert r.status == "refused" and "[2]" in r.reason, r.reason
    assert r.details["blockers"] == [2]
    assert world.audit.motions == 0


def test_rearrange_of_an_unblocked_object_is_ok_without_motion(scene):
    world, ctx = scene
    n = world.audit.motions
    r = rearrange(ctx, 0)
    assert r.status == "ok" and r.details["blockers"] == [], (r.reason, r.details)
    assert world.audit.motions == n


def test_no_primitive_starts_while_the_robot_holds_an_object(scene):
    """After a recovery that failed, the robot may still hold an object; every primitive plans with an empty cup,
    so each refuses (nothing moves) until the held object is dealt with."""
    from jaxrecon.planning.grasping import GraspConfig, pick

    world, ctx = scene
    n = world.audit.motions
    ctx.held_slot = 2
    try:
        for r in (reconstruct(ctx, 0), rearrange(ctx, 0)):
            assert r.status == "refused" and "holds object 2" in r.reason, r.reason
        p, why = pick(ctx, 0, GraspConfig())
        assert p is None and "holds object 2" in why
    finally:
        ctx.held_slot = None
    assert world.audit.motions == n


def test_unseen_surface_counts_unseen_voxels_next_to_observed_empty_space(scene):
    from jaxrecon.perception import volumes
    from jaxrecon.planning.primitives import unseen_surface_count

    _, ctx = scene
    belief = ctx.belief
    cons = np.asarray(volumes.conservative_in_shelf(belief))[0]
    weight, tsdf = np.asarray(belief.models.weight[0]), np.asarray(belief.models.tsdf[0])
    unseen = cons & (weight == 0)
    empty = np.pad((weight > 0) & (tsdf > 0), 1, constant_values=True)
    near = np.zeros_like(empty)
    for axis in range(3):
        for shift in (-1, 1):
            near |= np.roll(empty, shift, axis=axis)
    want = int(np.count_nonzero(unseen & near[1:-1, 1:-1, 1:-1]))
    assert unseen_surface_count(belief, 0) == want
    assert 0 < want < np.count_nonzero(unseen)  # after one view, the box's unseen inside is not surface


def test_refuses_a_target_whose_extraction_sweep_meets_unrevealed_space(scene):
    """The same belief with a small block of never-observed-free space put in front of object 0, at the height it
    is pulled out: reconstruct refuses, naming it, and nothing moves."""
    world, ctx = scene
    b = ctx.belief
    ws = b.config.workspace
    c = ws.centres_np()
    block = (c[..., 0] < 0.02) & (np.abs(c[..., 1]) < 0.015) & (np.abs(c[..., 2] - 0.06) < 0.015)
    assert block.sum() > 0
    edited = with_unobserved(b, block)
    n = world.audit.motions
    r = reconstruct(dataclasses.replace(ctx, belief=edited), 0)
    assert r.status == "refused" and "never-observed-free" in r.reason, r.reason
    assert world.audit.motions == n


def test_the_extraction_check_meets_a_neighbours_observed_surface(scene):
    """A slot not yet reconstructed, given object 0's grid and a block of voxels observed in front of object 0's
    face at its height: the pull meets it."""
    from jaxrecon.perception import volumes
    from jaxrecon.planning.primitives import extraction_hits, slot_points, with_grasp_cuts

    _, ctx = scene
    b = with_grasp_cuts(ctx.belief, 0, 0.16)
    assert extraction_hits(b, 0, 0.02, ctx.floor_band_m)[:2] == ([], 0)
    m = b.models
    g = m.grid
    opt = np.asarray(volumes.optimistic(m))[0]
    front_x = slot_points(b, 0, opt)[:, 0].min()
    c = g.centres_np() + np.asarray(m.T_world_grid[0])[:3, 3]
    block = (c[..., 0] < front_x - 0.02) & (c[..., 0] > front_x - 0.04)
    block &= (np.abs(c[..., 1]) < 0.01) & (np.abs(c[..., 2] - 0.046) < 0.01)
    assert block.sum() > 0
    k = int(np.flatnonzero(np.asarray(m.label) < 0)[0])

    def with_block(tsdf_value: float, weight: float):
        tsdf, w = np.array(m.tsdf), np.array(m.weight)
        tsdf[k], w[k] = 1.0, 1.0
        tsdf[k][block], w[k][block] = tsdf_value, weight
        models = dataclasses.replace(
            m, tsdf=jnp.asarray(tsdf), weight=jnp.asarray(w), label=m.label.at[k].set(k),
            T_world_grid=m.T_world_grid.at[k].set(m.T_world_grid[0]),
        )  # fmt: skip
        return dataclasses.replace(b, models=models)

    assert extraction_hits(with_block(-0.5, 1.0), 0, 0.02, ctx.floor_band_m)[0] == [k]


def test_a_row_the_view_saw_late_is_pulled_from_its_columns_front(scene):
    """Object 0's surface evidence erased from the first three voxels of its front in a band of layers, one row of
    which keeps evidence one voxel further back (a view at a grazing angle sees a flank late, at some heights),
    and a slot on object 0's grid with observed voxels in that row between the column's front and the row's first
    evidence, at the height the lift carries the row to. Under upright prisms that space is object 0's own, so
    the pull does not meet the block (per-row fronts would); the same block two voxels nearer the opening, in
    front of the column's front, is met."""
    from jaxrecon.perception import volumes
    from jaxrecon.planning.primitives import extraction_hits, with_grasp_cuts

    _, ctx = scene
    b = with_grasp_cuts(ctx.belief, 0, 0.16)
    m = b.models
    g = m.grid
    v = g.voxel_m
    ev = np.asarray(volumes.surface_evidence(m))[0]
    o = np.asarray(g.origin_m) + np.asarray(m.T_world_grid[0])[:3, 3]
    z0 = int((0.046 - o[2]) // v)
    lift_voxels = int(np.ceil(0.02 / v))  # the lifted row z0 overlaps layer z0 + 3 (a lift of 3.3 voxels)
    ys = np.flatnonzero(ev[:, :, z0].any(axis=0))
    y0 = int(ys[len(ys) // 2])
    xc = int(volumes.observed_front_index(b, 0)[y0, z0])
    assert xc < g.shape[0] - 4 and ev[xc : xc + 3, y0, z0].any()
    tsdf, w = np.array(m.tsdf), np.array(m.weight)
    band = (slice(xc, xc + 3), slice(y0 - 1, y0 + 2), slice(z0 - 1, z0 + lift_voxels + 2))
    w[0][band] = 0.0  # never observed there
    tsdf[0][band] = 1.0
    tsdf[0][xc + 4, y0, z0], w[0][xc + 4, y0, z0] = 0.5, 1.0  # the row's first evidence, further back
    k = int(np.flatnonzero(np.asarray(m.label) < 0)[0])

    def with_block(x: int):
        t, wk = tsdf.copy(), w.copy()
        t[k], wk[k] = 1.0, 1.0
        t[k][x, y0, z0 + lift_voxels - 1], wk[k][x, y0, z0 + lift_voxels - 1] = -0.5, 1.0
        models = dataclasses.replace(
            m, tsdf=jnp.asarray(t), weight=jnp.asarray(wk), label=m.label.at[k].set(k),
            T_world_grid=m.T_world_grid.at[k].set(m.T_world_grid[0]),
        )  # fmt: skip
        return dataclasses.replace(b, models=models)

    late = with_block(xc + 1)
    front = volumes.observed_front_index(late, 0)
    assert front[y0, z0] == xc and np.all(front[y0] == xc)  # the row takes its column's front
    assert np.argmax(np.asarray(volumes.surface_evidence(late.models))[0][:, y0, z0]) == xc + 4
    vols = volumes.plausible_volumes(late)
    assert vols[k].any() and vols[0][xc + 3 :, y0, z0].any()
    assert k not in extraction_hits(late, 0, 0.02, ctx.floor_band_m)[0]
    assert k in extraction_hits(with_block(xc - 1), 0, 0.02, ctx.floor_band_m)[0]


@pytest.mark.parametrize("phase", ["attach", "sensing"])
def test_a_failure_after_the_attach_puts_the_object_back(scene, phase):
    """An injected failure right after the attach, or after the first sensing move: the object is put back where
    it stood (reversed lines, detach, retreat), with zero ground-truth collisions, and is not reconstructed."""
    world, ctx = scene
    start = world.truth.object_poses()[0].copy()
    r = reconstruct(ctx, 0, ReconstructConfig(fail_after=phase))
    assert world.audit.collisions == []
    assert r.status == "failed" and "injected" in r.reason and "object put back" in r.reason, r.reason
    assert world.held is None and ctx.held_slot is None and not r.details["still_held"]
    now = world.truth.object_poses()[0]
    np.testing.assert_allclose(now[:3, 3], start[:3, 3], atol=3e-3)
    np.testing.assert_allclose(now[:3, :3], start[:3, :3], atol=1e-2)
    np.testing.assert_allclose(world.observe().q, world.robot.q_home, atol=1e-6)  # home again, out of view
    assert codes(ctx)[0] == order.REVEALED


def test_reconstruct_the_front_object_end_to_end(scene):
    """Runs last (the scene is shared): grasp, lift, extract, sense at info-gain-chosen poses, put back,
    retreat, with zero ground-truth collisions; the object stands where it stood and is RECONSTRUCTED."""
    world, ctx = scene
    start = world.truth.object_poses()[0].copy()
    assert codes(ctx)[0] == order.REVEALED
    result = reconstruct(ctx, 0)
    assert world.audit.collisions == []
    assert world.held is None
    assert result.status == "ok", result.reason
    now = world.truth.object_poses()[0]
    np.testing.assert_allclose(now[:3, 3], start[:3, 3], atol=3e-3)
    np.testing.assert_allclose(now[:3, :3], start[:3, :3], atol=1e-2)
    assert codes(ctx)[0] == order.RECONSTRUCTED
    unseen, cfg = result.details["unseen"], ReconstructConfig()
    assert len(unseen) >= 2 and result.details["target"] < unseen[0]
    # Sensing stopped at its target or at the bound on poses, with at least three quarters of the unseen surface seen.
    assert unseen[-1] <= result.details["target"] or len(unseen) == cfg.max_waypoints + 1, unseen
    assert unseen[-1] <= max(cfg.unseen_voxels, unseen[0] // 4), unseen
    assert set(result.timings_s) >= {"perception", "motion_planning", "ik", "pose_generation", "info_gain", "execution"}


@pytest.mark.parametrize("r", [1, 2])
def test_dilate_mask_is_a_cube_grown_without_wrapping(r):
    """Against a brute-force oracle: a voxel is set iff some set voxel lies within r along every axis. A mark on
    the last x layer must not reach the first (the back wall's shell is not carried to the opening)."""
    from jaxrecon.planning.primitives import dilate_mask

    rng = np.random.default_rng(r)
    mask = rng.random((7, 6, 5)) < 0.04
    mask[-1, 2, 2] = True
    got = dilate_mask(mask, r)
    on = np.argwhere(mask)
    want = np.zeros_like(mask)
    for idx in np.ndindex(mask.shape):
        want[idx] = bool(np.any(np.all(np.abs(on - np.array(idx)) <= r, axis=1)))
    np.testing.assert_array_equal(got, want)
    lone = np.zeros((7, 6, 5), bool)
    lone[-1, 2, 2] = True
    assert not dilate_mask(lone, r)[0].any()


def test_reconstruct_reveals_what_its_object_hid(paper):
    """A box in the middle of the shelf hides a smaller one behind it. While the front box is held for sensing, its
    shadow falls away from its former place (the sensing centre is mirrored to the other side), so the hidden box
    is seen whole and revealed by the time the front one is back."""
    front = ObjectSpec("box", (0.07, 0.0, 0.061), 0.0, size=(0.06, 0.06, 0.12))
    behind = ObjectSpec("box", (0.21, 0.01, 0.046), 0.0, size=(0.05, 0.05, 0.09))
    instance = Instance(name="hidden-behind", n_objects=2, level=2, objects=(front, behind))
    with World(instance, paper.shelf, paper.camera) as world:
        assert world.truth.visible_pixels()[1] == 0
        ctx = Planner.create(world, seed=0)
        r = reconstruct(ctx, 0)
        assert r.status == "ok", r.reason
        assert world.audit.collisions == []
        c = codes(ctx)
        assert c[0] == order.RECONSTRUCTED
        hidden = [int(s) for s in np.flatnonzero(np.asarray(ctx.belief.models.label) >= 0) if s != 0]
        assert len(hidden) == 1 and c[hidden[0]] == order.REVEALED


def test_a_picks_family_has_its_lift_accepted_by_the_approach_filter(scene):
    """With ``lift_too`` (as the pick asks), the family's filter sees the lift's configurations too: a filter that
    refuses every configuration with the tcp lifted leaves no family, though the same filter passes one without."""
    from jaxrecon.planning import families, grasping
    from jaxrecon.planning.primitives import grasp_point, tcp_pose

    world, ctx = scene
    cfg = grasping.GraspConfig()
    face = grasp_point(ctx.belief, 0)
    T_touch, T_pre = tcp_pose(face - [cfg.standoff_m, 0, 0]), tcp_pose(face - [cfg.pregrasp_m, 0, 0])
    T_lift = T_touch.copy()
    T_lift[2, 3] += cfg.lift_m
    T_out = T_lift.copy()
    T_out[0, 3] -= grasping.out_distance(ctx.belief, 0, cfg.out_margin_m)
    seen = []

    def low_only(qs):
        seen.append(qs)
        return ctx.kin.fk(qs)[:, 2, 3] < T_touch[2, 3] + 0.005  # refuses the tcp lifted by more than 5 mm

    ctx.checker.update(ctx.belief)
    chain = families.family_chain(ctx, T_lift, T_out, T_touch, T_pre, 160, end_walk_free=low_only)
    assert chain is not None
    assert np.all(ctx.kin.fk(chain.lift)[-1, 2, 3] > T_touch[2, 3] + 0.015)  # its lift rises: never filtered
    assert families.family_chain(ctx, T_lift, T_out, T_touch, T_pre, 160, end_walk_free=low_only, lift_too=True) is None
    everything = lambda qs: np.ones(len(qs), bool)  # noqa: E731
    chain = families.family_chain(ctx, T_lift, T_out, T_touch, T_pre, 160, end_walk_free=everything, lift_too=True)
    assert chain is not None


def _true_front_x(obj: ObjectSpec, xy, yaw: float, y_span=None) -> float:
    """World x of the front-most point of an upright box or cylinder centred at ``xy`` turned by ``yaw``; with
    ``y_span`` (lo, hi), of its part between those y (where a cup spanning them first meets it)."""
    if y_span is None:
        if obj.shape == "cylinder":
            return float(xy[0]) - obj.radius
        c, s = np.cos(yaw), np.sin(yaw)
        hx, hy = obj.size[0] / 2, obj.size[1] / 2
        return float(xy[0]) - (abs(c) * hx + abs(s) * hy)
    ys = np.linspace(*y_span, 2001)
    if obj.shape == "cylinder":
        d = obj.radius**2 - (ys - xy[1]) ** 2
        return float(np.min(xy[0] - np.sqrt(d[d >= 0])))
    from jaxrecon.perception.footprint import front_x
    from sims.instances import footprint_polygon

    fx = front_x(footprint_polygon(dataclasses.replace(obj, position=(*xy[:2], 0.0), yaw=yaw)), ys)
    return float(fx[np.isfinite(fx)].min())


def _grasp_gap(b, k: int, obj: ObjectSpec, yaw: float) -> float:
    """How far the grasp point of slot ``k`` stands in front of the true surface the cup first meets."""
    from jaxrecon.planning.primitives import CUP_RADIUS_M, grasp_point

    g = grasp_point(b, k)
    span = (g[1] - CUP_RADIUS_M, g[1] + CUP_RADIUS_M)
    return _true_front_x(obj, obj.position, yaw, span) - g[0]


def test_grasp_points_stand_just_in_front_of_the_true_faces(paper):
    """First view of a box turned 0.4 rad, an aligned box, a cylinder and a long box turned 0.1 rad: each grasp
    point lies in front of the true surface its cup first meets (over the cup's span in y), by at most 2 mm. The
    objects and their grids turned about each object's centre and a frame fused (as after a turned placement): the
    same. Without footprints (the voxel rule), the turned grids' grasp points stay in front of the true faces,
    before the new frame and after."""
    import dataclasses as dc

    from jaxrecon.perception import PerceptionConfig, init_belief, perceive
    from jaxrecon.planning.primitives import grasp_point

    objects = (
        ObjectSpec("box", (0.08, -0.15, 0.046), 0.4, size=(0.05, 0.08, 0.09)),
        ObjectSpec("box", (0.07, 0.02, 0.046), 0.0, size=(0.04, 0.06, 0.09)),
        ObjectSpec("cylinder", (0.08, 0.2, 0.046), 0.0, radius=0.02, height=0.09),
        ObjectSpec("box", (0.09, -0.3, 0.061), 0.1, size=(0.05, 0.1, 0.12)),  # its front layer runs along its face
    )
    instance = Instance(name="faces", n_objects=4, level=1, objects=objects)

    def without_footprints(b):
        return dc.replace(b, models=dc.replace(b.models, footprint_h=jnp.full_like(b.models.footprint_h, -jnp.inf)))

    with World(instance, paper.shelf, paper.camera) as world:
        first = perceive(init_belief(PerceptionConfig.for_shelf(world.shelf)), world.observe())
        for k, obj in enumerate(objects):
            gap = _grasp_gap(first, k, obj, obj.yaw)
            assert 0 < gap <= 2e-3, (k, gap)
        for yaw in (0.3, 0.785, 2.36):
            c, s = np.cos(yaw), np.sin(yaw)
            Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            T = np.asarray(first.models.T_world_grid, np.float64).copy()
            for k, obj in enumerate(objects):
                centre = np.asarray(obj.position)
                T[k, :3, :3] = Rz @ T[k, :3, :3]
                T[k, :3, 3] = Rz @ (T[k, :3, 3] - centre) + centre
                T_obj = np.eye(4)
                a = obj.yaw + yaw
                T_obj[:3, :3] = [[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]]
                T_obj[:3, 3] = centre
                world.truth.set_object_pose(k, T_obj)
            models = dc.replace(first.models, T_world_grid=jnp.asarray(T, jnp.float32))
            stale = dc.replace(first, models=models, moved=first.moved.at[: len(objects)].set(True))
            fresh = perceive(stale, world.observe())
            for k, obj in enumerate(objects):
                true_x = _true_front_x(obj, obj.position, obj.yaw + yaw)
                for b in (stale, fresh):
                    assert true_x - grasp_point(without_footprints(b), k)[0] > 0, (yaw, k)
                gap = _grasp_gap(fresh, k, obj, obj.yaw + yaw)
                assert 0 < gap <= 2e-3, (yaw, k, gap)
