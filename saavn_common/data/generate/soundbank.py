"""Deterministic one-second source clips (44.1 kHz) in several families, synthesised from the seed.

Names: "telephone", "person1".."person8" (speech-like formant voices; the paper's attacker category C=person6),
and "<family>_<k>" for the rest. Every clip is peak-normalised to 0.9 and written as 16-bit PCM like the release.
"""

from __future__ import annotations

import numpy as np
from scipy import signal

SR = 44100
N = SR
FAMILY_COUNTS = {  # 9 fixed voices/phone + 93 others = 102 clips, as in the SoundSpaces release
    "alarm": 10, "ring": 9, "beep": 10, "chirp": 10, "fan": 9, "hum": 9, "engine": 9, "water": 9,
    "music": 10, "babble": 8,
}
PERSONS = [f"person{i}" for i in range(1, 9)]
TELEPHONE = "telephone"

_t = np.arange(N) / SR


def _env(rng, attack=0.01, release=0.05) -> np.ndarray:
    e = np.ones(N)
    a, r = int(attack * SR), int(release * SR)
    e[:a] = np.linspace(0, 1, a)
    e[N - r:] = np.linspace(1, 0, r)
    return e


def _gate(rate: float, duty: float, phase: float = 0.0) -> np.ndarray:
    return (((_t * rate + phase) % 1.0) < duty).astype(float)


def _noise(rng, lo: float, hi: float) -> np.ndarray:
    sos = signal.butter(4, [lo, hi], btype="band", fs=SR, output="sos")
    return signal.sosfilt(sos, rng.standard_normal(N))


def _voice(rng, f0: float) -> np.ndarray:
    """Formant-filtered glottal pulse train with a syllable rhythm: speech-like babble of one 'person'."""
    vib = 1 + 0.03 * np.sin(2 * np.pi * rng.uniform(3, 6) * _t) + 0.08 * np.sin(2 * np.pi * rng.uniform(0.5, 1.5) * _t)
    phase = np.cumsum(f0 * vib) / SR
    src = signal.sawtooth(2 * np.pi * phase, 0.1)
    out = np.zeros(N)
    n_syll = int(rng.integers(4, 8))
    bounds = np.sort(rng.uniform(0, 1, n_syll - 1))
    edges = np.concatenate([[0.0], bounds, [1.0]])
    vowels = [(730, 1090, 2440), (270, 2290, 3010), (300, 870, 2240), (530, 1840, 2480), (570, 840, 2410),
              (440, 1020, 2240), (660, 1720, 2410)]
    for a, b in zip(edges[:-1], edges[1:]):
        i0, i1 = int(a * N), int(b * N)
        if i1 - i0 < 200:
            continue
        f1, f2, f3 = vowels[int(rng.integers(len(vowels)))]
        scale = f0 / 120.0 * 0.15 + 0.85
        seg = src[i0:i1]
        y = np.zeros_like(seg)
        for fc, gain in ((f1 * scale, 1.0), (f2 * scale, 0.5), (f3 * scale, 0.25)):
            sos = signal.butter(2, [fc * 0.85, min(fc * 1.15, SR / 2 - 100)], btype="band", fs=SR, output="sos")
            y += gain * signal.sosfilt(sos, seg)
        w = np.hanning(len(seg)) ** 0.5
        out[i0:i1] = y * w * rng.uniform(0.5, 1.0)
    return out


def _clip(family: str, rng) -> np.ndarray:
    if family == "alarm":
        f = rng.uniform(600, 3000)
        x = np.sin(2 * np.pi * f * _t) * _gate(rng.uniform(2, 8), rng.uniform(0.3, 0.7))
        x += 0.3 * np.sin(2 * np.pi * 2 * f * _t) * _gate(rng.uniform(2, 8), 0.5)
    elif family == "ring":
        f1, f2 = rng.uniform(350, 1200), rng.uniform(400, 1500)
        x = (np.sin(2 * np.pi * f1 * _t) + np.sin(2 * np.pi * f2 * _t)) * _gate(rng.uniform(15, 25), 0.5)
        x *= _gate(rng.uniform(0.8, 2.0), rng.uniform(0.4, 0.8))
    elif family == "beep":
        f = rng.uniform(300, 4000)
        x = signal.square(2 * np.pi * f * _t, rng.uniform(0.2, 0.5)) * _gate(rng.uniform(1, 6), rng.uniform(0.1, 0.4))
    elif family == "chirp":
        f0, f1 = rng.uniform(200, 2000), rng.uniform(2000, 9000)
        rate = rng.uniform(2, 10)
        x = signal.chirp((_t * rate) % 1.0 / rate, f0, 1.0 / rate, f1, method=["linear", "logarithmic"][int(rng.integers(2))])
    elif family == "fan":
        x = _noise(rng, rng.uniform(60, 300), rng.uniform(1500, 5000))
        x *= 1 + 0.3 * np.sin(2 * np.pi * rng.uniform(5, 30) * _t)
    elif family == "hum":
        f = rng.choice([50.0, 60.0]) * rng.uniform(0.95, 1.05)
        x = sum((0.6 ** k) * np.sin(2 * np.pi * f * (k + 1) * _t + rng.uniform(0, 6.28)) for k in range(8))
        x = x + 0.2 * _noise(rng, 100, 2000)
    elif family == "engine":
        f = rng.uniform(20, 80)
        x = signal.sawtooth(2 * np.pi * f * _t + 0.5 * np.sin(2 * np.pi * rng.uniform(0.5, 3) * _t))
        x = signal.sosfilt(signal.butter(3, rng.uniform(400, 1500), fs=SR, output="sos"), x) + 0.3 * _noise(rng, 50, 800)
    elif family == "water":
        x = _noise(rng, rng.uniform(300, 1000), rng.uniform(4000, 12000))
        drops = (rng.random(N) < rng.uniform(1e-4, 1e-3)).astype(float)
        x = x * (0.5 + 0.5 * np.abs(signal.sosfilt(signal.butter(2, 8, fs=SR, output="sos"), rng.standard_normal(N)) * 20).clip(0, 1))
        x += 3 * signal.sosfilt(signal.butter(2, [1500, 4000], btype="band", fs=SR, output="sos"), drops)
    elif family == "music":
        root = rng.uniform(110, 440)
        scale = np.array([0, 2, 4, 5, 7, 9, 11, 12])
        notes = root * 2 ** (rng.choice(scale, int(rng.integers(4, 9))) / 12)
        x = np.zeros(N)
        seg = N // len(notes)
        for i, f in enumerate(notes):
            tt = _t[:seg]
            tone = sum((0.5 ** k) * np.sin(2 * np.pi * f * (k + 1) * tt) for k in range(5))
            x[i * seg:(i + 1) * seg] = tone * np.exp(-tt * rng.uniform(2, 8))
    elif family == "babble":
        x = sum(_voice(rng, rng.uniform(90, 250)) for _ in range(int(rng.integers(2, 4))))
    elif family == "voice":
        x = _voice(rng, rng.uniform(85, 260))
    elif family == "telephone":
        x = (np.sin(2 * np.pi * 440 * _t) + np.sin(2 * np.pi * 480 * _t)) * _gate(20, 0.5) * _gate(1.0, 0.8)
    else:  # pragma: no cover - families are fixed above
        raise ValueError(family)
    return x


def bank_names() -> list[tuple[str, str]]:
    """[(name, family)] in generation order."""
    out = [(TELEPHONE, "telephone")] + [(p, "voice") for p in PERSONS]
    for fam, n in FAMILY_COUNTS.items():
        out += [(f"{fam}_{k}", fam) for k in range(1, n + 1)]
    return out


def synthesize(name: str, family: str, seed: int) -> np.ndarray:
    """float32 (44100,) peak 0.9 — each clip's RNG depends only on (seed, name), so clips are independent."""
    key = [seed] + [ord(c) for c in name]
    rng = np.random.default_rng(key)
    x = _clip(family, rng) * _env(rng)
    peak = float(np.max(np.abs(x)))
    return (0.9 * x / peak).astype(np.float32) if peak > 0 else x.astype(np.float32)


def unheard_split(names: list[str], seed: int, count: int = 18) -> list[str]:
    """Sounds held out of training (test_multiple_unheard only): never the telephone or a person voice."""
    pool = [n for n in names if n != TELEPHONE and not n.startswith("person")]
    rng = np.random.default_rng([seed, 101])
    return sorted(rng.choice(pool, size=count, replace=False).tolist())
