"""Per-object TSDF fusion: an independent numpy reference on rendered observations (jit and eager),
the geometry of a fused box (at rest and held), unused slots, recentring, and bad inputs."""

from __future__ import annotations

import dataclasses

import jax
import mujoco
import numpy as np
import pytest

from jaxrecon.camera import Camera
from jaxrecon.env import SEG_ROBOT, CameraInfo, ShapeError
from jaxrecon.perception import tsdf as T
from sims.instances import Instance, ObjectSpec
from sims.kinematics import solve_tool_ik
from sims.scene import Q_HOME
from sims.world import World

TOL = 1e-5
INTO_SHELF = np.array([1.0, 0.0, 0.0])
N_SLOTS = 6  # four visible objects of 5-1-1, two unused slots
GRID_OFFSET_M = np.array([0.004, -0.0025, 0.01])  # grids not centred on the objects, nor voxel-aligned


def reference_fuse(tsdf, weight, T_world_grid, label, grid, trunc_m, max_weight, info: CameraInfo, depth, seg):
    """The fusion rule in float64 numpy, one slot at a time, from the camera's float64 info.

    Returns (tsdf, weight) and a mask of voxels too close to a discontinuity of the rule (a pixel
    edge, the near plane, a truncation threshold) for float32 and float64 to be compared there.
    """
    tsdf, weight = np.array(tsdf, np.float64), np.array(weight, np.float64)
    ambiguous = np.zeros(tsdf.shape, bool)
    intr = info.intrinsics
    T_cam_world = np.linalg.inv(info.T_world_cam)
    centres = grid.centres_np()
    for b in range(len(label)):
        if label[b] < 0:
            continue
        p_world = centres @ T_world_grid[b, :3, :3].T + T_world_grid[b, :3, 3]
        p = p_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        z = p[..., 2]
        u = intr.fx * p[..., 0] / z + intr.cx
        v = intr.fy * p[..., 1] / z + intr.cy
        col, row = np.floor(u + 0.5).astype(int), np.floor(v + 0.5).astype(int)
        inside = (col >= 0) & (col < intr.width) & (row >= 0) & (row < intr.height)
        r, c = np.clip(row, 0, intr.height - 1), np.clip(col, 0, intr.width - 1)
        d, s = depth[r, c].astype(np.float64), seg[r, c]
        sdf = d - z
        own = s == label[b]
        seen = inside & (z >= intr.near_m) & (d > 0) & (s != SEG_ROBOT)
        update = seen & np.where(own, sdf >= -trunc_m, sdf > 0)
        value = np.where(own, np.clip(sdf / trunc_m, -1.0, 1.0), 1.0)
        w1 = weight[b] + 1.0
        tsdf[b] = np.where(update, (tsdf[b] * weight[b] + value) / w1, tsdf[b])
        weight[b] = np.where(update, np.minimum(w1, max_weight), weight[b])

        def near_edge(x):
            return np.abs(x + 0.5 - np.round(x + 0.5)) < 2e-4  # float32 pixel coordinates: ~2e-5 px

        threshold = np.where(own, sdf + trunc_m, sdf)
        ambiguous[b] = near_edge(u) | near_edge(v) | (np.abs(z - intr.near_m) < 1e-6) | (np.abs(threshold) < 1e-6)
    return tsdf, weight, ambiguous


def translation(p) -> np.ndarray:
    out = np.eye(4)
    out[:3, 3] = p
    return out


def _args(obs):
    """(camera, depth_m, seg) of an observation, the arguments of :func:`T.fuse` after the models."""
    return Camera.from_info(obs.camera), obs.depth_m, obs.seg


def teleport(world: World, i: int, T_world_obj: np.ndarray) -> None:
    """Put object i at a pose (tests only: no physics, no audit)."""
    a = world.model.joint(f"obj{i}_free").qposadr[0]
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(T_world_obj[:3, :3]).reshape(-1))
    world.data.qpos[a : a + 3] = T_world_obj[:3, 3]
    world.data.qpos[a + 3 : a + 7] = quat
    mujoco.mj_kinematics(world.model, world.data)


def held_at_tool(world: World, i: int, tool_pos, offset_m: float) -> np.ndarray:
    """Move the tool to ``tool_pos`` (pointing into the shelf) and object i rigidly in front of the
    cup, ``offset_m`` along the tool axis; returns the object's new pose from forward kinematics."""
    q = solve_tool_ik(world.model, tool_pos, INTO_SHELF, Q_HOME)
    assert q is not None
    world.truth.set_configuration(q)
    T_world_obj = world.tcp_pose() @ translation([0.0, 0.0, offset_m])
    teleport(world, i, T_world_obj)
    return T_world_obj


@pytest.fixture(scope="module")
def sequence(paper):
    """Observations of 5-1-1 and the slot poses for each: [(obs, T_world_grid (B, 4, 4))].

    At rest twice; with the tool inside the shelf (robot pixels over the scene); object 2 held at
    the tool in front of the shelf, its grid riding along (pose from forward kinematics)."""
    world = World(paper.get("5-1-1"), paper.shelf, paper.camera)
    try:
        labels = np.array([1, 2, 3, 4, -1, -1])
        poses = world.truth.object_poses()
        T0 = np.tile(np.eye(4), (N_SLOTS, 1, 1))
        for b, i in enumerate(labels[:4]):
            T0[b] = translation(poses[i, :3, 3] + GRID_OFFSET_M)
        obs0 = world.observe()
        q = solve_tool_ik(world.model, [0.0, 0.2, 0.12], INTO_SHELF, Q_HOME, collision_free=True)
        world.truth.set_configuration(q)
        obs_robot = world.observe()
        assert (obs_robot.seg == SEG_ROBOT).sum() > 1000
        T_world_obj = held_at_tool(world, 2, [-0.06, 0.24, 0.16], 0.021)
        T_held = T0.copy()
        T_held[1] = T_world_obj @ np.linalg.inv(poses[2]) @ T0[1]
        obs_held = world.observe()
        assert (obs_held.seg == 2).sum() > 50 and (obs_held.seg == SEG_ROBOT).sum() > 1000
    finally:
        world.close()
    return labels, [(obs0, T0), (obs0, T0), (obs_robot, T0), (obs_held, T_held)]


def run_ours(labels, steps, **params):
    models = T.init_models(N_SLOTS, **params)
    for b, label in enumerate(labels):
        if label >= 0:
            models = T.activate(models, b, label, steps[0][1][b])
    out = []
    for obs, T_world_grid in steps:
        for b in range(N_SLOTS):
            models = T.set_pose(models, b, T_world_grid[b])
        models = T.fuse(models, Camera.from_info(obs.camera), obs.depth_m, obs.seg)
        out.append(models)
    return out


def run_reference(labels, steps, grid, trunc_m, max_weight):
    tsdf = np.ones((N_SLOTS, *grid.shape))
    weight = np.zeros((N_SLOTS, *grid.shape))
    ambiguous = np.zeros(tsdf.shape, bool)
    out = []
    for obs, T_world_grid in steps:
        tsdf, weight, amb = reference_fuse(
            tsdf, weight, T_world_grid, labels, grid, trunc_m, max_weight, obs.camera, obs.depth_m, obs.seg
        )
        ambiguous |= amb
        out.append((tsdf, weight, ambiguous.copy()))
    return out


@pytest.mark.parametrize(
    "jit, params",
    [(True, {}), (False, {}), (True, {"trunc_m": 0.018, "max_weight": 2.0})],
    ids=["jit", "eager", "jit-trunc18mm-maxweight2"],
)
def test_fusion_matches_the_numpy_reference(sequence, jit, params):
    labels, steps = sequence
    if jit:
        ours = run_ours(labels, steps, **params)
    else:
        with jax.disable_jit():
            ours = run_ours(labels, steps, **params)
    m = ours[0]
    ref = run_reference(labels, steps, m.grid, m.trunc_m, m.max_weight)
    for k, (models, (tsdf, weight, ambiguous)) in enumerate(zip(ours, ref)):
        assert ambiguous.mean() < 0.002, (k, ambiguous.mean())
        ok = ~ambiguous
        err_t = np.abs(np.asarray(models.tsdf) - tsdf)[ok]
        err_w = np.abs(np.asarray(models.weight) - weight)[ok]
        assert err_t.max() <= TOL and err_w.max() <= TOL, (k, err_t.max(), err_w.max())
    final_tsdf, final_weight, _ = ref[-1]
    # The fusions did something: every active slot saw its object and empty space around it.
    for b in range(4):
        assert (final_weight[b] > 0).sum() > 5000 and ((final_weight[b] > 0) & (final_tsdf[b] <= 0)).sum() > 50
    assert np.asarray(ours[1].weight).max() == 2.0 and np.asarray(ours[-1].weight).max() == min(4.0, m.max_weight)


def test_unused_slots_never_change(sequence):
    labels, steps = sequence
    models = run_ours(labels, steps)[-1]
    for b in (4, 5):
        assert np.all(np.asarray(models.tsdf[b]) == 1.0) and np.all(np.asarray(models.weight[b]) == 0.0)
        assert int(models.label[b]) == -1
    # A slot freed with label -1 is reset and stays untouched by later fusions.
    obs = steps[0][0]
    freed = T.activate(models, 0, -1, np.eye(4))
    after = T.fuse(freed, Camera.from_info(obs.camera), obs.depth_m, obs.seg)
    assert np.all(np.asarray(after.tsdf[0]) == 1.0) and np.all(np.asarray(after.weight[0]) == 0.0)
    np.testing.assert_array_equal(np.asarray(after.tsdf[1:4]), np.asarray(T.fuse(models, *_args(obs)).tsdf[1:4]))


def test_robot_pixels_and_missing_returns_update_nothing(sequence):
    labels, steps = sequence
    models = run_ours(labels, steps[:1])[-1]
    obs = steps[0][0]
    robot = np.full_like(obs.seg, SEG_ROBOT)
    for depth, seg in ((obs.depth_m, robot), (np.zeros_like(obs.depth_m), obs.seg)):
        after = T.fuse(models, Camera.from_info(obs.camera), depth, seg)
        np.testing.assert_array_equal(np.asarray(after.tsdf), np.asarray(models.tsdf))
        np.testing.assert_array_equal(np.asarray(after.weight), np.asarray(models.weight))


def test_voxels_before_the_near_plane_update_nothing(sequence):
    """A grid around the camera: voxels behind it or nearer than near_m stay unobserved."""
    obs = sequence[1][0][0]
    T_world_cam = obs.camera.T_world_cam
    models = T.activate(T.init_models(1), 0, 0, T_world_cam)  # grid frame = camera frame
    after = T.fuse(models, *_args(obs))
    z = models.grid.centres_np()[..., 2]
    weight = np.asarray(after.weight[0])
    near = obs.camera.intrinsics.near_m
    assert np.all(weight[z < near] == 0) and (z < near).sum() > 1000
    assert (weight[z >= near] > 0).sum() > 1000


BOX = ObjectSpec("box", (0.12, 0.05, 0.045), 0.0, size=(0.05, 0.06, 0.09))


def box_outside_m(points_box: np.ndarray) -> np.ndarray:
    """L-infinity distance of box-frame points outside BOX (<= 0 inside), metres."""
    return np.max(np.abs(points_box) - np.array(BOX.size) / 2, axis=-1)


def test_fused_box_lies_inside_the_true_box_at_rest_and_held(paper):
    """After fusing the render of a single box, observed voxels with tsdf <= 0 lie inside the box
    dilated by one voxel and observed voxels well outside it are positive; the same holds, in
    the box's frame, after fusing a second view with the box held at the tool (grid riding along)."""
    world = World(Instance("one-box", 1, 1, (BOX,)), paper.shelf, paper.camera)
    try:
        T_world_box = world.truth.object_poses()[0]
        T_box_grid = translation(GRID_OFFSET_M)
        models = T.init_models(2)
        models = T.activate(models, 0, 0, T_world_box @ T_box_grid)
        voxel = models.grid.voxel_m
        centres_box = models.grid.centres_np() + GRID_OFFSET_M
        outside = box_outside_m(centres_box)
        counts = []
        for held in (False, True):
            if held:
                T_world_box = held_at_tool(world, 0, [-0.08, 0.05, 0.16], BOX.size[0] / 2 + 0.001)
                models = T.set_pose(models, 0, T_world_box @ T_box_grid)
            models = T.fuse(models, *_args(world.observe()))
            tsdf, weight = np.asarray(models.tsdf[0]), np.asarray(models.weight[0])
            negative = (weight > 0) & (tsdf <= 0)
            assert negative.sum() > 100
            assert outside[negative].max() <= voxel + 1e-9, outside[negative].max()
            far = (weight > 0) & (outside > 2 * voxel)
            assert far.sum() > 5000 and np.all(tsdf[far] > 0)
            counts.append(negative.sum())
        assert counts[1] > counts[0]  # the held view showed faces the first view did not
        np.testing.assert_array_equal(np.asarray(models.weight[1]), 0.0)
    finally:
        world.close()


def test_recentre_keeps_world_space_content(sequence):
    labels, steps = sequence
    models = run_ours(labels, steps)[-1]  # slot 1 has a rotated (held) pose
    grid = models.grid
    X, Y, Z = grid.shape
    centres = grid.centres_np()
    for slot, shift in ((0, (2, -3, 1)), (1, (-1, 0, 4))):
        moved = T.recentre(models, slot, np.array(shift))
        old_T, new_T = np.asarray(models.T_world_grid[slot]), np.asarray(moved.T_world_grid[slot])
        # Voxel i of the new grid sits where voxel i + shift of the old one did.
        i = np.array([5, 7, 9])
        np.testing.assert_allclose(
            new_T[:3, :3] @ centres[tuple(i)] + new_T[:3, 3],
            old_T[:3, :3] @ centres[tuple(i + shift)] + old_T[:3, 3],
            atol=1e-6,
        )
        sx, sy, sz = shift
        dst = np.s_[max(0, -sx) : X - max(0, sx), max(0, -sy) : Y - max(0, sy), max(0, -sz) : Z - max(0, sz)]
        src = np.s_[max(0, sx) : X + min(0, sx), max(0, sy) : Y + min(0, sy), max(0, sz) : Z + min(0, sz)]
        for name, fill in (("tsdf", 1.0), ("weight", 0.0)):
            new, old = np.asarray(getattr(moved, name)[slot]), np.asarray(getattr(models, name)[slot])
            np.testing.assert_array_equal(new[dst], old[src])
            exposed = np.ones(grid.shape, bool)
            exposed[dst] = False
            assert exposed.sum() > 0 and np.all(new[exposed] == fill)
            others = [b for b in range(N_SLOTS) if b != slot]
            np.testing.assert_array_equal(
                np.asarray(getattr(moved, name))[others], np.asarray(getattr(models, name))[others]
            )
        # Fusing after recentring agrees with recentring after fusing where both grids overlap.
        obs = steps[0][0]
        a = T.fuse(moved, *_args(obs))
        b = T.recentre(T.fuse(models, *_args(obs)), slot, np.array(shift))
        np.testing.assert_allclose(np.asarray(a.tsdf[slot])[dst], np.asarray(b.tsdf[slot])[dst], atol=TOL)
        np.testing.assert_array_equal(np.asarray(a.weight[slot])[dst], np.asarray(b.weight[slot])[dst])


def test_activate_resets_and_set_pose_keeps_contents(sequence):
    labels, steps = sequence
    models = run_ours(labels, steps[:1])[-1]
    pose = translation([0.1, 0.2, 0.3])
    moved = T.set_pose(models, 2, pose)
    np.testing.assert_array_equal(np.asarray(moved.tsdf), np.asarray(models.tsdf))
    np.testing.assert_allclose(np.asarray(moved.T_world_grid[2]), pose, atol=1e-7)
    fresh = T.activate(models, 2, 7, pose)
    assert (
        int(fresh.label[2]) == 7 and np.all(np.asarray(fresh.weight[2]) == 0) and np.all(np.asarray(fresh.tsdf[2]) == 1)
    )
    np.testing.assert_array_equal(np.asarray(fresh.tsdf[3]), np.asarray(models.tsdf[3]))


def test_default_grid_holds_the_largest_objects():
    grid = T.object_grid()
    assert grid.voxel_m == 0.006 and grid.shape == (40, 40, 40)
    np.testing.assert_allclose(grid.high_m, -np.array(grid.origin_m))  # centred on its frame
    assert min(h - o for h, o in zip(grid.high_m, grid.origin_m)) >= 0.22  # YCB objects to ~22 cm
    models = T.init_models(3)
    assert models.trunc_m == pytest.approx(0.006) and models.n_slots == 3
    assert models.tsdf.shape == (3, 40, 40, 40) and models.label.dtype == np.int32


def test_bad_inputs_raise_shape_errors_naming_the_argument(sequence):
    labels, steps = sequence
    obs = steps[0][0]
    camera = Camera.from_info(obs.camera)
    models = T.init_models(2)
    depth, seg = obs.depth_m, obs.seg
    cases = [
        ((models, camera, depth[:-1], seg), "depth_m"),
        ((models, camera, depth, seg[:, :-1]), "seg"),
        ((models, camera, depth, seg.astype(np.float32)), "seg"),
        ((models, camera, np.where(seg == 1, -1.0, depth), seg), "depth_m"),
        ((models, camera, np.where(seg == 1, np.nan, depth), seg), "depth_m"),
        ((dataclasses.replace(models, T_world_grid=models.T_world_grid[:, :3]), camera, depth, seg), "T_world_grid"),
        ((dataclasses.replace(models, T_world_grid=models.T_world_grid[:1]), camera, depth, seg), "T_world_grid"),
        ((dataclasses.replace(models, tsdf=models.tsdf[:, :-1]), camera, depth, seg), "tsdf"),
        ((dataclasses.replace(models, weight=models.weight[:1]), camera, depth, seg), "weight"),
        ((dataclasses.replace(models, label=models.label.astype(np.float32)), camera, depth, seg), "label"),
    ]
    for args, name in cases:
        with pytest.raises(ShapeError, match=name):
            T.fuse(*args)
    with pytest.raises(ShapeError, match="T_world_grid"):
        T.activate(models, 0, 1, np.eye(4)[:3])
    with pytest.raises(ShapeError, match="T_world_grid"):
        T.set_pose(models, 0, np.eye(3))
    with pytest.raises(ShapeError, match="shift_voxels"):
        T.recentre(models, 0, np.array([1, 2]))
    with pytest.raises(ValueError, match="n_slots"):
        T.init_models(0)
