"""Small least-recently-used caches of pure functions of array contents, keyed by a BLAKE2 digest.

The planner asks for the same per-object results (a slot's volume resampled onto the workspace, its convexity
cut) for many beliefs in a row, and most objects' inputs do not change from one belief to the next. A result is
found again when every input it depends on is equal, value for value: the caller names those inputs in the key.
"""

from __future__ import annotations

import hashlib

import numpy as np


def digest(*arrays) -> bytes:
    """A 16-byte BLAKE2 digest of arrays' dtypes, shapes and values (bool arrays packed to bits)."""
    h = hashlib.blake2b(digest_size=16)
    for a in arrays:
        a = np.asarray(a)
        h.update(f"{a.dtype.str}{a.shape};".encode())
        h.update(np.packbits(a).tobytes() if a.dtype == bool else np.ascontiguousarray(a).tobytes())
    return h.digest()


class ContentCache:
    """The last ``size`` results by key, least recently used first out (0: keeps nothing). Values are stored
    read-only (numpy arrays are made non-writeable); callers copy them before changing them."""

    def __init__(self, size: int):
        if size < 0:
            raise ValueError(f"size: expected a count >= 0, got {size}")
        self.size = int(size)
        self._entries: dict = {}
        self.hits = self.misses = 0

    def __contains__(self, key) -> bool:
        return key in self._entries

    def get(self, key, compute):
        """The cached value of ``key``, else ``compute()`` (then cached)."""
        if key in self._entries:
            self.hits += 1
            value = self._entries.pop(key)
        else:
            self.misses += 1
            value = compute()
            if isinstance(value, np.ndarray):
                value.flags.writeable = False
        if self.size:
            self._entries[key] = value
            while len(self._entries) > self.size:
                del self._entries[next(iter(self._entries))]
        return value

    def put(self, key, value) -> None:
        """Store ``value`` under ``key`` (read-only if an array)."""
        self.get(key, lambda: value)

    def values(self) -> list:
        """The cached values, least recently used first (no lookup is counted)."""
        return list(self._entries.values())

    def __len__(self) -> int:
        return len(self._entries)
