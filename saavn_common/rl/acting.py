"""One-step action selection for rollouts (adds and removes the T=1 time axis around the sequence networks)."""

from __future__ import annotations

from typing import Mapping

import torch
from torch import Tensor, nn
from torch.distributions import Categorical

from .networks import HEADS


def _step(obs: Mapping[str, Tensor]) -> dict[str, Tensor]:
    return {k: v.unsqueeze(0) for k, v in obs.items()}


@torch.no_grad()
def act_agent(agent: nn.Module, obs: Mapping[str, Tensor], hidden: Tensor, masks: Tensor,
              deterministic: bool = False) -> dict[str, Tensor]:
    """obs (B, ...), hidden (B, H), masks (B,) → action (B,), logp (B,), value (B,), hidden (B, H), logits (B, A)."""
    logits, value, h = agent(_step(obs), hidden, masks.unsqueeze(0))
    logits, value = logits[0], value[0]
    dist = Categorical(logits=logits)
    action = logits.argmax(-1) if deterministic else dist.sample()
    return {"action": action, "logp": dist.log_prob(action), "value": value, "hidden": h, "logits": logits}


@torch.no_grad()
def agent_value(agent: nn.Module, obs: Mapping[str, Tensor], hidden: Tensor, masks: Tensor) -> Tensor:
    """V(s) for bootstrapping the last step of a rollout."""
    _, value, _ = agent(_step(obs), hidden, masks.unsqueeze(0))
    return value[0]


@torch.no_grad()
def act_attacker(attacker: nn.Module, obs: Mapping[str, Tensor], hidden: Tensor, masks: Tensor,
                 prev_action: Tensor, deterministic: bool = False) -> dict[str, Tensor]:
    """obs (B, ...), hidden (B, N, H), masks (B,), prev_action (B, N, 3) → action/logp/value (B, N, 3), hidden."""
    logits, values, h = attacker(_step(obs), hidden, masks.unsqueeze(0), prev_action.unsqueeze(0))
    actions, logps = [], []
    for k in HEADS:
        lg = logits[k][0]
        dist = Categorical(logits=lg)
        a = lg.argmax(-1) if deterministic else dist.sample()
        actions.append(a)
        logps.append(dist.log_prob(a))
    return {"action": torch.stack(actions, -1), "logp": torch.stack(logps, -1), "value": values[0], "hidden": h}

