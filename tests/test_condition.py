"""The extraction condition for general shapes (jaxrecon.planning.condition): no revealed YCB model of a first view
breaks it; rows hidden inside an object's own footprint (as under an overhang) do: the pick keeps that space in the
held volume and the extraction check sweeps it, so reconstruct refuses the object before anything moves when that
sweep is not known free, saying why; the prism prior and moved objects are not checked."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from jaxrecon.perception import order
from jaxrecon.perception.belief import PerceptionConfig, init_belief, with_unobserved
from jaxrecon.perception.update import perceive
from jaxrecon.planning.condition import condition_note, possible_hidden, suspect_voxels
from sims.instances import load_instances
from sims.world import World

YCB_FILE = "benchmarks/ycb_instances.json"


@pytest.fixture(scope="module")
def ycb():
    from pathlib import Path

    return load_instances(Path(__file__).resolve().parents[1] / YCB_FILE)


def first_view(world, prism: bool):
    cfg = PerceptionConfig.for_shelf(world.shelf, camera=world.camera, prism_objects=prism)
    return perceive(init_belief(cfg), world.observe())


def hide_rows(belief, slot: int, z_lo_m: float, z_hi_m: float):
    """The belief with ``slot``'s grid voxels between two heights above the floor never observed (weight 0): its
    rows there lose their surface evidence, as rows under an overhang would."""
    m = belief.models
    T = np.asarray(m.T_world_grid, np.float64)[slot]
    z = m.grid.centres_np()[0, 0, :, 2] + T[2, 3]
    rows = jnp.asarray((z >= z_lo_m) & (z <= z_hi_m))[None, None, :]
    weight = m.weight.at[slot].set(jnp.where(rows, 0.0, m.weight[slot]))
    tsdf = m.tsdf.at[slot].set(jnp.where(rows, 1.0, m.tsdf[slot]))
    return dataclasses.replace(belief, models=dataclasses.replace(m, weight=weight, tsdf=tsdf))


@pytest.mark.parametrize("name", ["ycb-5-2", "ycb-8-2"])
def test_no_revealed_model_of_a_first_view_breaks_the_condition(ycb, name):
    with World(ycb.get(name), ycb.shelf, ycb.camera) as world:
        b = first_view(world, prism=False)
        codes = np.asarray(order.status_codes(b.status))
        revealed = [int(s) for s in np.flatnonzero(codes == order.REVEALED)]
        assert len(revealed) >= 2
        for s in revealed:
            assert not possible_hidden(b, s).any() and condition_note(b, s) == "", (name, s)


def test_rows_hidden_inside_the_footprint_are_swept_as_the_object_and_reconstruct_refuses(ycb):
    from jaxrecon.perception import volumes
    from jaxrecon.planning.primitives import Planner, extraction_problem, with_grasp_cuts
    from jaxrecon.planning.sensing import reconstruct

    with World(ycb.get("ycb-5-2"), ycb.shelf, ycb.camera) as world:
        b = first_view(world, prism=False)
        s = int(np.flatnonzero(np.asarray(order.status_codes(b.status)) == order.REVEALED)[0])
        top = float(world.truth.object_poses()[s][2, 3] + world.instance.objects[s].half_height)
        z_lo, z_hi = 0.03, min(0.06, top - 0.02)
        hidden = hide_rows(b, s, z_lo, z_hi)
        suspects = possible_hidden(hidden, s)
        n = int(suspects.sum())
        assert n > 50 and np.array_equal(suspects, suspect_voxels(hidden, s, 0.01))
        assert f"object {s} may violate the extraction condition ({n} voxels" in condition_note(hidden, s)
        # Rows hidden above the object's highest seen point are not its own: nothing to doubt there.
        assert not possible_hidden(hide_rows(b, s, top + 0.01, top + 0.05), s).any()
        # The prism prior: the rows are the front's by shape; a moved object: its first pick is behind it.
        prism = dataclasses.replace(hidden, config=dataclasses.replace(hidden.config, prism_objects=True))
        assert not possible_hidden(prism, s).any() and condition_note(prism, s) == ""
        assert not possible_hidden(dataclasses.replace(hidden, moved=hidden.moved.at[s].set(True)), s).any()
        # The pick's cuts keep the suspect space in the held volume (the prism belief's clear it).
        held = np.asarray(volumes.conservative(with_grasp_cuts(hidden, s, 0.16).models))[s]
        assert held[suspects].all()
        assert not np.asarray(volumes.conservative(with_grasp_cuts(prism, s, 0.16).models))[s][suspects].any()
        # Space never seen free in front of the object at those heights: the sweep of the suspect rows meets it.
        ws = b.config.workspace
        c = ws.centres_np()
        front_x = float(world.truth.object_poses()[s][0, 3]) - 0.06
        ahead = (c[..., 0] < front_x) & (c[..., 2] > z_lo) & (c[..., 2] < z_hi)
        blind = with_unobserved(hidden, ahead)
        why = extraction_problem(with_grasp_cuts(blind, s, 0.16), s, 0.02, 0.01)
        assert "never-observed-free" in why
        ctx = Planner.create(world, seed=0, belief=blind)
        q0 = world.observe().q.copy()
        r = reconstruct(ctx, s)
        assert r.status == "refused" and r.reason.startswith(f"object {s} may violate the extraction condition")
        assert "never-observed-free" in r.reason
        np.testing.assert_array_equal(world.observe().q, q0)  # nothing moved
        assert world.audit.collisions == []
