"""Generalised advantage estimation (Schulman et al. 2016) on time-major tensors.

One call per branch: the agent uses the environment reward r, every attacker head uses −r (zero-sum game,
paper Sec. 3.1: R^ω = r, R^ν = −r), each with its own critic's values.
"""

from __future__ import annotations

import torch
from torch import Tensor


def gae(rewards: Tensor, values: Tensor, dones: Tensor, bootstrap: Tensor, gamma: float, lam: float
        ) -> tuple[Tensor, Tensor]:
    """Advantages Â_t and returns Â_t + V_t.

    rewards (T, B, ...) — reward received after the action at step t;
    values (T, B, ...) — V(s_t) under the behaviour policy;
    dones (T, B) — the episode ended after step t (no bootstrap across it); broadcast over trailing axes;
    bootstrap (B, ...) — V(s_T), the value of the observation following the last step.

    δ_t = r_t + γ·(1−done_t)·V_{t+1} − V_t;  Â_t = δ_t + γλ·(1−done_t)·Â_{t+1}.
    """
    T = rewards.shape[0]
    nonterminal = 1.0 - dones.to(values.dtype)
    while nonterminal.dim() < values.dim():
        nonterminal = nonterminal.unsqueeze(-1)
    adv = torch.zeros_like(values)
    last = torch.zeros_like(bootstrap, dtype=values.dtype)
    for t in reversed(range(T)):
        next_value = bootstrap if t == T - 1 else values[t + 1]
        delta = rewards[t] + gamma * nonterminal[t] * next_value - values[t]
        last = delta + gamma * lam * nonterminal[t] * last
        adv[t] = last
    return adv, adv + values
