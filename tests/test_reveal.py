"""``reveal`` (:mod:`jaxrecon.planning.reveal`, the paper's vis_rearrange): the reconstructed objects in front of a
partly revealed one are moved out of its view, in the real world with zero ground-truth collisions."""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxrecon.perception import order
from jaxrecon.planning import rearrange
from jaxrecon.planning import reveal as R
from jaxrecon.planning.primitives import Planner, workspace_cons
from jaxrecon.planning.rearrange import RearrangeConfig
from sims.instances import Instance, ObjectSpec
from sims.world import GroundTruth, World

LEFT = ObjectSpec("box", (0.06, -0.045, 0.061), 0.0, size=(0.05, 0.05, 0.12))
RIGHT = ObjectSpec("box", (0.06, 0.045, 0.061), 0.0, size=(0.05, 0.05, 0.12))
BEHIND = ObjectSpec("box", (0.2, 0.0, 0.046), 0.0, size=(0.06, 0.06, 0.09))


def codes(ctx) -> np.ndarray:
    return np.asarray(order.status_codes(ctx.belief.status))


def mark_all_but_the_hidden_one_reconstructed(ctx, n: int) -> tuple[list[int], int]:
    """(the ``n`` known slots, the one partly seen slot k): every known slot but k marked reconstructed without
    sensing (their first-view volumes)."""
    c = codes(ctx)
    known = [int(s) for s in np.flatnonzero(np.asarray(ctx.belief.models.label) >= 0)]
    assert len(known) == n
    partial = [s for s in known if c[s] == order.PARTIAL]
    assert len(partial) == 1, c
    status = ctx.belief.status
    for s in known:
        if s != partial[0]:
            status = order.mark_reconstructed(status, s)
    ctx.belief = dataclasses.replace(ctx.belief, status=status)
    return known, partial[0]


def test_reveal_moves_the_reconstructed_objects_in_front_of_a_partly_seen_one(paper):
    """Two boxes (marked reconstructed without sensing: their first-view volumes) hide most of a third one behind
    the gap between them. ``reveal`` moves the ones in front of it out of its view, with zero ground-truth
    collisions, and the third box is revealed."""
    instance = Instance(name="jointly-hidden", n_objects=3, level=2, objects=(LEFT, RIGHT, BEHIND))
    with World(instance, paper.shelf, paper.camera) as world:
        ctx = Planner.create(world, seed=0)
        known, k = mark_all_but_the_hidden_one_reconstructed(ctx, 3)
        assert R.reveal(ctx, known[0] if known[0] != k else known[1]).status == "refused"  # not partly revealed
        r = R.reveal(ctx, k)
        assert world.audit.collisions == []
        assert r.status == "ok", r.reason
        assert r.details["moved"], r.details
        assert codes(ctx)[k] == order.REVEALED


def test_reveal_makes_room_when_an_object_in_front_has_no_placement(paper, monkeypatch):
    """The jointly hidden box again, with a fourth reconstructed box off to the side, and the first placement
    planned for an object in front of it failing (as in a crowded shelf): ``reveal`` moves another reconstructed
    object out of that object's way (``make_room``; not one in front, which stands in the view), then moves the
    objects in front, with zero ground-truth collisions, and the hidden box is revealed."""
    side = ObjectSpec("box", (0.08, 0.27, 0.046), 0.0, size=(0.05, 0.05, 0.09))
    instance = Instance(name="jointly-hidden-room", n_objects=4, level=2, objects=(LEFT, RIGHT, BEHIND, side))
    real_plan = R.plan_placement
    calls = []

    def first_fails(ctx, j, avoid, cfg, *args, **kwargs):
        calls.append(j)
        if all(c == calls[0] for c in calls):  # the first object's plans fail, in every region, until room is made
            return None, f"no free placement of object {j} (the test's)"
        return real_plan(ctx, j, avoid, cfg, *args, **kwargs)

    monkeypatch.setattr(R, "plan_placement", first_fails)
    monkeypatch.setattr(rearrange, "plan_placement", first_fails)  # make_room's
    with World(instance, paper.shelf, paper.camera) as world:
        ctx = Planner.create(world, seed=0)
        known, k = mark_all_but_the_hidden_one_reconstructed(ctx, 4)
        r = R.reveal(ctx, k)
        assert world.audit.collisions == []
        assert r.status == "ok", r.reason
        fronts = r.details["fronts"]
        assert len(r.details["room"]) == 1 and r.details["room"][0] not in fronts + [k], r.details
        assert set(r.details["moved"]) == set(fronts) | set(r.details["room"])
        assert r.details["narrowed"] == []
        assert codes(ctx)[k] == order.REVEALED


def test_with_no_placement_out_of_the_whole_cone_an_object_in_front_goes_out_of_the_seen_parts_view(paper, monkeypatch):
    """The jointly hidden box, with every placement that keeps out of the lines of sight to its whole volume
    refused (as when its shadow's cone covers the floor in front): ``reveal`` places the objects in front out of
    the view of its seen part only (``details["narrowed"]``), outside its volume, with zero ground-truth
    collisions, and the box is seen more; with ``reveal_seen_cone`` off it fails with the placement's reason."""
    real_plan, real_regions = R.plan_placement, R.reveal_regions
    firsts = []

    def regions(ctx, k, cfg):
        out = real_regions(ctx, k, cfg)
        firsts.append(out[0])
        if len(out) > 1:  # here the view of the seen part is smaller than that of the whole volume
            assert out[1].sum() < out[0].sum()
        return out

    def whole_cone_fails(ctx, j, avoid, cfg, *args, **kwargs):
        if np.all(avoid[firsts[-1]]):  # a region that keeps out of the whole cone (also with lanes added)
            return None, f"no free placement of object {j} (the test's)"
        return real_plan(ctx, j, avoid, cfg, *args, **kwargs)

    monkeypatch.setattr(R, "reveal_regions", regions)
    monkeypatch.setattr(R, "plan_placement", whole_cone_fails)
    monkeypatch.setattr(rearrange, "plan_placement", whole_cone_fails)  # the last region's plan
    instance = Instance(name="jointly-hidden", n_objects=3, level=2, objects=(LEFT, RIGHT, BEHIND))
    off = dataclasses.replace(RearrangeConfig(), reveal_seen_cone=False, room_moves=0, reveal_peek=False)
    with World(instance, paper.shelf, paper.camera) as world:
        ctx = Planner.create(world, seed=0)
        known, k = mark_all_but_the_hidden_one_reconstructed(ctx, 3)
        r = R.reveal(ctx, k, off)
        assert r.status == "failed" and "the test's" in r.reason and world.audit.motions == 0, r.reason
        pixels = int(np.asarray(ctx.belief.status.pixels)[k])
        cfg = dataclasses.replace(RearrangeConfig(), room_moves=0, reveal_peek=False)
        r = R.reveal(ctx, k, cfg)
        assert world.audit.collisions == []
        assert r.status == "ok", r.reason
        assert r.details["narrowed"] and set(r.details["narrowed"]) <= set(r.details["moved"]), r.details
        cons = workspace_cons(ctx.belief)
        for j in r.details["moved"]:
            assert not (cons[j] & cons[k]).any()
        assert codes(ctx)[k] == order.REVEALED or int(np.asarray(ctx.belief.status.pixels)[k]) > pixels


def test_with_no_floor_for_the_object_in_front_reveal_peeks_behind_it_and_puts_it_back(paper, monkeypatch):
    """A reconstructed box alone in front of a taller, partly seen one, and no placement for it anywhere (every
    plan refused, no room): ``reveal`` takes it out, holds it aside and puts it back where it stood (within 2 mm
    and 1 degree in the ground truth), with zero ground-truth collisions, and the box behind is revealed; with
    ``reveal_peek`` off, it fails with nothing moved."""
    front = ObjectSpec("box", (0.06, 0.0, 0.046), 0.0, size=(0.05, 0.05, 0.09))
    behind = ObjectSpec("box", (0.26, 0.03, 0.076), 0.0, size=(0.06, 0.06, 0.15))
    for module in (R, rearrange):  # the last region's plan and make_room's are rearrange's
        monkeypatch.setattr(
            module, "plan_placement", lambda ctx, j, *a, **k: (None, f"no free placement of {j} (the test's)")
        )
    instance = Instance(name="peek", n_objects=2, level=1, objects=(front, behind))
    with World(instance, paper.shelf, paper.camera) as world:
        ctx = Planner.create(world, seed=0)
        known, k = mark_all_but_the_hidden_one_reconstructed(ctx, 2)
        j = next(s for s in known if s != k)
        off = dataclasses.replace(RearrangeConfig(), room_moves=0, reveal_peek=False)
        r = R.reveal(ctx, k, off)
        assert r.status == "failed" and "the test's" in r.reason and world.audit.motions == 0, r.reason
        truth = GroundTruth(world)
        before = truth.object_poses()
        r = R.reveal(ctx, k, dataclasses.replace(off, reveal_peek=True))
        assert world.audit.collisions == []
        assert r.details["peeked"] == [j] and r.status == "ok", r.reason
        assert codes(ctx)[k] == order.REVEALED and ctx.held_slot is None
        after = truth.object_poses()
        for o in (0, 1):  # the world's objects: the box in front (moved and put back) and the one behind
            assert np.linalg.norm(after[o][:3, 3] - before[o][:3, 3]) < 0.002, (o, after[o], before[o])
            turn = np.trace(after[o][:3, :3].T @ before[o][:3, :3])
            assert np.arccos(np.clip((turn - 1) / 2, -1, 1)) < np.radians(1.0), o


def test_with_several_objects_in_front_and_no_floor_reveal_peeks_behind_each_once(paper, monkeypatch):
    """The jointly hidden box, with no placement for either box in front: ``reveal`` peeks behind each of them once,
    in turn until it is revealed (neither alone need reveal it), puts both back where they stood (within 2 mm), with
    zero ground-truth collisions, and the never-observed-free space shrinks."""
    from jaxrecon.perception import volumes

    for module in (R, rearrange):  # the last region's plan and make_room's are rearrange's
        monkeypatch.setattr(
            module, "plan_placement", lambda ctx, j, *a, **k: (None, f"no free placement of {j} (the test's)")
        )
    instance = Instance(name="jointly-hidden", n_objects=3, level=2, objects=(LEFT, RIGHT, BEHIND))
    with World(instance, paper.shelf, paper.camera) as world:
        ctx = Planner.create(world, seed=0)
        known, k = mark_all_but_the_hidden_one_reconstructed(ctx, 3)
        truth = GroundTruth(world)
        before, hidden = truth.object_poses(), volumes.remaining_occluded_m3(ctx.belief)
        r = R.reveal(ctx, k, dataclasses.replace(RearrangeConfig(), room_moves=0))
        assert world.audit.collisions == [] and ctx.held_slot is None
        peeked, fronts = r.details["peeked"], r.details["fronts"]
        assert len(fronts) == 2 and len(set(peeked)) == len(peeked) and set(peeked) <= set(fronts), r.details
        if r.status == "ok":  # revealed after a peek: no further peek
            assert codes(ctx)[k] == order.REVEALED and "held aside" in r.reason
        else:
            assert r.status == "failed" and sorted(peeked) == sorted(fronts), r.reason
        assert r.motions > 0 and volumes.remaining_occluded_m3(ctx.belief) < hidden
        after = truth.object_poses()
        for o in (0, 1, 2):
            assert np.linalg.norm(after[o][:3, 3] - before[o][:3, 3]) < 0.002, o


def test_the_first_of_a_chain_moved_for_an_object_in_front_is_placed_out_of_that_objects_sweep(paper, monkeypatch):
    """The jointly hidden box, with a fourth reconstructed box off to the side, told to stand in the way of the
    front-most box in front (``_blocking_chain`` gives [that box, the fourth]): ``reveal`` moves the fourth box
    first, and every placement planned for it keeps out of the sweep of the box it was moved for (it would still be
    in that box's way, and a moved object is not moved again); the first box in front moved keeps out of the other
    one's sweep (the out-of-lanes tier); zero ground-truth collisions, and the hidden box is revealed."""
    side = ObjectSpec("box", (0.08, 0.27, 0.046), 0.0, size=(0.05, 0.05, 0.09))
    instance = Instance(name="jointly-hidden-chain", n_objects=4, level=2, objects=(LEFT, RIGHT, BEHIND, side))
    real_chain, real_plan = R._blocking_chain, rearrange.plan_placement
    told, plans = [], []

    def chain(ctx, j, i, moved, cfg):
        if not told:
            told.append(j)
            return [j, m], ""
        return real_chain(ctx, j, i, moved, cfg)

    def plan(ctx, j, avoid, cfg, *args, **kwargs):
        plans.append((j, avoid, ctx.belief))
        return real_plan(ctx, j, avoid, cfg, *args, **kwargs)

    monkeypatch.setattr(R, "_blocking_chain", chain)
    for module in (R, rearrange):
        monkeypatch.setattr(module, "plan_placement", plan)
    with World(instance, paper.shelf, paper.camera) as world:
        ctx = Planner.create(world, seed=0)
        known, k = mark_all_but_the_hidden_one_reconstructed(ctx, 4)
        y = np.asarray(ctx.belief.models.T_world_grid)[:, 1, 3]
        m = max(known, key=lambda s: y[s])  # the fourth box, at y = 0.27 m
        r = R.reveal(ctx, k)
        assert world.audit.collisions == []
        assert r.status == "ok", r.reason
        fronts = r.details["fronts"]
        assert m not in fronts and told and told[0] in fronts
        assert list(r.details["moved"])[0] == m, r.details
        ours = [(a, b) for j, a, b in plans if j == m]
        assert ours
        for avoid, belief in ours:
            lane = rearrange.sweep_volume(belief, told[0], RearrangeConfig().lift_m)
            assert lane.any() and np.all(avoid[lane])
        other = [f for f in fronts if f != told[0]]
        firsts = [(a, b) for j, a, b in plans if j == told[0]][:1]  # the first front moved, its first plan
        if other and firsts:
            lane = rearrange.sweep_volume(firsts[0][1], other[0], RearrangeConfig().lift_m)
            assert np.all(firsts[0][0][lane])
        assert codes(ctx)[k] == order.REVEALED


def test_peeks_behind_each_of_two_objects_in_front_reveal_the_object_over_the_two_frames(paper, monkeypatch):
    """The jointly hidden box with no floor for either box in front: no single frame shows all of it (each peek takes
    out one box), so without the belief's pixel history (:mod:`jaxrecon.perception.history`) the two peeks leave it
    partly revealed; with it, the frames together show where it ends and it is revealed; zero collisions."""
    from jaxrecon.perception import history

    for module in (R, rearrange):
        monkeypatch.setattr(
            module, "plan_placement", lambda ctx, j, *a, **k: (None, f"no free placement of {j} (the test's)")
        )
    instance = Instance(name="jointly-hidden", n_objects=3, level=2, objects=(LEFT, RIGHT, BEHIND))
    cfg = dataclasses.replace(RearrangeConfig(), room_moves=0)
    for keep in (False, True):
        with World(instance, paper.shelf, paper.camera) as world:
            ctx = Planner.create(world, seed=0)
            assert ctx.belief.history.image_shape == ctx.belief.config.image_shape
            known, k = mark_all_but_the_hidden_one_reconstructed(ctx, 3)
            if not keep:
                empty = history.PixelHistory.empty(ctx.belief.config.n_max, (0, 0))
                ctx.belief = dataclasses.replace(ctx.belief, history=empty)
            r = R.reveal(ctx, k, cfg)
            assert world.audit.collisions == [] and ctx.held_slot is None
            assert sorted(r.details["peeked"]) == sorted(r.details["fronts"]) and len(r.details["fronts"]) == 2
            assert (r.status == "ok") == keep, r.reason
            assert (codes(ctx)[k] == order.REVEALED) == keep
