"""Content caches (jaxrecon.perception.memo) and the per-slot caches of the workspace covers and convexity cuts:
the cached results equal fresh ones."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from jaxrecon.perception import memo, volumes
from jaxrecon.perception.belief import PerceptionConfig, init_belief
from jaxrecon.perception.update import perceive
from sims.world import World


def test_digest_sees_every_value_dtype_and_shape():
    a = np.zeros((4, 5), bool)
    b = a.copy()
    b[3, 4] = True
    assert memo.digest(a) == memo.digest(a.copy()) != memo.digest(b)
    assert memo.digest(a) != memo.digest(a.reshape(5, 4)) != memo.digest(a.astype(np.uint8))
    assert memo.digest(a, b) != memo.digest(b, a)
    x = np.arange(6, dtype=np.float32)
    y = x.copy()
    y[5] = np.nextafter(y[5], np.float32(10))
    assert memo.digest(x) != memo.digest(y)


def test_content_cache_is_least_recently_used_first_out_and_read_only():
    c = memo.ContentCache(2)
    calls = []
    get = lambda k: c.get(k, lambda: calls.append(k) or np.full(3, k))  # noqa: E731
    assert get(1)[0] == 1 and get(2)[0] == 2 and get(1)[0] == 1 and calls == [1, 2]
    get(3)  # evicts 2, the least recently used
    assert 1 in c and 2 not in c and 3 in c and len(c) == 2
    with pytest.raises(ValueError):
        get(1)[0] = 5  # stored read-only
    assert (c.hits, c.misses) == (2, 3)  # the second get(1) and the refused write
    none = memo.ContentCache(0)
    none.get(1, lambda: 1)
    assert len(none) == 0
    with pytest.raises(ValueError, match="size"):
        memo.ContentCache(-1)


@pytest.fixture(scope="module")
def beliefs(paper):
    """Two successive beliefs of 8-2-3 (the second after one more frame) and the world."""
    with World(paper.get("8-2-3"), paper.shelf, paper.camera) as world:
        b0 = perceive(init_belief(PerceptionConfig.for_shelf(world.shelf, camera=world.camera)), world.observe())
        b1 = perceive(b0, world.observe())
    return b0, b1


def test_cached_covers_and_cuts_equal_fresh_ones(beliefs, monkeypatch):
    b0, b1 = beliefs
    ws = b0.config.workspace
    runs = {}
    for name, size in (("cached", 256), ("fresh", 0)):
        monkeypatch.setattr(volumes, "_cover_cache", memo.ContentCache(size))
        monkeypatch.setattr(volumes, "_cut_cache", memo.ContentCache(size))
        out = []
        for b in (b0, b1, b0):
            vols = volumes._plausible_volumes(b)
            out.append((vols, volumes.cover_slots(b, vols), volumes.cover_slots(b, vols, exact=False)))
        runs[name] = out
        if size:
            assert volumes._cover_cache.hits > 0 and volumes._cut_cache.hits > 0  # the repeats came from the caches
    for got, want in zip(runs["cached"], runs["fresh"]):
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g, w)
    # A changed mask of one slot is resampled afresh, the others found again.
    vols = runs["cached"][0][0].copy()
    s = int(np.flatnonzero(vols.reshape(len(vols), -1).any(axis=1))[0])
    vols[s, :, :, : vols.shape[3] // 2] = False
    direct = np.asarray(volumes.in_workspace(b0.models, jnp.asarray(vols), ws, cover=True))
    np.testing.assert_array_equal(volumes.cover_slots(b0, vols), direct)
    assert not np.array_equal(direct[s], runs["cached"][0][1][s])
    assert dataclasses.is_dataclass(b0.config)
