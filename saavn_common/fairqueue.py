"""A bounded queue shared fairly between sources (the learner's chunk intake: one source per worker key).

A single FIFO lets one peer that floods it (garbage or not) crowd every other peer out: with the queue always
full, a real worker's chunk is the one dropped. Here each source gets its own FIFO; when the total is at its bound,
a source already at or above its fair share loses its own oldest item, otherwise the oldest item of the longest
queue makes room; the consumer takes sources in round-robin order. A flood costs the flooder its own
items, never another source's. The number of distinct sources is bounded too (new ones beyond it are dropped).
"""

from __future__ import annotations

import threading
from collections import OrderedDict, deque
from typing import Generic, TypeVar

T = TypeVar("T")


class FairQueue(Generic[T]):
    def __init__(self, maxsize: int, max_sources: int = 256) -> None:
        self.maxsize, self.max_sources = maxsize, max_sources
        self._q: OrderedDict[str, deque[T]] = OrderedDict()
        self._size = 0
        self._cond = threading.Condition()

    def qsize(self) -> int:
        return self._size

    def put(self, source: str, item: T) -> bool:
        """Enqueue without blocking; False when an item was dropped (this one, or the oldest of the longest)."""
        with self._cond:
            q = self._q.get(source)
            if q is None:
                if len(self._q) >= self.max_sources:
                    return False
                q = self._q[source] = deque()
            if self._size >= self.maxsize:
                # at its fair share already: its own oldest goes (the newest chunk is the freshest); else the
                # longest queue's oldest makes room
                victim = q if len(q) >= max(1, self.maxsize // len(self._q)) else max(self._q.values(), key=len)
                if not victim:
                    return False
                victim.popleft()
                q.append(item)
                self._cond.notify()
                return False
            q.append(item)
            self._size += 1
            self._cond.notify()
            return True

    def get(self, timeout_s: float) -> T | None:
        """The next item, sources in turn (None after ``timeout_s`` with nothing queued)."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._size > 0, timeout=timeout_s):
                return None
            for source in list(self._q):
                q = self._q[source]
                self._q.move_to_end(source)  # round robin: this source goes to the back
                if q:
                    self._size -= 1
                    item = q.popleft()
                    if not q and len(self._q) > self.max_sources // 2:
                        del self._q[source]  # forget idle sources once there are many
                    return item
            return None
