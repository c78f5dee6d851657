"""The SoundSpaces spectrogram of a binaural clip, and the reused buffers the renderer takes it in.

SoundSpaces 1.0 (soundspaces/tasks/audionav_task.py ``compute_spectrogram``: ``librosa.stft(signal, n_fft=512,
hop_length=160, win_length=400)``): per channel the magnitude of an STFT with a periodic Hann window of 400 samples
centred in the 512 frame and centred frames whose edges are padded by ``pad_mode``: ``reflect`` (DEFAULT: librosa's
default before 0.10, the librosa SoundSpaces 1.0 ran in 2020) or ``constant`` (zeros: librosa >= 0.10 and saavn
before; EnvConfig.audio.stft_pad); then a 4×4 block mean zero-padded at the edges (skimage ``block_reduce``) and
``log1p``; channels last.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.fft as sfft
from scipy.signal import get_window

N_FFT = 512
HOP = 160
WIN = 400
BLOCK = 4
N_BINS = N_FFT // 2 + 1  # 257
STFT_GROUP_BYTES = 2 << 20  # working set of one batched STFT call (see SpectrogramWorkspace.spectrogram)

# Periodic Hann of 400 samples centred in a 512 frame (librosa pads the window to n_fft this way).
_WIN_PAD = np.zeros(N_FFT, np.float32)
_WIN_PAD[(N_FFT - WIN) // 2: (N_FFT - WIN) // 2 + WIN] = get_window("hann", WIN, fftbins=True).astype(np.float32)


def num_frames(n_samples: int) -> int:
    return 1 + n_samples // HOP


def spectrogram_shape(sample_rate: int) -> tuple[int, int, int]:
    """(65, 69, 2) at 44.1 kHz, (65, 26, 2) at 16 kHz: the observation of a 1 s binaural clip."""
    return (math.ceil(N_BINS / BLOCK), math.ceil(num_frames(sample_rate) / BLOCK), 2)


PAD_MODES = ("reflect", "constant")


def fill_edges(xp: np.ndarray, n: int, pad_mode: str) -> None:
    """Write the centred-frame padding of ``xp`` (..., n + 2·256) around its middle n samples, in place:
    ``reflect`` as numpy/librosa (x[256], ..., x[1] | x | x[n-2], ..., x[n-257]), ``constant`` zeros."""
    pad = N_FFT // 2
    if pad_mode == "reflect":
        xp[..., :pad] = xp[..., 2 * pad: pad: -1]
        xp[..., pad + n:] = xp[..., pad + n - 2: n - 2: -1]
    elif pad_mode == "constant":
        xp[..., :pad] = 0.0
        xp[..., pad + n:] = 0.0
    else:
        raise ValueError(f"pad_mode {pad_mode!r} is not one of {PAD_MODES}")


def stft(x: np.ndarray, work: np.ndarray | None = None, pad_mode: str = "reflect") -> np.ndarray:
    """Complex STFT of ``x`` (C, n) float32 → (C, frames, 257) complex64 (frames first for contiguous FFTs).

    ``work`` is an optional reusable (C, frames, 512) float32 buffer for the windowed frames (same result).
    """
    x = np.asarray(x, dtype=np.float32)
    pad = N_FFT // 2
    xp = np.zeros(x.shape[:-1] + (x.shape[-1] + 2 * pad,), np.float32)
    xp[..., pad: pad + x.shape[-1]] = x
    fill_edges(xp, x.shape[-1], pad_mode)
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


def spectrogram(waveform: np.ndarray, pad_mode: str = "reflect") -> np.ndarray:
    """SoundSpaces spectrogram of a (2, n) waveform: (65, ceil((1 + n//160)/4), 2) float32."""
    return block_log(magnitude(stft(waveform, pad_mode=pad_mode)))


def spectrogram_from_stft(z: np.ndarray) -> np.ndarray:
    return block_log(magnitude(z))


class SpectrogramWorkspace:
    """Reused buffers for the spectrograms of up to ``rows`` mixtures of ``sr`` samples (no fresh pages a step).

    Each row's mixture is written into :attr:`mix`, the middle of a bordered STFT input (the centred-frame
    padding: zeros, or the row's reflection written before each STFT with ``pad_mode='reflect'``), whose frames are a strided view built once; |Z| goes straight into a zero-padded block-mean buffer.
    """

    def __init__(self, sr: int, rows: int, pad_mode: str = "reflect") -> None:
        pad, nf = N_FFT // 2, num_frames(sr)
        fill_edges(np.zeros((1, sr + 2 * pad), np.float32), sr, pad_mode)  # a bad mode fails here, not mid-step
        self.sr, self.pad_mode = sr, pad_mode
        self.pad_buf = np.zeros((rows, 2, sr + 2 * pad), np.float32)
        self.mix = tuple(self.pad_buf[r, :, pad: pad + sr] for r in range(rows))  # (2, sr): each row's mixture
        self.frames = np.lib.stride_tricks.sliding_window_view(self.pad_buf, N_FFT, axis=-1)[..., ::HOP, :]
        self.frame_buf = np.empty((rows, 2, nf, N_FFT), np.float32)
        self.bl_buf = np.zeros((rows, 2, -(-nf // BLOCK) * BLOCK, -(-N_BINS // BLOCK) * BLOCK), np.float32)
        self.tmp = np.empty((2, sr), np.float32)  # scratch for one scaled source

    def spectrogram_row(self, r: int = 0) -> np.ndarray:
        """(65, T, 2) spectrogram of row ``r``'s mixture: both channels in one windowing / rfft / |·| call."""
        if self.pad_mode != "constant":
            fill_edges(self.pad_buf[r], self.sr, self.pad_mode)
        np.multiply(self.frames[r], _WIN_PAD, out=self.frame_buf[r])
        z = sfft.rfft(self.frame_buf[r], axis=-1, workers=1, overwrite_x=True)
        np.abs(z, out=self.bl_buf[r, :, :z.shape[1], :N_BINS])
        return block_log(None, self.bl_buf[r])

    def spectrogram(self, k: int) -> np.ndarray:
        """(k, 65, T, 2) spectrograms of the first ``k`` rows, bit-identical to :meth:`spectrogram_row` row by row.

        STFT magnitudes in groups of channel rows whose frames + spectra stay within STFT_GROUP_BYTES (the core's
        L2: at 44.1 kHz one channel is 1.1 MB, and larger calls ran slower), then one block mean.
        """
        nf, rows2 = self.frames.shape[2], 2 * k
        if self.pad_mode != "constant":
            fill_edges(self.pad_buf[:k], self.sr, self.pad_mode)
        fr, fb = self.frames[:k].reshape(rows2, nf, N_FFT), self.frame_buf[:k].reshape(rows2, nf, N_FFT)
        mag = self.bl_buf[:k].reshape(rows2, self.bl_buf.shape[2], self.bl_buf.shape[3])
        g = max(1, STFT_GROUP_BYTES // (nf * (N_FFT * 4 + N_BINS * 8)))
        for j in range(0, rows2, g):
            np.multiply(fr[j: j + g], _WIN_PAD, out=fb[j: j + g])
            z = sfft.rfft(fb[j: j + g], axis=-1, workers=1, overwrite_x=True)
            np.abs(z, out=mag[j: j + g, :nf, :N_BINS])
        return block_log(None, self.bl_buf[:k])
