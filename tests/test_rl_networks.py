import dataclasses

import numpy as np
import pytest
import torch

from saavn_common.errors import ConfigError
from saavn_common.rl.config import ModelConfig
from saavn_common.rl.networks import AgentNet, AttackerPolicy, count_parameters

from rl_helpers import HEAD_SIZES, SPEC, small_nets

REPLICA_SPEC = {"depth": ((128, 128, 1), np.float32), "spectrogram": ((65, 69, 2), np.float32)}


def test_default_agent_has_about_4_3_million_parameters():
    n = count_parameters(AgentNet(REPLICA_SPEC, ModelConfig()))
    # visual 1.25 M + audio 0.73 M + GRU(1024→512) 2.36 M + heads: 4,346,693 exactly
    assert n == 4_346_693
    assert 4.2e6 < n < 4.4e6


def test_av_nav_layer_shapes():
    net = AgentNet(REPLICA_SPEC, ModelConfig())
    convs = [m for m in net.encoder.visual.cnn if isinstance(m, torch.nn.Conv2d)]
    assert [(c.out_channels, c.kernel_size, c.stride) for c in convs] == [
        (32, (8, 8), (4, 4)), (64, (4, 4), (2, 2)), (64, (3, 3), (2, 2))]
    aconvs = [m for m in net.encoder.audio.cnn if isinstance(m, torch.nn.Conv2d)]
    assert [c.stride for c in aconvs] == [(4, 4), (2, 2), (1, 1)]
    small = AgentNet(SPEC, ModelConfig())          # 65×26 spectrogram: a side < 30
    aconvs = [m for m in small.encoder.audio.cnn if isinstance(m, torch.nn.Conv2d)]
    assert [(c.kernel_size, c.stride) for c in aconvs] == [((5, 5), (2, 2)), ((3, 3), (2, 2)), ((3, 3), (1, 1))]
    assert net.actor.out_features == 4 and net.critic.out_features == 1
    assert net.core.gru.input_size == 1024 and net.core.gru.hidden_size == 512


def test_rgbd_input_divides_rgb_by_255_and_stacks_depth():
    spec = {**SPEC, "rgb": ((40, 40, 3), np.uint8)}
    net = AgentNet(spec, dataclasses.replace(ModelConfig.preset("small"), visual="rgbd"))
    assert net.encoder.visual.cnn[0].in_channels == 4
    seen = []
    net.encoder.visual.cnn[0].register_forward_hook(lambda m, inp, out: seen.append(inp[0]))
    obs = {"rgb": torch.full((2, 40, 40, 3), 255, dtype=torch.uint8), "depth": torch.full((2, 40, 40, 1), 0.25)}
    net.encoder.visual(obs)
    x = seen[0]
    assert x.shape == (2, 4, 40, 40)
    assert torch.allclose(x[:, :3], torch.ones(2, 3, 40, 40)) and torch.allclose(x[:, 3], torch.full((2, 40, 40), 0.25))


def test_multiply_fusion_shapes():
    cfg = dataclasses.replace(ModelConfig(), fusion="multiply")
    net = AgentNet(REPLICA_SPEC, cfg)
    assert net.encoder.out_size == 512 and net.core.gru.input_size == 512
    T, B = 3, 2
    obs = {"depth": torch.rand(T, B, 128, 128, 1), "spectrogram": torch.rand(T, B, 65, 69, 2)}
    emb = net.encoder({k: v.reshape(T * B, *v.shape[2:]) for k, v in obs.items()})
    assert emb.shape == (T * B, 512)
    logits, value, h = net(obs, net.initial_hidden(B), torch.ones(T, B))
    assert logits.shape == (T, B, 4) and value.shape == (T, B) and h.shape == (B, 512)
    with pytest.raises(ConfigError):
        from saavn_common import config as cfgmod
        cfgmod.from_dict(ModelConfig, {"fusion": "multiply", "audio_size": 256})


def test_masks_reset_the_recurrent_state():
    agent, _ = small_nets()
    T, B = 4, 2
    obs = {"depth": torch.rand(T, B, 40, 40, 1), "spectrogram": torch.rand(T, B, 65, 26, 2)}
    masks = torch.ones(T, B)
    masks[2, 0] = 0.0
    h0 = torch.randn(B, agent.hidden_size)
    full, _, _ = agent(obs, h0, masks)
    # env 0 from step 2 on must equal a fresh run from a zero state on steps 2..3
    tail, _, _ = agent({k: v[2:, :1] for k, v in obs.items()}, torch.zeros(1, agent.hidden_size), torch.ones(2, 1))
    assert torch.allclose(full[2:, :1], tail, atol=1e-6)
    # env 1 is unaffected by env 0's reset: it equals a run on its own column
    own, _, _ = agent({k: v[:, 1:] for k, v in obs.items()}, h0[1:], masks[:, 1:])
    assert torch.allclose(full[:, 1:], own, atol=1e-6)


def test_attacker_heads_and_critics_shapes_separate_and_shared():
    T, B, N = 3, 2, 2
    obs = {"depth": torch.rand(T, B, 40, 40, 1), "spectrogram": torch.rand(T, B, 65, 26, 2)}
    prev = torch.full((T, B, N, 3), -1, dtype=torch.long)
    for sharing in ("separate", "shared"):
        _, att = small_nets(num_attackers=N, attacker_sharing=sharing)
        assert len(att.nets) == (N if sharing == "separate" else 1)
        logits, values, h = att(obs, att.initial_hidden(B), torch.ones(T, B), prev)
        assert {k: tuple(v.shape) for k, v in logits.items()} == {
            "pos": (T, B, N, 4), "vol": (T, B, N, 11), "cat": (T, B, N, HEAD_SIZES["cat"])}
        assert values.shape == (T, B, N, 3) and h.shape == (B, N, att.hidden_size)
    # shared weights still tell attackers apart through the id input
    assert not torch.allclose(logits["pos"][:, :, 0], logits["pos"][:, :, 1])


def test_category_mask_removes_disallowed_sounds():
    _, att = small_nets()
    att.set_category_mask(np.array([True, False, True, False, False]))
    obs = {"depth": torch.rand(1, 3, 40, 40, 1), "spectrogram": torch.rand(1, 3, 65, 26, 2)}
    logits, _, _ = att(obs, att.initial_hidden(3), torch.ones(1, 3))
    p = torch.softmax(logits["cat"], -1)
    assert float(p[..., [1, 3, 4]].max().detach()) == 0.0


def test_attacker_policy_rejects_zero_attackers():
    with pytest.raises(ConfigError):
        AttackerPolicy(SPEC, ModelConfig.preset("small"), HEAD_SIZES, 0)
