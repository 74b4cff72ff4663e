"""Observations: shapes and labels, depth against analytic ray casts, camera conventions,
and which objects every paper instance starts with hidden."""

from __future__ import annotations

import numpy as np
import pytest

from jaxrecon.env import SEG_BACKGROUND, SEG_ROBOT, SEG_SHELF, Environment, Observation
from sims.world import World


@pytest.fixture(scope="module")
def world(paper):
    w = World(paper.get("5-1-1"), paper.shelf, paper.camera)
    yield w
    w.close()


def pixel_rays(obs: Observation) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre (3,) and (H, W, 3) world-frame ray directions scaled to unit camera z."""
    intr, T = obs.camera.intrinsics, obs.camera.T_world_cam
    v, u = np.mgrid[0 : intr.height, 0 : intr.width].astype(np.float64)
    d_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], axis=-1)
    return T[:3, 3], d_cam @ T[:3, :3].T


def ray_box_depth(origin, dirs, lo, hi) -> np.ndarray:
    """Camera z of the first hit of each ray (unit camera z) with an axis-aligned box; inf if none."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - origin) / dirs
        t2 = (hi - origin) / dirs
    t_near = np.nanmax(np.minimum(t1, t2), axis=-1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=-1)
    return np.where((t_near <= t_far) & (t_far > 0), t_near, np.inf)


def test_world_implements_the_protocol(world):
    assert isinstance(world, Environment)
    info = world.robot
    assert info.dof == 7 and info.q_low.shape == (7,) and np.all(info.q_low < info.q_high)
    assert np.all(info.q_home >= info.q_low) and np.all(info.q_home <= info.q_high)
    import mujoco

    robot_alone = mujoco.MjModel.from_xml_string(info.mjcf)
    assert robot_alone.njnt == 7 and mujoco.mj_name2id(robot_alone, mujoco.mjtObj.mjOBJ_SITE, "tcp") >= 0
    assert world.shelf.boxes.shape == (5, 2, 3)
    np.testing.assert_allclose(world.shelf.interior_high - world.shelf.interior_low, [0.30, 0.80, 0.30])


def test_observation_shapes_labels_and_rgb_on_request(world):
    obs = world.observe()
    assert obs.depth_m.shape == (320, 320) and obs.depth_m.dtype == np.float32
    assert obs.seg.shape == (320, 320) and obs.seg.dtype == np.int32
    assert obs.rgb is None
    np.testing.assert_allclose(obs.q, world.robot.q_home)
    labels = set(np.unique(obs.seg).tolist())
    assert labels <= {SEG_BACKGROUND, SEG_ROBOT, SEG_SHELF, 0, 1, 2, 3, 4}
    assert {SEG_SHELF, SEG_BACKGROUND} <= labels
    # No return exactly where nothing is hit; valid depth within the camera's range elsewhere.
    assert np.all((obs.depth_m == 0) == (obs.seg == SEG_BACKGROUND))
    valid = obs.depth_m[obs.depth_m > 0]
    assert valid.min() >= obs.camera.intrinsics.near_m and valid.max() <= obs.camera.intrinsics.far_m
    with_rgb = world.observe(rgb=True)
    assert with_rgb.rgb.shape == (320, 320, 3) and with_rgb.rgb.dtype == np.uint8
    np.testing.assert_array_equal(with_rgb.seg, obs.seg)


def test_camera_pose_matches_the_instance_file(world, paper):
    cam = world.camera
    T = cam.T_world_cam
    np.testing.assert_allclose(T[:3, 3], paper.camera.position, atol=1e-9)
    forward = np.array(paper.camera.look_at) - np.array(paper.camera.position)
    np.testing.assert_allclose(T[:3, 2], forward / np.linalg.norm(forward), atol=1e-6)
    assert T[2, 1] < 0  # image y (down) points downwards in the world
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(cam.intrinsics.fx, 160.0)  # 320 px, 90 degree fovy


def test_depth_matches_analytic_ray_casts_of_boxes_and_shelf(world):
    """Every pixel of an axis-aligned box (yaw 0) and of the shelf's floor sees the depth of the
    first ray-box hit, computed in numpy from the camera's intrinsics and extrinsics."""
    obs = world.observe()
    origin, dirs = pixel_rays(obs)
    objects = world.truth.objects()
    checked = 0
    for i, o in enumerate(objects):
        mask = obs.seg == i
        if o.shape != "box" or abs(o.yaw) > 1e-9 or mask.sum() < 20:
            continue
        half = np.array(o.size) / 2
        z = ray_box_depth(origin, dirs, np.array(o.position) - half, np.array(o.position) + half)
        err = np.abs(z[mask] - obs.depth_m[mask])
        # Silhouette pixels may graze an edge: all but a thin rim agree to 1 mm.
        assert np.quantile(err, 0.95) < 1e-3, (i, np.quantile(err, 0.95))
        checked += 1
    assert checked >= 2
    # Shelf pixels see the nearest of the shelf's five boxes.
    z = np.min([ray_box_depth(origin, dirs, lo, hi) for lo, hi in world.shelf.boxes], axis=0)
    shelf = obs.seg == SEG_SHELF
    assert shelf.sum() > 5000
    assert np.quantile(np.abs(z[shelf] - obs.depth_m[shelf]), 0.95) < 1e-3


def test_object_centres_project_into_their_masks(world):
    obs = world.observe()
    K, T = obs.camera.intrinsics.K, obs.camera.T_world_cam
    T_cam_world = np.linalg.inv(T)
    for i, pose in enumerate(world.truth.object_poses()):
        v, u = np.nonzero(obs.seg == i)
        if len(u) < 30:
            continue
        p = T_cam_world[:3, :3] @ pose[:3, 3] + T_cam_world[:3, 3]
        uv = (K @ p)[:2] / p[2]
        assert u.min() - 1 <= uv[0] <= u.max() + 1 and v.min() - 1 <= uv[1] <= v.max() + 1


def test_all_paper_instances_render_and_hidden_objects_are_computed(paper):
    """All 90 instances load and render; object 0 starts hidden in 66 of them (as the file notes)."""
    hidden_zero = 0
    for instance in paper:
        w = World(instance, paper.shelf, paper.camera)
        try:
            obs = w.observe()
            pixels = w.truth.visible_pixels()
        finally:
            w.close()
        assert obs.depth_m.shape == (320, 320)
        assert pixels.shape == (instance.n_objects,)
        assert (pixels > 0).sum() >= 1, instance.name
        hidden_zero += int(pixels[0] == 0)
    assert len(paper) == 90
    assert hidden_zero == 66


def test_an_unchanged_scene_reuses_its_frame_and_any_change_renders_anew(paper):
    """``observe`` renders a scene once while nothing changes (the second frame comes from the first, equal to a
    fresh render, as fresh writable copies), and renders anew after the robot or an object moves, a geom changes
    size, or RGB is first asked for: each frame equals the renderer's own output for the state."""
    with World(paper.get("5-1-2"), paper.shelf, paper.camera) as w:
        first = w.observe()
        calls = []
        render = w._renderer.render
        w._renderer.render = lambda data, rgb=False: calls.append(rgb) or render(data, rgb=rgb)

        def fresh():
            depth, seg, _ = render(w.data)
            return depth, seg

        again = w.observe()
        assert calls == []
        depth, seg = fresh()
        for obs in (first, again):
            np.testing.assert_array_equal(obs.depth_m, depth)
            np.testing.assert_array_equal(obs.seg, seg)
        assert again.depth_m is not first.depth_m and again.seg.flags.writeable
        again.depth_m[:] = -1.0
        again.seg[:] = -7
        np.testing.assert_array_equal(w.observe().depth_m, depth)  # the caller's copy, not the cached frame
        assert calls == []

        frames = [depth]
        q = w.robot.q_home.copy()
        q[0] += 0.3
        T = w.truth.object_poses()[0].copy()
        T[1, 3] += 0.02
        changes = [
            lambda: w.truth.set_configuration(q),
            lambda: w.truth.set_object_pose(0, T),
            lambda: w.model.geom_size.__setitem__((w._obj_geom[1], 0), w.model.geom_size[w._obj_geom[1], 0] * 0.8),
        ]
        for k, change in enumerate(changes):
            change()
            obs = w.observe()
            assert len(calls) == k + 1
            depth, seg = fresh()
            np.testing.assert_array_equal(obs.depth_m, depth)
            np.testing.assert_array_equal(obs.seg, seg)
            assert not np.array_equal(depth, frames[-1])
            frames.append(depth)
        with_rgb = w.observe(rgb=True)
        assert calls[-1] is True and with_rgb.rgb is not None
        assert w.observe(rgb=True).rgb is not None and len(calls) == len(changes) + 1
