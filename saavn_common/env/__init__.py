"""Two-player acoustic navigation environment: AudioGoal agent + sound attacker(s) (see docs/architecture.md)."""

from .config import AttackerConfig, EnvConfig
from .sim import EnvSource, NavSim
from .vector import VectorEnv

__all__ = ["AttackerConfig", "EnvConfig", "EnvSource", "NavSim", "VectorEnv", "SaavnGymEnv", "SaavnParallelEnv"]


def __getattr__(name: str):
    # the gymnasium/PettingZoo wrappers import those libraries: load them only when asked for
    if name == "SaavnGymEnv":
        from .gym_env import SaavnGymEnv

        return SaavnGymEnv
    if name == "SaavnParallelEnv":
        from .pettingzoo_env import SaavnParallelEnv

        return SaavnParallelEnv
    raise AttributeError(name)
