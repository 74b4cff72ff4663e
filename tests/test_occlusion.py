"""Workspace voxel occlusion: a numpy reference on rendered and synthetic images (jit and eager),
bad inputs, the analytic shadow of a single box, net occlusion as an intersection, robot pixels."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrecon.camera import Camera
from jaxrecon.env import SEG_BACKGROUND, SEG_ROBOT, SEG_SHELF, CameraInfo, CameraIntrinsics, ShapeError
from jaxrecon.perception import occlusion as occ
from jaxrecon.perception.grid import VoxelGrid
from sims.instances import Instance, ObjectSpec
from sims.world import World

#: Perturbations under which a reference label counts as numerically determined: 10x the measured
#: float32 error of the kernel's projection (2e-5 px, 8e-8 m).
PIXEL_TOL = 2e-4
DEPTH_TOL_M = 1e-6


@pytest.fixture(scope="module")
def grid(paper) -> VoxelGrid:
    return VoxelGrid.covering(paper.shelf.low, paper.shelf.high, 0.01)


def render(instance, paper):
    with World(instance, paper.shelf, paper.camera) as world:
        return world.observe(), world.truth.objects()


def project_np(grid: VoxelGrid, info: CameraInfo, du=0.0, dv=0.0):
    """Camera z (N,) of every voxel centre, and its pixel row, col (N,) where ``ok`` (N,): in view."""
    c = grid.centres_np().reshape(-1, 3)
    T = np.linalg.inv(info.T_world_cam)
    p = np.einsum("ij,nj->ni", T[:3, :3], c) + T[:3, 3]
    intr = info.intrinsics
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intr.fx * p[:, 0] / z + intr.cx + du
        v = intr.fy * p[:, 1] / z + intr.cy + dv
    ok = (z > intr.near_m) & np.isfinite(u) & np.isfinite(v)
    col = np.floor(np.where(ok, u, -1.0) + 0.5).astype(np.int64)
    row = np.floor(np.where(ok, v, -1.0) + 0.5).astype(np.int64)
    ok &= (col >= 0) & (col < intr.width) & (row >= 0) & (row < intr.height)
    return z, np.where(ok, row, 0), np.where(ok, col, 0), ok


def reference(grid: VoxelGrid, info: CameraInfo, depth, seg, margin, du=0.0, dv=0.0, dz=0.0):
    """Numpy float64 reference: (occluded, occluder) of every voxel, pixel and depth perturbed."""
    z, row, col, ok = project_np(grid, info, du, dv)
    d = np.where(ok, depth[row, col], 0.0)
    s = np.where(ok, seg[row, col], SEG_BACKGROUND)
    valid = ok & (d > 0) & (s != SEG_ROBOT)
    free = valid & (z + dz < d - margin)
    occluder = np.where(valid & ~free & (s >= 0), s, -1)
    return (~free).reshape(grid.shape), occluder.reshape(grid.shape)


def assert_matches_reference(grid, info, depth, seg, occluded, occluder, margin=None) -> int:
    """Exact agreement where the reference is numerically determined; elsewhere one of the labels
    the perturbed references give. Returns the number of undetermined voxels."""
    margin = occ.default_free_margin_m(grid) if margin is None else margin
    occluded, occluder = np.asarray(occluded), np.asarray(occluder)
    assert occluded.shape == occluder.shape == grid.shape
    assert occluded.dtype == np.bool_ and occluder.dtype == np.int32
    base = reference(grid, info, depth, seg, margin)
    shifts = [(a * PIXEL_TOL, b * PIXEL_TOL, 0.0) for a in (-1, 0, 1) for b in (-1, 0, 1)]
    shifts += [(0.0, 0.0, -DEPTH_TOL_M), (0.0, 0.0, DEPTH_TOL_M)]
    variants = [reference(grid, info, depth, seg, margin, *s) for s in shifts]
    determined = np.all([(o == base[0]) & (k == base[1]) for o, k in variants], axis=0)
    np.testing.assert_array_equal(occluded[determined], base[0][determined])
    np.testing.assert_array_equal(occluder[determined], base[1][determined])
    admissible = np.any([(occluded == o) & (occluder == k) for o, k in variants], axis=0)
    assert admissible.all(), f"{(~admissible).sum()} voxels with a label no reference gives"
    # Ties are real: the paper's camera puts the voxel centres at x = 0.005, z = 0.045 exactly on the
    # boundary between pixel rows 127 and 128.
    assert (~determined).sum() < 1e-2 * grid.n_voxels
    return int((~determined).sum())


def check_both_modes(grid, info, depth, seg) -> None:
    camera = Camera.from_info(info)
    jitted = occ.occlusion_from_images(grid, camera, depth, seg)
    with jax.disable_jit():
        eager = occ.occlusion_now(grid, camera, jnp.asarray(depth), jnp.asarray(seg))
    for occluded, occluder in (jitted, eager):
        assert_matches_reference(grid, info, depth, seg, occluded, occluder)


@pytest.mark.parametrize("name", ["5-1-1", "8-2-3", "11-3-5"])
def test_rendered_observations_match_the_numpy_reference(paper, grid, name):
    obs, _ = render(paper.get(name), paper)
    check_both_modes(grid, obs.camera, obs.depth_m, obs.seg)
    occluded, occluder = occ.occlusion_now(grid, Camera.from_info(obs.camera), obs.depth_m, obs.seg)
    visible = set(np.unique(obs.seg[obs.seg >= 0]).tolist())
    labels = set(np.unique(np.asarray(occluder)).tolist())
    assert labels - {-1} <= visible and len(labels - {-1}) >= 1
    assert 0.02 < float(np.mean(occluded)) < 0.9
    assert np.asarray(occluded)[np.asarray(occluder) >= 0].all()  # behind an object: never free


def test_synthetic_images_match_the_numpy_reference(paper, grid):
    """Random depth (with holes) and labels of every kind, from the paper's camera and a small one."""
    rng = np.random.default_rng(7)
    with World(paper.get("5-1-1"), paper.shelf, paper.camera) as world:
        info = world.camera
    small = CameraInfo(CameraIntrinsics.from_fovy(64, 48, 70.0, 0.05, 3.0), info.T_world_cam)
    for cam_info in (info, small):
        h, w = cam_info.intrinsics.height, cam_info.intrinsics.width
        depth = rng.uniform(0.2, 1.4, (h, w)).astype(np.float32)
        depth[rng.random((h, w)) < 0.1] = 0.0
        seg = rng.choice([SEG_BACKGROUND, SEG_ROBOT, SEG_SHELF, 0, 1, 2], size=(h, w)).astype(np.int32)
        check_both_modes(grid, cam_info, depth, seg)


def test_a_depth_plane_frees_exactly_the_voxels_in_front_of_it():
    """Camera at the origin looking along world +z: voxels with near < z < plane - margin are free."""
    info = CameraInfo(CameraIntrinsics.from_fovy(200, 200, 90.0, 0.2, 5.0), np.eye(4))
    grid = VoxelGrid((-0.1, -0.1, 0.12), 0.02, (10, 10, 40))
    depth = np.full((200, 200), 0.5, np.float32)
    seg = np.full((200, 200), 3, np.int32)
    occluded, occluder = occ.occlusion_from_images(grid, Camera.from_info(info), depth, seg)
    z = grid.centres_np()[..., 2]
    expected_free = (z > 0.2) & (z < 0.5 - occ.default_free_margin_m(grid))
    np.testing.assert_array_equal(np.asarray(occluded), ~expected_free)
    np.testing.assert_array_equal(np.asarray(occluder), np.where((z > 0.2) & ~expected_free, 3, -1))
    # A larger margin frees fewer voxels; depth 0 (no return) frees none.
    occluded_m, _ = occ.occlusion_from_images(grid, Camera.from_info(info), depth, seg, free_margin_m=0.1)
    np.testing.assert_array_equal(np.asarray(occluded_m), ~((z > 0.2) & (z < 0.4)))
    occluded_0, occluder_0 = occ.occlusion_from_images(grid, Camera.from_info(info), np.zeros_like(depth), seg)
    assert np.asarray(occluded_0).all() and (np.asarray(occluder_0) == -1).all()


def test_default_margin_is_half_a_voxel_diagonal(grid):
    assert occ.default_free_margin_m(grid) == pytest.approx(math.sqrt(3) / 2 * 0.01)


def test_robot_pixels_never_free_anything(paper, grid):
    with World(paper.get("5-1-1"), paper.shelf, paper.camera) as world:
        camera_info = world.camera
    camera = Camera.from_info(camera_info)
    # Synthetic: robot everywhere with valid depth -> nothing free, no occluder.
    depth = np.full(camera.image_shape, 5.0, np.float32)
    occluded, occluder = occ.occlusion_from_images(grid, camera, depth, np.full(camera.image_shape, SEG_ROBOT))
    assert np.asarray(occluded).all() and (np.asarray(occluder) == -1).all()
    # Rendered, with the arm in front of the shelf: voxels projecting onto robot pixels stay occluded.
    _, row, col, in_view = project_np(grid, camera_info)
    with World(paper.get("5-1-1"), paper.shelf, paper.camera) as world:
        rng = np.random.default_rng(0)
        for _ in range(200):
            world.truth.set_configuration(world.q_low + rng.random(7) * (world.q_high - world.q_low))
            obs = world.observe()
            on_robot = (in_view & (obs.seg[row, col] == SEG_ROBOT)).reshape(grid.shape)
            if 2000 < on_robot.sum() < 0.5 * grid.n_voxels:
                break
        else:
            pytest.fail("no configuration with the arm in front of the shelf")
    check_both_modes(grid, obs.camera, obs.depth_m, obs.seg)
    occluded, occluder = occ.occlusion_from_images(grid, camera, obs.depth_m, obs.seg)
    assert np.asarray(occluded)[on_robot].all() and (np.asarray(occluder)[on_robot] == -1).all()
    # Even with a far return behind the robot pixels they free nothing; labelled shelf, they would.
    robot = obs.seg == SEG_ROBOT
    far = np.where(robot, 1.1, obs.depth_m).astype(np.float32)
    occluded_far, _ = occ.occlusion_from_images(grid, camera, far, obs.seg)
    assert np.asarray(occluded_far)[on_robot].all()
    occluded_shelf, _ = occ.occlusion_from_images(grid, camera, far, np.where(robot, SEG_SHELF, obs.seg))
    assert (~np.asarray(occluded_shelf)[on_robot]).sum() > 1000


def dilate(mask: np.ndarray) -> np.ndarray:
    """Binary dilation by one voxel (26-neighbourhood), no scipy."""
    padded = np.pad(mask, 1)
    out = np.zeros_like(mask)
    X, Y, Z = mask.shape
    for dx in range(3):
        for dy in range(3):
            for dz in range(3):
                out |= padded[dx : dx + X, dy : dy + Y, dz : dz + Z]
    return out


def box_shadow(grid: VoxelGrid, camera_centre: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Voxels whose centre lies in the box or behind it: the segment camera -> centre meets the box."""
    c = grid.centres_np()
    d = c - camera_centre
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - camera_centre) / d, (hi - camera_centre) / d
    t_near = np.nanmax(np.minimum(t1, t2), axis=-1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=-1)
    return (t_near <= t_far) & (t_near <= 1.0) & (t_far >= 0.0)


def one_box(position, size=(0.06, 0.08, 0.12)) -> Instance:
    return Instance(name="one-box", n_objects=1, level=1, objects=(ObjectSpec("box", position, 0.0, size=size),))


def box_case(paper, grid, position):
    obs, objects = render(one_box(position), paper)
    camera = Camera.from_info(obs.camera)
    occluded, occluder = occ.occlusion_from_images(grid, camera, obs.depth_m, obs.seg)
    half = np.array(objects[0].size) / 2
    lo, hi = np.array(objects[0].position) - half, np.array(objects[0].position) + half
    return np.asarray(occluded), np.asarray(occluder), box_shadow(grid, obs.camera.T_world_cam[:3, 3], lo, hi)


def test_single_box_shadow_matches_the_analytic_shadow_within_a_voxel(paper, grid):
    occluded, occluder, shadow = box_case(paper, grid, (0.12, 0.05, 0.06))
    ours = occluder == 0
    assert shadow.sum() > 1000 and ours.sum() > 1000
    assert not (ours & ~dilate(shadow)).any(), "occluder-0 voxels more than a voxel from the shadow"
    assert not (shadow & ~dilate(ours)).any(), "shadow voxels more than a voxel from occluder 0"
    assert (ours ^ shadow).sum() < 0.25 * shadow.sum()
    assert occluded[shadow & ours].all()


def test_net_occlusion_is_the_intersection_over_observations(paper, grid):
    occluded_a, _, shadow_a = box_case(paper, grid, (0.12, 0.05, 0.06))
    occluded_b, _, shadow_b = box_case(paper, grid, (0.18, 0.0, 0.06))  # moved back, shadows overlap
    net = occ.initial_net_occlusion(grid)
    assert net.shape == grid.shape and bool(net.all())
    for frame in (occluded_a, occluded_b):
        net = occ.update_net_occlusion(net, jnp.asarray(frame))
    net = np.asarray(net)
    np.testing.assert_array_equal(net, occluded_a & occluded_b)
    np.testing.assert_array_equal(np.asarray(occ.update_net_occlusion(net, net)), net)  # idempotent
    # Moving the box reveals its first shadow away from the second, but for voxels at the floor and
    # walls (within the margin); the core of the shadows' overlap stays occluded.
    away_from_b = shadow_a & ~dilate(shadow_b)
    assert away_from_b.sum() > 0.5 * shadow_a.sum() and net[away_from_b].mean() < 0.15
    both = shadow_a & shadow_b
    core = both & ~dilate(~both)
    assert core.sum() > 50 and net[core].all()
    volume = float(occ.occluded_volume_m3(net, grid))
    assert volume == pytest.approx(net.sum() * 1e-6, rel=1e-5)
    assert volume < min(float(occ.occluded_volume_m3(o, grid)) for o in (occluded_a, occluded_b))


def test_vmap_over_images_matches_one_call_per_image(paper, grid):
    obs_a, _ = render(one_box((0.12, 0.05, 0.06)), paper)
    obs_b, _ = render(one_box((0.20, -0.10, 0.06)), paper)
    camera = Camera.from_info(obs_a.camera)
    depth = jnp.stack([obs_a.depth_m, obs_b.depth_m])
    seg = jnp.stack([obs_a.seg, obs_b.seg])
    occluded, occluder = jax.vmap(lambda d, s: occ.occlusion_now(grid, camera, d, s))(depth, seg)
    for i, obs in enumerate((obs_a, obs_b)):
        one = occ.occlusion_now(grid, camera, obs.depth_m, obs.seg)
        np.testing.assert_array_equal(np.asarray(occluded[i]), np.asarray(one[0]))
        np.testing.assert_array_equal(np.asarray(occluder[i]), np.asarray(one[1]))


def small_camera() -> Camera:
    return Camera(
        K=jnp.asarray([[20.0, 0, 15.5], [0, 20.0, 11.5], [0, 0, 1]]), T_cam_world=jnp.eye(4), width=32, height=24
    )


def bad_inputs(h: int = 24, w: int = 32) -> dict:
    """Named bad inputs for a camera of h x w pixels: ((depth, seg), kwargs, the argument named)."""
    depth = np.ones((h, w), np.float32)
    seg = np.zeros((h, w), np.int32)
    nan, neg, inf = depth.copy(), depth.copy(), depth.copy()
    nan[3, 4], neg[5, 6], inf[7, 8] = np.nan, -0.1, np.inf
    return {
        "depth-wrong-shape": ((depth[:, :-1], seg), {}, "depth_m"),
        "seg-wrong-shape": ((depth, seg[None]), {}, "seg"),
        "images-not-camera-size": ((np.ones((h // 2, w), np.float32), np.zeros((h // 2, w), np.int32)), {}, "depth_m"),
        "depth-integer-dtype": ((depth.astype(np.int32), seg), {}, "depth_m"),
        "seg-float-dtype": ((depth, seg.astype(np.float32)), {}, "seg"),
        "depth-nan": ((nan, seg), {}, "depth_m"),
        "depth-negative": ((neg, seg), {}, "depth_m"),
        "depth-inf": ((inf, seg), {}, "depth_m"),
        "margin-negative": ((depth, seg), {"free_margin_m": -0.01}, "free_margin_m"),
        "margin-nan": ((depth, seg), {"free_margin_m": float("nan")}, "free_margin_m"),
    }


@pytest.mark.parametrize("case", list(bad_inputs()))
def test_bad_inputs_raise_shape_errors_naming_the_argument(grid, case):
    (depth, seg), kwargs, name = bad_inputs()[case]
    with pytest.raises(ShapeError, match=f"^{name}:"):
        occ.occlusion_from_images(grid, small_camera(), depth, seg, **kwargs)


def test_bad_grid_camera_and_mask_arguments_are_named(grid):
    camera = small_camera()
    depth, seg = np.ones((24, 32), np.float32), np.zeros((24, 32), np.int32)
    with pytest.raises(ShapeError, match="^grid:"):
        occ.occlusion_from_images("grid", camera, depth, seg)
    with pytest.raises(ShapeError, match="^camera:"):
        occ.occlusion_from_images(grid, np.eye(4), depth, seg)
    with pytest.raises(ShapeError, match="^depth_m:"):  # the jitted kernel checks shapes when tracing
        occ.occlusion_now(grid, camera, jnp.ones((24, 31)), jnp.zeros((24, 32), jnp.int32))
    with pytest.raises(ShapeError, match="^mask:"):
        occ.occluded_volume_m3(jnp.ones((2, 2, 2), bool), grid)
