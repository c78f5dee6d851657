"""The observation recomputed in float64 throughout: the yardstick for the renderer's float32/complex64 path.

The renderer (audio.py) convolves by overlap-save and takes the STFT in float32/complex64 with ``scipy.fft`` (half
the memory traffic of numpy.fft's float64). This module does the same SoundSpaces recipe with float64 direct
convolution (``fftconvolve``) and a float64 STFT, so tests and ``bench/env_step.py --precision`` can state how far
the log spectrogram moves (a few 1e-6 in log1p units on real RIRs, see tests/test_env_precision.py).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import scipy.fft as sfft
from scipy.signal import fftconvolve

from .audio import BLOCK, HOP, N_FFT, Source, _WIN_PAD
from .config import AudioConfig


def heard_f64(sound: np.ndarray, rir: np.ndarray, n_out: int) -> np.ndarray:
    """``fftconvolve(sound, rir[:, ch])[:n_out]`` per channel in float64 → (2, n_out)."""
    out = np.zeros((2, n_out))
    for ch in range(2):
        y = fftconvolve(np.asarray(sound, np.float64), np.asarray(rir[:, ch], np.float64))[:n_out]
        out[ch, : len(y)] = y
    return out


def spectrogram_f64(wave: np.ndarray, pad_mode: str = "reflect") -> np.ndarray:
    """SoundSpaces spectrogram of a (2, n) waveform computed in float64 → (65, T, 2) float64 (``pad_mode`` as
    numpy.pad: reflect = librosa < 0.10, constant = zeros)."""
    x = np.asarray(wave, np.float64)
    pad = N_FFT // 2
    xp = np.pad(x, [(0, 0)] * (x.ndim - 1) + [(pad, pad)], mode=pad_mode)
    frames = np.lib.stride_tricks.sliding_window_view(xp, N_FFT, axis=-1)[..., ::HOP, :]
    mag = np.abs(sfft.rfft(frames * _WIN_PAD.astype(np.float64), axis=-1))  # (C, frames, 257)
    c, f, b = mag.shape
    fb, bb = -(-f // BLOCK), -(-b // BLOCK)
    padded = np.zeros((c, fb * BLOCK, bb * BLOCK))
    padded[:, :f, :b] = mag
    red = padded.reshape(c, fb, BLOCK, bb, BLOCK).mean(axis=(2, 4))
    return np.log1p(red).transpose(2, 1, 0)


def observation_f64(sources: Sequence[Source], scenes, sounds, sample_rate: int,
                    audio: AudioConfig | None = None) -> np.ndarray:
    """The renderer's observation of ``sources`` (scene lookup ``scenes(name).rir(...)``, ``sounds.waveform``),
    recomputed in float64 with the renderer's AudioConfig (clip scale, resampler, STFT padding)."""
    audio = audio or AudioConfig()
    sr = int(sample_rate)
    acc = np.zeros((2, sr))
    for s in sources:
        if s.gain == 0.0:
            continue
        rir = np.asarray(scenes(s.scene).rir(s.receiver, s.source, s.azimuth), np.float64)[:sr]
        if rir.size == 0 or not np.any(rir):
            continue
        snd = np.asarray(sounds.waveform(int(s.sound), sr, audio.amplitude, audio.resample), np.float64)[:sr]
        acc += s.gain * heard_f64(snd, rir, sr)
    return spectrogram_f64(acc, audio.stft_pad)
