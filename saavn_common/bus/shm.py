"""Zenoh shared memory for the weights broadcast: the ~32 MB message is copied once into a shared buffer and
subscribers on this host map it, instead of the router re-sending every byte over loopback TCP to each of them.

Zenoh's implicit SHM (``transport/shared_memory/transport_optimization``) does this only for messages that fit its
16 MiB default pool, and the paper-size weights do not, so they went over the socket even with SHM "on" (186-300
ms to 4 subscribers, bench/bus.py). :class:`ShmStager` owns a pool sized for two messages (the one receivers may
still hold and the next). Everything degrades to the plain bytes put, which zenoh sends over the link:

* a peer on another host, or one whose session has SHM off, cannot use the buffer: zenoh sends its bytes instead
  (tests/test_bus_weights.py: such a subscriber receives the same payload);
* no zenoh SHM support, /dev/shm missing or without room for the pool (a container's 64 MB default), or a pool
  still held by slow receivers: :meth:`stage` returns the bytes unchanged (logged once).
"""

from __future__ import annotations

import logging
import os
from typing import Any

log = logging.getLogger(__name__)

SHM_DIR = "/dev/shm"
MIN_BYTES = 1 << 20   # smaller payloads: zenoh's own implicit SHM pool (or the socket) is as good
MARGIN = 64 << 20     # /dev/shm room to leave to everyone else


class ShmStager:
    """Stages large payloads in a zenoh SHM pool; ``stage(data)`` -> a shared buffer, or ``data`` itself."""

    def __init__(self, enabled: bool = True) -> None:
        self._provider: Any = None
        self._pool = 0
        self._retired: list[Any] = []  # a put returns before delivery, and a dropped provider unmaps its buffers
        self._off: str | None = None if enabled else "disabled"

    @property
    def reason_off(self) -> str | None:
        """Why payloads go as plain bytes (None: they are staged)."""
        return self._off

    def _turn_off(self, why: str) -> None:
        self._off = why
        log.info("weights broadcast without shared memory: %s", why)

    def _ensure(self, size: int) -> bool:
        if self._off is not None:
            return False
        if self._provider is not None and size <= self._pool // 2:
            return True
        pool = 2 * (-(-size // MIN_BYTES) * MIN_BYTES)  # two messages, whole MiB
        try:
            st = os.statvfs(SHM_DIR)
            if st.f_bavail * st.f_frsize < pool + MARGIN:  # a tmpfs over its size SIGBUSes on the write
                self._turn_off(f"{SHM_DIR} has {st.f_bavail * st.f_frsize >> 20} MiB free, the pool needs "
                               f"{(pool + MARGIN) >> 20}")
                return False
            import zenoh.shm as zshm
            if self._provider is not None:  # bigger weights than before (never within one run): keep the old pool
                self._retired = [*self._retired[-1:], self._provider]
            self._provider, self._pool = zshm.ShmProvider.default_backend(pool), pool
        except (OSError, ImportError, AttributeError) as exc:  # no /dev/shm, a zenoh build without SHM
            self._turn_off(f"{type(exc).__name__}: {exc}")
            return False
        except Exception as exc:  # zenoh.ZError: the backend could not create the segment
            self._turn_off(f"zenoh: {exc}")
            return False
        return True

    def stage(self, data: bytes) -> Any:
        if len(data) < MIN_BYTES or not self._ensure(len(data)):
            return data
        import zenoh.shm as zshm
        try:  # GarbageCollect: reclaim buffers every receiver has dropped, then allocate; never block
            buf = self._provider.alloc(len(data), zshm.GarbageCollect())
        except Exception as exc:  # both buffers still held (a stuck receiver): this one goes over the link
            log.debug("weights SHM pool busy (%s): sending bytes", exc)
            return data
        buf[:] = data
        return buf
