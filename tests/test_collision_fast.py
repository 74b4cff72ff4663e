"""The single-configuration numpy path of the belief checker (``is_free_fast``) against the batched
``check``: it never calls free what ``check`` calls colliding, and agrees on nearly all configurations."""

from __future__ import annotations

import numpy as np

from jaxrecon.perception.belief import PerceptionConfig, init_belief
from jaxrecon.perception.update import perceive
from jaxrecon.planning.collision import BeliefCollisionChecker
from jaxrecon.planning.kinematics import RobotKinematics
from sims.world import World

R_INTO_SHELF = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


def test_fast_path_agrees_with_check(paper):
    rng = np.random.default_rng(0)
    with World(paper.get("8-1-1"), paper.shelf, paper.camera) as world:
        belief = perceive(init_belief(PerceptionConfig.for_shelf(world.shelf)), world.observe())
        kin = RobotKinematics(world.robot)
        # Random configurations, plus configurations with the tool in and around the shelf (near obstacles).
        T = np.tile(np.eye(4), (300, 1, 1))
        T[:, :3, :3] = R_INTO_SHELF
        T[:, :3, 3] = rng.uniform([-0.15, -0.38, 0.01], [0.28, 0.38, 0.28], (300, 3))
        ik = kin.ik(T, q_seed=world.robot.q_home, restarts=2)
        qs = np.vstack([rng.uniform(world.q_low, world.q_high, (300, 7)), ik.q[ik.ok]])
        assert len(qs) >= 500
        checker = BeliefCollisionChecker(world.robot, world.shelf)
        for slot in (None, int(np.flatnonzero(np.asarray(belief.status.revealed))[0])):
            checker.update(belief, ignore_slot=slot)
            ref = checker.check(qs).free
            fast = np.array([checker.is_free_fast(q) for q in qs])
            assert not np.any(fast & ~ref), np.flatnonzero(fast & ~ref)
            assert np.mean(fast == ref) > 0.99 and ref.sum() > 100 and (~ref).sum() > 100
