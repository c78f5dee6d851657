"""A byte-bounded LRU cache for numpy payloads (RIRs, convolved STFTs): memory stays under a fixed budget."""

from __future__ import annotations

import threading
from typing import Callable, Generic, Hashable, TypeVar

import numpy as np
from cachetools import LRUCache

V = TypeVar("V")


def nbytes_of(value) -> int:
    if isinstance(value, np.ndarray):
        return int(value.nbytes)
    if isinstance(value, (tuple, list)):
        return sum(nbytes_of(v) for v in value)
    if isinstance(value, dict):
        return sum(nbytes_of(v) for v in value.values())
    return 64


class ByteLRU(Generic[V]):
    """LRU keyed by any hashable; evicts least-recently used entries once ``max_bytes`` is exceeded. The eviction is
    cachetools' size-bounded ``LRUCache`` (each entry weighs its numpy bytes); this adds the lock (env threads and
    the synthesis pool's reader share a cache), hit / miss counts (``/metrics``) and ``get_or_compute``."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = int(max_bytes)
        self._items: LRUCache = LRUCache(maxsize=max(1, self.max_bytes), getsizeof=nbytes_of)
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    @property
    def nbytes(self) -> int:
        return int(self._items.currsize)

    def __len__(self) -> int:
        return len(self._items)

    def get(self, key: Hashable) -> V | None:
        with self._lock:
            value = self._items.get(key)
            if value is None:
                self.misses += 1
            else:
                self.hits += 1
            return value

    def put(self, key: Hashable, value: V) -> None:
        with self._lock:
            self._items.pop(key, None)
            if nbytes_of(value) <= self.max_bytes:   # larger than the whole budget: not kept (cachetools raises)
                self._items[key] = value

    def get_or_compute(self, key: Hashable, fn: Callable[[], V]) -> V:
        value = self.get(key)
        if value is None:
            value = fn()
            self.put(key, value)
        return value
