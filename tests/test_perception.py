"""The perception step against ground truth: statuses, occlusion, object models and volumes.

The property test drives generated scenes the way a robot would (extract a fully revealed
object, turn it in front of the camera, put it back), moving objects by ground-truth teleports,
and checks at every step that optimistic volumes lie inside the true shapes, that fully revealed
objects lie inside their conservative volumes, and that every object, seen or not, lies inside
the space perception has not observed free.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrecon.camera import Camera
from jaxrecon.env import ShapeError
from jaxrecon.perception import order, volumes
from jaxrecon.perception.belief import PerceptionConfig, init_belief
from jaxrecon.perception.occlusion import occlusion_now
from jaxrecon.perception.update import perceive
from sims.generate import generate_instance_set
from sims.geometry import points_inside
from sims.world import World

SENSING_CENTRE = np.array([-0.25, 0.0, 0.16])  # in front of the opening, in the camera's view


def grid_centres_world(belief, slot: int) -> np.ndarray:
    """(X, Y, Z, 3) world positions of a slot's voxel centres."""
    T = np.asarray(belief.models.T_world_grid[slot], np.float64)
    return belief.models.grid.centres_np() @ T[:3, :3].T + T[:3, 3]


def workspace_lookup(belief, mask: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Value of a workspace mask at the voxel containing each point (False outside the grid)."""
    ws = belief.config.workspace
    idx = np.floor((points - np.asarray(ws.origin_m)) / ws.voxel_m).astype(int)
    inside = np.all((idx >= 0) & (idx < np.asarray(ws.shape)), axis=-1)
    idx = np.clip(idx, 0, np.asarray(ws.shape) - 1)
    return inside & mask[idx[..., 0], idx[..., 1], idx[..., 2]]


def model_lookup(belief, mask: np.ndarray, slot: int, points: np.ndarray) -> np.ndarray:
    """Value of a slot's object-grid mask at the voxel containing each world point."""
    T = np.asarray(belief.models.T_world_grid[slot], np.float64)
    grid = belief.models.grid
    local = (points - T[:3, 3]) @ T[:3, :3]
    idx = np.floor((local - np.asarray(grid.origin_m)) / grid.voxel_m).astype(int)
    inside = np.all((idx >= 0) & (idx < np.asarray(grid.shape)), axis=-1)
    idx = np.clip(idx, 0, np.asarray(grid.shape) - 1)
    return inside & mask[idx[..., 0], idx[..., 1], idx[..., 2]]


def interior_points(obj, T_world_obj: np.ndarray, spacing_m: float, shrink_m: float) -> np.ndarray:
    """(N, 3) world points on a regular grid inside the object shrunk by ``shrink_m``."""
    half = np.asarray(obj.size) / 2 if obj.shape == "box" else np.array([obj.radius, obj.radius, obj.height / 2])
    axes = [np.arange(-h, h + 1e-9, spacing_m) for h in half]
    local = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    pts = local @ T_world_obj[:3, :3].T + T_world_obj[:3, 3]
    return pts[points_inside(obj, T_world_obj, pts, pad_m=-shrink_m)]


def check_volumes(world: World, belief, step: str) -> dict:
    """Assert the volume properties at one step; returns counts for reporting."""
    v = belief.models.grid.voxel_m
    cons = np.asarray(volumes.conservative_in_shelf(belief))
    opt = np.asarray(volumes.optimistic(belief.models))
    net = np.asarray(belief.net_occluded)
    status = np.asarray(order.status_codes(belief.status))
    poses = world.truth.object_poses()
    stats = {"revealed_checked": 0}
    for i, obj in enumerate(world.instance.objects):
        if belief.models.label[i] >= 0:
            centres = grid_centres_world(belief, i)
            # Optimistic inside the truth, at voxel resolution (within one voxel diagonal).
            outside = opt[i] & ~points_inside(obj, poses[i], centres, pad_m=math.sqrt(3) * v)
            assert not outside.any(), f"{step}: object {i}: {outside.sum()} optimistic voxels outside the object"
            if status[i] >= order.REVEALED:
                core = points_inside(obj, poses[i], centres, pad_m=-v)
                missing = core & ~cons[i]
                assert not missing.any(), f"{step}: object {i} (revealed): {missing.sum()} voxels not conservative"
                stats["revealed_checked"] += 1
        # Safety: every object, seen or not, lies in space never observed free or in its own
        # conservative model (an object put back stands where the camera saw free space meanwhile).
        ws = belief.config.workspace
        pts = interior_points(obj, poses[i], spacing_m=0.004, shrink_m=ws.voxel_m)
        in_ws = np.all((pts >= np.asarray(ws.origin_m)) & (pts < np.asarray(ws.high_m)), axis=-1)
        pts = pts[in_ws]
        covered = workspace_lookup(belief, net, pts)
        if belief.models.label[i] >= 0:
            covered |= model_lookup(belief, cons[i], i, pts)
        assert covered.all(), f"{step}: object {i}: {(~covered).sum()} points inside it were observed free"
    return stats


def sensing_poses(T_old: np.ndarray, k: int) -> list[np.ndarray]:
    """k poses of an object in front of the camera, turned about z and tilted."""
    out = []
    for j in range(k):
        yaw, tilt = 2 * math.pi * j / k, (0.35 if j % 2 else -0.35)
        cz, sz, ct, st = math.cos(yaw), math.sin(yaw), math.cos(tilt), math.sin(tilt)
        Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
        Ry = np.array([[ct, 0, st], [0, 1, 0], [-st, 0, ct]])
        T = np.eye(4)
        T[:3, :3] = Ry @ Rz @ T_old[:3, :3]
        T[:3, 3] = SENSING_CENTRE
        out.append(T)
    return out


def run_scene(world: World, config: PerceptionConfig, views: int = 4) -> dict:
    """Reconstruct every object the way a robot would, checking volumes at every step."""
    belief = perceive(init_belief(config), world.observe())
    stats = check_volumes(world, belief, "start")
    done: set[int] = set()
    steps = 1
    for _ in range(len(world.instance.objects)):
        free = np.asarray(order.extractable(belief.status, belief.in_front, belief.flags))
        candidates = [i for i in np.flatnonzero(free) if i not in done]
        if not candidates:
            break
        i = int(candidates[0])
        T_start = world.truth.object_poses()[i]
        T_grid = np.asarray(belief.models.T_world_grid[i], np.float64)
        offset = np.linalg.inv(T_start) @ T_grid  # the grid in the object's frame, fixed while held
        for T in [*sensing_poses(T_start, views), T_start]:
            world.truth.set_object_pose(i, T)
            obs = dataclasses.replace(world.observe(), held_object=i)
            belief = perceive(belief, obs, T_world_grid_held=T @ offset)
            steps += 1
            stats = check_volumes(world, belief, f"object {i} at {np.round(T[:3, 3], 3)}")
        belief = perceive(belief, world.observe())  # released where it was
        belief = dataclasses.replace(belief, status=order.mark_reconstructed(belief.status, i))
        steps += 1
        stats["revealed_checked"] += check_volumes(world, belief, f"object {i} placed back")["revealed_checked"]
        done.add(i)
    stats.update(steps=steps, reconstructed=len(done), belief=belief)
    return stats


@pytest.fixture(scope="module")
def generated():
    return generate_instance_set(seed=11, scenarios=["5-1", "5-2", "5-3", "8-1", "8-3"], per_scenario=4)


def test_volumes_hold_at_every_step_on_20_generated_scenes(generated):
    assert len(generated) == 20
    total_revealed = total_reconstructed = 0
    remaining = []
    for instance in generated:
        with World(instance, generated.shelf, generated.camera) as world:
            config = PerceptionConfig.for_shelf(world.shelf)
            start = volumes.remaining_occluded_m3(perceive(init_belief(config), world.observe()))
            stats = run_scene(world, config)
            end = volumes.remaining_occluded_m3(stats["belief"])
        assert end < start, instance.name
        remaining.append(end / start)
        total_revealed += stats["revealed_checked"]
        total_reconstructed += stats["reconstructed"]
    # The script must really have exercised the revealed-object checks and the sensing.
    assert total_revealed > 100 and total_reconstructed > 40
    assert np.median(remaining) < 0.6


def test_first_frame_matches_the_kernels(paper):
    with World(paper.get("5-1-1"), paper.shelf, paper.camera) as world:
        config = PerceptionConfig.for_shelf(world.shelf)
        obs = world.observe()
        belief = perceive(init_belief(config), obs)
    cam = Camera.from_info(obs.camera)
    occluded, occluder = occlusion_now(config.workspace, cam, obs.depth_m, obs.seg, config.free_margin_m)
    np.testing.assert_array_equal(belief.net_occluded, occluded)
    np.testing.assert_array_equal(belief.occluder, occluder)
    counts = np.bincount(obs.seg[obs.seg >= 0], minlength=config.n_max)
    np.testing.assert_array_equal(belief.status.pixels, counts)
    # A slot for every visible object, none for the hidden object 0.
    np.testing.assert_array_equal(np.asarray(belief.models.label) >= 0, counts > 0)
    assert counts[0] == 0 and order.status_codes(belief.status)[0] == order.HIDDEN
    assert int(belief.frames) == 1
    again = perceive(belief, obs)
    np.testing.assert_array_equal(again.net_occluded, belief.net_occluded)
    seen = np.asarray(belief.models.weight) > 0
    np.testing.assert_array_equal(np.asarray(again.models.weight)[seen], 2 * np.asarray(belief.models.weight)[seen])


def test_jit_and_eager_steps_agree(paper):
    with World(paper.get("8-2-3"), paper.shelf, paper.camera) as world:
        config = PerceptionConfig.for_shelf(world.shelf)
        obs = world.observe()
    jitted = perceive(init_belief(config), obs)
    with jax.disable_jit():
        eager = perceive(init_belief(config), obs)
    np.testing.assert_array_equal(jitted.net_occluded, eager.net_occluded)
    np.testing.assert_array_equal(jitted.models.label, eager.models.label)
    np.testing.assert_allclose(jitted.models.T_world_grid, eager.models.T_world_grid, atol=1e-6)
    np.testing.assert_allclose(jitted.models.tsdf, eager.models.tsdf, atol=1e-5)


def test_bad_observations_are_refused(paper):
    with World(paper.get("5-1-1"), paper.shelf, paper.camera) as world:
        config = PerceptionConfig.for_shelf(world.shelf)
        obs = world.observe()
    belief = init_belief(config)
    cases = [
        (dataclasses.replace(obs, depth_m=obs.depth_m[:100]), "depth_m"),
        (dataclasses.replace(obs, depth_m=np.where(obs.seg == 1, np.nan, obs.depth_m)), "depth_m"),
        (dataclasses.replace(obs, depth_m=-obs.depth_m), "depth_m"),
        (dataclasses.replace(obs, seg=obs.seg.astype(np.float32)), "seg"),
        (dataclasses.replace(obs, seg=np.where(obs.seg == 1, 40, obs.seg)), "seg"),
        (dataclasses.replace(obs, held_object=1), "T_world_grid_held"),
    ]
    for bad, name in cases:
        with pytest.raises(ShapeError, match=name):
            perceive(belief, bad)


def test_a_partly_hidden_objects_grid_grows_when_more_of_it_shows(paper):
    """A wide box half hidden behind a narrow one: once the front box is gone, the wide box's grid
    (here a small 14 cm one) recentres to hold its newly visible points, keeping what it had seen."""
    from jaxrecon.perception.tsdf import object_grid
    from sims.instances import Instance, ObjectSpec

    front = ObjectSpec("box", (0.03, 0.05, 0.076), 0.0, size=(0.04, 0.06, 0.15))
    wide = ObjectSpec("box", (0.16, 0.10, 0.046), 0.0, size=(0.06, 0.11, 0.09))
    instance = Instance(name="half-hidden", n_objects=2, level=3, objects=(front, wide))
    with World(instance, paper.shelf, paper.camera) as world:
        config = PerceptionConfig.for_shelf(world.shelf, object_grid=object_grid(extent_m=0.14))
        belief = perceive(init_belief(config), world.observe())
        assert order.status_codes(belief.status)[1] == order.PARTIAL
        T_before = np.asarray(belief.models.T_world_grid[1])
        seen_before = grid_centres_world(belief, 1)[np.asarray(belief.models.weight[1]) > 0]
        away = np.eye(4)
        away[:3, 3] = [-0.3, -0.3, 0.2]  # the front box taken out of view of the wide one
        world.truth.set_object_pose(0, away)
        belief = perceive(belief, world.observe())
        assert order.status_codes(belief.status)[1] == order.REVEALED
        T_after = np.asarray(belief.models.T_world_grid[1])
        assert abs(T_after[1, 3] - T_before[1, 3]) >= config.object_grid.voxel_m  # it moved along y
        np.testing.assert_allclose(T_after[:3, :3], T_before[:3, :3])
        # What was observed before and still lies in the grid is still observed, where it was.
        in_grid = model_lookup(belief, np.ones(config.object_grid.shape, bool), 1, seen_before)
        still = model_lookup(belief, np.asarray(belief.models.weight[1]) > 0, 1, seen_before[in_grid])
        assert in_grid.mean() > 0.5 and still.mean() > 0.99
        check_volumes(world, belief, "after growth")


def test_workspace_resampling_matches_a_numpy_oracle(paper):
    with World(paper.get("5-2-4"), paper.shelf, paper.camera) as world:
        config = PerceptionConfig.for_shelf(world.shelf)
        belief = perceive(init_belief(config), world.observe())
    masks = np.asarray(volumes.conservative_in_shelf(belief))
    got = np.asarray(volumes.in_workspace(belief.models, masks, config.workspace, cover=False))
    centres = config.workspace.centres_np()
    for slot in np.flatnonzero(np.asarray(belief.models.label) >= 0):
        want = model_lookup(belief, masks[slot], slot, centres)
        assert (got[slot] != want).mean() < 1e-3  # float32 vs float64 at voxel boundaries
    covered = np.asarray(volumes.in_workspace(belief.models, masks, config.workspace, cover=True))
    assert np.all(covered >= got)
    # Covering: every workspace voxel whose cube holds a marked object voxel centre is marked.
    for slot in np.flatnonzero(np.asarray(belief.models.label) >= 0):
        pts = grid_centres_world(belief, int(slot))[masks[slot]]
        ws = config.workspace
        pts = pts[np.all((pts >= np.asarray(ws.origin_m)) & (pts < np.asarray(ws.high_m)), axis=-1)]
        assert len(pts) > 100 and workspace_lookup(belief, covered[slot], pts).all()


def test_a_held_objects_grid_follows_the_given_pose_from_the_first_held_frame(paper):
    """Taken straight to a sensing pose, the held object's grid is where the planner says, never
    recentred onto its new image position (which a still object's grid would be)."""
    with World(paper.get("5-1-1"), paper.shelf, paper.camera) as world:
        config = PerceptionConfig.for_shelf(world.shelf)
        belief = perceive(init_belief(config), world.observe())
        i = 2
        T_start = world.truth.object_poses()[i]
        offset = np.linalg.inv(T_start) @ np.asarray(belief.models.T_world_grid[i], np.float64)
        T_sense = sensing_poses(T_start, 4)[1]
        world.truth.set_object_pose(i, T_sense)
        held = perceive(belief, dataclasses.replace(world.observe(), held_object=i), T_world_grid_held=T_sense @ offset)
    np.testing.assert_allclose(np.asarray(held.models.T_world_grid[i]), T_sense @ offset, atol=1e-5)
    assert bool(held.moved[i]) and not bool(belief.moved[i])
    seen_before = np.asarray(belief.models.weight[i]) > 0
    assert np.all(np.asarray(held.models.weight[i])[seen_before] > 0)  # nothing it had seen was dropped


def test_a_new_slot_starts_from_the_space_earlier_frames_saw_empty(paper):
    """Object 0 of 5-1-1 is hidden behind object 1. Frame 1 sees the scene; frame 2 sees it with object 1 moved
    aside, so object 0 appears. Its new grid starts observed-empty where frame 1 saw the workspace empty (one
    voxel deep), so its conservative volume is smaller than a grid first seen in frame 2 alone, and the true
    object still lies inside it."""
    inst = paper.get("5-1-1")
    objs = list(inst.objects)
    objs[1] = dataclasses.replace(objs[1], position=(0.028, -0.17, objs[1].position[2]))
    moved = dataclasses.replace(inst, objects=tuple(objs))
    with World(inst, paper.shelf, paper.camera) as world:
        config = PerceptionConfig.for_shelf(world.shelf)
        b1 = perceive(init_belief(config), world.observe())
    with World(moved, paper.shelf, paper.camera) as world:
        obs2 = world.observe()
        assert world.truth.visible_pixels()[0] > 0
        inside = world.truth.interior_points(0, 0.005)
    assert int(np.asarray(b1.models.label)[0]) < 0  # not seen in frame 1
    b2 = perceive(b1, obs2)
    alone = perceive(init_belief(config), obs2)
    cons2 = np.asarray(volumes.conservative(b2.models))[0]
    cons_alone = np.asarray(volumes.conservative(alone.models))[0]
    np.testing.assert_allclose(b2.models.T_world_grid[0], alone.models.T_world_grid[0])
    assert cons2.sum() < 0.9 * cons_alone.sum(), (cons2.sum(), cons_alone.sum())
    assert not (cons2 & ~cons_alone).any()  # only removes
    g = b2.models.grid
    T = np.asarray(b2.models.T_world_grid[0], np.float64)
    idx = np.floor(((inside - T[:3, 3]) @ T[:3, :3] - np.asarray(g.origin_m)) / g.voxel_m).astype(int)
    assert cons2[idx[:, 0], idx[:, 1], idx[:, 2]].all()
    # What was inherited lay one voxel deep inside frame 1's free space.
    gained = cons_alone & ~cons2
    free1 = ~np.asarray(b1.net_occluded)
    pts = grid_centres_world(b2, 0)[gained]
    assert workspace_lookup(b1, free1, pts).all()


def test_a_mask_without_sampled_points_waits_for_its_slot(paper):
    """An object whose mask has no pixel among the ones sampled for the grid's place (a sliver seen past a
    neighbour: here one odd pixel) gets no slot yet, instead of a grid at an infinite or NaN pose that no later
    frame could fill; it gets one when it shows properly."""
    with World(paper.get("5-1-1"), paper.shelf, paper.camera) as world:
        obs = world.observe()
    config = PerceptionConfig.for_shelf(world.shelf)
    seg = np.array(obs.seg)
    free = int(np.max(seg)) + 1  # a label no object has
    v, u = np.argwhere((seg >= 0) & (np.asarray(obs.depth_m) > 0))[0]
    v, u = v | 1, u | 1  # an odd row and column: never sampled (visible_bounds' stride 2)
    assert np.asarray(obs.depth_m)[v, u] > 0
    seg[v, u] = free
    b = perceive(init_belief(config), dataclasses.replace(obs, seg=seg))
    assert int(np.asarray(b.models.label)[free]) < 0
    assert np.all(np.isfinite(np.asarray(b.models.T_world_grid)))
    seg[v - 1 : v + 2, u - 1 : u + 2] = free  # now it shows at sampled pixels too
    b = perceive(b, dataclasses.replace(obs, seg=seg))
    assert int(np.asarray(b.models.label)[free]) == free
    assert np.all(np.isfinite(np.asarray(b.models.T_world_grid)))


@pytest.mark.parametrize("name", ["5-2-2", "5-3-4", "8-2-5", "8-3-1", "11-2-3", "11-3-7"])
def test_every_object_lies_in_its_plausible_volume_after_the_first_view(paper, name):
    """The planner's volumes (``volumes.plausible_volumes``: revealed objects cut behind their observed fronts,
    partly seen ones less what other objects were observed to fill) hold every seen object more than 7 mm inside
    its surface; a never-seen object lies in never-observed-free space. (Side faces seen at a grazing angle are
    placed up to about 7 mm off: a pixel spans centimetres along them. The checker keeps 5 mm plus the cover of
    the volumes by 1 cm workspace voxels.)"""
    with World(paper.get(name), paper.shelf, paper.camera) as world:
        belief = perceive(init_belief(PerceptionConfig.for_shelf(world.shelf)), world.observe())
        lost = points_outside_volumes(world, belief, 0.007)
        assert not any(lost), (name, lost)


def points_outside_volumes(world, belief, inset_m: float) -> list[int]:
    """Per object, how many of its true interior points (at least ``inset_m`` inside) lie outside its slot's
    plausible volume, or, for an object without a slot, outside the never-observed-free space."""
    vols = volumes.plausible_volumes(belief)
    labels = np.asarray(belief.models.label)
    out = []
    for oid in range(world.instance.n_objects):
        pts = world.truth.interior_points(oid, inset_m)
        slots = np.flatnonzero(labels == oid)
        if len(slots):
            held = model_lookup(belief, vols[slots[0]], int(slots[0]), pts)
        else:
            held = workspace_lookup(belief, np.asarray(belief.net_occluded), pts)
        out.append(int((~held).sum()))
    return out


def ycb_scene(paper):
    """Five YCB models; the tomato soup can (0) stands behind the cracker box (1), hidden from the camera."""
    specs = (
        ("005_tomato_soup_can", (0.22, 0.0), 0.5),
        ("003_cracker_box", (0.06, 0.0), 0.0),
        ("006_mustard_bottle", (0.10, 0.25), 1.0),
        ("025_mug", (0.08, -0.17), 0.0),
        ("002_master_chef_can", (0.22, -0.30), 0.0),
    )
    from sims.instances import Instance, ObjectSpec, check_scene

    objs = tuple(ObjectSpec("mesh", (x, y, 0.0), yaw, mesh=f"ycb:{n}") for n, (x, y), yaw in specs)
    objs = tuple(dataclasses.replace(o, position=(*o.position[:2], o.half_height + 0.001)) for o in objs)
    inst = Instance("ycb-five", 5, 0, objs)
    check_scene(inst, paper.shelf, min_gap_m=0.015)
    return inst


def test_a_mesh_scene_tells_the_robot_its_objects_are_not_prisms_and_the_volumes_hold_them(paper):
    """``World.priors`` says a mesh scene's objects are not prisms (a box-and-cylinder scene's are). With that
    prior the first view's plausible volumes hold every seen model more than 7 mm inside its solid and the hidden
    one lies in never-observed-free space; with the prism prior the convexity cut's free points (seen beside a
    scanned model's rounded edges and narrower parts, below its highest point) cut true parts of some models."""
    with World(paper.get("5-1-1"), paper.shelf, paper.camera) as w:
        assert w.priors.prism_objects
    with World(ycb_scene(paper), paper.shelf, paper.camera) as world:
        assert not world.priors.prism_objects
        assert world.truth.hidden_objects() == [0]
        obs = world.observe()
        lost = {}
        for prism in (False, True):
            cfg = PerceptionConfig.for_shelf(world.shelf, camera=world.camera, prism_objects=prism)
            lost[prism] = points_outside_volumes(world, perceive(init_belief(cfg), obs), 0.007)
        assert not any(lost[False]), lost
        assert sum(lost[True]) > 100, lost


def test_plausible_volumes_are_cached_per_belief_object(paper, monkeypatch):
    """``plausible_volumes`` answers a repeated call with the very same belief from its cache: equal to a fresh
    computation, a fresh writable array each time (changing it leaves the cache alone); another belief object
    (another scene, or an equal copy, or a new one after the old is gone) gets its own result; beliefs with a numpy
    leaf are not cached."""
    import gc

    config = None
    beliefs = []
    for name in ("5-1-1", "5-2-2"):
        with World(paper.get(name), paper.shelf, paper.camera) as world:
            config = config or PerceptionConfig.for_shelf(world.shelf)
            beliefs.append(perceive(init_belief(config), world.observe()))
    b1, b2 = beliefs
    fresh1, fresh2 = volumes._plausible_volumes(b1), volumes._plausible_volumes(b2)
    assert not np.array_equal(fresh1, fresh2)
    computed = []
    compute = volumes._plausible_volumes
    monkeypatch.setattr(volumes, "_plausible_volumes", lambda b: computed.append(b) or compute(b))

    first = volumes.plausible_volumes(b1)
    again = volumes.plausible_volumes(b1)
    assert len(computed) == 1  # the second call is a cache hit
    np.testing.assert_array_equal(first, fresh1)
    np.testing.assert_array_equal(again, fresh1)
    assert again is not first and again.flags.writeable
    again[:] = ~again  # the caller's own copy
    first[:] = False
    np.testing.assert_array_equal(volumes.plausible_volumes(b1), fresh1)
    assert len(computed) == 1

    np.testing.assert_array_equal(volumes.plausible_volumes(b2), fresh2)  # another belief: its own volumes
    np.testing.assert_array_equal(volumes.plausible_volumes(b1), fresh1)  # both kept (2 entries)
    assert len(computed) == 2

    copy = dataclasses.replace(b1)  # equal leaves, another object: computed, not matched by content
    np.testing.assert_array_equal(volumes.plausible_volumes(copy), fresh1)
    assert len(computed) == 3 and computed[-1] is copy

    with_numpy = dataclasses.replace(b1, moved=np.asarray(b1.moved))  # a mutable leaf: never cached
    for _ in range(2):
        np.testing.assert_array_equal(volumes.plausible_volumes(with_numpy), fresh1)
    assert len(computed) == 5

    for _ in range(3):  # a gone belief's entry never answers for a new object (ids are often recycled)
        gone = dataclasses.replace(b2)
        np.testing.assert_array_equal(volumes.plausible_volumes(gone), fresh2)
        del gone
        gc.collect()
        np.testing.assert_array_equal(volumes.plausible_volumes(dataclasses.replace(b1)), fresh1)
    assert len(volumes._plausible_cache) <= volumes.PLAUSIBLE_CACHE_SIZE


def test_plausible_volumes_on_the_workspace_cover_each_slot_and_are_cached(paper, monkeypatch):
    """``plausible_in_workspace`` is ``in_workspace(cover=True)`` of ``plausible_volumes`` slot by slot (empty
    slots all False), computed once per belief object and returned as a fresh writable copy."""
    with World(paper.get("5-1-1"), paper.shelf, paper.camera) as world:
        belief = perceive(init_belief(PerceptionConfig.for_shelf(world.shelf)), world.observe())
    vols = volumes.plausible_volumes(belief)
    want = np.asarray(volumes.in_workspace(belief.models, jnp.asarray(vols), belief.config.workspace, cover=True))
    computed = []
    compute = volumes._plausible_in_workspace
    monkeypatch.setattr(
        volumes, "_plausible_in_workspace", lambda b, exact=True: computed.append(b) or compute(b, exact)
    )
    got = volumes.plausible_in_workspace(belief)
    np.testing.assert_array_equal(got, want)
    assert got.any(axis=(1, 2, 3)).sum() >= 3 and not got.any(axis=(1, 2, 3)).all()
    got[:] = False
    again = volumes.plausible_in_workspace(belief)
    np.testing.assert_array_equal(again, want)
    assert len(computed) == 1 and again.flags.writeable


def _plausible_volumes_reference(belief) -> np.ndarray:
    """``_plausible_volumes`` the slow way: the surface evidence and the claimed voxels recomputed per slot."""
    cons = np.array(volumes.conservative_in_shelf(belief))
    codes = np.asarray(order.status_codes(belief.status))
    for s in np.flatnonzero(codes >= order.REVEALED):
        near = np.asarray(volumes.surface_evidence(belief.models))[s]
        cons[s] &= np.arange(near.shape[0])[:, None, None] >= volumes._front_index(near, slack=1)[None]
    active = np.asarray(belief.models.label) >= 0
    for s in np.flatnonzero(active & (codes < order.REVEALED)):
        volumes._minus_observed_others(belief, cons, int(s))  # computes _claimed(models) itself
    volumes.convexity_cut(belief, cons)
    return cons


@pytest.mark.parametrize("name", ["5-1-2", "5-3-1", "8-2-5", "11-3-7"])
def test_plausible_volumes_with_shared_evidence_equal_the_per_slot_computation(paper, name):
    """``_plausible_volumes`` computes the surface evidence and the claimed voxels once per belief (shared by every
    slot): the same volumes, voxel for voxel, as recomputing them for each slot, revealed and partly seen slots
    alike (after the first view); ``behind_observed`` and ``_claimed`` with and without the shared evidence
    agree."""
    with World(paper.get(name), paper.shelf, paper.camera) as world:
        belief = perceive(init_belief(PerceptionConfig.for_shelf(world.shelf)), world.observe())
    codes = np.asarray(order.status_codes(belief.status))
    active = np.asarray(belief.models.label) >= 0
    assert (codes[active] >= order.REVEALED).any()
    got = volumes._plausible_volumes(belief)
    np.testing.assert_array_equal(got, _plausible_volumes_reference(belief))
    assert got[active].any(axis=(1, 2, 3)).all()
    evidence = np.asarray(volumes.surface_evidence(belief.models))
    for s in np.flatnonzero(active):
        np.testing.assert_array_equal(
            volumes.behind_observed(belief, int(s), evidence), volumes.behind_observed(belief, int(s))
        )
    np.testing.assert_array_equal(volumes._claimed(belief.models, evidence), volumes._claimed(belief.models))


def test_column_fronts_match_a_loop_oracle():
    """``column_front_index``: per (y, z) row, the first x with evidence in rows y - 1 .. y + 1 at any height, the
    same at every z, X where there is none, and no evidence carried across the grid's y edges."""
    rng = np.random.default_rng(3)
    X, Y, Z = 9, 7, 5
    for density in (0.0, 0.02, 0.1, 0.5):
        ev = rng.random((X, Y, Z)) < density
        ev[:, 0] = False
        ev[2, -1, 3] = True  # in the last row only: row 0 must not see it (a wrap-around would carry it there)
        expected = np.full((Y, Z), X)
        for y in range(Y):
            for x in range(X):
                if any(ev[x, yy].any() for yy in (y - 1, y, y + 1) if 0 <= yy < Y):
                    expected[y, :] = x
                    break
        np.testing.assert_array_equal(volumes.column_front_index(ev), expected)
