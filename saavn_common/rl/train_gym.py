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
from .trajectory import RolloutStorage, batch_from_chunks, chunk_spec

log = logging.getLogger(__name__)


@dataclass
class GymResult:
    steps: int
    episodes: int
    steps_to_target: int | None
    final_mean_return: float
    wall_s: float


def train_gym(env_id: str = "CartPole-v1", seed: int = 0, steps: int = 500_000, num_envs: int = 4,
              cfg: PPOConfig | None = None, target: float = 475.0, window: int = 20, out: Path | None = None,
              stop_at_target: bool = False) -> GymResult:
    """Train; report the first step count at which the mean return of the last ``window`` episodes ≥ ``target``."""
    cfg = cfg or cartpole_ppo()
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(seed)
    np.random.seed(seed)
    try:
        envs = [gym.make(env_id) for _ in range(num_envs)]
    except gym.error.Error as exc:
        raise UserError(f"cannot make gymnasium env '{env_id}': {exc}") from None
    space = envs[0].action_space
    if not isinstance(space, gym.spaces.Discrete) or len(envs[0].observation_space.shape or ()) != 1:
        raise UserError(f"{env_id}: train-gym supports a vector observation and a discrete action space")
    obs_dim = int(envs[0].observation_space.shape[0])
    policy = MLPPolicy(obs_dim, int(space.n))
    T = cfg.num_steps
    total_updates = max(1, steps // (T * num_envs))
    learner = PPOLearner(policy, None, cfg, seed=seed, total_updates=total_updates)
    spec = chunk_spec({"obs": ((obs_dim,), np.float32)}, {}, 0, T, hidden_size=0, agent_actions=int(space.n))
    store = RolloutStorage(spec, num_envs)

    obs = np.stack([e.reset(seed=seed * 1000 + i)[0] for i, e in enumerate(envs)]).astype(np.float32)
    ep_ret = np.zeros(num_envs)
    returns: deque[float] = deque(maxlen=window)
    curve: list[tuple[int, float]] = []
    hidden = policy.initial_hidden(num_envs)
    masks = torch.zeros(num_envs)
    global_step, episodes, hit = 0, 0, None
    t0 = time.time()
    for update in range(total_updates):
        store.reset(hidden)
        for _ in range(T):
            o = {"obs": torch.from_numpy(obs)}
            step_out = act_agent(policy, o, hidden, masks)
            actions = step_out["action"].numpy()
            rewards = np.zeros(num_envs, dtype=np.float32)
            dones = np.zeros(num_envs, dtype=bool)
            nxt = np.empty_like(obs)
            for i, e in enumerate(envs):
                ob, r, term, trunc, _ = e.step(int(actions[i]))
                ep_ret[i] += r
                rewards[i] = r
                if term or trunc:
                    # time-limit truncation is treated as terminal, like CleanRL's ppo.py
                    dones[i] = True
                    returns.append(float(ep_ret[i]))
                    episodes += 1
                    ep_ret[i] = 0.0
                    ob, _ = e.reset()
                nxt[i] = ob
            store.insert(o, masks, step_out, rewards, dones)
            masks = torch.from_numpy((~dones).astype(np.float32))
            obs = nxt
            global_step += num_envs
            if len(returns) == window and hit is None and float(np.mean(returns)) >= target:
                hit = global_step
                log.info("%s seed %d: mean return of last %d episodes >= %.0f at step %d", env_id, seed, window,
                         target, hit)
        last = {"obs": torch.from_numpy(obs)}
        store.finish(last, agent_value(policy, last, hidden, masks), None)
        stats = learner.update(batch_from_chunks([store.chunk()]))
        mean_ret = float(np.mean(returns)) if returns else float("nan")
        curve.append((global_step, mean_ret))
        if update % 50 == 0 or update == total_updates - 1:
            log.info("step %7d  mean_return(last %d) %6.1f  loss %.3f  kl %.2e  clipfrac %.3f  %.0f steps/s",
                     global_step, window, mean_ret, stats["loss"], stats["agent/approx_kl"],
                     stats["agent/clipfrac"], global_step / (time.time() - t0))
        if stop_at_target and hit is not None:
            break
    result = GymResult(global_step, episodes, hit, float(np.mean(returns)) if returns else float("nan"),
                       time.time() - t0)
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
