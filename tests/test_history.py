"""Revealing an object over several frames (:mod:`jaxrecon.perception.history`): jit and loops oracle agree, an
object hidden by two others in turn is revealed by the two frames together, and not when some part of it stayed
hidden, touched the border, met the robot or moved."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from jaxrecon.env import SEG_BACKGROUND, SEG_ROBOT, SEG_SHELF, ShapeError
from jaxrecon.perception import history, order

H, W, N = 12, 16, 4
EPS = order.DEPTH_EPS_M


def oracle(frames, moved, n=N, eps=EPS):
    """Loops: the per-pixel history of ``frames`` [(depth, seg, support)] and which slots it reveals."""
    seen = np.zeros((n, H, W))
    behind = np.zeros((H, W))
    for depth, seg, support in frames:
        for v in range(H):
            for u in range(W):
                d, lab = float(depth[v, u]), int(seg[v, u])
                if 0 <= lab < n and d > 0:
                    seen[lab, v, u] = max(seen[lab, v, u], d)
                if support[v, u]:
                    behind[v, u] = np.inf
                elif (lab >= 0 or lab == SEG_SHELF) and d > 0:
                    behind[v, u] = max(behind[v, u], d)
        seen[np.asarray(moved)] = 0.0
    out = np.zeros(n, bool)
    for k in range(n):
        mask = seen[k] > 0
        ok = mask.any()
        for v, u in zip(*np.nonzero(mask)):
            for dv, du in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                q = (v + dv, u + du)
                if not (0 <= q[0] < H and 0 <= q[1] < W):
                    ok = False
                elif not mask[q] and not behind[q] > seen[k, v, u] + eps:
                    ok = False
        out[k] = ok
    return seen, behind, out


def run(frames, moved=None):
    moved = np.zeros(N, bool) if moved is None else np.asarray(moved)
    h = history.PixelHistory.empty(N, (H, W))
    for depth, seg, support in frames:
        h = history.update(h, depth.astype(np.float32), seg.astype(np.int32), support, moved)
    return h, np.asarray(history.clear_over_frames(h))


def scene(occluders, robot=None, cols=None):
    """One frame: the shelf back at 2 m, object 0 (rows 3-7, columns 4-11) at 1.5 m, and in front of it at 1 m
    the occluders given by slot: 1 covers columns 3-7, 2 covers columns 8-12 (rows 2-8; ``cols``: other columns);
    ``robot``: a column of robot pixels."""
    depth = np.full((H, W), 2.0)
    seg = np.full((H, W), SEG_SHELF)
    depth[3:8, 4:12], seg[3:8, 4:12] = 1.5, 0
    cols = cols or {1: slice(3, 8), 2: slice(8, 13)}
    for j in occluders:
        depth[2:9, cols[j]], seg[2:9, cols[j]] = 1.0, j
    if robot is not None:
        depth[:, robot], seg[:, robot] = 0.5, SEG_ROBOT
    return depth, seg, np.zeros((H, W), bool)


def test_history_matches_loops_on_random_frames():
    rng = np.random.default_rng(0)
    revealing = False
    for trial in range(10):
        frames = []
        for _ in range(3):
            depth = rng.choice([0.0, 1.0, 1.5, 1.5005, 2.0], size=(H, W))
            seg = rng.choice([1, 2, 3, SEG_SHELF, SEG_ROBOT, SEG_BACKGROUND], size=(H, W))
            ring = np.zeros((H, W), bool)
            ring[2:9, 3:13] = True
            ring[3:8, 4:12] = False
            shelf = ring & (rng.random((H, W)) < 0.7)  # the ring round the block: mostly shelf behind it
            depth[shelf], seg[shelf] = 2.0, SEG_SHELF
            seg[3:8, 4:12] = 0  # a block of object 0, so that some trials reveal it
            depth[3:8, 4:12] = 1.2
            frames.append((depth, seg, rng.random((H, W)) < 0.1))
        moved = rng.random(N) < 0.3
        moved[0] = trial % 3 == 0
        h, clear = run(frames, moved)
        seen, behind, want = oracle(frames, moved)
        np.testing.assert_allclose(np.asarray(h.seen_depth_m), seen, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(h.behind_m), behind.astype(np.float32))
        np.testing.assert_array_equal(clear, want)
        with jax.disable_jit():
            h_eager, clear_eager = run(frames, moved)
        np.testing.assert_allclose(np.asarray(h_eager.seen_depth_m), seen, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(clear_eager, want)
        revealing = revealing or bool(want.any())
    assert revealing  # the trials exercise both outcomes


def test_an_object_hidden_by_two_others_in_turn_is_revealed_by_the_two_frames_together():
    """Object 0 behind occluders 1 and 2: with both in place, or one alone, no single frame clears it (order's rule);
    the frame with 1 taken out and the one with 2 taken out together show all of it, bounded by the shelf behind."""
    both, no1, no2 = scene([1, 2]), scene([2]), scene([1])
    for depth, seg, support in (both, no1, no2):
        in_front, flags, counts = order.frame_cues(depth, seg, N, support=support)
        assert not bool(np.asarray(order._clear_now(in_front, flags, counts))[0])
    assert not run([both, no1])[1][0] and not run([both, no2])[1][0]
    h, clear = run([both, no1, no2])
    assert clear[0]
    assert not run([both, no1, no2], moved=[True, False, False, False])[1][0]  # a moved slot's pixels are dropped


def test_a_part_hidden_in_every_frame_keeps_the_object_unrevealed():
    """The occluders overlap over object 0 (columns 7-8); taken out one at a time, those columns are hidden by the
    other one in every frame, so the union's edge there has no evidence: not revealed (and revealed without the
    overlap). The robot standing beside the object in the only frame that shows that edge gives none either, and nor
    does the image border."""
    overlap = {1: slice(3, 9), 2: slice(7, 13)}
    assert not run([scene([1, 2], cols=overlap), scene([2], cols=overlap), scene([1], cols=overlap)])[1][0]
    assert run([scene([1, 2]), scene([2]), scene([1])])[1][0]
    robot = scene([], robot=12)  # nothing in front, but robot pixels right of the object in the one clear frame
    assert not run([robot])[1][0]
    assert run([scene([])])[1][0]  # the same frame without the robot clears it
    depth, seg, sup = scene([])
    depth[3:8, 0:12], seg[3:8, 0:12] = 1.5, 0  # object 0 reaching the image border
    assert not run([(depth, seg, sup)])[1][0]


def test_the_floor_bounds_an_object_and_ties_do_not():
    depth, seg, sup = scene([])
    depth[8, 4:12] = 1.5  # the row under object 0: floor at the object's depth, a tie unless it is support
    assert not run([(depth, seg, sup)])[1][0]
    sup = sup.copy()
    sup[8, 4:12] = True
    assert run([(depth, seg, sup)])[1][0]


def test_bad_shapes_are_named():
    h = history.PixelHistory.empty(N, (H, W))
    depth, seg, sup = scene([])
    with pytest.raises(ShapeError, match="depth_m"):
        history.update(h, depth[:-1], seg, sup, np.zeros(N, bool))
    with pytest.raises(ShapeError, match="moved"):
        history.update(h, depth, seg, sup, np.zeros(N + 1, bool))
    with pytest.raises(ShapeError, match="depth_eps_m"):
        history.clear_over_frames(h, -1.0)
