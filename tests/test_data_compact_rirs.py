"""The compact µ-law RIR form: a standard wav in the same layout, read by the same loader, within a stated tolerance.

Tolerance (log1p SoundSpaces spectrograms of a real clip convolved with every RIR of a source batch, values 0..~5):
mean |Δ| ≤ 1e-3 and max |Δ| ≤ 0.1 over all pairs; per-RIR energy within 0.05 dB.
"""

from __future__ import annotations

import struct

import numpy as np

from saavn_common.data import SoundSpacesData, rirfile
from saavn_common.data.generate import acoustics, soundbank
from saavn_common.data.generate.floorplan import generate_floorplan
from saavn_common.data.generate.lazy import LazyRirSynthesizer
from saavn_common.data.generate.make import make_dataset
from saavn_common.data.generate.presets import Y_OFFSET
from saavn_common.data.generate.writer import rir_bytes, rir_path
from saavn_common.data.loader import _read_wav_samples
from saavn_common.data.rirfile import wav_frames
from saavn_common.env.audio import convolve_truncated, spectrogram

from fast_preset import FAST_SMALL

SR = 16000
PARAMS = {"sample_rate": SR, "ism_order": 2, "late_seed": 0, "ism": "numpy", "rt_rays": 2000, "tail_db": -45.0,
          "max_rir_s": 0.375}


def _batch():
    p = FAST_SMALL.with_(house_cells=((8, 8), (6, 6)), min_room_cells=3)
    plan = generate_floorplan("t", p, np.random.default_rng([1, 0, 1]), Y_OFFSET["mp3d"])
    return acoustics.batch_from_params(plan, len(plan.nodes) // 3, PARAMS)


def test_ulaw_file_is_a_standard_wav_a_quarter_of_float32(tmp_path):
    rir = next(r for r in _batch().values() if len(r) > 1000)
    data = rir_bytes(rir, SR, "ulaw")
    f32 = rir_bytes(rir, SR, "f32")
    assert len(data) < 0.26 * len(f32) + 100
    assert data[:4] == b"RIFF" and data[8:12] == b"WAVE"
    tag, ch, rate, byte_rate, align, bits = struct.unpack_from("<HHIIHH", data, 20)
    assert (tag, ch, rate, byte_rate, align, bits) == (7, 2, SR, 2 * SR, 2, 8)   # G.711 µ-law, stereo, 8 bit
    path = tmp_path / "0_0.wav"
    path.write_bytes(data)
    assert wav_frames(path) == len(rir)
    sr, back = _read_wav_samples(path)
    assert sr == SR and back.dtype == np.float32 and back.shape == rir.shape
    # exactly what the in-memory round trip gives (so a synthesised miss equals a later read of its file)
    np.testing.assert_array_equal(back, rirfile.ulaw_decode(*rirfile.ulaw_encode(rir)))


def test_ulaw_round_trip_keeps_spectrograms_within_tolerance():
    batch = _batch()
    clip = soundbank.synthesize("telephone", "telephone", 0)
    from scipy.signal import resample_poly

    sound = resample_poly(clip, SR, soundbank.SR).astype(np.float32)[:SR]
    diffs, means, checked = [], [], 0
    for rir in batch.values():
        if not np.any(rir):
            continue
        back = rirfile.ulaw_decode(*rirfile.ulaw_encode(rir))
        e0, e1 = (float(np.sum(x.astype(np.float64) ** 2)) for x in (rir, back))
        assert abs(10 * np.log10(e1 / e0)) < 0.05
        a = spectrogram(convolve_truncated(sound, rir, SR))
        b = spectrogram(convolve_truncated(sound, back, SR))
        diffs.append(float(np.abs(a - b).max()))
        means.append(float(np.abs(a - b).mean()))
        checked += 1
    assert checked > 100
    assert max(diffs) <= 0.1, max(diffs)
    assert float(np.mean(means)) <= 1e-3, np.mean(means)


def test_a_generated_tree_with_compact_rirs_reads_through_the_loader(tmp_path):
    root = tmp_path / "t"
    make_dataset(FAST_SMALL.with_(num_scenes=1), root, seed=2, rirs="lazy", progress=False, workers=1)
    data = SoundSpacesData(root, "mp3d")
    scene = data.scene_names[0]
    got = data.scene(scene).rir(3, 1, 90)            # a miss: synthesised, written as µ-law, returned
    path = rir_path(root, "mp3d", scene, 90, 3, 1)
    assert path.read_bytes()[20:22] == struct.pack("<H", 7)
    again = SoundSpacesData(root, "mp3d").scene(scene).rir(3, 1, 90)   # a read of the written file
    np.testing.assert_array_equal(got, again)
    direct = LazyRirSynthesizer(root, "mp3d").compute_batch(scene, 1)[(3, 90)]
    np.testing.assert_array_equal(again, rirfile.ulaw_decode(*rirfile.ulaw_encode(direct)))
