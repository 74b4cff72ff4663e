"""The batched Levenberg-Marquardt pose IK (jaxrecon.planning.ik_jax): jitted and eager kernels agree, every
solution it calls converged is one by float64 numpy FK (lines.Chain.fk), solutions stay in the joint limits, and
bad shapes are named."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from jaxrecon.env import ShapeError
from jaxrecon.planning import ik_jax
from jaxrecon.planning.kinematics import POS_TOL_M, ROT_TOL_RAD, rotation_angle
from jaxrecon.planning.lines import read_chain
from sims.world import World


@pytest.fixture(scope="module")
def chain(paper):
    with World(paper.instances[0], shelf=paper.shelf, camera=paper.camera) as world:
        return read_chain(world.robot)


def errors(chain, q, T):
    Tq = chain.fk(q.reshape(-1, chain.dof)).reshape(q.shape[:-1] + (4, 4))
    return np.linalg.norm(Tq[..., :3, 3] - T[:, None, :3, 3], axis=-1), rotation_angle(
        Tq[..., :3, :3], T[:, None, :3, :3]
    )


def test_solutions_reach_reachable_targets_within_limits_jit_and_eager(chain):
    rng = np.random.default_rng(0)
    T = chain.fk(rng.uniform(chain.q_low, chain.q_high, (40, chain.dof)))
    starts = rng.uniform(chain.q_low, chain.q_high, (40, 4, chain.dof))
    ik = ik_jax.PoseIK(chain)
    q = ik.solve(T, starts, 60, POS_TOL_M, ROT_TOL_RAD)
    assert q.shape == (40, 4, chain.dof)
    assert np.all(q >= chain.q_low) and np.all(q <= chain.q_high)
    pos, rot = errors(chain, q, T)
    ok = (pos <= POS_TOL_M) & (rot <= ROT_TOL_RAD)
    assert ok.any(axis=1).mean() >= 0.6 and ok.mean() >= 0.25, ok
    # Started at the answer: converged at once (no step taken moves it).
    q_at = ik.solve(T[:4], np.repeat(q[:4, :1], 1, axis=1), 60, POS_TOL_M, ROT_TOL_RAD)
    at_ok = ok[:4, 0]
    np.testing.assert_allclose(q_at[at_ok, 0], q[:4, 0][at_ok], atol=1e-6)
    with jax.disable_jit():
        eager = ik.solve(T[:3], starts[:3, :1], 60, POS_TOL_M, ROT_TOL_RAD)
    np.testing.assert_allclose(eager, q[:3, :1], atol=2e-4)


def test_bad_shapes_and_values_are_named(chain):
    ik = ik_jax.PoseIK(chain)
    T = np.tile(np.eye(4), (2, 1, 1))
    with pytest.raises(ShapeError, match="T_world"):
        ik.solve(T[:, :3], np.zeros((2, 1, chain.dof)), 10, POS_TOL_M, ROT_TOL_RAD)
    with pytest.raises(ShapeError, match="starts"):
        ik.solve(T, np.zeros((3, 1, chain.dof)), 10, POS_TOL_M, ROT_TOL_RAD)
    with pytest.raises(ValueError, match="max_iterations"):
        ik.solve(T, np.zeros((2, 1, chain.dof)), 0, POS_TOL_M, ROT_TOL_RAD)
    assert ik.solve(T[:0], np.zeros((0, 2, chain.dof)), 10, POS_TOL_M, ROT_TOL_RAD).shape == (0, 2, chain.dof)
