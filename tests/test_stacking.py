"""The lift check (jaxrecon.planning.stacking): the 2D hull against a support-function oracle, polygon overlap
against a sampling oracle, the observed footprint against the true box, and the check's refusal exactly when
another object's observed footprint overlaps the lifted one's (not beside it), or another object's volume lies
over the lifted columns."""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np
import pytest

from jaxrecon.perception import PerceptionConfig, init_belief, perceive, volumes
from jaxrecon.perception.belief import with_unobserved
from jaxrecon.planning.stacking import footprint, lift_sweep_problem
from jaxrecon.polygons import convex_hull_2d, convex_polygons_overlap
from sims.instances import Instance, ObjectSpec
from sims.world import World

FRONT = ObjectSpec("box", (0.06, 0.0, 0.046), 0.0, size=(0.05, 0.05, 0.09))
SIDE = ObjectSpec("box", (0.07, 0.22, 0.046), 0.0, size=(0.05, 0.05, 0.09))


@pytest.fixture(scope="module")
def belief(paper):
    instance = Instance(name="two-boxes", n_objects=2, level=1, objects=(FRONT, SIDE))
    world = World(instance, paper.shelf, paper.camera)
    b = perceive(init_belief(PerceptionConfig.for_shelf(world.shelf)), world.observe())
    world.close()
    return b


def _support(points: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    return (points @ dirs.T).max(axis=0)


@pytest.mark.parametrize("seed", range(5))
def test_convex_hull_matches_a_support_function_oracle(seed):
    """The hull's vertices are input points, counter-clockwise, and in every direction reach exactly as far as
    the points do (duplicates and collinear points included)."""
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(60, 2)) * [0.05, 0.02]
    pts = np.concatenate([pts, pts[:5], np.linspace([0.0, 0.0], [0.2, 0.1], 7)])  # duplicates, a collinear run
    hull = convex_hull_2d(pts)
    assert all(np.any(np.all(np.isclose(v, pts), axis=1)) for v in hull)
    edges = np.roll(hull, -1, axis=0) - hull
    assert np.all(edges[:, 0] * np.roll(edges, -1, axis=0)[:, 1] - edges[:, 1] * np.roll(edges, -1, axis=0)[:, 0] > 0)
    theta = np.linspace(0, 2 * np.pi, 721)
    dirs = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    np.testing.assert_allclose(_support(hull, dirs), _support(pts, dirs), atol=1e-12)
    assert len(convex_hull_2d(pts[:2])) == 2 and len(convex_hull_2d(np.zeros((4, 2)))) == 1


def _inside(poly: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(N,) strictly inside the counter-clockwise polygon."""
    e = np.roll(poly, -1, axis=0) - poly
    cross = e[None, :, 0] * (pts[:, None, 1] - poly[None, :, 1]) - e[None, :, 1] * (pts[:, None, 0] - poly[None, :, 0])
    return np.all(cross > 0, axis=1)


@pytest.mark.parametrize("seed", range(4))
def test_polygon_overlap_matches_a_sampling_oracle(seed):
    """Random convex polygon pairs: they overlap iff some 1 mm sample lies inside both (pairs within 2 mm of
    touching are left out, where a finite sample cannot decide). The tolerance shrinks what counts as overlap."""
    rng = np.random.default_rng(seed)
    grid = np.stack(np.meshgrid(*[np.linspace(-0.2, 0.2, 401)] * 2), -1).reshape(-1, 2)
    decided = 0
    for _ in range(60):
        a = convex_hull_2d(rng.normal(size=(8, 2)) * 0.03)
        b = convex_hull_2d(rng.normal(size=(8, 2)) * 0.03 + rng.uniform(-0.08, 0.08, size=2))
        if convex_polygons_overlap(a, b, -0.002) != convex_polygons_overlap(a, b, 0.002):
            continue
        decided += 1
        assert convex_polygons_overlap(a, b) == bool((_inside(a, grid) & _inside(b, grid)).any())
        assert convex_polygons_overlap(a, b) == convex_polygons_overlap(b, a)
    assert decided >= 40
    square = convex_hull_2d(np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float))
    assert convex_polygons_overlap(square, square + [0.9, 0.0], 0.05)
    assert not convex_polygons_overlap(square, square + [0.9, 0.0], 0.2)
    assert not convex_polygons_overlap(square, square + [1.1, 0.5])
    assert convex_polygons_overlap(square, np.array([[0.5, 0.5]]))
    assert not convex_polygons_overlap(square, np.zeros((0, 2)))


def test_the_observed_footprint_lies_in_the_true_one(belief):
    """Object 0's observed footprint lies within the box's top-down rectangle (to 0.1 mm) and covers over half
    of it (the camera sees its front and most of its top)."""
    hull = footprint(belief, 0)
    half = np.asarray(FRONT.size[:2]) / 2
    assert len(hull) >= 3
    assert np.all(np.abs(hull - np.asarray(FRONT.position[:2])) <= half + 1e-4)
    x, y = hull[:, 0], hull[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    assert area > 0.5 * np.prod(FRONT.size[:2]), area


def _with_footprint(b, shift_m=(0.0, 0.0)):
    """``b`` with a free slot observed empty everywhere (no volume) but given object 0's footprint moved by
    ``shift_m`` (world xy); and that slot."""
    k = int(np.flatnonzero(np.asarray(b.models.label) < 0)[0])
    m = b.models
    T = m.T_world_grid[0].at[:2, 3].add(jnp.asarray(shift_m, jnp.float32))
    models = dataclasses.replace(
        m,
        weight=m.weight.at[k].set(1.0),
        label=m.label.at[k].set(k),
        T_world_grid=m.T_world_grid.at[k].set(T),
        footprint_xy=m.footprint_xy.at[k].set(m.footprint_xy[0]),
        footprint_h=m.footprint_h.at[k].set(m.footprint_h[0]),
    )
    return dataclasses.replace(b, models=models), k


def test_the_lift_check_refuses_overlapping_observed_footprints(belief):
    assert lift_sweep_problem(belief, 0, 0.02) == ""
    b, k = _with_footprint(belief)
    assert f"footprints of objects [{k}] overlap that of object 0" in lift_sweep_problem(b, 0, 0.02)
    # Half a box over: still overlapping. Beside it, 5 mm clear of its observed footprint: no refusal.
    assert f"objects [{k}]" in lift_sweep_problem(_with_footprint(belief, (0.0, 0.025))[0], 0, 0.02)
    width = np.ptp(footprint(belief, 0)[:, 1])
    assert lift_sweep_problem(_with_footprint(belief, (0.0, width + 0.005))[0], 0, 0.02) == ""


def test_unseen_volume_over_the_top_is_refused(belief):
    """A slot with object 0's grid and nothing observed: its plausible volume fills object 0's columns, and the
    conservative check of the swept space refuses the lift (the no-stacking assumption alone would allow it)."""
    k = int(np.flatnonzero(np.asarray(belief.models.label) < 0)[0])
    m = belief.models
    models = dataclasses.replace(
        m, label=m.label.at[k].set(k), T_world_grid=m.T_world_grid.at[k].set(m.T_world_grid[0])
    )
    b = dataclasses.replace(belief, models=models)
    assert np.asarray(volumes.plausible_volumes(b))[k].any()
    assert f"the voxels swept by the lift of object 0 meet objects [{k}]" in lift_sweep_problem(b, 0, 0.02)


def test_an_object_observed_over_the_top_is_refused(belief):
    """Another slot given object 0's grid, observed empty but for a surface two voxels over each of object 0's
    observed columns' tops (no footprint): the lift meets it."""
    opt = np.asarray(volumes.optimistic(belief.models))[0]
    top = np.zeros_like(opt)
    top[:, :, :-1] = opt[:, :, :-1] & ~opt[:, :, 1:]  # each observed column's top voxel
    above = np.zeros_like(opt)
    above[:, :, 2:] = top[:, :, :-2]  # two voxels over it (within the 2 cm lift of 6 mm voxels)
    assert above.sum() > 0
    k = int(np.flatnonzero(np.asarray(belief.models.label) < 0)[0])
    m = belief.models
    tsdf, weight = np.array(m.tsdf), np.array(m.weight)
    tsdf[k], weight[k] = 1.0, 1.0  # observed empty ...
    tsdf[k][above] = -0.5  # ... but for a surface over object 0
    models = dataclasses.replace(
        m,
        tsdf=jnp.asarray(tsdf),
        weight=jnp.asarray(weight),
        label=m.label.at[k].set(k),
        T_world_grid=m.T_world_grid.at[k].set(m.T_world_grid[0]),
    )
    assert f"meet objects [{k}]" in lift_sweep_problem(dataclasses.replace(belief, models=models), 0, 0.02)


def test_a_tilted_grid_is_refused(belief):
    c, s = np.cos(0.05), np.sin(0.05)
    R = jnp.asarray([[1, 0, 0], [0, c, -s], [0, s, c]], jnp.float32)
    m = belief.models
    T = m.T_world_grid[0].at[:3, :3].set(R)
    b = dataclasses.replace(belief, models=dataclasses.replace(m, T_world_grid=m.T_world_grid.at[0].set(T)))
    assert lift_sweep_problem(b, 0, 0.02) == "the grid is not upright"


def test_a_silhouette_column_is_checked_from_the_objects_top_not_from_its_own_low_voxels(belief):
    """An observed column of object 0 whose voxels above a low one were seen free (a silhouette's sliver: the
    voxel centres miss the object, a sliver of it may still stand there up to its top). Another object's surface
    in that column below object 0's top lies where the prism would be or where nothing moves: no refusal. The same
    surface over object 0's top: refused."""
    m = belief.models
    g = m.grid
    opt = np.asarray(volumes.optimistic(m))[0]
    ix, iy = np.argwhere(opt.any(axis=2))[0]
    low = int(np.flatnonzero(opt[ix, iy])[0])
    tsdf, weight = np.array(m.tsdf), np.array(m.weight)
    tsdf[0][ix, iy, low + 1 :], weight[0][ix, iy, low + 1 :] = 1.0, 1.0  # seen free above its lowest voxel
    top_layer = int(np.flatnonzero(opt.any(axis=(0, 1))).max())
    k = int(np.flatnonzero(np.asarray(m.label) < 0)[0])
    tsdf[k], weight[k] = 1.0, 1.0  # another slot on object 0's grid, observed empty ...

    def with_surface_at(layer: int):
        t = tsdf.copy()
        t[k][ix, iy, layer] = -0.5  # ... but for one surface voxel in that column
        models = dataclasses.replace(
            m,
            tsdf=jnp.asarray(t),
            weight=jnp.asarray(weight),
            label=m.label.at[k].set(k),
            T_world_grid=m.T_world_grid.at[k].set(m.T_world_grid[0]),
        )
        return dataclasses.replace(belief, models=models)

    # Two voxels over the column's own top (the lift's reach from there), well under object 0's top.
    assert low + 2 < top_layer - (2 * belief.config.trunc_m + belief.config.free_lateral_m) / g.voxel_m - 1
    assert lift_sweep_problem(with_surface_at(low + 2), 0, 0.02) == ""
    over = with_surface_at(top_layer + 2)
    assert f"meet objects [{k}]" in lift_sweep_problem(over, 0, 0.02)


def _with_unseen(b, pts_world: np.ndarray):
    """``b`` with the workspace voxels holding the world points (N, 3) never observed free."""
    ws = b.config.workspace
    idx = np.floor((pts_world - np.asarray(ws.origin_m)) / ws.voxel_m).astype(int)
    assert np.all((idx >= 0) & (idx < np.asarray(ws.shape)))
    mask = np.zeros(ws.shape, bool)
    mask[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return with_unobserved(b, mask)


def _lifted_band(b, x_m: float, lift_m: float = 0.02) -> np.ndarray:
    """(N, 3) world points at x ``x_m`` across object 0's observed columns' y, over its plausible top up to the
    lift (the lift check's cubes there: their faces are at the grid's voxel faces)."""
    m, g = b.models, b.models.grid
    T = np.asarray(m.T_world_grid, np.float64)[0]
    opt = np.asarray(volumes.optimistic(m))[0]
    held = np.asarray(volumes.plausible_volumes(b))[0] | opt
    iy = np.flatnonzero(opt.any(axis=(0, 2)))
    y = T[1, 3] + g.origin_m[1] + (np.arange(iy.min(), iy.max() + 1) + 0.5) * g.voxel_m
    k_top = int(np.flatnonzero(held.any(axis=(0, 1))).max())
    z = T[2, 3] + g.origin_m[2] + (k_top + 1 + np.arange(math.ceil(lift_m / g.voxel_m))) * g.voxel_m + g.voxel_m / 2
    return np.array([(x_m, yy, zz) for yy in y for zz in z])


def test_a_slide_moves_the_lift_check_off_the_unseen_strip_over_the_back_edge(belief):
    """Unseen space just inside the back face of object 0's last observed column, over its top: the lift where it
    stands is refused; after a 12 mm slide along -x (its cubes 12 mm forward, the 1 cm workspace voxel behind
    them) it is not. Unseen space over the top just in front of the object instead: the lift where it stands is
    safe, and the slide is refused (it moves the check forward, not back). A negative slide is an error."""
    m, g = belief.models, belief.models.grid
    T = np.asarray(m.T_world_grid, np.float64)[0]
    opt = np.asarray(volumes.optimistic(m))[0]
    ix = np.flatnonzero(opt.any(axis=(1, 2)))
    back_face = T[0, 3] + g.origin_m[0] + (ix.max() + 1) * g.voxel_m
    front_face = T[0, 3] + g.origin_m[0] + ix.min() * g.voxel_m
    assert belief.config.workspace.voxel_m < 0.012
    behind = _with_unseen(belief, _lifted_band(belief, back_face - 5e-4))
    assert "never-observed-free" in lift_sweep_problem(behind, 0, 0.02)
    assert lift_sweep_problem(behind, 0, 0.02, slide_m=0.012) == ""
    ahead = _with_unseen(belief, _lifted_band(belief, front_face - 0.006))
    assert lift_sweep_problem(ahead, 0, 0.02) == ""
    assert "never-observed-free" in lift_sweep_problem(ahead, 0, 0.02, slide_m=0.012)
    with pytest.raises(ValueError, match="slide_m"):
        lift_sweep_problem(belief, 0, 0.02, slide_m=-0.01)
