"""What each source sounds like at the receiver: ``conv(sound, rir)[:sr]`` at unit gain, behind byte-bounded caches.

Three caches with separate budgets (heard waveforms, RIR spectra, sound-segment spectra), so a churning random
attacker cannot evict the goal's waveforms or the RIR spectra; an admission filter keeps one-off sources out of
the waveform cache.  Every result depends only on the source, never on what the caches hold.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import TYPE_CHECKING, Sequence

import numpy as np
import scipy.fft as sfft

from ..cache import ByteLRU
from .convolution import linear_output, rir_spectrum, segment_spectra

if TYPE_CHECKING:
    from .audio import Source

_SILENT = np.zeros(0, np.float32)
_SILENT_C = np.zeros(0, np.complex64)


class _Pending:
    """A source not in the waveform cache: its spectra now, its waveform once convolved (``keep``: cache it then)."""

    __slots__ = ("spec", "plan", "sound", "keep", "y")

    def __init__(self, spec: np.ndarray, plan: tuple[int, int, int], sound: np.ndarray) -> None:
        self.spec, self.plan, self.sound = spec, plan, sound
        self.keep = False
        self.y: np.ndarray | None = None


class HeardWaveforms:
    """Heard waveforms (2, sr) float32 of sources, convolved by overlap-save from cached RIR / sound spectra.

    ``scenes`` maps a scene name to an object with ``rir(receiver, source, azimuth) -> (T, 2)``; ``sounds`` has
    ``waveform(index, sr) -> (sr,)``; ``rir_index`` is a RirSpectraIndex or None (RIR spectra as memory-mapped
    views, rir_index.py).
    """

    def __init__(self, scenes, sounds, sr: int, cache_bytes: int, rir_index=None, amplitude: str = "pcm",
                 resample: str = "fft") -> None:
        self._scenes = scenes
        self._sounds = sounds
        self.clip_kw = {"amplitude": amplitude, "resample": resample}  # SoundBank.waveform's clip scale/resampler
        self.sr = sr
        self.rir_index = rir_index
        # The sound share holds a 102-clip bank's segment spectra at 44.1 kHz (~0.3 MB a clip per plan, RIR
        # lengths give ~3 plans): at 5 % it thrashed (hit rate 0.5) and each miss is another RIR-sized rfft,
        # while the wave share's hit rate (the goal's poses) stayed the same from 60 % down to 20 %.  With an
        # index the RIR spectra live in the page cache, so their share goes to the sounds (all plans fit).
        shares = (0.45, 0.40, 0.15) if rir_index is None else (0.50, 0.10, 0.40)
        self.wave_cache: ByteLRU = ByteLRU(int(cache_bytes * shares[0]))
        self.rir_cache: ByteLRU = ByteLRU(int(cache_bytes * shares[1]))
        self.sound_cache: ByteLRU = ByteLRU(int(cache_bytes * shares[2]))
        # Admission filter for waveforms: a key is stored the second time it is asked for within a window of
        # recent keys, so one-off sources (a random attacker's fresh pose/category) do not flush recurring ones.
        self._seen: OrderedDict[tuple, None] = OrderedDict()
        self._seen_max = 1 << 15
        self.stats = {"hits": 0, "misses": 0}

    @property
    def cache_bytes(self) -> int:
        return self.wave_cache.nbytes + self.rir_cache.nbytes + self.sound_cache.nbytes

    @property
    def cache_bound(self) -> int:
        return self.wave_cache.max_bytes + self.rir_cache.max_bytes + self.sound_cache.max_bytes

    def _admit(self, key: tuple) -> bool:
        if key in self._seen:
            del self._seen[key]
            return True
        self._seen[key] = None
        if len(self._seen) > self._seen_max:
            self._seen.popitem(last=False)
        return False

    # --- spectra ------------------------------------------------------------------------------------------------
    def rir_spectrum(self, scene: str, receiver: int, source: int, azimuth: int) -> tuple[np.ndarray, tuple] | None:
        """rfft of the RIR (truncated to sr: later taps cannot reach the first second) at its block plan's length."""
        key = (scene, receiver, source, azimuth)
        hit = self.rir_cache.get(key)
        if hit is not None:
            return hit if hit[1] else None
        idx = self.rir_index
        if idx is not None:
            got = idx.lookup(scene, self._scenes(scene), receiver, source, azimuth)
            if got is not None:  # a view into the mapped file: the page cache holds it, not our budget
                return got if isinstance(got, tuple) else None
        rir = np.asarray(self._scenes(scene).rir(receiver, source, azimuth), dtype=np.float32)[: self.sr]
        h = rir_spectrum(rir, self.sr)
        if idx is not None:
            idx.store(scene, self._scenes(scene), receiver, source, azimuth, rir.shape[0], None if h is None else h[0])
        self.rir_cache.put(key, h if h is not None else (_SILENT_C, ()))  # silence is remembered, costs nothing
        return h

    def sound_spectrum(self, sound: int, plan: tuple) -> np.ndarray:
        """(B, N//2+1) spectra of the sound's overlap-save segments for ``plan`` = (B, M, N)."""
        key = (sound, plan)
        hit = self.sound_cache.get(key)
        if hit is None:
            w = np.asarray(self._sounds.waveform(int(sound), self.sr, **self.clip_kw), dtype=np.float32)[: self.sr]
            hit = segment_spectra(w, plan)
            self.sound_cache.put(key, hit)
        return hit

    # --- waveforms ----------------------------------------------------------------------------------------------
    def _lookup(self, src: Source, fresh: dict) -> np.ndarray | _Pending | None:
        """The cached waveform, or the pending entry of a source first heard now (shared through ``fresh`` by the
        sources of one batch), or None when the RIR is silence."""
        key = src.key
        y = self.wave_cache.get(key)
        if y is not None:
            self.stats["hits"] += 1
            return y if y.size else None
        self.stats["misses"] += 1
        p = fresh.get(key)
        if p is None:
            h = self.rir_spectrum(src.scene, src.receiver, src.source, src.azimuth)
            if h is None:
                self.wave_cache.put(key, _SILENT)
                return None
            p = fresh[key] = _Pending(h[0], h[1], self.sound_spectrum(src.sound, h[1]))
        p.keep = p.keep or src.recurring or self._admit(key)
        return p

    def waveform(self, src: Source) -> np.ndarray | None:
        """``conv(sound, rir)[:sr]`` (2, sr) float32 at unit gain (cached), or None when the RIR is silence."""
        p = self._lookup(src, {})
        if not isinstance(p, _Pending):
            return p
        prod = p.spec[:, None, :] * p.sound  # (2, B, K)
        p.y = linear_output(sfft.irfft(prod, n=p.plan[2], axis=-1, workers=1, overwrite_x=True), p.plan, self.sr)
        if p.keep:
            self.wave_cache.put(src.key, p.y)
        return p.y

    def _convolve(self, fresh: dict) -> None:
        """Every pending source's waveform: one irfft per overlap-save plan for all of them."""
        groups: dict[tuple, list[_Pending]] = {}
        for p in fresh.values():
            groups.setdefault(p.plan, []).append(p)
        for (b, m, n), ps in groups.items():
            prod = np.empty((len(ps), 2, b, n // 2 + 1), np.complex64)
            for j, p in enumerate(ps):
                np.multiply(p.spec[:, None, :], p.sound, out=prod[j])
            full = sfft.irfft(prod, n=n, axis=-1, workers=1, overwrite_x=True)
            for j, p in enumerate(ps):
                p.y = linear_output(full[j], (b, m, n), self.sr)

    def gained_rows(self, rows: Sequence[Sequence[Source]]) -> list[list[tuple[float, np.ndarray]]]:
        """Per row, (gain, waveform) of its audible sources with non-zero gain, in order; the sources not cached
        yet are convolved together (same waveforms as :meth:`waveform`, fewer, larger calls)."""
        fresh: dict[tuple, _Pending] = {}
        looked = [[(s.gain, y) for s in sources if s.gain != 0.0 and (y := self._lookup(s, fresh)) is not None]
                  for sources in rows]
        self._convolve(fresh)
        for key, p in fresh.items():
            if p.keep:
                self.wave_cache.put(key, p.y)
        return [[(g, y.y if isinstance(y, _Pending) else y) for g, y in items] for items in looked]
