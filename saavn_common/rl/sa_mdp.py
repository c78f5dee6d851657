"""SA-MDP baseline adapted to sound (paper Sec. 3.1 and 'Baselines'): δ^adv = argmax_{‖δ‖∞ ≤ ε}
KL[π^ω(·|s) ‖ π^ω(·|s+δ)] on the spectrogram only (the visual input is untouched), found by projected gradient
ascent (sign steps, projection onto the ε-ball). Used (a) on the rollouts — the agent acts on s+δ — and optionally
(b) as SA-PPO's regulariser κ·KL(π(·|s) ‖ π(·|s+δ)) in L^ω.
"""

from __future__ import annotations

from typing import Mapping

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from .config import PPOConfig
from .trajectory import Batch

KEY = "spectrogram"


def _kl(logp_clean: Tensor, logits_adv: Tensor) -> Tensor:
    """KL(p ‖ q) per element, p given as log-probabilities, q as logits."""
    return (logp_clean.exp() * (logp_clean - F.log_softmax(logits_adv, -1))).sum(-1)


def pgd_delta(agent: nn.Module, obs: Mapping[str, Tensor], hidden0: Tensor, masks: Tensor, eps: float, steps: int,
              step_frac: float, generator: torch.Generator | None = None) -> Tensor:
    """δ (same shape as obs['spectrogram'], (T, B, ...)) with ‖δ‖∞ ≤ ε maximising the mean KL over the sequence."""
    spec = obs[KEY]
    if eps <= 0 or steps <= 0:
        return torch.zeros_like(spec)
    with torch.no_grad():
        logp_clean = F.log_softmax(agent(obs, hidden0, masks)[0], -1)
    # random start: at δ = 0 the KL is at its minimum and its gradient is zero
    noise = torch.rand(spec.shape, generator=generator, dtype=spec.dtype).to(spec.device)
    delta = (noise * 2 - 1) * eps
    step = step_frac * eps
    for _ in range(steps):
        delta.requires_grad_(True)
        logits = agent({**obs, KEY: spec + delta}, hidden0, masks)[0]
        kl = _kl(logp_clean, logits).mean()
        (grad,) = torch.autograd.grad(kl, delta)
        delta = (delta.detach() + step * grad.sign()).clamp(-eps, eps)   # ascent step, then project onto the ball
    return delta.detach()


def perturb_step(agent: nn.Module, obs: Mapping[str, Tensor], hidden: Tensor, masks: Tensor, cfg: PPOConfig,
                 generator: torch.Generator | None = None) -> dict[str, Tensor]:
    """One rollout step's adversarial observation: obs (B, ...), hidden (B, H), masks (B,) → obs with s+δ."""
    seq = {k: v.unsqueeze(0) for k, v in obs.items()}
    delta = pgd_delta(agent, seq, hidden, masks.unsqueeze(0), cfg.sa_epsilon, cfg.sa_steps, cfg.sa_step_size,
                      generator)
    return {**obs, KEY: obs[KEY] + delta[0]}


def make_regularizer(cfg: PPOConfig):
    """SA-PPO regulariser on a minibatch: KL(π(·|s) ‖ π(·|s+δ^adv)), π(·|s) held fixed."""

    def regularizer(agent: nn.Module, mb: Batch) -> Tensor:
        delta = pgd_delta(agent, mb.obs, mb.agent_hidden0, mb.masks, cfg.sa_epsilon, cfg.sa_steps, cfg.sa_step_size)
        with torch.no_grad():
            logp_clean = F.log_softmax(agent(mb.obs, mb.agent_hidden0, mb.masks)[0], -1)
        logits = agent({**mb.obs, KEY: mb.obs[KEY] + delta}, mb.agent_hidden0, mb.masks)[0]
        return _kl(logp_clean, logits).mean()

    return regularizer
