"""Chunks sampled by older weights, made usable by the current ones (the learner's ``dist.stale_chunks`` modes).

Both modes replay the chunk's T+1 observations through today's recurrent nets from the chunk's initial hidden
states (the same masks, so the same episodes), because a worker's values and log-probs belong to the weights it
had when it sampled:

* ``correct`` (:func:`revalue_chunk`): today's critics re-estimate V(s_t) and the bootstrap V(s_T); the logged
  behaviour log-probs μ stay, so PPO's ratio π_θ/μ is the policy's importance weight, clipped at 1 ± ε.
* ``vtrace`` (:func:`vtrace_chunk`): also today's log-probs π_prox(a_t|s_t) of the logged actions, which become the
  PPO "old" policy (decoupled PPO: the clip is taken around the policy the update starts from, so a stale chunk's
  ratio starts at 1 like a fresh one's), and truncated importance weights ρ_t = min(1, π_prox/μ) that
  ``ppo.gae`` folds into the advantages V-trace's way (Espeholt et al. 2018, Eq. 1 with c_t = λ·ρ_t; ρ̄ = c̄ = 1):
  Â_t = ρ_t·δ_t + γλ·ρ_t·Â_{t+1}, returns Â_t + V_t = the V-trace target v_t. At ρ ≡ 1 (a chunk of the current
  weights) both are exactly GAE and PPO.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch
from torch.distributions import Categorical

from ..bus.wire import TrajectoryChunk
from ..env.config import HEADS

RHO_ARRAYS = {"agent_rho": "agent_logp", "attacker_rho": "attacker_logp"}
"""The (T, B, ...) importance weights a ``vtrace`` chunk carries, each shaped like the log-probs it weighs."""


def _replay(c: TrajectoryChunk, agent: torch.nn.Module, attacker: torch.nn.Module | None,
            device: torch.device | str) -> dict[str, Any]:
    """The current nets over the chunk's T+1 steps: agent logits/values and attacker logits/values (tensors)."""
    a = c.arrays
    masks = np.concatenate([a["masks"], (~a["dones"][-1:]).astype(np.float32)])   # (T+1, B)
    m = torch.from_numpy(masks).to(device)
    obs = {k: torch.from_numpy(np.array(v)).to(device) for k, v in c.obs.items()}
    logits, v, _ = agent(obs, torch.from_numpy(np.array(a["agent_hidden0"])).to(device), m)
    out: dict[str, Any] = {"agent_logits": logits, "agent_value": v}
    if attacker is not None and "attacker_action" in a:
        last = np.where(a["dones"][-1][:, None, None], -1, a["attacker_action"][-1])  # prev action entering step T
        prev = np.concatenate([a["attacker_prev_action"], last[None]]).astype(np.int64)
        out["attacker_logits"], out["attacker_value"], _ = attacker(
            obs, torch.from_numpy(np.array(a["attacker_hidden0"])).to(device), m, torch.from_numpy(prev).to(device))
    return out


def _np(x: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(x.float().cpu().numpy())


def _values(c: TrajectoryChunk, r: dict[str, Any]) -> dict[str, np.ndarray]:
    T = c.T
    v = _np(r["agent_value"])
    out = {"agent_value": v[:T], "agent_bootstrap": np.ascontiguousarray(v[T])}
    if "attacker_value" in r:
        av = _np(r["attacker_value"])                                                   # (T+1, B, N, 3)
        out.update(attacker_value=av[:T], attacker_bootstrap=np.ascontiguousarray(av[T]))
    return out


@torch.no_grad()
def revalue_chunk(c: TrajectoryChunk, agent: torch.nn.Module, attacker: torch.nn.Module | None,
                  device: torch.device | str = "cpu") -> TrajectoryChunk:
    """``stale_chunks=correct``: today's values and bootstraps; the behaviour log-probs stay."""
    return dataclasses.replace(c, arrays={**c.arrays, **_values(c, _replay(c, agent, attacker, device))})


def _rho(logp: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """min(1, π/μ), computed in log space (a head that moved far gives 0 or 1, never an overflow). ρ̄ = c̄ = 1 is
    fixed: ``ppo.gae`` uses the same ρ as V-trace's trace cut c/λ, which must not exceed 1."""
    return np.minimum(1.0, np.exp(np.clip(logp - mu, -50.0, 50.0))).astype(np.float32)


def _logp(logits: torch.Tensor, actions: np.ndarray, T: int) -> torch.Tensor:
    return Categorical(logits=logits[:T]).log_prob(torch.from_numpy(np.array(actions, np.int64)).to(logits.device))


@torch.no_grad()
def vtrace_chunk(c: TrajectoryChunk, agent: torch.nn.Module, attacker: torch.nn.Module | None,
                 device: torch.device | str = "cpu") -> TrajectoryChunk:
    """``stale_chunks=vtrace``: today's values, today's log-probs as PPO's old policy, and ρ_t = min(1, π/μ)."""
    a, T = c.arrays, c.T
    r = _replay(c, agent, attacker, device)
    out = {**a, **_values(c, r)}
    lp = _np(_logp(r["agent_logits"], a["agent_action"], T))
    out.update(agent_logp=lp, agent_rho=_rho(lp, a["agent_logp"]))
    if "attacker_logits" in r:
        lps = [_np(_logp(r["attacker_logits"][h], a["attacker_action"][..., i], T)) for i, h in enumerate(HEADS)]
        alp = np.ascontiguousarray(np.stack(lps, -1))                                   # (T, B, N, 3)
        # heads that are not learned (fix/random) log any value: their weight is never used (no loss, masked)
        out.update(attacker_logp=alp, attacker_rho=_rho(alp, a["attacker_logp"]))
    return dataclasses.replace(c, arrays=out)
