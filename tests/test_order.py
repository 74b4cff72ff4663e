"""Image-cue occlusion relations, statuses and the ODG (jaxrecon.perception.order) against numpy
references, rendered paper and generated instances, and ground truth."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrecon.camera import Camera
from jaxrecon.env import SEG_BACKGROUND, SEG_ROBOT, SEG_SHELF, ShapeError
from jaxrecon.perception import order as O
from sims.generate import SCENARIOS, generate_instance
from sims.kinematics import solve_tool_ik
from sims.world import World

N_MAX = 16
FLAG_NAMES = ("robot", "no_return", "border", "shelf", "tie")
#: Pixels an object may gain when rendered alone without having been occluded (rasterisation at its rim).
RIM_TOL_PX = 2


# ----------------------------------------------------------------------------- numpy reference


def reference_cues(depth, seg, n_max, eps=O.DEPTH_EPS_M, support=None):
    """Loops over unordered adjacent pixel pairs: (in_front (n, n), flags (n, 5) bool, counts (n,))."""
    depth, seg = np.asarray(depth, np.float32), np.asarray(seg)
    support = np.zeros(seg.shape, bool) if support is None else np.asarray(support)
    eps, (H, W) = np.float32(eps), seg.shape
    in_front = np.zeros((n_max, n_max), np.int64)
    flags = np.zeros((n_max, 5), bool)
    counts = np.bincount(seg[seg >= 0], minlength=n_max)

    def look(p, q):  # what object pixel p learns from its neighbour q
        i, j, d, e = seg[p], seg[q], depth[p], depth[q]
        flags[i, 0] |= j == SEG_ROBOT
        flags[i, 1] |= e <= 0 or j == SEG_BACKGROUND
        flags[i, 3] |= j == SEG_SHELF and e > 0 and not support[q] and not d < e - eps
        if j >= 0 and j != i and d > 0 and e > 0:
            if d < e - eps:
                in_front[i, j] += 1
            elif not e < d - eps:
                flags[i, 4] = True

    for r, c in np.argwhere(seg >= 0):
        flags[seg[r, c], 1] |= depth[r, c] <= 0
        flags[seg[r, c], 2] |= r in (0, H - 1) or c in (0, W - 1)
    for r, c in np.argwhere(seg >= 0):
        for q in ((r + 1, c), (r, c + 1), (r - 1, c), (r, c - 1)):
            if 0 <= q[0] < H and 0 <= q[1] < W:
                look((r, c), q)
    return in_front, flags, counts


def assert_matches_reference(depth, seg, n_max, eps=O.DEPTH_EPS_M, support=None):
    want_front, want_flags, want_counts = reference_cues(depth, seg, n_max, eps, support)
    for jit in (True, False):
        with jax.disable_jit(not jit):
            in_front, flags, counts = O.frame_cues(depth, seg, n_max, eps, support)
            np.testing.assert_array_equal(O.occlusion_relations(depth, seg, n_max, eps), want_front)
            alone = O.uncertainty_flags(depth, seg, n_max, eps, support)
        np.testing.assert_array_equal(in_front, want_front)
        np.testing.assert_array_equal(counts, want_counts)
        for k, name in enumerate(FLAG_NAMES):
            np.testing.assert_array_equal(getattr(flags, name), want_flags[:, k], err_msg=name)
            np.testing.assert_array_equal(getattr(alone, name), want_flags[:, k], err_msg=name)
    return want_front, want_flags


def synthetic_frame(rng, H=24, W=32, n_labels=6):
    """Blocky labels of objects, shelf, robot and background; depths on a 0.5 mm lattice (many ties)."""
    choices = np.array([SEG_SHELF, SEG_ROBOT, SEG_BACKGROUND, *range(n_labels)])
    p = np.array([0.15, 0.05, 0.1, *([0.7 / n_labels] * n_labels)])
    blocks = rng.choice(choices, size=(H // 2 + 1, W // 2 + 1), p=p)
    seg = np.kron(blocks, np.ones((2, 2), int))[:H, :W]
    seg = np.where(rng.random((H, W)) < 0.1, rng.choice(choices, size=(H, W), p=p), seg).astype(np.int32)
    depth = (0.5 + 0.0005 * rng.integers(0, 40, size=(H, W))).astype(np.float32)
    depth[(seg == SEG_BACKGROUND) | (rng.random((H, W)) < 0.03)] = 0.0
    return depth, seg, rng.random((H, W)) < 0.5


# ----------------------------------------------------------------------------- rendered scenes


def cues(obs, n_max=N_MAX):
    support = O.support_mask(obs.depth_m, obs.seg, Camera.from_info(obs.camera))
    return O.frame_cues(obs.depth_m, obs.seg, n_max, support=support)


def fresh_status(obs):
    return O.update_status(O.ObjectStatus.empty(N_MAX), *cues(obs))


def pixels_alone(world: World, i: int) -> int:
    """Ground truth: object i's pixel count with every other object moved out of view."""
    poses = world.truth.object_poses()
    for j in range(len(poses)):
        if j != i:
            far = poses[j].copy()
            far[2, 3] = -10.0
            world.truth.set_object_pose(j, far)
    alone = int(world.truth.visible_pixels()[i])
    for j in range(len(poses)):
        world.truth.set_object_pose(j, poses[j])
    return alone


@pytest.fixture(scope="module")
def frames(paper):
    out = {}
    for name in ("5-1-1", "8-2-3", "11-3-1"):
        with World(paper.get(name), paper.shelf, paper.camera) as w:
            out[name] = w.observe()
    return out


def test_two_rectangles_by_hand():
    seg = np.full((6, 8), SEG_SHELF, np.int32)
    depth = np.full((6, 8), 2.0, np.float32)
    seg[1:5, 1:4], depth[1:5, 1:4] = 0, 1.0  # object 0 in front ...
    seg[1:5, 4:7], depth[1:5, 4:7] = 1, 1.5  # ... of object 1, along a 4-pixel edge
    in_front, flags, counts = O.frame_cues(depth, seg, 4)
    want = np.zeros((4, 4), int)
    want[0, 1] = 4
    np.testing.assert_array_equal(in_front, want)
    np.testing.assert_array_equal(counts, [12, 12, 0, 0])
    assert not np.asarray(flags.any()).any()
    np.testing.assert_array_equal(O.odg_edges(in_front), want > 0)
    status = O.update_status(O.ObjectStatus.empty(4), in_front, flags, counts)
    np.testing.assert_array_equal(O.status_codes(status), [O.REVEALED, O.PARTIAL, O.HIDDEN, O.HIDDEN])
    np.testing.assert_array_equal(O.extractable(status, in_front, flags), [True, False, False, False])
    depth[1:5, 4:7] = 1.0005  # within the margin: no order, a tie for both
    in_front, flags, _ = O.frame_cues(depth, seg, 4)
    assert not np.asarray(in_front).any() and list(np.asarray(flags.tie)) == [True, True, False, False]


def test_a_revealed_object_behind_only_reconstructed_ones_may_be_extracted():
    seg = np.full((6, 10), SEG_SHELF, np.int32)
    depth = np.full((6, 10), 2.0, np.float32)
    seg[1:5, 1:4], depth[1:5, 1:4] = 0, 1.0  # object 0 in front of object 1 ...
    seg[1:5, 4:7], depth[1:5, 4:7] = 1, 1.5
    seg[1:5, 7:9], depth[1:5, 7:9] = 2, 1.2  # ... and so is object 2
    in_front, flags, counts = O.frame_cues(depth, seg, 4)
    assert np.asarray(in_front)[0, 1] > 0 and np.asarray(in_front)[2, 1] > 0
    t, f = np.ones(4, bool), np.zeros(4, bool)

    def status(revealed, reconstructed, pixels=np.asarray(counts)):
        return O.ObjectStatus(jnp.asarray(t), jnp.asarray(revealed), jnp.asarray(reconstructed), jnp.asarray(pixels))

    def past(st, fl=flags):
        return np.asarray(O.extractable_past_known(st, in_front, fl)).tolist()

    revealed = np.array([True, True, True, False])
    sinks = [True, False, True, False]  # the ODG's sinks, 0 and 2, are extractable in every case
    assert past(status(revealed, f)) == sinks  # objects 0 and 2 in front of 1 are not known whole
    assert past(status(revealed, np.array([True, False, False, False]))) == sinks  # object 2 is not
    both = np.array([True, False, True, False])
    assert past(status(revealed, both)) == [True, True, True, False]  # both are: object 1 may be extracted
    assert np.asarray(O.extractable(status(revealed, both), in_front, flags)).tolist() == sinks
    assert past(status(both, both)) == sinks  # object 1 never revealed: no
    hidden_now = np.asarray(counts).copy()
    hidden_now[1] = 0
    assert past(status(revealed, both, hidden_now)) == sinks  # not visible now: no
    flagged = dataclasses.replace(flags, tie=flags.tie.at[1].set(True))
    assert past(status(revealed, both), flagged) == sinks  # an uncertainty on it: no
    assert np.asarray(jax.jit(O.extractable_past_known)(status(revealed, both), in_front, flags)).tolist() == past(
        status(revealed, both)
    )


@pytest.mark.parametrize("seed", range(12))
def test_synthetic_frames_match_the_reference(seed):
    depth, seg, support = synthetic_frame(np.random.default_rng(seed))
    in_front, flags = assert_matches_reference(depth, seg, 8, support=support)
    assert flags.any(axis=0).all()  # every flag is exercised by these frames
    assert_matches_reference(depth, seg, 8, eps=0.0)
    assert_matches_reference(depth, seg, 6, eps=0.01)
    assert np.all(np.diag(in_front) == 0)


def test_rendered_frames_match_the_reference(frames):
    ordered = 0
    for name, obs in frames.items():
        support = np.asarray(O.support_mask(obs.depth_m, obs.seg, Camera.from_info(obs.camera)))
        assert support.any() and not (support & (obs.seg != SEG_SHELF)).any(), name
        in_front, _ = assert_matches_reference(obs.depth_m, obs.seg, N_MAX, support=support)
        ordered += int(in_front.sum())
        _, flags = assert_matches_reference(obs.depth_m, obs.seg, N_MAX)
        # Without the support mask, the floor in front of the objects' feet flags almost every object.
        assert flags[:, 3].sum() >= 3, name
    assert ordered > 0


def test_kernels_trace_under_jit_and_vmap(frames):
    depth = np.stack([o.depth_m for o in frames.values()])
    seg = np.stack([o.seg for o in frames.values()])
    batched = jax.vmap(lambda d, s: O.frame_cues(d, s, N_MAX))(depth, seg)
    for k, obs in enumerate(frames.values()):
        in_front, flags, counts = O.frame_cues(obs.depth_m, obs.seg, N_MAX)
        np.testing.assert_array_equal(batched[0][k], in_front)
        np.testing.assert_array_equal(batched[2][k], counts)
        np.testing.assert_array_equal(batched[1].any()[k], flags.any())
    in_front = jax.jit(lambda d, s: O.occlusion_relations(d, s, N_MAX))(depth[0], seg[0])
    np.testing.assert_array_equal(in_front, O.occlusion_relations(depth[0], seg[0], N_MAX))
    status = O.ObjectStatus.empty(N_MAX)
    assert len(jax.tree_util.tree_leaves(status)) == 4 and len(jax.tree_util.tree_leaves(batched[1])) == 5


def test_paper_instances_hidden_objects_and_revealed_objects_against_ground_truth(paper):
    """At the start: zero-pixel objects are HIDDEN, every REVEALED object gains no pixel when
    rendered alone, every scene has an extractable object and an acyclic image-cue ODG. A hidden
    object 0 stays HIDDEN until its surface shows, and revealed stays revealed once it is."""
    totals, hidden_zero = np.zeros(4, int), 0
    for instance in paper:
        n = instance.n_objects
        with World(instance, paper.shelf, paper.camera) as w:
            obs = w.observe()
            in_front, flags, counts = cues(obs)
            status = O.update_status(O.ObjectStatus.empty(N_MAX), in_front, flags, counts)
            codes = np.asarray(O.status_codes(status))
            truth = w.truth.visible_pixels()
            np.testing.assert_array_equal(np.asarray(counts)[:n], truth)
            np.testing.assert_array_equal(codes[:n] == O.HIDDEN, truth == 0, err_msg=instance.name)
            assert np.all(codes[n:] == O.HIDDEN)
            for i in np.flatnonzero(codes[:n] == O.REVEALED):
                assert pixels_alone(w, i) <= truth[i] + RIM_TOL_PX, (instance.name, i)
            assert np.asarray(O.extractable(status, in_front, flags)).any(), instance.name
            O.topological_order(O.odg_edges(in_front), range(n))
            totals += np.bincount(codes[:n], minlength=4)
            if truth[0] > 0:
                continue
            hidden_zero += 1
            poses = w.truth.object_poses()
            for j in range(1, n):  # clear the shelf around object 0: now it shows, with nothing in front
                far = poses[j].copy()
                far[2, 3] = -10.0
                w.truth.set_object_pose(j, far)
            alone = O.update_status(status, *cues(w.observe()))
            assert O.status_codes(alone)[0] == O.REVEALED, instance.name
            for j in range(1, n):
                w.truth.set_object_pose(j, poses[j])
            in_front, flags, counts = cues(w.observe())
            back = O.update_status(alone, in_front, flags, counts)  # hidden again: still revealed, not extractable
            assert O.status_codes(back)[0] == O.REVEALED and back.pixels[0] == 0
            assert not O.extractable(back, in_front, flags)[0]
    assert hidden_zero == 66
    assert totals[O.HIDDEN] >= 66 and totals[O.REVEALED] >= len(paper) and totals[O.RECONSTRUCTED] == 0


def test_an_object_next_to_the_robot_is_not_revealed_from_that_frame(paper):
    instance = paper.get("5-1-1")
    with World(instance, paper.shelf, paper.camera) as w:
        at_home = fresh_status(w.observe())
        codes = np.asarray(O.status_codes(at_home))
        covered = 0
        for i in np.flatnonzero(codes[: instance.n_objects] == O.REVEALED):
            o = instance.objects[i]
            x, y, z = o.position
            front = x - (o.size[0] / 2 if o.size is not None else o.radius)
            # The cup 1.5 cm in front of the face: the 2.5 cm cup hides part of it.
            q = solve_tool_ik(w.model, np.array([front - 0.015, y, z]), np.array([1.0, 0.0, 0.0]), q0=w.q, restarts=30)
            assert q is not None
            w.truth.set_configuration(q)
            obs = w.observe()
            in_front, flags, counts = cues(obs)
            w.truth.set_configuration(w.robot.q_home)
            assert counts[i] < at_home.pixels[i]  # ground truth: the tool hides part of it
            assert bool(flags.robot[i])
            fresh = O.update_status(O.ObjectStatus.empty(N_MAX), in_front, flags, counts)
            assert O.status_codes(fresh)[i] == O.PARTIAL
            assert not O.extractable(O.update_status(at_home, in_front, flags, counts), in_front, flags)[i]
            covered += 1
        assert covered >= 2


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_generated_instances_have_an_acyclic_odg(scenario):
    n, level = map(int, scenario.split("-"))
    for seed in range(3):
        instance = generate_instance(seed, n, level, yaw_range_rad=0.6)
        with World(instance) as w:
            obs = w.observe()
        in_front, flags, counts = cues(obs)
        order = O.topological_order(O.odg_edges(in_front), range(n))
        position = {s: k for k, s in enumerate(order)}
        for i, j in zip(*np.nonzero(np.asarray(in_front))):
            assert position[i] < position[j]  # occluders come first
        status = O.update_status(O.ObjectStatus.empty(N_MAX), in_front, flags, counts)
        assert O.status_codes(status)[0] == O.HIDDEN  # generated with object 0 in hiding
        assert np.asarray(O.extractable(status, in_front, flags)).any()


def test_topological_order_reports_cycles_and_ignores_other_slots():
    A = np.zeros((5, 5), bool)
    A[3, 1] = A[1, 0] = True
    assert O.topological_order(A) == [2, 3, 1, 0, 4]
    A[0, 3] = True
    with pytest.raises(O.OcclusionCycleError) as e:
        O.topological_order(A)
    cycle = e.value.cycle
    assert sorted(cycle) == [0, 1, 3] and all(A[a, b] for a, b in zip(cycle, cycle[1:] + cycle[:1]))
    assert O.topological_order(A, nodes=[0, 1, 2]) == [1, 0, 2]


def test_mark_reconstructed_and_status_codes():
    status = O.ObjectStatus.empty(4)
    status = O.ObjectStatus(
        seen=status.seen.at[:2].set(True),
        revealed=status.revealed.at[0].set(True),
        reconstructed=status.reconstructed,
        pixels=status.pixels,
    )
    done = O.mark_reconstructed(status, 0)
    np.testing.assert_array_equal(O.status_codes(done), [O.RECONSTRUCTED, O.PARTIAL, O.HIDDEN, O.HIDDEN])
    np.testing.assert_array_equal(O.status_codes(status)[0], O.REVEALED)  # pure: the input is unchanged
    with pytest.raises(ValueError, match="slot"):
        O.mark_reconstructed(status, 1)
    with pytest.raises(ShapeError, match="slot"):
        O.mark_reconstructed(status, 4)


def test_bad_inputs_are_rejected_naming_the_argument():
    depth, seg = np.ones((4, 5), np.float32), np.zeros((4, 5), np.int32)
    seg[0, 0] = 8
    with pytest.raises(ShapeError, match="seg: label 8"):
        O.occlusion_relations(depth, seg, 8)
    O.occlusion_relations(depth, seg, 9)
    cases = [
        (depth, np.full((4, 5), -7, np.int32), 8, "seg: unknown negative label"),
        (depth, np.zeros((4, 4), np.int32), 8, "seg: expected shape"),
        (depth, np.zeros((4, 5), np.float32), 8, "seg: expected an integer"),
        (np.ones((4, 5), np.int32), np.zeros((4, 5), np.int32), 8, "depth_m: expected a floating"),
        (np.full((4, 5), np.nan, np.float32), np.zeros((4, 5), np.int32), 8, "depth_m: expected finite"),
        (-depth, np.zeros((4, 5), np.int32), 8, "depth_m: expected finite"),
        (np.ones(5, np.float32), np.zeros(5, np.int32), 8, "depth_m: expected a non-empty"),
        (depth, np.zeros((4, 5), np.int32), 0, "n_max"),
    ]
    for d, s, n, message in cases:
        with pytest.raises(ShapeError, match=message):
            O.frame_cues(d, s, n)
    ok = np.zeros((4, 5), np.int32)
    with pytest.raises(ShapeError, match="depth_eps_m"):
        O.occlusion_relations(depth, ok, 8, depth_eps_m=-1e-3)
    with pytest.raises(ShapeError, match="support"):
        O.uncertainty_flags(depth, ok, 8, support=np.zeros((4, 4), bool))
    in_front, flags, counts = O.frame_cues(depth, ok, 8)
    status = O.ObjectStatus.empty(4)
    with pytest.raises(ShapeError, match="in_front"):
        O.update_status(status, in_front, flags, counts)
    with pytest.raises(ShapeError, match="pixel_counts"):
        O.update_status(O.ObjectStatus.empty(8), in_front, flags, counts[:4])
    with pytest.raises(ShapeError, match="flags"):
        O.extractable(O.ObjectStatus.empty(8), in_front, counts)
    with pytest.raises(ShapeError, match="occludes"):
        O.topological_order(np.zeros((3, 4)))
