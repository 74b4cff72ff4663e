"""Resampling object-grid masks onto the workspace so as to cover them (``volumes.in_workspace(cover=True)``): exact
cube overlap for grids aligned with the world, and every point of a tilted or turned grid's voxels covered."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from jaxrecon.perception import resample, volumes


def _random_grid_masks(rng, grid, n, density):
    return rng.random((n,) + grid.shape) < density


def test_covering_of_aligned_grids_is_exact_cube_overlap():
    """For grids aligned with the world, ``in_workspace(cover=True)`` marks exactly the workspace voxels whose cube
    overlaps (within COVER_SLACK_M) a marked object voxel's cube (a brute-force oracle), which the dilation of
    turned grids over-approximates."""
    from types import SimpleNamespace

    from jaxrecon.perception.grid import VoxelGrid

    rng = np.random.default_rng(0)
    g = VoxelGrid((-0.12, -0.12, -0.012), 0.006, (40, 40, 40))
    ws = VoxelGrid((0.0, -0.4, 0.0), 0.01, (30, 80, 30))
    masks = _random_grid_masks(rng, g, 3, 0.002)
    T = np.tile(np.eye(4), (3, 1, 1))
    T[:, :3, 3] = rng.uniform([0.05, -0.2, 0.0], [0.2, 0.2, 0.05], (3, 3))
    models = SimpleNamespace(grid=g, T_world_grid=jnp.asarray(T, jnp.float32))
    got = np.asarray(volumes.in_workspace(models, masks, ws, cover=True))
    dilated = np.asarray(resample._in_workspace(g, models.T_world_grid, jnp.asarray(masks), ws, True))
    wlo = np.asarray(ws.origin_m) + np.argwhere(np.ones(ws.shape, bool)) * ws.voxel_m
    for b in range(3):
        lo = np.asarray(g.origin_m) + T[b, :3, 3] + np.argwhere(masks[b]) * g.voxel_m
        want = np.zeros(len(wlo), bool)
        for corner in lo:
            want |= np.all((wlo <= corner + g.voxel_m + 2e-5) & (wlo + ws.voxel_m >= corner - 2e-5), axis=1)
        np.testing.assert_array_equal(got[b], want.reshape(ws.shape))
        assert np.all(dilated[b] >= got[b]) and dilated[b].sum() > 2 * got[b].sum()


@pytest.mark.parametrize("angle", [0.004, 0.5])
def test_covering_holds_every_point_of_a_tilted_or_turned_grid(angle):
    """Points drawn inside the marked voxels of a grid tilted by a hair (exact overlap with a slack) or turned by
    half a radian (dilation), beside an aligned grid in the same batch, all land in marked workspace voxels."""
    from types import SimpleNamespace

    from scipy.spatial.transform import Rotation

    from jaxrecon.perception.grid import VoxelGrid

    rng = np.random.default_rng(1)
    g = VoxelGrid((-0.12, -0.12, -0.012), 0.006, (40, 40, 40))
    ws = VoxelGrid((0.0, -0.4, 0.0), 0.01, (30, 80, 30))
    masks = _random_grid_masks(rng, g, 2, 0.003)
    T = np.tile(np.eye(4), (2, 1, 1))
    T[:, :3, 3] = [[0.14, 0.1, 0.02], [0.15, -0.1, 0.03]]
    T[1, :3, :3] = Rotation.from_rotvec(
        angle * np.array([0.3, 0.2, 0.93]) / np.linalg.norm([0.3, 0.2, 0.93])
    ).as_matrix()
    models = SimpleNamespace(grid=g, T_world_grid=jnp.asarray(T, jnp.float32))
    got = np.asarray(volumes.in_workspace(models, masks, ws, cover=True))
    for b in range(2):
        ids = np.argwhere(masks[b])
        local = np.asarray(g.origin_m) + (ids[:, None, :] + rng.random((len(ids), 20, 3))) * g.voxel_m
        pts = (local.reshape(-1, 3) @ T[b, :3, :3].T) + T[b, :3, 3]
        idx = np.floor((pts - np.asarray(ws.origin_m)) / ws.voxel_m).astype(int)
        inside = np.all((idx >= 0) & (idx < np.asarray(ws.shape)), axis=1)
        assert inside.sum() > 1000
        k = idx[inside]
        assert got[b][k[:, 0], k[:, 1], k[:, 2]].all(), b


def test_covering_of_turned_grids_is_voxel_box_overlap_and_tighter_than_dilation():
    """For a grid turned about z (a placement's yaw) and one tilted too, ``in_workspace(cover=True)`` marks exactly
    the workspace voxels whose cube overlaps a marked voxel's world bounding box (a brute-force oracle), and for a
    solid block that is well inside the dilation of the old cover (which stays available with ``exact=False``)."""
    from types import SimpleNamespace

    from scipy.spatial.transform import Rotation

    from jaxrecon.perception.grid import VoxelGrid

    rng = np.random.default_rng(2)
    g = VoxelGrid((-0.12, -0.12, -0.012), 0.006, (40, 40, 40))
    ws = VoxelGrid((0.0, -0.4, 0.0), 0.01, (30, 80, 30))
    masks = _random_grid_masks(rng, g, 3, 0.002)
    masks[2] = False
    masks[2, 10:30, 12:28, 2:20] = True  # a solid 12 x 9.6 x 10.8 cm block
    T = np.tile(np.eye(4), (3, 1, 1))
    T[:, :3, 3] = [[0.14, 0.1, 0.02], [0.15, -0.1, 0.03], [0.15, -0.2, 0.012]]
    T[0, :3, :3] = Rotation.from_euler("z", np.pi / 4).as_matrix()
    T[1, :3, :3] = Rotation.from_rotvec([0.1, -0.2, 0.6]).as_matrix()
    T[2, :3, :3] = Rotation.from_euler("z", -np.pi / 6).as_matrix()
    models = SimpleNamespace(grid=g, T_world_grid=jnp.asarray(T, jnp.float32))
    got = np.asarray(volumes.in_workspace(models, masks, ws, cover=True))
    wide = np.asarray(volumes.in_workspace(models, masks, ws, cover=True, exact=False))
    wlo = np.asarray(ws.origin_m) + np.argwhere(np.ones(ws.shape, bool)) * ws.voxel_m
    Tf = np.asarray(models.T_world_grid, np.float64)
    for b in range(2):
        centres = (np.asarray(g.origin_m) + (np.argwhere(masks[b]) + 0.5) * g.voxel_m) @ Tf[b, :3, :3].T
        centres += Tf[b, :3, 3]
        half = 0.5 * g.voxel_m * np.abs(Tf[b, :3, :3]).sum(axis=1)
        want = np.zeros(len(wlo), bool)
        for c in centres:
            want |= np.all((wlo <= c + half + 2e-5) & (wlo + ws.voxel_m >= c - half - 2e-5), axis=1)
        strict = np.zeros(len(wlo), bool)  # the same boxes shrunk by the slack: must all be marked
        for c in centres:
            strict |= np.all((wlo < c + half - 2e-5) & (wlo + ws.voxel_m > c - half + 2e-5), axis=1)
        assert np.all(got[b] <= want.reshape(ws.shape)) and np.all(got[b] >= strict.reshape(ws.shape)), b
    assert np.all(wide[2] >= got[2])
    # The block's footprint (the floor it takes from placements): about a voxel less on every side.
    area, wide_area = got[2].any(axis=2).sum(), wide[2].any(axis=2).sum()
    assert got[2].sum() < 0.85 * wide[2].sum() and area < 0.9 * wide_area, (area, wide_area)
