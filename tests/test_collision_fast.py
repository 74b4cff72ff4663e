"""The single-configuration numpy path of the belief checker (``is_free_fast``) against the batched
``check``: it never calls free what ``check`` calls colliding, and agrees on nearly all configurations,
with and without a held object."""

from __future__ import annotations

import numpy as np

from jaxrecon.perception import volumes
from jaxrecon.perception.belief import PerceptionConfig, init_belief
from jaxrecon.perception.grid import VoxelGrid
from jaxrecon.perception.update import perceive
from jaxrecon.planning import collision_np, distance, sweep
from jaxrecon.planning.collision import BeliefCollisionChecker
from jaxrecon.planning.kinematics import RobotKinematics
from sims.world import World

R_INTO_SHELF = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


def _tool_configs(world, rng, n: int, low, high) -> np.ndarray:
    """IK solutions (M <= n, 7) with the tool pointing into the shelf at random tcp positions in [low, high]."""
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = R_INTO_SHELF
    T[:, :3, 3] = rng.uniform(low, high, (n, 3))
    ik = RobotKinematics(world.robot).ik(T, q_seed=world.robot.q_home, restarts=2)
    return ik.q[ik.ok]


def test_fast_path_agrees_with_check(paper):
    rng = np.random.default_rng(0)
    with World(paper.get("8-1-1"), paper.shelf, paper.camera) as world:
        belief = perceive(init_belief(PerceptionConfig.for_shelf(world.shelf)), world.observe())
        # Random configurations, plus configurations with the tool in and around the shelf (near obstacles).
        tool = _tool_configs(world, rng, 300, [-0.15, -0.38, 0.01], [0.28, 0.38, 0.28])
        qs = np.vstack([rng.uniform(world.q_low, world.q_high, (300, 7)), tool])
        assert len(qs) >= 500
        checker = BeliefCollisionChecker(world.robot, world.shelf)
        for slot in (None, int(np.flatnonzero(np.asarray(belief.status.revealed))[0])):
            checker.update(belief, ignore_slot=slot)
            ref = checker.check(qs).free
            fast = np.array([checker.is_free_fast(q) for q in qs])
            assert not np.any(fast & ~ref), np.flatnonzero(fast & ~ref)
            assert np.mean(fast == ref) > 0.99 and ref.sum() > 100 and (~ref).sum() > 100


def _held_pose(cons_local: np.ndarray, ahead_m: float) -> np.ndarray:
    """(4, 4) T_tcp_grid putting the conservative voxels (M, 3, grid frame) centred on the tool axis, their
    nearest face ``ahead_m`` in front of the tcp (negative: behind it, around the tool)."""
    T = np.eye(4)
    lo, hi = cons_local.min(0), cons_local.max(0)
    T[:3, 3] = -np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]]) + [0.0, 0.0, ahead_m]
    return T


def test_fast_path_with_a_held_object_agrees_with_check(paper):
    rng = np.random.default_rng(1)
    with World(paper.get("8-1-1"), paper.shelf, paper.camera) as world:
        belief = perceive(init_belief(PerceptionConfig.for_shelf(world.shelf)), world.observe())
        kin = RobotKinematics(world.robot)
        cons = np.asarray(volumes.conservative_in_shelf(belief))
        revealed = np.flatnonzero(np.asarray(belief.status.revealed))
        slot = int(revealed[np.argmin(cons[revealed].sum(axis=(1, 2, 3)))])  # the smallest held volume
        local = belief.models.grid.centres_np()[cons[slot]]
        T = np.tile(np.eye(4), (250, 1, 1))
        T[:, :3, :3] = R_INTO_SHELF
        T[:, :3, 3] = rng.uniform([-0.25, -0.38, 0.01], [0.2, 0.38, 0.28], (250, 3))
        ik = kin.ik(T, q_seed=world.robot.q_home, restarts=2)
        qs = np.vstack([rng.uniform(world.q_low, world.q_high, (250, 7)), ik.q[ik.ok]])
        checker = BeliefCollisionChecker(world.robot, world.shelf)
        checker.update(belief, held_slot=slot, T_tcp_grid=_held_pose(local, 0.005))
        ref = checker.check(qs)
        fast = np.array([checker.is_free_fast(q) for q in qs])
        assert not np.any(fast & ~ref.free), np.flatnonzero(fast & ~ref.free)
        assert np.mean(fast == ref.free) > 0.99
        held_only = ref.held & ~ref.belief & ~ref.shelf_or_self  # decided by the held part alone
        assert ref.free.sum() > 50 and held_only.sum() > 20, (ref.free.sum(), held_only.sum())
        assert not np.any(fast[held_only])
        # The held part is exact against the obstacle cubes: where check calls the held object free, every held
        # voxel keeps its clearance from every obstacle cube (brute force over the held obstacle voxels).
        ws = belief.config.workspace
        lo = np.asarray(ws.origin_m) + np.argwhere(checker._held_exact.mask) * ws.voxel_m
        pts_tcp, _, clear, _ = checker._held
        T_tcp = kin.fk(qs)
        for k in np.flatnonzero(~ref.held & ~ref.shelf_or_self)[:60]:
            p = pts_tcp @ T_tcp[k, :3, :3].T + T_tcp[k, :3, 3]
            near = lo[np.all(np.abs(lo + ws.voxel_m / 2 - p.mean(0)) < np.ptp(p, 0) / 2 + 0.05, axis=1)]
            gap = np.maximum(np.maximum(near[None] - p[:, None], p[:, None] - (near[None] + ws.voxel_m)), 0.0)
            assert len(near) == 0 or np.sqrt((gap**2).sum(-1)).min() >= clear - 1e-6, k
        # Voxels around the tool behind the tcp (outside the cup zone): every configuration collides.
        checker.update(belief, held_slot=slot, T_tcp_grid=_held_pose(local, -0.09))
        few = qs[:20]
        assert checker.check(few).held.all()
        assert not any(checker.is_free_fast(q) for q in few)


def test_numpy_lower_bound_matches_jax():
    rng = np.random.default_rng(2)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.01, (9, 11, 7))
    field = distance.build(rng.random(grid.shape) < 0.03, grid, pad=3, cap_m=0.2)
    pts = rng.uniform(-0.05, 0.15, (2000, 3)).astype(np.float32)
    ref = np.asarray(distance.lower_bound(field, pts))
    got = collision_np.NpField.of(field).lower_bound(pts.astype(np.float64))
    near = collision_np.NpField.of(field).lower_bound(pts.astype(np.float64), nearest=True)
    finite = np.isfinite(ref)
    assert finite.sum() > 500 and (~finite).sum() > 100
    assert np.all(np.isfinite(got[finite]))  # never +inf where check is finite
    np.testing.assert_allclose(got[finite], ref[finite], atol=1e-6)
    assert np.all(near[finite] <= got[finite] + 1e-12)


def test_held_blocks_never_skip_a_voxel_near_the_field():
    # The held part's block shortcut against the exact per-voxel bound, on a synthetic field and random poses.
    rng = np.random.default_rng(3)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.01, (24, 24, 24))
    field = collision_np.NpField.of(distance.build(rng.random(grid.shape) < 0.004, grid, pad=4, cap_m=0.12))
    cube = np.stack(np.meshgrid(*[np.arange(7) * 0.01] * 3, indexing="ij"), -1).reshape(-1, 3)
    clear = 0.5 * np.sqrt(3) * 0.01 + 0.005
    none = np.zeros((0,))
    held = collision_np.HeldObject(
        cube, clear, field, np.zeros((0, 2, 3)), none, none.astype(bool), np.zeros((2, 0, 3)), 0.12
    )
    assert len(held.centres) > 1
    got, want = [], []
    for _ in range(400):
        T = np.eye(4)
        T[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        T[:3, 3] = rng.uniform(-0.1, 0.3, 3)
        p = cube @ T[:3, :3].T + T[:3, 3]
        want.append(bool(np.any(field.lower_bound(p) - collision_np.FAST_SLACK_M < clear)))
        got.append(held.hits(T, np.zeros((0, 3)), np.zeros((0, 3))))
    got, want = np.array(got), np.array(want)
    assert want.sum() > 50 and (~want).sum() > 50
    np.testing.assert_array_equal(got, want)  # the stages are exact: the shortcut only skips far blocks


def test_the_held_fields_cap_loses_no_test():
    # A held field capped at held_field_cap_m (and padded to it) decides the held voxels' clearance as the same
    # field with a large cap does: the 8-centre bound of check and the numpy blocks alike, on a 5 mm field.
    rng = np.random.default_rng(4)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.005, (40, 40, 40))
    mask = rng.random(grid.shape) < 0.002
    clear = 0.5 * np.sqrt(3) * 0.01 + 0.005
    cap = collision_np.held_field_cap_m(clear, grid.voxel_m)
    assert cap < 0.08
    tight = distance.build(mask, grid, pad=int(np.ceil(cap / grid.voxel_m)) + 1, cap_m=cap)
    loose = distance.build(mask, grid, pad=30, cap_m=0.15)
    pts = rng.uniform(-0.1, 0.3, (20000, 3)).astype(np.float32)
    got, want = (np.asarray(distance.lower_bound(f, pts)) < clear for f in (tight, loose))
    assert want.sum() > 500 and (~want).sum() > 500
    np.testing.assert_array_equal(got, want)
    cube = np.stack(np.meshgrid(*[np.arange(5) * 0.01] * 3, indexing="ij"), -1).reshape(-1, 3)
    none = np.zeros((0,))
    args = (np.zeros((0, 2, 3)), none, none.astype(bool), np.zeros((2, 0, 3)))
    held_tight = collision_np.HeldObject(cube, clear, collision_np.NpField.of(tight), *args, cap)
    held_loose = collision_np.HeldObject(cube, clear, collision_np.NpField.of(loose), *args, 0.15)
    assert held_tight._blocks_vs_field
    hits = []
    for _ in range(300):
        T = np.eye(4)
        T[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        T[:3, 3] = rng.uniform(-0.05, 0.25, 3)
        seg = np.zeros((0, 3))
        hits.append((held_tight.hits(T, seg, seg), held_loose.hits(T, seg, seg)))
    hits = np.array(hits)
    assert hits[:, 1].sum() > 30 and (~hits[:, 1]).sum() > 30
    np.testing.assert_array_equal(hits[:, 0], hits[:, 1])


def test_robot_samples_match_the_exact_bound_per_field():
    # Two capsule axes sampled every 5 mm, one set against each of two fields: the staged test against the
    # exact 8-centre bound of every sample.
    rng = np.random.default_rng(5)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.01, (24, 24, 24))
    fields = [
        collision_np.NpField.of(distance.build(rng.random(grid.shape) < 0.004, grid, pad=4, cap_m=0.12))
        for _ in range(2)
    ]
    z = np.linspace(-0.06, 0.06, 25)
    samples = [(z, np.zeros(25, int), np.full(25, 0.02)), (z[:9], np.ones(9, int), np.full(9, 0.015))]
    robot = collision_np.RobotSamples(tuple(fields), np.array([1, 2]), 3, samples)
    got, want = [], []
    for _ in range(500):
        xpos = rng.uniform(-0.08, 0.32, (3, 3))
        xmat = np.stack([np.linalg.qr(rng.normal(size=(3, 3)))[0].reshape(-1) for _ in range(3)])
        hit = False
        for field, (zs, geom, clear) in zip(fields, samples):
            g = np.array([1, 2])[geom]
            p = xpos[g] + xmat[g][:, 2::3] * zs[:, None]
            hit |= bool(np.any(field.lower_bound(p) - collision_np.FAST_SLACK_M < clear))
        want.append(hit)
        got.append(robot.hits(xpos, xmat))
    got, want = np.array(got), np.array(want)
    assert want.sum() > 50 and (~want).sum() > 50
    np.testing.assert_array_equal(got, want)


def test_exact_cubes_match_a_brute_force_distance():
    rng = np.random.default_rng(5)
    origin, v = np.array([0.0, -0.1, 0.0]), 0.01
    mask = rng.random((20, 20, 12)) < 0.01
    exact = collision_np.ExactCubes(mask, origin, v)
    lo = origin + np.argwhere(mask) * v
    pts = rng.uniform(origin - 0.05, origin + np.array(mask.shape) * v + 0.05, (3000, 3))
    clear = rng.uniform(0.002, 0.06, 3000)
    gap = np.maximum(np.maximum(lo[None] - pts[:, None], pts[:, None] - (lo[None] + v)), 0.0)
    want = np.sqrt((gap**2).sum(-1)).min(1) < clear
    got = exact.hits(pts, clear)
    assert want.sum() > 300 and (~want).sum() > 300
    np.testing.assert_array_equal(got, want)
    assert exact.any_closer(pts[want][:3], clear[want][:3]) and not exact.any_closer(pts[~want], clear[~want])


class _Boxes:
    """Brute-force closeness of points to a union of boxes (M, 3) lo-hi (empty boxes, lo above hi, dropped)."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray):
        from scipy.spatial import cKDTree

        keep = np.all(lo <= hi, axis=1)
        self.lo, self.hi = lo[keep], hi[keep]
        self.reach = float(np.linalg.norm(self.hi - self.lo, axis=1).max() / 2) if keep.any() else 0.0
        self.tree = cKDTree((self.lo + self.hi) / 2) if keep.any() else None

    def hit(self, pts: np.ndarray, clear: np.ndarray) -> bool:
        """Whether a point (N, 3) lies closer than its ``clear`` (N,) to a box."""
        if self.tree is None:
            return False
        for p, c, near in zip(pts, clear, self.tree.query_ball_point(pts, clear + self.reach)):
            if near:
                gap = np.maximum(np.maximum(self.lo[near] - p, p - self.hi[near]), 0.0)
                if np.any((gap**2).sum(-1) < c * c):
                    return True
        return False


def test_check_decides_the_belief_part_by_exact_sample_distances(paper):
    """``check``'s belief part is exact for its obstacles: a configuration collides iff one of its capsule samples
    lies closer than its clearance to the box of a never-observed-free or an object cube (brute force). That is
    never more than the whole cubes would refuse, and never less than the objects' own voxels (their bounding
    boxes) and the unseen fine voxels (``Belief.net_occluded_fine``) ask. The field bound alone would refuse more;
    the fast path never calls free what check refuses."""
    import mujoco

    rng = np.random.default_rng(6)
    with World(paper.get("5-1-1"), paper.shelf, paper.camera) as world:
        belief = perceive(init_belief(PerceptionConfig.for_shelf(world.shelf)), world.observe())
        qs = _tool_configs(world, rng, 400, [-0.05, -0.3, 0.02], [0.25, 0.3, 0.25])
        checker = BeliefCollisionChecker(world.robot, world.shelf)
        checker.update(belief)
        rep = checker.check(qs)
        ws = belief.config.workspace
        v = ws.voxel_m
        lo = np.asarray(ws.origin_m) + np.argwhere(checker._full_mask) * v
        cubes = _Boxes(lo, lo + v)
        net = np.asarray(volumes.floor_cleared(belief.net_occluded, checker.floor_band_m, v))
        fg = belief.config.fine_workspace  # unseen: the fine voxels never observed free in unseen cubes
        fine = sweep.fine_hidden(belief, net & checker._full_mask, checker.floor_band_m)
        unseen = np.asarray(fg.origin_m) + np.argwhere(fine) * fg.voxel_m
        boxes = _Boxes(*(a[checker._full_mask] for a in (checker._exact[0]._box_lo, checker._exact[0]._box_hi)))
        vols, T = volumes.plausible_volumes(belief), np.asarray(belief.models.T_world_grid, np.float64)
        g = belief.models.grid
        hv = g.voxel_m / 2
        vox = np.concatenate(
            [(np.asarray(g.origin_m) + (np.argwhere(vols[s]) + 0.5) * g.voxel_m) @ T[s, :3, :3].T + T[s, :3, 3]
             for s in np.flatnonzero(np.asarray(belief.models.label) >= 0)]
        )  # fmt: skip
        assert np.allclose(T[:, :3, :3], np.eye(3))  # first view: every grid is aligned, its voxels their own boxes
        own = _Boxes(np.vstack([unseen, vox - hv]), np.vstack([unseen + fg.voxel_m, vox + hv]))
        m, d = checker.model, checker.data
        by = {name: [] for name in ("cubes", "boxes", "voxels", "bound")}
        for q in qs:
            checker._pose(q)
            mujoco.mj_kinematics(m, d)
            T_tcp = np.eye(4)
            T_tcp[:3, :3], T_tcp[:3, 3] = d.site_xmat[checker._tcp].reshape(3, 3), d.site_xpos[checker._tcp]
            gpos, gaxis = d.geom_xpos[checker._geoms], d.geom_xmat[checker._geoms][:, 2::3]
            samples = checker.sample_points(gpos, gaxis, T_tcp)
            hit = {
                "cubes": any(cubes.hit(p, c) for p, c in samples),
                "boxes": any(boxes.hit(p, c) for p, c in samples),
                "bound": any(
                    np.any(np.asarray(distance.lower_bound(f, p.astype(np.float32))) < c)
                    for f, (p, c) in zip((checker._full, checker._zone_field), samples)
                ),
            }
            hit["voxels"] = any(own.hit(p, c) for p, c in samples)
            for name in by:
                by[name].append(hit[name])
        want = {name: np.array(x) & ~rep.shelf_or_self for name, x in by.items()}
        part = rep.belief & ~rep.shelf_or_self
        np.testing.assert_array_equal(part, want["boxes"])
        assert not np.any(want["voxels"] & ~part) and not np.any(part & ~want["cubes"])
        assert want["boxes"].sum() > 10  # (that the boxes free samples near objects: test_obstacle_boxes)
        assert (np.array(by["bound"]) & ~want["cubes"]).sum() >= 3  # exactness frees configurations near obstacles
        fast = np.array([checker.is_free_fast(q) for q in qs])
        assert not np.any(fast & ~rep.free)


def test_the_cups_balls_cover_its_cylinder_and_barely_pass_its_face():
    """The cup is checked as balls covering its cylinder: every point of the cylinder lies in a ball, and the balls
    reach less than a third of the cup's radius beyond its faces and a sixth beyond its side (a capsule reached a
    whole radius beyond the face)."""
    from jaxrecon.planning.cover import cylinder_cover

    R, h = 0.0125, 0.007
    pts, r = cylinder_cover(R, h)
    rng = np.random.default_rng(7)
    n = 100_000
    rad, th = R * np.sqrt(rng.random(n)), rng.random(n) * 2 * np.pi
    q = np.stack([rad * np.cos(th), rad * np.sin(th), rng.uniform(-h, h, n)], 1)
    rim = np.stack([R * np.cos(th[:5000]), R * np.sin(th[:5000]), np.full(5000, h)], 1)  # the face's edge
    for chunk in np.array_split(np.vstack([q, rim]), 20):
        assert np.sqrt(((chunk[:, None] - pts[None]) ** 2).sum(-1)).min(1).max() <= r
    assert pts[:, 2].max() + r - h < R / 3 and np.hypot(pts[:, 0], pts[:, 1]).max() + r - R < R / 6


def test_held_voxels_with_the_exact_stage_match_a_brute_force_distance():
    # HeldObject with ExactCubes decides a held voxel's clearance from the obstacle cubes exactly (its 10 um slack
    # aside): against a brute-force cube distance on random poses, where the field bound alone refuses more.
    rng = np.random.default_rng(8)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.01, (24, 24, 24))
    mask = rng.random(grid.shape) < 0.004
    fine = VoxelGrid((0.0, 0.0, 0.0), 0.005, (48, 48, 48))
    up = mask.repeat(2, 0).repeat(2, 1).repeat(2, 2)
    clear = 0.5 * np.sqrt(3) * 0.01 + 0.005
    cap = collision_np.held_field_cap_m(clear, fine.voxel_m)
    field = collision_np.NpField.of(distance.build(up, fine, pad=int(np.ceil(cap / 0.005)) + 1, cap_m=cap))
    cube = np.stack(np.meshgrid(*[np.arange(4) * 0.01] * 3, indexing="ij"), -1).reshape(-1, 3)
    none = np.zeros((0,))
    args = (cube, clear, field, np.zeros((0, 2, 3)), none, none.astype(bool), np.zeros((2, 0, 3)), cap)
    exact = collision_np.HeldObject(*args, exact=collision_np.ExactCubes(mask, grid.origin_m, grid.voxel_m))
    bound = collision_np.HeldObject(*args)
    lo = np.argwhere(mask) * 0.01
    got, want, by_bound = [], [], []
    for _ in range(300):
        T = np.eye(4)
        T[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        T[:3, 3] = rng.uniform(0.0, 0.2, 3)
        p = cube @ T[:3, :3].T + T[:3, 3]
        gap = np.maximum(np.maximum(lo[None] - p[:, None], p[:, None] - (lo[None] + 0.01)), 0.0)
        d = np.sqrt((gap**2).sum(-1)).min()
        seg = np.zeros((0, 3))
        got.append(exact.hits(T, seg, seg))
        by_bound.append(bound.hits(T, seg, seg))
        want.append(d - collision_np.FAST_SLACK_M < clear)
    got, want, by_bound = np.array(got), np.array(want), np.array(by_bound)
    assert want.sum() > 30 and (~want).sum() > 30
    np.testing.assert_array_equal(got, want)
    assert np.all(by_bound >= got) and (by_bound & ~got).sum() > 3
