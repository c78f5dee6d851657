"""The spectrogram observation against a direct numpy/scipy computation of SoundSpaces' recipe."""

import numpy as np
import pytest
from scipy.signal import get_window, stft as scipy_stft

from saavn_common.env import audio


def direct_spectrogram(wave: np.ndarray, pad_mode: str = "reflect") -> np.ndarray:
    """librosa.stft(n_fft=512, hop=160, win=400, centre, ``pad_mode``: reflect = librosa < 0.10's default, the one
    SoundSpaces 1.0 ran) → |·| → skimage block_reduce(4,4,mean) → log1p, written out frame by frame in float64."""
    n_fft, hop, win = 512, 160, 400
    w = np.zeros(n_fft)
    w[56:456] = get_window("hann", win, fftbins=True)
    chans = []
    for x in wave.astype(np.float64):
        if pad_mode == "reflect":
            xp = np.concatenate([x[n_fft // 2: 0: -1], x, x[-2: -n_fft // 2 - 2: -1]])
        else:
            xp = np.concatenate([np.zeros(n_fft // 2), x, np.zeros(n_fft // 2)])
        n_frames = 1 + len(x) // hop
        mag = np.empty((n_fft // 2 + 1, n_frames))
        for m in range(n_frames):
            mag[:, m] = np.abs(np.fft.rfft(xp[m * hop: m * hop + n_fft] * w))
        rows, cols = -(-mag.shape[0] // 4), -(-mag.shape[1] // 4)
        pad = np.zeros((rows * 4, cols * 4))
        pad[: mag.shape[0], : mag.shape[1]] = mag
        red = np.array([[pad[4 * i: 4 * i + 4, 4 * j: 4 * j + 4].mean() for j in range(cols)] for i in range(rows)])
        chans.append(np.log1p(red))
    return np.stack(chans, axis=-1)


@pytest.mark.parametrize("pad_mode", ["reflect", "constant"])
@pytest.mark.parametrize("sr,shape", [(44100, (65, 69, 2)), (16000, (65, 26, 2))])
def test_shape_and_values_match_direct_computation(sr, shape, pad_mode):
    rng = np.random.default_rng(0)
    t = np.arange(sr) / sr
    wave = np.stack([np.sin(2 * np.pi * 700 * t) + 0.1 * rng.standard_normal(sr),
                     0.5 * rng.standard_normal(sr)]).astype(np.float32)
    got = audio.spectrogram(wave, pad_mode)
    assert got.shape == shape == audio.spectrogram_shape(sr) and got.dtype == np.float32
    np.testing.assert_allclose(got, direct_spectrogram(wave, pad_mode), rtol=2e-5, atol=2e-5)


@pytest.mark.parametrize("pad_mode,boundary", [("constant", "zeros"), ("reflect", "even")])
def test_complex_stft_matches_scipy(pad_mode, boundary):
    sr = 16000
    x = np.random.default_rng(3).standard_normal((2, sr)).astype(np.float32)
    w = np.zeros(512)
    w[56:456] = get_window("hann", 400, fftbins=True)
    _, _, z = scipy_stft(x.astype(np.float64), window=w, nperseg=512, noverlap=512 - 160, boundary=boundary,
                         padded=False, return_onesided=True)
    ref = z * w.sum()  # scipy scales by 1/sum(window); librosa does not
    got = audio.stft(x, pad_mode=pad_mode)                # (C, frames, bins)
    np.testing.assert_allclose(got.transpose(0, 2, 1), ref, rtol=1e-4, atol=2e-3)


def test_silence_is_zero():
    assert not np.any(audio.spectrogram(np.zeros((2, 16000), np.float32)))
