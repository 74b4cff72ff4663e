"""Info gain of sensing poses: the kernel against a numpy z-buffer, and against real sensing."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrecon.camera import Camera
from jaxrecon.perception.belief import PerceptionConfig, init_belief
from jaxrecon.perception.tsdf import object_grid
from jaxrecon.perception.update import perceive
from jaxrecon.planning.infogain import info_gain, info_gain_batch, sample_sensing_poses
from jaxrecon.planning.kinematics import IKResult
from sims.world import World

SENSING_CENTRE = np.array([-0.25, 0.0, 0.16])  # in front of the opening, in the camera's view
F32 = np.float32


def reference(tsdf, weight, grid, camera: Camera, poses, downsample=2, tol_voxels=1.0) -> np.ndarray:
    """(M,) info gains by a numpy loop over poses, the kernel's float32 arithmetic step by step."""
    tsdf, weight = np.asarray(tsdf), np.asarray(weight)
    cons, unseen = ((weight == 0) | (tsdf <= 0)).ravel(), (weight == 0).ravel()
    axes = [
        F32(o) + (np.arange(n, dtype=F32) + F32(0.5)) * F32(grid.voxel_m) for o, n in zip(grid.origin_m, grid.shape)
    ]
    c = np.stack(np.meshgrid(*axes, indexing="ij")).reshape(3, -1)
    K, T_cw = np.asarray(camera.K), np.asarray(camera.T_cam_world)
    H, W, f = camera.height, camera.width, downsample
    hd, wd = -(-H // f), -(-W // f)
    tol = F32(tol_voxels * grid.voxel_m)

    def mul3(A, B):
        return (A[:, 0:1] * B[0:1, :] + A[:, 1:2] * B[1:2, :]) + A[:, 2:3] * B[2:3, :]

    out = []
    for T in np.asarray(poses, F32):
        R = mul3(T_cw[:3, :3], T[:3, :3])
        t = mul3(T_cw[:3, :3], T[:3, 3:4])[:, 0] + T_cw[:3, 3]
        x, y, z = (((c[0] * R[i, 0] + c[1] * R[i, 1]) + c[2] * R[i, 2]) + t[i] for i in range(3))
        safe_z = np.where(np.abs(z) > 1e-9, z, F32(1e-9))
        col = np.floor(K[0, 0] * x / safe_z + K[0, 2] + F32(0.5)).astype(int)
        row = np.floor(K[1, 1] * y / safe_z + K[1, 2] + F32(0.5)).astype(int)
        ok = cons & (col >= 0) & (col < W) & (row >= 0) & (row < H) & (z >= F32(camera.near_m))
        pix = (row[ok] // f) * wd + col[ok] // f
        zbuf = np.full(hd * wd, np.inf, F32)
        np.minimum.at(zbuf, pix, z[ok])
        out.append(int(np.count_nonzero(unseen[ok] & (z[ok] <= zbuf[pix] + tol))))
    return np.array(out)


def look_at_camera(camera: Camera, centre: np.ndarray, toward: np.ndarray) -> np.ndarray:
    """A (4, 4) grid pose at ``centre`` whose grid axis ``toward`` (3,) points at the camera."""
    cam_pos = np.linalg.inv(np.asarray(camera.T_cam_world, np.float64))[:3, 3]
    a = cam_pos - centre
    a /= np.linalg.norm(a)
    # Rotation taking ``toward`` onto ``a`` (Rodrigues; the two are never opposite here).
    v, cth = np.cross(toward, a), float(np.dot(toward, a))
    Kx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + Kx + Kx @ Kx / (1 + cth)
    T[:3, 3] = centre
    return T


@pytest.fixture(scope="module")
def world(paper):
    with World(paper.get("5-1-1"), paper.shelf, paper.camera) as w:
        yield w


@pytest.fixture(scope="module")
def paper_camera(world):
    return Camera.from_info(world.camera)


def half_seen_box():
    """A 24 x 16 x 20 voxel box on the 40^3 grid: its x < 20 half observed occupied, the rest of it
    unseen; everything outside observed empty."""
    grid = object_grid()
    tsdf, weight = np.ones(grid.shape, F32), np.ones(grid.shape, F32)
    weight[20:32, 12:28, 10:30] = 0.0
    tsdf[8:20, 12:28, 10:30] = -0.5
    return grid, jnp.asarray(tsdf), jnp.asarray(weight)


def test_synthetic_box_matches_numpy_and_prefers_the_unseen_side(paper_camera):
    grid, tsdf, weight = half_seen_box()
    key = jax.random.key(3)
    poses = sample_sensing_poses(key, 8, jnp.eye(4), SENSING_CENTRE)
    unseen_first = look_at_camera(paper_camera, SENSING_CENTRE, np.array([1.0, 0, 0]))
    seen_first = look_at_camera(paper_camera, SENSING_CENTRE, np.array([-1.0, 0, 0]))
    poses = jnp.concatenate([poses, jnp.asarray(np.stack([unseen_first, seen_first]), jnp.float32)])
    want = reference(tsdf, weight, grid, paper_camera, poses)
    got = np.asarray(info_gain_batch(tsdf, weight, grid, paper_camera, poses))
    np.testing.assert_array_equal(got, want)
    singles = [int(info_gain(tsdf, weight, grid, paper_camera, T)) for T in poses[-4:]]
    np.testing.assert_array_equal(singles, want[-4:])
    with jax.disable_jit():
        eager = np.asarray(info_gain_batch(tsdf, weight, grid, paper_camera, poses[-1:]))
        np.testing.assert_array_equal(eager, want[-1:])
        assert int(info_gain(tsdf, weight, grid, paper_camera, poses[-1])) == want[-1]
    np.testing.assert_array_equal(  # another z-buffer resolution agrees too
        info_gain_batch(tsdf, weight, grid, paper_camera, poses[:3], downsample=3),
        reference(tsdf, weight, grid, paper_camera, poses[:3], downsample=3),
    )
    # The unseen x > 0 face toward the camera shows its 16 x 20 face; the seen half hides it otherwise.
    assert want[-2] >= 16 * 20 * 0.9 and want[-1] <= 0.1 * want[-2]
    # A pixel mask over the whole image leaves nothing to count.
    everything = jnp.ones(paper_camera.image_shape, bool)
    assert int(info_gain(tsdf, weight, grid, paper_camera, poses[-2], blocked=everything)) == 0


def test_sampled_poses_are_bounded_rotations():
    T0 = np.eye(4)
    T0[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    T = np.asarray(sample_sensing_poses(jax.random.key(0), 256, T0, SENSING_CENTRE, jitter_m=0.02), np.float64)
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
    assert np.all(np.abs(T[:, :3, 3] - SENSING_CENTRE) <= 0.02 + 1e-6)
    tilt = np.degrees(np.arccos(np.clip(R[:, 2, 2], -1, 1)))  # the grid's z axis stays within 45 deg of up
    assert tilt.max() <= 45.0 + 1e-3 and tilt.max() > 35.0
    yaw_x = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    assert np.ptp(yaw_x) > 1.5 * math.pi  # yaw covers the circle
    np.testing.assert_array_equal(T[:, 3], np.broadcast_to([0, 0, 0, 1], (256, 4)))


def test_sampled_poses_jitted_match_eager():
    """The jitted sampler gives the poses of its eager evaluation (same key, float rounding apart), for typed and
    raw keys, any ``n`` and the optional bounds."""
    T0 = np.eye(4)
    T0[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]
    for key, n, kw in [
        (jax.random.key(1), 256, {}),
        (jax.random.PRNGKey(2), 5, {}),
        (jax.random.key(3), 16, dict(max_tilt_rad=0.3, jitter_m=0.05)),
    ]:
        got = sample_sensing_poses(key, n, T0, SENSING_CENTRE, **kw)
        with jax.disable_jit():
            want = sample_sensing_poses(key, n, T0, SENSING_CENTRE, **kw)
        assert got.shape == (n, 4, 4) and got.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-6)


class _FakeKin:
    """IK stand-in: candidate k (its pose's x translation) is reachable iff k in ``reachable``; counts calls."""

    def __init__(self, reachable):
        self.reachable, self.batches = set(reachable), []

    def fk(self, q):
        return np.tile(np.eye(4), (len(q), 1, 1))

    def random_starts(self, n, restarts, rng_seed):
        return np.zeros((n, restarts, 7))

    def ik(self, T, q_seed, restarts, starts):
        assert starts.shape == (len(T), restarts, 7)
        ids = np.rint(np.asarray(T)[:, 0, 3]).astype(int)
        self.batches.append(ids.tolist())
        ok = np.isin(ids, list(self.reachable))
        q = np.where(ok[:, None], np.repeat(ids[:, None], 7, 1).astype(float), np.nan)
        return IKResult(q, ok, np.zeros(len(ids)), np.zeros(len(ids)))


class _FakeCtx:
    """Just what ``sensing._sensing_pose`` uses of a Planner; q[0] of a solution is its candidate's index."""

    def __init__(self, reachable, free, plannable):
        self.kin, self.free, self.plannable = _FakeKin(reachable), set(free), set(plannable)
        self.T_tcp_grid = np.eye(4)
        self.rng = np.random.default_rng(0)
        self.belief = type("B", (), {"models": type("M", (), {"tsdf": [0], "weight": [0], "grid": None})()})()
        self.env = type("E", (), {"camera": None})()
        self.checker = self
        self.planned = []

    def q(self):
        return np.zeros(7)

    def split_key(self):
        return jax.random.key(0)

    def timed(self, name):
        import contextlib

        return contextlib.nullcontext()

    def check(self, qs):
        return type("R", (), {"free": np.isin(qs[:, 0].astype(int), list(self.free))})()

    def plan(self, q, label):
        k = int(q[0])
        self.planned.append(k)
        return (np.array([q]), "") if k in self.plannable else (None, f"{label}: no plan to {k}")


def _old_rule(gains, free, plannable, tries):
    """The choice of the former ``_sensing_pose`` (IK on every candidate): the first plannable of the
    ``tries`` best free candidates by gain (stable), or None."""
    order = [int(k) for k in np.argsort(-np.asarray(gains), kind="stable") if k in free][:tries]
    return next((k for k in order if k in plannable), None)


def test_sensing_pose_solves_ik_only_for_the_best_candidates_by_gain(monkeypatch):
    from jaxrecon.planning import sensing

    n = 64
    cands = np.tile(np.eye(4), (n, 1, 1))
    cands[:, 0, 3] = np.arange(n)
    monkeypatch.setattr(sensing, "sample_sensing_poses", lambda key, m, T, c: jnp.asarray(cands[:m], jnp.float32))
    monkeypatch.setattr(sensing, "capacity_for", lambda t, w: 1)
    monkeypatch.setattr(sensing.Camera, "from_info", staticmethod(lambda info: None))
    rng = np.random.default_rng(5)
    for trial in range(40):
        gains = rng.integers(0, 12, n)  # many ties: the order among equal gains is the sampling order
        monkeypatch.setattr(sensing, "info_gain_batch", lambda *a, g=gains, **k: jnp.asarray(g, jnp.int32))
        reachable = set(rng.choice(n, int(rng.integers(0, n)), replace=False).tolist())
        free = {k for k in reachable if rng.random() < 0.6}
        plannable = {k for k in free if rng.random() < 0.7}
        K = int(rng.choice([1, 3, 8, 32, 64, 100]))
        tries = int(rng.choice([0, 1, 3]))
        cfg = sensing.ReconstructConfig(candidates=n, ik_candidates=K, tries_per_waypoint=tries)
        ctx = _FakeCtx(reachable, free, plannable)
        path, why, gain = sensing._sensing_pose(ctx, 0, cfg, np.asarray(cfg.sensing_centre))
        want = _old_rule(gains, free, plannable, tries)
        got = None if path is None else int(path[0, 0])
        assert got == want, (trial, K, tries)
        assert (path is None) == bool(why) or (tries == 0 and not why)
        if got is not None:
            assert gain == gains[got]
        # IK ran on batches of K in order of gain, none after the chosen candidate's batch.
        by_gain = np.argsort(-gains, kind="stable")
        seen = [k for b in ctx.kin.batches for k in b]
        assert seen == by_gain[: len(seen)].tolist() and all(len(b) <= K for b in ctx.kin.batches)
        if got is not None:
            assert got in ctx.kin.batches[-1]
        if not free:
            assert len(seen) == n
            assert why == f"none of {n} sensing candidates has a free IK solution ({len(reachable)} IK)"
        assert len(ctx.planned) <= tries


def test_sensing_config_refuses_an_empty_ik_batch():
    from jaxrecon.planning.sensing import ReconstructConfig

    with pytest.raises(ValueError, match="ik_candidates"):
        ReconstructConfig(ik_candidates=0)


def unseen_count(models, slot: int) -> int:
    """Never-observed voxels of a slot (all conservative: their tsdf stays 1)."""
    return int(np.count_nonzero(np.asarray(models.weight[slot]) == 0))


def test_real_model_matches_numpy_and_sensing_reveals_the_predicted_voxels(world):
    # The module's world (this test runs last: it moves an object).
    belief = perceive(init_belief(PerceptionConfig.for_shelf(world.shelf)), world.observe())
    models = belief.models
    camera = Camera.from_info(world.camera)
    slot = int(np.flatnonzero(np.asarray(models.label) >= 0)[0])
    tsdf, weight, grid = models.tsdf[slot], models.weight[slot], models.grid
    T_grid = np.asarray(models.T_world_grid[slot], np.float64)
    offset = np.linalg.inv(world.truth.object_poses()[slot]) @ T_grid  # grid in the object's frame

    # Grasped where it stands and perceived once while held (the slot is now moved: its grid rides with it).
    held = dataclasses.replace(world.observe(), held_object=slot)
    belief = perceive(belief, held, T_world_grid_held=T_grid)
    models = belief.models
    tsdf, weight = models.tsdf[slot], models.weight[slot]

    poses = sample_sensing_poses(jax.random.key(7), 64, T_grid, SENSING_CENTRE)
    gains = np.asarray(info_gain_batch(tsdf, weight, grid, camera, poses))
    np.testing.assert_array_equal(gains[:16], reference(tsdf, weight, grid, camera, poses[:16]))
    with jax.disable_jit():
        assert int(info_gain(tsdf, weight, grid, camera, poses[0])) == gains[0]
    assert gains.max() > 200 and gains.max() > 1.2 * np.median(gains)

    best = int(np.argmax(gains))
    T_best = np.asarray(poses[best], np.float64)
    world.truth.set_object_pose(slot, T_best @ np.linalg.inv(offset))
    obs = dataclasses.replace(world.observe(), held_object=slot)
    after = perceive(belief, obs, T_world_grid_held=T_best)
    revealed = unseen_count(models, slot) - unseen_count(after.models, slot)
    assert revealed >= 0.6 * gains[best], (revealed, gains[best])
    # Looking again from the same pose has less to show. Not nothing: unseen voxels outside the
    # silhouette whose pixels get no depth return (nothing within far_m behind them) stay unseen.
    again = int(info_gain(after.models.tsdf[slot], after.models.weight[slot], grid, camera, T_best))
    assert again <= 0.5 * gains[best], (again, gains[best])
