"""Rollouts ↔ wire trajectory chunks ↔ the learner's :class:`Batch` (the glue of the distributed actor-learner).

A worker fills a :class:`RolloutStorage` with :class:`~saavn_common.rl.actor.RolloutActor` exactly as the local
trainer does, then :func:`chunk_from_rollout` packs it with the bootstrap observation and values (T+1 rows).
The learner concatenates accepted chunks along B with :func:`batch_from_chunks`; with one chunk it reproduces
``RolloutStorage.batch(...)`` number for number (tests/test_learner_assembly.py).

Chunk contents (see ChunkSpec in wire.py): actions["agent"] (T, B); actions[h] / logprobs[h] (T, B, N) for every
attacker head h in HEADS (the *applied* action, and the behaviour log-prob of the sampled one, as the local
storage keeps them); values["agent"] (T+1, B); values["attacker_<h>"] (T+1, B, N);
extras["attacker_prev_action"] (T, B, N, 3) (the previous applied action the attacker was conditioned on).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor

from ..bus.wire import ChunkSpec, TrajectoryChunk
from .networks import HEADS
from .storage import Batch, RolloutStorage

PREV = "attacker_prev_action"


def chunk_spec(obs_spec: dict, head_sizes: dict[str, int], num_attackers: int, T: int, hidden_size: int,
               max_envs: int = 1024) -> ChunkSpec:
    extras = {PREV: ((num_attackers, 3), np.int64)} if num_attackers else {}
    return ChunkSpec.from_env(obs_spec, head_sizes, num_attackers, T=T, hidden_size=hidden_size,
                              attacker_heads=HEADS if num_attackers else (), extras=extras, max_envs=max_envs)


def _view(t: Tensor) -> np.ndarray:
    return t.detach().cpu().numpy()  # shares memory with a CPU tensor: only for inputs of a copying op


def _np(t: Tensor) -> np.ndarray:
    return np.array(_view(t))  # a copy: the chunk must not alias storage the next rollout overwrites


def chunk_from_rollout(st: RolloutStorage, next_obs: dict[str, Tensor], agent_boot: Tensor,
                       attacker_boot: Tensor | None, *, run_id: str, worker_id: str, seq: int, policy_version: int,
                       episodes: Sequence[dict[str, Any]] = (), policy_epoch: int = 0) -> TrajectoryChunk:
    """A full storage (T steps) + the observation after its last step and its bootstrap values → one chunk."""
    if st.step != st.T:
        raise RuntimeError(f"rollout has {st.step} of {st.T} steps")
    obs = {k: np.concatenate([_view(v), _view(next_obs[k])[None]]) for k, v in st.obs.items()}
    hidden = {"agent": _np(st.agent_hidden0).astype(np.float32, copy=False)}
    actions = {"agent": _np(st.agent_action).astype(np.int64, copy=False)}
    logprobs = {"agent": _np(st.agent_logp).astype(np.float32, copy=False)}
    values = {"agent": np.concatenate([_view(st.agent_value), _view(agent_boot)[None]]).astype(np.float32, copy=False)}
    extras: dict[str, np.ndarray] = {}
    if st.N:
        assert attacker_boot is not None
        hidden["attacker"] = _np(st.attacker_hidden0).astype(np.float32, copy=False)
        act, lp = _view(st.attacker_action), _view(st.attacker_logp)  # copied per head below
        val = np.concatenate([_view(st.attacker_value), _view(attacker_boot)[None]]).astype(np.float32, copy=False)
        for k, h in enumerate(HEADS):
            actions[h] = np.array(act[..., k], dtype=np.int64, order="C")
            logprobs[h] = np.array(lp[..., k], dtype=np.float32, order="C")
            values[f"attacker_{h}"] = np.ascontiguousarray(val[..., k])
        extras[PREV] = _np(st.attacker_prev_action).astype(np.int64, copy=False)
    return TrajectoryChunk(run_id=run_id, worker_id=worker_id, seq=seq, policy_version=policy_version,
                           policy_epoch=policy_epoch, obs=obs,
                           hidden=hidden, actions=actions, logprobs=logprobs, values=values,
                           rewards=_np(st.rewards).astype(np.float32, copy=False), dones=_np(st.dones),
                           first=_np(st.masks[0] == 0), extras=extras, episodes=[dict(e) for e in episodes])


def _cat(arrays: list[np.ndarray], axis: int) -> Tensor:
    # np.concatenate copies the read-only wire views into one writable block (one copy, then zero-copy to torch)
    return torch.from_numpy(np.concatenate(arrays, axis=axis) if len(arrays) > 1 else np.array(arrays[0]))


def batch_from_chunks(chunks: Sequence[TrajectoryChunk], attacker_learned: Tensor | None = None) -> Batch:
    """Concatenate chunks along B (each a whole sequence with its own hidden0 and bootstrap) into a PPO Batch."""
    if not chunks:
        raise ValueError("no chunks to batch")
    T = chunks[0].T
    masks = []
    for c in chunks:
        m = np.ones((T, c.B), np.float32)
        m[0] = ~c.first
        m[1:] = ~c.dones[:-1]
        masks.append(m)
    kw: dict[str, Any] = dict(
        obs={k: _cat([c.obs[k][:T] for c in chunks], 1) for k in chunks[0].obs},
        masks=_cat(masks, 1), rewards=_cat([c.rewards for c in chunks], 1), dones=_cat([c.dones for c in chunks], 1),
        agent_hidden0=_cat([c.hidden["agent"] for c in chunks], 0),
        agent_action=_cat([c.actions["agent"] for c in chunks], 1),
        agent_logp=_cat([c.logprobs["agent"] for c in chunks], 1),
        agent_value=_cat([c.values["agent"][:T] for c in chunks], 1),
        agent_bootstrap=_cat([c.values["agent"][T] for c in chunks], 0))
    if "attacker" in chunks[0].hidden:
        def heads(group: str, sl: slice | int, prefix: str = "") -> list[np.ndarray]:
            return [np.stack([getattr(c, group)[prefix + h][sl] for h in HEADS], -1) for c in chunks]
        full = slice(None)
        kw.update(attacker_hidden0=_cat([c.hidden["attacker"] for c in chunks], 0),
                  attacker_action=_cat(heads("actions", full), 1),
                  attacker_prev_action=_cat([c.extras[PREV] for c in chunks], 1),
                  attacker_logp=_cat(heads("logprobs", full), 1),
                  attacker_value=_cat(heads("values", slice(0, T), "attacker_"), 1),
                  attacker_bootstrap=_cat(heads("values", T, "attacker_"), 0),
                  attacker_learned=attacker_learned)
    return Batch(**kw)


@torch.no_grad()
def revalue_chunk(c: TrajectoryChunk, agent: torch.nn.Module, attacker: torch.nn.Module | None,
                  device: torch.device | str = "cpu") -> TrajectoryChunk:
    """A stale chunk's values and bootstraps re-estimated by the current critics (the importance correction of
    ``dist.stale_chunks=correct``): the T+1 observations are replayed through the recurrent nets from the chunk's
    initial hidden states, so GAE targets come from today's value functions; the logged behaviour log-probs stay,
    and PPO's ratio π_θ/μ against them is the policy's importance weight."""
    T = c.T
    masks = np.ones((T + 1, c.B), np.float32)
    masks[0] = ~c.first
    masks[1:] = ~c.dones
    m = torch.from_numpy(masks).to(device)
    obs = {k: torch.from_numpy(np.array(v)).to(device) for k, v in c.obs.items()}
    _, v, _ = agent(obs, torch.from_numpy(np.array(c.hidden["agent"])).to(device), m)
    values = dict(c.values)
    values["agent"] = v.float().cpu().numpy()
    if attacker is not None and "attacker" in c.hidden:
        applied = np.stack([c.actions[h] for h in HEADS], -1)                  # (T, B, N, 3)
        last = np.where(c.dones[-1][:, None, None], -1, applied[-1])           # prev action entering step T
        prev = np.concatenate([c.extras[PREV], last[None]]).astype(np.int64)
        _, av, _ = attacker(obs, torch.from_numpy(np.array(c.hidden["attacker"])).to(device), m,
                            torch.from_numpy(prev).to(device))
        av = av.float().cpu().numpy()                                           # (T+1, B, N, 3)
        for k, h in enumerate(HEADS):
            values[f"attacker_{h}"] = np.ascontiguousarray(av[..., k])
    return dataclasses.replace(c, values=values)
