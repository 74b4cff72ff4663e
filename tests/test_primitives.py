"""Primitives in the sims World on a 3-box scene: refuse a partly hidden target; rearrange's blockers and its
refusal for an unreconstructed blocker; and reconstruct(0) is safe whatever it returns (zero ground-truth
collisions, nothing left held, the object where it stood). Reconstructing end to end is still in progress: with
this robot placement the front box's extraction is not yet reachable, and reconstruct stops before moving."""

from __future__ import annotations

import numpy as np
import pytest

from jaxrecon.perception import order
from jaxrecon.planning.primitives import Planner, rearrange, reconstruct
from sims.instances import Instance, ObjectSpec
from sims.world import World

# Object 1 stands behind object 2 (partly hidden); object 0 stands alone in front, nothing within its grid's reach.
FRONT = ObjectSpec("box", (0.06, 0.0, 0.046), 0.0, size=(0.05, 0.05, 0.09))
BEHIND = ObjectSpec("box", (0.23, 0.22, 0.061), 0.0, size=(0.06, 0.06, 0.12))
SIDE = ObjectSpec("box", (0.07, 0.22, 0.046), 0.0, size=(0.05, 0.05, 0.09))


@pytest.fixture(scope="module")
def scene(paper):
    instance = Instance(name="three-boxes", n_objects=3, level=1, objects=(FRONT, BEHIND, SIDE))
    world = World(instance, paper.shelf, paper.camera)
    ctx = Planner.create(world, seed=0, time_limit_s=3.0)
    yield world, ctx
    world.close()


def codes(ctx) -> np.ndarray:
    return np.asarray(order.status_codes(ctx.belief.status))


def test_refuses_a_partly_hidden_target(scene):
    world, ctx = scene
    assert codes(ctx)[1] != order.REVEALED
    r = reconstruct(ctx, 1)
    assert r.status == "refused" and "not fully revealed" in r.reason, r.reason
    assert r.motions == 0 and world.audit.motions == 0


def test_rearrange_refuses_when_a_blocker_is_not_reconstructed(scene):
    world, ctx = scene
    r = rearrange(ctx, 1)
    assert r.status == "refused" and "[2]" in r.reason, r.reason
    assert r.details["blockers"] == [2]
    assert world.audit.motions == 0


def test_rearrange_of_an_unblocked_object_is_ok_without_motion(scene):
    world, ctx = scene
    n = world.audit.motions
    r = rearrange(ctx, 0)
    assert r.status == "ok" and r.details["blockers"] == [], (r.reason, r.details)
    assert world.audit.motions == n


def test_reconstruct_is_safe_whatever_it_returns(scene):
    """Runs last (the scene is shared): success or failure, the world records no collision, the robot holds
    nothing, and the object stands where it stood; success also means RECONSTRUCTED."""
    world, ctx = scene
    start = world.truth.object_poses()[0].copy()
    assert codes(ctx)[0] == order.REVEALED
    result = reconstruct(ctx, 0)
    assert result.status in ("ok", "failed") and (result.status == "ok" or result.reason)
    assert world.audit.collisions == []
    assert world.held is None
    now = world.truth.object_poses()[0]
    np.testing.assert_allclose(now[:3, 3], start[:3, 3], atol=3e-3)
    np.testing.assert_allclose(now[:3, :3], start[:3, :3], atol=1e-2)
    if result.status == "ok":
        assert codes(ctx)[0] == order.RECONSTRUCTED
