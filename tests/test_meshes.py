"""YCB meshes in the world: re-centred upright models, capped convex hulls that the world collides with, instance
files naming them, rendering and the ground-truth occupancy."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from sims.geometry import points_inside
from sims.instances import (
    Instance,
    InstanceError,
    ObjectSpec,
    check_scene,
    footprint_distance,
    footprint_polygon,
    parse_instances,
)
from sims.meshes import MAX_HULL_VERTICES, MeshError, load_mesh, ycb_names
from sims.world import World

MODELS = ["003_cracker_box", "006_mustard_bottle", "025_mug", "002_master_chef_can", "013_apple"]


def on_floor(obj: ObjectSpec) -> ObjectSpec:
    return dataclasses.replace(obj, position=(obj.position[0], obj.position[1], obj.half_height))


@pytest.mark.parametrize("name", MODELS)
def test_a_model_is_recentred_upright_and_its_hull_holds_it(name):
    m = load_mesh(f"ycb:{name}")
    lo, hi = m.vertices.min(0), m.vertices.max(0)
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-9)  # the bounding box's centre at the origin
    np.testing.assert_allclose(hi - lo, m.extents, atol=1e-9)
    assert 4 <= len(m.hull_vertices) <= MAX_HULL_VERTICES
    # Every hull vertex is a vertex of the model; every model vertex lies within 2 mm outside the capped hull.
    d = np.min(np.linalg.norm(m.vertices[None, :, :] - m.hull_vertices[:, None, :], axis=2), axis=1)
    assert d.max() < 1e-9
    outside = np.max(m.vertices @ m.hull_planes[:, :3].T - m.hull_planes[:, 3], axis=1)
    assert outside.max() < 0.002
    assert m.contains(np.zeros(3))
    assert not m.contains(m.extents)  # a bounding-box corner
    assert 0.02 < m.mass_kg < 2.0


def test_the_cracker_box_lies_on_its_side_and_the_mug_handle_points_along_its_yaw():
    box = load_mesh("ycb:003_cracker_box")
    np.testing.assert_allclose(box.extents, [0.072, 0.213, 0.164], atol=0.002)
    mug = load_mesh("ycb:025_mug")
    assert mug.handle_yaw == 0.0
    # The handle sticks out along +x: the model reaches farther along +x than along -x at mid height.
    mid = mug.vertices[np.abs(mug.vertices[:, 2]) < 0.01]
    body_r = mid[:, 1].max()
    body_cx = mid[:, 0].min() + body_r
    assert mid[:, 0].max() - body_cx > body_r + 0.01


def test_unknown_meshes_are_named_errors(paper):
    with pytest.raises(MeshError, match="unknown YCB model"):
        load_mesh("ycb:999_nothing")
    with pytest.raises(MeshError, match="ycb:NAME"):
        load_mesh("003_cracker_box")
    doc = paper.to_json()
    doc["instances"] = [
        {"name": "a", "objects": [{"shape": "mesh", "mesh": "ycb:nothing", "position": [0.1, 0, 0.05]}]}
    ]
    with pytest.raises(InstanceError) as e:
        parse_instances(json.loads(json.dumps(doc)))
    assert e.value.field == "mesh" and e.value.object_index == 0
    assert "unknown YCB model" in str(e.value)
    assert len(ycb_names()) == 78


def test_an_instance_file_round_trips_a_mesh_object(paper):
    obj = on_floor(ObjectSpec("mesh", (0.15, 0.0, 0.0), 0.4, mesh="ycb:006_mustard_bottle"))
    inst = Instance("m", 1, 0, (obj,))
    doc = paper.to_json()
    doc["instances"] = [inst.to_json()]
    back = parse_instances(json.loads(json.dumps(doc))).instances[0].objects[0]
    assert back == obj
    assert back.to_json()["mesh"] == "ycb:006_mustard_bottle"


def test_footprint_distance_of_meshes_matches_sampled_hulls():
    a = on_floor(ObjectSpec("mesh", (0.12, 0.0, 0.0), 0.3, mesh="ycb:025_mug"))
    rng = np.random.default_rng(0)
    for other in (
        ObjectSpec("cylinder", (0.12, 0.1, 0.05), 0.0, radius=0.03, height=0.1),
        ObjectSpec("box", (0.2, -0.09, 0.05), 0.7, size=(0.05, 0.04, 0.1)),
        on_floor(ObjectSpec("mesh", (0.12, 0.0, 0.0), 1.0, mesh="ycb:004_sugar_box")),
    ):
        for _ in range(2):
            b = dataclasses.replace(other, position=(other.position[0] + rng.uniform(-0.02, 0.02), *other.position[1:]))
            d = footprint_distance(a, b)
            # Brute force on a 1 mm floor lattice: the closest pair of points of the two top-down projections.
            xy = np.stack(np.meshgrid(np.arange(0.02, 0.3, 0.001), np.arange(-0.16, 0.12, 0.001), indexing="ij"), -1)
            xy = xy.reshape(-1, 2)

            def pose(o):
                T = np.eye(4)
                c, s = np.cos(o.yaw), np.sin(o.yaw)
                T[:2, :2] = [[c, -s], [s, c]]
                T[:3, 3] = o.position
                return T

            def projection(o):
                zs = np.arange(0.002, 2 * o.half_height, 0.01)
                pts = np.concatenate([np.c_[xy, np.full(len(xy), z)] for z in zs])
                return points_inside(o, pose(o), pts).reshape(len(zs), -1).any(0)

            ia, ib = projection(a), projection(b)
            pts = xy
            if d < -0.002:
                assert np.any(ia & ib)
            elif d > 0.002:
                assert not np.any(ia & ib)
                pa, pb = pts[ia][::5], pts[ib][::5]
                near = np.min(np.linalg.norm(pa[:, None] - pb[None], axis=2))
                assert abs(near - d) < 0.003


def test_a_mesh_world_renders_the_model_and_collides_with_its_hull(paper):
    objs = tuple(
        on_floor(ObjectSpec("mesh", p, yaw, mesh=f"ycb:{n}"))
        for n, p, yaw in (
            ("003_cracker_box", (0.2, 0.02, 0.0), 0.0),
            ("006_mustard_bottle", (0.06, 0.0, 0.0), 0.3),
            ("025_mug", (0.1, 0.2, 0.0), 0.0),
        )
    )
    inst = Instance("ycb-three", 3, 0, objs)
    check_scene(inst, paper.shelf)
    w = World(inst, paper.shelf, paper.camera)
    try:
        obs = w.observe()
        assert set(np.unique(obs.seg[obs.seg >= 0])) == {0, 1, 2}
        assert w.truth.contacts() == []
        pts = w.truth.interior_points(1, 0.004)
        assert len(pts) > 1000 and np.all(points_inside(objs[1], w.truth.object_poses()[1], pts))
        # Teleport the mug 2 cm into the mustard bottle: the world reports the hulls' contact.
        T = w.truth.object_poses()[2]
        T[:3, 3] = [0.06, 0.055, objs[2].half_height]
        w.truth.set_object_pose(2, T)
        names = {(a, b) for a, b, _ in w.truth.contacts()}
        assert ("obj1", "obj2") in names or ("obj2", "obj1") in names
    finally:
        w.close()


def test_the_reconstruction_picture_outlines_a_mesh_by_its_hull_and_gives_its_solids_volume():
    from scipy.spatial import ConvexHull

    from experiments.reconstruction import footprint, true_volume_m3

    obj = on_floor(ObjectSpec("mesh", (0.15, 0.05, 0.0), 0.7, mesh="ycb:025_mug"))
    ring = footprint(obj)
    np.testing.assert_allclose(ring[0], ring[-1])
    np.testing.assert_allclose(ring[:-1], footprint_polygon(obj))
    hull = ConvexHull(obj.mesh_shape().hull_vertices).volume
    # The model's own solid: the mug's inside is not in it.
    assert true_volume_m3(obj) == pytest.approx(obj.mesh_shape().solid_volume_m3) and true_volume_m3(obj) < 0.5 * hull


def _winding_number(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) the generalised winding number of a triangle mesh about each point (1 inside, 0 outside): the oracle."""
    tri = vertices[faces]
    out = np.empty(len(points))
    for i, q in enumerate(points):
        a, b, c = tri[:, 0] - q, tri[:, 1] - q, tri[:, 2] - q
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        det = np.einsum("fi,fi->f", a, np.cross(b, c))
        den = la * lb * lc + np.einsum("fi,fi->f", a, b) * lc + np.einsum("fi,fi->f", b, c) * la
        den += np.einsum("fi,fi->f", c, a) * lb
        out[i] = np.arctan2(det, den).sum() / (2 * np.pi)
    return out


@pytest.mark.parametrize("name", ["025_mug", "003_cracker_box"])
def test_the_solid_of_a_model_agrees_with_its_winding_number(name):
    """The voxelised solid (:meth:`MeshShape.solid_contains`) says inside exactly where the mesh's winding number
    does, but within 2 mm of the surface; the mug's inside is not in its solid though it is in its hull; an inset
    keeps only points at least that far from the surface."""
    from scipy.spatial import cKDTree

    m = load_mesh(f"ycb:{name}")
    rng = np.random.default_rng(3)
    p = rng.uniform(-m.extents / 2, m.extents / 2, (150, 3))
    inside = _winding_number(m.vertices, m.faces, p) > 0.5
    got = m.solid_contains(p)
    near = cKDTree(m.surface_samples(0.001)).query(p)[0]
    assert np.all((got == inside) | (near < 0.002))
    assert np.count_nonzero(got) > 10
    if name == "025_mug":
        centre = np.array([[-0.012, 0.0, 0.02]])  # inside the cup, above its bottom
        assert m.contains(centre)[0] and not m.solid_contains(centre)[0]
    deep = m.solid_contains(p, inset_m=0.006)
    assert not np.any(deep & ~got) and np.all(near[deep] > 0.006 - 0.002)
