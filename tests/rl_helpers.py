"""Small synthetic observation specs and batches shared by the tests/test_rl_*.py files."""

from __future__ import annotations

import numpy as np
import torch

from saavn_common.rl.config import ModelConfig
from saavn_common.rl.networks import AgentNet, AttackerPolicy
from saavn_common.rl.trajectory import Batch

# pytest-xdist runs two workers on two cores: more torch threads only oversubscribe them
torch.set_num_threads(1)

SPEC = {"depth": ((40, 40, 1), np.dtype(np.float32)), "spectrogram": ((65, 26, 2), np.dtype(np.float32))}
HEAD_SIZES = {"pos": 4, "vol": 11, "cat": 5}


def small_nets(num_attackers: int = 1, **model_kw) -> tuple[AgentNet, AttackerPolicy]:
    torch.manual_seed(0)
    cfg = ModelConfig(**{**ModelConfig.preset("small").__dict__, **model_kw})
    return AgentNet(SPEC, cfg), AttackerPolicy(SPEC, cfg, HEAD_SIZES, num_attackers)


def random_batch(agent: AgentNet, attacker: AttackerPolicy | None, T: int = 6, B: int = 4, N: int = 1,
                 learned: tuple[bool, bool, bool] = (True, True, True), seed: int = 0) -> Batch:
    """A batch whose old log-probs/values come from the given nets (as a real rollout's would)."""
    g = torch.Generator().manual_seed(seed)
    obs = {"depth": torch.rand(T, B, 40, 40, 1, generator=g), "spectrogram": torch.rand(T, B, 65, 26, 2, generator=g)}
    masks = torch.ones(T, B)
    masks[3, 1] = 0.0
    dones = torch.zeros(T, B, dtype=torch.bool)
    dones[2, 1] = True
    h0 = torch.randn(B, agent.hidden_size, generator=g) * 0.1
    with torch.no_grad():
        logits, values, _ = agent(obs, h0, masks)
    act = torch.distributions.Categorical(logits=logits).sample()
    logp = torch.distributions.Categorical(logits=logits).log_prob(act)
    kw = dict(obs=obs, masks=masks, rewards=torch.randn(T, B, generator=g), dones=dones, agent_hidden0=h0,
              agent_action=act, agent_logp=logp, agent_value=values, agent_bootstrap=torch.randn(B, generator=g))
    if attacker is not None:
        ah0 = torch.randn(B, N, attacker.hidden_size, generator=g) * 0.1
        prev = torch.randint(0, 4, (T, B, N, 3), generator=g)
        with torch.no_grad():
            alog, avals, _ = attacker(obs, ah0, masks, prev)
        acts, lps = [], []
        for k in ("pos", "vol", "cat"):
            d = torch.distributions.Categorical(logits=alog[k])
            a = d.sample()
            acts.append(a)
            lps.append(d.log_prob(a))
        kw.update(attacker_hidden0=ah0, attacker_action=torch.stack(acts, -1), attacker_prev_action=prev,
                  attacker_logp=torch.stack(lps, -1), attacker_value=avals,
                  attacker_bootstrap=torch.randn(B, N, 3, generator=g),
                  attacker_learned=torch.tensor([learned] * N))
    return Batch(**kw)
