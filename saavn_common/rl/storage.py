"""Time-major rollout data: the :class:`Batch` the PPO update consumes and the :class:`RolloutStorage` that fills it.

Shapes (T steps, B parallel sequences, N attackers, H hidden units; see docs/architecture.md "Learning API"):

=====================  ==================  =====================================================================
field                  shape               meaning
=====================  ==================  =====================================================================
obs[name]              (T, B, ...)         observation the policies acted on at step t
masks                  (T, B) float32      0.0 where obs[t] starts a new episode (GRU state zeroed before step t)
rewards                (T, B) float32      agent reward r_t after step t (the attacker's is −r_t)
dones                  (T, B) bool         the episode ended after step t
agent_hidden0          (B, H)              agent GRU state before step 0 (before masks[0] is applied)
agent_action           (T, B) int64
agent_logp             (T, B)              log π_old(a_t|s_t) of the behaviour policy
agent_value            (T, B)              V_old(s_t)
agent_bootstrap        (B,)                V_old(s_T) of the observation after the last step
attacker_hidden0       (B, N, H)           attacker GRU states before step 0 (None: no attacker)
attacker_action        (T, B, N, 3)        applied (pos, vol index, cat index)
attacker_prev_action   (T, B, N, 3)        previous applied action (−1 at an episode start)
attacker_logp          (T, B, N, 3)        per-head log π_old (any value for heads that are not learned)
attacker_value         (T, B, N, 3)        per-head critics V^{pos}, V^{vol}, V^{cat}
attacker_bootstrap     (B, N, 3)
attacker_learned       (N, 3) bool         which (attacker, head) pairs are learned; others get no loss
=====================  ==================  =====================================================================

:meth:`Batch.with_advantages` adds ``agent_adv``/``agent_ret`` (T, B) and ``attacker_adv``/``attacker_ret``
(T, B, N, 3) by GAE (agent on r, attacker on −r).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable, Iterator, Mapping

import numpy as np
import torch
from torch import Tensor

from .config import PPOConfig
from .gae import gae

_TB_FIELDS = ("masks", "rewards", "dones", "agent_action", "agent_logp", "agent_value", "agent_adv", "agent_ret",
              "attacker_action", "attacker_prev_action", "attacker_logp", "attacker_value", "attacker_adv",
              "attacker_ret")
"""Fields with leading (T, B) axes (besides obs)."""


def _t(x: object) -> Tensor | None:
    if x is None:
        return None
    if isinstance(x, Tensor):
        return x
    return torch.from_numpy(np.ascontiguousarray(x))


@dataclass
class Batch:
    """Time-major PPO batch; tensors (or numpy arrays turned into tensors by :meth:`from_arrays`)."""

    obs: dict[str, Tensor]
    masks: Tensor
    rewards: Tensor
    dones: Tensor
    agent_hidden0: Tensor
    agent_action: Tensor
    agent_logp: Tensor
    agent_value: Tensor
    agent_bootstrap: Tensor
    attacker_hidden0: Tensor | None = None
    attacker_action: Tensor | None = None
    attacker_prev_action: Tensor | None = None
    attacker_logp: Tensor | None = None
    attacker_value: Tensor | None = None
    attacker_bootstrap: Tensor | None = None
    attacker_learned: Tensor | None = None
    agent_adv: Tensor | None = None
    agent_ret: Tensor | None = None
    attacker_adv: Tensor | None = None
    attacker_ret: Tensor | None = None

    @classmethod
    def from_arrays(cls, **fields: object) -> "Batch":
        """Build from numpy arrays / tensors (zero-copy where possible)."""
        obs = {k: _t(v) for k, v in dict(fields.pop("obs")).items()}  # type: ignore[arg-type]
        return cls(obs=obs, **{k: _t(v) for k, v in fields.items()})  # type: ignore[arg-type]

    @property
    def T(self) -> int:
        return int(self.masks.shape[0])

    @property
    def B(self) -> int:
        return int(self.masks.shape[1])

    @property
    def has_attacker(self) -> bool:
        return self.attacker_action is not None and self.attacker_learned is not None and bool(self.attacker_learned.any())

    def to(self, device: torch.device | str) -> "Batch":
        def mv(x: Tensor | None) -> Tensor | None:
            return None if x is None else x.to(device, non_blocking=True)
        out = {f.name: mv(getattr(self, f.name)) for f in dataclasses.fields(self) if f.name != "obs"}
        return Batch(obs={k: mv(v) for k, v in self.obs.items()}, **out)  # type: ignore[arg-type]

    def total_attacker_value(self, values: Tensor, cfg: PPOConfig) -> Tensor:
        """V^ν = Σ_k w_k V^k / Σ_k w_k over the learned heads k of each attacker: (..., N, 3) → (..., N)."""
        assert self.attacker_learned is not None
        w = torch.tensor([cfg.w_pos, cfg.w_vol, cfg.w_cat], dtype=values.dtype, device=values.device)
        w = w * self.attacker_learned.to(values.device, values.dtype)
        denom = w.sum(-1).clamp_min(1e-12)
        return (values * w).sum(-1) / denom

    def with_advantages(self, cfg: PPOConfig) -> "Batch":
        """GAE(γ, τ) per branch: agent on r with V^ω; each attacker head on −r with its own critic V^j
        (or, with ``cfg.attacker_advantage == 'total'``, with the attacker's total critic V^ν)."""
        adv, ret = gae(self.rewards.float(), self.agent_value.float(), self.dones, self.agent_bootstrap.float(),
                       cfg.gamma, cfg.gae_lambda)
        out = dataclasses.replace(self, agent_adv=adv, agent_ret=ret)
        if self.attacker_value is not None and self.attacker_learned is not None:
            values = self.attacker_value.float()
            boot = self.attacker_bootstrap.float()
            neg_r = (-self.rewards.float())[:, :, None, None].expand_as(values)  # zero-sum: R^ν = −r
            a_adv, a_ret = gae(neg_r, values, self.dones, boot, cfg.gamma, cfg.gae_lambda)
            if cfg.attacker_advantage == "total":
                tv = self.total_attacker_value(values, cfg)
                tb = self.total_attacker_value(boot, cfg)
                t_adv, _ = gae(neg_r[..., 0], tv, self.dones, tb, cfg.gamma, cfg.gae_lambda)
                a_adv = t_adv.unsqueeze(-1).expand_as(values).contiguous()
            out = dataclasses.replace(out, attacker_adv=a_adv, attacker_ret=a_ret)
        return out

    def _map(self, tb: Callable[[Tensor], Tensor], other: Callable[[str, Tensor], Tensor | None]) -> "Batch":
        """A new Batch with ``tb`` applied to every (T, B, ...) tensor (obs included) and ``other`` to the
        rest (initial hidden states, bootstraps); ``attacker_learned`` and absent fields are kept as they are."""
        kw: dict[str, object] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if v is None or f.name == "attacker_learned":
                kw[f.name] = v
            elif f.name == "obs":
                kw[f.name] = {k: tb(x) for k, x in v.items()}
            elif f.name in _TB_FIELDS:
                kw[f.name] = tb(v)
            else:
                kw[f.name] = other(f.name, v)
        return Batch(**kw)  # type: ignore[arg-type]

    def select_envs(self, idx: Tensor) -> "Batch":
        """Whole sequences of the chosen env columns, with their initial hidden states."""
        return self._map(lambda x: x[:, idx], lambda _name, x: x[idx])  # hidden0 / bootstrap: leading B axis

    def flatten_steps(self) -> "Batch":
        """(T, B) → (1, T·B) for feed-forward policies: every step becomes its own length-1 sequence."""
        T, B = self.T, self.B

        def other(name: str, v: Tensor) -> Tensor | None:
            if name in ("agent_hidden0", "attacker_hidden0"):
                if v.shape[-1] != 0:
                    raise ValueError("flatten_steps is only valid for feed-forward policies (hidden size 0)")
                return v.new_zeros((T * B, *v.shape[1:]))
            return None  # bootstraps are only needed before flattening (GAE)
        out = self._map(lambda x: x.reshape(1, T * B, *x.shape[2:]), other)
        out.masks = torch.ones_like(out.masks)
        return out

    def minibatches(self, num: int, recurrent: bool, generator: torch.Generator | None = None) -> Iterator["Batch"]:
        """Recurrent: split the B sequences into ``num`` groups, each kept whole (T steps, its initial hidden states
        and masks). Feed-forward: shuffle all T·B steps into ``num`` groups."""
        if recurrent:
            if num > self.B:
                raise ValueError(f"{num} recurrent minibatches need at least {num} sequences (have {self.B})")
            perm = torch.randperm(self.B, generator=generator)
            for chunk in perm.chunk(num):
                yield self.select_envs(chunk.to(self.masks.device))
        else:
            flat = self.flatten_steps()
            perm = torch.randperm(flat.B, generator=generator)
            for chunk in perm.chunk(num):
                yield flat.select_envs(chunk.to(self.masks.device))


class RolloutStorage:
    """Fixed-size (T, B) buffers filled step by step by an in-process trainer, producing a :class:`Batch`."""

    def __init__(self, T: int, B: int, obs_spec: Mapping[str, tuple[tuple[int, ...], object]], agent_hidden: int,
                 num_attackers: int = 0, attacker_hidden: int = 0, device: torch.device | str = "cpu") -> None:
        self.T, self.B, self.N = T, B, num_attackers
        dev = torch.device(device)
        self.obs = {k: torch.zeros((T, B, *shape), dtype=torch.from_numpy(np.zeros(0, dtype=dt)).dtype, device=dev)
                    for k, (shape, dt) in obs_spec.items()}
        z = lambda *s, dt=torch.float32: torch.zeros(s, dtype=dt, device=dev)  # noqa: E731
        self.masks = z(T, B)
        self.rewards = z(T, B)
        self.dones = z(T, B, dt=torch.bool)
        self.agent_hidden0 = z(B, agent_hidden)
        self.agent_action = z(T, B, dt=torch.long)
        self.agent_logp = z(T, B)
        self.agent_value = z(T, B)
        self.agent_bootstrap = z(B)
        if num_attackers:
            self.attacker_hidden0 = z(B, num_attackers, attacker_hidden)
            self.attacker_action = z(T, B, num_attackers, 3, dt=torch.long)
            self.attacker_prev_action = z(T, B, num_attackers, 3, dt=torch.long)
            self.attacker_logp = z(T, B, num_attackers, 3)
            self.attacker_value = z(T, B, num_attackers, 3)
            self.attacker_bootstrap = z(B, num_attackers, 3)
        self.step = 0

    def insert(self, obs: Mapping[str, Tensor], masks: Tensor, agent: Mapping[str, Tensor], reward: Tensor,
               done: Tensor, attacker: Mapping[str, Tensor] | None = None) -> None:
        """Store step ``self.step``: the obs acted on, its mask, the agent's action/logp/value, the reward and done
        that followed, and optionally the attacker's applied action/prev action/logp/values."""
        t = self.step
        for k, v in obs.items():
            self.obs[k][t].copy_(v)
        self.masks[t].copy_(masks)
        self.agent_action[t].copy_(agent["action"])
        self.agent_logp[t].copy_(agent["logp"])
        self.agent_value[t].copy_(agent["value"])
        self.rewards[t].copy_(reward)
        self.dones[t].copy_(done)
        if attacker is not None and self.N:
            self.attacker_action[t].copy_(attacker["action"])
            self.attacker_prev_action[t].copy_(attacker["prev_action"])
            self.attacker_logp[t].copy_(attacker["logp"])
            self.attacker_value[t].copy_(attacker["value"])
        self.step += 1

    def batch(self, agent_bootstrap: Tensor, attacker_bootstrap: Tensor | None = None,
              attacker_learned: Tensor | None = None) -> Batch:
        if self.step != self.T:
            raise RuntimeError(f"rollout has {self.step} of {self.T} steps")
        self.agent_bootstrap.copy_(agent_bootstrap)
        kw: dict[str, object] = dict(obs=dict(self.obs), masks=self.masks, rewards=self.rewards, dones=self.dones,
                                     agent_hidden0=self.agent_hidden0, agent_action=self.agent_action,
                                     agent_logp=self.agent_logp, agent_value=self.agent_value,
                                     agent_bootstrap=self.agent_bootstrap)
        if self.N:
            assert attacker_bootstrap is not None
            self.attacker_bootstrap.copy_(attacker_bootstrap)
            kw.update(attacker_hidden0=self.attacker_hidden0, attacker_action=self.attacker_action,
                      attacker_prev_action=self.attacker_prev_action, attacker_logp=self.attacker_logp,
                      attacker_value=self.attacker_value, attacker_bootstrap=self.attacker_bootstrap,
                      attacker_learned=attacker_learned)
        return Batch(**kw)  # type: ignore[arg-type]

    def reset(self, agent_hidden0: Tensor, attacker_hidden0: Tensor | None = None) -> None:
        """Start a new rollout from these hidden states (the final states of the previous one)."""
        self.step = 0
        self.agent_hidden0.copy_(agent_hidden0)
        if self.N and attacker_hidden0 is not None:
            self.attacker_hidden0.copy_(attacker_hidden0)
