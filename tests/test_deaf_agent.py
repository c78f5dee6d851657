"""A deaf agent is visible, and the centred audio input that prevents it is the same function class.

On data/heldout seed 1 every unit of the audio embedding died in the first updates (the log1p spectrogram is all
positive, mean ~2x its std: at init the audio features of some seeds barely vary); the run then learned to walk
from vision alone. ``model.audio_shift`` centres the input; ``agent/audio_live`` (curve, TensorBoard,
``saavn_learner_audio_live_ratio``, alert SaavnAgentDeaf) says when it happens anyway.
"""

from __future__ import annotations

import dataclasses

import torch
from rl_helpers import random_batch, small_nets

from saavn_common.rl.config import ModelConfig, PPOConfig
from saavn_common.rl.curve import update_row
from saavn_common.rl.networks import AudioCNN, audio_live
from saavn_common.rl.ppo import PPOLearner


def test_audio_shift_is_absorbed_by_the_first_conv_bias():
    torch.manual_seed(0)
    shifted = AudioCNN((65, 26, 2), dataclasses.replace(ModelConfig.preset("small"), audio_shift=4.6, audio_scale=0.4))
    plain = AudioCNN((65, 26, 2), ModelConfig.preset("small"))
    plain.load_state_dict(shifted.state_dict())
    conv1 = plain.cnn[0]
    with torch.no_grad():   # conv((x - c) * s) = conv(s x) - c s sum(W): unpadded, so exact everywhere
        conv1.bias -= 4.6 * 0.4 * conv1.weight.sum(dim=(1, 2, 3))
    x = torch.rand(3, 65, 26, 2) * 12
    assert torch.allclose(shifted(x), plain(0.4 * x), atol=1e-4)


def test_audio_live_is_one_for_a_fresh_net_and_zero_for_a_deaf_one():
    agent, _ = small_nets()
    batch = random_batch(agent, None)
    live = audio_live(agent, batch.obs)
    assert live is not None and 0.5 < live <= 1.0
    with torch.no_grad():
        agent.encoder.audio.cnn[-2].bias.fill_(-1e6)   # every unit of the last Linear below zero: a dead ReLU
    assert audio_live(agent, batch.obs) == 0.0
    stats = PPOLearner(agent, None, PPOConfig()).update(batch)
    assert stats.audio_live == 0.0 and stats.flat()["agent/audio_live"] == 0.0
    assert update_row(24, 1, [], stats)["agent/audio_live"] == 0.0   # in curve.jsonl, so in TensorBoard and reports
    assert float(agent.encoder.audio.cnn[-2].weight.grad.abs().max()) == 0.0    # no gradient: it cannot recover


def test_the_learner_gauge_reports_audio_live():
    from saavn_common.telemetry import LearnerMetrics

    agent, _ = small_nets()
    batch = random_batch(agent, None)
    stats = PPOLearner(agent, None, PPOConfig()).update(batch)
    m = LearnerMetrics("r", "i")
    try:
        m.record_ppo(0.1, 24, 1, stats)
        assert m.registry.get_sample_value("saavn_learner_audio_live_ratio") \
            == stats.audio_live
    finally:
        m.close()
