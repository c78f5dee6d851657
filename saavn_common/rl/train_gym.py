"""PPO on a gymnasium benchmark with the same Batch / PPOLearner code as SAAVN (proof of the PPO core).

The policy is :class:`MLPPolicy` (hidden size 0), so minibatches shuffle individual steps like CleanRL's ppo.py.
"""

from __future__ import annotations

import json
import logging
import time
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from ..atomic import atomic_write_text
from ..errors import UserError
from .actor import act_agent, agent_value
from .config import PPOConfig, cartpole_ppo
from .networks import MLPPolicy
from .ppo import PPOLearner
from .trajectory import Batch, RolloutStorage, batch_from_chunks, chunk_spec

log = logging.getLogger(__name__)


@dataclass
class GymResult:
    steps: int
    episodes: int
    steps_to_target: int | None
    final_mean_return: float
    wall_s: float


class _Returns:
    """Episode returns: each env's running return, the last ``window`` finished ones, their count, and the first
    step count at which the mean of the last ``window`` reached ``target``."""

    def __init__(self, num_envs: int, window: int, target: float) -> None:
        self.running = np.zeros(num_envs)
        self.last: deque[float] = deque(maxlen=window)
        self.window, self.target = window, target
        self.episodes = 0
        self.hit: int | None = None

    def add(self, i: int, reward: float, done: bool) -> None:
        self.running[i] += reward
        if done:
            self.last.append(float(self.running[i]))
            self.episodes += 1
            self.running[i] = 0.0

    def mean(self) -> float:
        return float(np.mean(self.last)) if self.last else float("nan")

    def reached_target(self, step: int) -> bool:
        """Record ``step`` the first time the window is full and its mean ≥ target; True just then."""
        if len(self.last) == self.window and self.hit is None and float(np.mean(self.last)) >= self.target:
            self.hit = step
            return True
        return False


def _make_envs(env_id: str, num_envs: int) -> tuple[list, int, int]:
    """``num_envs`` gymnasium envs, their observation size and action count (a vector obs, discrete actions)."""
    try:
        envs = [gym.make(env_id) for _ in range(num_envs)]
    except gym.error.Error as exc:
        raise UserError(f"cannot make gymnasium env '{env_id}': {exc}") from None
    space = envs[0].action_space
    if not isinstance(space, gym.spaces.Discrete) or len(envs[0].observation_space.shape or ()) != 1:
        raise UserError(f"{env_id}: train-gym supports a vector observation and a discrete action space")
    return envs, int(envs[0].observation_space.shape[0]), int(space.n)


class _GymRollouts:
    """Steps the envs with the policy and fills the rollout storage, one chunk of T steps per update."""

    def __init__(self, envs: list, policy: MLPPolicy, store: RolloutStorage, seed: int, returns: _Returns,
                 name: str) -> None:
        self.envs, self.policy, self.store, self.returns, self.name = envs, policy, store, returns, name
        self.obs = np.stack([e.reset(seed=seed * 1000 + i)[0] for i, e in enumerate(envs)]).astype(np.float32)
        self.hidden = policy.initial_hidden(len(envs))
        self.masks = torch.zeros(len(envs))
        self.global_step = 0

    def _step_envs(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(next obs, rewards, dones); a finished env is reset at once (its row is the new episode's obs)."""
        n = len(self.envs)
        rewards = np.zeros(n, dtype=np.float32)
        dones = np.zeros(n, dtype=bool)
        nxt = np.empty_like(self.obs)
        for i, e in enumerate(self.envs):
            ob, r, term, trunc, _ = e.step(int(actions[i]))
            # time-limit truncation is treated as terminal, like CleanRL's ppo.py
            dones[i] = term or trunc
            rewards[i] = r
            self.returns.add(i, r, dones[i])
            if dones[i]:
                ob, _ = e.reset()
            nxt[i] = ob
        return nxt, rewards, dones

    def collect(self, steps: int) -> Batch:
        """Act for ``steps`` steps in every env; the Batch of this rollout, bootstrapped from the last obs."""
        self.store.reset(self.hidden)
        for _ in range(steps):
            o = {"obs": torch.from_numpy(self.obs)}
            step_out = act_agent(self.policy, o, self.hidden, self.masks)
            nxt, rewards, dones = self._step_envs(step_out["action"].numpy())
            self.store.insert(o, self.masks, step_out, rewards, dones)
            self.masks = torch.from_numpy((~dones).astype(np.float32))
            self.obs = nxt
            self.global_step += len(self.envs)
            if self.returns.reached_target(self.global_step):
                log.info("%s: mean return of last %d episodes >= %.0f at step %d", self.name, self.returns.window,
                         self.returns.target, self.global_step)
        last = {"obs": torch.from_numpy(self.obs)}
        self.store.finish(last, agent_value(self.policy, last, self.hidden, self.masks), None)
        return batch_from_chunks([self.store.chunk()])


def train_gym(env_id: str = "CartPole-v1", seed: int = 0, steps: int = 500_000, num_envs: int = 4,
              cfg: PPOConfig | None = None, target: float = 475.0, window: int = 20, out: Path | None = None,
              stop_at_target: bool = False) -> GymResult:
    """Train; report the first step count at which the mean return of the last ``window`` episodes ≥ ``target``."""
    cfg = cfg or cartpole_ppo()
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(seed)
    np.random.seed(seed)
    envs, obs_dim, num_actions = _make_envs(env_id, num_envs)
    policy = MLPPolicy(obs_dim, num_actions)
    T = cfg.num_steps
    total_updates = max(1, steps // (T * num_envs))
    learner = PPOLearner(policy, None, cfg, seed=seed, total_updates=total_updates)
    spec = chunk_spec({"obs": ((obs_dim,), np.float32)}, {}, 0, T, hidden_size=0, agent_actions=num_actions)
    returns = _Returns(num_envs, window, target)
    run = _GymRollouts(envs, policy, RolloutStorage(spec, num_envs), seed, returns, f"{env_id} seed {seed}")
    curve: list[tuple[int, float]] = []
    t0 = time.time()
    for update in range(total_updates):
        stats = learner.update(run.collect(T))
        curve.append((run.global_step, returns.mean()))
        if update % 50 == 0 or update == total_updates - 1:
            log.info("step %7d  mean_return(last %d) %6.1f  loss %.3f  kl %.2e  clipfrac %.3f  %.0f steps/s",
                     run.global_step, window, curve[-1][1], stats.loss, stats.branches["agent"].approx_kl,
                     stats.branches["agent"].clipfrac, run.global_step / (time.time() - t0))
        if stop_at_target and returns.hit is not None:
            break
    result = GymResult(run.global_step, returns.episodes, returns.hit, returns.mean(), time.time() - t0)
    if out is not None:
        atomic_write_text(Path(out) / f"{env_id}_seed{seed}.json",
                          json.dumps({**result.__dict__, "env": env_id, "seed": seed, "curve": curve}, indent=1))
    return result


def cli_config(lr: float | None, threads: int | None) -> PPOConfig:
    cfg = cartpole_ppo()
    if lr is not None:
        cfg = replace(cfg, lr=lr)
    if threads is not None:
        cfg = replace(cfg, threads=threads)
    return cfg
