"""SoundSpaces-exact inputs and loss scale (issue 13 §2): saavn's defaults against SoundSpaces 1.0 written out.

The reference is SoundSpaces 1.0's own recipe (soundspaces/simulator.py ``_load_sound_sources`` /
``_compute_audiogoal``, soundspaces/tasks/audionav_task.py ``compute_spectrogram``, av_nav/rl/ppo/ppo.py), in plain
numpy/scipy: ``wavfile.read`` (int16 kept on its PCM scale) → ``scipy.signal.resample(x, 16000)`` → ``fftconvolve``
with each RIR channel, first ``len(sound)`` samples → librosa-0.8 STFT (n_fft 512, hop 160, win 400, centred,
``pad_mode='reflect'``) → |·| → skimage 4×4 block mean (zero padded) → log1p.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from scipy.io import wavfile
from scipy.signal import fftconvolve, get_window, resample

from saavn_common import config as cfgmod
from saavn_common.data import SoundBank
from saavn_common.env.attacker import AttackerHeads, AttackerState
from saavn_common.env.audio import AudioRenderer, Source
from saavn_common.env.config import AttackerConfig, AudioConfig, EnvConfig
from saavn_common.evaluation import envs as eval_envs
from saavn_common.rl.config import PPOConfig
from saavn_common.rl.ppo import BranchTerms, branch_terms
from saavn_common.run_config import TrainConfig, config_from_json, load_saved, saved_config

MAX_DEV = 1e-4  # float32 renderer vs the float64 formula, log1p units (measured 6.1e-6 at 16 kHz, 3.1e-6 at 44.1 kHz)


def soundspaces_spectrogram(audiogoal: np.ndarray) -> np.ndarray:
    """audionav_task.compute_spectrogram with librosa 0.8's stft (reflect padding) written in numpy, float64."""
    n_fft, hop, win = 512, 160, 400
    w = np.zeros(n_fft)
    w[(n_fft - win) // 2: (n_fft - win) // 2 + win] = get_window("hann", win, fftbins=True)
    chans = []
    for x in audiogoal:
        xp = np.pad(x, n_fft // 2, mode="reflect")
        frames = np.stack([xp[m * hop: m * hop + n_fft] for m in range(1 + len(x) // hop)])
        mag = np.abs(np.fft.rfft(frames * w, axis=-1)).T                         # (257, frames) as librosa
        r, c = -(-mag.shape[0] // 4), -(-mag.shape[1] // 4)
        padded = np.zeros((4 * r, 4 * c))
        padded[: mag.shape[0], : mag.shape[1]] = mag
        chans.append(np.log1p(padded.reshape(r, 4, c, 4).mean(axis=(1, 3))))     # block_reduce(4, 4, np.mean)
    return np.stack(chans, axis=-1)


def soundspaces_observation(wav_path, rir: np.ndarray, sr: int) -> np.ndarray:
    native, sound = wavfile.read(wav_path)                                        # int16, not rescaled
    if native != sr:
        sound = resample(sound, sr)                                               # scipy.signal.resample
    conv = np.array([fftconvolve(sound, rir[:, ch]) for ch in range(rir.shape[-1])])
    return soundspaces_spectrogram(conv[:, : sound.shape[0]])


class _Scene:
    def __init__(self, rir: np.ndarray) -> None:
        self._rir = rir

    def rir(self, receiver, source, azimuth) -> np.ndarray:
        return self._rir


def _clip_and_rir(tmp_path, sr: int):
    rng = np.random.default_rng(7)
    t = np.arange(44100) / 44100
    x = 0.6 * np.sin(2 * np.pi * 523 * t) * np.exp(-2 * t) + 0.05 * rng.standard_normal(44100)
    pcm = np.round(np.clip(x, -1, 1) * 32767).astype(np.int16)
    path = tmp_path / "clip.wav"
    wavfile.write(path, 44100, pcm)
    n = 1200
    decay = np.exp(-np.arange(n) / 250.0)
    rir = np.stack([decay * rng.standard_normal(n), decay * rng.standard_normal(n)], axis=1).astype(np.float32)
    rir[5, 0], rir[9, 1] = 1.0, 0.8  # direct paths
    return path, rir


@pytest.mark.parametrize("sr", [16000, 44100])
def test_observation_matches_soundspaces_formula(tmp_path, sr):
    path, rir = _clip_and_rir(tmp_path, sr)
    bank = SoundBank.from_dir(tmp_path)
    ref = soundspaces_observation(path, rir, sr)
    r = AudioRenderer(lambda name: _Scene(rir), bank, sr)        # EnvConfig().audio defaults
    got = r.render([Source("s", 1, 0, 0, bank.index("clip"))])
    assert got.shape == ref.shape and ref.max() > 10.0              # PCM scale: log1p of magnitudes ~1e5-1e6
    dev = float(np.abs(got - ref).max())
    print(f"sr {sr}: max |saavn - SoundSpaces| = {dev:.2e} (log1p units, observation max {ref.max():.1f})")
    assert dev <= MAX_DEV
    # the earlier saavn inputs (one value each away) are a different observation
    old = AudioRenderer(lambda name: _Scene(rir), bank, sr, audio=AudioConfig("unit", "poly", "constant"))
    o = old.render([Source("s", 1, 0, 0, bank.index("clip"))])
    assert abs(float(ref.max() - o.max()) - np.log(32767)) < 0.5


def test_value_loss_scale_is_soundspaces():
    """SoundSpaces ppo.py: loss = value_loss_coef · 0.5·max((V−R)², clipped)  → weight 0.25 on (V−R)²."""
    v = torch.tensor([1.0, 2.0, -1.0], requires_grad=True)
    ret, old_v = torch.tensor([0.0, 0.5, 1.0]), torch.tensor([1.0, 2.0, -1.0])
    logits = torch.zeros(3, 4)
    act, logp = torch.zeros(3, dtype=torch.long), torch.full((3,), -np.log(4.0))
    for cfg, weight in ((PPOConfig(), 0.25), (dataclasses.replace(PPOConfig(), value_half=1.0), 0.5)):
        t = branch_terms(logits, act, logp, torch.zeros(3), v, old_v, ret, cfg)
        pure = BranchTerms(torch.tensor(0.0), t.value, torch.tensor(0.0), t.approx_kl, t.clipfrac)
        ss = cfg.value_coef * 0.5 * torch.max((v - ret) ** 2, (old_v + (v - old_v).clamp(-0.1, 0.1) - ret) ** 2).mean()
        assert torch.allclose(pure.loss(cfg), ss * (2 * cfg.value_half)) and weight == cfg.value_coef * cfg.value_half
    assert PPOConfig().entropy_coef == 0.02


class _Bank:
    def __init__(self, names, unheard=(), goal=None) -> None:
        self.names, self.unheard, self.person = list(names), list(unheard), []
        if goal is not None:
            self.goal = list(goal)

    def index(self, n: str) -> int:
        return self.names.index(n)


def test_sliding_volume_is_down_stay_up():
    heads = AttackerHeads(AttackerConfig(vol="random", vol_motion="sliding"), _Bank(["telephone", "a", "b"]))
    assert heads.num_volumes == 3
    rng = np.random.default_rng(0)
    st = AttackerState(0, 0, 5, 1)
    deltas = [heads.choose(st, None, rng)[1] - 5 for _ in range(3000)]
    counts = np.bincount(np.asarray(deltas) + 1, minlength=3) / 3000
    assert set(deltas) == {-1, 0, 1} and np.all(np.abs(counts - 1 / 3) < 0.04)
    learned = AttackerHeads(AttackerConfig(vol="learned", vol_motion="sliding"), _Bank(["telephone", "a", "b"]))
    for v, a, want in ((5, 0, 4), (5, 1, 5), (5, 2, 6), (0, 0, 0), (10, 2, 10)):
        st = AttackerState(0, 0, v, 1)
        assert learned.choose(st, np.array([0, a, 0]), rng)[1] == want
        assert st.taken[1] == want - v + 1                      # PPO learns the slide actually applied
    with pytest.raises(ValueError):
        learned.choose(AttackerState(0, 0, 5, 1), np.array([0, 3, 0]), rng)
    old = AttackerHeads(AttackerConfig(vol="learned", vol_motion="sliding", slide_head="level"), _Bank(["a"]))
    assert old.num_volumes == 11 and old.choose(AttackerState(0, 0, 5, 0), np.array([0, 10, 0]), rng)[1] == 6


def _release_names() -> list[str]:
    return ["telephone"] + [f"s{i:03d}" for i in range(101)]


def test_category_head_follows_the_training_pool():
    names = _release_names()
    assert AttackerHeads(AttackerConfig(), _Bank(names)).num_categories == 101        # the SoundSpaces release
    unheard = names[1:19]
    assert AttackerHeads(AttackerConfig(), _Bank(names, unheard)).num_categories == 83  # generated trees
    assert AttackerHeads(AttackerConfig(cat_head="all"), _Bank(names, unheard)).num_categories == 102  # before


def test_training_pool_is_heard_by_default_and_unheard_eval_still_works():
    names = _release_names()
    unheard = names[1:19]
    bank = _Bank(names, unheard)
    assert AttackerConfig().cat_pool == "heard"
    heads = AttackerHeads(AttackerConfig(cat="random"), bank)
    rng = np.random.default_rng(1)
    drawn = {heads.choose(AttackerState(0, 0, 5, 1), None, rng)[2] for _ in range(2000)}
    assert 0 not in drawn and not drawn & {names.index(u) for u in unheard} and len(drawn) == 83
    cfg, _ = eval_envs.protocol_env("C_learned[pool=unheard]", EnvConfig(), 1, sounds=bank)
    assert cfg.attacker.cat_pool == "unheard" and cfg.attacker.cat_head == "heard"
    slid, _ = eval_envs.protocol_env("V_learned[motion=sliding]", EnvConfig(), 1, sounds=bank)  # trained skipping: 11 levels
    assert AttackerHeads(slid.attacker, bank).num_volumes == 11
    run = dataclasses.replace(EnvConfig(), attacker=AttackerConfig(vol_motion="sliding"))
    assert AttackerHeads(eval_envs.protocol_env("V_learned", run, 1, sounds=bank)[0].attacker, bank).num_volumes == 3
    assert eval_envs.protocol_env("V_random", run, 1, sounds=bank)[0].attacker == \
        eval_envs.protocol_env("V_random", EnvConfig(), 1, sounds=bank)[0].attacker      # run-independent
    ev = AttackerHeads(cfg.attacker, bank)
    assert ev.num_categories == 83 and ev.allowed.all()          # same head as training; actions fold into pool
    got = {ev.choose(AttackerState(0, 0, 5, 1), np.array([0, 0, a]), rng)[2] for a in range(83)}
    assert got == {names.index(u) for u in unheard}


def _strip_new_keys(d: dict) -> dict:
    d = json.loads(json.dumps(d))
    d["env"].pop("audio")
    for k in ("slide_head", "cat_head", "cat_pool"):
        d["env"]["attacker"].pop(k)
    d["ppo"].pop("value_half")
    return d


def test_configs_saved_before_the_change_load_with_the_old_behaviour():
    old = _strip_new_keys(cfgmod.to_dict(TrainConfig()))
    for cfg in (load_saved(old), config_from_json(json.dumps({**old, "dist": {}})),
                cfgmod.from_dict(TrainConfig, saved_config(old))):
        assert dataclasses.asdict(cfg.env.audio) == {"amplitude": "unit", "resample": "poly", "stft_pad": "constant"}
        a = cfg.env.attacker
        assert (a.cat_pool, a.slide_head, a.cat_head, cfg.ppo.value_half) == ("all", "level", "all", 1.0)
    # an old run's protocol envs keep its heads' shape
    envc, _ = eval_envs.protocol_env("PVC_learned[motion=sliding]", load_saved(old).env, 1, sounds=_Bank(["a"]))
    assert (envc.attacker.slide_head, envc.attacker.cat_head, envc.attacker.vol_motion) == ("level", "all", "sliding")
    # new runs record the new keys, and they round-trip as they are
    new = cfgmod.to_dict(TrainConfig())
    assert new["env"]["audio"] == {"amplitude": "pcm", "resample": "fft", "stft_pad": "reflect"}
    back = load_saved(new)
    assert back.env.audio == AudioConfig() and back.ppo.value_half == 0.5 and back.env.attacker.cat_pool == "heard"
    # a partial user config file is not a saved one: the new defaults apply
    assert cfgmod.from_dict(TrainConfig, {"env": {"max_steps": 10}}).env.audio.amplitude == "pcm"


def test_audio_scale_is_a_rescaled_input_and_the_presets_inputs():
    from saavn_common.rl.config import ModelConfig
    from saavn_common.rl.networks import AudioCNN
    from saavn_common.run_config import build_config

    torch.manual_seed(0)
    a = AudioCNN((65, 26, 2), dataclasses.replace(ModelConfig.preset("small"), audio_scale=0.1))
    b = AudioCNN((65, 26, 2), ModelConfig.preset("small"))
    b.load_state_dict(a.state_dict())                      # same parameters: the scale is not a weight
    x = torch.rand(3, 65, 26, 2) * 12
    assert torch.allclose(a(x), b(0.1 * x), atol=1e-6)
    tiny, paper = (build_config(p, "avn", 10, [], 0, "cpu", None) for p in ("tiny", "paper"))
    # tiny: the earlier inputs and value weight (they learn in minutes on 2 cores); paper: SoundSpaces' as they are
    assert (tiny.env.audio.amplitude, tiny.env.audio.resample, tiny.env.audio.stft_pad) == ("unit", "poly", "constant")
    assert tiny.ppo.value_half == 1.0 and tiny.model.audio_scale == 1.0
    assert (paper.env.audio.amplitude, paper.env.audio.resample, paper.env.audio.stft_pad) == ("pcm", "fft", "reflect")
    assert paper.ppo.value_half == 0.5 and paper.model.audio_scale == 1.0
    old = _strip_new_keys(cfgmod.to_dict(build_config("tiny", "avn", 10, [], 0, "cpu", None)))
    old["model"].pop("audio_scale")
    assert load_saved(old).model.audio_scale == 1.0        # runs from before: the spectrogram as it was
