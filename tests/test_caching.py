"""RecentCache: least recently used out first, reads outside the lock, hits and misses counted."""

from __future__ import annotations

from app.caching import RecentCache


def test_the_least_recently_used_value_leaves_first_and_lookups_are_counted():
    cache = RecentCache(2)
    reads = []

    def read(key):
        return lambda: reads.append(key) or key.upper()

    assert cache.get("a", read("a")) == "A" and cache.get("b", read("b")) == "B"
    assert cache.get("a", read("a")) == "A"  # a is now the most recent
    cache.get("c", read("c"))  # evicts b, the least recently used
    assert cache.missing(["a", "b", "c"]) == ["b"] and len(cache) == 2
    assert cache.get("b", read("b")) == "B"
    assert reads == ["a", "b", "c", "b"]
    assert (cache.hits, cache.misses) == (1, 4)
