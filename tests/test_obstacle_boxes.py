"""The exact stage's object boxes (``obstacle_boxes``): inside their workspace cubes, holding every point of the
object voxels they stand for (aligned and turned grids), and the exact distance test on them against brute force;
near objects the checker's exact stage frees points the whole cubes would refuse, and never one an object voxel
or an unseen fine voxel is near; unseen cubes' boxes hold their fine voxels never observed free."""

from __future__ import annotations

import dataclasses
import itertools
import math

import jax.numpy as jnp
import numpy as np
import pytest

from jaxrecon.env import ShapeError
from jaxrecon.perception import volumes
from jaxrecon.perception.belief import PerceptionConfig, init_belief
from jaxrecon.perception.grid import VoxelGrid
from jaxrecon.perception.update import perceive
from jaxrecon.planning import collision_np, obstacle_boxes, sweep
from jaxrecon.planning.collision import BeliefCollisionChecker
from sims.world import World


def _brute_hits(pts, clear, lo, hi) -> np.ndarray:
    gap = np.maximum(np.maximum(lo[None] - pts[:, None], pts[:, None] - hi[None]), 0.0)
    return np.any((gap**2).sum(-1) < clear[:, None] ** 2, axis=1)


def test_exact_cubes_with_boxes_match_a_brute_force_distance():
    rng = np.random.default_rng(3)
    origin, v = np.array([0.0, -0.1, 0.0]), 0.01
    mask = rng.random((16, 16, 10)) < 0.02
    cube_lo = origin + np.stack(np.meshgrid(*[np.arange(n) for n in mask.shape], indexing="ij"), -1) * v
    a, b = rng.uniform(0, v, mask.shape + (3,)), rng.uniform(0, v, mask.shape + (3,))
    lo, hi = cube_lo + np.minimum(a, b), cube_lo + np.maximum(a, b)
    empty = rng.random(mask.shape) < 0.2  # cubes whose box holds nothing
    lo[empty], hi[empty] = np.inf, -np.inf
    exact = collision_np.ExactCubes(mask, origin, v, boxes=(lo, hi))
    pts = rng.uniform(origin - 0.03, origin + np.array(mask.shape) * v + 0.03, (3000, 3))
    clear = rng.uniform(0.002, 0.04, 3000)
    sel = mask & ~empty
    want = _brute_hits(pts, clear, lo[sel], hi[sel])
    assert want.sum() > 200 and (~want).sum() > 200
    np.testing.assert_array_equal(exact.hits(pts, clear), want)
    whole = collision_np.ExactCubes(mask, origin, v).hits(pts, clear)
    assert not np.any(want & ~whole) and np.any(whole & ~want)  # boxes inside their cubes: never nearer
    with pytest.raises(ShapeError, match="boxes"):
        collision_np.ExactCubes(mask, origin, v, boxes=(lo[:-1], hi[:-1]))


@pytest.fixture(scope="module")
def first_view(paper):
    """The 5-1-1 belief after one view, with object 0's grid turned by 30 degrees about its vertical (moved)."""
    with World(paper.get("5-1-1"), paper.shelf, paper.camera) as world:
        belief = perceive(init_belief(PerceptionConfig.for_shelf(world.shelf)), world.observe())
        T = np.asarray(belief.models.T_world_grid, np.float64).copy()
        c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
        T[0, :3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        turned = dataclasses.replace(belief, models=dataclasses.replace(belief.models, T_world_grid=jnp.asarray(T)))
        yield world, belief, turned


def _voxel_corners(belief, slot: int, mask) -> np.ndarray:
    """(N * 8, 3) world corners of a slot's marked voxels."""
    g = belief.models.grid
    T = np.asarray(belief.models.T_world_grid, np.float64)[slot]
    signs = np.array(list(itertools.product([0.0, 1.0], repeat=3)))
    local = np.asarray(g.origin_m) + (np.argwhere(mask)[:, None, :] + signs[None]) * g.voxel_m
    return local.reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]


@pytest.mark.parametrize("which", ["aligned", "turned"])
def test_boxes_lie_in_their_cubes_and_hold_every_point_of_the_voxels(first_view, which):
    world, aligned, turned = first_view
    belief = aligned if which == "aligned" else turned
    ws = belief.config.workspace
    vols = volumes.plausible_volumes(belief)
    for slot in np.flatnonzero(np.asarray(belief.models.label) >= 0):
        flat, lo, hi = obstacle_boxes.slot_boxes(belief.models, vols[slot], int(slot), ws)
        cube_lo = np.asarray(ws.origin_m) + np.stack(np.unravel_index(flat, ws.shape), 1) * ws.voxel_m
        assert np.all(lo >= cube_lo - 1e-12) and np.all(hi <= cube_lo + ws.voxel_m + 1e-12) and np.all(lo <= hi)
        pts = _voxel_corners(belief, int(slot), vols[slot])
        pts = pts[np.all((pts >= ws.origin_m) & (pts < np.asarray(ws.high_m)), axis=1)]
        u_lo, u_hi = obstacle_boxes.cube_boxes([(flat, lo, hi)], np.zeros(ws.shape, bool), ws)
        ijk = tuple(np.floor((pts - ws.origin_m) / ws.voxel_m).astype(int).T)
        assert np.all((pts >= u_lo[ijk]) & (pts <= u_hi[ijk]))  # each corner inside its cube's box
        cover = volumes.plausible_in_workspace(belief)[slot]
        assert np.all(cover.reshape(-1)[flat])  # only cubes the cover marks get a box


def test_the_checkers_exact_stage_frees_points_near_objects_only_where_no_voxel_is_near(first_view):
    """Points 0-2 cm from the objects' voxels: the exact stage calls near every point an object voxel (its part in
    the workspace, where the obstacles are) or an unseen cube is near, none that no whole cube is near, and frees
    some points the whole cubes would refuse."""
    world, belief, _ = first_view
    checker = BeliefCollisionChecker(world.robot, world.shelf).update(belief)
    ws = belief.config.workspace
    vols = volumes.plausible_volumes(belief)
    g = belief.models.grid
    rng = np.random.default_rng(0)
    own_lo, own_hi, pts = [], [], []
    for slot in np.flatnonzero(np.asarray(belief.models.label) >= 0):
        c = (np.asarray(g.origin_m) + (np.argwhere(vols[slot]) + 0.5) * g.voxel_m) + np.asarray(
            belief.models.T_world_grid[slot, :3, 3]
        )
        own_lo.append(c - g.voxel_m / 2)
        own_hi.append(c + g.voxel_m / 2)
        pts.append(c[rng.integers(0, len(c), 400)] + rng.normal(0, 0.012, (400, 3)))
    net = np.asarray(volumes.floor_cleared(belief.net_occluded, checker.floor_band_m, ws.voxel_m))
    fg = belief.config.fine_workspace  # unseen space: the fine voxels never observed free in unseen cubes
    unseen = np.asarray(fg.origin_m) + np.argwhere(sweep.fine_hidden(belief, net, checker.floor_band_m)) * fg.voxel_m
    pts = np.vstack(pts)
    clear = np.full(len(pts), 0.009)
    full = checker._full_mask
    cubes = np.asarray(ws.origin_m) + np.argwhere(full) * ws.voxel_m
    whole = _brute_hits(pts, clear, cubes, cubes + ws.voxel_m)
    own_lo, own_hi = (np.clip(np.vstack(a), ws.origin_m, ws.high_m) for a in (own_lo, own_hi))  # no obstacle outside
    inside = np.all(own_lo < own_hi, axis=1)
    own = _brute_hits(pts, clear, np.vstack([own_lo[inside], unseen]), np.vstack([own_hi[inside], unseen + fg.voxel_m]))
    got = checker._exact[0].hits(pts, clear)
    assert not np.any(own & ~got) and not np.any(got & ~whole)
    assert (whole & ~got).sum() >= 20, (whole & ~got).sum()


def test_hidden_boxes_hold_every_unseen_fine_voxel_and_nothing_outside_their_cubes():
    """Random fine records: each unseen cube's box lies in the cube, holds every unseen fine voxel in it, and is the
    least such box (the union of the fine voxels' bounds); cubes without an unseen fine voxel get none."""
    rng = np.random.default_rng(5)
    ws = VoxelGrid((0.0, -0.1, 0.0), 0.01, (6, 7, 5))
    hidden = rng.random(ws.shape) < 0.6
    fine = rng.random(tuple(2 * n for n in ws.shape)) < 0.3
    fine[:2, :2, :2] = True  # one cube wholly unseen
    hidden[0, 0, 0] = True
    flat, lo, hi = obstacle_boxes.hidden_boxes(hidden, fine, ws)
    f = fine.reshape(6, 2, 7, 2, 5, 2) & hidden[:, None, :, None, :, None]
    want = np.argwhere(f.any(axis=(1, 3, 5)))
    np.testing.assert_array_equal(np.stack(np.unravel_index(flat, ws.shape), 1), want)
    v = ws.voxel_m / 2
    for k, (i, j, m) in enumerate(want):
        kids = np.argwhere(f[i, :, j, :, m, :]) + 2 * np.array([i, j, m])
        box_lo = np.asarray(ws.origin_m) + kids.min(0) * v
        box_hi = np.asarray(ws.origin_m) + (kids.max(0) + 1) * v
        np.testing.assert_allclose(lo[k], box_lo, atol=1e-12)
        np.testing.assert_allclose(hi[k], box_hi, atol=1e-12)
    k0 = int(np.flatnonzero(flat == 0)[0])  # the wholly unseen cube: the whole cube
    np.testing.assert_allclose(hi[k0] - lo[k0], ws.voxel_m, atol=1e-12)
    assert np.any(np.prod(hi - lo, axis=1) < ws.voxel_m**3 - 1e-12)  # others cut down
