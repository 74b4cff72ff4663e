"""The fine free-space record (``Belief.net_occluded_fine``) and the sweep checks that read it (``planning.sweep``):
the record holds every object's inside, it sees free what the workspace record cannot (the thin space in front of a
ball), the refined hidden-cube test matches a brute-force overlap test, and an extraction in front of a curved face
no longer meets hidden space that was seen free at the finer scale."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from jaxrecon.env import ShapeError
from jaxrecon.perception.belief import PerceptionConfig, init_belief, with_unobserved
from jaxrecon.perception.grid import VoxelGrid
from jaxrecon.perception.update import perceive
from jaxrecon.planning import sweep
from jaxrecon.planning.primitives import extraction_hits, with_grasp_cuts
from sims.instances import Instance, ObjectSpec, check_scene
from sims.world import World

FLOOR_BAND_M = 0.01


@pytest.fixture(scope="module")
def ball_view(paper):
    """A softball at the back in the middle, a mug and a can beside it; the belief after the first view. At this
    pose of the ball (ycb-8-5's, 1 mm either way changes it), the workspace voxels in front of its equator straddle
    the free margin of its surface."""
    specs = (
        ("054_softball", (0.212, 0.0), 0.944),
        ("025_mug", (0.10, -0.22), 0.0),
        ("005_tomato_soup_can", (0.12, 0.24), 0.0),
    )
    objs = tuple(ObjectSpec("mesh", (x, y, 0.0), yaw, mesh=f"ycb:{n}") for n, (x, y), yaw in specs)
    objs = tuple(dataclasses.replace(o, position=(*o.position[:2], o.half_height + 0.001)) for o in objs)
    inst = Instance("ball-view", 3, 0, objs)
    check_scene(inst, paper.shelf, min_gap_m=0.015)
    with World(inst, paper.shelf, paper.camera) as world:
        cfg = PerceptionConfig.for_shelf(world.shelf, camera=world.camera)
        belief = perceive(init_belief(cfg), world.observe())
        yield world, belief


def test_the_fine_record_holds_every_object_and_sees_free_parts_of_unseen_voxels(ball_view):
    world, b = ball_view
    fg = b.config.fine_workspace
    ws = b.config.workspace
    assert fg.shape == tuple(2 * n for n in ws.shape) and fg.voxel_m == ws.voxel_m / 2
    fine, net = np.asarray(b.net_occluded_fine), np.asarray(b.net_occluded)
    for i in range(len(world.instance.objects)):
        # Labels are exact to about a voxel at silhouettes (a voxel's centre can fall on a pixel just past the
        # object's edge): 1.5 fine voxels inside the surface, as the workspace record is tested 1 voxel inside.
        pts = world.truth.interior_points(i, inset_m=1.5 * fg.voxel_m)
        pts = pts[np.all((pts >= np.asarray(ws.origin_m)) & (pts < np.asarray(ws.high_m)), axis=1)]
        assert len(pts) > 100
        covered = sweep.ws_lookup(b, fine, pts, fine=True)
        assert covered.all(), f"object {i}: {(~covered).sum()} inside points observed free at the fine scale"
        # Nearer the surface, the fine record calls no more of the object free than the workspace record does.
        near = world.truth.interior_points(i, inset_m=fg.voxel_m)
        near = near[np.all((near >= np.asarray(ws.origin_m)) & (near < np.asarray(ws.high_m)), axis=1)]
        assert (~sweep.ws_lookup(b, fine, near, fine=True)).sum() <= (~sweep.ws_lookup(b, net, near)).sum()
    kids = fine.reshape(ws.shape[0], 2, ws.shape[1], 2, ws.shape[2], 2)
    partly_free = net & ~kids.all(axis=(1, 3, 5))
    assert partly_free.sum() > 500, partly_free.sum()  # the finer labels see free parts of many unseen voxels


def test_hidden_cubes_match_a_brute_force_overlap_with_unseen_fine_voxels():
    """Random fine and workspace records over a small region, random 6 mm cubes: a cube meets hidden space iff it
    overlaps a fine voxel never observed free inside a workspace voxel never observed free."""
    rng = np.random.default_rng(2)
    b = init_belief(PerceptionConfig(workspace=VoxelGrid((0.0, -0.4, 0.0), 0.01, (30, 80, 30))))
    ws, fg = b.config.workspace, b.config.fine_workspace
    net = np.zeros(ws.shape, bool)
    net[:6, 30:36, :6] = rng.random((6, 6, 6)) < 0.7
    fine = rng.random(fg.shape) < 0.25
    b = dataclasses.replace(b, net_occluded=jnp.asarray(net), net_occluded_fine=jnp.asarray(fine))
    lo = np.asarray(ws.origin_m) + np.array([0.0, 0.30, 0.0])
    centres = rng.uniform(lo - 0.005, lo + 0.065, (600, 3))
    h = 0.003 * (1 - 1e-3)
    corners = centres[:, None, :] + h * sweep._CORNERS[None]
    got = sweep.hidden_cubes(b, net, corners)
    unseen = fine & net.repeat(2, 0).repeat(2, 1).repeat(2, 2)
    f_lo = np.asarray(fg.origin_m) + np.argwhere(unseen) * fg.voxel_m
    overlap = np.all((centres[:, None] - h < f_lo[None] + fg.voxel_m) & (centres[:, None] + h > f_lo[None]), axis=2)
    want = overlap.any(axis=1)
    assert want.sum() > 50 and (~want).sum() > 50
    np.testing.assert_array_equal(got, want)
    coarse = sweep.ws_lookup(b, net, corners.reshape(-1, 3)).reshape(-1, 8).any(axis=1)
    assert np.any(coarse & ~got) and not np.any(got & ~coarse)  # refined: never more than the workspace test


def test_an_extraction_in_front_of_a_ball_meets_no_space_seen_free_at_the_finer_scale(ball_view):
    """The ball's pull out of the shelf: the workspace record alone leaves some voxels in front of its face never
    observed free (their centres lie within the free margin of the curved surface); with the fine record they are
    seen free. Space really never seen there (marked on both records) still refuses it."""
    world, b = ball_view
    cut = with_grasp_cuts(b, 0, 0.16)
    blind = dataclasses.replace(cut, net_occluded_fine=jnp.ones_like(cut.net_occluded_fine))  # the coarse test
    hit, coarse_hidden, why = extraction_hits(blind, 0, 0.02, FLOOR_BAND_M)
    assert not why and not hit
    assert coarse_hidden > 0
    assert extraction_hits(cut, 0, 0.02, FLOOR_BAND_M)[1] == 0
    ws = b.config.workspace
    c = ws.centres_np()
    front_x = float(world.truth.object_poses()[0][0, 3]) - 0.06
    ahead = (c[..., 0] < front_x) & (np.abs(c[..., 1]) < 0.02) & (np.abs(c[..., 2] - 0.06) < 0.02)
    assert extraction_hits(with_unobserved(cut, ahead), 0, 0.02, FLOOR_BAND_M)[1] > 0


def test_with_unobserved_marks_both_records_and_checks_its_mask(ball_view):
    _, b = ball_view
    mask = np.zeros(b.config.workspace.shape, bool)
    mask[3, 40, 5] = True
    out = with_unobserved(b, mask)
    assert bool(out.net_occluded[3, 40, 5]) and bool(np.asarray(out.net_occluded_fine)[6:8, 80:82, 10:12].all())
    assert int(np.asarray(out.net_occluded).sum() - np.asarray(b.net_occluded).sum()) <= 1
    with pytest.raises(ShapeError, match="mask_ws"):
        with_unobserved(b, mask[:-1])
