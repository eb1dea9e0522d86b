"""The prepared-object cache stays within CAS6D_CACHE_BYTES (LRU) and measures what the
estimators hold."""

from __future__ import annotations

import numpy as np

from service.api.runtime import EstimatorCache, Prepared
from service.api.sizing import deep_nbytes

MB = 1_000_000


class Held:
    """Stands in for a prepared estimator: it holds arrays (and views of them)."""

    def __init__(self, nbytes: int) -> None:
        self.maps = np.zeros(nbytes, np.uint8)
        self.view = self.maps[::2]  # shares the buffer: not counted twice
        self.parts = {"again": [self.maps]}


def test_deep_nbytes_counts_each_buffer_once():
    n = deep_nbytes(Held(MB))
    assert MB <= n < MB + 20_000
    assert deep_nbytes([Held(MB), Held(2 * MB)]) >= 3 * MB
    assert deep_nbytes(b"x" * 1000) == 1000


def test_cache_keeps_within_its_byte_bound_lru():
    cache = EstimatorCache(size=16, max_bytes=int(2.5 * MB))
    for oid in ("a", "b"):
        cache.put((oid, "1"), Prepared(Held(MB), 0.0))
    assert cache.get(("a", "1")) is not None  # a is now the most recently used
    cache.put(("c", "1"), Prepared(Held(MB), 0.0))  # b goes
    assert [k[0] for k in cache._items] == ["a", "c"] and cache.evictions == 1
    assert 2 * MB <= cache.nbytes <= 2.5 * MB
    cache.put(("big", "1"), Prepared(Held(3 * MB), 0.0))  # larger than the bound: not kept
    assert not cache.contains(("big", "1")) and cache.nbytes <= 2.5 * MB
    cache.put(("a", "2"), Prepared(Held(MB), 0.0))  # a new version replaces the old
    assert not cache.contains(("a", "1")) and cache.contains(("a", "2"))
    cache.evict("a")
    cache.evict("c")
    assert len(cache) == 0 and cache.nbytes == 0


def test_get_or_build_counts_hits_and_misses():
    cache = EstimatorCache(size=2, max_bytes=0)  # 0: no byte bound, entries only
    built = []

    def build():
        built.append(1)
        return Prepared(Held(10), 0.0)

    for _ in range(3):
        cache.get_or_build(("a", "1"), build)
    assert built == [1] and cache.hits == 2 and cache.misses == 1
