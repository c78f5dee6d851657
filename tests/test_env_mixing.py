"""Sources are mixed linearly (waveform / complex STFT), the caches change nothing, and α=0 is the clean env."""

import numpy as np
import pytest

from env_world import SR, episode, make_scene, sound_bank, source, synthetic_rir
from saavn_common.env import AttackerConfig, EnvConfig, VectorEnv, audio
from saavn_common.env.audio import AudioRenderer, Source
from test_env_spectrogram import direct_spectrogram


@pytest.fixture
def world():
    scene = make_scene()
    bank = sound_bank()
    return scene, bank, AudioRenderer(lambda name: scene, bank, SR, cache_bytes=64 << 20)


def heard(bank, sound, receiver, source_node, az):
    """SoundSpaces' step audio: fftconvolve(sound, rir[:, ch])[:sr] per channel."""
    return audio.convolve_truncated(bank.waveform(sound, SR), synthetic_rir(receiver, source_node, az), SR)


def test_cached_waveform_equals_fftconvolve(world):
    scene, bank, r = world
    y = r.waveform(Source("grid", 8, 0, 90, bank.index("telephone")))
    np.testing.assert_allclose(y, heard(bank, "telephone", 0, 8, 90), rtol=1e-4, atol=1e-5)


def test_mixture_equals_direct_computation_cold_and_cached(world):
    scene, bank, r = world
    g = Source("grid", 8, 0, 270, bank.index("telephone"), 1.0)
    a = Source("grid", 4, 0, 270, bank.index("person6"), 0.7)
    want = direct_spectrogram(heard(bank, "telephone", 0, 8, 270) + 0.7 * heard(bank, "person6", 0, 4, 270))
    first = r.render([g, a])                     # cold: both waveforms convolved (not yet admitted)
    second = r.render([g, a])                    # seen twice: convolved again and admitted to the cache
    assert r.stats == {"hits": 0, "misses": 4}
    third = r.render([g, a])                     # cached: one STFT magnitude of the mixed waveforms
    assert r.stats == {"hits": 2, "misses": 4}
    np.testing.assert_allclose(first, want, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(second, first)   # the cache never changes a bit
    np.testing.assert_array_equal(third, first)
    # mixing magnitudes instead would be a different (wrong) observation
    zg, za = audio.stft(heard(bank, "telephone", 0, 8, 270)), audio.stft(heard(bank, "person6", 0, 4, 270))
    np.testing.assert_allclose(first, audio.block_log(np.abs(zg + 0.7 * za)), rtol=1e-4, atol=1e-5)  # linearity
    wrong = audio.block_log(np.abs(zg) + 0.7 * np.abs(za))
    assert np.abs(wrong - want).max() > 1e-2


def test_alpha_zero_is_exactly_clean(world):
    scene, bank, r = world
    g = Source("grid", 8, 3, 0, bank.index("telephone"), 1.0)
    clean = r.render([g])
    silent_attacker = Source("grid", 5, 3, 0, bank.index("birds"), 0.0)
    np.testing.assert_array_equal(r.render([g, silent_attacker]), clean)
    np.testing.assert_array_equal(r.render([g, silent_attacker]), clean)   # again from the cache


def test_doubling_alpha_doubles_the_attacker_complex_stft(world):
    scene, bank, r = world
    g = Source("grid", 8, 1, 180, bank.index("telephone"), 1.0)
    base = r.mixed_stft([g])
    contrib = {}
    for alpha in (0.3, 0.6):
        contrib[alpha] = r.mixed_stft([g, Source("grid", 2, 1, 180, bank.index("fan"), alpha)]) - base
    np.testing.assert_allclose(contrib[0.6], 2 * contrib[0.3], rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(contrib[0.3], 0.3 * audio.stft(heard(bank, "fan", 1, 2, 180)), rtol=1e-3, atol=1e-4)


def test_env_with_volume_zero_attacker_matches_clean_env_exactly():
    eps = lambda sc: [episode(sc, 0, 0, 8), episode(sc, 6, 90, 2, eid="1")]
    clean = VectorEnv(source(episodes=eps), None, num_envs=2, cfg=EnvConfig(max_steps=7), seed=5)
    att = AttackerConfig(pos="random", vol="fix", vol_fix=0.0, cat="random")
    attacked = VectorEnv(source(episodes=eps), None, num_envs=2, cfg=EnvConfig(max_steps=7, num_attackers=1, attacker=att),
                         seed=5)
    oc, oa = clean.reset(), attacked.reset()
    rng = np.random.default_rng(0)
    for _ in range(30):
        act = rng.integers(1, 4, size=2)
        np.testing.assert_array_equal(oc["spectrogram"], oa["spectrogram"])
        oc, rc, dc, _ = clean.step(act)
        oa, ra, da, _ = attacked.step(act)
        np.testing.assert_array_equal(rc, ra)


def test_cache_respects_its_byte_bound():
    scene = make_scene(rows=4, cols=4)
    r = AudioRenderer(lambda name: scene, sound_bank(), SR, cache_bytes=2 << 20)
    for src in range(16):
        for az in (0, 90, 180, 270):
            r.render([Source("grid", src, 5, az, 0, 1.0), Source("grid", 15 - src, 5, az, 1, 0.5)])
            assert r.cache_bytes <= r.cache_bound <= 2 << 20
