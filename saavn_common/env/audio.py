"""Binaural audio for one step: convolution with RIRs, mixing of sources, and the SoundSpaces spectrogram.

The spectrogram follows SoundSpaces 1.0 (librosa semantics): per channel the magnitude of an STFT with n_fft 512,
hop 160, a periodic Hann window of 400 samples centred in the 512 frame, centred frames with constant (zero)
padding; then a 4×4 block mean zero-padded at the edges (as skimage ``block_reduce``) and ``log1p``; channels last.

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

import math
from collections import OrderedDict
from dataclasses import dataclass
from functools import lru_cache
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
RENDER_BATCH_BYTES = 4 << 20  # cap on the rows of one batched render pass (see AudioRenderer.__init__)
STFT_GROUP_BYTES = 2 << 20  # working set of one batched STFT call (see AudioRenderer._render_chunk)

# Periodic Hann of 400 samples centred in a 512 frame (librosa pads the window to n_fft this way).
_WIN_PAD = np.zeros(N_FFT, np.float32)
_WIN_PAD[(N_FFT - WIN) // 2: (N_FFT - WIN) // 2 + WIN] = get_window("hann", WIN, fftbins=True).astype(np.float32)


def num_frames(n_samples: int) -> int:
    return 1 + n_samples // HOP


def spectrogram_shape(sample_rate: int) -> tuple[int, int, int]:
    """(65, 69, 2) at 44.1 kHz, (65, 26, 2) at 16 kHz: the observation of a 1 s binaural clip."""
    return (math.ceil(N_BINS / BLOCK), math.ceil(num_frames(sample_rate) / BLOCK), 2)


def stft(x: np.ndarray, work: np.ndarray | None = None) -> np.ndarray:
    """Complex STFT of ``x`` (C, n) float32 → (C, frames, 257) complex64 (frames first for contiguous FFTs).

    ``work`` is an optional reusable (C, frames, 512) float32 buffer for the windowed frames (same result).
    """
    x = np.asarray(x, dtype=np.float32)
    pad = N_FFT // 2
    xp = np.zeros(x.shape[:-1] + (x.shape[-1] + 2 * pad,), np.float32)
    xp[..., pad: pad + x.shape[-1]] = x
    frames = np.lib.stride_tricks.sliding_window_view(xp, N_FFT, axis=-1)[..., ::HOP, :]
    if work is None or work.shape != frames.shape:
        return sfft.rfft(frames * _WIN_PAD, axis=-1, workers=1)
    np.multiply(frames, _WIN_PAD, out=work)
    return sfft.rfft(work, axis=-1, workers=1, overwrite_x=True)


def block_log(mag: np.ndarray, padded: np.ndarray | None = None) -> np.ndarray:
    """(C, frames, 257) magnitudes → (65, ceil(frames/4), C) float32: zero-padded 4×4 block mean, then log1p.

    ``padded`` is an optional (..., C, 4·⌈frames/4⌉, 260) float32 buffer that already holds ``mag`` in its corner and
    zeros elsewhere (the renderer writes |Z| straight into it); then ``mag`` may be None and leading batch axes give
    a (..., 65, T, C) result (the same arithmetic per row).
    """
    if padded is None:
        c, f, b = mag.shape
        fb, bb = -(-f // BLOCK), -(-b // BLOCK)
        padded = np.zeros((c, fb * BLOCK, bb * BLOCK), np.float32)
        padded[:, :f, :b] = mag
    # strided adds instead of reshape().sum(): ~10x faster on these small arrays, same zero-padded mean
    s = padded[..., 0::4, :] + padded[..., 1::4, :]
    s += padded[..., 2::4, :]
    s += padded[..., 3::4, :]
    o = s[..., 0::4] + s[..., 1::4]
    o += s[..., 2::4]
    o += s[..., 3::4]
    o *= np.float32(1.0 / (BLOCK * BLOCK))
    np.log1p(o, out=o)
    return np.swapaxes(o, -1, -3).copy()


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
    recurring: bool = False  # known to recur (the goal): cache its STFT at once, skipping the admission filter

    @property
    def key(self) -> tuple:
        return (self.scene, self.source, self.receiver, self.azimuth, self.sound)


class AudioRenderer:
    """Renders mixed binaural spectrograms from cached RIR/sound spectra and heard waveforms (one byte bound).

    ``scenes`` maps a scene name to an object with ``rir(receiver, source, azimuth) -> (T, 2)``; ``sounds`` has
    ``waveform(index, sr) -> (sr,)``.  One renderer can be shared by the environments of a process (not threads).
    """

    def __init__(self, scenes, sounds, sample_rate: int, cache_bytes: int = 256 << 20, rir_index=None,
                 batch_max: int = 4) -> None:
        self._scenes = scenes
        self._sounds = sounds
        self.sr = int(sample_rate)
        self.shape = spectrogram_shape(self.sr)
        self.rir_index = rir_index  # RirSpectraIndex or None: RIR spectra as memory-mapped views (rir_index.py)
        # Separate budgets, so a churning random attacker cannot evict the goal's waveforms or the RIR spectra.
        # The sound share holds a 102-clip bank's segment spectra at 44.1 kHz (~0.3 MB a clip per plan, RIR
        # lengths give ~3 plans): at 5 % it thrashed (hit rate 0.5) and each miss is another RIR-sized rfft,
        # while the wave share's hit rate (the goal's poses) stayed the same from 60 % down to 20 %.  With an
        # index the RIR spectra live in the page cache, so their share goes to the sounds (all plans fit).
        shares = (0.45, 0.40, 0.15) if rir_index is None else (0.50, 0.10, 0.40)
        self.wave_cache: ByteLRU = ByteLRU(int(cache_bytes * shares[0]))
        self.rir_cache: ByteLRU = ByteLRU(int(cache_bytes * shares[1]))
        self.sound_cache: ByteLRU = ByteLRU(int(cache_bytes * shares[2]))
        # rows per batched pass, capped so their frames + spectra stay near L2 size: at 16 kHz (0.8 MB a row) 4
        # envs in one pass ran 10-25 % faster per env; at 44.1 kHz (2.3 MB a row) any batching ran slower
        row_bytes = 2 * num_frames(self.sr) * (N_FFT * 4 + N_BINS * 8)
        self.batch_max = max(1, min(int(batch_max), RENDER_BATCH_BYTES // row_bytes))
        self._batch: tuple | None = None  # buffers of render_batch, made on first use
        # Admission filter for waveforms: a key is stored the second time it is asked for within a window of
        # recent keys, so one-off sources (a random attacker's fresh pose/category) do not flush recurring ones.
        self._seen: OrderedDict[tuple, None] = OrderedDict()
        self._seen_max = 1 << 15
        self.stats = {"hits": 0, "misses": 0}
        # reused buffers (no fresh pages every step): the mixture lives inside a zero-bordered STFT input
        pad = N_FFT // 2
        self._pad_buf = np.zeros((2, self.sr + 2 * pad), np.float32)
        self._mix_buf = self._pad_buf[:, pad: pad + self.sr]
        self._tmp_buf = np.empty((2, self.sr), np.float32)
        nf = num_frames(self.sr)
        self._frame_buf = np.empty((2, nf, N_FFT), np.float32)
        self._frames = np.lib.stride_tricks.sliding_window_view(self._pad_buf, N_FFT, axis=-1)[..., ::HOP, :]
        self._bl_buf = np.zeros((2, -(-nf // BLOCK) * BLOCK, -(-N_BINS // BLOCK) * BLOCK), np.float32)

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

    # --- per-source pieces --------------------------------------------------------------------------------------
    def _rir_spectrum(self, scene: str, receiver: int, source: int, azimuth: int) -> tuple[np.ndarray, tuple] | None:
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

    def _sound_spectrum(self, sound: int, plan: tuple) -> np.ndarray:
        """(B, N//2+1) spectra of the sound's overlap-save segments for ``plan`` = (B, M, N)."""
        key = (sound, plan)
        hit = self.sound_cache.get(key)
        if hit is None:
            b, m, n = plan
            p = n - m
            xp = np.zeros(p + b * m, np.float32)
            w = np.asarray(self._sounds.waveform(int(sound), self.sr), dtype=np.float32)[: self.sr]
            xp[p: p + w.shape[0]] = w
            segs = np.lib.stride_tricks.sliding_window_view(xp, n)[::m][:b]
            hit = sfft.rfft(segs, axis=-1, workers=1)
            self.sound_cache.put(key, hit)
        return hit

    def waveform(self, src: Source) -> np.ndarray | None:
        """``conv(sound, rir)[:sr]`` (2, sr) float32 at unit gain (cached), or None when the RIR is silence."""
        key = src.key
        hit = self.wave_cache.get(key)
        if hit is not None:
            self.stats["hits"] += 1
            return hit if hit.size else None
        self.stats["misses"] += 1
        h = self._rir_spectrum(src.scene, src.receiver, src.source, src.azimuth)
        if h is None:
            self.wave_cache.put(key, _SILENT)
            return None
        spec, (b, m, n) = h
        prod = spec[:, None, :] * self._sound_spectrum(src.sound, (b, m, n))  # (2, B, K)
        out = sfft.irfft(prod, n=n, axis=-1, workers=1, overwrite_x=True)
        # overlap-save: block i's circular outputs [n - m, n) are the linear y[i·m : (i+1)·m]
        y = np.empty((2, b, m), np.float32)
        y[...] = out[:, :, n - m:]
        y = y.reshape(2, b * m)[:, : self.sr]
        if b * m != self.sr:
            y = np.ascontiguousarray(y)
        y.setflags(write=False)
        if src.recurring or self._admit(key):
            self.wave_cache.put(key, y)
        return y

    def complex_stft(self, src: Source) -> np.ndarray | None:
        """Complex STFT (2, frames, 257) complex64 of one source at unit gain, None for silence."""
        y = self.waveform(src)
        return None if y is None else stft(y)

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
        acc, tmp = self._mix_buf, self._tmp_buf
        np.multiply(items[0][1], np.float32(items[0][0]), out=acc)
        for g, y in items[1:]:
            np.multiply(y, np.float32(g), out=tmp)
            acc += tmp
        return acc

    def mixed_stft(self, sources: Sequence[Source]) -> np.ndarray:
        """Complex STFT of the mixture: (2, frames, 257) complex64 (= Σ gain·Z_i up to float rounding)."""
        y = self.mixed_waveform(sources)
        if y is None:
            return np.zeros((2, num_frames(self.sr), N_BINS), np.complex64)
        return stft(y)

    def render(self, sources: Sequence[Source]) -> np.ndarray:
        """Spectrogram (65, T, 2) float32 of the mixture of ``sources`` (one STFT magnitude per step)."""
        y = self.mixed_waveform(sources)
        if y is None:
            return np.zeros(self.shape, np.float32)
        if y is not self._mix_buf:
            np.copyto(self._mix_buf, y)  # into the zero-bordered STFT input (the centred-frame padding)
        np.multiply(self._frames, _WIN_PAD, out=self._frame_buf)  # the view over _pad_buf is built once
        z = sfft.rfft(self._frame_buf, axis=-1, workers=1, overwrite_x=True)
        f = z.shape[1]
        np.abs(z, out=self._bl_buf[:, :f, :N_BINS])
        return block_log(None, self._bl_buf)


    # --- several mixtures at once (a VectorEnv step) ---------------------------------------------------------------
    def render_batch(self, batch: Sequence[Sequence[Source]], out: np.ndarray) -> None:
        """Spectrograms of ``len(batch)`` mixtures into ``out`` (len(batch), 65, T, 2), bit-identical to
        :meth:`render` row by row: per chunk of ``batch_max`` rows, one irfft per overlap-save plan for all fresh
        sources and one windowing / rfft / |·| / block mean over all rows (fewer, larger calls; buffers reused)."""
        for i in range(0, len(batch), self.batch_max):
            self._render_chunk(batch[i: i + self.batch_max], out[i: i + self.batch_max])

    def _batch_buffers(self):
        if self._batch is None:
            k, pad, nf = self.batch_max, N_FFT // 2, num_frames(self.sr)
            pad_buf = np.zeros((k, 2, self.sr + 2 * pad), np.float32)
            frames = np.lib.stride_tricks.sliding_window_view(pad_buf, N_FFT, axis=-1)[..., ::HOP, :]
            frame_buf = np.empty((k, 2, nf, N_FFT), np.float32)
            bl_buf = np.zeros((k, 2, -(-nf // BLOCK) * BLOCK, -(-N_BINS // BLOCK) * BLOCK), np.float32)
            self._batch = (pad_buf, frames, frame_buf, bl_buf, np.empty((2, self.sr), np.float32))
        return self._batch

    def _fresh_waveforms(self, fresh: dict) -> None:
        """Convolve the fresh sources ``{key: [spec, plan, sound spectra, keep, y]}``: one irfft per plan."""
        groups: dict[tuple, list] = {}
        for e in fresh.values():
            groups.setdefault(e[1], []).append(e)
        for (b, m, n), es in groups.items():
            prod = np.empty((len(es), 2, b, n // 2 + 1), np.complex64)
            for j, e in enumerate(es):
                np.multiply(e[0][:, None, :], e[2], out=prod[j])
            full = sfft.irfft(prod, n=n, axis=-1, workers=1, overwrite_x=True)
            for j, e in enumerate(es):
                y = np.empty((2, b, m), np.float32)
                y[...] = full[j, :, :, n - m:]  # overlap-save: the linear part of each block
                y = y.reshape(2, b * m)[:, : self.sr]
                if b * m != self.sr:
                    y = np.ascontiguousarray(y)
                y.setflags(write=False)
                e[4] = y

    def _render_chunk(self, rows: Sequence[Sequence[Source]], out: np.ndarray) -> None:
        pad_buf, frames, frame_buf, bl_buf, tmp = self._batch_buffers()
        k, pad = len(rows), N_FFT // 2
        # 1) each row's (gain, waveform | fresh entry): cache hits now, fresh sources convolved together below
        mix: list[list] = []
        fresh: dict[tuple, list] = {}
        for sources in rows:
            items = []
            for src in sources:
                if src.gain == 0.0:
                    continue
                key = src.key
                y = self.wave_cache.get(key)
                if y is not None:
                    self.stats["hits"] += 1
                    if y.size:
                        items.append((src.gain, y, None))
                    continue
                self.stats["misses"] += 1
                e = fresh.get(key)
                if e is None:
                    h = self._rir_spectrum(src.scene, src.receiver, src.source, src.azimuth)
                    if h is None:
                        self.wave_cache.put(key, _SILENT)
                        continue
                    e = fresh[key] = [h[0], h[1], self._sound_spectrum(src.sound, h[1]), False, None]
                e[3] = e[3] or src.recurring or self._admit(key)
                items.append((src.gain, None, e))
            mix.append(items)
        self._fresh_waveforms(fresh)
        for key, e in fresh.items():
            if e[3]:
                self.wave_cache.put(key, e[4])
        # 2) the mixtures, straight into the zero-bordered STFT input (same arithmetic as mixed_waveform)
        for r, items in enumerate(mix):
            acc = pad_buf[r, :, pad: pad + self.sr]
            ys = [(g, y if y is not None else e[4]) for g, y, e in items]
            if not ys:
                acc[...] = 0.0  # silence: every later step maps zeros to zeros, so the row comes out 0
            elif len(ys) == 1 and ys[0][0] == 1.0:
                np.copyto(acc, ys[0][1])
            else:
                np.multiply(ys[0][1], np.float32(ys[0][0]), out=acc)
                for g, y in ys[1:]:
                    np.multiply(y, np.float32(g), out=tmp)
                    acc += tmp
        # 3) STFT magnitudes in groups of channel rows whose frames + spectra stay within STFT_GROUP_BYTES (the
        # core's L2: at 44.1 kHz one channel is 1.1 MB, and larger calls ran slower), then one block mean
        nf, rows2 = frames.shape[2], 2 * k
        fr, fb = frames[:k].reshape(rows2, nf, N_FFT), frame_buf[:k].reshape(rows2, nf, N_FFT)
        mag = bl_buf[:k].reshape(rows2, bl_buf.shape[2], bl_buf.shape[3])
        g = max(1, STFT_GROUP_BYTES // (nf * (N_FFT * 4 + N_BINS * 8)))
        for j in range(0, rows2, g):
            np.multiply(fr[j: j + g], _WIN_PAD, out=fb[j: j + g])
            z = sfft.rfft(fb[j: j + g], axis=-1, workers=1, overwrite_x=True)
            np.abs(z, out=mag[j: j + g, :nf, :N_BINS])
        out[...] = block_log(None, bl_buf[:k])


_SILENT = np.zeros(0, np.float32)
_SILENT_C = np.zeros(0, np.complex64)


def rir_spectrum(rir: np.ndarray, sr: int) -> tuple[np.ndarray, tuple[int, int, int]] | None:
    """(rfft of a (T, 2) RIR at its plan's length N → (2, N/2+1) complex64, plan), or None for a silent RIR.

    The one place this spectrum is computed: the renderer and the on-disk index (rir_index.py) both call it, so an
    indexed spectrum is bit-identical to a computed one.
    """
    if rir.size == 0 or not np.any(rir):
        return None
    plan = conv_plan(sr, rir.shape[0])
    return sfft.rfft(rir.T, n=plan[2], axis=-1, workers=1), plan


def _smooth_len(n: int) -> int:
    """Smallest 2^k·m ≥ n with m in a few 3/5-smooth odd factors (lengths pocketfft transforms fastest)."""
    best = 1 << max(0, (n - 1).bit_length())
    for m in (3, 5, 9, 15, 25, 27, 45, 75):
        k = max(0, -(-n // m) - 1).bit_length()
        best = min(best, m << k)
    return best


@lru_cache(maxsize=1 << 14)  # one entry per distinct RIR length
def conv_plan(sr: int, rir_len: int) -> tuple[int, int, int]:
    """(B, M, N) for ``conv(sound, rir)[:sr]`` by overlap-save: B output blocks of M samples, FFTs of length N.

    One transform of the RIR plus B inverse transforms of N ≥ M + L − 1 samples; a few blocks at a fast length beat
    one long transform of ≥ sr + L − 1 (about 2× on 44.1 kHz, 0.23 s RIRs).  Chosen by a fixed cost model (not
    timed), so the plan — and every bit of the result — is the same on every machine.
    """
    best = None
    for b in range(1, 7):
        m = -(-sr // b)
        n = _smooth_len(m + rir_len - 1)
        cost = (b + 1) * n * math.log2(n)
        if best is None or cost < best[0]:
            best = (cost, b, m, n)
    return best[1], best[2], best[3]
