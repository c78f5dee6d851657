"""One trajectory layout end to end: a rollout fills a chunk, chunks become the PPO :class:`Batch`.

The arrays of a ``wire.TrajectoryChunk`` are the fields of :class:`Batch`, by name and layout (T steps, B envs,
N attackers, H hidden units; the table is ``bus/codec.py:CHUNK_ARRAYS``):

=====================  ==================  =====================================================================
field                  shape               meaning
=====================  ==================  =====================================================================
obs[name]              (T(+1), B, ...)     observation acted on at step t (a chunk also holds the one after T)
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
attacker_learned       (N, 3) bool         (Batch only) which (attacker, head) pairs are learned; others get no loss
agent_rho              (T, B)              (Batch only, ``stale_chunks=vtrace``) truncated importance weights
attacker_rho           (T, B, N, 3)        (Batch only, ``stale_chunks=vtrace``) the same per attacker head
=====================  ==================  =====================================================================

A sim worker and the local trainer fill a :class:`RolloutStorage` the same way; the worker sends
``storage.chunk(...)``, and both trainers build their batch with :func:`batch_from_chunks` (the learner from
several workers' chunks, concatenated along B). ``rl/ppo.py:with_advantages`` adds ``agent_adv``/``agent_ret``
(T, B) and ``attacker_adv``/``attacker_ret`` (T, B, N, 3).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

from ..bus.wire import CHUNK_ARRAYS, ChunkSpec, TrajectoryChunk
from ..env.config import HEADS
from .offpolicy import RHO_ARRAYS

_TB_FIELDS = {k for k, (lead, _) in CHUNK_ARRAYS.items() if lead == "T"} | {
    "agent_adv", "agent_ret", "attacker_adv", "attacker_ret", *RHO_ARRAYS}
"""Fields with leading (T, B) axes (besides obs)."""


def chunk_spec(obs_spec: Mapping, head_sizes: Mapping[str, int], num_attackers: int, T: int, hidden_size: int,
               agent_actions: int = 4, **kw: Any) -> ChunkSpec:
    """The run's ChunkSpec from its env spaces (attacker heads in HEADS order)."""
    sizes = tuple(int(head_sizes[h]) for h in HEADS) if num_attackers else ()
    return ChunkSpec(obs=dict(obs_spec), T=T, hidden_size=hidden_size, num_attackers=num_attackers,
                     head_sizes=sizes, agent_actions=agent_actions, **kw)


@dataclass
class Batch:
    """Time-major PPO batch of tensors (see the module table)."""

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
    agent_rho: Tensor | None = None
    """min(1, π_prox/μ) of a stale chunk's steps (rl/offpolicy.py; None: every step on-policy)."""
    attacker_rho: Tensor | None = None
    agent_adv: Tensor | None = None
    agent_ret: Tensor | None = None
    attacker_adv: Tensor | None = None
    attacker_ret: Tensor | None = None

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
        return self._map(lambda x: x.to(device, non_blocking=True), lambda _n, x: x.to(device, non_blocking=True))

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


def _np(t: Tensor) -> np.ndarray:
    return t.detach().cpu().numpy()


class RolloutStorage:
    """Fills one chunk's arrays step by step (T × B, the ChunkSpec's layout); every rollout gets fresh arrays, so a
    chunk handed out never aliases the next rollout."""

    def __init__(self, spec: ChunkSpec, B: int) -> None:
        self.spec, self.T, self.B, self.N = spec, spec.T, B, spec.num_attackers
        self.step = 0
        self.obs, self.arrays = spec.empty(B)

    def reset(self, agent_hidden0: Tensor, attacker_hidden0: Tensor | None = None) -> None:
        """Start a new rollout from these hidden states (the final states of the previous one)."""
        self.step = 0
        self.obs, self.arrays = self.spec.empty(self.B)
        self.arrays["agent_hidden0"][:] = _np(agent_hidden0)
        if self.N and attacker_hidden0 is not None:
            self.arrays["attacker_hidden0"][:] = _np(attacker_hidden0)

    def insert(self, obs: Mapping[str, Tensor], masks: Tensor, agent: Mapping[str, Tensor], reward: np.ndarray,
               done: np.ndarray, attacker: Mapping[str, Tensor] | None = None) -> None:
        """Store step ``self.step``: the obs acted on, its mask, the agent's action/logp/value, the reward and done
        that followed, and optionally the attacker's applied action/prev action/logp/values."""
        t, a = self.step, self.arrays
        for k, v in obs.items():
            self.obs[k][t] = _np(v)
        a["masks"][t] = _np(masks)
        a["agent_action"][t] = _np(agent["action"])
        a["agent_logp"][t] = _np(agent["logp"])
        a["agent_value"][t] = _np(agent["value"])
        a["rewards"][t] = reward
        a["dones"][t] = done
        if attacker is not None and self.N:
            for name in ("action", "prev_action", "logp", "value"):
                a[f"attacker_{name}"][t] = _np(attacker[name])
        self.step += 1

    def finish(self, next_obs: Mapping[str, Tensor], agent_boot: Tensor, attacker_boot: Tensor | None) -> None:
        """The observation after the last step and its bootstrap values V(s_T)."""
        if self.step != self.T:
            raise RuntimeError(f"rollout has {self.step} of {self.T} steps")
        for k, v in next_obs.items():
            self.obs[k][self.T] = _np(v)
        self.arrays["agent_bootstrap"][:] = _np(agent_boot)
        if self.N:
            assert attacker_boot is not None
            self.arrays["attacker_bootstrap"][:] = _np(attacker_boot)

    def chunk(self, *, run_id: str = "local", worker_id: str = "local", seq: int = 0, policy_version: int = 0,
              episodes: Sequence[dict[str, Any]] = (), policy_epoch: int = 0) -> TrajectoryChunk:
        """The finished rollout as a wire chunk (its arrays are this rollout's; the next ``reset`` makes new ones)."""
        return TrajectoryChunk(run_id=run_id, worker_id=worker_id, seq=seq, policy_version=policy_version,
                               policy_epoch=policy_epoch, obs=self.obs, arrays=self.arrays,
                               episodes=[dict(e) for e in episodes])


def _tensor(arrays: list[np.ndarray], axis: int) -> Tensor:
    if len(arrays) > 1:
        return torch.from_numpy(np.concatenate(arrays, axis=axis))  # one copy out of the wire views
    a = arrays[0]
    # a worker's own (writable) chunk is used in place; read-only wire views are copied once
    return torch.from_numpy(a if a.flags.writeable and a.flags.c_contiguous else np.array(a))


def batch_from_chunks(chunks: Sequence[TrajectoryChunk], attacker_learned: Tensor | None = None) -> Batch:
    """Concatenate chunks along B (each a whole sequence with its own hidden0 and bootstrap) into a PPO Batch."""
    if not chunks:
        raise ValueError("no chunks to batch")
    T = chunks[0].T
    kw: dict[str, Any] = {"obs": {k: _tensor([c.obs[k][:T] for c in chunks], 1) for k in chunks[0].obs}}
    for name in CHUNK_ARRAYS:
        if name in chunks[0].arrays:
            kw[name] = _tensor([c.arrays[name] for c in chunks], 1 if CHUNK_ARRAYS[name][0] == "T" else 0)
    for rho, like in RHO_ARRAYS.items():  # dist.stale_chunks=vtrace: weights of the stale chunks, 1 for fresh ones
        if any(rho in c.arrays for c in chunks) and like in kw:
            kw[rho] = _tensor([c.arrays[rho] if rho in c.arrays else np.ones_like(c.arrays[like], np.float32)
                               for c in chunks], 1)
    if "attacker_action" in kw:
        kw["attacker_learned"] = attacker_learned
    return Batch(**kw)
