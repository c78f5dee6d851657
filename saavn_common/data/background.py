"""Background RIR synthesis for lazy trees, as part of :class:`~saavn_common.data.loader.SoundSpacesData`.

A mixin so the loader stays one readable class: it needs ``lazy_rirs``, ``background_rirs``, ``root``, ``dataset``,
``_lock``, ``_ready``, ``_pool`` and ``_synthesizer()`` from the data object.
"""

from __future__ import annotations


class BackgroundRirs:
    def rir_source_ready(self, scene: str, source: int, request: bool = True) -> bool:
        """Whether every RIR from ``source`` is on disk (always true off a lazy tree); never blocks. On a miss,
        ``request`` asks the background pool (:meth:`start_rir_pool`) for that source next."""
        if not self.lazy_rirs:
            return True
        key = (scene, int(source))
        if key in self._ready:
            return True
        if self._synthesizer().batch_done(scene, int(source)):
            self._ready.add(key)
            return True
        if request and self._pool is not None:
            self._asked.add(key)
            self._pool.request(scene, int(source))
        return False

    def start_rir_pool(self, warm: list[tuple[str, int]] = ()) -> None:
        """Start (once) the background process that fills this lazy tree, working through ``warm`` between
        requests; later calls add their warm-up order. A no-op unless :attr:`background_rirs`."""
        if not self.background_rirs:
            return
        from .generate.lazy import SynthesisPool

        with self._lock:
            if self._pool is None:
                self._pool = SynthesisPool(self.root, self.dataset, warm)
            elif warm:
                self._pool.warm(list(warm))

    def close_rir_pool(self) -> None:
        with self._lock:
            if self._pool is not None:
                self._pool.close()
                self._pool = None
