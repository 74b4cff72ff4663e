"""Placement sampling by convolution: numpy reference, hand-made cases, and ground truth on a paper instance."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrecon.env import ShapeError
from jaxrecon.perception import order, volumes
from jaxrecon.perception.belief import PerceptionConfig, init_belief
from jaxrecon.perception.grid import VoxelGrid
from jaxrecon.perception.tsdf import init_models
from jaxrecon.perception.update import perceive
from jaxrecon.planning import placement as P
from sims.instances import footprint_distance, footprint_polygon
from sims.world import World

YAWS = np.linspace(0.0, 2 * math.pi, 16, endpoint=False)


def free_reference(cmap: np.ndarray, kernels: np.ndarray) -> np.ndarray:
    """Loops: free[k, i, j] iff no on kernel cell (a, b) lands on a blocked or off-map cell (i+a-cx, j+b-cy)."""
    X, Y = cmap.shape
    K, kx, ky = kernels.shape
    cx, cy = (kx - 1) // 2, (ky - 1) // 2
    free = np.ones((K, X, Y), bool)
    for k in range(K):
        for a, b in zip(*np.nonzero(kernels[k])):
            for i in range(X):
                for j in range(Y):
                    p, q = i + a - cx, j + b - cy
                    if not (0 <= p < X and 0 <= q < Y) or cmap[p, q]:
                        free[k, i, j] = False
    return free


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_free_placements_match_numpy_reference_jit_and_eager(seed):
    rng = np.random.default_rng(seed)
    X, Y = rng.integers(4, 13, size=2)
    kx, ky = 2 * rng.integers(0, 5, size=2) + 1  # up to 9 > some maps: kernels larger than the map too
    cmap = rng.random((X, Y)) < 0.15
    kernels = rng.random((5, kx, ky)) < 0.3
    kernels[0] = False  # empty footprint: free everywhere
    expected = free_reference(cmap, kernels)
    got = np.asarray(P.free_placements(cmap, kernels))
    with jax.disable_jit():
        eager = np.asarray(P.free_placements(jnp.asarray(cmap), jnp.asarray(kernels)))
    np.testing.assert_array_equal(got, expected)
    np.testing.assert_array_equal(eager, expected)
    assert got[0].all()


def test_one_blocked_cell_excludes_exactly_its_neighbourhood():
    cmap = np.zeros((10, 12), bool)
    cmap[4, 7] = True
    free = np.asarray(P.free_placements(cmap, np.ones((1, 3, 3), bool)))[0]
    expected = np.zeros((10, 12), bool)
    expected[1:-1, 1:-1] = True  # the kernel must stay on the map (off-map counts as blocked)
    expected[3:6, 6:9] = False  # the 3x3 neighbourhood of the blocked cell
    np.testing.assert_array_equal(free, expected)
    # A single-cell kernel is free exactly off the blocked cell.
    np.testing.assert_array_equal(np.asarray(P.free_placements(cmap, np.ones((1, 1, 1), bool)))[0], ~cmap)


def synthetic_models(half_m=(0.03, 0.015, 0.05), centre=(0.15, 0.0, 0.10), yaw=0.3):
    """One slot whose mask is a box of voxels in its grid, the grid turned by ``yaw`` about z."""
    models = init_models(2)
    c = models.grid.centres_np()
    mask = np.all(np.abs(c) < np.asarray(half_m), axis=-1)
    T = np.eye(4, dtype=np.float32)
    T[:3, :3] = [[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]]
    T[:3, 3] = centre
    models = dataclasses.replace(models, T_world_grid=models.T_world_grid.at[0].set(T), label=models.label.at[0].set(0))
    masks = np.zeros((2, *models.grid.shape), bool)
    masks[0] = mask
    return models, masks, T


def test_footprint_kernels_cover_every_voxel_point_and_stay_tight():
    models, masks, T = synthetic_models()
    kernels = np.asarray(P.footprints(models, 0, YAWS, cell_m=0.01, masks=masks))
    c = P.kernel_half_cells(models.grid, 0.01)
    assert kernels.shape == (16, 2 * c + 1, 2 * c + 1)
    v = models.grid.voxel_m
    # Dense points filling every marked voxel cube, as offsets from the reference point (world xy).
    sub = (np.stack(np.meshgrid(*[np.linspace(-0.5, 0.5, 4)] * 3, indexing="ij"), -1).reshape(-1, 3)) * v
    pts = (models.grid.centres_np()[masks[0]][:, None, :] + sub[None]).reshape(-1, 3) @ T[:3, :3].T
    for k, yaw in enumerate(YAWS):
        R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        q = pts[:, :2] @ R.T
        cell = np.floor(q / 0.01 + 0.5).astype(int) + c
        assert kernels[k][cell[:, 0], cell[:, 1]].all(), f"yaw {yaw}: a footprint point falls in an off cell"
        # Tight: every on cell lies within one cell of a covered point.
        need = np.zeros_like(kernels[k])
        need[cell[:, 0], cell[:, 1]] = True
        near = np.zeros_like(need)
        for da in (-1, 0, 1):
            for db in (-1, 0, 1):
                near |= np.roll(np.roll(need, da, 0), db, 1)
        assert not (kernels[k] & ~near).any()
    # Tilted grids project conservatively too (the held object's case).
    Ry = np.array([[math.cos(0.5), 0, math.sin(0.5)], [0, 1, 0], [-math.sin(0.5), 0, math.cos(0.5)]])
    T2 = T.copy()
    T2[:3, :3] = Ry @ T[:3, :3]
    tilted = dataclasses.replace(models, T_world_grid=models.T_world_grid.at[0].set(T2))
    ker = np.asarray(P.footprints(tilted, 0, YAWS, masks=masks))[0]
    q = (models.grid.centres_np()[masks[0]][:, None, :] + sub[None]).reshape(-1, 3) @ T2[:3, :3].T
    cell = np.floor(q[:, :2] / 0.01 + 0.5).astype(int) + c
    assert ker[cell[:, 0], cell[:, 1]].all()


def test_sampling_is_bounded_distinct_and_uniform():
    grid = VoxelGrid((0.0, -0.4, 0.0), 0.01, (30, 80, 30))
    yaws = YAWS[:8]
    free = np.zeros((8, 30, 80), bool)
    assert P.sample_placements(free, 10, jax.random.key(0), yaws, grid).shape == (0, 3)
    free[3, 5, 7] = free[0, 0, 0] = free[7, 29, 79] = True
    got = P.sample_placements(free, 10, jax.random.key(1), yaws, grid)
    expected = P.placements_to_world([[0, 0, 0], [3, 5, 7], [7, 29, 79]], yaws, grid)
    np.testing.assert_allclose(np.unique(got, axis=0), np.unique(expected, axis=0))
    np.testing.assert_allclose(expected[1], [0.055, -0.325, yaws[3]])
    # Uniform: each of 6 free placements is drawn about equally often, one draw per key.
    free = np.zeros((8, 30, 80), bool)
    cells = [(0, 1, 1), (1, 2, 3), (2, 10, 40), (5, 20, 5), (6, 29, 0), (7, 0, 79)]
    for k, i, j in cells:
        free[k, i, j] = True
    keys = jax.random.split(jax.random.key(2), 1200)
    idx, valid = jax.vmap(lambda key: P.sample_placement_indices(jnp.asarray(free), 1, key))(keys)
    assert bool(valid.all())
    counts = np.array([np.sum(np.all(np.asarray(idx)[:, 0] == c, axis=-1)) for c in cells])
    assert counts.sum() == 1200 and counts.min() > 140 and counts.max() < 260
    with pytest.raises(ShapeError, match="free"):
        P.sample_placements(free[:, :10], 3, jax.random.key(0), yaws, grid)


def contact_reference(free: np.ndarray, r: int) -> np.ndarray:
    """Loops: the number of cells at or up to r rows behind each cell and within r columns (same yaw) that are off
    the map or not free."""
    K, X, Y = free.shape
    out = np.zeros(free.shape, int)
    for k in range(K):
        for i in range(X):
            for j in range(Y):
                for a in range(i, i + r + 1):
                    for b in range(j - r, j + r + 1):
                        out[k, i, j] += not (0 <= a < X and 0 <= b < Y and free[k, a, b])
    return out


@pytest.mark.parametrize("r", [1, 2])
def test_contact_scores_match_loops_and_packing_draws_enclosed_first(r):
    rng = np.random.default_rng(r)
    free = rng.random((3, 9, 13)) < 0.7
    np.testing.assert_array_equal(np.asarray(P.contact_scores(jnp.asarray(free), r)), contact_reference(free, r))
    np.testing.assert_array_equal(
        np.asarray(jax.jit(P.contact_scores, static_argnames="radius_cells")(jnp.asarray(free), r)),
        contact_reference(free, r),
    )
    # An open floor: the drawn placements go to the back corners first, then along the back wall.
    grid = VoxelGrid((0.0, -0.4, 0.0), 0.01, (20, 30, 30))
    free = np.zeros((2, 20, 30), bool)
    free[:, 2:18, 3:27] = True
    pri = P.contact_scores(jnp.asarray(free), r)
    idx, valid = P.sample_placement_indices(jnp.asarray(free), 8, jax.random.key(3), pri)
    idx = np.asarray(idx)
    assert bool(np.asarray(valid).all())
    drawn = {(int(i), int(j)) for _, i, j in idx}
    assert {(17, 3), (17, 26)} <= drawn and all(i == 17 for i, _ in drawn)  # the 2 back corners x 2 yaws, then beside
    scores = np.asarray(pri)[tuple(idx.T)]
    assert scores.min() > np.asarray(pri)[free].mean()
    # Priority never draws a cell outside the free set, and drawing more than there are marks the rest invalid.
    few = np.zeros((2, 20, 30), bool)
    few[1, 5, 5] = True
    idx, valid = P.sample_placement_indices(jnp.asarray(few), 3, jax.random.key(0), P.contact_scores(jnp.asarray(few)))
    assert np.asarray(valid).tolist() == [True, False, False] and tuple(np.asarray(idx)[0]) == (1, 5, 5)
    got = P.sample_placements(few, 3, jax.random.key(0), YAWS[:2], grid, priority=P.contact_scores(jnp.asarray(few)))
    np.testing.assert_allclose(got, P.placements_to_world([[1, 5, 5]], YAWS[:2], grid))
    with pytest.raises(ShapeError, match="priority"):
        P.sample_placements(few, 3, jax.random.key(0), YAWS[:2], grid, priority=np.zeros((2, 20, 29), int))


def test_input_validation_names_the_argument():
    models, masks, _ = synthetic_models()
    with pytest.raises(ShapeError, match="cmap"):
        P.free_placements(np.zeros((3, 4, 5), bool), np.ones((1, 3, 3), bool))
    with pytest.raises(ShapeError, match="kernels"):
        P.free_placements(np.zeros((4, 5), bool), np.ones((1, 2, 3), bool))
    with pytest.raises(ShapeError, match="yaws"):
        P.footprints(models, 0, np.zeros((2, 2)))
    with pytest.raises(ShapeError, match="slot"):
        P.footprints(models, 5, YAWS)
    with pytest.raises(ShapeError, match="masks"):
        P.footprints(models, 0, YAWS, masks=masks[:, :3])


def test_placed_pose_turns_about_the_vertical_or_sets_down_upright_at_the_given_height():
    """Without a rest height every point keeps its height (the turn is about world z); with one the pose is
    upright, its heading is the grid x axis's plus the yaw, and its origin is at that height."""
    a, t = math.radians(0.8), math.radians(30.0)
    tilt = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    head = np.array([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = tilt @ head, (0.1, -0.05, 0.0815)
    pts = np.random.default_rng(0).uniform(-0.06, 0.06, (50, 3))

    def world(T_):
        return pts @ T_[:3, :3].T + T_[:3, 3]

    turned = P.placed_pose(T, (0.2, 0.1, math.radians(45)))
    np.testing.assert_allclose(world(turned)[:, 2], world(T)[:, 2], atol=1e-12)  # heights kept, tilt too
    np.testing.assert_allclose(turned[:2, 3], (0.2, 0.1))
    up = P.placed_pose(T, (0.2, 0.1, math.radians(45)), rest_z_m=0.08)
    np.testing.assert_allclose(up[:3, 2], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(up[:3, 3], (0.2, 0.1, 0.08))
    assert math.atan2(up[1, 0], up[0, 0]) == pytest.approx(math.atan2(T[1, 0], T[0, 0]) + math.radians(45))
    np.testing.assert_allclose(up[:3, :3] @ up[:3, :3].T, np.eye(3), atol=1e-12)


@pytest.fixture(scope="module")
def scene(paper):
    with World(paper.get("5-1-1"), paper.shelf, paper.camera) as world:
        config = PerceptionConfig.for_shelf(world.shelf)
        belief = perceive(init_belief(config), world.observe())
        return belief, world.truth.objects(), world.truth.object_poses(), world.shelf_spec


def test_collision_map_margins_and_extra_masks(scene):
    belief, *_ = scene
    ws = belief.config.workspace
    base = np.asarray(P.collision_map(belief, -1))
    assert base.shape == ws.shape[:2] and base.dtype == bool
    extra = np.zeros(ws.shape, bool)
    extra[3:6, 40:44, 25] = True  # one voxel high is enough to block the columns
    with_extra = np.asarray(P.collision_map(belief, -1, extra_occupied=extra))
    assert with_extra[3:6, 40:44].all()
    np.testing.assert_array_equal(with_extra | base, with_extra)
    kw = dict(wall_margin_m=0.02, front_margin_m=0.01, clearance_m=0.01)
    got = np.asarray(P.collision_map(belief, -1, extra_occupied=extra[None], **kw))
    grown = np.pad(with_extra, 1)
    grown = np.any([np.roll(np.roll(grown, a, 0), b, 1) for a in (-1, 0, 1) for b in (-1, 0, 1)], 0)[1:-1, 1:-1]
    expected = grown.copy()
    expected[28:] = expected[:, :2] = expected[:, -2:] = expected[0] = True
    np.testing.assert_array_equal(got, expected)
    # Excluding a slot frees no column its conservative volume does not cover; hidden floor layers drop out.
    assert not (np.asarray(P.collision_map(belief, 1)) & ~base).any()
    assert not (np.asarray(P.collision_map(belief, -1, hidden_min_height_m=0.05)) & ~base).any()
    # above_m: only voxels reaching above that height block (layer 25 spans 0.25-0.26 m over the grid's bottom).
    assert ws.origin_m[2] == 0.0 and ws.voxel_m == 0.01
    np.testing.assert_array_equal(np.asarray(P.collision_map(belief, -1, extra, above_m=0.0)), with_extra)
    assert np.asarray(P.collision_map(belief, -1, extra, above_m=0.255))[3:6, 40:44].all()
    high = np.asarray(P.collision_map(belief, -1, extra, above_m=0.265))
    assert not high[3:6, 40:44].any() and not (high & ~base).any()
    maps = [np.asarray(P.collision_map(belief, -1, above_m=h)) for h in (0.0, 0.04, 0.08, 0.12, 0.2)]
    assert all(not (b & ~a).any() for a, b in zip(maps, maps[1:]))  # higher: never more blocked
    assert maps[0].sum() > maps[2].sum()  # the objects (9-15 cm) and their shadows stop blocking
    with pytest.raises(ValueError, match="above_m"):
        P.collision_map(belief, -1, above_m=-0.01)
    with pytest.raises(ShapeError, match="extra_occupied"):
        P.collision_map(belief, -1, extra_occupied=extra[:, :, :5])
    with pytest.raises(ShapeError, match="exclude_slot"):
        P.collision_map(belief, 99)
    with pytest.raises(ValueError, match="wall_margin_m"):
        P.collision_map(belief, -1, wall_margin_m=-1.0)


def inside_interior(obj, shelf) -> bool:
    """The true footprint lies inside the shelf floor (walls at y = +-width/2, x = depth; opening at x = 0)."""
    pts = footprint_polygon(obj)
    if pts is None:
        r = obj.radius
        pts = np.asarray(obj.position[:2]) + np.array([[r, 0], [-r, 0], [0, r], [0, -r]])
    lo, hi = shelf.low[:2], shelf.high[:2]
    return bool(np.all(pts >= lo - 1e-9) and np.all(pts <= hi + 1e-9))


@pytest.mark.parametrize("hidden_min_height_m", [0.0, 0.01])
def test_sampled_placements_are_free_against_ground_truth(scene, hidden_min_height_m):
    belief, truth, poses, shelf = scene
    status = np.asarray(order.status_codes(belief.status))
    cons = volumes.conservative_in_shelf(belief)
    ws = belief.config.workspace
    checked = 0
    for slot in np.flatnonzero(status >= order.REVEALED):
        slot = int(slot)
        cmap = P.collision_map(belief, slot, hidden_min_height_m=hidden_min_height_m)
        kernels = P.footprints(belief.models, slot, YAWS, cell_m=ws.voxel_m, masks=cons)
        free = P.free_placements(cmap, kernels)
        placements = P.sample_placements(free, 40, jax.random.key(slot), YAWS, ws)
        assert len(placements) == min(40, int(free.sum()))
        T_grid = np.asarray(belief.models.T_world_grid[slot], np.float64)
        for p in placements:
            T_obj = P.placed_pose(T_grid, p) @ np.linalg.inv(T_grid) @ poses[slot]  # the true object, carried along
            moved = dataclasses.replace(
                truth[slot], position=tuple(T_obj[:3, 3]), yaw=math.atan2(T_obj[1, 0], T_obj[0, 0])
            )
            assert inside_interior(moved, shelf), f"slot {slot} at {p}: off the floor or into a wall"
            for j, other in enumerate(truth):
                if j != slot:
                    d = footprint_distance(moved, other)
                    assert d > 0, f"slot {slot} at {p} overlaps object {j} (distance {d:.4f} m)"
            checked += 1
    assert checked >= 20, "too few placements to check: the test would be vacuous"


def _disc_or_polygon_points(obj, step_m: float = 0.002) -> np.ndarray:
    """(P, 2) points on a 2 mm grid inside the true footprint (a box's or mesh hull's polygon, a cylinder's disc)."""
    pts = footprint_polygon(obj)
    if pts is None:
        c, r = np.asarray(obj.position[:2]), obj.radius
        lo, hi = c - r, c + r
    else:
        lo, hi = pts.min(0), pts.max(0)
    g = np.stack(np.meshgrid(*[np.arange(a, b, step_m) for a, b in zip(lo, hi)], indexing="ij"), -1).reshape(-1, 2)
    if pts is None:
        return g[np.linalg.norm(g - np.asarray(obj.position[:2]), axis=1) < obj.radius]
    edges = np.roll(pts, -1, axis=0) - pts
    cross = edges[None, :, 0] * (g[:, None, 1] - pts[None, :, 1]) - edges[None, :, 1] * (
        g[:, None, 0] - pts[None, :, 0]
    )
    return g[np.all(cross > 0, axis=1)]


def test_placement_priority_puts_placements_out_of_other_objects_lanes_first(scene):
    """The priority is the contact score plus (2r+1)^2 for a footprint clear of every other object's lane (loops
    over columns and kernel cells as the oracle); and a placement with the bonus stands, in ground truth, in front
    of no object the belief knows (no point of it with a point of that object right behind, within 2 mm in y). The
    free set here is the whole floor, so that some placements overlap objects or stand in front of them."""
    from jaxrecon.planning import reach
    from jaxrecon.planning.rearrange import RearrangeConfig

    belief, truth, poses, _ = scene
    cfg = RearrangeConfig()
    ws = belief.config.workspace
    status = np.asarray(order.status_codes(belief.status))
    known = [int(s) for s in np.flatnonzero(status >= order.PARTIAL)]
    cons_ws = np.asarray(volumes.in_workspace(belief.models, volumes.conservative_in_shelf(belief), ws, cover=True))
    checked = 0
    for slot in [s for s in known if status[s] >= order.REVEALED]:
        kernels = np.asarray(
            P.footprints(belief.models, slot, cfg.yaws, cell_m=ws.voxel_m, masks=volumes.plausible_volumes(belief))
        )
        free = np.asarray(P.free_placements(np.zeros(ws.shape[:2], bool), kernels))  # the whole floor
        assert free.any()
        pri = np.asarray(reach.placement_priority(belief, slot, free, cfg))
        lanes = np.zeros(ws.shape[:2], bool)
        for o in known:
            if o != slot:
                for j in range(ws.shape[1]):
                    xs = np.flatnonzero(cons_ws[o][:, j].any(axis=1))
                    lanes[: xs.max() + 1 if xs.size else 0, j] = True
        side = (2 * cfg.packing_cells + 1) ** 2
        want = contact_reference(free, cfg.packing_cells) + side * free_reference(lanes, kernels)
        np.testing.assert_array_equal(pri, want)
        bonus = np.argwhere(free & (pri >= side))
        assert 0 < len(bonus) < free.sum(), "the bonus must split the free placements for the test to mean anything"
        T_grid = np.asarray(belief.models.T_world_grid[slot], np.float64)
        for idx in bonus[np.random.default_rng(slot).permutation(len(bonus))[:25]]:
            p = P.placements_to_world(idx[None], cfg.yaws, ws)[0]
            T_obj = P.placed_pose(T_grid, p) @ np.linalg.inv(T_grid) @ poses[slot]
            moved = dataclasses.replace(
                truth[slot], position=tuple(T_obj[:3, 3]), yaw=math.atan2(T_obj[1, 0], T_obj[0, 0])
            )
            mine = _disc_or_polygon_points(moved)
            for o in known:
                if o == slot:
                    continue
                theirs = _disc_or_polygon_points(truth[o])
                near_y = np.abs(mine[:, None, 1] - theirs[None, :, 1]) < 0.002
                behind = theirs[None, :, 0] > mine[:, None, 0]
                assert not (near_y & behind).any(), f"slot {slot} at {p} stands in front of object {o}"
            checked += 1
    assert checked >= 10
