"""Observed footprints (jaxrecon.perception.footprint): the kernel against a numpy oracle, jitted and not; the
kept points inside the true objects' top-down projections on paper instances; recentring and activation."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from jaxrecon.camera import Camera
from jaxrecon.perception import footprint, tsdf
from jaxrecon.perception.belief import PerceptionConfig, init_belief
from jaxrecon.perception.update import perceive
from sims.geometry import points_inside
from sims.world import World


def _oracle(depth_m, seg, camera: Camera, T_world_grid, n_slots: int, k: int):
    """Per slot (label = slot) the support value of its pixels along each direction, in numpy float64."""
    H, W = depth_m.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    K = np.asarray(camera.K, np.float64)
    z = depth_m.astype(np.float64)
    p_cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1).reshape(-1, 3)
    T_wc = np.linalg.inv(np.asarray(camera.T_cam_world, np.float64))
    p = p_cam @ T_wc[:3, :3].T + T_wc[:3, 3]
    dirs = footprint.directions(k).astype(np.float64)
    h = np.full((n_slots, k), -np.inf)
    for s in range(n_slots):
        sel = (seg.reshape(-1) == s) & (z.reshape(-1) > 0)
        if sel.any():
            T = np.asarray(T_world_grid[s], np.float64)
            local = (p[sel] - T[:3, 3]) @ T[:3, :3]
            h[s] = (local[:, :2] @ dirs.T).max(axis=0)
    return h


@pytest.fixture(scope="module")
def first_view(paper):
    with World(paper.get("8-2-3"), paper.shelf, paper.camera) as world:
        config = PerceptionConfig.for_shelf(world.shelf)
        obs = world.observe()
        belief = perceive(init_belief(config), obs)
        poses = world.truth.object_poses()
        objects = world.instance.objects
    return obs, belief, poses, objects


def test_fuse_matches_a_numpy_oracle_jitted_and_not(first_view):
    obs, belief, _, _ = first_view
    m = belief.models
    cam = Camera.from_info(obs.camera)
    xy0, h0 = footprint.empty(m.n_slots)
    args = (xy0, h0, m.T_world_grid, m.label, cam, np.asarray(obs.depth_m), np.asarray(obs.seg))
    xy, h = jax.jit(footprint.fuse)(*args)
    with jax.disable_jit():
        xy_e, h_e = footprint.fuse(*args)
    want = _oracle(obs.depth_m, obs.seg, cam, m.T_world_grid, m.n_slots, footprint.N_DIRECTIONS)
    seen = np.isfinite(want)
    assert seen.any(axis=1).sum() >= 5
    np.testing.assert_array_equal(np.isfinite(np.asarray(h)), seen)
    # The pixel kept lies within the key's rounding (0.1 mm) of the farthest.
    step = footprint._KEY_STEP_M
    assert np.all(np.asarray(h)[seen] <= want[seen] + 2e-5) and np.all(np.asarray(h)[seen] >= want[seen] - step)
    np.testing.assert_allclose(np.asarray(h_e)[seen], np.asarray(h)[seen], atol=2e-5)
    # Each kept point reaches its direction's support value; the perceived belief holds the same.
    dirs = footprint.directions()
    np.testing.assert_allclose(np.einsum("bkj,kj->bk", np.asarray(xy), dirs)[seen], np.asarray(h)[seen], atol=2e-5)
    np.testing.assert_allclose(np.asarray(m.footprint_h)[seen], np.asarray(h)[seen], atol=2e-5)
    # A second fusion of the same frame changes nothing.
    xy2, h2 = footprint.fuse(xy, h, *args[2:])
    np.testing.assert_allclose(np.asarray(h2), np.asarray(h), atol=1e-6)


def test_fuse_top_matches_a_numpy_oracle_and_bounds_the_true_tops(first_view):
    """The highest seen surface point per slot, jitted and not, equals the numpy back-projection's (float32), lies
    at most 0.1 mm above the object's true top, and within a pixel's reach (1 cm) below it; the perceived belief
    holds it; recentring keeps its world height; activation clears it."""
    obs, belief, poses, objects = first_view
    m = belief.models
    cam = Camera.from_info(obs.camera)
    top0 = np.full(m.n_slots, -np.inf, np.float32)
    args = (top0, m.T_world_grid, m.label, cam, np.asarray(obs.depth_m), np.asarray(obs.seg))
    got = np.asarray(jax.jit(footprint.fuse_top)(*args))
    with jax.disable_jit():
        eager = np.asarray(footprint.fuse_top(*args))
    H, W = obs.depth_m.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    K = np.asarray(cam.K, np.float64)
    z = np.asarray(obs.depth_m, np.float64)
    p_cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1).reshape(-1, 3)
    T_wc = np.linalg.inv(np.asarray(cam.T_cam_world, np.float64))
    p = p_cam @ T_wc[:3, :3].T + T_wc[:3, 3]
    seg = np.asarray(obs.seg).reshape(-1)
    labels = np.asarray(m.label)
    for s in range(m.n_slots):
        sel = (seg == labels[s]) & (z.reshape(-1) > 0) if labels[s] >= 0 else np.zeros(len(seg), bool)
        if not sel.any():
            assert np.isneginf(got[s]) and np.isneginf(eager[s])
            continue
        T = np.asarray(m.T_world_grid[s], np.float64)
        want = ((p[sel] - T[:3, 3]) @ T[:3, :3])[:, 2].max()
        assert abs(got[s] - want) < 2e-5 and abs(eager[s] - want) < 2e-5
        world_top = footprint.seen_top_world(m, s)
        true_top = poses[labels[s]][2, 3] + objects[labels[s]].half_height
        assert true_top - 0.01 < world_top < true_top + 1e-4, (s, world_top, true_top)
    np.testing.assert_allclose(np.asarray(m.seen_top_z), got, atol=2e-5)
    s = int(np.flatnonzero(labels >= 0)[0])
    moved = tsdf.recentre(m, s, np.array([2, -3, 1]))
    assert abs(footprint.seen_top_world(moved, s) - footprint.seen_top_world(m, s)) < 1e-6
    assert np.isneginf(footprint.seen_top_world(tsdf.activate(m, s, s, np.asarray(m.T_world_grid[s])), s))


def test_kept_points_lie_in_the_true_top_down_projections(first_view):
    """Every kept point of every seen object lies within 0.1 mm of its object's top-down projection."""
    _, belief, poses, objects = first_view
    m = belief.models
    checked = 0
    for s in np.flatnonzero(np.asarray(m.label) >= 0):
        pts = footprint.points_world(m, int(s))
        assert len(pts) > 0
        at_centre = np.c_[pts, np.full(len(pts), poses[s][2, 3])]  # the projection, at the object's mid-height
        inside = points_inside(objects[s], poses[s], at_centre, pad_m=1e-4)
        assert inside.all(), (s, pts[~inside])
        checked += 1
    assert checked >= 5


def test_recentring_and_activation(first_view):
    _, belief, _, _ = first_view
    m = belief.models
    s = int(np.flatnonzero(np.asarray(m.label) >= 0)[0])
    before = footprint.points_world(m, s)
    moved = tsdf.recentre(m, s, np.array([2, -3, 1]))
    assert not np.allclose(moved.footprint_xy[s], m.footprint_xy[s])
    np.testing.assert_allclose(footprint.points_world(moved, s), before, atol=1e-6)
    dirs = footprint.directions()
    np.testing.assert_allclose(
        np.einsum("kj,kj->k", np.asarray(moved.footprint_xy[s]), dirs), np.asarray(moved.footprint_h[s]), atol=1e-6
    )
    fresh = tsdf.activate(m, s, s, np.asarray(m.T_world_grid[s]))
    assert len(footprint.points(fresh, s)) == 0 and len(footprint.points(m, s)) > 0


def test_front_x_is_the_hulls_front_on_each_line():
    """Against the hull's edges (scipy's ConvexHull): random point sets, lines inside and outside the hull."""
    from scipy.spatial import ConvexHull

    rng = np.random.default_rng(0)
    for _ in range(20):
        pts = rng.normal(size=(rng.integers(3, 33), 2)) * [0.03, 0.02]
        hull = pts[ConvexHull(pts).vertices]
        ys = np.linspace(pts[:, 1].min() - 0.01, pts[:, 1].max() + 0.01, 41)
        got = footprint.front_x(pts, ys)
        for y, g in zip(ys, got):
            a, b = hull, np.roll(hull, -1, axis=0)
            cross = (np.minimum(a[:, 1], b[:, 1]) <= y) & (y <= np.maximum(a[:, 1], b[:, 1])) & (a[:, 1] != b[:, 1])
            if not cross.any():
                assert g == np.inf
                continue
            t = (y - a[cross, 1]) / (b[cross, 1] - a[cross, 1])
            assert g == pytest.approx((a[cross, 0] + t * (b[cross, 0] - a[cross, 0])).min(), abs=1e-12)
    assert footprint.front_x(np.zeros((0, 2)), [0.0]) == np.inf
    np.testing.assert_allclose(footprint.front_x([[0.1, 0.0], [0.2, 0.0]], [0.0, 1e-3]), [0.1, np.inf])


def test_span_front_x_is_the_least_front_over_the_span():
    """Against a dense sampling of front_x over the span (never below it, within 1e-9 of its least value); a span
    beside the hull falls back to the front-most point."""
    rng = np.random.default_rng(1)
    for _ in range(30):
        pts = rng.normal(size=(rng.integers(3, 33), 2)) * [0.03, 0.02]
        y0 = rng.uniform(pts[:, 1].min(), pts[:, 1].max())
        lo, hi = y0 - 0.0125, y0 + 0.0125
        dense = footprint.front_x(pts, np.linspace(lo, hi, 20001))
        got = footprint.span_front_x(pts, lo, hi)
        assert got == pytest.approx(dense[np.isfinite(dense)].min(), abs=2e-6)
        assert got <= dense[np.isfinite(dense)].min() + 1e-12
    pts = np.array([[0.1, 0.0], [0.2, 0.05], [0.15, -0.02]])
    assert footprint.span_front_x(pts, 0.3, 0.4) == 0.1


def test_cubes_behind_the_observed_front_have_the_object_in_front_of_them(first_view):
    """Every cube :func:`footprint.behind_front` marks (first view of 8-2-3, every seen object) has its object
    on every line (y, z) through it, at or in front of the cube's low x face: the object lies between the cube
    and the space in front of it. Cubes start 3 cm up and end below the object's seen top."""
    _, belief, poses, objects = first_view
    ws, m = belief.config.workspace, belief.models
    v, o = ws.voxel_m, np.asarray(ws.origin_m)
    marked = 0
    for s in np.flatnonzero(np.asarray(m.label) >= 0):
        behind = footprint.behind_front(m, int(s), ws, 0.03)
        cubes = np.argwhere(behind)
        marked += len(cubes)
        for ix, iy, iz in cubes[np.random.default_rng(int(s)).choice(len(cubes), min(40, len(cubes)), replace=False)]:
            lo = o + np.array([ix, iy, iz]) * v
            assert lo[2] >= o[2] + 0.03 - 1e-9 and lo[2] + v <= footprint.seen_top_world(m, int(s)) + 1e-9
            for y in (lo[1] + 1e-4, lo[1] + v / 2, lo[1] + v - 1e-4):
                for z in (lo[2] + 1e-4, lo[2] + v - 1e-4):
                    xs = np.arange(0.0, lo[0] + 1e-4, 2e-4)  # from the opening to the face
                    line = np.stack([xs, np.full_like(xs, y), np.full_like(xs, z)], -1)
                    assert points_inside(objects[s], poses[s], line, pad_m=1e-4).any(), (s, lo, y, z)
    assert marked > 100
