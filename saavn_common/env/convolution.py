"""``conv(sound, rir)[:sr]`` by overlap-save: the block plan, the RIR and sound-segment spectra, the linear output.

A source's heard waveform is B blocks of M samples, each the linear part of an irfft of length N of
(RIR spectrum × sound-segment spectrum); :func:`conv_plan` picks (B, M, N) by a fixed cost model, so the result is
the same bit for bit on every machine.  :func:`convolve_truncated` is the direct reference (SoundSpaces' step).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import scipy.fft as sfft


def convolve_truncated(sound: np.ndarray, rir: np.ndarray, n_out: int) -> np.ndarray:
    """Reference ``fftconvolve(sound, rir[:, ch])[:n_out]`` per channel → (2, n_out) float32 (SoundSpaces' step)."""
    from scipy.signal import fftconvolve

    out = np.zeros((rir.shape[1], n_out), np.float32)
    for ch in range(rir.shape[1]):
        y = fftconvolve(sound.astype(np.float64), rir[:, ch].astype(np.float64))[:n_out]
        out[ch, : len(y)] = y
    return out


def rir_spectrum(rir: np.ndarray, sr: int) -> tuple[np.ndarray, tuple[int, int, int]] | None:
    """(rfft of a (T, 2) RIR at its plan's length N → (2, N/2+1) complex64, plan), or None for a silent RIR.

    The one place this spectrum is computed: the renderer and the on-disk index (rir_index.py) both call it, so an
    indexed spectrum is bit-identical to a computed one.
    """
    if rir.size == 0 or not np.any(rir):
        return None
    plan = conv_plan(sr, rir.shape[0])
    return sfft.rfft(rir.T, n=plan[2], axis=-1, workers=1), plan


def segment_spectra(wave: np.ndarray, plan: tuple[int, int, int]) -> np.ndarray:
    """(B, N//2+1) spectra of the overlap-save input segments of a (≤ B·M,) float32 sound for ``plan`` = (B, M, N)."""
    b, m, n = plan
    p = n - m
    xp = np.zeros(p + b * m, np.float32)
    xp[p: p + wave.shape[0]] = wave
    segs = np.lib.stride_tricks.sliding_window_view(xp, n)[::m][:b]
    return sfft.rfft(segs, axis=-1, workers=1)


def linear_output(full: np.ndarray, plan: tuple[int, int, int], sr: int) -> np.ndarray:
    """(2, sr) read-only float32 waveform from the (2, B, N) circular block outputs of one source.

    Overlap-save: block i's circular outputs [N - M, N) are the linear y[i·M : (i+1)·M].
    """
    b, m, n = plan
    y = np.empty((2, b, m), np.float32)
    y[...] = full[:, :, n - m:]
    y = y.reshape(2, b * m)[:, :sr]
    if b * m != sr:
        y = np.ascontiguousarray(y)
    y.setflags(write=False)
    return y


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
