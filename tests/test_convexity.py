"""The convexity cut (jaxrecon.perception.convexity): the disk-in-hull kernel against a numpy oracle, jitted and
not; the free labels' lateral slack against brute force; the cut columns against ground truth on paper instances;
a too-coarse camera refused."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrecon.perception import convexity, volumes
from jaxrecon.perception.belief import PerceptionConfig, init_belief
from jaxrecon.perception.update import CoarseCameraError, perceive
from jaxrecon.polygons import convex_hull_2d
from sims.world import World


def _oracle(hull: np.ndarray, apex: np.ndarray, centre: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """(N, M) float: the least signed distance of each disk centre to the edge lines of conv(hull + {apex}),
    less the radius (positive: the disk is inside by that much); -inf for an apex inside the hull. float64."""
    out = np.empty((len(apex), len(centre)))
    for n, p in enumerate(apex):
        poly = convex_hull_2d(np.vstack([hull, p]))
        if not any(np.allclose(v, p) for v in poly):  # the apex is inside the hull: the hull is H itself
            out[n] = -np.inf
            continue
        edge = np.roll(poly, -1, axis=0) - poly
        normal = np.stack([edge[:, 1], -edge[:, 0]], 1) / np.linalg.norm(edge, axis=1, keepdims=True)
        off = np.sum(normal * poly, axis=1)
        out[n] = (off[None] - centre @ normal.T).min(axis=1) - radius
    return out


@pytest.mark.parametrize("jit", [True, False])
def test_disk_in_apex_hull_matches_a_hull_oracle(jit):
    """For random convex polygons (2 to 32 vertices: segments too), apexes and disks, the kernel says a disk lies
    inside conv(H + {apex}) exactly when the oracle's margin is positive (away from the boundary: float32), and
    never for an apex inside H."""
    rng = np.random.default_rng(0)
    checked = inside = 0
    for trial in range(12):
        k = [2, 3, 5, 32][trial % 4]
        if k == 2:
            pts = rng.uniform(-0.05, 0.05, (2, 2))
        else:
            a = np.sort(rng.uniform(0, 2 * np.pi, k))
            r = rng.uniform(0.02, 0.06)
            pts = np.stack([r * np.cos(a), r * 0.7 * np.sin(a)], 1) + rng.uniform(-0.02, 0.02, 2)
        hull = convex_hull_2d(pts)
        apex = rng.uniform(-0.15, 0.15, (300, 2))
        centre = rng.uniform(-0.15, 0.15, (200, 2))
        radius = rng.uniform(0.0, 0.01, 200)
        n, o, v = convexity.hull_constraints(hull, 32)
        args = [jnp.asarray(x, jnp.float32) for x in (n, o, v, apex, centre, radius)]
        if jit:
            got = np.asarray(convexity.disk_in_apex_hull(*args))
        else:
            with jax.disable_jit():
                got = np.asarray(convexity.disk_in_apex_hull(*args))
        want = _oracle(hull, apex, centre, radius)
        sure = np.abs(want) > 1e-5
        assert np.array_equal(got[sure], want[sure] > 0), trial
        assert not got[np.isneginf(want)].any()
        checked += int(sure.sum())
        inside += int(got.sum())
    assert inside > 1000 and checked > 0.99 * 12 * 300 * 200  # both answers are exercised


def test_hull_constraints_refuse_a_degenerate_or_too_large_polygon():
    with pytest.raises(ValueError, match="2 to 4 vertices"):
        convexity.hull_constraints(np.zeros((1, 2)), 4)
    with pytest.raises(ValueError, match="2 to 4 vertices"):
        convexity.hull_constraints(np.random.default_rng(0).uniform(size=(5, 2)), 4)
    with pytest.raises(ValueError, match="repeated vertex"):
        convexity.hull_constraints(np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]]), 4)


def test_the_lateral_slack_bounds_how_far_a_voxel_centre_lies_from_its_pixels_line_of_sight(paper):
    """Brute force over random points of the workspace: the point on the nearest pixel's line of sight at the
    point's camera z lies within ``lateral_slack_m`` of it, and the bound is nearly reached (within 20 %)."""
    with World(paper.get("5-1-1"), paper.shelf, paper.camera) as world:
        camera, shelf = world.camera, world.shelf
    cfg = PerceptionConfig.for_shelf(shelf, camera=camera)
    ws = cfg.workspace
    slack = convexity.lateral_slack_m(camera.intrinsics, camera.T_world_cam, ws.origin_m, ws.high_m)
    assert cfg.free_lateral_m == slack and 0.003 < slack < PerceptionConfig(workspace=ws).free_lateral_m
    rng = np.random.default_rng(1)
    pts = rng.uniform(ws.origin_m, ws.high_m, (20000, 3))
    T_cw = np.linalg.inv(np.asarray(camera.T_world_cam, np.float64))
    p = pts @ T_cw[:3, :3].T + T_cw[:3, 3]
    K = np.asarray(camera.intrinsics.K, np.float64)
    u, v = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
    uc, vc = np.floor(u + 0.5), np.floor(v + 0.5)  # the nearest pixel (jaxrecon.camera.pixel_of)
    ray = np.stack([(uc - K[0, 2]) / K[0, 0] * p[:, 2], (vc - K[1, 2]) / K[1, 1] * p[:, 2], p[:, 2]], 1)
    dist = np.linalg.norm(ray - p, axis=1)
    assert slack * 0.8 < dist.max() <= slack


def test_free_points_lie_on_the_nearest_pixels_line_of_sight_at_the_centres_camera_z(paper):
    """For every workspace centre the point :func:`convexity.free_points` gives projects onto the centre of the
    pixel the centre falls in (float32, as the labels are computed), at the centre's camera z, within the lateral
    slack of it; uncertain pixels are those whose float32 and float64 pixels could differ (near a border)."""
    from jaxrecon.camera import Camera, pixel_of, project

    with World(paper.get("5-1-1"), paper.shelf, paper.camera) as world:
        camera = world.camera
        cfg = PerceptionConfig.for_shelf(world.shelf, camera=camera)
    ws = cfg.workspace
    pts, certain = convexity.free_points(ws, cfg.free_camera)
    assert pts.shape == ws.shape + (3,) and certain.shape == ws.shape and 0.9 < certain.mean() < 1.0
    assert not pts.flags.writeable and convexity.free_points(ws, cfg.free_camera)[0] is pts  # cached
    cam = Camera.from_info(camera)
    centres = ws.centres_np().reshape(-1, 3)
    uv32, z32 = project(jnp.asarray(centres, jnp.float32), cam)
    row, col, inside = (np.asarray(a) for a in pixel_of(uv32, cam))
    uv, z = (np.asarray(a, np.float64) for a in project(jnp.asarray(pts.reshape(-1, 3), jnp.float32), cam))
    ok = certain.reshape(-1)
    assert inside[ok].all()
    np.testing.assert_allclose(uv[ok, 0], col[ok], atol=2e-3)  # on the pixel's centre ray
    np.testing.assert_allclose(uv[ok, 1], row[ok], atol=2e-3)
    np.testing.assert_allclose(z[ok], np.asarray(z32)[ok], atol=1e-5)  # at the centre's camera z
    assert np.linalg.norm(pts.reshape(-1, 3)[ok] - centres[ok], axis=1).max() <= cfg.free_lateral_m + 1e-9


def test_perceive_refuses_a_camera_coarser_than_the_belief_assumes(paper):
    with World(paper.get("5-1-1"), paper.shelf, paper.camera) as world:
        obs = world.observe()
        cfg = PerceptionConfig.for_shelf(world.shelf, camera=world.camera)
    perceive(init_belief(cfg), obs)  # the camera's own slack: accepted
    tight = dataclasses.replace(cfg, free_lateral_m=0.5 * cfg.free_lateral_m)
    with pytest.raises(CoarseCameraError, match="free_lateral_m"):
        perceive(init_belief(tight), obs)
    key = list(cfg.free_camera)
    key[-5] += 0.01  # the camera 1 cm away along world z: not the camera the free points assume
    with pytest.raises(CoarseCameraError, match="free_camera"):
        perceive(init_belief(dataclasses.replace(cfg, free_camera=tuple(key))), obs)


@pytest.mark.parametrize("name,crowded", [("5-2-2", False), ("8-2-3", True), ("11-3-7", True)])
def test_cut_columns_hold_no_part_of_their_object(paper, name, crowded):
    """After the first view, no true interior point of an object lies
    in a column the cut clears from its slot, with or without the scene's gap, and the cut clears something (most
    slots' grids are wider than their objects, and their shadows reach past them); in the crowded scenes the gap
    clears more (shadows beside other objects)."""
    with World(paper.get(name), paper.shelf, paper.camera) as world:
        cfg = PerceptionConfig.for_shelf(world.shelf, camera=world.camera)
        b = perceive(init_belief(cfg), world.observe())
        m, g = b.models, b.models.grid
        free = ~np.asarray(b.net_occluded)
        rays = convexity.free_points(cfg.workspace, cfg.free_camera)
        labels = np.asarray(m.label)
        gaps = np.full(len(labels), cfg.min_gap_m)
        cleared, by_disks, by_points, by_gap = 0, 0, 0, 0
        for s in np.flatnonzero(labels >= 0):
            args = (m, int(s), free, cfg.workspace, cfg.free_lateral_m, cfg.trunc_m)
            cut = convexity.excluded_columns(*args, None, False)
            edge = convexity.excluded_columns(*args)
            exact = convexity.excluded_columns(*args, None, False, rays=rays)
            exact_edge = convexity.excluded_columns(*args, rays=rays)
            gap = convexity.excluded_columns(*args, rays=rays, gaps_m=gaps)
            assert not (edge & ~cut).any() and not (exact_edge & ~exact).any()  # the edge disks are some disks
            assert not (exact_edge & ~gap).any()  # the gap only adds
            pts = world.truth.interior_points(int(labels[s]), 0.0)
            T = np.asarray(m.T_world_grid[s], np.float64)
            idx = np.floor(((pts - T[:3, 3]) @ T[:3, :3] - np.asarray(g.origin_m)) / g.voxel_m).astype(int)
            ins = np.all((idx >= 0) & (idx < np.asarray(g.shape)), axis=1)
            for c in (cut, exact, gap):
                assert not c[idx[ins, 0], idx[ins, 1]].any(), (name, int(s))
            cleared += int((np.asarray(volumes.conservative_in_shelf(b))[s] & cut[:, :, None]).sum())
            by_disks, by_points = by_disks + int(edge.sum()), by_points + int(exact_edge.sum())
            by_gap += int(gap.sum())
        assert cleared > 1000 and by_points > by_disks  # the exact points cut more columns
        assert by_gap > by_points if crowded else by_gap >= by_points  # and the scene's gap more still


def test_the_gap_keeps_a_column_out_only_within_the_gap_of_another_footprint():
    """A seen part ``H`` (a 2 cm square) and another object's footprint ``K`` (a 3 cm square) 3 cm to its side,
    in a grid of 6 mm columns: with a 1 cm gap, the columns wholly within 1 cm of ``K`` (less 0.5 mm of rounding
    and the inscribed polygon's 2 %) are cut; a column with a corner farther out is kept unless the plain cut (no
    gap) already cuts it; and no column with a point farther than 1 cm from ``K`` and outside conv(K + H) is cut."""
    hull = np.array([[0.0, 0.0], [0.02, 0.0], [0.02, 0.02], [0.0, 0.02]])
    other = np.array([[0.0, 0.05], [0.03, 0.05], [0.03, 0.08], [0.0, 0.08]])
    v, n = 0.006, 24
    xs = -0.04 + np.arange(n + 1) * v
    corners = np.stack(np.meshgrid(xs, xs + 0.02, indexing="ij"), axis=-1).reshape(-1, 2)

    def cut(gap_m):
        inside = convexity._inside_others([(other, gap_m)], hull, corners, corners.min(0) - 1, corners.max(0) + 1)
        return convexity._columns_of(inside.reshape(n + 1, n + 1, -1))

    def dist_to_k(p):  # distance from points (..., 2) to the square K
        d = np.maximum(np.maximum(other.min(0) - p, p - other.max(0)), 0.0)
        return np.linalg.norm(d, axis=-1)

    c = corners.reshape(n + 1, n + 1, 2)
    quad = np.stack([c[:-1, :-1], c[1:, :-1], c[:-1, 1:], c[1:, 1:]], axis=2)  # (n, n, 4, 2) column corners
    far = dist_to_k(quad).max(axis=2)  # a column's farthest corner from K
    plain, with_gap = cut(0.0), cut(0.01)
    assert not (plain & ~with_gap).any()
    assert with_gap[far < 0.01 * np.cos(np.pi / convexity.GAP_POLYGON_VERTICES) - 5e-4].all()
    assert (with_gap & ~plain).sum() > 20
    # Soundness: a column cut by the gap alone holds no point p with conv(H + {p}) at least 1 cm from K. Its
    # corners lie in one region, so its centre does: conv(H + {centre}) comes within 1 cm of K.
    centre = quad.mean(axis=2)
    for i, j in np.argwhere(with_gap & ~plain):
        seg = centre[i, j][None] + np.linspace(0, 1, 201)[:, None, None] * (hull[None] - centre[i, j][None, None])
        assert dist_to_k(seg.reshape(-1, 2)).min() < 0.01


def test_a_reconstructed_objects_own_free_voxels_cut_its_unseen_back_soundly(paper):
    """A tall thin box, reconstructed (sensed while held, put back): here sensing leaves the face away from the tool
    unseen, so its conservative volume reaches to the grid's edge behind it. Its own grid's free voxels cut that
    back: no true interior point lies in a cut column, the plausible volume ends within 2 voxels of the true back
    face while the conservative one runs several centimetres further, and a grid tilted within the IK's tolerance
    (as when carried) gets the same volume."""
    from jaxrecon.perception import order
    from jaxrecon.planning.primitives import Planner, reconstruct, slot_points
    from sims.instances import Instance, ObjectSpec

    box = ObjectSpec("box", (0.056, -0.131, 0.076), 0.0, size=(0.04, 0.05, 0.15))
    with World(Instance(name="thin", n_objects=1, level=1, objects=(box,)), paper.shelf, paper.camera) as world:
        ctx = Planner.create(world, seed=0)
        s = int(np.flatnonzero(np.asarray(ctx.belief.models.label) >= 0)[0])
        r = reconstruct(ctx, s)
        assert r.status == "ok", r.reason
        b = ctx.belief
        assert np.asarray(order.status_codes(b.status))[s] == order.RECONSTRUCTED
        m, g, cfg = b.models, b.models.grid, b.config
        cut = convexity.excluded_columns(m, s, None, cfg.workspace, cfg.free_lateral_m, cfg.trunc_m, None, False)
        pts = world.truth.interior_points(int(np.asarray(m.label)[s]), 0.0)
        T = np.asarray(m.T_world_grid[s], np.float64)
        idx = np.floor(((pts - T[:3, 3]) @ T[:3, :3] - np.asarray(g.origin_m)) / g.voxel_m).astype(int)
        ins = np.all((idx >= 0) & (idx < np.asarray(g.shape)), axis=1)
        assert ins.mean() > 0.99 and not cut[idx[ins, 0], idx[ins, 1]].any()
        cons = np.asarray(volumes.conservative_in_shelf(b))[s]
        plaus = volumes.plausible_volumes(b)[s]
        back = float(box.position[0] + box.size[0] / 2)
        cons_back = slot_points(b, s, cons)[:, 0].max()
        plaus_back = slot_points(b, s, plaus)[:, 0].max()
        assert cons_back > back + 0.03  # the unseen back, without the cut
        assert back - g.voxel_m < plaus_back <= back + 2 * g.voxel_m
        # Tilted by half a degree about x (the tcp's tolerance is 1 degree): the same volume.
        c, sn = np.cos(np.radians(0.5)), np.sin(np.radians(0.5))
        T_tilt = np.array(m.T_world_grid)
        T_tilt[s, :3, :3] = T_tilt[s, :3, :3] @ np.array([[1, 0, 0], [0, c, -sn], [0, sn, c]], np.float32)
        tilted = dataclasses.replace(b, models=dataclasses.replace(m, T_world_grid=jnp.asarray(T_tilt)))
        np.testing.assert_array_equal(volumes.plausible_volumes(tilted)[s], plaus)
