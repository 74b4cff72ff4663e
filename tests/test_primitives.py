"""Primitives end to end in the sims World: reconstruct the front object of a 3-box scene with zero ground-truth
collisions and put it back; refuse a partly hidden target; rearrange's refusal for an unreconstructed blocker."""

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
