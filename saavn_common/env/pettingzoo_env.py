"""PettingZoo ParallelEnv of the game: ``agent`` (Discrete 4) and ``attacker_0..N-1`` (MultiDiscrete [4, 11, C]).

Attackers act on their ``learned`` heads; heads in random/fix mode ignore the given component.  Zero-sum: every
attacker's reward is the negative of the agent's.  All players observe the same observation (paper Sec. 3.3).
"""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
from pettingzoo import ParallelEnv

from .config import EnvConfig
from .sim import NUM_ACTIONS
from .single import SingleEnv
from .spaces import attacker_action_space, observation_space


class SaavnParallelEnv(ParallelEnv):
    metadata = {"name": "saavn_v0", "render_modes": []}

    def __init__(self, data, split: str | None = None, cfg: EnvConfig | None = None, seed: int = 0) -> None:
        self._env = SingleEnv(data, split, cfg or EnvConfig(), seed)
        n = self._env.cfg.num_attackers
        self.possible_agents = ["agent"] + [f"attacker_{i}" for i in range(n)]
        self.agents: list[str] = []
        self._obs_space = observation_space(self._env.obs_spec)
        self._att_space = attacker_action_space(self._env.head_sizes)

    @property
    def sim(self):
        return self._env.sim

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent: str) -> gym.spaces.Dict:
        return self._obs_space

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent: str) -> gym.spaces.Space:
        return gym.spaces.Discrete(NUM_ACTIONS) if agent == "agent" else self._att_space

    def _obs_all(self) -> dict:
        obs = self._env.observe()
        return {a: dict(obs) for a in self.agents}

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._env.sim.seed(seed)
        self._env.sim.reset()
        self.agents = list(self.possible_agents)
        return self._obs_all(), {a: {} for a in self.agents}

    def step(self, actions: dict):
        sim = self._env.sim
        n = len(self.possible_agents) - 1
        att = None
        if n:
            att = np.zeros((n, 3), np.int64)
            for i in range(n):
                a = actions.get(f"attacker_{i}")
                if a is not None:
                    att[i] = np.asarray(a, dtype=np.int64).reshape(3)
        reward, done, truncated = sim.step(int(actions["agent"]), att)
        obs = self._obs_all()
        rewards = {a: (reward if a == "agent" else -reward) for a in self.agents}
        terms = {a: bool(done and not truncated) for a in self.agents}
        truncs = {a: bool(truncated) for a in self.agents}
        infos = {a: {} for a in self.agents}
        if done:
            metrics = sim.episode_metrics()
            for a in self.agents:
                infos[a]["episode_metrics"] = metrics
            self.agents = []
        for i in range(n):
            if f"attacker_{i}" in infos:
                infos[f"attacker_{i}"]["applied"] = sim.applied[i].copy()
        return obs, rewards, terms, truncs, infos
