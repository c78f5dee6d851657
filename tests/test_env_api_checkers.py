"""The gymnasium and PettingZoo wrappers pass their libraries' API checkers."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test

from env_world import episode, source
from saavn_common.env import AttackerConfig, EnvConfig, SaavnGymEnv, SaavnParallelEnv
from saavn_common.errors import ConfigError


def _eps(sc):
    return [episode(sc, 0, 0, 8), episode(sc, 6, 90, 2, eid="1"), episode(sc, 2, 180, 6, sound="birds", eid="2")]


def test_gymnasium_check_env_clean_and_attacked():
    check_env(SaavnGymEnv(source(episodes=_eps), cfg=EnvConfig(rgb=True)), skip_render_check=True)
    cfg = EnvConfig(num_attackers=2, attacker=AttackerConfig(pos="random", vol="random", cat="random"),
                    depth_noise_std=0.05)
    env = SaavnGymEnv(source(episodes=_eps), cfg=cfg)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=1)
    assert set(obs) == {"depth", "spectrogram"} and obs["spectrogram"].shape == (65, 26, 2)


def test_gymnasium_refuses_learned_heads():
    with pytest.raises(ConfigError):
        SaavnGymEnv(source(episodes=_eps), cfg=EnvConfig(num_attackers=1, attacker=AttackerConfig(pos="learned")))


def test_pettingzoo_parallel_api_test():
    cfg = EnvConfig(max_steps=40, num_attackers=2,
                    attacker=AttackerConfig(pos="learned", vol="learned", cat="learned", vol_motion="sliding"))
    env = SaavnParallelEnv(source(episodes=_eps), cfg=cfg)
    parallel_api_test(env, num_cycles=200)
    assert env.possible_agents == ["agent", "attacker_0", "attacker_1"]


def test_pettingzoo_zero_sum_and_learned_actions_applied():
    cfg = EnvConfig(num_attackers=1, attacker=AttackerConfig(pos="learned", vol="learned", cat="learned",
                                                             cat_pool="all", cat_head="all"))
    env = SaavnParallelEnv(source(episodes=_eps), cfg=cfg)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs["agent"]["spectrogram"], obs["attacker_0"]["spectrogram"])
    obs, rew, term, trunc, info = env.step({"agent": 1, "attacker_0": np.array([2, 7, 3])})
    assert rew["attacker_0"] == -rew["agent"]
    assert tuple(info["attacker_0"]["applied"]) == (2, 7, 3)
    assert env.sim.attackers[0].vol == 7 and env.sim.attackers[0].cat == 3
