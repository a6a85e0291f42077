"""A small thread-safe LRU for values that requests keep asking for (map reads, map-side features)."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable
from typing import Any


class RecentCache:
    """A thread-safe LRU of read-only values; ``hits`` and ``misses`` count get() calls."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.hits = self.misses = 0
        self._lock = threading.Lock()
        self._values: dict[Any, Any] = {}

    def get(self, key: Any, read: Callable[[], Any]) -> Any:
        """The cached value of key, else read() (outside the lock: slow reads do not serialize callers)."""
        with self._lock:
            if key in self._values:
                self.hits += 1
                self._values[key] = self._values.pop(key)  # most recent last
                return self._values[key]
            self.misses += 1
        value = read()
        self.put(key, value)
        return value

    def missing(self, keys: Iterable[Any]) -> list[Any]:
        """The distinct keys not cached, in order."""
        with self._lock:
            return [key for key in dict.fromkeys(keys) if key not in self._values]

    def put(self, key: Any, value: Any) -> None:
        with self._lock:
            self._values[key] = value
            while len(self._values) > self.capacity:
                self._values.pop(next(iter(self._values)))

    def __len__(self) -> int:
        with self._lock:
            return len(self._values)
