"""gymnasium environment for the agent alone; the attackers follow their configured (non-learned) head modes."""

from __future__ import annotations

import gymnasium as gym

from ..errors import ConfigError
from .config import EnvConfig
from .sim import NUM_ACTIONS
from .single import SingleEnv
from .spaces import observation_space


class SaavnGymEnv(gym.Env):
    """AudioGoal navigation; ``info`` of the last step holds the episode's metrics under ``"episode_metrics"``."""

    metadata = {"render_modes": []}

    def __init__(self, data, split: str | None = None, cfg: EnvConfig | None = None, seed: int = 0) -> None:
        cfg = cfg or EnvConfig()
        if cfg.num_attackers and any(getattr(cfg.attacker, h) == "learned" for h in ("pos", "vol", "cat")):
            raise ConfigError("the gymnasium env drives attackers by their modes: use random/fix heads "
                              "(learned heads need the PettingZoo or vector env)")
        self._env = SingleEnv(data, split, cfg, seed)
        self.observation_space = observation_space(self._env.obs_spec)
        self.action_space = gym.spaces.Discrete(NUM_ACTIONS)
        self._done = True

    @property
    def sim(self):
        return self._env.sim

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.sim.seed(seed)
        self._env.sim.reset()
        self._done = False
        return self._env.observe(), {}

    def step(self, action):
        if self._done:
            raise RuntimeError("episode is over: call reset()")
        reward, done, truncated = self._env.sim.step(int(action))
        info: dict = {"attacker_applied": self._env.sim.applied.copy()}
        if done:
            self._done = True
            info["episode_metrics"] = self._env.sim.episode_metrics()
        return self._env.observe(), float(reward), bool(done and not truncated), bool(truncated), info
