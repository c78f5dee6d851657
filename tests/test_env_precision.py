"""The renderer's float32/complex64 path (scipy.fft, overlap-save) against the same observation in float64.

Real inputs: RIRs from the generator's acoustic model and the generated sound bank, at 16 kHz (tiny) and
44.1 kHz (replica-like). Stated tolerance at unit clip amplitude (env.audio.amplitude=unit): |log-spectrogram
difference| ≤ 5e-5 (log1p units) everywhere; measured maxima are ~1e-5 at 44.1 kHz and ~7e-6 at 16 kHz over 100
random two-source mixtures of the bench trees. At the SoundSpaces PCM scale (the default, clips at ±32767) float32's
noise floor (~1e-7 of the peak, i.e. ~0.01-0.1 in magnitude) is no longer below log1p's +1 in the quietest bins:
the bound there is TOL_PCM (measured maxima 4.5e-3 at 16 kHz, 3.6e-2 at 44.1 kHz in a few near-silent bins; mean
deviations 8e-5 and 4e-4).
"""

import numpy as np
import pytest

from saavn_common.data import SoundSpacesData
from saavn_common.data.generate.make import make_dataset
from saavn_common.data.generate.presets import get_preset
from saavn_common.env.audio import AudioRenderer, Source
from saavn_common.env.config import AudioConfig
from saavn_common.env.reference import observation_f64

TOL = 5e-5
TOL_PCM = 0.1
TOL_PCM_MEAN = 1e-3
PRESETS = {
    "mp3d": get_preset("tiny").with_(num_scenes=1, episodes={k: 2 for k in get_preset("tiny").episodes}),
    "replica": get_preset("replica-like").with_(
        num_scenes=1, house_cells=((6, 7), (5, 6)), min_room_cells=3, max_room_cells=5, scene_splits=(0, 0, 0),
        episodes={k: 2 for k in ("train_telephone", "val_telephone", "test_telephone", "train_multiple",
                                 "val_multiple", "test_multiple_unheard")}),
}


@pytest.fixture(scope="module", params=sorted(PRESETS))
def lazy_tree(request, tmp_path_factory):
    """A generated tree whose RIRs are synthesised on first use (only the few this test touches)."""
    root = tmp_path_factory.mktemp(f"prec-{request.param}")
    make_dataset(PRESETS[request.param], root, seed=3, rirs="lazy", progress=False, workers=1)
    return SoundSpacesData(root, request.param)


@pytest.mark.parametrize("amplitude", ["unit", "pcm"])
def test_float32_observation_within_tolerance_of_float64(lazy_tree, amplitude):
    d = lazy_tree
    name = d.scene_names[0]
    nodes = [int(n) for n in d.scene(name).nodes]
    audio = AudioConfig(amplitude=amplitude)
    r = AudioRenderer(d.scene, d.sounds, d.sample_rate, audio=audio)
    rng = np.random.default_rng(0)
    receiver, az = nodes[0], 90
    emitters = [int(n) for n in rng.choice(nodes[1:], 3, replace=False)]  # 3 RIRs: ~0.5 s each to synthesise
    worst, means = 0.0, []
    for i in range(6):
        a, b = emitters[i % 3], emitters[(i + 1) % 3]
        srcs = [Source(name, a, receiver, az, int(rng.integers(len(d.sounds))), 1.0),
                Source(name, b, receiver, az, int(rng.integers(len(d.sounds))), 0.1 * (1 + i))]
        got = r.render(srcs)
        ref = observation_f64(srcs, d.scene, d.sounds, d.sample_rate, audio)
        assert got.dtype == np.float32 and got.shape == ref.shape
        assert ref.max() > 0.1  # a real, audible mixture (not silence compared with silence)
        worst = max(worst, float(np.abs(got - ref).max()))
        means.append(float(np.abs(got - ref).mean()))
    tol = TOL if amplitude == "unit" else TOL_PCM
    print(f"{amplitude}: worst {worst:.2e}, mean {max(means):.2e}")
    assert worst <= tol, f"float32 path deviates {worst:.2e} from float64 (tolerance {tol:.0e})"
    assert amplitude == "unit" or max(means) <= TOL_PCM_MEAN
