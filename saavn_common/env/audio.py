"""Binaural audio for one step: the mixture of a step's sources and its SoundSpaces spectrogram.

The pieces live in their own modules: the spectrogram (STFT, 4×4 block mean, log1p) in spectrogram.py, the
overlap-save convolution in convolution.py, the cached heard waveform of each source in heard.py; the names are
re-exported here.

Sources are mixed linearly — in the waveform domain or, equivalently, on complex STFTs — never on magnitudes.
What makes a step cheap (see :class:`AudioRenderer`): each source's heard waveform ``conv(sound, rir)[:sr]`` is
cached per (scene, source node, receiver node, azimuth, sound) in a byte-bounded LRU, so a step costs the floor —
one STFT magnitude of the mixture ``Σ α_i y_i`` — plus, for a source not heard before, one rfft of its RIR and a
few short irffts (``conv`` by overlap-save in B blocks at a fast FFT length, see :func:`conv_plan`, from cached
sound-segment spectra).  By linearity this equals mixing complex STFTs,
``|Z_goal + Σ α_i Z_i|``; the waveform is cached rather than the complex STFT because at 44.1 kHz it is 3.2× smaller
(353 KB vs 1.13 MB), so three times as many sources stay cached, and the mixture's STFT is needed anyway whenever
any source is fresh (a random attacker changes position or category nearly every step).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .config import AudioConfig
from .convolution import _smooth_len, conv_plan, convolve_truncated, rir_spectrum
from .heard import HeardWaveforms
from .spectrogram import (_WIN_PAD, BLOCK, HOP, N_BINS, N_FFT, STFT_GROUP_BYTES, WIN, SpectrogramWorkspace,
                          block_log, magnitude, num_frames, spectrogram, spectrogram_from_stft, spectrogram_shape, stft)

# the spectrogram and convolution names stay importable from here (reference.py and rir_index.py import them so)
__all__ = ["AudioRenderer", "Source", "mix_into", "RENDER_BATCH_BYTES",
           "N_FFT", "HOP", "WIN", "BLOCK", "N_BINS", "STFT_GROUP_BYTES", "_WIN_PAD", "num_frames", "spectrogram_shape",
           "stft", "block_log", "magnitude", "spectrogram", "spectrogram_from_stft",
           "convolve_truncated", "rir_spectrum", "conv_plan", "_smooth_len"]

RENDER_BATCH_BYTES = 4 << 20  # cap on the rows of one batched render pass (see AudioRenderer.__init__)


@dataclass(frozen=True)
class Source:
    """One emitter heard at one pose: sound ``sound`` at node ``source`` heard at ``receiver`` facing ``azimuth``."""

    scene: str
    source: int
    receiver: int
    azimuth: int
    sound: int
    gain: float = 1.0
    recurring: bool = False  # known to recur (the goal): cache its STFT at once, skipping the admission filter

    @property
    def key(self) -> tuple:
        return (self.scene, self.source, self.receiver, self.azimuth, self.sound)


class AudioRenderer:
    """Renders mixed binaural spectrograms from the cached heard waveforms of the sources (one byte bound).

    ``scenes`` maps a scene name to an object with ``rir(receiver, source, azimuth) -> (T, 2)``; ``sounds`` has
    ``waveform(index, sr) -> (sr,)``.  One renderer can be shared by the environments of a process (not threads).
    """

    def __init__(self, scenes, sounds, sample_rate: int, cache_bytes: int = 256 << 20, rir_index=None,
                 batch_max: int = 4, audio: AudioConfig | None = None) -> None:
        self.sr = int(sample_rate)
        self.shape = spectrogram_shape(self.sr)
        self.audio = audio or AudioConfig()  # clip amplitude, resampler, STFT padding (SoundSpaces 1.0 defaults)
        self.pad_mode = self.audio.stft_pad
        self.heard = HeardWaveforms(scenes, sounds, self.sr, cache_bytes, rir_index, self.audio.amplitude,
                                    self.audio.resample)
        # rows per batched pass, capped so their frames + spectra stay near L2 size: at 16 kHz (0.8 MB a row) 4
        # envs in one pass ran 10-25 % faster per env; at 44.1 kHz (2.3 MB a row) any batching ran slower
        row_bytes = 2 * num_frames(self.sr) * (N_FFT * 4 + N_BINS * 8)
        self.batch_max = max(1, min(int(batch_max), RENDER_BATCH_BYTES // row_bytes))
        self._one = SpectrogramWorkspace(self.sr, 1, self.pad_mode)  # reused buffers of render / mixed_waveform
        self._batch: SpectrogramWorkspace | None = None  # buffers of render_batch, made on first use

    @property
    def rir_index(self):
        """RirSpectraIndex or None: RIR spectra as memory-mapped views (rir_index.py)."""
        return self.heard.rir_index

    @property
    def stats(self) -> dict[str, int]:
        """Waveform cache ``hits`` / ``misses`` (counted per audible source asked for)."""
        return self.heard.stats

    @property
    def cache_bytes(self) -> int:
        return self.heard.cache_bytes

    @property
    def cache_bound(self) -> int:
        return self.heard.cache_bound

    # --- per source ---------------------------------------------------------------------------------------------
    def waveform(self, src: Source) -> np.ndarray | None:
        """``conv(sound, rir)[:sr]`` (2, sr) float32 at unit gain (cached), or None when the RIR is silence."""
        return self.heard.waveform(src)

    def complex_stft(self, src: Source) -> np.ndarray | None:
        """Complex STFT (2, frames, 257) complex64 of one source at unit gain, None for silence."""
        y = self.waveform(src)
        return None if y is None else stft(y, pad_mode=self.pad_mode)

    # --- the mixture --------------------------------------------------------------------------------------------
    def mixed_waveform(self, sources: Sequence[Source]) -> np.ndarray | None:
        """Σ gain·conv(sound, rir)[:sr] over the sources with non-zero gain (None when all are silent/muted).

        A lone unit-gain source is returned as is, so an α=0 attacker leaves the clean observation bit for bit.
        The result depends only on the sources, never on what the cache holds.
        """
        items = [(s.gain, y) for s in sources if s.gain != 0.0 and (y := self.waveform(s)) is not None]
        if not items:
            return None
        if len(items) == 1 and items[0][0] == 1.0:
            return items[0][1]
        return mix_into(self._one.mix[0], items, self._one.tmp)

    def mixed_stft(self, sources: Sequence[Source]) -> np.ndarray:
        """Complex STFT of the mixture: (2, frames, 257) complex64 (= Σ gain·Z_i up to float rounding)."""
        y = self.mixed_waveform(sources)
        if y is None:
            return np.zeros((2, num_frames(self.sr), N_BINS), np.complex64)
        return stft(y, pad_mode=self.pad_mode)

    def render(self, sources: Sequence[Source]) -> np.ndarray:
        """Spectrogram (65, T, 2) float32 of the mixture of ``sources`` (one STFT magnitude per step)."""
        y = self.mixed_waveform(sources)
        if y is None:
            return np.zeros(self.shape, np.float32)
        acc = self._one.mix[0]
        if y is not acc:
            np.copyto(acc, y)  # into the bordered STFT input (its padding is written by spectrogram_row)
        return self._one.spectrogram_row(0)

    # --- several mixtures at once (a VectorEnv step) ---------------------------------------------------------------
    def render_batch(self, batch: Sequence[Sequence[Source]], out: np.ndarray) -> None:
        """Spectrograms of ``len(batch)`` mixtures into ``out`` (len(batch), 65, T, 2), bit-identical to
        :meth:`render` row by row: per chunk of ``batch_max`` rows, one irfft per overlap-save plan for all fresh
        sources and one windowing / rfft / |·| / block mean over all rows (fewer, larger calls; buffers reused)."""
        if self._batch is None:
            self._batch = SpectrogramWorkspace(self.sr, self.batch_max, self.pad_mode)
        ws = self._batch
        for i in range(0, len(batch), self.batch_max):
            rows = self.heard.gained_rows(batch[i: i + self.batch_max])
            for r, items in enumerate(rows):  # the mixtures, straight into the bordered STFT input
                acc = ws.mix[r]
                if not items:
                    acc[...] = 0.0  # silence: every later step maps zeros to zeros, so the row comes out 0
                elif len(items) == 1 and items[0][0] == 1.0:
                    np.copyto(acc, items[0][1])
                else:
                    mix_into(acc, items, ws.tmp)
            out[i: i + self.batch_max] = ws.spectrogram(len(rows))


def mix_into(acc: np.ndarray, items: Sequence[tuple[float, np.ndarray]], tmp: np.ndarray) -> np.ndarray:
    """``acc`` ← Σ gain·y over ``items`` = [(gain, y (2, sr)), ...] in order, in float32 (``tmp``: scratch)."""
    np.multiply(items[0][1], np.float32(items[0][0]), out=acc)
    for g, y in items[1:]:
        np.multiply(y, np.float32(g), out=tmp)
        acc += tmp
    return acc
