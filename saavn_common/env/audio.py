"""Binaural audio for one step: convolution with RIRs, mixing of sources, and the SoundSpaces spectrogram.

The spectrogram follows SoundSpaces 1.0 (librosa semantics): per channel the magnitude of an STFT with n_fft 512,
hop 160, a periodic Hann window of 400 samples centred in the 512 frame, centred frames with constant (zero)
padding; then a 4×4 block mean zero-padded at the edges (as skimage ``block_reduce``) and ``log1p``; channels last.

Sources are mixed linearly — in the waveform domain or, equivalently, on complex STFTs — never on magnitudes.
What makes a step cheap (see :class:`AudioRenderer`): the STFT is linear, so the observation is
``|Z_goal + Σ α_i Z_i|`` with ``Z = STFT(conv(sound, rir)[:sr])`` cached per (scene, source node, receiver node,
azimuth, sound) in a byte-bounded LRU.  A recurring source costs a complex multiply-add; a fresh one costs one
irfft (``conv`` as ``irfft(rfft(sound)·rfft(rir))`` from cached spectra) plus one STFT.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.fft as sfft
from scipy.signal import get_window

from ..cache import ByteLRU

N_FFT = 512
HOP = 160
WIN = 400
BLOCK = 4
N_BINS = N_FFT // 2 + 1  # 257

# Periodic Hann of 400 samples centred in a 512 frame (librosa pads the window to n_fft this way).
_WIN_PAD = np.zeros(N_FFT, np.float32)
_WIN_PAD[(N_FFT - WIN) // 2: (N_FFT - WIN) // 2 + WIN] = get_window("hann", WIN, fftbins=True).astype(np.float32)


def num_frames(n_samples: int) -> int:
    return 1 + n_samples // HOP


def spectrogram_shape(sample_rate: int) -> tuple[int, int, int]:
    """(65, 69, 2) at 44.1 kHz, (65, 26, 2) at 16 kHz: the observation of a 1 s binaural clip."""
    return (math.ceil(N_BINS / BLOCK), math.ceil(num_frames(sample_rate) / BLOCK), 2)


def stft(x: np.ndarray) -> np.ndarray:
    """Complex STFT of ``x`` (C, n) float32 → (C, frames, 257) complex64 (frames first for contiguous FFTs)."""
    x = np.asarray(x, dtype=np.float32)
    pad = N_FFT // 2
    xp = np.zeros(x.shape[:-1] + (x.shape[-1] + 2 * pad,), np.float32)
    xp[..., pad: pad + x.shape[-1]] = x
    frames = np.lib.stride_tricks.sliding_window_view(xp, N_FFT, axis=-1)[..., ::HOP, :]
    return sfft.rfft(frames * _WIN_PAD, axis=-1, workers=1)


def block_log(mag: np.ndarray) -> np.ndarray:
    """(C, frames, 257) magnitudes → (65, ceil(frames/4), C) float32: zero-padded 4×4 block mean, then log1p."""
    c, f, b = mag.shape
    fb, bb = -(-f // BLOCK), -(-b // BLOCK)
    padded = np.zeros((c, fb * BLOCK, bb * BLOCK), np.float32)
    padded[:, :f, :b] = mag
    # strided adds instead of reshape().sum(): ~10x faster on these small arrays, same zero-padded mean
    s = padded[:, 0::4] + padded[:, 1::4]
    s += padded[:, 2::4]
    s += padded[:, 3::4]
    o = s[:, :, 0::4] + s[:, :, 1::4]
    o += s[:, :, 2::4]
    o += s[:, :, 3::4]
    o *= np.float32(1.0 / (BLOCK * BLOCK))
    np.log1p(o, out=o)
    return o.transpose(2, 1, 0).copy()


def magnitude(z: np.ndarray) -> np.ndarray:
    return np.abs(z)


def spectrogram(waveform: np.ndarray) -> np.ndarray:
    """SoundSpaces spectrogram of a (2, n) waveform: (65, ceil((1 + n//160)/4), 2) float32."""
    return block_log(magnitude(stft(waveform)))


def spectrogram_from_stft(z: np.ndarray) -> np.ndarray:
    return block_log(magnitude(z))


def convolve_truncated(sound: np.ndarray, rir: np.ndarray, n_out: int) -> np.ndarray:
    """Reference ``fftconvolve(sound, rir[:, ch])[:n_out]`` per channel → (2, n_out) float32 (SoundSpaces' step)."""
    from scipy.signal import fftconvolve

    out = np.zeros((rir.shape[1], n_out), np.float32)
    for ch in range(rir.shape[1]):
        y = fftconvolve(sound.astype(np.float64), rir[:, ch].astype(np.float64))[:n_out]
        out[ch, : len(y)] = y
    return out


@dataclass(frozen=True)
class Source:
    """One emitter heard at one pose: sound ``sound`` at node ``source`` heard at ``receiver`` facing ``azimuth``."""

    scene: str
    source: int
    receiver: int
    azimuth: int
    sound: int
    gain: float = 1.0

    @property
    def key(self) -> tuple:
        return (self.scene, self.source, self.receiver, self.azimuth, self.sound)


class AudioRenderer:
    """Renders mixed binaural spectrograms with cached RIR/sound spectra and complex STFTs (one byte bound).

    ``scenes`` maps a scene name to an object with ``rir(receiver, source, azimuth) -> (T, 2)``; ``sounds`` has
    ``waveform(index, sr) -> (sr,)``.  One renderer can be shared by many environments of a process.
    """

    def __init__(self, scenes, sounds, sample_rate: int, cache_bytes: int = 256 << 20) -> None:
        self._scenes = scenes
        self._sounds = sounds
        self.sr = int(sample_rate)
        self.shape = spectrogram_shape(self.sr)
        # Separate budgets, so a churning random attacker cannot evict the goal's STFTs or the RIR spectra.
        self.stft_cache: ByteLRU = ByteLRU(int(cache_bytes * 0.55))
        self.rir_cache: ByteLRU = ByteLRU(int(cache_bytes * 0.40))
        self.sound_cache: ByteLRU = ByteLRU(int(cache_bytes * 0.05))
        # Admission filter for STFTs: a key is stored the second time it is asked for within a window of recent
        # keys, so one-off sources (a random attacker's fresh pose/category) do not flush recurring ones.
        self._seen: OrderedDict[tuple, None] = OrderedDict()
        self._seen_max = 1 << 14
        self.stats = {"hits": 0, "misses": 0}

    @property
    def cache_bytes(self) -> int:
        return self.stft_cache.nbytes + self.rir_cache.nbytes + self.sound_cache.nbytes

    @property
    def cache_bound(self) -> int:
        return self.stft_cache.max_bytes + self.rir_cache.max_bytes + self.sound_cache.max_bytes

    def _admit(self, key: tuple) -> bool:
        if key in self._seen:
            del self._seen[key]
            return True
        self._seen[key] = None
        if len(self._seen) > self._seen_max:
            self._seen.popitem(last=False)
        return False

    # --- per-source pieces --------------------------------------------------------------------------------------
    def _rir_spectrum(self, scene: str, receiver: int, source: int, azimuth: int) -> tuple[np.ndarray, int] | None:
        """rfft of the RIR (truncated to sr: later taps cannot reach the first second) at a fast length."""
        key = (scene, receiver, source, azimuth)
        hit = self.rir_cache.get(key)
        if hit is not None:
            return hit if hit[1] > 0 else None
        rir = np.asarray(self._scenes(scene).rir(receiver, source, azimuth), dtype=np.float32)[: self.sr]
        if rir.size == 0 or not np.any(rir):
            self.rir_cache.put(key, (np.zeros(0, np.complex64), 0))  # silent RIR: remembered, costs nothing later
            return None
        n = sfft.next_fast_len(self.sr + rir.shape[0] - 1, real=True)
        spec = sfft.rfft(rir.T, n=n, axis=-1, workers=1)
        self.rir_cache.put(key, (spec, n))
        return spec, n

    def _sound_spectrum(self, sound: int, n: int) -> np.ndarray:
        key = (sound, n)
        hit = self.sound_cache.get(key)
        if hit is None:
            hit = sfft.rfft(self._sounds.waveform(int(sound), self.sr), n=n, workers=1)
            self.sound_cache.put(key, hit)
        return hit

    def waveform(self, src: Source) -> np.ndarray | None:
        """``conv(sound, rir)[:sr]`` (2, sr) float32 at unit gain, or None when the RIR is silence."""
        h = self._rir_spectrum(src.scene, src.receiver, src.source, src.azimuth)
        if h is None:
            return None
        spec, n = h
        y = sfft.irfft(spec * self._sound_spectrum(src.sound, n), n=n, axis=-1, workers=1)[:, : self.sr]
        return np.ascontiguousarray(y, dtype=np.float32)

    def complex_stft(self, src: Source) -> np.ndarray | None:
        """Complex STFT (2, frames, 257) complex64 of :meth:`waveform` at unit gain (cached), None for silence."""
        key = src.key
        hit = self.stft_cache.get(key)
        if hit is not None:
            self.stats["hits"] += 1
            return hit if hit.size else None
        self.stats["misses"] += 1
        y = self.waveform(src)
        z = _SILENT if y is None else stft(y)
        z.setflags(write=False)
        if y is None or self._admit(key):
            self.stft_cache.put(key, z)
        return None if y is None else z

    # --- the mixture --------------------------------------------------------------------------------------------
    def mixed_stft(self, sources: Sequence[Source]) -> np.ndarray:
        """Complex STFT of the mixture Σ gain·conv(sound, rir): (2, frames, 257) complex64."""
        items = [(s.gain, z) for s in sources if s.gain != 0.0 and (z := self.complex_stft(s)) is not None]
        if not items:
            return np.zeros((2, num_frames(self.sr), N_BINS), np.complex64)
        return _mix(items)

    def render(self, sources: Sequence[Source]) -> np.ndarray:
        """Spectrogram (65, T, 2) float32 of the mixture of ``sources``: ``|Σ gain·Z|`` on complex STFTs.

        Zero-gain sources are skipped, so an α=0 attacker leaves the clean observation bit for bit.  The result
        depends only on the sources, never on what the cache holds (a hit returns exactly what a miss computes).
        """
        items = [(s.gain, z) for s in sources if s.gain != 0.0 and (z := self.complex_stft(s)) is not None]
        if not items:
            return np.zeros(self.shape, np.float32)
        return spectrogram_from_stft(_mix(items))


_SILENT = np.zeros(0, np.float32)


def _mix(items: list[tuple[float, np.ndarray]]) -> np.ndarray:
    """Σ gain·x over same-shaped arrays (a lone unit-gain item is returned as is, bit for bit)."""
    if len(items) == 1 and items[0][0] == 1.0:
        return items[0][1]
    dt = items[0][1].dtype.type
    out = items[0][1] * dt(items[0][0])
    for g, x in items[1:]:
        out += dt(g) * x
    return out
